"""CalvinReader on a tiny split folder written here in CALVIN's published layout.

Field list and shapes, from CALVIN's ``dataset/README.md`` (mees/calvin, "Data Structure")::

    episode_XXXXXXX.npz  rgb_static  (200, 200, 3) uint8     rgb_gripper (84, 84, 3) uint8
                         actions     (7,) float32  absolute tcp pos (3), euler (3), gripper (close = -1, open = 1)
                         rel_actions (7,) float32  relative, same gripper
                         robot_obs   (15,) float32 tcp pos (3), euler (3), gripper width (1),
                                                   arm joints (7), gripper action (1)
                         scene_obs   (24,) float32
    ep_start_end_ids.npy                [N, 2] first and last frame of each play episode
    lang_annotations/auto_lang_ann.npy  {"info": {"indx": [(start, end), ...]},
                                         "language": {"ann": [...], "task": [...], "emb": ...}}
"""

import pickle

import numpy as np
import pytest
import torch

from worldagen_rl.data._canonical import DataFormatError
from worldagen_rl.data.calvin import CalvinReader

WINDOWS = [(2, 5), (7, 9), (3, 4)]
ANN = ["push the button", "open the drawer", "lift the red block"]
TASKS = ["press_button", "open_drawer", "lift_red_block_table"]


def _write_split(root, frames=range(0, 12), skip_field=None, bad=None):
    rng = np.random.default_rng(1)
    truth = {}
    for i in frames:
        robot_obs = rng.normal(size=15).astype(np.float32)
        robot_obs[14] = rng.choice([-1.0, 1.0])
        rel = rng.uniform(-1, 1, 7).astype(np.float32)
        rel[6] = rng.choice([-1.0, 1.0])
        step = {
            "rgb_static": rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
            "rgb_tactile": np.zeros((160, 120, 6), np.uint8),
            "depth_static": np.zeros((200, 200), np.float32),
            "depth_gripper": np.zeros((84, 84), np.float32),
            "actions": rng.normal(size=7).astype(np.float32),
            "rel_actions": rel,
            "robot_obs": robot_obs,
            "scene_obs": rng.normal(size=24).astype(np.float32),
        }
        if bad is not None and bad[0] == i:
            step[bad[1]] = bad[2]
        if skip_field is not None and skip_field[0] == i:
            del step[skip_field[1]]
        np.savez(root / f"episode_{i:07d}.npz", **step)
        truth[i] = step
    np.save(root / "ep_start_end_ids.npy", np.array([[0, 5], [6, 11]]))
    (root / "lang_annotations").mkdir()
    np.save(
        root / "lang_annotations" / "auto_lang_ann.npy",
        {
            "info": {"indx": WINDOWS, "episodes": []},
            "language": {"ann": ANN, "task": TASKS, "emb": np.zeros((3, 1, 384), np.float32)},
        },
        allow_pickle=True,
    )
    return truth


def test_windows_are_episodes_with_every_array_in_place(tmp_path):
    truth = _write_split(tmp_path)
    reader = CalvinReader(tmp_path)
    assert len(reader) == 3 and reader.tasks == TASKS
    for (start, end), ann, ep in zip(WINDOWS, ANN, reader):
        frames = range(start, end + 1)  # both ends inclusive
        length = len(frames)
        assert ep.batch_size == (length,)
        image = ep["observation", "image"]
        assert image.dtype == torch.uint8 and image.shape == (length, 3, 200, 200)
        assert np.array_equal(image.numpy(), np.stack([truth[i]["rgb_static"] for i in frames]).transpose(0, 3, 1, 2))
        wrist = ep["observation", "wrist_image"]
        assert wrist.shape == (length, 3, 84, 84)
        assert np.array_equal(wrist.numpy(), np.stack([truth[i]["rgb_gripper"] for i in frames]).transpose(0, 3, 1, 2))
        robot_obs = np.stack([truth[i]["robot_obs"] for i in frames])
        state = ep["observation", "state"]
        assert state.dtype == torch.float32 and state.shape == (length, 7)
        np.testing.assert_array_equal(state[:, :6].numpy(), robot_obs[:, :6])
        # CALVIN: open = +1; ours: +1 closes
        np.testing.assert_array_equal(state[:, 6].numpy(), -robot_obs[:, 14])
        rel = np.stack([truth[i]["rel_actions"] for i in frames])
        np.testing.assert_array_equal(ep["action"][:, :6].numpy(), rel[:, :6])
        np.testing.assert_array_equal(ep["action"][:, 6].numpy(), -rel[:, 6])
        assert ep["language_instruction"] == [ann] * length
        assert ep["done"].squeeze(-1).tolist() == [False] * (length - 1) + [True]
        assert ep["step_count"].squeeze(-1).tolist() == list(range(length))


def test_absolute_actions(tmp_path):
    truth = _write_split(tmp_path)
    ep = CalvinReader(tmp_path, action_key="actions").read(CalvinReader(tmp_path).episode_ids()[1])
    absolute = np.stack([truth[i]["actions"] for i in range(7, 10)])
    np.testing.assert_array_equal(ep["action"][:, :6].numpy(), absolute[:, :6])


