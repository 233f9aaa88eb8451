"""convert(): published layouts into our store (statistics, resume, resizing), and export to LeRobot.

The source files are written here from the published field lists: LIBERO's
``scripts/create_dataset.py`` (Lifelong-Robot-Learning/LIBERO: ``data/demo_i/actions``,
``obs/agentview_rgb``, ``obs/eye_in_hand_rgb``, ``obs/ee_states``, ``obs/gripper_states``,
``data.attrs["problem_info"]``) and CALVIN's ``dataset/README.md`` (mees/calvin:
``episode_XXXXXXX.npz`` with ``rgb_static`` 200x200x3, ``rgb_gripper`` 84x84x3,
``robot_obs`` 15, ``rel_actions`` 7; ``ep_start_end_ids.npy``;
``lang_annotations/auto_lang_ann.npy``).
"""

import json

import h5py
import numpy as np
import pytest
import torch

from worldagen_rl.data.convert import convert, export_lerobot
from worldagen_rl.data.libero import LiberoDemoReader
from worldagen_rl.data.store import StoreError, TrajectoryStore

COMPARED = [
    ("observation", "image"), ("observation", "wrist_image"), ("observation", "state"), "action",
    "reward", "done", "terminated", "truncated", "success", "step_count",
]


def _libero(path, lengths, instruction="put the bowl on the plate", seed=0):
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        for i, T in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            g["actions"] = rng.uniform(-1, 1, (T, 7))
            g["obs/agentview_rgb"] = rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8)
            g["obs/eye_in_hand_rgb"] = rng.integers(0, 256, (T, 16, 16, 3), dtype=np.uint8)
            g["obs/ee_states"] = rng.normal(size=(T, 6))
            g["obs/gripper_states"] = np.stack([rng.uniform(0, 0.04, T), -rng.uniform(0, 0.04, T)], -1)
            g["obs/joint_states"] = rng.normal(size=(T, 7))


def _same(a, b):
    for key in COMPARED:
        if key in a.keys(True) or key in b.keys(True):
            assert torch.equal(torch.as_tensor(a.get(key)), torch.as_tensor(b.get(key))), key
    assert list(a["language_instruction"]) == list(b["language_instruction"])


@pytest.fixture
def libero_dir(tmp_path):
    src = tmp_path / "libero_spatial"
    src.mkdir()
    _libero(src / "pick_up_the_bowl_demo.hdf5", [6, 4, 5], "pick up the bowl")
    _libero(src / "open_the_drawer_demo.hdf5", [3, 7], "open the drawer", seed=1)
    return src


def test_libero_into_store_with_statistics(libero_dir, tmp_path):
    store = convert(libero_dir, "libero", tmp_path / "store", progress=False)
    reader = LiberoDemoReader(libero_dir)
    assert store.num_episodes == 5 and store.episode_lengths == [3, 7, 6, 4, 5]
    assert store.info["env"] == "libero/libero_spatial"
    assert store.info["extra"]["source"]["episode_ids"] == reader.episode_ids()
    for stored, original in zip(store.episodes(), reader):
        _same(stored, original)
    states = torch.cat([ep["observation", "state"] for ep in reader])
    meta = json.loads((tmp_path / "store" / "meta.json").read_text())
    assert "observation/state" in meta["stats"] and "action" in meta["stats"]
    stats = store.stats["observation/state"]
    torch.testing.assert_close(stats["min"], states.min(0).values)
    torch.testing.assert_close(stats["mean"], states.mean(0), rtol=1e-5, atol=1e-6)
    assert store.metadata.action_dim == 7 and store.metadata.gripper_mode == "binary"


def test_resume_after_an_interruption(libero_dir, tmp_path, monkeypatch):
    reads = []
    original = LiberoDemoReader.read

    def failing(self, episode_id):
        reads.append(episode_id)
        if len(reads) == 3:
            raise KeyboardInterrupt
        return original(self, episode_id)

    monkeypatch.setattr(LiberoDemoReader, "read", failing)
    with pytest.raises(KeyboardInterrupt):
        convert(libero_dir, "libero", tmp_path / "store", progress=False)
    assert TrajectoryStore.open(tmp_path / "store").num_episodes == 2
    monkeypatch.setattr(LiberoDemoReader, "read", original)

    counted = []
    monkeypatch.setattr(LiberoDemoReader, "read", lambda self, i: counted.append(i) or original(self, i))
    resumed = convert(libero_dir, "libero", tmp_path / "store", progress=False)
    assert len(counted) == 3, "the two stored episodes are not read again"
    fresh = convert(libero_dir, "libero", tmp_path / "fresh", progress=False)
    assert resumed.episode_lengths == fresh.episode_lengths
    for a, b in zip(resumed.episodes(), fresh.episodes()):
        _same(a, b)
    # a finished conversion resumes to a no-op
    assert convert(libero_dir, "libero", tmp_path / "store", progress=False).num_episodes == 5


