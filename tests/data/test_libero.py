"""LiberoDemoReader on tiny files written here in LIBERO's published layout.

Field list and shapes, from LIBERO's own writer
(Lifelong-Robot-Learning/LIBERO, ``scripts/create_dataset.py``)::

    data.attrs["problem_info"]            json.dumps(problem_info) with "language_instruction"
    data.attrs["macros_image_convention"] robosuite.macros.IMAGE_CONVENTION ("opengl" by default)
    data/demo_{i}/actions                 [T, 7]
    data/demo_{i}/obs/agentview_rgb       [T, 128, 128, 3] uint8
    data/demo_{i}/obs/eye_in_hand_rgb     [T, 128, 128, 3] uint8
    data/demo_{i}/obs/ee_states           [T, 6]  hstack(robot0_eef_pos, quat2axisangle(robot0_eef_quat))
    data/demo_{i}/obs/gripper_states      [T, 2]  robot0_gripper_qpos
    data/demo_{i}/obs/joint_states        [T, 7]
    data/demo_{i}/rewards, dones          [T] uint8, 1 on the last step only

The flip follows OpenVLA's ``experiments/robot/libero/libero_utils.py``
(``get_libero_image``: ``img = img[::-1, ::-1]``).
"""

import json

import h5py
import numpy as np
import pytest
import torch

from worldagen_rl.data._canonical import DataFormatError
from worldagen_rl.data.libero import LiberoDemoReader, instruction_from_filename

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def _write(path, lengths, *, problem_info=True, convention="opengl", drop=None, bad=None, hw=(16, 12)):
    rng = np.random.default_rng(0)
    truth = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if problem_info:
            data.attrs["problem_info"] = json.dumps(
                {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
                 "language_instruction": INSTRUCTION}
            )
        if convention is not None:
            data.attrs["macros_image_convention"] = convention
        for i, length in enumerate(lengths):
            fields = {
                "actions": rng.uniform(-1, 1, (length, 7)),
                "obs/agentview_rgb": rng.integers(0, 256, (length, *hw, 3), dtype=np.uint8),
                "obs/eye_in_hand_rgb": rng.integers(0, 256, (length, 8, 10, 3), dtype=np.uint8),
                "obs/ee_states": rng.normal(size=(length, 6)),
                "obs/gripper_states": np.stack(
                    [rng.uniform(0, 0.04, length), -rng.uniform(0, 0.04, length)], -1
                ),
                "obs/joint_states": rng.normal(size=(length, 7)),
                "rewards": np.eye(length, dtype=np.uint8)[-1],
                "dones": np.eye(length, dtype=np.uint8)[-1],
            }
            if bad is not None and bad[0] == i:
                fields[bad[1]] = bad[2]
            for key, value in fields.items():
                if drop == (i, key):
                    continue
                data.create_dataset(f"demo_{i}/{key}", data=value)
            truth.append(fields)
    return truth


