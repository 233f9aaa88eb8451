"""gymnasium-robotics tasks (Fetch, FrankaKitchen) with the canonical VLA keys.

Each env is TorchRL's :class:`~torchrl.envs.GymEnv` (a thin subclass,
:class:`GymRoboticsEnv`, that exposes the MuJoCo simulation) wrapped in
transforms that write the keys of :mod:`worldagen_rl.keys`:

* :class:`GoalEnvObservation` turns the goal-env dict (``observation``,
  ``achieved_goal``, ``desired_goal``) into ``("observation", "state")`` and
  ``("observation", "vector")`` (float32);
* :class:`MujocoCameras` renders cameras offscreen into ``("observation",
  "image")`` (uint8, 3 x H x W, right way up), with fast settings by default;
* :class:`TaskInstruction` writes ``"language_instruction"``, one per
  sub-task, a paraphrase drawn at reset when asked;
* :class:`GripperSign` flips the gripper dimensions of the action, so that
  +1 closes (the toolkit's convention; Fetch and the Franka use +1 = open);
* TorchRL's :class:`~torchrl.envs.transforms.TerminateTransform` ends an
  episode on ``"success"`` and :class:`~torchrl.envs.transforms.StepCounter`
  writes ``"step_count"``.

``"success"`` (and, for the kitchen chain, ``"subtasks_done"``) are read
from the gym ``info`` dict by info-dict readers.

Registered names: ``gym/FetchReach``, ``gym/FetchPush``,
``gym/FetchPickAndPlace``, ``gym/FetchSlide`` (50-step episodes, 4-d action:
position delta 3, gripper 1) and ``gym/FrankaKitchen`` (a chain of four
sub-tasks, 280 steps, 9-d joint-velocity action).

Examples:
    >>> from worldagen_rl.envs import make_env
    >>> env = make_env("gym/FetchReach", size=32, seed=0)
    >>> td = env.reset()
    >>> td["observation", "image"].shape, td["observation", "state"].shape
    (torch.Size([3, 32, 32]), torch.Size([4]))
    >>> td["language_instruction"]
    'move the gripper to the red target'
    >>> env.close()
"""

from __future__ import annotations

import functools
import numbers
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import gymnasium
import gymnasium_robotics
import mujoco
import numpy as np
import torch
from tensordict import NonTensorData, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import GymEnv, StepCounter, TerminateTransform, Transform, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader

from worldagen_rl.envs.registry import EnvInfo, register
from worldagen_rl.envs.render import fast_render_model, fast_render_scene, render_requested
from worldagen_rl.keys import (
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    SUBTASKS_DONE_KEY,
    SUCCESS_KEY,
    VECTOR_KEY,
    WRIST_IMAGE_KEY,
)

gymnasium.register_envs(gymnasium_robotics)

__all__ = [
    "FETCH_TASKS",
    "KITCHEN_SUBTASKS",
    "FreeCamera",
    "GoalEnvObservation",
    "GripperSign",
    "GymRoboticsEnv",
    "MujocoCameras",
    "SubtaskChainReader",
    "SuccessInfoReader",
    "TaskInstruction",
    "make_fetch_env",
    "make_kitchen_env",
]


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class FreeCamera:
    """A free MuJoCo camera (``mjvCamera``) given by where it looks from.

    For scenes whose model cameras frame the task badly (the kitchen's two
    cameras see a counter top). A model camera is preferred where there is a
    good one: shifts that move cameras act on the model's cameras.

    Args:
        lookat: the point looked at (world frame, metres).
        distance: distance from ``lookat`` in metres.
        azimuth: azimuth in degrees.
        elevation: elevation in degrees (negative looks down).

    Examples:
        >>> cam = FreeCamera(lookat=(0.0, 0.0, 0.5), distance=1.5, azimuth=90.0, elevation=-30.0)
        >>> cam.to_mjv().distance
        1.5
    """

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def to_mjv(self) -> mujoco.MjvCamera:
        """The equivalent ``mujoco.MjvCamera``."""
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance = self.distance
        cam.azimuth = self.azimuth
        cam.elevation = self.elevation
        return cam


def _make_renderer(model: mujoco.MjModel, size: int, fast: bool) -> mujoco.Renderer:
    """An offscreen renderer of ``size`` x ``size`` pixels.

    With ``fast``, the GL context is made without MSAA and with an offscreen
    buffer of the image's size (MSAA and large buffers cost most of the
    render time under llvmpipe), and shadows, reflections and the skybox are
    turned off. The model's visual settings are restored once the context
    exists, so the raw gym env's own renderer is unaffected.
    """
    vis = model.vis
    saved = (vis.quality.offsamples, vis.global_.offwidth, vis.global_.offheight)
    if fast:
        fast_render_model(model)
        vis.global_.offwidth = size
        vis.global_.offheight = size
    else:
        vis.global_.offwidth = max(size, vis.global_.offwidth)
        vis.global_.offheight = max(size, vis.global_.offheight)
    try:
        renderer = mujoco.Renderer(model, height=size, width=size)
    finally:
        vis.quality.offsamples, vis.global_.offwidth, vis.global_.offheight = saved
    if fast:
        fast_render_scene(renderer.scene)
    return renderer