def test_resume_refuses_another_source(libero_dir, tmp_path):
    convert(libero_dir, "libero", tmp_path / "store", progress=False)
    other = tmp_path / "other"
    other.mkdir()
    _libero(other / "stack_the_cups_demo.hdf5", [4])
    with pytest.raises(StoreError, match="another source"):
        convert(other, "libero", tmp_path / "store", progress=False)
    with pytest.raises(StoreError, match="already a store"):
        convert(libero_dir, "libero", tmp_path / "store", progress=False, resume=False)


def test_image_size(libero_dir, tmp_path):
    store = convert(libero_dir, "libero", tmp_path / "store", progress=False, image_size=8)
    ep = store.episode(0)
    assert ep["observation", "image"].shape[1:] == (3, 8, 8) and ep["observation", "wrist_image"].dtype == torch.uint8
    assert store.info["image_size"] == [8, 8]
    with pytest.raises(StoreError, match=r"holds images of size \[8, 8\]"):
        convert(libero_dir, "libero", tmp_path / "store", progress=False, image_size=16)


def test_files_of_another_size_follow_the_first(tmp_path):
    src = tmp_path / "mixed"
    src.mkdir()
    _libero(src / "a_first_demo.hdf5", [3])
    with h5py.File(src / "b_bigger_demo.hdf5", "w") as f:
        g = f.create_group("data/demo_0")
        g["actions"] = np.zeros((2, 7))
        g["obs/agentview_rgb"] = np.full((2, 32, 32, 3), 90, np.uint8)
        g["obs/eye_in_hand_rgb"] = np.full((2, 32, 32, 3), 90, np.uint8)
        g["obs/ee_states"] = np.zeros((2, 6))
        g["obs/gripper_states"] = np.zeros((2, 2))
    store = convert(src, "libero", tmp_path / "store", progress=False)
    assert store.info["image_size"] == [16, 16]
    resized = store.episode(1)["observation", "image"]
    assert resized.shape == (2, 3, 16, 16) and (resized == 90).all()


def _calvin(root):
    rng = np.random.default_rng(2)
    for i in range(6):
        np.savez(root / f"episode_{i:07d}.npz",
                 rgb_static=rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                 rgb_gripper=rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
                 robot_obs=rng.normal(size=15).astype(np.float32),
                 rel_actions=rng.uniform(-1, 1, 7).astype(np.float32),
                 actions=rng.normal(size=7).astype(np.float32))
    np.save(root / "ep_start_end_ids.npy", np.array([[0, 5]]))
    (root / "lang_annotations").mkdir()
    np.save(root / "lang_annotations" / "auto_lang_ann.npy",
            {"info": {"indx": [(0, 3), (2, 5)]},
             "language": {"ann": ["open the drawer", "push the blue block"], "task": ["open_drawer", "push_blue"]}},
            allow_pickle=True)


def test_calvin_cameras_of_two_sizes_become_one(tmp_path):
    src = tmp_path / "task_D_D" / "training"
    src.mkdir(parents=True)
    _calvin(src)
    store = convert(src, "calvin", tmp_path / "store", progress=False)
    assert store.info["env"] == "calvin/task_D_D" and store.episode_lengths == [4, 4]
    ep = store.episode(1)
    assert ep["observation", "image"].shape[1:] == (3, 200, 200)
    assert ep["observation", "wrist_image"].shape[1:] == (3, 200, 200)
    assert ep["language_instruction"][0] == "push the blue block"
    small = convert(src, "calvin", tmp_path / "small", progress=False, image_size=32)
    assert small.episode(0)["observation", "wrist_image"].shape[1:] == (3, 32, 32)


def test_export_lerobot_reads_back_identically(libero_dir, tmp_path):
    pytest.importorskip("pyarrow", reason="pyarrow must import (with numpy<2 it needs pyarrow<26)")
    from worldagen_rl.data.lerobot import LeRobotReader

    store = convert(libero_dir, "libero", tmp_path / "store", progress=False)
    root = export_lerobot(store, tmp_path / "lerobot")
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20.0 and info["total_episodes"] == 5
    back = LeRobotReader(root)
    assert len(back) == store.num_episodes
    for stored, read in zip(store.episodes(), back):
        _same(stored, read)
    # and the way back in: a store made from the export equals the original
    again = convert(root, "lerobot", tmp_path / "again", progress=False)
    assert again.episode_lengths == store.episode_lengths
    for a, b in zip(again.episodes(), store.episodes()):
        _same(a, b)