def test_every_array_lands_under_its_key(tmp_path):
    path = tmp_path / "pick_up_the_black_bowl_demo.hdf5"
    truth = _write(path, [5, 3])
    reader = LiberoDemoReader(path)
    episodes = list(reader)
    assert len(reader) == 2 and [ep.batch_size[0] for ep in episodes] == [5, 3]
    for ep, src in zip(episodes, truth):
        image = ep["observation", "image"]
        assert image.dtype == torch.uint8 and image.shape == (len(src["actions"]), 3, 16, 12)
        # right way up: rotated by 180 degrees, channels first
        expected = np.ascontiguousarray(src["obs/agentview_rgb"][:, ::-1, ::-1]).transpose(0, 3, 1, 2)
        assert np.array_equal(image.numpy(), expected)
        wrist = src["obs/eye_in_hand_rgb"][:, ::-1, ::-1].transpose(0, 3, 1, 2)
        assert np.array_equal(ep["observation", "wrist_image"].numpy(), wrist)
        state = ep["observation", "state"]
        assert state.dtype == torch.float32 and state.shape == (len(src["actions"]), 7)
        np.testing.assert_allclose(state[:, :6].numpy(), src["obs/ee_states"], rtol=1e-6)
        # gripper from the finger opening (0 .. 0.08 m): +1 closed, -1 open, as the gripper action
        width = src["obs/gripper_states"][:, 0] - src["obs/gripper_states"][:, 1]
        np.testing.assert_allclose(state[:, 6].numpy(), 1 - 2 * width / 0.08, rtol=1e-5, atol=1e-6)
        assert ((state[:, 6] >= -1) & (state[:, 6] <= 1)).all()
        assert ep["action"].dtype == torch.float32
        np.testing.assert_allclose(ep["action"].numpy(), src["actions"], rtol=1e-6)
        assert ep["language_instruction"] == [INSTRUCTION] * len(src["actions"])
        # episode boundary: only the last step ends the episode, in success
        for key in ("done", "terminated", "success"):
            assert ep[key].shape == (len(src["actions"]), 1) and ep[key].dtype == torch.bool
            assert ep[key].squeeze(-1).tolist() == [False] * (len(src["actions"]) - 1) + [True]
        assert not ep["truncated"].any()
        assert ep["reward"].squeeze(-1).tolist() == src["rewards"].astype(float).tolist()
        assert ep["step_count"].squeeze(-1).tolist() == list(range(len(src["actions"])))


def test_folder_of_files_and_demo_order(tmp_path):
    _write(tmp_path / "open_the_top_drawer_demo.hdf5", [2] * 11, problem_info=False)
    _write(tmp_path / "close_it_demo.hdf5", [4], problem_info=False)
    reader = LiberoDemoReader(tmp_path)
    ids = reader.episode_ids()
    assert ids[0] == "close_it_demo.hdf5:demo_0"
    # demo_10 comes after demo_9, not after demo_1
    assert ids[1:] == [f"open_the_top_drawer_demo.hdf5:demo_{i}" for i in range(11)]
    assert reader.read(ids[-1])["language_instruction"][0] == "open the top drawer"


def test_opencv_and_opengl_files_give_the_same_frames(tmp_path):
    # robosuite renders opengl frames upside down and saves opencv ones as frame[::-1] (a vertical flip only)
    opengl, opencv, bare = tmp_path / "a_demo.hdf5", tmp_path / "b_demo.hdf5", tmp_path / "c_demo.hdf5"
    truth = _write(opengl, [3], convention="opengl")
    _write(bare, [3], convention=None)
    _write(opencv, [3], convention="opencv")
    with h5py.File(opencv, "r+") as f:
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            data = f[f"data/demo_0/obs/{key}"]
            data[...] = truth[0][f"obs/{key}"][:, ::-1]
    episodes = [next(iter(LiberoDemoReader(p))) for p in (opengl, opencv, bare)]
    for key, field in ((("observation", "image"), "agentview_rgb"), (("observation", "wrist_image"), "eye_in_hand_rgb")):
        # right way up: the 180 degree turn OpenVLA and TorchRL's LiberoEnv apply to opengl renders
        want = truth[0][f"obs/{field}"][:, ::-1, ::-1].transpose(0, 3, 1, 2)
        for ep in episodes:
            assert np.array_equal(ep[key].numpy(), want), key
    # the reader's argument overrides the file's attribute
    forced = next(iter(LiberoDemoReader(opengl, convention="opencv")))
    assert np.array_equal(forced["observation", "image"].numpy(),
                          truth[0]["obs/agentview_rgb"][:, :, ::-1].transpose(0, 3, 1, 2))


def test_an_unknown_image_convention_is_named(tmp_path):
    path = tmp_path / "x_demo.hdf5"
    _write(path, [2], convention="directx")
    with pytest.raises(DataFormatError, match=r"x_demo.hdf5: attribute data.macros_image_convention is 'directx', "
                                              r"expected one of \('opengl', 'opencv'\)"):
        next(iter(LiberoDemoReader(path)))
    with pytest.raises(ValueError, match="convention: expected one of"):
        LiberoDemoReader(path, convention="upside")


