"""LIBERO as our env: TorchRL's ``LiberoEnv`` with our 7-d state and the standard protocol.

TorchRL 0.14.1's :class:`~torchrl.envs.LiberoEnv` already writes the
canonical VLA keys (``("observation", "image")``, ``("observation",
"wrist_image")``, ``"language_instruction"``, ``"success"``, ``"done"`` /
``"terminated"`` / ``"truncated"``, a sparse ``"reward"``), rotates LIBERO's
upside-down renders by 180 degrees, loads each task's fixed initial states
and settles the scene for 10 no-op steps after a reset. What differs from our
layout is the state: LiberoEnv concatenates ``robot0_eef_pos`` (3),
``robot0_eef_quat`` (4, xyzw) and ``robot0_gripper_qpos`` (2 finger joints)
into 9 numbers. :class:`LiberoStateTransform` maps them to our 7::

    position (3)    = robot0_eef_pos
    orientation (3) = quat2axisangle(robot0_eef_quat)   robosuite's formula, as LIBERO's
                                                        create_dataset.py wrote ee_states
    gripper (1)     = clip(1 - 2 (q_left - q_right) / 0.08, -1, 1)   +1 closed, -1 open

so that a policy trained on :class:`~worldagen_rl.data.libero.LiberoDemoReader`
episodes sees the same numbers in the env.

The protocol (OpenVLA, ``experiments/robot/libero/run_libero_eval.py``): 50
episodes per task, each from the next of the task's 50 fixed initial states
(``init_state_mode="cycle"``), 10 settle steps, and at most
:data:`MAX_STEPS` steps per suite.

LIBERO needs robosuite 1.4, which cannot be installed beside this toolkit's
robosuite 1.5.2: it runs in a separate virtual environment
(``requirements/libero.txt``, ``docs/libero.md``). This module imports
nothing from LIBERO until an env is built, and :func:`make_libero_env` takes
any env that writes LiberoEnv's keys (``base_env=``), which is how it is
tested here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.transforms.transforms import _apply_to_composite

from worldagen_rl.envs.registry import EnvInfo, register
from worldagen_rl.keys import PANDA_FINGER_RANGE, STATE_KEY

__all__ = [
    "EPISODES_PER_TASK",
    "LIBERO_SUITES",
    "MAX_STEPS",
    "LiberoProtocol",
    "LiberoStateTransform",
    "libero_state_from_proprio",
    "make_libero_env",
    "protocol",
    "quat2axisangle",
]

#: max env steps per episode, per suite (OpenVLA's run_libero_eval.py)
MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
LIBERO_SUITES = tuple(MAX_STEPS)
#: episodes per task in the standard evaluation: one per fixed initial state
EPISODES_PER_TASK = 50
#: no-op steps after setting the initial state (OpenVLA's num_steps_wait)
SETTLE_STEPS = 10
#: LiberoEnv's wrist camera name
WRIST_CAMERA = "robot0_eye_in_hand"


def quat2axisangle(quat: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``[..., 3]`` of xyzw quaternions ``[..., 4]``, robosuite's ``quat2axisangle``.

    The same formula (``w`` clipped to [-1, 1], angle ``2 acos(w)``, zero for
    a null rotation) that LIBERO used to write ``ee_states``.

    Examples:
        >>> import math
        >>> q = torch.tensor([math.sin(0.25), 0.0, 0.0, math.cos(0.25)])  # 0.5 rad about x
        >>> quat2axisangle(q).round(decimals=4).tolist()
        [0.5, 0.0, 0.0]
    """
    w = quat[..., 3:4].clamp(-1.0, 1.0)
    den = torch.sqrt(1.0 - w * w)
    angle = 2.0 * torch.acos(w)
    safe = torch.where(den > 1e-8, den, torch.ones_like(den))
    return torch.where(den > 1e-8, quat[..., :3] * angle / safe, torch.zeros_like(quat[..., :3]))


