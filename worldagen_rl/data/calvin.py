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
  saved with ``np.save`` (a pickle).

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

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.data._canonical import DataFormatError, EpisodeReader, check_array, make_episode
from worldagen_rl.keys import IMAGE_KEY, VECTOR_KEY, WRIST_IMAGE_KEY

__all__ = ["CalvinReader", "calvin_state", "load_calvin_annotations"]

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


def load_calvin_annotations(path: str | Path) -> tuple[list[tuple[int, int]], list[str], list[str]]:
    """Read ``auto_lang_ann.npy``: the windows, their instructions and task names.

    The file is a Python dict pickled by ``np.save``, so it is loaded with
    ``allow_pickle=True``: unpickling runs code from the file. Do this only for
    CALVIN's published annotation files from a source you trust; none of this
    toolkit's own files is ever a pickle.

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
    raw = np.load(path, allow_pickle=True)
    annotations = raw.item() if isinstance(raw, np.ndarray) and raw.dtype == object else raw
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
        ids_path = self.src / "ep_start_end_ids.npy"
        if not ids_path.is_file():
            raise DataFormatError(f"{self.src}: missing file 'ep_start_end_ids.npy' (CALVIN split layout)")
        self.play_episodes = check_array(
            np.load(ids_path), where=str(ids_path), field="ep_start_end_ids", tail=(2,)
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

    def _step(self, index: int) -> dict[str, np.ndarray]:
        path = self.src / f"episode_{index:07d}.npz"
        if not path.is_file():
            raise DataFormatError(f"{self.src}: missing step file {path.name!r}")
        with np.load(path) as step:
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
