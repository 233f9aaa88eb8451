"""CALVIN play data, cut into its language-annotated windows, as canonical episodes.

A CALVIN split folder (``task_D_D/training``, ``.../validation``) holds, as
its ``dataset/README.md`` (mees/calvin) lays out:

- one ``episode_XXXXXXX.npz`` per step (seven-digit global frame index) with
  ``rgb_static`` (200, 200, 3) uint8, ``rgb_gripper`` (84, 84, 3) uint8,
  ``robot_obs`` (15: tcp position 3, tcp orientation 3 as euler angles,
  gripper opening width 1, arm joints 7, gripper action 1), ``actions`` (7,
  absolute tcp pose + gripper) and ``rel_actions`` (7, relative, scaled to
  [-1, 1]); the gripper action is binary with close = -1, open = +1;
- ``ep_start_end_ids.npy``: ``[N, 2]`` first and last frame of each recorded
  play episode;
- ``lang_annotations/auto_lang_ann.npy``: a dict
  ``{"info": {"indx": [(start, end), ...]}, "language": {"ann": [...], "task": [...], "emb": ...}}``
  saved with ``np.save`` (a pickle). It is read by a restricted unpickler
  (:func:`load_calvin_annotations`) that builds only dicts, lists, tuples,
  strings, numbers and numpy arrays: a file that asks for anything else
  (``os.system``, any other callable) is refused before anything runs.

Each annotated window ``start..end`` becomes one episode with instruction
``ann[i]``. Both ends are inclusive: CALVIN's own loader
(``calvin_agent/datasets/disk_dataset.py``) walks
``range(start_idx, end_idx + 1 - window)``, and its split tool keeps a window
only where it lies inside one play episode of ``ep_start_end_ids.npy``, which
this reader checks too.

Conventions (ours, see :mod:`worldagen_rl.keys`): the state is tcp position
(3), euler orientation (3) and the gripper action; the action is
``rel_actions`` (or ``actions``). CALVIN's gripper sign is the opposite of the
toolkit's (+1 close), so the gripper entry of both is negated.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.data._canonical import DataFormatError, EpisodeReader, check_array, make_episode
from worldagen_rl.keys import IMAGE_KEY, VECTOR_KEY, WRIST_IMAGE_KEY

__all__ = ["CalvinReader", "calvin_state", "load_calvin_annotations", "load_pickled_npy"]

# numpy 1 pickles its helpers as numpy.core.*, numpy 2 as numpy._core.*: either is read with the installed one's
_CORE = "numpy._core" if int(np.__version__.split(".")[0]) >= 2 else "numpy.core"
#: the only globals an annotation pickle may name: what numpy needs to rebuild its arrays, scalars and dtypes
#: (``_codecs.encode``: the bytes of an array pickled with protocol 2); dicts, lists, tuples, strings and
#: numbers need none
_ALLOWED_GLOBALS = frozenset({
    ("numpy", "ndarray"), ("numpy", "dtype"),
    (f"{_CORE}.multiarray", "_reconstruct"), (f"{_CORE}.multiarray", "scalar"), (f"{_CORE}.numeric", "_frombuffer"),
    ("_codecs", "encode"),
})

#: per-step fields of a CALVIN ``episode_XXXXXXX.npz`` that the reader uses, with their shapes
STEP_FIELDS = {
    "rgb_static": (200, 200, 3),
    "rgb_gripper": (84, 84, 3),
    "robot_obs": (15,),
    "rel_actions": (7,),
    "actions": (7,),
    "scene_obs": (24,),
}


def calvin_state(robot_obs: np.ndarray) -> np.ndarray:
    """Our 7-d state from CALVIN's 15-d ``robot_obs``.

    tcp position (3), euler orientation (3), and the gripper action with the
    toolkit's sign (+1 closing): ``-robot_obs[..., 14]``.

    Examples:
        >>> obs = np.arange(15, dtype=np.float32)
        >>> obs[14] = 1.0  # CALVIN: open
        >>> calvin_state(obs).tolist()
        [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, -1.0]
    """
    return np.concatenate([robot_obs[..., 0:6], -robot_obs[..., 14:15]], axis=-1).astype(np.float32)


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only :data:`_ALLOWED_GLOBALS` and refuses any other name, unresolved."""

    def __init__(self, file, where: str) -> None:
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str):
        spelled = module.replace("numpy._core", _CORE).replace("numpy.core", _CORE)
        if (spelled, name) not in _ALLOWED_GLOBALS:
            raise DataFormatError(
                f"{self.where}: refused: the pickle asks for {module}.{name}, which no CALVIN annotation file holds "
                "(only dicts, lists, tuples, strings, numbers and numpy arrays are read); nothing of it was run"
            )
        return super().find_class(spelled, name)