def libero_state_from_proprio(proprio: torch.Tensor) -> torch.Tensor:
    """Our 7-d state from LiberoEnv's 9-d one (eef pos 3, eef quat xyzw 4, finger joints 2).

    Examples:
        >>> s9 = torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.04, -0.04])
        >>> libero_state_from_proprio(s9).tolist()
        [0.10000000149011612, 0.20000000298023224, 0.30000001192092896, 0.0, 0.0, 0.0, -1.0]
    """
    if proprio.shape[-1] != 9:
        raise ValueError(
            f"{STATE_KEY!r}: expected LiberoEnv's 9-d state (eef pos 3, quat 4, gripper qpos 2), "
            f"got shape {tuple(proprio.shape)}"
        )
    width = proprio[..., 7:8] - proprio[..., 8:9]
    gripper = (1.0 - 2.0 * width / PANDA_FINGER_RANGE).clamp(-1.0, 1.0)
    return torch.cat([proprio[..., :3], quat2axisangle(proprio[..., 3:7]), gripper], dim=-1).to(torch.float32)


class LiberoStateTransform(Transform):
    """Map LiberoEnv's 9-d ``("observation", "state")`` to our 7 (see the module docstring).

    Args:
        in_key: the 9-d state key. Defaults to ``("observation", "state")``.
        out_key: where the 7-d state goes. Defaults to the same key.

    Examples:
        >>> t = LiberoStateTransform()
        >>> from tensordict import TensorDict
        >>> state = torch.zeros(2, 9)
        >>> state[:, 6] = 1.0  # w of the quaternion
        >>> t(TensorDict({("observation", "state"): state}, [2]))["observation", "state"].shape
        torch.Size([2, 7])
    """

    def __init__(self, in_key=STATE_KEY, out_key=None) -> None:
        super().__init__(in_keys=[in_key], out_keys=[out_key if out_key is not None else in_key])

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        return libero_state_from_proprio(state)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    @_apply_to_composite
    def transform_observation_spec(self, observation_spec):
        if observation_spec.shape[-1] != 9:
            raise ValueError(
                f"LiberoStateTransform: {self.in_keys[0]!r} has spec shape {tuple(observation_spec.shape)}, "
                "expected LiberoEnv's 9-d state"
            )
        return Unbounded(
            shape=(*observation_spec.shape[:-1], 7), dtype=torch.float32, device=observation_spec.device
        )


@dataclass(frozen=True)
class LiberoProtocol:
    """The standard LIBERO evaluation of one suite.

    Attributes:
        suite: the task suite.
        max_steps: steps before an episode is truncated.
        episodes_per_task: episodes per task, one per fixed initial state.
        init_state_mode: LiberoEnv's initial-state selection (``"cycle"``:
            episode ``k`` starts from initial state ``k % 50``).
        settle_steps: no-op steps after setting the initial state.

    Examples:
        >>> protocol("libero_10")
        LiberoProtocol(suite='libero_10', max_steps=520, episodes_per_task=50, init_state_mode='cycle', settle_steps=10)
    """

    suite: str
    max_steps: int
    episodes_per_task: int = EPISODES_PER_TASK
    init_state_mode: str = "cycle"
    settle_steps: int = SETTLE_STEPS


def protocol(suite: str) -> LiberoProtocol:
    """The :class:`LiberoProtocol` of ``suite`` (one of :data:`LIBERO_SUITES`)."""
    if suite not in MAX_STEPS:
        raise ValueError(f"unknown LIBERO suite {suite!r}; suites: {list(MAX_STEPS)}")
    return LiberoProtocol(suite, MAX_STEPS[suite])


