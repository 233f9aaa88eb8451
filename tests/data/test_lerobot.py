"""LeRobotReader on a tiny LeRobotDataset v3.0 written here from the published layout.

Layout, from huggingface/lerobot (``CODEBASE_VERSION = "v3.0"``):

- ``src/lerobot/datasets/utils.py``: ``INFO_PATH = "meta/info.json"``,
  ``DEFAULT_TASKS_PATH = "meta/tasks.parquet"``,
  ``DEFAULT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"``,
  ``DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"``,
  ``DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"``,
  ``DEFAULT_FEATURES`` (timestamp float32, frame_index, episode_index, index,
  task_index int64) and ``create_empty_dataset_info`` (the info.json fields);
  camera features are ``observation.images.<name>`` with
  ``names = ["height", "width", "channels"]``.
- ``src/lerobot/datasets/dataset_metadata.py``: ``save_episode_tasks`` (a
  pandas frame ``{"task_index"}`` indexed by ``"task"``) and
  ``_save_episode_metadata`` (episode rows with ``dataset_from_index``,
  ``dataset_to_index``, ``data/chunk_index``, ``data/file_index``,
  ``meta/episodes/chunk_index``, ``meta/episodes/file_index``);
  ``lerobot_dataset.py`` ``_save_episode_video``: ``videos/<key>/chunk_index``,
  ``file_index``, ``from_timestamp``, ``to_timestamp`` (episodes back to back in one mp4).
"""

import json

import numpy as np
import pytest
import torch

pa = pytest.importorskip("pyarrow", reason="pyarrow must import (with numpy<2 it needs pyarrow<26)")
import imageio_ffmpeg  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from worldagen_rl.data._canonical import DataFormatError, make_episode  # noqa: E402
from worldagen_rl.data.lerobot import LeRobotReader, write_lerobot  # noqa: E402

FPS = 10
TASKS = ["put the bowl on the plate", "open the drawer"]
CAMS = {"observation.images.image": (16, 12), "observation.images.wrist_image": (8, 8)}