def load_pickled_npy(path: str | Path):
    """Read a ``.npy`` file, unpickling an object array with :class:`_RestrictedUnpickler` (never plain pickle).

    A numeric array is read as ``np.load`` reads it; an object array (what
    ``np.save`` makes of a dict) may hold only dicts, lists, tuples, strings,
    numbers and numpy arrays. Anything else, or a file that is not a whole
    ``.npy``, is a :class:`DataFormatError` naming the file.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "a.npy")
        >>> np.save(path, {"ann": ["lift"], "emb": np.ones(2, np.float32)})
        >>> load_pickled_npy(path).item()  # as np.load gives it: a 0-d object array
        {'ann': ['lift'], 'emb': array([1., 1.], dtype=float32)}
        >>> np.save(path, {"run": os.getcwd})  # a callable: refused unresolved
        >>> try:
        ...     load_pickled_npy(path)
        ... except DataFormatError as err:
        ...     print(str(err).replace(path, "a.npy").split(",")[0])
        a.npy: refused: the pickle asks for posix.getcwd
    """
    path = Path(path)
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f"npy format version {version}")
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
            if not dtype.hasobject:
                return np.load(path, allow_pickle=False)
            value = _RestrictedUnpickler(f, str(path)).load()
        except DataFormatError:
            raise
        except Exception as err:  # a torn or foreign file: whatever the parser met, in one line
            raise DataFormatError(f"{path}: not a readable .npy file ({type(err).__name__}: {err})") from None
    return value