class MujocoCameras(Transform):
    """Renders cameras of the parent env's MuJoCo simulation into image keys.

    The parent's base env must expose the raw simulation as ``sim_env``
    (with ``model`` and ``data``), as :class:`GymRoboticsEnv` does. Where
    ``sim_env`` has a ``_render_callback`` (Fetch moves its goal marker
    there), it is called before each frame. Images are uint8, 3 x H x W, the
    right way up. The GL context is made at the first frame, in the process
    that steps the env (so that :class:`~torchrl.envs.ParallelEnv` workers
    each make their own). A step whose action tensordict says ``"render"``
    False (its observation will not be read, :mod:`worldagen_rl.envs.render`)
    gives the last frames again without rendering; the render callback still
    runs, since Fetch's ``mj_forward`` there refreshes the positions that its
    next action's mocap target is read from. Resets always render.

    Args:
        cameras: ``{out_key: camera}``, a camera being the name of a camera
            of the model or a :class:`FreeCamera`.
        size: image height and width in pixels.

    Keyword Args:
        fast (bool, optional): render without MSAA, shadows, reflections
            and skybox, in a buffer of the image's size. Defaults to ``True``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> base = GymRoboticsEnv("FetchReach-v4")
        >>> env = TransformedEnv(base, MujocoCameras({"pixels": "external_camera_0"}, 16))
        >>> env.reset()["pixels"].shape
        torch.Size([3, 16, 16])
        >>> env.close()
    """

    def __init__(
        self,
        cameras: Mapping[NestedKey, str | FreeCamera],
        size: int,
        *,
        fast: bool = True,
    ) -> None:
        if not cameras:
            raise ValueError("MujocoCameras needs at least one camera")
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 1:
            raise ValueError(f"image size must be a positive int, got size={size!r}")
        super().__init__(in_keys=[], out_keys=list(cameras))
        self.cameras = dict(cameras)
        self.size = int(size)
        self.fast = fast
        self._renderer: mujoco.Renderer | None = None
        self._mjv_cameras: dict[NestedKey, str | mujoco.MjvCamera] | None = None
        self._sim = None
        self._last: dict[NestedKey, torch.Tensor] | None = None
        #: camera frames rendered so far
        self.frames_rendered = 0

    def _sim_env(self):
        if self._sim is not None:
            return self._sim
        parent = self.parent
        if parent is None:
            raise RuntimeError("MujocoCameras must sit in a TransformedEnv")
        sim_env = getattr(parent.base_env, "sim_env", None)
        if sim_env is None:
            raise RuntimeError(
                f"MujocoCameras needs a base env exposing `sim_env`; got {type(parent.base_env).__name__}"
            )
        self._sim = sim_env  # looked up once: `parent` rebuilds a view of the env on each call
        return sim_env

    def _setup(self, model: mujoco.MjModel) -> None:
        names = [model.camera(i).name for i in range(model.ncam)]
        resolved = {}
        for key, cam in self.cameras.items():
            if isinstance(cam, FreeCamera):
                resolved[key] = cam.to_mjv()
            elif cam in names:
                resolved[key] = cam
            else:
                raise ValueError(f"unknown camera {cam!r}; the model's cameras are {names}")
        self._mjv_cameras = resolved
        self._renderer = _make_renderer(model, self.size, self.fast)

    def render(self, *, skip: bool = False) -> dict[NestedKey, torch.Tensor]:
        """One frame per camera, as ``{out_key: uint8 tensor [3, H, W]}``.

        Keyword Args:
            skip (bool): give the last frames again instead (after the render
                callback, whose side effects on the simulation stay). Defaults to ``False``.
        """
        sim_env = self._sim_env()
        if self._renderer is None:
            self._setup(sim_env.model)
        callback = getattr(sim_env, "_render_callback", None)
        if callback is not None:
            callback()
        if skip and self._last is not None:
            return {key: frame.clone() for key, frame in self._last.items()}
        frames = {}
        for key, cam in self._mjv_cameras.items():
            self._renderer.update_scene(sim_env.data, camera=cam)
            frame = self._renderer.render()
            frames[key] = torch.from_numpy(frame).permute(2, 0, 1).contiguous()
        self.frames_rendered += len(frames)
        self._last = {key: frame.clone() for key, frame in frames.items()}
        return frames

    def _call(self, next_tensordict: TensorDictBase, *, skip: bool = False) -> TensorDictBase:
        for key, frame in self.render(skip=skip).items():
            next_tensordict.set(key, frame)
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(next_tensordict, skip=not render_requested(tensordict))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.cameras:
            observation_spec[key] = Bounded(
                low=0,
                high=255,
                shape=(3, self.size, self.size),
                dtype=torch.uint8,
                device=observation_spec.device,
            )
        return observation_spec

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._sim = None
        self._last = None

    def __getstate__(self):
        # a GL context cannot travel between processes; the copy makes its own.
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_renderer"] = None
        state["_mjv_cameras"] = None
        state["_sim"] = None
        state["_last"] = None
        return state


