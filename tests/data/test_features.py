"""The feature cache beside a store: written atomically and incrementally, read back into training units."""

import copy
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose

from worldagen_rl.data.features import (
    FEATURES_DIR,
    STORE_INDEX_KEY,
    FeatureCache,
    UnitFeatures,
    cache_features,
    encoder_fingerprint,
)
from worldagen_rl.data.store import StoreError, TrajectoryStore
from worldagen_rl.models import LearnedTextEncoder, WorldAgen, tiny
from worldagen_rl.objectives import WorldAgenLoss
from worldagen_rl.transforms.instruction import EncodeInstruction
from worldagen_rl.transforms.units import TrajectoryUnits, window_length

CAMERAS = ("image", "wrist_image")
INSTRUCTIONS = ("reach the goal", "push the block")
SIZE = 32


def _episode(T, seed):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        ("observation", "image"): torch.randint(0, 256, (T, 3, SIZE, SIZE), generator=g, dtype=torch.uint8),
        ("observation", "wrist_image"): torch.randint(0, 256, (T, 3, SIZE, SIZE), generator=g, dtype=torch.uint8),
        ("observation", "state"): torch.randn(T, 7, generator=g),
        "action": torch.rand(T, 7, generator=g) * 2 - 1,
    }, batch_size=[T])
    td.set_non_tensor("language_instruction", INSTRUCTIONS[seed % 2])
    return td


@pytest.fixture
def store(tmp_path):
    store = TrajectoryStore.create(tmp_path / "demos", env="toy/Reach", cameras=list(CAMERAS), image_size=SIZE)
    for seed, T in enumerate((20, 23, 26)):
        store.add_episode(_episode(T, seed), seed=seed)
    store.close()
    return store.path


def _model(seed=0, **overrides):
    torch.manual_seed(seed)
    base = dict(image_encoder="vit", freeze_encoder=True, cameras=CAMERAS, image_size=SIZE, patch_size=16,
                encoder_patch_size=8, encoder_width=32, encoder_depth=1, encoder_heads=2, depth=1,
                decoder_width=32, instruction_dim=LearnedTextEncoder(INSTRUCTIONS).dim)
    base.update(overrides)
    return WorldAgen(tiny(**base))


def _losses(loss, units):
    out = loss(units)
    return {k: out[k] for k in out.keys() if k.startswith("loss_")}


def test_training_from_cached_features_gives_the_losses_of_the_pixels(store):
    pixels_model = _model()
    features_model = copy.deepcopy(pixels_model)
    assert cache_features(store, pixels_model, batch_size=7) == [0, 1, 2]  # batches across episode ends
    cache = FeatureCache.open(store, features_model)
    text = LearnedTextEncoder(INSTRUCTIONS)
    # random starts: each unit's frame is decided inside TrajectoryUnits, with the same draw for both
    pixels = Compose(EncodeInstruction(text), TrajectoryUnits(1, 5, 3, random_start=True))
    features = Compose(EncodeInstruction(text), UnitFeatures(TrajectoryUnits(1, 5, 3, random_start=True), cache))
    buffer = TrajectoryStore.open(store).window_buffer(
        window_length(1, 5, 3), batch_size=4, generator=torch.Generator().manual_seed(0)
    )
    runs = []
    for model in (pixels_model, features_model):
        loss = WorldAgenLoss(model)
        runs.append((loss, torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)))
    for step in range(3):
        window = buffer.sample()
        torch.manual_seed(step)
        from_pixels = pixels(window.clone())
        torch.manual_seed(step)
        from_features = features(window.clone())
        assert ("features", "image") in from_features["unit"].keys(True)
        assert ("observation", "image") not in from_features["unit"].keys(True)
        assert torch.equal(from_features["unit", "observation", "state"], from_pixels["unit", "observation", "state"])
        terms = []
        for (loss, optim), units in zip(runs, (from_pixels, from_features)):
            values = _losses(loss, units)
            optim.zero_grad()
            sum(values.values()).backward()
            optim.step()
            terms.append({k: v.item() for k, v in values.items()})
        assert terms[0].keys() == terms[1].keys() and "loss_obs" in terms[0]
        for key in terms[0]:
            assert terms[1][key] == pytest.approx(terms[0][key], abs=1e-5), (step, key)
    # the resampler trained on both sides alike; the frozen ViT did not move
    for (name, a), b in zip(pixels_model.named_parameters(), features_model.parameters()):
        assert torch.allclose(a, b, atol=1e-5), name