def load_calvin_annotations(path: str | Path) -> tuple[list[tuple[int, int]], list[str], list[str]]:
    """Read ``auto_lang_ann.npy``: the windows, their instructions and task names.

    The file is a Python dict pickled by ``np.save``; it is read by
    :func:`load_pickled_npy`, which builds only dicts, lists, tuples, strings,
    numbers and numpy arrays and refuses a file naming anything else (a
    pickle's way to run code) before any of it runs.

    Returns:
        ``(windows, instructions, tasks)``: ``windows[i] = (start, end)``
        (inclusive frame indices).

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "auto_lang_ann.npy")
        >>> np.save(path, {"info": {"indx": [(0, 3)]},
        ...                "language": {"ann": ["open the drawer"], "task": ["open_drawer"]}})
        >>> load_calvin_annotations(path)
        ([(0, 3)], ['open the drawer'], ['open_drawer'])
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN language annotations {str(path)!r} not found")
    raw = load_pickled_npy(path)
    annotations = raw.item() if isinstance(raw, np.ndarray) and raw.dtype == object and raw.size == 1 else raw
    if not isinstance(annotations, dict):
        raise DataFormatError(f"{path}: expected a pickled dict, got {type(annotations).__name__}")
    for outer, inner in (("info", "indx"), ("language", "ann"), ("language", "task")):
        if not isinstance(annotations.get(outer), dict) or inner not in annotations[outer]:
            raise DataFormatError(f"{path}: missing field [{outer!r}][{inner!r}]")
    windows = [(int(s), int(e)) for s, e in annotations["info"]["indx"]]
    instructions = [str(a) for a in annotations["language"]["ann"]]
    tasks = [str(t) for t in annotations["language"]["task"]]
    if not len(windows) == len(instructions) == len(tasks):
        raise DataFormatError(
            f"{path}: {len(windows)} windows in ['info']['indx'] but {len(instructions)} "
            f"['language']['ann'] and {len(tasks)} ['language']['task']"
        )
    for start, end in windows:
        if end < start:
            raise DataFormatError(f"{path}: window ({start}, {end}) ends before it starts")
    return windows, instructions, tasks


class CalvinReader(EpisodeReader):
    """Read a CALVIN split folder; each language-annotated window is one episode.

    Args:
        src: the split folder (``.../task_D_D/training``) holding the
            ``episode_XXXXXXX.npz`` files, ``ep_start_end_ids.npy`` and
            ``lang_annotations/auto_lang_ann.npy``.

    Keyword Args:
        action_key (str): ``"rel_actions"`` (default, what CALVIN's policies
            act with) or ``"actions"`` (absolute tcp pose).
        annotations (str): the annotation file, relative to ``src``.
            Defaults to ``"lang_annotations/auto_lang_ann.npy"``.
        vector (bool): also write ``scene_obs`` (24: door, drawer, button,
            switch, two lights, three block poses) as ``("observation",
            "vector")``. Defaults to ``False`` (CALVIN's policies do not see it).

    Attributes:
        tasks (list of str): the CALVIN task name of each episode, in order.

    Examples:
        >>> import tempfile, os
        >>> root = tempfile.mkdtemp()
        >>> for i in range(3):
        ...     np.savez(os.path.join(root, f"episode_{i:07d}.npz"),
        ...              rgb_static=np.zeros((200, 200, 3), np.uint8),
        ...              rgb_gripper=np.zeros((84, 84, 3), np.uint8),
        ...              robot_obs=np.zeros(15, np.float32), rel_actions=np.zeros(7, np.float32),
        ...              actions=np.zeros(7, np.float32))
        >>> np.save(os.path.join(root, "ep_start_end_ids.npy"), np.array([[0, 2]]))
        >>> os.makedirs(os.path.join(root, "lang_annotations"))
        >>> np.save(os.path.join(root, "lang_annotations", "auto_lang_ann.npy"),
        ...         {"info": {"indx": [(0, 2)]},
        ...          "language": {"ann": ["push the button"], "task": ["press_button"]}})
        >>> ep = next(iter(CalvinReader(root)))
        >>> ep.batch_size, ep["observation", "wrist_image"].shape
        (torch.Size([3]), torch.Size([3, 3, 84, 84]))
    """

    format = "calvin"

    def __init__(
        self,
        src: str | Path,
        *,
        action_key: str = "rel_actions",
        annotations: str = "lang_annotations/auto_lang_ann.npy",
        vector: bool = False,
    ) -> None:
        self.src = Path(src)
        if not self.src.is_dir():
            raise FileNotFoundError(f"CALVIN split folder {str(self.src)!r} does not exist")
        if action_key not in ("rel_actions", "actions"):
            raise ValueError(f"action_key must be 'rel_actions' or 'actions', got {action_key!r}")
        self.action_key = action_key
        self.vector = vector
        self.annotations = annotations
        ids_path = self.src / "ep_start_end_ids.npy"
        if not ids_path.is_file():
            raise DataFormatError(f"{self.src}: missing file 'ep_start_end_ids.npy' (CALVIN split layout)")
        self.play_episodes = check_array(
            load_pickled_npy(ids_path), where=str(ids_path), field="ep_start_end_ids", tail=(2,)
        ).astype(np.int64)
        self.windows, self.instructions, self.tasks = load_calvin_annotations(self.src / annotations)
        for start, end in self.windows:
            inside = (self.play_episodes[:, 0] <= start) & (end <= self.play_episodes[:, 1])
            if not inside.any():
                raise DataFormatError(
                    f"{self.src / annotations}: window ({start}, {end}) does not lie inside one "
                    "episode of ep_start_end_ids.npy"
                )

    def episode_ids(self) -> list[str]:
        return [f"{i:06d}:{s:07d}-{e:07d}" for i, (s, e) in enumerate(self.windows)]

    def mapping(self) -> dict:
        """The action field, the annotation file and whether ``scene_obs`` is kept."""
        return {"action_key": self.action_key, "annotations": self.annotations, "vector": self.vector}

    def _step(self, index: int) -> dict[str, np.ndarray]:
        path = self.src / f"episode_{index:07d}.npz"
        if not path.is_file():
            raise DataFormatError(f"{self.src}: missing step file {path.name!r}")
        try:
            with np.load(path, allow_pickle=False) as step:
                out = {}
                keys = ["rgb_static", "rgb_gripper", "robot_obs", self.action_key] + (["scene_obs"] if self.vector else [])
                for key in keys:
                    if key not in step.files:
                        raise DataFormatError(f"{path}: missing field {key!r}")
                    value = step[key]
                    if value.shape != STEP_FIELDS[key]:
                        raise DataFormatError(
                            f"{path}: field {key!r} has shape {tuple(value.shape)}, expected {STEP_FIELDS[key]}"
                        )
                    out[key] = value
        except DataFormatError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:  # a torn file, or a pickle inside it
            raise DataFormatError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from None
        return out

    def read(self, episode_id: str) -> TensorDict:
        number = int(episode_id.split(":", 1)[0])
        start, end = self.windows[number]
        steps = [self._step(i) for i in range(start, end + 1)]
        stacked = {key: np.stack([s[key] for s in steps]) for key in steps[0]}
        for key in ("rgb_static", "rgb_gripper"):
            if stacked[key].dtype != np.uint8:
                raise DataFormatError(
                    f"{self.src}: field {key!r} has dtype {stacked[key].dtype}, expected uint8"
                )
        action = stacked[self.action_key].astype(np.float32)
        action[:, 6] = -action[:, 6]
        episode = make_episode(
            image=stacked["rgb_static"],
            wrist_image=stacked["rgb_gripper"],
            state=calvin_state(stacked["robot_obs"]),
            action=action,
            instruction=self.instructions[number],
        )
        if self.vector:
            episode.set(VECTOR_KEY, torch.tensor(stacked["scene_obs"], dtype=torch.float32))
        return episode

    def metadata(self) -> RobotDatasetMetadata:
        """CALVIN's embodiment and action convention (a Panda at 30 Hz)."""
        return RobotDatasetMetadata(
            "calvin",
            embodiment_id="franka_panda",
            action_dim=7,
            action_names=("x", "y", "z", "euler_x", "euler_y", "euler_z", "gripper"),
            action_space="eef_delta" if self.action_key == "rel_actions" else "eef_pose",
            gripper_mode="binary",
            control_frequency_hz=30.0,
            camera_keys=(IMAGE_KEY, WRIST_IMAGE_KEY),
            source_url="https://github.com/mees/calvin",
        )