def make_libero_env(
    suite: str,
    task_id: int,
    *,
    size: int = 128,
    wrist: bool = True,
    max_steps: int | None = None,
    init_state_mode: str = "cycle",
    seed: int | None = None,
    base_env: EnvBase | None = None,
    **kwargs,
) -> TransformedEnv:
    """A LIBERO task with our key layout, under the standard protocol.

    Args:
        suite: the task suite (``"libero_spatial"``, ``"libero_object"``,
            ``"libero_goal"``, ``"libero_10"``, ``"libero_90"``).
        task_id: the task's index in the suite.

    Keyword Args:
        size (int): rendered image height and width. Defaults to ``128``
            (LIBERO's demonstrations).
        wrist (bool): render ``robot0_eye_in_hand`` as ``("observation",
            "wrist_image")``. Defaults to ``True``.
        max_steps (int, optional): truncation horizon. Defaults to the suite's
            :data:`MAX_STEPS`.
        init_state_mode (str): ``"cycle"`` (default, the protocol),
            ``"random"`` or ``"fixed"`` (LiberoEnv's modes).
        seed (int, optional): seeds the env.
        base_env (EnvBase, optional): an env already writing LiberoEnv's keys
            (for tests, or a ``LiberoEnv`` built by hand); by default
            ``torchrl.envs.LiberoEnv`` is built, which needs the LIBERO
            environment of ``docs/libero.md``.
        **kwargs: passed to ``LiberoEnv`` (e.g. ``num_workers``,
            ``render_gpu_device_id``).

    Returns:
        ``TransformedEnv(LiberoEnv(...), LiberoStateTransform())``.
    """
    settings = protocol(suite)
    if base_env is None:
        try:
            from torchrl.envs import LiberoEnv
            from torchrl.envs.libs.libero import _has_libero
        except ImportError as err:  # pragma: no cover - torchrl always has it in 0.14
            raise ImportError(f"torchrl has no LiberoEnv ({err}); torchrl>=0.14 is needed") from None
        if not _has_libero:
            raise ImportError(
                "LIBERO is not installed in this environment. It needs robosuite 1.4, which cannot live "
                "beside robosuite 1.5.2: create the separate environment of docs/libero.md "
                "(pip install -r requirements/libero.txt) and run LIBERO there."
            )
        base_env = LiberoEnv(
            suite,
            task_id=task_id,
            camera_height=size,
            camera_width=size,
            wrist_camera=WRIST_CAMERA if wrist else None,
            init_state_mode=init_state_mode,
            max_episode_steps=max_steps if max_steps is not None else settings.max_steps,
            settle_steps=settings.settle_steps,
            **kwargs,
        )
    state_spec = base_env.observation_spec.get(STATE_KEY, None)
    if state_spec is None:
        raise ValueError(f"base_env has no {STATE_KEY!r} in its observation spec; it does not write LiberoEnv's keys")
    env = TransformedEnv(base_env, LiberoStateTransform())
    if seed is not None:
        env.set_seed(seed)
    return env


def _factory(suite: str):
    def factory(*, cameras=None, size: int = 128, shift=None, seed=None, task_id: int = 0, **kwargs):
        if shift is not None:
            raise ValueError(
                "LIBERO envs take no built-in shift (their simulator lives in another venv); "
                "apply observation shifts as transforms (e.g. ObservationNoise)"
            )
        cameras = tuple(cameras) if cameras is not None else ("image", "wrist_image")
        unknown = set(cameras) - {"image", "wrist_image"}
        if unknown or "image" not in cameras:
            raise ValueError(f"cameras: LIBERO renders 'image' (agentview) and optionally 'wrist_image', got {cameras}")
        return make_libero_env(suite, task_id, size=size, wrist="wrist_image" in cameras, seed=seed, **kwargs)

    return factory


for _suite in LIBERO_SUITES:
    register(
        EnvInfo(
            name=f"libero/{_suite}",
            factory=_factory(_suite),
            cameras=("image", "wrist_image"),
            default_cameras=("image", "wrist_image"),
            action_dim=7,
            state_dim=7,
            # one instruction per task (task_id): LiberoEnv reads it from the task's BDDL file
            instruction="",
            horizon=MAX_STEPS[_suite],
        )
    )