# --------------------------------------------------------------------------- observation / action


class GoalEnvObservation(Transform):
    """Moves a goal-env observation into ``("observation", "state" | "vector")``.

    Reads (and removes) the ``observation``, ``achieved_goal`` and
    ``desired_goal`` entries that :class:`~torchrl.envs.GymEnv` writes for a
    gymnasium ``GoalEnv``, and writes float32 ``state = state_fn(obs)`` and
    ``vector = vector_fn(obs, desired_goal)``.

    Args:
        state_fn: ``native observation [..., N] -> state [..., state_dim]``.
        state_dim: the size ``state_fn`` returns.
        vector_fn: ``(native observation, desired goal tensor or None) ->
            vector [..., vector_dim]``.
        vector_dim: the size ``vector_fn`` returns.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> base = GymRoboticsEnv("FetchPush-v4")
        >>> env = TransformedEnv(base, GoalEnvObservation(fetch_state, 4, fetch_vector, 25 + 3))
        >>> td = env.reset()
        >>> td["observation", "state"].dtype, td["observation", "vector"].shape
        (torch.float32, torch.Size([28]))
        >>> env.close()
    """

    _NATIVE = ("observation", "achieved_goal", "desired_goal")

    def __init__(
        self,
        state_fn: Callable[[torch.Tensor], torch.Tensor],
        state_dim: int,
        vector_fn: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor],
        vector_dim: int,
    ) -> None:
        super().__init__(in_keys=list(self._NATIVE), out_keys=[STATE_KEY, VECTOR_KEY])
        self.state_fn = state_fn
        self.state_dim = int(state_dim)
        self.vector_fn = vector_fn
        self.vector_dim = int(vector_dim)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        native = next_tensordict.pop("observation")
        next_tensordict.pop("achieved_goal", None)
        goal = next_tensordict.pop("desired_goal", None)
        if not isinstance(goal, torch.Tensor):
            goal = None  # the kitchen's goal is a dict of per-task joint targets
        next_tensordict.set(STATE_KEY, self.state_fn(native).to(torch.float32))
        next_tensordict.set(VECTOR_KEY, self.vector_fn(native, goal).to(torch.float32))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if not isinstance(observation_spec.get("observation", None), Unbounded | Bounded):
            raise ValueError(
                "GoalEnvObservation expects a goal-env observation spec with an 'observation' "
                f"tensor; got keys {list(observation_spec.keys())}"
            )
        for key in self._NATIVE:
            if key in observation_spec.keys():
                del observation_spec[key]
        device = observation_spec.device
        observation_spec["observation"] = Composite(
            state=Unbounded(shape=(self.state_dim,), dtype=torch.float32, device=device),
            vector=Unbounded(shape=(self.vector_dim,), dtype=torch.float32, device=device),
            device=device,
        )
        return observation_spec


class GripperSign(Transform):
    """Flips the sign of the gripper dimensions of the action (+1 closes).

    The toolkit's convention is gripper +1 closes, -1 opens; Fetch's native
    command is +1 open, and so are the Franka finger velocities of the
    kitchen. The policy writes the toolkit's sign; the env receives the
    native one. Bounds must be symmetric (they are: [-1, 1]).

    Args:
        dims: indices of the gripper dimensions in ``"action"``. Defaults to
            ``(-1,)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = GripperSign()
        >>> t.inv(TensorDict(action=torch.tensor([0.1, 0.2, 0.3, 1.0])))["action"]
        tensor([ 0.1000,  0.2000,  0.3000, -1.0000])
    """

    def __init__(self, dims: Sequence[int] = (-1,)) -> None:
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[ACTION_KEY], out_keys_inv=[ACTION_KEY])
        self.dims = tuple(int(d) for d in dims)
        self._sign: torch.Tensor | None = None

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        sign = self._sign
        if sign is None or sign.shape[-1] != action.shape[-1] or sign.dtype != action.dtype:
            sign = torch.ones(action.shape[-1], dtype=action.dtype, device=action.device)
            sign[list(self.dims)] = -1
            self._sign = sign  # made once: this runs at every step
        return action * sign.to(action.device)

    def transform_action_spec(self, action_spec):
        spec = action_spec[ACTION_KEY] if isinstance(action_spec, Composite) else action_spec
        low, high = spec.space.low, spec.space.high
        dims = list(self.dims)
        if not torch.equal(low[..., dims], -high[..., dims]):
            raise ValueError(
                f"GripperSign needs symmetric bounds on action dims {self.dims}; "
                f"got low={low[..., dims].tolist()}, high={high[..., dims].tolist()}"
            )
        return action_spec