def test_units_carry_the_tokens_of_their_own_frames(store):
    model = _model()
    cache_features(store, model)
    cache = FeatureCache.open(store, model)
    units = UnitFeatures(TrajectoryUnits(1, 5, 3, random_start=True), cache, drop_pixels=False)
    buffer = TrajectoryStore.open(store).window_buffer(20, batch_size=3, generator=torch.Generator().manual_seed(1))
    out = units(buffer.sample())
    for cam in CAMERAS:
        frames = out["unit", "observation", cam]  # [B, N, n, 3, H, W]
        want = model.image_features({c: out["unit", "observation", c] for c in CAMERAS})[cam]
        got = out["unit", "features", cam]
        assert got.shape == (3, 3, 1, (SIZE // 8) ** 2, 32) and frames.shape[:3] == got.shape[:3]
        assert torch.allclose(got, want, atol=1e-5)


def test_windows_of_several_stores_read_their_own_cache(store, tmp_path):
    other = TrajectoryStore.create(tmp_path / "more", env="toy/Push", cameras=list(CAMERAS), image_size=SIZE)
    for seed in (10, 11):
        other.add_episode(_episode(22, seed), seed=seed)  # episodes 0 and 1 again, other frames
    other.close()
    model = _model()
    caches = []
    for path in (store, other.path):
        cache_features(path, model)
        caches.append(FeatureCache.open(path, model))
    windows = []
    for i, path in enumerate((store, other.path)):
        w = TrajectoryStore.open(path).window_buffer(20, batch_size=2, generator=torch.Generator().manual_seed(i)).sample()
        w.set(STORE_INDEX_KEY, torch.full(w.shape, i, dtype=torch.int64))
        windows.append(w.exclude("index"))
    windows = torch.cat(windows, 0)
    units = UnitFeatures(TrajectoryUnits(1, 5, 3), caches, drop_pixels=False)
    out = units(windows)
    want = model.image_features({c: out["unit", "observation", c] for c in CAMERAS})
    for cam in CAMERAS:
        assert torch.allclose(out["unit", "features", cam], want[cam], atol=1e-5)
    with pytest.raises(KeyError, match=STORE_INDEX_KEY):
        units(windows.exclude(STORE_INDEX_KEY))
    cache_features(other.path, _model(seed=1))
    with pytest.raises(ValueError, match="different encoders"):
        UnitFeatures(TrajectoryUnits(1, 5, 3), [caches[0], FeatureCache.open(other.path, _model(seed=1))])


def test_the_cache_is_incremental_and_drops_what_a_killed_writer_left(store):
    model = _model()
    assert cache_features(store, model) == [0, 1, 2]
    root = store / FEATURES_DIR / encoder_fingerprint(model)
    before = os.stat(root / "ep_000001" / "image.memmap")
    (root / ".tmp-ep_000003-999").mkdir()  # killed mid-write
    (root / "ep_000007").mkdir()  # renamed but never listed
    writer = TrajectoryStore.open(store, writable=True)
    writer.add_episode(_episode(21, 3), seed=3)
    writer.close()
    assert cache_features(store, model) == [3]
    assert cache_features(store, model) == []
    assert sorted(p.name for p in root.iterdir() if p.is_dir()) == [f"ep_{i:06d}" for i in range(4)]
    after = os.stat(root / "ep_000001" / "image.memmap")
    assert (before.st_ino, before.st_mtime_ns) == (after.st_ino, after.st_mtime_ns)  # never rewritten
    cache = FeatureCache.open(store, model)
    assert cache.episodes == [0, 1, 2, 3]
    frame = TrajectoryStore.open(store).episode(3)
    want = model.image_features({c: frame["observation", c][[0, 20]] for c in CAMERAS})
    got = cache.frames("wrist_image", torch.tensor([3, 3]), torch.tensor([0, 20]))
    assert torch.allclose(got, want["wrist_image"], atol=1e-5)


def test_reading_names_what_is_missing_or_damaged(store):
    model = _model()
    with pytest.raises(StoreError, match="cache_features"):
        FeatureCache.open(store, model)
    cache_features(store, model)
    cache = FeatureCache.open(store, model)
    with pytest.raises(KeyError, match="episode 5 has no cached features"):
        cache.frames("image", torch.tensor([5]), torch.tensor([0]))
    with pytest.raises(IndexError, match="episode 0 has 20 steps"):
        cache.frames("image", torch.tensor([0]), torch.tensor([20]))
    with pytest.raises(KeyError, match="no camera 'agentview'"):
        cache.frames("agentview", torch.tensor([0]), torch.tensor([0]))
    other = _model(seed=1)  # other encoder weights: other features
    with pytest.raises(StoreError, match=f"no features of encoder {encoder_fingerprint(other)}"):
        FeatureCache.open(store, other)
    with pytest.raises(ValueError, match="features of encoder"):
        cache.check(other)
    file = store / FEATURES_DIR / encoder_fingerprint(model) / "ep_000002" / "image.memmap"
    os.truncate(file, 100)
    with pytest.raises(StoreError, match="ep_000002/image.memmap: 100 bytes"):
        FeatureCache.open(store, model)


def test_only_a_frozen_encoder_is_cached(store):
    with pytest.raises(ValueError, match="freeze_encoder=False"):
        cache_features(store, _model(freeze_encoder=False))
    with pytest.raises(ValueError, match="image_encoder='conv'"):
        cache_features(store, _model(image_encoder="conv", freeze_encoder=False, encoder_width=128))
    with pytest.raises(ValueError, match="image_size 16"):
        cache_features(store, _model(image_size=16))
    assert not (store / FEATURES_DIR).exists()
