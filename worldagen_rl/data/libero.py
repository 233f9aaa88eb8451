"""LIBERO demonstrations (HDF5, robomimic layout) as canonical episodes.

LIBERO ships one HDF5 file per task (``<task>_demo.hdf5``), written by its
``scripts/create_dataset.py`` (Lifelong-Robot-Learning/LIBERO)::

    data.attrs["problem_info"]            JSON, with "language_instruction"
    data.attrs["macros_image_convention"] "opengl" (upside down) or "opencv"
    data/demo_k/actions                   [T, 7]  OSC delta pose (6) + gripper (-1 open, +1 close)
    data/demo_k/obs/agentview_rgb         [T, H, W, 3] uint8
    data/demo_k/obs/eye_in_hand_rgb       [T, H, W, 3] uint8
    data/demo_k/obs/ee_states             [T, 6]  eef position (3) + axis-angle (3)
    data/demo_k/obs/gripper_states        [T, 2]  the two finger joint positions
    data/demo_k/obs/joint_states          [T, 7]
    data/demo_k/rewards, dones            [T]     (optional here)

The state is mapped to our 7 (:func:`libero_state`): ``ee_states`` (6) and a
gripper value from the finger opening ``w = gripper_states[:, 0] -
gripper_states[:, 1]`` (the Panda's left finger joint is positive, its right
one negative; ``w`` runs from 0 to 0.08 m): ``clip(1 - 2 w / 0.08, -1, 1)``,
+1 fully closed and -1 fully open, the convention of
:class:`~worldagen_rl.envs.robosuite_env.RobosuiteEnv` and of the gripper
action.

Frames are brought to one orientation, the one the toolkit's LIBERO env
acts in: LIBERO's renders use robosuite's OpenGL convention (first row at
the bottom), turned by 180 degrees (H and W flipped), as OpenVLA's
``experiments/robot/libero/libero_utils.py`` (``get_libero_image``:
``img[::-1, ::-1]``) and TorchRL's ``LiberoEnv`` (``flip_image=True``) do.
A file saved under robosuite's ``"opencv"`` convention (its
``data.attrs["macros_image_convention"]``) holds the OpenGL frames flipped
vertically only (robosuite renders ``[::-1]``), so its frames are flipped
horizontally only: both conventions give the same images. A file without
the attribute is taken as ``"opengl"`` (robosuite's default); the reader's
``convention`` argument overrides the attribute.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
from tensordict import TensorDict
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.data._canonical import DataFormatError, EpisodeReader, check_array, make_episode
from worldagen_rl.keys import IMAGE_KEY, PANDA_FINGER_RANGE, WRIST_IMAGE_KEY

__all__ = ["LiberoDemoReader", "gripper_from_fingers", "instruction_from_filename", "libero_state"]

#: robosuite's image conventions (``robosuite.macros.IMAGE_CONVENTION``)
CONVENTIONS = ("opengl", "opencv")
_SCENE_PREFIX = re.compile(r"^(?:[A-Z0-9]+_)*SCENE\d+_")


def instruction_from_filename(path: str | Path) -> str:
    """The task's instruction as LIBERO spells it in the demo file's name.

    LIBERO-90 and LIBERO-10 names start with an upper-case scene
    (``KITCHEN_SCENE3_``), which is not part of the instruction.

    Examples:
        >>> instruction_from_filename("pick_up_the_black_bowl_on_the_plate_demo.hdf5")
        'pick up the black bowl on the plate'
        >>> instruction_from_filename("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_in_the_basket_demo.hdf5")
        'put both the alphabet soup in the basket'
    """
    stem = Path(path).name
    for suffix in (".hdf5", ".h5"):
        stem = stem.removesuffix(suffix)
    stem = stem.removesuffix("_demo")
    stem = _SCENE_PREFIX.sub("", stem)
    return stem.replace("_", " ").strip()


def gripper_from_fingers(gripper_states: np.ndarray) -> np.ndarray:
    """The gripper value ``[..., 1]`` from the two finger joints ``[..., 2]``: +1 closed, -1 open.

    Examples:
        >>> gripper_from_fingers(np.array([[0.04, -0.04], [0.0, 0.0], [0.02, -0.02]])).ravel().tolist()
        [-1.0, 1.0, 0.0]
    """
    width = gripper_states[..., 0:1] - gripper_states[..., 1:2]
    return np.clip(1.0 - 2.0 * width / PANDA_FINGER_RANGE, -1.0, 1.0)


def libero_state(ee_states: np.ndarray, gripper_states: np.ndarray) -> np.ndarray:
    """Our 7-d state from LIBERO's ``ee_states`` (6) and ``gripper_states`` (2).

    Returns ``[..., 7]`` float32: eef position (3), axis-angle (3) as LIBERO
    recorded them, and :func:`gripper_from_fingers`.

    Examples:
        >>> libero_state(np.zeros((1, 6)), np.array([[0.04, -0.04]])).tolist()
        [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]]
    """
    return np.concatenate([ee_states, gripper_from_fingers(gripper_states)], axis=-1).astype(np.float32)


def _demo_order(name: str) -> tuple[int, str]:
    match = re.fullmatch(r"demo_(\d+)", name)
    return (int(match.group(1)) if match else 1 << 62, name)


def _open_hdf5(path: Path) -> h5py.File:
    """``h5py.File(path, "r")``; a torn or foreign file is a :class:`DataFormatError` naming it."""
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DataFormatError(f"{path}: not a readable HDF5 file ({err})") from None


class LiberoDemoReader(EpisodeReader):
    """Read LIBERO demonstration files (one file, or every ``*.hdf5`` under a folder).

    Files are opened with h5py only when an episode is read, and only that
    demo's arrays are loaded.

    Args:
        src: a LIBERO ``*_demo.hdf5`` file or a folder holding them (searched
            recursively, read in sorted order).

    Keyword Args:
        camera (str): the ``obs`` entry written to ``("observation", "image")``.
            Defaults to ``"agentview_rgb"``.
        wrist_camera (str, optional): the ``obs`` entry written to
            ``("observation", "wrist_image")``; ``None`` for none. Defaults to
            ``"eye_in_hand_rgb"``.
        convention (str, optional): the image convention the files were saved
            under, ``"opengl"`` or ``"opencv"`` (see the module docstring).
            ``None`` (default) reads each file's ``macros_image_convention``
            (``"opengl"`` where it has none).

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "open_the_top_drawer_demo.hdf5")
        >>> with h5py.File(path, "w") as f:
        ...     obs = f.create_group("data/demo_0/obs")
        ...     f["data/demo_0/actions"] = np.zeros((4, 7))
        ...     obs["agentview_rgb"] = np.zeros((4, 8, 8, 3), np.uint8)
        ...     obs["eye_in_hand_rgb"] = np.zeros((4, 8, 8, 3), np.uint8)
        ...     obs["ee_states"] = np.zeros((4, 6))
        ...     obs["gripper_states"] = np.zeros((4, 2))
        >>> reader = LiberoDemoReader(path)
        >>> reader.episode_ids()
        ['open_the_top_drawer_demo.hdf5:demo_0']
        >>> ep = next(iter(reader))
        >>> ep["observation", "state"].shape, ep["language_instruction"][0]
        (torch.Size([4, 7]), 'open the top drawer')
    """

    format = "libero"

    def __init__(
        self,
        src: str | Path,
        *,
        camera: str = "agentview_rgb",
        wrist_camera: str | None = "eye_in_hand_rgb",
        convention: str | None = None,
    ) -> None:
        if convention not in (None, *CONVENTIONS):
            raise ValueError(f"convention: expected one of {CONVENTIONS} or None, got {convention!r}")
        self.src = Path(src)
        if self.src.is_dir():
            self.files = sorted(p for p in self.src.rglob("*") if p.suffix in (".hdf5", ".h5"))
            self.root = self.src
        elif self.src.is_file():
            self.files = [self.src]
            self.root = self.src.parent
        else:
            raise FileNotFoundError(f"LIBERO source {str(self.src)!r} does not exist")
        if not self.files:
            raise DataFormatError(f"{self.src}: no LIBERO *.hdf5 demonstration file found")
        self.camera = camera
        self.wrist_camera = wrist_camera
        self.convention = convention
        self._warned = False  # about cameras left out: once per reader
        self._ids: list[str] | None = None

    def mapping(self) -> dict:
        """The cameras read and the image convention asked (``None``: read from each file)."""
        return {"camera": self.camera, "wrist_camera": self.wrist_camera, "convention": self.convention}

    def _name(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def episode_ids(self) -> list[str]:
        if self._ids is None:
            ids = []
            for path in self.files:
                with _open_hdf5(path) as f:
                    if "data" not in f:
                        raise DataFormatError(f"{path}: missing group 'data' (robomimic layout)")
                    demos = sorted(f["data"].keys(), key=_demo_order)
                ids.extend(f"{self._name(path)}:{demo}" for demo in demos)
            self._ids = ids
        return list(self._ids)

    def _instruction(self, path: Path, data: h5py.Group) -> str:
        info = data.attrs.get("problem_info")
        if info is not None:
            if isinstance(info, bytes):
                info = info.decode()
            try:
                text = json.loads(info).get("language_instruction")
            except (json.JSONDecodeError, AttributeError) as err:
                raise DataFormatError(
                    f"{path}: attribute data.problem_info is not a JSON object: {err}"
                ) from None
            if isinstance(text, (list, tuple)):
                text = " ".join(str(word) for word in text)
            if text:
                return str(text).strip()
        return instruction_from_filename(path)

    def _convention(self, path: Path, data: h5py.Group) -> str:
        if self.convention is not None:
            return self.convention
        convention = data.attrs.get("macros_image_convention", "opengl")
        if isinstance(convention, bytes):
            convention = convention.decode()
        if str(convention) not in CONVENTIONS:
            raise DataFormatError(f"{path}: attribute data.macros_image_convention is {convention!r}, "
                                  f"expected one of {CONVENTIONS} (or pass convention=)")
        return str(convention)

    def read(self, episode_id: str) -> TensorDict:
        name, _, demo = episode_id.rpartition(":")
        path = self.root / name
        with _open_hdf5(path) as f:
            data = f["data"]
            if demo not in data:
                raise KeyError(f"{path}: no demonstration {demo!r} in group 'data'")
            group = data[demo]
            where = str(path)

            def get(key: str):
                if key not in group:
                    raise DataFormatError(f"{where}: missing field 'data/{demo}/{key}'")
                try:
                    return group[key][()]
                except OSError as err:  # the file ends before the field's data does
                    raise DataFormatError(f"{where}: field 'data/{demo}/{key}' is not readable ({err})") from None

            if not self._warned and isinstance(group.get("obs"), h5py.Group):
                self._warned = True
                used = {self.camera, self.wrist_camera}
                left = [k for k, v in group["obs"].items()
                        if isinstance(v, h5py.Dataset) and v.ndim == 4 and v.dtype == np.uint8 and k not in used]
                if left:
                    warnings.warn(f"{path}: camera(s) {left} left out (reading {self.camera!r} as the image, "
                                  f"{self.wrist_camera!r} as the wrist image); choose with camera= / wrist_camera= "
                                  "or --camera-map", stacklevel=2)
            action = check_array(get("actions"), where=where, field=f"data/{demo}/actions", tail=(7,))
            length = action.shape[0]

            def frames(key: str) -> np.ndarray:
                array = check_array(
                    get(f"obs/{key}"), where=where, field=f"data/{demo}/obs/{key}",
                    tail=(None, None, 3), length=length, dtype=np.uint8,
                )
                # [T, H, W, 3]: opengl frames turned by 180 degrees; opencv ones are opengl[::-1] already
                return array[:, ::-1, ::-1] if convention == "opengl" else array[:, :, ::-1]

            convention = self._convention(path, data)
            ee = check_array(get("obs/ee_states"), where=where,
                             field=f"data/{demo}/obs/ee_states", tail=(6,), length=length)
            gripper = check_array(get("obs/gripper_states"), where=where,
                                  field=f"data/{demo}/obs/gripper_states", tail=(2,), length=length)
            optional = {}
            for key in ("rewards", "dones"):
                if key in group:
                    optional[key] = check_array(
                        group[key][()].reshape(-1), where=where, field=f"data/{demo}/{key}",
                        tail=(), length=length,
                    )
            return make_episode(
                image=frames(self.camera),
                wrist_image=frames(self.wrist_camera) if self.wrist_camera else None,
                state=libero_state(ee, gripper),
                action=action,
                instruction=self._instruction(path, data),
                done=optional["dones"] > 0 if "dones" in optional else None,
                success=optional["rewards"] > 0 if "rewards" in optional else None,
                reward=optional.get("rewards"),
            )

    def metadata(self) -> RobotDatasetMetadata:
        """LIBERO's embodiment and action convention (a Panda under OSC at 20 Hz)."""
        return RobotDatasetMetadata(
            "libero",
            embodiment_id="franka_panda",
            action_dim=7,
            action_names=("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
            action_space="eef_delta",
            gripper_mode="binary",
            control_frequency_hz=20.0,
            camera_keys=(IMAGE_KEY, WRIST_IMAGE_KEY) if self.wrist_camera else (IMAGE_KEY,),
            source_url="https://github.com/Lifelong-Robot-Learning/LIBERO",
        )