# --------------------------------------------------------------------------- language


class TaskInstruction(Transform):
    """Writes ``"language_instruction"``: the current sub-task's wording.

    A single task is a chain of one. For a chain the current sub-task is
    ``subtasks_done`` (read from ``subtask_key``), so the instruction switches
    to the next sub-task as soon as one is done, as CALVIN does; it stays on
    the last one once all are done.

    Args:
        instructions: per sub-task, its wordings (the canonical first, then
            paraphrases).

    Keyword Args:
        paraphrase (bool, optional): draw one wording per sub-task at each
            reset; otherwise the first is always used. Defaults to ``False``.
        subtask_key (NestedKey, optional): the key holding the number of
            sub-tasks done. Defaults to ``None`` (a single task).
        seed (int, optional): seed of the paraphrase draws. Defaults to ``None``.

    Examples:
        >>> t = TaskInstruction([["open the door", "pull the door open"]], paraphrase=True, seed=0)
        >>> t.wording(0) in ("open the door", "pull the door open")
        True
    """

    def __init__(
        self,
        instructions: Sequence[Sequence[str]],
        *,
        paraphrase: bool = False,
        subtask_key: NestedKey | None = None,
        seed: int | None = None,
    ) -> None:
        if not instructions or any(not wordings for wordings in instructions):
            raise ValueError(f"every sub-task needs at least one wording; got {instructions!r}")
        super().__init__(in_keys=[] if subtask_key is None else [subtask_key], out_keys=[INSTRUCTION_KEY])
        self.instructions = tuple(tuple(w) for w in instructions)
        self.paraphrase = paraphrase
        self.subtask_key = subtask_key
        self._rng = np.random.default_rng(seed)
        self._choice = [0] * len(self.instructions)

    def wording(self, subtask: int) -> str:
        """The wording in use for sub-task ``subtask`` (clamped to the last)."""
        index = min(max(int(subtask), 0), len(self.instructions) - 1)
        return self.instructions[index][self._choice[index]]

    def _current(self, tensordict: TensorDictBase) -> str:
        if self.subtask_key is None:
            return self.wording(0)
        return self.wording(tensordict.get(self.subtask_key).reshape(-1)[0].item())

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(INSTRUCTION_KEY, NonTensorData(self._current(next_tensordict)))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.paraphrase:
            self._choice = [int(self._rng.integers(len(w))) for w in self.instructions]
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[INSTRUCTION_KEY] = NonTensor(
            shape=(), example_data=self.instructions[0][0], device=observation_spec.device
        )
        return observation_spec


# --------------------------------------------------------------------------- info readers


def _bool_spec() -> Categorical:
    return Categorical(n=2, shape=(1,), dtype=torch.bool)


class SuccessInfoReader(BaseInfoDictReader):
    """Reads ``info["is_success"]`` into ``"success"`` (bool, shape [1]).

    A reset's info has no ``is_success``: it reads as ``False``.

    Examples:
        >>> from tensordict import TensorDict
        >>> SuccessInfoReader()({"is_success": 1.0}, TensorDict())["success"]
        tensor([True])
    """

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        success = bool(info_dict.get("is_success", False))
        tensordict.set(SUCCESS_KEY, torch.tensor([success]))
        return tensordict

    @property
    def info_spec(self) -> dict:
        return {SUCCESS_KEY: _bool_spec()}


class SubtaskChainReader(BaseInfoDictReader):
    """Reads the kitchen's completed tasks into ``"subtasks_done"`` and ``"success"``.

    ``subtasks_done`` counts the sub-tasks of ``subtasks`` completed in
    order (a sub-task done out of turn counts once those before it are done);
    ``success`` is True once all are.

    Args:
        subtasks: the kitchen task names, in the chain's order.

    Examples:
        >>> from tensordict import TensorDict
        >>> reader = SubtaskChainReader(["microwave", "kettle"])
        >>> td = reader({"episode_task_completions": ["kettle"]}, TensorDict())
        >>> td["subtasks_done"], td["success"]
        (tensor([0]), tensor([False]))
        >>> reader({"episode_task_completions": ["kettle", "microwave"]}, TensorDict())["subtasks_done"]
        tensor([2])
    """

    def __init__(self, subtasks: Sequence[str]) -> None:
        self.subtasks = tuple(subtasks)

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        completed = set(info_dict.get("episode_task_completions", ()))
        done = 0
        for task in self.subtasks:
            if task not in completed:
                break
            done += 1
        tensordict.set(SUBTASKS_DONE_KEY, torch.tensor([done], dtype=torch.int64))
        tensordict.set(SUCCESS_KEY, torch.tensor([done == len(self.subtasks)]))
        return tensordict

    @property
    def info_spec(self) -> dict:
        return {
            SUBTASKS_DONE_KEY: Bounded(low=0, high=len(self.subtasks), shape=(1,), dtype=torch.int64),
            SUCCESS_KEY: _bool_spec(),
        }