def test_convert_then_train_one_step_with_the_tiny_preset(tmp_path):
    """A converted LIBERO store feeds the whole training path: window sampler, units, model, loss, step."""
    from worldagen_rl.models import WorldAgen, tiny
    from worldagen_rl.models.text import LearnedTextEncoder
    from worldagen_rl.objectives.loss import WorldAgenLoss
    from worldagen_rl.transforms.units import TrajectoryUnits, window_length

    torch.manual_seed(0)
    src = tmp_path / "libero_goal"
    src.mkdir()
    _libero(src / "open_the_middle_drawer_demo.hdf5", [24, 22], "open the middle drawer")
    _libero(src / "push_the_plate_demo.hdf5", [21], "push the plate to the front of the stove", seed=4)
    store = convert(src, "libero", tmp_path / "store", progress=False, image_size=64)

    encoder = LearnedTextEncoder(store.instructions)
    config = tiny(instruction_dim=encoder.dim)
    n, m, units = config.n, config.m, config.units
    length = window_length(n, m, units)
    windows = store.window_buffer(slice_len=length, batch_size=2).sample()
    batch = TrajectoryUnits(n, m, units)(windows)
    assert batch["unit"].batch_size == (2, units)
    strings = [s for row in batch["unit", "language_instruction"] for s in row]
    assert set(strings) <= set(store.instructions)
    batch["unit", "instruction_embedding"] = encoder(strings).reshape(2, units, -1)

    model = WorldAgen(config)
    loss = WorldAgenLoss(model)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=1e-3)
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    out = loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total) and {"loss_arm", "loss_gripper", "loss_obs"} <= set(out.keys())
    optimizer.zero_grad()
    total.backward()
    optimizer.step()
    moved = [k for k, v in model.named_parameters() if not torch.equal(v, before[k])]
    assert moved, "one optimiser step changes the weights"
    assert torch.isfinite(loss(batch)["loss_arm"])


def test_convert_then_pretrain_one_step(tmp_path):
    """The same through `worldagen pretrain`'s own loop (recipe defaults, tiny preset, one step)."""
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.acting.run_folder import latest_checkpoint
    from worldagen_rl.train.pretrain import pretrain

    src = tmp_path / "libero_object"
    src.mkdir()
    _libero(src / "pick_up_the_ketchup_demo.hdf5", [24, 22], "pick up the ketchup and place it in the basket")
    _libero(src / "pick_up_the_milk_demo.hdf5", [21], "pick up the milk and place it in the basket", seed=5)
    overrides = [f"out_dir={tmp_path}/run", f"data.store={tmp_path}/store", "model.preset=tiny",
                 "train.steps=1", "train.threads=1", "data.batch_size=2", "optim.warmup_steps=0"]
    cfg = load_recipe(None, overrides)
    convert(src, "libero", tmp_path / "store", progress=False, image_size=cfg.env.size)
    summary = pretrain(cfg, progress=False)
    assert summary["steps"] == 1
    assert {"loss_arm", "loss_gripper", "loss_obs"} <= set(summary["losses"])
    assert all(np.isfinite(v) for v in summary["losses"].values())
    assert latest_checkpoint(tmp_path / "run").name == "step-000001"


def test_a_resume_with_another_action_key_is_refused_and_the_same_goes_on(tmp_path, capsys, monkeypatch):
    from worldagen_rl.cli import main
    from worldagen_rl.data.calvin import CalvinReader

    src = tmp_path / "task_D_D" / "training"
    src.mkdir(parents=True)
    _calvin(src)
    original = CalvinReader.read
    calls = []

    def interrupted(self, episode_id):
        calls.append(episode_id)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(self, episode_id)

    monkeypatch.setattr(CalvinReader, "read", interrupted)
    with pytest.raises(KeyboardInterrupt):
        convert(src, "calvin", tmp_path / "store", progress=False, action_key="actions")
    monkeypatch.setattr(CalvinReader, "read", original)
    assert TrajectoryStore.open(tmp_path / "store").info["extra"]["source"]["mapping"] == {
        "action_key": "actions", "annotations": "lang_annotations/auto_lang_ann.npy", "vector": False}
    capsys.readouterr()
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "calvin"]) == 2
    out = capsys.readouterr().out.strip()
    assert out.endswith("holds 1 episodes converted with another mapping (--action-key: stored 'actions', asked "
                        "'rel_actions'); resume with the stored options, or convert into another folder"), out
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "calvin", "--action-key", "actions"]) == 0
    fresh = convert(src, "calvin", tmp_path / "fresh", progress=False, action_key="actions")
    for a, b in zip(TrajectoryStore.open(tmp_path / "store").episodes(), fresh.episodes()):
        _same(a, b)