def test_instruction_from_filename_drops_scene_prefix():
    assert instruction_from_filename("KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer_demo.hdf5") == (
        "put the butter at the back in the top drawer"
    )
    assert instruction_from_filename("turn_on_the_stove_demo.hdf5") == "turn on the stove"


def test_missing_field_is_named(tmp_path):
    path = tmp_path / "x_demo.hdf5"
    _write(path, [3, 3], drop=(1, "obs/gripper_states"))
    reader = LiberoDemoReader(path)
    reader.read("x_demo.hdf5:demo_0")
    with pytest.raises(DataFormatError, match=r"data/demo_1/obs/gripper_states"):
        reader.read("x_demo.hdf5:demo_1")


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("obs/ee_states", np.zeros((3, 7)), r"'data/demo_0/obs/ee_states' has shape \(3, 7\), expected \(T, 6\)"),
        ("actions", np.zeros((3, 6)), r"'data/demo_0/actions' has shape \(3, 6\)"),
        ("obs/agentview_rgb", np.zeros((2, 16, 12, 3), np.uint8), r"'data/demo_0/obs/agentview_rgb' has 2 steps"),
        ("obs/eye_in_hand_rgb", np.zeros((3, 8, 10, 3), np.float32), r"eye_in_hand_rgb' has dtype float32"),
    ],
)
def test_wrong_shape_is_named(tmp_path, field, value, message):
    path = tmp_path / "x_demo.hdf5"
    _write(path, [3], bad=(0, field, value))
    with pytest.raises(DataFormatError, match=message):
        next(iter(LiberoDemoReader(path)))


def test_not_a_libero_file(tmp_path):
    with h5py.File(tmp_path / "y.hdf5", "w") as f:
        f["other"] = np.zeros(3)
    with pytest.raises(DataFormatError, match="missing group 'data'"):
        LiberoDemoReader(tmp_path / "y.hdf5").episode_ids()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LiberoDemoReader(tmp_path / "nope")


def test_a_camera_left_out_is_said_and_the_camera_map_picks_it(tmp_path):
    from worldagen_rl.data.convert import reader_options

    path = tmp_path / "x_demo.hdf5"
    truth = _write(path, [2, 2])
    with h5py.File(path, "r+") as f:
        for i in range(2):
            f[f"data/demo_{i}/obs/frontview_rgb"] = truth[i]["obs/agentview_rgb"]
    with pytest.warns(UserWarning, match=r"camera\(s\) \['frontview_rgb'\] left out") as caught:
        list(LiberoDemoReader(path))
    assert len(caught) == 1, "said once per reader, not once per episode"
    options = reader_options("libero", camera_map="frontview_rgb=image")
    assert options == {"camera": "frontview_rgb", "wrist_camera": None}
    with pytest.warns(UserWarning, match=r"\['agentview_rgb', 'eye_in_hand_rgb'\] left out"):
        ep = next(iter(LiberoDemoReader(path, **options)))
    assert "wrist_image" not in ep["observation"].keys()


@pytest.mark.parametrize("keep", [0.1, 0.8])
def test_a_truncated_file_is_one_line_exit_2_naming_it(tmp_path, capsys, keep):
    from worldagen_rl.cli import main

    src = tmp_path / "libero_goal"
    src.mkdir()
    _write(src / "open_the_drawer_demo.hdf5", [40, 40], hw=(64, 64))
    path = src / "open_the_drawer_demo.hdf5"
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * keep)])
    assert main(["convert", str(src), str(tmp_path / "store"), "--format", "libero"]) == 2
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and out.startswith(f"worldagen: DataFormatError: {path}: "), out
    assert not (tmp_path / "store").exists()