# --------------------------------------------------------------------------- base env


class GymRoboticsEnv(GymEnv):
    """TorchRL's :class:`~torchrl.envs.GymEnv` of a gymnasium-robotics task.

    Registers gymnasium-robotics' envs, and exposes the raw simulation:
    :attr:`sim_env` (the ``.unwrapped`` gymnasium env, whose privileged
    state scripted experts read), :attr:`mj_model` and :attr:`mj_data`.

    Args:
        env_name: a gymnasium id, e.g. ``"FetchPush-v4"``.
        **kwargs: passed to :class:`~torchrl.envs.GymEnv` (and from there to
            ``gymnasium.make``).

    Examples:
        >>> env = GymRoboticsEnv("FetchReach-v4")
        >>> env.action_spec.shape, type(env.mj_model).__name__
        (torch.Size([4]), 'MjModel')
        >>> env.close()
    """

    @property
    def sim_env(self):
        """The raw gymnasium env (``MujocoRobotEnv`` for Fetch, ``KitchenEnv``)."""
        return self._env.unwrapped

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The MuJoCo model the simulation steps (shifts act on it)."""
        return self.sim_env.model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The MuJoCo data of the simulation."""
        return self.sim_env.data


# --------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class _FetchTask:
    gym_id: str
    instruction: str
    paraphrases: tuple[str, ...]
    has_object: bool


#: Fetch tasks: registry suffix -> gymnasium id and wordings.
FETCH_TASKS: dict[str, _FetchTask] = {
    "FetchReach": _FetchTask(
        "FetchReach-v4",
        "move the gripper to the red target",
        ("reach the red target", "bring the gripper to the red dot", "touch the red marker with the gripper"),
        has_object=False,
    ),
    "FetchPush": _FetchTask(
        "FetchPush-v4",
        "push the black block to the red target",
        (
            "slide the block along the table to the red dot",
            "push the cube onto the red marker",
            "move the block to the target by pushing it",
        ),
        has_object=True,
    ),
    "FetchPickAndPlace": _FetchTask(
        "FetchPickAndPlace-v4",
        "pick up the black block and place it at the red target",
        (
            "grasp the cube and put it on the red dot",
            "lift the block and move it to the red marker",
            "pick the block and carry it to the target",
        ),
        has_object=True,
    ),
    "FetchSlide": _FetchTask(
        "FetchSlide-v4",
        "slide the puck to the red target",
        (
            "hit the puck so it slides to the red dot",
            "send the puck across the table to the red marker",
            "push the puck to slide onto the target",
        ),
        has_object=True,
    ),
}

FETCH_HORIZON = 50
FETCH_CAMERAS = ("external_camera_0", "head_camera_rgb", "gripper_camera_rgb")
#: the camera mounted on the gripper: it goes to the wrist-image key.
FETCH_WRIST_CAMERA = "gripper_camera_rgb"

#: FrankaKitchen sub-tasks and their wordings (canonical first).
KITCHEN_SUBTASKS: dict[str, tuple[str, ...]] = {
    "microwave": ("open the microwave door", "pull the microwave door open", "swing the microwave open"),
    "kettle": (
        "move the kettle to the top left burner",
        "put the kettle on the back left burner",
        "slide the kettle onto the top left stove",
    ),
    "light switch": ("turn on the light switch", "flip the light switch on", "switch the light on"),
    "slide cabinet": ("open the slide cabinet", "slide the cabinet door open", "push the sliding cabinet door open"),
    "hinge cabinet": (
        "open the left hinge cabinet",
        "swing the left cabinet door open",
        "pull open the hinged cabinet on the left",
    ),
    "bottom burner": (
        "turn the knob of the bottom burner",
        "switch on the bottom burner",
        "twist the bottom burner knob",
    ),
    "top burner": ("turn the knob of the top burner", "switch on the top burner", "twist the top burner knob"),
}
#: the D4RL "kitchen-complete" chain.
KITCHEN_DEFAULT_CHAIN = ("microwave", "kettle", "light switch", "slide cabinet")
KITCHEN_HORIZON = 280
KITCHEN_STATE_DIM = 9  # 7 arm joint angles + 2 finger joint positions
KITCHEN_VECTOR_DIM = 59 - 9  # the native observation after the robot's joint positions
KITCHEN_CAMERAS: dict[str, str | FreeCamera] = {
    # the kitchen's viewer camera: the microwave, kettle, burners and robot in view.
    "overview": FreeCamera(lookat=(-0.2, 0.5, 2.0), distance=2.2, azimuth=70.0, elevation=-35.0),
    "left_cap": "left_cap",
    "right_cap": "right_cap",
}