def test_a_store_converted_before_mappings_were_recorded_resumes_with_a_notice(libero_dir, tmp_path, monkeypatch):
    reads = []
    original = LiberoDemoReader.read

    def interrupted(self, episode_id):
        reads.append(episode_id)
        if len(reads) == 3:
            raise KeyboardInterrupt
        return original(self, episode_id)

    monkeypatch.setattr(LiberoDemoReader, "read", interrupted)
    with pytest.raises(KeyboardInterrupt):
        convert(libero_dir, "libero", tmp_path / "store", progress=False)
    monkeypatch.setattr(LiberoDemoReader, "read", original)
    meta_path = tmp_path / "store" / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["extra"]["source"]["mapping"]  # as the toolkit wrote it before
    meta_path.write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="records no reader mapping") as said:
        store = convert(libero_dir, "libero", tmp_path / "store", progress=False)
    assert len(said) == 1 and len(str(said[0].message).splitlines()) == 1
    assert store.num_episodes == 5 and "mapping" not in store.info["extra"]["source"]


@pytest.mark.parametrize("where", ["first", "later"])
def test_a_nan_in_a_libero_state_is_one_line_and_leaves_no_empty_store(tmp_path, capsys, where):
    from worldagen_rl.cli import main

    src = tmp_path / "libero_goal"
    src.mkdir()
    _libero(src / "a_open_demo.hdf5", [4, 5])
    with h5py.File(src / "a_open_demo.hdf5", "a") as f:
        f[f"data/demo_{0 if where == 'first' else 1}/obs/ee_states"][2, 4] = np.inf
    capsys.readouterr()
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "libero"]) == 2
    out = capsys.readouterr().out.strip()
    demo = "demo_0" if where == "first" else "demo_1"
    assert out == (f"worldagen: DataFormatError: {src}: episode 'a_open_demo.hdf5:{demo}': observation/state is not "
                   "finite at step 2 (column 4: inf); refused before it was stored")
    if where == "first":
        assert not (tmp_path / "store").exists()
    else:
        assert TrajectoryStore.open(tmp_path / "store").num_episodes == 1


def test_resume_refusals_are_exit_2(libero_dir, tmp_path, capsys):
    from worldagen_rl.cli import main

    convert(libero_dir, "libero", tmp_path / "store", progress=False, image_size=8)
    other = tmp_path / "other"
    other.mkdir()
    _libero(other / "stack_the_cups_demo.hdf5", [4])
    for argv in (["convert", str(other), str(tmp_path / "store"), "--format", "libero"],
                 ["convert", str(libero_dir), str(tmp_path / "store"), "--format", "libero", "--image-size", "16"],
                 ["convert", str(libero_dir), str(tmp_path / "store"), "--format", "libero",
                  "--camera-map", "eye_in_hand_rgb=image"]):
        capsys.readouterr()
        assert main(argv) == 2
        assert len(capsys.readouterr().out.strip().splitlines()) == 1


def test_without_pyarrow_a_lerobot_conversion_says_which_extra_to_install(tmp_path, capsys, monkeypatch):
    import sys

    from worldagen_rl.cli import main

    src = tmp_path / "lerobot"
    (src / "meta").mkdir(parents=True)
    (src / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": 10, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "features": {"observation.images.image": {"dtype": "video", "shape": [8, 8, 3]},
                     "observation.state": {"dtype": "float32", "shape": [7]},
                     "action": {"dtype": "float32", "shape": [7]}}}))
    for name in ("pyarrow", "pyarrow.compute", "pyarrow.parquet"):
        monkeypatch.setitem(sys.modules, name, None)  # as after a plain `pip install -e .`
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "lerobot"]) == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and 'pip install -e ".[lerobot]"' in out and out.startswith("worldagen: "), out
    assert not (tmp_path / "store").exists()


def test_a_source_without_episodes_is_one_line(tmp_path, capsys):
    from worldagen_rl.cli import main

    src = tmp_path / "split"
    src.mkdir()
    np.save(src / "ep_start_end_ids.npy", np.array([[0, 5]]))
    (src / "lang_annotations").mkdir()
    np.save(src / "lang_annotations" / "auto_lang_ann.npy",
            {"info": {"indx": []}, "language": {"ann": [], "task": []}}, allow_pickle=True)
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "calvin"]) == 2
    assert capsys.readouterr().out.strip() == f"worldagen: DataFormatError: {src}: the calvin source holds no episode"