def _mp4(path, frames):
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(
        str(path), (w, h), fps=FPS, codec="libx264rgb", pix_fmt_in="rgb24", pix_fmt_out="rgb24",
        output_params=["-qp", "0"], macro_block_size=1, quality=None,
    )
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def _write_dataset(root, lengths=(4, 3, 5), files=(0, 0, 1), task_of=(0, 1, 0), drop_column=None, state_dim=7,
                   cams=None):
    """Episodes ``lengths``; episode i lives in data/video file ``files[i]``; ``cams``: {feature: (h, w)}."""
    CAMS = cams or globals()["CAMS"]  # noqa: N806
    rng = np.random.default_rng(3)
    truth, frames_by_file, rows_by_file, episode_rows = [], {}, {}, []
    index = 0
    video_offset = {}
    for ep, (length, file_index, task) in enumerate(zip(lengths, files, task_of)):
        cams = {k: rng.integers(0, 256, (length, *hw, 3), dtype=np.uint8) for k, hw in CAMS.items()}
        state = rng.normal(size=(length, state_dim)).astype(np.float32)
        action = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
        reward = np.zeros(length, np.float32)
        reward[-1] = 1.0
        done = np.zeros(length, bool)
        done[-1] = True
        truth.append(dict(cams=cams, state=state, action=action, reward=reward, done=done, task=TASKS[task]))
        frames = rows_by_file.setdefault(file_index, [])
        for t in range(length):
            frames.append({
                "observation.state": state[t].tolist(), "action": action[t].tolist(),
                "next.reward": float(reward[t]), "next.done": bool(done[t]),
                "timestamp": t / FPS, "frame_index": t, "episode_index": ep, "index": index + t, "task_index": task,
            })
        row = {"episode_index": ep, "tasks": [TASKS[task]], "length": length,
               "data/chunk_index": 0, "data/file_index": file_index,
               "dataset_from_index": index, "dataset_to_index": index + length,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for key, value in cams.items():
            start = video_offset.get((key, file_index), 0)
            row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                        f"videos/{key}/from_timestamp": start / FPS,
                        f"videos/{key}/to_timestamp": (start + length) / FPS})
            video_offset[(key, file_index)] = start + length
            frames_by_file.setdefault((key, file_index), []).append(value)
        episode_rows.append(row)
        index += length
    for file_index, rows in rows_by_file.items():
        table = pa.Table.from_pylist(rows)
        table = table.set_column(
            0, "observation.state",
            pa.FixedSizeListArray.from_arrays(pa.array(np.array([r["observation.state"] for r in rows]).reshape(-1), pa.float32()), state_dim),
        )
        table = table.set_column(
            1, "action", pa.FixedSizeListArray.from_arrays(pa.array(np.array([r["action"] for r in rows]).reshape(-1), pa.float32()), 7)
        )
        if drop_column:
            table = table.drop_columns([drop_column])
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
    for (key, file_index), parts in frames_by_file.items():
        _mp4(root / f"videos/{key}/chunk-000/file-{file_index:03d}.mp4", np.concatenate(parts))
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(TASKS, name="task")).to_parquet(root / "meta/tasks.parquet")
    features = {
        **{k: {"dtype": "video", "shape": [*hw, 3], "names": ["height", "width", "channels"]} for k, hw in CAMS.items()},
        "observation.state": {"dtype": "float32", "shape": [7], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {"codebase_version": "v3.0", "robot_type": "panda", "total_episodes": len(lengths),
            "total_frames": index, "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500, "fps": FPS, "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return truth


def test_every_column_lands_under_its_key(tmp_path):
    truth = _write_dataset(tmp_path)
    reader = LeRobotReader(tmp_path)
    assert reader.camera_map == {"observation.images.image": "image", "observation.images.wrist_image": "wrist_image"}
    episodes = list(reader)
    assert [ep.batch_size[0] for ep in episodes] == [4, 3, 5]
    for ep, src in zip(episodes, truth):
        length = len(src["action"])
        image = ep["observation", "image"]
        assert image.dtype == torch.uint8 and image.shape == (length, 3, 16, 12)
        # frames of the right episode, though episodes share one mp4 (from_timestamp offsets)
        assert np.array_equal(image.numpy(), src["cams"]["observation.images.image"].transpose(0, 3, 1, 2))
        wrist = src["cams"]["observation.images.wrist_image"].transpose(0, 3, 1, 2)
        assert np.array_equal(ep["observation", "wrist_image"].numpy(), wrist)
        assert ep["observation", "state"].dtype == torch.float32
        assert np.array_equal(ep["observation", "state"].numpy(), src["state"])
        assert np.array_equal(ep["action"].numpy(), src["action"])
        assert ep["language_instruction"] == [src["task"]] * length
        assert ep["reward"].squeeze(-1).tolist() == src["reward"].tolist()
        assert ep["done"].squeeze(-1).tolist() == src["done"].tolist()
        assert ep["step_count"].squeeze(-1).tolist() == list(range(length))
    meta = reader.metadata()
    assert meta.action_dim == 7 and meta.control_frequency_hz == FPS and meta.embodiment_id == "panda"


def test_missing_column_is_named(tmp_path):
    _write_dataset(tmp_path, drop_column="observation.state")
    with pytest.raises(DataFormatError, match=r"file-000.parquet: missing column 'observation.state'"):
        list(LeRobotReader(tmp_path))


def test_wrong_state_width_is_named(tmp_path):
    _write_dataset(tmp_path, state_dim=6)
    with pytest.raises(DataFormatError, match=r"'observation.state' holds 24 values for 4 frames, expected 7"):
        list(LeRobotReader(tmp_path))


def test_missing_video_and_meta(tmp_path):
    _write_dataset(tmp_path)
    (tmp_path / "videos/observation.images.wrist_image/chunk-000/file-001.mp4").unlink()
    reader = LeRobotReader(tmp_path)
    reader.read("000000")
    with pytest.raises(DataFormatError, match=r"missing video file .*wrist_image/chunk-000/file-001.mp4"):
        reader.read("000002")
    (tmp_path / "meta/tasks.parquet").unlink()
    with pytest.raises(DataFormatError, match=r"missing 'meta/tasks.parquet'"):
        LeRobotReader(tmp_path)
    with pytest.raises(DataFormatError, match=r"missing 'meta/info.json'"):
        LeRobotReader(tmp_path / "videos")


def test_old_version_is_refused(tmp_path):
    _write_dataset(tmp_path)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataFormatError, match="codebase_version 'v2.1'"):
        LeRobotReader(tmp_path)


def test_write_then_read_back_identically(tmp_path):
    rng = np.random.default_rng(5)
    episodes = []
    for length, text in ((3, "a"), (5, "b"), (2, "a")):
        success = np.zeros(length, bool)
        success[-1] = length != 5
        done = np.zeros(length, bool)
        done[-1] = True
        episodes.append(make_episode(
            image=rng.integers(0, 256, (length, 16, 12, 3), dtype=np.uint8),
            wrist_image=rng.integers(0, 256, (length, 8, 8, 3), dtype=np.uint8),
            state=rng.normal(size=(length, 7)), action=rng.uniform(-1, 1, (length, 7)),
            instruction=text, success=success, done=done,
        ))
    root = write_lerobot(episodes, tmp_path / "ds", fps=FPS, robot_type="panda")
    assert json.loads((root / "meta/info.json").read_text())["total_frames"] == 10
    # lerobot's own load_tasks reads the task strings from the index
    assert list(pd.read_parquet(root / "meta/tasks.parquet").index) == ["a", "b"]
    back = list(LeRobotReader(root))
    assert len(back) == 3
    for original, read in zip(episodes, back):
        assert (original == read).all(), "every tensor comes back bit for bit"
        assert read["language_instruction"] == original["language_instruction"]
    assert back[1]["truncated"][-1].item() and not back[1]["success"].any()
    with pytest.raises(FileExistsError):
        write_lerobot(episodes, root, fps=FPS)


def _solid_frames(length, episode, hw):
    """Frames of one colour each, distinct per (episode, step), that survive lossy coding."""
    values = 40 + 60 * episode + 12 * np.arange(length)
    return np.broadcast_to(values[:, None, None, None], (length, *hw, 3)).astype(np.uint8).copy()


def test_lossy_av1_video_as_lerobot_records_it(tmp_path):
    """LeRobot's default encoding (libsvtav1, yuv420p, keyframe every 2): frames close, episodes in place."""
    truth = _write_dataset(tmp_path)
    hw = CAMS["observation.images.image"]
    for file_index, episodes in ((0, (0, 1)), (1, (2,))):
        frames = np.concatenate([_solid_frames(len(truth[e]["action"]), e, hw) for e in episodes])
        path = tmp_path / f"videos/observation.images.image/chunk-000/file-{file_index:03d}.mp4"
        writer = imageio_ffmpeg.write_frames(
            str(path), (hw[1], hw[0]), fps=FPS, codec="libsvtav1", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            output_params=["-g", "2", "-crf", "30"], macro_block_size=1, quality=None,
        )
        writer.send(None)
        for frame in frames:
            writer.send(frame)
        writer.close()
    for e, ep in enumerate(LeRobotReader(tmp_path)):
        expected = 40 + 60 * e + 12 * np.arange(ep.batch_size[0])
        means = ep["observation", "image"].float().mean((1, 2, 3)).numpy()
        np.testing.assert_allclose(means, expected, atol=4)


def test_image_features_stored_in_parquet(tmp_path):
    """``dtype: "image"`` features: PNG bytes in the data parquet ({"bytes", "path"} structs, HF datasets' Image)."""
    import io

    from PIL import Image

    truth = _write_dataset(tmp_path)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["features"]["observation.images.wrist_image"]["dtype"] = "image"
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    for file_index, episodes in ((0, (0, 1)), (1, (2,))):
        path = tmp_path / f"data/chunk-000/file-{file_index:03d}.parquet"
        table = pq.read_table(path)
        cells = []
        for e in episodes:
            for frame in truth[e]["cams"]["observation.images.wrist_image"]:
                buffer = io.BytesIO()
                Image.fromarray(frame).save(buffer, format="PNG")
                cells.append({"bytes": buffer.getvalue(), "path": None})
        pq.write_table(table.append_column("observation.images.wrist_image", pa.array(cells)), path)
    for ep, src in zip(LeRobotReader(tmp_path), truth):
        wrist = src["cams"]["observation.images.wrist_image"].transpose(0, 3, 1, 2)
        assert np.array_equal(ep["observation", "wrist_image"].numpy(), wrist)


def test_any_reading_order_gives_the_same_frames(tmp_path):
    """The reader keeps a decoder open for in-order reads; out-of-order reads seek, with the same result."""
    truth = _write_dataset(tmp_path, lengths=(4, 3, 5, 2), files=(0, 0, 0, 1), task_of=(0, 1, 0, 1))
    reader = LeRobotReader(tmp_path)
    for index in (3, 1, 0, 1, 2, 0):
        ep = reader.read(f"{index:06d}")
        expected = truth[index]["cams"]["observation.images.image"].transpose(0, 3, 1, 2)
        assert np.array_equal(ep["observation", "image"].numpy(), expected), index
    reader.close()


def test_state_map_for_a_port_with_its_own_state(tmp_path):
    """A LIBERO port's 8-d state (eef pos 3, axis-angle 3, finger joints 2) mapped to our 7."""
    from worldagen_rl.data.libero import libero_state

    truth = _write_dataset(tmp_path, state_dim=8)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [8]
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    kept = next(iter(LeRobotReader(tmp_path)))
    assert kept["observation", "state"].shape == (4, 8)
    reader = LeRobotReader(tmp_path, state_map=lambda s: libero_state(s[:, :6], s[:, 6:8]))
    ep = next(iter(reader))
    src = truth[0]["state"]
    assert ep["observation", "state"].shape == (4, 7)
    np.testing.assert_allclose(ep["observation", "state"][:, :6].numpy(), src[:, :6])
    np.testing.assert_allclose(ep["observation", "state"][:, 6].numpy(),
                               np.clip(1 - 2 * (src[:, 6] - src[:, 7]) / 0.08, -1, 1), rtol=1e-5, atol=1e-6)
    bad = LeRobotReader(tmp_path, state_map=lambda s: s[0])
    with pytest.raises(DataFormatError, match=r"state_map\(observation.state\)"):
        next(iter(bad))


def test_a_lerobot_libero_port_through_the_convert_command(tmp_path, capsys):
    """LeRobot's LIBERO ports: cameras ``image`` and ``image2`` (the wrist), an 8-d state."""
    from worldagen_rl.cli import main
    from worldagen_rl.data.convert import StateMap
    from worldagen_rl.data.store import TrajectoryStore

    src = tmp_path / "src"
    cams = {"observation.images.image": (8, 8), "observation.images.image2": (8, 8)}
    truth = _write_dataset(src, lengths=(4,), files=(0,), task_of=(0,), state_dim=8, cams=cams)
    info = json.loads((src / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [8]
    (src / "meta/info.json").write_text(json.dumps(info))
    # by default the second camera (no "wrist" in its name) would be dropped: say so
    with pytest.warns(UserWarning, match=r"camera\(s\) \['observation.images.image2'\] left out"):
        LeRobotReader(src)
    with pytest.warns(UserWarning, match=r"state dimension\(s\) \[7\] of 'observation.state' \(8\) left out"):
        LeRobotReader(src, camera_map={"image": "image", "image2": "wrist_image"}, state_map=StateMap("0:7"))
    code = main(["convert", str(src), str(tmp_path / "store"), "--format", "lerobot",
                 "--camera-map", "image=image,image2=wrist_image", "--state-map", "libero", "--action-key", "action"])
    assert code == 0
    store = TrajectoryStore.open(tmp_path / "store")
    assert store.info["cameras"] == ["image", "wrist_image"] and store.schema["observation/state"]["shape"] == [7]
    ep = store.episode(0)
    want = truth[0]["cams"]["observation.images.image2"].transpose(0, 3, 1, 2)
    assert np.abs(ep["observation", "wrist_image"].numpy().astype(int) - want).max() <= 2  # lossless video, rgb
    np.testing.assert_allclose(ep["observation", "state"][:, :6].numpy(), truth[0]["state"][:, :6])
    capsys.readouterr()
    assert main(["convert", str(src), str(tmp_path / "s2"), "--format", "lerobot", "--camera-map", "image=left"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: --camera-map: 'image=left': expected SOURCE=image or SOURCE=wrist_image, pairs separated by commas")
    assert main(["convert", str(src), str(tmp_path / "s2"), "--format", "calvin", "--state-map", "libero"]) == 2
    assert "only lerobot takes a state map" in capsys.readouterr().out


def _torn(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _convert(src, dest, *extra):
    from worldagen_rl.cli import main

    return main(["convert", str(src), str(dest), "--format", "lerobot", *extra])


@pytest.mark.parametrize("torn, stored", [
    ("meta/info.json", 0),
    ("meta/tasks.parquet", 0),
    ("meta/episodes/chunk-000/file-000.parquet", 0),
    ("data/chunk-000/file-000.parquet", 0),
    ("videos/observation.images.image/chunk-000/file-000.mp4", 0),
    # episodes 0 and 1 lie in file 0: they are stored whole, as after a kill, for a rerun to go on from
    ("data/chunk-000/file-001.parquet", 2),
    ("videos/observation.images.wrist_image/chunk-000/file-001.mp4", 2),
])
def test_a_truncated_file_is_one_line_exit_2_naming_it(tmp_path, capsys, torn, stored):
    from worldagen_rl.data.store import TrajectoryStore

    src = tmp_path / "src"
    _write_dataset(src)
    _torn(src / torn, keep=0.5 if torn.endswith((".json", ".parquet")) else 0.05)
    capsys.readouterr()
    assert _convert(src, tmp_path / "store") == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and out.startswith("worldagen: DataFormatError: ") and str(src / torn) in out, out
    if stored:
        assert TrajectoryStore.open(tmp_path / "store").num_episodes == stored
    else:
        assert not (tmp_path / "store").exists(), "no half-made store is left behind"


@pytest.mark.parametrize("info, needle", [
    ([1, 2], "expected a JSON object"),
    ({"codebase_version": "v3.0", "fps": "ten", "features": {}, "data_path": "x"}, "'fps' must be a positive number"),
    ({"codebase_version": "v3.0", "fps": 10, "features": [], "data_path": "x"}, "'features' must map"),
])
def test_an_info_json_of_another_shape_names_the_field(tmp_path, info, needle):
    _write_dataset(tmp_path)
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataFormatError, match=needle):
        LeRobotReader(tmp_path)


@pytest.mark.parametrize("spec", ["0:9", "7", "fingers(3,12)"])
def test_a_state_map_beyond_the_state_is_refused_before_any_store(tmp_path, capsys, spec):
    _write_dataset(tmp_path / "src")
    capsys.readouterr()
    assert _convert(tmp_path / "src", tmp_path / "store", "--state-map", spec) == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and "meta/info.json: --state-map" in out and "'observation.state' has 7" in out, out
    assert not (tmp_path / "store").exists()


def _nan_state(src, file_index, row, column=1):
    path = src / f"data/chunk-000/file-{file_index:03d}.parquet"
    table = pq.read_table(path)
    state = np.array(table.column("observation.state").to_pylist(), np.float32)
    state[row, column] = np.nan
    pq.write_table(table.set_column(0, "observation.state", pa.FixedSizeListArray.from_arrays(
        pa.array(state.reshape(-1)), 7)), path)


@pytest.mark.parametrize("dest", ["new", "empty folder"])
def test_a_nan_state_in_the_first_episode_leaves_no_store(tmp_path, capsys, dest):
    src = tmp_path / "src"
    _write_dataset(src)
    _nan_state(src, 0, row=2)
    store = tmp_path / "store"
    if dest == "empty folder":
        store.mkdir()
    capsys.readouterr()
    assert _convert(src, store) == 2
    out = capsys.readouterr().out.strip()
    assert out == f"worldagen: DataFormatError: {src}: episode '000000': observation/state is not finite at step 2 " \
                  "(column 1: nan); refused before it was stored"
    assert (dest == "empty folder") == store.exists() and not (store.exists() and any(store.iterdir()))


def test_a_nan_state_in_a_later_episode_keeps_the_earlier_ones_whole(tmp_path, capsys):
    from worldagen_rl.data.store import TrajectoryStore

    src = tmp_path / "src"
    _write_dataset(src)
    _nan_state(src, 1, row=3)  # episode 2, the only one of file 1
    capsys.readouterr()
    assert _convert(src, tmp_path / "store") == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and "episode '000002': observation/state is not finite at step 3" in out, out
    store = TrajectoryStore.open(tmp_path / "store")
    assert store.num_episodes == 2 and store.verify()


def test_a_resume_with_another_mapping_is_refused(tmp_path, capsys, monkeypatch):
    """One store, one mapping: a resume with another --state-map (or camera map) would mix two."""
    from worldagen_rl.data.convert import StateMap, convert
    from worldagen_rl.data.store import TrajectoryStore

    src = tmp_path / "src"
    _write_dataset(src, state_dim=8)
    info = json.loads((src / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [8]
    (src / "meta/info.json").write_text(json.dumps(info))
    reads = []
    original = LeRobotReader.read

    def interrupted(self, episode_id):
        reads.append(episode_id)
        if len(reads) == 2:
            raise KeyboardInterrupt
        return original(self, episode_id)

    monkeypatch.setattr(LeRobotReader, "read", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _convert(src, tmp_path / "store", "--state-map", "libero")
    monkeypatch.setattr(LeRobotReader, "read", original)
    store = TrajectoryStore.open(tmp_path / "store")
    assert store.num_episodes == 1
    assert store.info["extra"]["source"]["mapping"]["state_map"] == "0:6,fingers(6,7)"
    for extra, said in ((["--state-map", "0:7"], "--state-map: stored '0:6,fingers(6,7)', asked '0:7'"),
                        ([], "--state-map: stored '0:6,fingers(6,7)', asked None"),
                        (["--state-map", "libero", "--camera-map", "wrist_image=image"], "--camera-map: stored")):
        capsys.readouterr()
        assert _convert(src, tmp_path / "store", *extra) == 2
        out = capsys.readouterr().out.strip()
        assert len(out.splitlines()) == 1 and "converted with another mapping" in out and said in out, out
        assert TrajectoryStore.open(tmp_path / "store").num_episodes == 1, "nothing added"
    # the same map spelled otherwise is the same map
    assert _convert(src, tmp_path / "store", "--state-map", "0:3,3:6,fingers(6,7)") == 0
    assert convert(src, "lerobot", tmp_path / "store", progress=False, state_map=StateMap("libero")).num_episodes == 3