def test_missing_step_file_is_named(tmp_path):
    _write_split(tmp_path, frames=[i for i in range(12) if i != 8])
    reader = CalvinReader(tmp_path)
    with pytest.raises(DataFormatError, match="episode_0000008.npz"):
        reader.read(reader.episode_ids()[1])


def test_missing_field_is_named(tmp_path):
    _write_split(tmp_path, skip_field=(3, "robot_obs"))
    with pytest.raises(DataFormatError, match=r"episode_0000003.npz: missing field 'robot_obs'"):
        list(CalvinReader(tmp_path))


def test_wrong_shape_is_named(tmp_path):
    _write_split(tmp_path, bad=(4, "rgb_gripper", np.zeros((64, 64, 3), np.uint8)))
    with pytest.raises(DataFormatError, match=r"'rgb_gripper' has shape \(64, 64, 3\), expected \(84, 84, 3\)"):
        list(CalvinReader(tmp_path))


def test_bad_annotations(tmp_path):
    _write_split(tmp_path)
    np.save(tmp_path / "lang_annotations" / "auto_lang_ann.npy",
            {"info": {"indx": [(4, 8)]}, "language": {"ann": ["x"], "task": ["y"]}}, allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"window \(4, 8\) does not lie inside one episode"):
        CalvinReader(tmp_path)
    np.save(tmp_path / "lang_annotations" / "auto_lang_ann.npy", {"info": {"indx": [(0, 1)]}}, allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"missing field \['language'\]\['ann'\]"):
        CalvinReader(tmp_path)
    (tmp_path / "ep_start_end_ids.npy").unlink()
    with pytest.raises(DataFormatError, match="ep_start_end_ids.npy"):
        CalvinReader(tmp_path)


def test_scene_obs_as_vector(tmp_path):
    truth = _write_split(tmp_path)
    ep = CalvinReader(tmp_path, vector=True).read(CalvinReader(tmp_path).episode_ids()[2])
    vector = ep["observation", "vector"]
    assert vector.dtype == torch.float32 and vector.shape == (2, 24)
    np.testing.assert_array_equal(vector.numpy(), np.stack([truth[i]["scene_obs"] for i in (3, 4)]))
    assert ("observation", "vector") not in next(iter(CalvinReader(tmp_path))).keys(True)


class _RunsACommand:
    """A pickle payload: unpickling it calls ``os.system``, which would write the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


class _WritesAFile:
    """A payload through ``builtins.exec``: no os import in the pickle, still code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


@pytest.mark.parametrize("payload", [_RunsACommand, _WritesAFile])
@pytest.mark.parametrize("where", ["top", "nested"])
def test_a_malicious_annotation_file_is_refused_and_does_not_run(tmp_path, capsys, payload, where):
    from worldagen_rl.cli import main

    src = tmp_path / "split"
    src.mkdir()
    _write_split(src)
    marker = tmp_path / "ran"
    bomb = payload(marker)
    annotations = bomb if where == "top" else {
        "info": {"indx": WINDOWS}, "language": {"ann": ANN, "task": [TASKS[0], bomb, TASKS[2]]}}
    path = src / "lang_annotations" / "auto_lang_ann.npy"
    np.save(path, np.array(annotations, dtype=object) if where == "top" else annotations, allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"auto_lang_ann.npy: refused: the pickle asks for (posix.system|builtins.exec)"):
        CalvinReader(src)
    assert not marker.exists()
    capsys.readouterr()
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "calvin"]) == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and str(path) in out and "refused" in out, out
    assert not marker.exists() and not (tmp_path / "store").exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_a_genuine_annotation_file_loads_whatever_its_pickle_protocol(tmp_path, protocol):
    """CALVIN's layout (numpy ints in the windows, a float32 embedding, numpy strings) under every pickle protocol."""
    _write_split(tmp_path)
    annotations = {
        "info": {"indx": [(np.int64(s), np.int64(e)) for s, e in WINDOWS], "episodes": []},
        "language": {"ann": [np.str_(a) for a in ANN], "task": TASKS,
                     "emb": np.arange(3 * 384, dtype=np.float32).reshape(3, 1, 384)},
    }
    array = np.array(annotations, dtype=object)
    with open(tmp_path / "lang_annotations" / "auto_lang_ann.npy", "wb") as f:  # np.save's layout, any protocol
        np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(array))
        pickle.dump(array, f, protocol=protocol)
    reader = CalvinReader(tmp_path)
    assert reader.windows == WINDOWS and reader.instructions == ANN and reader.tasks == TASKS


def test_a_truncated_annotation_file_is_named(tmp_path):
    _write_split(tmp_path)
    path = tmp_path / "lang_annotations" / "auto_lang_ann.npy"
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(DataFormatError, match=r"auto_lang_ann.npy: not a readable .npy file"):
        CalvinReader(tmp_path)


@pytest.mark.parametrize("torn", ["episode_0000003.npz", "ep_start_end_ids.npy"])
def test_a_truncated_split_file_is_one_line_exit_2_naming_it(tmp_path, capsys, torn):
    from worldagen_rl.cli import main

    src = tmp_path / "split"
    src.mkdir()
    _write_split(src)
    path = src / torn
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "calvin"]) == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and out.startswith(f"worldagen: DataFormatError: {path}: not a readable"), out
    assert not (tmp_path / "store").exists()