def fetch_state(native: torch.Tensor, fingers: int = 9) -> torch.Tensor:
    """Fetch state: gripper position (3) and opening (1, the finger gap in m).

    ``fingers`` is where the two finger joint positions start in the native
    observation: 9 with an object (after its position and relative
    position), 3 for FetchReach.
    """
    return torch.cat([native[..., 0:3], native[..., fingers : fingers + 2].sum(-1, keepdim=True)], -1)


def fetch_vector(native: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
    """Fetch vector: the whole native observation then the goal position."""
    return torch.cat([native, goal], -1)


def kitchen_state(native: torch.Tensor) -> torch.Tensor:
    """Kitchen state: the robot's 9 joint positions (7 arm, 2 fingers)."""
    return native[..., :KITCHEN_STATE_DIM]


def kitchen_vector(native: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
    """Kitchen vector: joint velocities, then the objects' joint positions and velocities."""
    return native[..., KITCHEN_STATE_DIM:]


def _success(next_tensordict: TensorDictBase) -> torch.Tensor:
    return next_tensordict.get(SUCCESS_KEY)


def _camera_keys(cameras: Sequence[str], valid: Sequence[str], wrist: str | None, env: str) -> dict:
    """``{key: camera}``: the wrist camera to the wrist-image key, another to the image key.

    No camera (``()``) gives a state-only env that renders nothing.
    """
    if isinstance(cameras, str):
        cameras = (cameras,)
    keys = {}
    for cam in cameras:
        if cam not in valid:
            raise ValueError(f"unknown camera {cam!r} for {env}; valid cameras: {list(valid)}")
        key = WRIST_IMAGE_KEY if cam == wrist else IMAGE_KEY
        if key in keys:
            hint = f"ask for one primary camera (and {wrist!r} for the wrist)" if wrist else "ask for one camera"
            raise ValueError(f"cameras {keys[key]!r} and {cam!r} of {env} would both write {key}; {hint}")
        keys[key] = cam
    return keys


# Fetch redraws the object until it lies 10 cm from the gripper, inside a square of
# half-side obj_range: below 0.1 m that rejection loop slows down and below 0.071 m never ends.
_FETCH_MIN_OBJ_RANGE = 0.1


def _apply_shift(shift, seed: int | None, base: GymRoboticsEnv, cameras: Sequence[str | FreeCamera], env: str):
    """Applies the model shifts of ``shift`` to ``base``'s MuJoCo model; returns the scene.

    The objects are the bodies with a free joint (Fetch's block or puck, the
    kitchen's kettle), the table is found by name, and camera shifts move the
    rendered model cameras.
    """
    from worldagen_rl.envs.shifts import ShiftTargets, make_shift

    scene = make_shift(shift, seed=seed)
    if scene is None:
        return None
    model = base.mj_model
    moves_cameras = [s.name for s in scene.shifts if s.name in ("camera_pos", "camera_rot")]
    free = [c for c in cameras if isinstance(c, FreeCamera)]
    if moves_cameras and free:
        raise ValueError(
            f"shift {moves_cameras[0]!r} moves the model's cameras, but {env} renders a free camera; "
            "render a model camera instead"
        )
    found = ShiftTargets.from_model(model)
    camera_ids = tuple(model.camera(c).id for c in cameras if not isinstance(c, FreeCamera))
    targets = ShiftTargets(found.object_bodies, found.table_geoms, camera_ids)
    undo = scene.apply(model, targets, env=base.sim_env, scene=env)
    obj_range = getattr(base.sim_env, "obj_range", None)
    if getattr(base.sim_env, "has_object", False) and obj_range < _FETCH_MIN_OBJ_RANGE:
        undo.restore(model)
        raise ValueError(
            f"shift 'layout' {scene.values['layout']:g} gives {env} an object range of {obj_range:.3f} m; "
            f"Fetch draws the object at least 10 cm from the gripper, which needs a range >= {_FETCH_MIN_OBJ_RANGE} m"
        )
    mujoco.mj_forward(model, base.mj_data)
    return scene


def _finish(base: GymRoboticsEnv, transforms: list, scene, seed: int | None) -> TransformedEnv:
    env = TransformedEnv(base, transforms[0])
    for t in transforms[1:]:
        env.append_transform(t)
    if scene is not None:
        for t in scene.transforms():  # observation noise, after the cameras
            env.append_transform(t)
    if seed is not None:
        env.set_seed(seed)
    return env


def make_fetch_env(
    task: str,
    cameras: Sequence[str] | None = None,
    size: int = 64,
    shift=None,
    seed: int | None = None,
    *,
    terminate_on_success: bool = True,
    paraphrase: bool = False,
    fast_render: bool = True,
    reward_type: str = "sparse",
    shift_seed: int | None = None,
) -> TransformedEnv:
    """A Fetch task with the canonical VLA keys.

    Action (4, in [-1, 1]): gripper position delta (1 = 5 cm), then the
    gripper (+1 closes, -1 opens; flipped from Fetch's native sign).
    State (4): gripper position, finger gap. Episodes last 50 steps.

    Args:
        task: one of :data:`FETCH_TASKS` (``"FetchReach"``, ``"FetchPush"``,
            ``"FetchPickAndPlace"``, ``"FetchSlide"``).
        cameras: camera names; ``gripper_camera_rgb`` goes to the wrist
            image key, another to the image key; ``()`` renders nothing (a
            state-only env). Defaults to ``("external_camera_0",)``.
        size: image height and width. Defaults to ``64``.
        shift: a distribution shift, anything
            :func:`~worldagen_rl.envs.shifts.make_shift` reads (model shifts
            act on :attr:`GymRoboticsEnv.mj_model`, ``noise`` is appended as
            a transform). Defaults to ``None``.
        seed: seed of the first reset (and of the paraphrase draws).

    Keyword Args:
        terminate_on_success (bool, optional): end the episode at the first
            success. Defaults to ``True``.
        paraphrase (bool, optional): draw the instruction's wording at each
            reset. Defaults to ``False``.
        fast_render (bool, optional): see :class:`MujocoCameras`. Defaults to ``True``.
        reward_type (str, optional): ``"sparse"`` or ``"dense"``. Defaults to ``"sparse"``.
        shift_seed (int, optional): seed of the shift's scene. Defaults to ``seed``.

    Examples:
        >>> env = make_fetch_env("FetchPush", size=16, seed=1)
        >>> env.action_spec.shape, env.rollout(3)["next", "success"].shape
        (torch.Size([4]), torch.Size([3, 1]))
        >>> env.close()
    """
    if task not in FETCH_TASKS:
        raise ValueError(f"unknown Fetch task {task!r}; known: {sorted(FETCH_TASKS)}")
    spec = FETCH_TASKS[task]
    camera_keys = _camera_keys(
        FETCH_CAMERAS[:1] if cameras is None else cameras, FETCH_CAMERAS, FETCH_WRIST_CAMERA, f"gym/{task}"
    )
    if reward_type not in ("sparse", "dense"):
        raise ValueError(f"reward_type must be 'sparse' or 'dense', got {reward_type!r}")
    base = GymRoboticsEnv(spec.gym_id, reward_type=reward_type, max_episode_steps=FETCH_HORIZON)
    base.set_info_dict_reader(SuccessInfoReader())
    scene = _apply_shift(
        shift, seed if shift_seed is None else shift_seed, base, list(camera_keys.values()), f"gym/{task}"
    )
    vector_dim = base.observation_spec["observation"].shape[-1] + 3
    transforms = [
        GoalEnvObservation(
            functools.partial(fetch_state, fingers=9 if spec.has_object else 3), 4, fetch_vector, vector_dim
        ),
        *([MujocoCameras(camera_keys, size, fast=fast_render)] if camera_keys else []),
        TaskInstruction([(spec.instruction, *spec.paraphrases)], paraphrase=paraphrase, seed=seed),
        StepCounter(),
        GripperSign((-1,)),
    ]
    if terminate_on_success:
        transforms.append(TerminateTransform(_success))
    return _finish(base, transforms, scene, seed)


def _fetch_factory(task: str, cameras=None, size: int = 64, shift=None, seed=None, **kwargs):
    return make_fetch_env(task, cameras=cameras, size=size, shift=shift, seed=seed, **kwargs)


for _task, _spec in FETCH_TASKS.items():
    register(
        EnvInfo(
            name=f"gym/{_task}",
            factory=functools.partial(_fetch_factory, _task),
            cameras=FETCH_CAMERAS,
            default_cameras=FETCH_CAMERAS[:1],
            action_dim=4,
            state_dim=4,
            instruction=_spec.instruction,
            paraphrases=_spec.paraphrases,
            horizon=FETCH_HORIZON,
            check_cameras=functools.partial(_camera_keys, valid=FETCH_CAMERAS, wrist=FETCH_WRIST_CAMERA, env=f"gym/{_task}"),
        )
    )


def make_kitchen_env(
    cameras: Sequence[str] | None = None,
    size: int = 64,
    shift=None,
    seed: int | None = None,
    *,
    subtasks: Sequence[str] = KITCHEN_DEFAULT_CHAIN,
    terminate_on_success: bool = True,
    paraphrase: bool = False,
    fast_render: bool = True,
    max_episode_steps: int = KITCHEN_HORIZON,
    shift_seed: int | None = None,
) -> TransformedEnv:
    """FrankaKitchen-v1 as a chain of sub-tasks, with the canonical VLA keys.

    The instruction is the first sub-task not yet done, in the chain's order,
    and switches as soon as it is done (as CALVIN does); ``"subtasks_done"``
    counts the sub-tasks done in order and ``"success"`` is True once all are.
    Action (9, in [-1, 1]): joint velocities of the 7 arm joints and of the 2
    fingers (+1 closes, flipped from the Franka's sign). State (9): the
    joint positions.

    Args:
        cameras: one of ``"overview"`` (a free camera on the microwave,
            kettle and burners), ``"left_cap"``, ``"right_cap"``; ``()``
            renders nothing. Defaults to ``("overview",)``.
        size: image height and width. Defaults to ``64``.
        shift: a distribution shift, anything
            :func:`~worldagen_rl.envs.shifts.make_shift` reads (model shifts
            act on :attr:`GymRoboticsEnv.mj_model`, ``noise`` is appended as
            a transform). Defaults to ``None``.
        seed: seed of the first reset (and of the paraphrase draws).

    Keyword Args:
        subtasks (sequence of str, optional): the chain, names from
            :data:`KITCHEN_SUBTASKS`. Defaults to microwave, kettle, light
            switch, slide cabinet.
        terminate_on_success (bool, optional): end the episode once the
            whole chain is done. Defaults to ``True``.
        paraphrase (bool, optional): draw each sub-task's wording at each
            reset. Defaults to ``False``.
        fast_render (bool, optional): see :class:`MujocoCameras`. Defaults to ``True``.
        max_episode_steps (int, optional): truncation. Defaults to ``280``.
        shift_seed (int, optional): seed of the shift's scene. Defaults to ``seed``.

    Examples:
        >>> env = make_kitchen_env(size=16, seed=0)
        >>> td = env.reset()
        >>> td["language_instruction"], td["subtasks_done"]
        ('open the microwave door', tensor([0]))
        >>> env.action_spec.shape, td["observation", "state"].shape
        (torch.Size([9]), torch.Size([9]))
        >>> env.close()
    """
    subtasks = tuple(subtasks)
    unknown = [t for t in subtasks if t not in KITCHEN_SUBTASKS]
    if unknown or not subtasks or len(set(subtasks)) != len(subtasks):
        raise ValueError(
            f"bad kitchen chain {list(subtasks)!r}: give distinct sub-tasks from {list(KITCHEN_SUBTASKS)}"
        )
    camera_keys = _camera_keys(
        ("overview",) if cameras is None else cameras, tuple(KITCHEN_CAMERAS), None, "gym/FrankaKitchen"
    )
    base = GymRoboticsEnv(
        "FrankaKitchen-v1",
        tasks_to_complete=list(subtasks),
        terminate_on_tasks_completed=terminate_on_success,
        max_episode_steps=int(max_episode_steps),
    )
    base.set_info_dict_reader(SubtaskChainReader(subtasks))
    rendered = {k: KITCHEN_CAMERAS[c] for k, c in camera_keys.items()}
    scene = _apply_shift(
        shift, seed if shift_seed is None else shift_seed, base, list(rendered.values()), "gym/FrankaKitchen"
    )
    transforms = [
        GoalEnvObservation(kitchen_state, KITCHEN_STATE_DIM, kitchen_vector, KITCHEN_VECTOR_DIM),
        *([MujocoCameras(rendered, size, fast=fast_render)] if rendered else []),
        TaskInstruction(
            [KITCHEN_SUBTASKS[t] for t in subtasks], paraphrase=paraphrase, subtask_key=SUBTASKS_DONE_KEY, seed=seed
        ),
        StepCounter(),
        GripperSign((7, 8)),
    ]
    if terminate_on_success:
        transforms.append(TerminateTransform(_success))
    return _finish(base, transforms, scene, seed)


def _kitchen_factory(cameras=None, size: int = 64, shift=None, seed=None, **kwargs):
    return make_kitchen_env(cameras=cameras, size=size, shift=shift, seed=seed, **kwargs)


register(
    EnvInfo(
        name="gym/FrankaKitchen",
        factory=_kitchen_factory,
        cameras=tuple(KITCHEN_CAMERAS),
        default_cameras=("overview",),
        action_dim=9,
        state_dim=KITCHEN_STATE_DIM,
        instruction=KITCHEN_SUBTASKS[KITCHEN_DEFAULT_CHAIN[0]][0],
        paraphrases=KITCHEN_SUBTASKS[KITCHEN_DEFAULT_CHAIN[0]][1:],
        horizon=KITCHEN_HORIZON,
        subtasks=tuple(KITCHEN_SUBTASKS[t][0] for t in KITCHEN_DEFAULT_CHAIN),
        check_cameras=functools.partial(_camera_keys, valid=tuple(KITCHEN_CAMERAS), wrist=None, env="gym/FrankaKitchen"),
    )
)
