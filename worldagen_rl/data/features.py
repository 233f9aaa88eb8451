"""A feature cache beside a trajectory store: the frozen image encoder's tokens of every frame.

With a frozen patch encoder (``image_encoder="vit"``, ``freeze_encoder=True``)
its output for a frame never changes, so it can be computed once
(:func:`cache_features`) and training reads the tokens instead of running the
ViT on pixels (the paper preset spends most of its forward pass there).

Layout (inside the store's folder, beside ``episodes/``)::

    STORE/
      features/
        <fingerprint>/           one frozen encoder (16 hex digits of its weights and sizes)
          features.json          the encoder's facts and the cached episodes; rewritten atomically
          .lock                  flock'ed by the one process that may write
          ep_000000/
            image.memmap         float32 [T, P_e, D_e]: the patch tokens of every step's frame
            wrist_image.memmap
          .tmp-ep_000001-1234/   an episode being written (removed by the next writer)

Writes follow the store's rules (:mod:`worldagen_rl.data.store`): an episode's
tokens are written under a temporary name, flushed, renamed in one step and
only then listed in ``features.json`` (itself replaced atomically), so a cache
never holds half an episode, and running :func:`cache_features` again after new
episodes were collected (or after a crash) computes only what is missing. The
store's own files are never touched.

Reading: :class:`FeatureCache` maps the files; :class:`UnitFeatures` wraps the
:class:`~worldagen_rl.transforms.units.TrajectoryUnits` of a training pipeline
and adds ``("unit", "features", <camera>)`` ``[B, N, n, P_e, D_e]`` for exactly
the frames the units were cut from (random starts and the causal rule
included), which :class:`~worldagen_rl.models.WorldAgen` reads instead of the
pixels.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDictBase
from torchrl.envs.transforms import Transform

from worldagen_rl.data.store import (
    StoreError,
    TrajectoryStore,
    _crc32_file,
    _dtype,
    _dtype_str,
    _fsync_dir,
    _read_json,
    _write_json_atomic,
    check_size,
    exclusive_lock,
)
from worldagen_rl.keys import CAMERA_KEYS, EPISODE_KEY, STATE_KEY, STEP_COUNT_KEY, UNIT

__all__ = ["FEATURES_DIR", "STORE_INDEX_KEY", "FeatureCache", "UnitFeatures", "cache_features", "encoder_fingerprint"]

#: folder of a store that holds its feature caches
FEATURES_DIR = "features"
#: per-step int64 naming which of :class:`UnitFeatures`' caches a window comes from
STORE_INDEX_KEY = "store_index"
FORMAT = "worldagen_rl.feature_cache"
VERSION = 1
_META = "features.json"
#: episodes whose feature files stay mapped at once
MAX_OPEN_EPISODES = 1024


def _frozen_encoder(model):
    encoder = getattr(model, "image_encoder", None)
    if encoder is None:
        raise ValueError("cache_features: the model has no image encoder (config.cameras is empty)")
    if not encoder.frozen:
        raise ValueError(
            f"cache_features: the image encoder is not frozen (image_encoder={model.config.image_encoder!r}, "
            f"freeze_encoder={model.config.freeze_encoder}); cached features need image_encoder='vit' and "
            "freeze_encoder=True (a trainable encoder must see the pixels)"
        )
    return encoder


def encoder_fingerprint(model) -> str:
    """16 hex digits naming a model's frozen patch encoder: its sizes and every weight's bytes.

    Two models share cached features exactly when their fingerprints match.

    Raises:
        ValueError: the model's image encoder is not frozen.

    Examples:
        >>> import torch
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> cfg = tiny(image_encoder="vit", freeze_encoder=True, image_size=16, encoder_patch_size=8,
        ...            encoder_width=16, encoder_depth=1, encoder_heads=2, depth=1, decoder_width=16)
        >>> _ = torch.manual_seed(0)
        >>> a = encoder_fingerprint(WorldAgen(cfg))
        >>> _ = torch.manual_seed(0)
        >>> b, c = encoder_fingerprint(WorldAgen(cfg)), encoder_fingerprint(WorldAgen(cfg))
        >>> a == b, a == c, len(a)
        (True, False, 16)
    """
    encoder = _frozen_encoder(model)
    c = model.config
    h = hashlib.sha1(usedforsecurity=False)
    h.update(json.dumps([FORMAT, VERSION, c.image_encoder, c.image_size, c.encoder_patch_size, c.encoder_width]).encode())
    for name, value in sorted(encoder.vit.state_dict().items()):
        h.update(name.encode())
        h.update(str((tuple(value.shape), str(value.dtype))).encode())
        h.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    for name in ("mean", "std"):  # the input normalisation is part of what the tokens mean
        h.update(getattr(encoder, name).detach().cpu().contiguous().numpy())
    return h.hexdigest()[:16]


def cache_features(
    store_path: str | os.PathLike,
    model,
    *,
    batch_size: int = 64,
    dtype: torch.dtype = torch.float32,
    progress: bool = False,
) -> list[int]:
    """Compute the frozen encoder's patch tokens of every stored frame and write them beside the episodes.

    Episodes already in the cache are skipped, so calling it again after
    more episodes were collected (or after an interrupted run) computes only
    what is missing.

    Args:
        store_path: the trajectory store's folder.
        model: a :class:`~worldagen_rl.models.WorldAgen` whose image encoder is
            frozen; its :meth:`~worldagen_rl.models.WorldAgen.image_features`
            computes the tokens, on the model's device.

    Keyword Args:
        batch_size: frames (per camera) encoded at once. Defaults to ``64``.
        dtype: the stored dtype. Defaults to ``torch.float32``, which gives
            the same training losses as the pixels; ``torch.float16`` halves
            the disk (ViT-B: 196 x 768 tokens, 301 kB per frame and camera)
            at a rounding of the tokens.
        progress: show a progress bar. Defaults to ``False``.

    Returns:
        The indices of the episodes written by this call.

    Raises:
        ValueError: the encoder is not frozen, or the store's cameras or
            image size differ from the model's (the field is named).
        StoreError: another process is writing this cache.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy", cameras=["image"], image_size=16)
        >>> ep = TensorDict({("observation", "image"): torch.zeros(4, 3, 16, 16, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(4, 7), "action": torch.zeros(4, 7)}, [4])
        >>> store.add_episode(ep)
        0
        >>> model = WorldAgen(tiny(image_encoder="vit", freeze_encoder=True, cameras=("image",), image_size=16,
        ...                        encoder_patch_size=8, encoder_width=16, encoder_depth=1, encoder_heads=2,
        ...                        depth=1, decoder_width=16))
        >>> cache_features(store.path, model), cache_features(store.path, model)
        ([0], [])
        >>> FeatureCache.open(store.path, model).frames("image", torch.tensor([0]), torch.tensor([3])).shape
        torch.Size([1, 4, 16])
    """
    if batch_size < 1:
        raise ValueError(f"cache_features: batch_size must be >= 1, got {batch_size}")
    if not dtype.is_floating_point:
        raise ValueError(f"cache_features: dtype must be a floating dtype, got {dtype}")
    _frozen_encoder(model)
    store = TrajectoryStore.open(store_path)
    cfg = model.config
    cameras = list(cfg.cameras)
    missing = [c for c in cameras if c not in store.info["cameras"]]
    if missing:
        raise ValueError(f"cache_features: the model's cameras {missing} are not in the store (it has {store.info['cameras']})")
    size = store.info.get("image_size")
    if size is not None and list(size) != [cfg.image_size, cfg.image_size]:
        raise ValueError(f"cache_features: the store's image_size {size} differs from the model's image_size {cfg.image_size}")

    fingerprint = encoder_fingerprint(model)
    root = store.path / FEATURES_DIR / fingerprint
    root.mkdir(parents=True, exist_ok=True)
    _fsync_dir(root.parent)
    fd = exclusive_lock(root, "the feature cache")
    try:
        if (root / _META).is_file():
            meta = _read_json(root / _META)
            FeatureCache._check_meta(meta, root / _META, fingerprint)
        else:
            grid = (cfg.image_size // cfg.encoder_patch_size) ** 2
            meta = {
                "format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "cameras": cameras,
                "tokens": [grid, cfg.encoder_width], "dtype": _dtype_str(dtype),
                "encoder": {"image_encoder": cfg.image_encoder, "image_size": cfg.image_size,
                            "encoder_patch_size": cfg.encoder_patch_size, "encoder_width": cfg.encoder_width,
                            "encoder_depth": cfg.encoder_depth, "encoder_path": cfg.encoder_path},
                "episodes": {},
            }
        if meta["dtype"] != _dtype_str(dtype):
            raise ValueError(f"cache_features: {root / _META} stores {meta['dtype']}, asked for {_dtype_str(dtype)}")
        # what a killed writer left: temporary folders and episodes the meta does not list
        listed = {record["dir"] for record in meta["episodes"].values()}
        for child in root.iterdir():
            if child.is_dir() and child.name not in listed:
                shutil.rmtree(child, ignore_errors=True)
        todo = [i for i in range(store.num_episodes) if str(i) not in meta["episodes"]]
        device = next(model.parameters()).device
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=sum(store.episode_lengths[i] for i in todo), unit="frame", desc="features")
        for index in todo:
            episode = store.episode(index)
            name = f"ep_{index:06d}"
            tmp = root / f".tmp-{name}-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            T = episode.shape[0]
            outs = {
                cam: MemoryMappedTensor.empty((T, *meta["tokens"]), dtype=dtype, filename=tmp / f"{cam}.memmap")
                for cam in cameras
            }
            for start in range(0, T, batch_size):
                frames = {cam: episode.get(CAMERA_KEYS[cam])[start : start + batch_size].to(device) for cam in cameras}
                tokens = model.image_features(frames)
                for cam in cameras:
                    outs[cam][start : start + len(tokens[cam])] = tokens[cam].to("cpu", dtype)
                if bar is not None:
                    bar.update(len(frames[cameras[0]]))
            outs.clear()  # unmap: the pages go to the files
            files = {}
            for cam in cameras:
                file = tmp / f"{cam}.memmap"
                with open(file, "rb+") as f:
                    os.fsync(f.fileno())
                files[cam] = {"path": file.name, "shape": [T, *meta["tokens"]], "dtype": meta["dtype"],
                              "bytes": file.stat().st_size, "crc32": _crc32_file(file)}
            _fsync_dir(tmp)
            final = root / name
            os.rename(tmp, final)
            _fsync_dir(root)
            # commit: the episode is cached once features.json lists it
            meta["episodes"][str(index)] = {"dir": name, "length": T, "files": files}
            _write_json_atomic(root / _META, meta)
        if bar is not None:
            bar.close()
        return todo
    finally:
        os.close(fd)
        store.close()


class FeatureCache:
    """A store's cached encoder tokens, memory-mapped (written by :func:`cache_features`).

    Build one with :meth:`open`. Every listed file is checked against its
    record (present, of the recorded byte size) when opened.

    Attributes:
        path: the cache's folder (``STORE/features/<fingerprint>``).
        cameras: the cameras it holds.
        tokens: ``(P_e, D_e)`` per frame.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy", cameras=["image"], image_size=16)
        >>> ep = TensorDict({("observation", "image"): torch.randint(0, 255, (5, 3, 16, 16), dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(5, 7), "action": torch.zeros(5, 7)}, [5])
        >>> store.add_episode(ep)
        0
        >>> model = WorldAgen(tiny(image_encoder="vit", freeze_encoder=True, cameras=("image",), image_size=16,
        ...                        encoder_patch_size=8, encoder_width=16, encoder_depth=1, encoder_heads=2,
        ...                        depth=1, decoder_width=16))
        >>> _ = cache_features(store.path, model)
        >>> cache = FeatureCache.open(store.path, model)
        >>> cache.cameras, cache.tokens, cache.episodes
        (['image'], (4, 16), [0])
        >>> got = cache.frames("image", torch.tensor([0, 0]), torch.tensor([1, 4]))
        >>> want = model.image_features({"image": ep["observation", "image"][[1, 4]]})["image"]
        >>> torch.allclose(got, want, atol=1e-6)
        True
    """

    def __init__(self, path: Path, meta: dict):
        # use open(); this only wires the pieces.
        self.path = Path(path)
        self._meta = meta
        self.cameras: list[str] = list(meta["cameras"])
        self.tokens: tuple[int, int] = tuple(meta["tokens"])
        self._maps: OrderedDict[int, dict[str, torch.Tensor]] = OrderedDict()

    @staticmethod
    def _check_meta(meta: dict, where: Path, fingerprint: str | None = None) -> None:
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise StoreError(f"{where}: not a feature cache of version {VERSION} (format {meta.get('format')!r})")
        if fingerprint is not None and meta.get("fingerprint") != fingerprint:
            raise StoreError(f"{where}: written for encoder {meta.get('fingerprint')}, not {fingerprint}")
        for field in ("cameras", "tokens", "dtype", "episodes"):
            if field not in meta:
                raise StoreError(f"{where}: missing the field {field!r}")

    @classmethod
    def open(cls, store_path: str | os.PathLike, model=None, *, fingerprint: str | None = None) -> "FeatureCache":
        """Open the cache of ``model``'s frozen encoder (or the one named by ``fingerprint``).

        Args:
            store_path: the trajectory store's folder.
            model: the model whose encoder's tokens are wanted. Defaults to
                ``None`` (then ``fingerprint`` names the cache, or the store must
                hold exactly one).

        Keyword Args:
            fingerprint: :func:`encoder_fingerprint` of the encoder. Defaults to ``None``.

        Raises:
            StoreError: no such cache (the message says to run
                :func:`cache_features`), or a file is missing or truncated.
        """
        base = Path(store_path) / FEATURES_DIR
        if model is not None:
            fingerprint = encoder_fingerprint(model)
        if fingerprint is None:
            found = sorted(p.name for p in base.iterdir() if (p / _META).is_file()) if base.is_dir() else []
            if len(found) != 1:
                raise StoreError(f"{base}: {len(found)} feature caches ({found}); name one with fingerprint=")
            fingerprint = found[0]
        path = base / fingerprint
        if not (path / _META).is_file():
            raise StoreError(
                f"{path / _META}: missing; no features of encoder {fingerprint} in {store_path} "
                "(run worldagen_rl.data.features.cache_features first)"
            )
        meta = _read_json(path / _META)
        cls._check_meta(meta, path / _META, fingerprint)
        for index, record in meta["episodes"].items():
            for cam, spec in record["files"].items():
                check_size(path / record["dir"] / spec["path"], spec["bytes"], index)
        return cls(path, meta)

    @property
    def episodes(self) -> list[int]:
        """The cached episodes' indices, in order."""
        return sorted(int(i) for i in self._meta["episodes"])

    @property
    def dtype(self) -> torch.dtype:
        """The stored dtype."""
        return _dtype(self._meta["dtype"], self.path / _META)

    def check(self, model) -> None:
        """Raise ``ValueError`` unless these are ``model``'s encoder tokens for its cameras."""
        want = encoder_fingerprint(model)
        if want != self._meta["fingerprint"]:
            raise ValueError(f"{self.path}: features of encoder {self._meta['fingerprint']}, the model's is {want}")
        missing = [c for c in model.config.cameras if c not in self.cameras]
        if missing:
            raise ValueError(f"{self.path}: no features for the model's cameras {missing} (cached: {self.cameras})")

    def _episode(self, index: int) -> dict[str, torch.Tensor]:
        maps = self._maps.get(index)
        if maps is not None:
            self._maps.move_to_end(index)
            return maps
        record = self._meta["episodes"].get(str(index))
        if record is None:
            raise KeyError(
                f"{self.path}: episode {index} has no cached features (cached: {len(self._meta['episodes'])} "
                "episodes); run cache_features again after adding episodes"
            )
        maps = {}
        for cam, spec in record["files"].items():
            file = self.path / record["dir"] / spec["path"]
            tensor = MemoryMappedTensor.from_filename(file, dtype=_dtype(spec["dtype"], file), shape=torch.Size(spec["shape"]))
            maps[cam] = tensor.as_subclass(torch.Tensor)  # plain views slice ~25x faster
        self._maps[index] = maps
        while len(self._maps) > MAX_OPEN_EPISODES:
            self._maps.popitem(last=False)
        return maps

    def frames(self, camera: str, episodes: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """The tokens of camera ``camera`` at (``episodes``, ``steps``) (same shape), ``[*shape, P_e, D_e]``.

        Raises:
            KeyError: an unknown camera or an episode that is not cached.
            IndexError: a step outside its episode.
        """
        if camera not in self.cameras:
            raise KeyError(f"{self.path}: no camera {camera!r} (cached: {self.cameras})")
        episodes, steps = torch.as_tensor(episodes).long(), torch.as_tensor(steps).long()
        if episodes.shape != steps.shape:
            raise ValueError(f"frames: episodes {list(episodes.shape)} and steps {list(steps.shape)} differ in shape")
        flat_ep, flat_step = episodes.reshape(-1), steps.reshape(-1)
        out = torch.empty(flat_ep.numel(), *self.tokens, dtype=self.dtype)
        for ep in flat_ep.unique().tolist():
            rows = (flat_ep == ep).nonzero().squeeze(-1)
            view = self._episode(ep)[camera]
            want = flat_step[rows]
            if want.numel() and (want.min() < 0 or want.max() >= view.shape[0]):
                raise IndexError(f"{self.path}: episode {ep} has {view.shape[0]} steps, asked for {want.tolist()}")
            out[rows] = view[want]
        return out.reshape(*episodes.shape, *self.tokens)

    def __repr__(self) -> str:
        return f"FeatureCache(path={str(self.path)!r}, cameras={self.cameras}, episodes={len(self._meta['episodes'])})"


class UnitFeatures(Transform):
    """:class:`~worldagen_rl.transforms.units.TrajectoryUnits` plus the cached encoder tokens of each unit.

    Use it in place of the pipeline's ``TrajectoryUnits`` (same input: store
    windows ``[B, L]`` carrying ``"episode"`` and ``"step_count"``, as the
    store's ``window_buffer`` samples them). The output is ``units``' output
    with ``("unit", "features", <camera>)`` ``[B, N, n, P_e, D_e]`` (float32)
    added: the tokens of the very frames ``("unit", "observation", <camera>)``
    holds. The model then skips its frozen patch encoder. With
    ``drop_pixels`` the input pixels are removed (the world-model targets
    ``("unit", "target", <camera>)`` stay).

    Which window step each unit frame comes from is decided inside
    ``units`` (random starts, the causal rule); the step's position rides
    through it as one more column of the state, so the features are gathered
    with the same indices, and the column is removed again.

    Windows from several stores (concatenated, as a recipe with several
    tasks samples them) each read their own store's cache: pass one cache
    per store and tag each window's steps with the store's position in that
    list under :data:`STORE_INDEX_KEY` (int64 ``[B, L]``).

    Args:
        units: the pipeline's :class:`~worldagen_rl.transforms.units.TrajectoryUnits`.
        cache: the :class:`FeatureCache` to read, or one per store.

    Keyword Args:
        cameras: cameras to read. Defaults to every camera of the (first) cache.
        drop_pixels: remove ``("unit", "observation", <camera>)``. Defaults to ``True``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> from worldagen_rl.transforms.units import TrajectoryUnits
        >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy", cameras=["image"], image_size=16)
        >>> ep = TensorDict({("observation", "image"): torch.randint(0, 255, (12, 3, 16, 16), dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(12, 7), "action": torch.zeros(12, 7)}, [12])
        >>> store.add_episode(ep)
        0
        >>> model = WorldAgen(tiny(image_encoder="vit", freeze_encoder=True, cameras=("image",), image_size=16,
        ...                        encoder_patch_size=8, encoder_width=16, encoder_depth=1, encoder_heads=2,
        ...                        depth=1, decoder_width=16, units=2))
        >>> _ = cache_features(store.path, model)
        >>> units = UnitFeatures(TrajectoryUnits(n=1, m=5, num_units=2), FeatureCache.open(store.path, model))
        >>> out = units(store.window_buffer(slice_len=12, batch_size=1).sample())
        >>> out["unit", "features", "image"].shape, ("observation", "image") in out["unit"].keys(True)
        (torch.Size([1, 2, 1, 4, 16]), False)
    """

    def __init__(self, units: Transform, cache: FeatureCache | Sequence[FeatureCache], *,
                 cameras: Sequence[str] | None = None, drop_pixels: bool = True):
        super().__init__(in_keys=[], out_keys=[UNIT])
        self.units = units
        self.caches = [cache] if isinstance(cache, FeatureCache) else list(cache)
        if not self.caches:
            raise ValueError("UnitFeatures: no feature cache given")
        prints = {c._meta["fingerprint"] for c in self.caches}
        if len(prints) > 1:
            raise ValueError(f"UnitFeatures: the caches hold features of different encoders {sorted(prints)}")
        self.cameras = list(self.caches[0].cameras if cameras is None else cameras)
        for c in self.caches:
            unknown = [cam for cam in self.cameras if cam not in c.cameras]
            if unknown:
                raise ValueError(f"UnitFeatures: cameras {unknown} are not in {c.path} (cached: {c.cameras})")
        self.drop_pixels = bool(drop_pixels)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 1:
            slice_len = getattr(self.units, "slice_len", None)
            if slice_len is not None:
                return self.forward(tensordict.reshape(-1, slice_len))
            return self.forward(tensordict.unsqueeze(0)).squeeze(0)
        if tensordict.ndim != 2:
            raise ValueError(f"UnitFeatures: expected windows [B, L], got batch size {list(tensordict.batch_size)}")
        B, L = tensordict.shape
        for key in (EPISODE_KEY, STEP_COUNT_KEY, STATE_KEY):
            if key not in tensordict.keys(True):
                raise KeyError(f"UnitFeatures: the window lacks {key!r} (a store window_buffer sample has it)")
        episode = tensordict.get(EPISODE_KEY).reshape(B * L)
        step = tensordict.get(STEP_COUNT_KEY).reshape(B * L)
        state = tensordict.get(STATE_KEY)
        if L > 2 / torch.finfo(state.dtype).eps:  # the largest integer the dtype holds exactly
            raise ValueError(f"UnitFeatures: windows of {L} steps do not fit exactly in a {state.dtype} state column")
        position = torch.arange(L, dtype=state.dtype, device=state.device).view(1, L, 1).expand(B, L, 1)
        window = tensordict.copy()  # the caller's sample keeps its own state
        window.set(STATE_KEY, torch.cat([state, position], -1))
        out = self.units(window)
        unit_state = out.get((UNIT, *_tuple(STATE_KEY)))
        out.set((UNIT, *_tuple(STATE_KEY)), unit_state[..., :-1].contiguous())
        rows = torch.arange(B, device=state.device).view(B, *([1] * (unit_state.ndim - 2)))
        flat = (rows * L + unit_state[..., -1].round().long()).cpu()  # [B, N, n] positions in the window
        source = torch.zeros(B, dtype=torch.long)
        if len(self.caches) > 1:
            if STORE_INDEX_KEY not in tensordict.keys():
                raise KeyError(f"UnitFeatures: {len(self.caches)} caches, but the windows lack {STORE_INDEX_KEY!r}")
            source = tensordict.get(STORE_INDEX_KEY).reshape(B, L)[:, 0].long().cpu()
            if source.min() < 0 or source.max() >= len(self.caches):
                raise IndexError(f"UnitFeatures: {STORE_INDEX_KEY!r} {source.unique().tolist()} but {len(self.caches)} caches")
        for cam in self.cameras:
            tokens = torch.empty(*flat.shape, *self.caches[0].tokens)
            for s in source.unique().tolist():
                mine = source == s
                tokens[mine] = self.caches[s].frames(cam, episode[flat[mine]], step[flat[mine]]).float()
            out.set((UNIT, "features", cam), tokens.to(state.device))
            if self.drop_pixels:
                key = (UNIT, *_tuple(CAMERA_KEYS[cam]))
                if key in out.keys(True):
                    del out[key]
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("UnitFeatures reads stored windows (replay buffer or plain TensorDict), not env steps")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def __repr__(self) -> str:
        names = [c.path.name for c in self.caches]
        return f"{type(self).__name__}(units={self.units!r}, caches={names}, cameras={self.cameras})"


def _tuple(key) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)
