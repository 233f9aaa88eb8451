"""robosuite manipulation tasks as a TorchRL ``EnvBase`` with the canonical VLA keys.

Written directly on ``robosuite.make`` (robosuite 1.5.2), one Panda arm with
the ``BASIC`` composite controller (OSC pose for the arm), 20 Hz control and
soft resets (``hard_reset=False``: about 3 ms instead of a model rebuild).

Keys written at every reset and step (see :mod:`worldagen_rl.keys`)::

    observation/image         uint8  [3, H, W]  primary camera (default agentview), right way up
    observation/wrist_image   uint8  [3, H, W]  robot0_eye_in_hand, when asked for
    observation/state         float32 [7]       eef position (3), eef axis-angle (3), gripper (1)
    observation/vector        float32 [D]       robosuite's "object-state" (object poses), optional
    language_instruction      NonTensor str     the task's (current sub-task's) instruction
    success                   bool [1]
    subtasks_done             int64 [1]         the PickPlace chain only
    done, terminated, truncated, reward

State: the position is ``robot0_eef_pos``; the orientation is the axis-angle
of ``robot0_eef_quat_site`` (the controller's frame), with the quaternion's
sign chosen so that its x component is >= 0 (the Panda's gripper-down pose
sits where the usual ``w >= 0`` convention jumps from +pi to -pi); the
gripper is the finger opening mapped to [-1, 1] with +1 fully closed and -1
fully open (the same sign as the gripper action).

Actions (7, in [-1, 1], clipped): position delta (3), axis-angle delta (3)
(at most 0.05 m and 0.5 rad per step, world frame), gripper (+1 close,
-1 open).

A step whose action tensordict says ``"render"`` False (the chunk executor's
"this observation will not be read") skips the camera renders and gives the
last frames again (:class:`~worldagen_rl.envs.render.CameraGate`); resets
always render.

Episodes end on success (``terminate_on_success=True``) or are truncated at
the task's horizon (:data:`TASKS`): Lift 200, Stack 400, PickPlaceCan 400,
NutAssemblyRound 400, Door 400 and the four-object PickPlace chain 1500 env
steps. The reward is sparse: 1 on a success step (the chain: 1 for each
sub-task completed at that step).

The PickPlace chain places Cereal, Milk, Bread, Can in that order (a knocked
flat cereal box cannot be grasped, so it goes first). ``subtasks_done``
counts the leading sub-tasks done in order (it never decreases within an
episode; an object placed out of order counts once its predecessors are
placed); the instruction is the first unfinished sub-task's; success is all
four objects in their bins at once with ``subtasks_done == 4``.
"""

from __future__ import annotations

import logging
import numbers
import os
from dataclasses import dataclass
from functools import partial
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import robosuite  # noqa: E402
import torch  # noqa: E402
from robosuite import macros  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from worldagen_rl.envs.registry import EnvInfo, register  # noqa: E402
from worldagen_rl.envs.render import (  # noqa: E402
    CameraGate,
    fast_render_robosuite,
    make_robosuite_context_current,
    render_requested,
)
from worldagen_rl.keys import (  # noqa: E402
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    SUBTASKS_DONE_KEY,
    SUCCESS_KEY,
    VECTOR_KEY,
    WRIST_IMAGE_KEY,
)

# robosuite logs its optional-dependency warnings at INFO/WARNING on every make.
logging.getLogger("robosuite_logs").setLevel(logging.ERROR)

__all__ = ["RobosuiteEnv", "RobosuiteTask", "TASKS", "WRIST_CAMERA"]

WRIST_CAMERA = "robot0_eye_in_hand"
_TABLE_CAMERAS = ("agentview", "frontview", "birdview", "sideview", "robot0_robotview", WRIST_CAMERA)
# the bins arena of PickPlace has no sideview camera.
_BINS_CAMERAS = ("agentview", "frontview", "birdview", "robot0_robotview", WRIST_CAMERA)
_DEFAULT_CAMERAS = ("agentview", WRIST_CAMERA)
#: the seed robosuite builds every instance's scene from (object sizes are drawn when the model is built)
MODEL_SEED = 0


@dataclass(frozen=True)
class RobosuiteTask:
    """What one robosuite task is: its robosuite name, words and horizon.

    Args:
        name: the task's name in the registry (``"robosuite/<name>"``).
        env_name: the ``robosuite.make`` environment name.
        instruction: the instruction (a chain: the first sub-task's).
        paraphrases: other wordings, drawn at reset when ``paraphrase=True``.
        horizon: episode length in env steps before truncation.
        cameras: the cameras this task's arena and robot have.
        subtasks: a chain's sub-tasks as ``(object name, instruction, paraphrases)``.
        make_kwargs: extra keyword arguments of ``robosuite.make``.

    Examples:
        >>> TASKS["Lift"].horizon
        200
        >>> [s[0] for s in TASKS["PickPlace"].subtasks]
        ['Cereal', 'Milk', 'Bread', 'Can']
    """

    name: str
    env_name: str
    instruction: str
    paraphrases: tuple[str, ...]
    horizon: int
    cameras: tuple[str, ...] = _TABLE_CAMERAS
    subtasks: tuple[tuple[str, str, tuple[str, ...]], ...] = ()
    make_kwargs: tuple[tuple[str, object], ...] = ()

    def wordings(self, subtask: int = 0) -> tuple[str, ...]:
        """Every wording of the instruction of ``subtask`` (the task's own if not a chain)."""
        if self.subtasks:
            _, instruction, paraphrases = self.subtasks[subtask]
            return (instruction, *paraphrases)
        return (self.instruction, *self.paraphrases)


def _chain_subtask(obj: str, noun: str) -> tuple[str, str, tuple[str, ...]]:
    return (
        obj,
        f"put the {noun} in its bin",
        (
            f"pick up the {noun} and place it in its bin",
            f"move the {noun} into the matching bin",
            f"grasp the {noun} and drop it into its bin",
        ),
    )


_PICK_PLACE_CHAIN = (
    _chain_subtask("Cereal", "cereal box"),
    _chain_subtask("Milk", "milk carton"),
    _chain_subtask("Bread", "bread"),
    _chain_subtask("Can", "can"),
)

#: every task this module registers, by short name.
TASKS: dict[str, RobosuiteTask] = {
    task.name: task
    for task in (
        RobosuiteTask(
            "Lift",
            "Lift",
            "lift the red cube",
            ("pick up the red cube", "grasp the red block and raise it", "raise the red cube off the table"),
            horizon=200,
        ),
        RobosuiteTask(
            "Stack",
            "Stack",
            "stack the red cube on the green cube",
            (
                "put the red block on top of the green block",
                "place the red cube onto the green cube",
                "pick up the red cube and set it on the green one",
            ),
            horizon=400,
        ),
        RobosuiteTask(
            "PickPlaceCan",
            "PickPlaceCan",
            "put the can in its bin",
            ("pick up the can and place it in its bin", "move the can into the bin", "grasp the can and drop it into its bin"),
            horizon=400,
            cameras=_BINS_CAMERAS,
        ),
        RobosuiteTask(
            "NutAssemblyRound",
            "NutAssemblyRound",
            "put the round nut on the round peg",
            (
                "fit the round nut onto the round peg",
                "place the round ring over the round peg",
                "pick up the round nut and slide it onto the peg",
            ),
            horizon=400,
        ),
        RobosuiteTask(
            "Door",
            "Door",
            "open the door",
            ("turn the handle and pull the door open", "pull the door open", "unlatch the door and open it"),
            horizon=400,
        ),
        RobosuiteTask(
            "PickPlace",
            "PickPlace",
            _PICK_PLACE_CHAIN[0][1],
            _PICK_PLACE_CHAIN[0][2],
            horizon=1500,
            cameras=_BINS_CAMERAS,
            subtasks=_PICK_PLACE_CHAIN,
        ),
    )
}


def _axis_angle_xpos(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle of an xyzw quaternion whose sign is fixed so that x >= 0."""
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    if quat[0] < 0:
        quat = -quat
    vec, w = quat[:3], quat[3]
    norm = np.linalg.norm(vec)
    if norm < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(norm, w)
    return vec / norm * angle


class RobosuiteEnv(EnvBase):
    """A robosuite task (Panda, OSC pose) writing TorchRL's canonical VLA keys.

    Args:
        task: one of :data:`TASKS` (``"Lift"``, ``"Stack"``, ``"PickPlaceCan"``,
            ``"NutAssemblyRound"``, ``"Door"``, ``"PickPlace"``).

    Keyword Args:
        cameras (sequence of str, optional): cameras to render, at most one
            primary camera (written to ``("observation", "image")``) and the
            wrist camera ``"robot0_eye_in_hand"`` (written to
            ``("observation", "wrist_image")``). ``()`` renders nothing.
            Defaults to ``("agentview", "robot0_eye_in_hand")``.
        size (int): image height and width in pixels. Defaults to ``64``.
        shift (Shift, str or dict, optional): a distribution shift applied to the
            simulated model (see :func:`worldagen_rl.envs.shifts.make_shift`);
            observation noise is a transform, which :func:`~worldagen_rl.envs.shifts.shift_env`
            (and ``make_env``) appends. Defaults to ``None``.
        seed (int, optional): seed of the first episode. Defaults to ``None``.
        shift_seed (int, optional): seed of the shift's scene (a shift with a
            range samples once from it). Defaults to ``seed``.
        paraphrase (bool): draw one wording of the instruction per episode
            (and per sub-task). Defaults to ``False`` (the first wording).
        terminate_on_success (bool): end the episode on success. Defaults to ``True``.
        horizon (int, optional): truncation length; defaults to the task's.
        vector (bool): write ``("observation", "vector")``. Defaults to ``True``.
        fast_render (bool): no MSAA, shadows, reflections or skybox (about
            4x faster on a CPU renderer). Defaults to ``True``.
        device: the device of the output tensors. Defaults to ``"cpu"``.
        **robosuite_kwargs: passed to ``robosuite.make`` (e.g. ``placement_initializer``).

    Seeding: robosuite builds the scene's objects (e.g. Lift's cube size) with
    :data:`MODEL_SEED` in every instance; :meth:`set_seed` reseeds robosuite's
    generator in place (its placement samplers hold a reference to it), so
    ``env.set_seed(s); env.reset()`` starts the same episode for the same ``s``
    in any instance, in any process; later resets continue that stream.

    Attributes:
        sim_env: the raw robosuite environment (privileged state:
            ``env.sim_env.sim.data``, ``env.sim_env._check_success()``).
        task: the :class:`RobosuiteTask`.

    Raises:
        ValueError: an unknown task or camera (the valid ones are listed),
            more than one primary camera, a size < 1, or a bad shift.

    Examples:
        >>> env = RobosuiteEnv("Lift", cameras=("agentview",), size=32, seed=0)
        >>> td = env.rollout(3)
        >>> td["observation", "image"].shape, td["observation", "state"].shape
        (torch.Size([3, 3, 32, 32]), torch.Size([3, 7]))
        >>> td["language_instruction"][0]
        'lift the red cube'
        >>> env.close()
    """

    def __init__(
        self,
        task: str = "Lift",
        *,
        cameras: Sequence[str] | None = None,
        size: int = 64,
        shift=None,
        seed: int | None = None,
        shift_seed: int | None = None,
        paraphrase: bool = False,
        terminate_on_success: bool = True,
        horizon: int | None = None,
        vector: bool = True,
        fast_render: bool = True,
        device="cpu",
        **robosuite_kwargs,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; valid tasks: {', '.join(TASKS)}")
        self.task = TASKS[task]
        cameras = check_cameras(task, cameras)
        primary = [c for c in cameras if c != WRIST_CAMERA]
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 1:
            raise ValueError(f"size={size!r} must be a whole number of pixels >= 1")
        self.cameras = cameras
        self.primary_camera = primary[0] if primary else None
        self.wrist_camera = WRIST_CAMERA if WRIST_CAMERA in cameras else None
        self.size = int(size)
        self.paraphrase = bool(paraphrase)
        self.terminate_on_success = bool(terminate_on_success)
        self.horizon = int(horizon) if horizon is not None else self.task.horizon
        if self.horizon < 1:
            raise ValueError(f"horizon={horizon} must be >= 1 step")
        self.vector = bool(vector)
        self.fast_render = bool(fast_render)

        self._shift_seed = shift_seed if shift_seed is not None else seed
        scene = self._read_shift(shift, self._shift_seed)

        super().__init__(device=device, batch_size=torch.Size([]))
        # robosuite renders upside down under its default "opengl" convention.
        self._flip = macros.IMAGE_CONVENTION == "opengl"
        make_kwargs = dict(self.task.make_kwargs)
        make_kwargs.update(robosuite_kwargs)
        self.sim_env = robosuite.make(
            self.task.env_name,
            robots="Panda",
            controller_configs=robosuite.load_composite_controller_config(controller="BASIC"),
            has_renderer=False,
            has_offscreen_renderer=bool(cameras),
            use_camera_obs=bool(cameras),
            camera_names=list(cameras) if cameras else "agentview",
            camera_heights=self.size,
            camera_widths=self.size,
            control_freq=20,
            hard_reset=False,
            ignore_done=True,  # truncation is ours, at self.horizon
            reward_shaping=False,
            # robosuite draws the scene's objects (Lift's cube size, say) from this seed when it
            # builds the model, and hard_reset=False keeps them: a fixed seed here makes every
            # instance of a task the same scene, so that an episode depends on set_seed's seed alone
            seed=MODEL_SEED,
            **make_kwargs,
        )
        model_cameras = set(self.sim_env.sim.model.camera_names)
        missing = [c for c in cameras if c not in model_cameras]
        if missing:  # the static camera lists above disagree with robosuite
            raise ValueError(
                f"robosuite/{task} has no camera {missing[0]!r}; its cameras: {', '.join(sorted(model_cameras))}"
            )
        if self.fast_render and cameras:
            fast_render_robosuite(self.sim_env.sim)
        make_robosuite_context_current(self.sim_env.sim)
        #: skips the camera renders of steps whose observation is not read (``"render"`` False in the action)
        self.camera_gate = CameraGate(self.sim_env, cameras) if cameras else None
        self.shift = None
        self._shift_undo = None
        self.set_shift(scene)
        self._chain_index = [self._object_index(obj) for obj, _, _ in self.task.subtasks]
        self._gripper_joints = self._finger_joint_addresses()
        self._np_rng = np.random.default_rng(seed)
        self._elapsed = 0
        self._subtasks_done = 0
        self._wording = [0] * max(1, len(self.task.subtasks))
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)
        else:  # unseeded: episodes drawn from fresh entropy (the scene itself stays MODEL_SEED's)
            self.sim_env.rng.bit_generator.state = np.random.default_rng().bit_generator.state

    # ------------------------------------------------------------------ shifts
    @staticmethod
    def _read_shift(shift, seed):
        from worldagen_rl.envs.shifts import make_shift

        scene = make_shift(shift, seed=seed)
        if scene is not None and scene.transform_shifts():
            names = ", ".join(s.name for s in scene.transform_shifts())
            raise ValueError(
                f"shift {names} acts on observations, not on the simulator: build the env with "
                "worldagen_rl.envs.registry.make_env or wrap it with worldagen_rl.envs.shifts.shift_env"
            )
        return scene

    def set_shift(self, shift, *, seed: int | None = None):
        """Replaces the scene: restores the unshifted world, then applies ``shift``.

        The model changes (mass, light, colours, cameras, ...) take effect at
        once; a ``layout`` shift at the next reset. ``None`` removes the shift,
        leaving the env exactly as built without one.

        Args:
            shift: anything :func:`~worldagen_rl.envs.shifts.make_shift` reads, or ``None``.

        Keyword Args:
            seed (int, optional): the scene's seed; defaults to the env's ``shift_seed``.

        Returns:
            the applied :class:`~worldagen_rl.envs.shifts.ComposeShift`, or ``None``.
        """
        scene = self._read_shift(shift, seed if seed is not None else self._shift_seed)
        if self._shift_undo is not None:
            self._shift_undo.restore(self.sim_env.sim.model._model)
            self._shift_undo = None
        self.shift = scene
        if scene is not None:
            self._shift_undo = scene.apply_robosuite(self.sim_env)
        else:
            self.sim_env.sim.forward()
        return scene

    # ------------------------------------------------------------------ set-up
    def _object_index(self, name: str) -> int:
        names = [obj.name for obj in self.sim_env.objects]
        return names.index(name)

    def _finger_joint_addresses(self) -> tuple[np.ndarray, float]:
        model = self.sim_env.sim.model
        joints = self.sim_env.robots[0].gripper["right"].joints
        ids = [model.joint_name2id(j) for j in joints]
        qpos_addr = np.array([model.jnt_qposadr[i] for i in ids])
        # opening = q1 - q2 for the Panda's two prismatic fingers (0 closed, 0.08 m open).
        width = float(model.jnt_range[ids[0]][1] - model.jnt_range[ids[1]][0])
        return qpos_addr, width

    def _make_specs(self) -> None:
        make_robosuite_context_current(self.sim_env.sim)
        obs = self.sim_env.reset()
        observation = Composite(shape=())
        image_spec = Bounded(0, 255, shape=(3, self.size, self.size), dtype=torch.uint8, device=self.device)
        if self.primary_camera is not None:
            observation["image"] = image_spec.clone()
        if self.wrist_camera is not None:
            observation["wrist_image"] = image_spec.clone()
        observation["state"] = Unbounded(shape=(7,), dtype=torch.float32, device=self.device)
        if self.vector:
            dim = int(np.asarray(obs["object-state"]).size)
            observation["vector"] = Unbounded(shape=(dim,), dtype=torch.float32, device=self.device)
        spec = Composite(
            observation=observation,
            language_instruction=NonTensor(shape=(), example_data=self.task.instruction, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
        )
        if self.task.subtasks:
            spec[SUBTASKS_DONE_KEY] = Bounded(
                0, len(self.task.subtasks), shape=(1,), dtype=torch.int64, device=self.device
            )
        self.observation_spec = spec
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
        )

    # ------------------------------------------------------------- observations
    def _image(self, obs: dict, camera: str) -> torch.Tensor:
        image = obs[f"{camera}_image"]
        if self._flip:
            image = image[::-1]
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()

    def _state(self, obs: dict) -> torch.Tensor:
        addr, width = self._gripper_joints
        qpos = self.sim_env.sim.data.qpos
        opening = float(qpos[addr[0]] - qpos[addr[1]])
        gripper = float(np.clip(1.0 - 2.0 * opening / width, -1.0, 1.0))
        state = np.concatenate(
            [obs["robot0_eef_pos"], _axis_angle_xpos(obs["robot0_eef_quat_site"]), [gripper]]
        )
        return torch.as_tensor(state, dtype=torch.float32)

    @property
    def instruction(self) -> str:
        """The current instruction (a chain: the first unfinished sub-task's)."""
        subtask = min(self._subtasks_done, len(self.task.subtasks) - 1) if self.task.subtasks else 0
        return self.task.wordings(subtask)[self._wording[subtask]]

    @property
    def subtasks_done(self) -> int:
        """Sub-tasks of the chain completed in order so far (0 for a single task)."""
        return self._subtasks_done

    def _observe(self, obs: dict, success: bool) -> TensorDict:
        out = TensorDict(
            {STATE_KEY: self._state(obs), SUCCESS_KEY: torch.tensor([success])},
            batch_size=[],
        )
        if self.primary_camera is not None:
            out.set(IMAGE_KEY, self._image(obs, self.primary_camera))
        if self.wrist_camera is not None:
            out.set(WRIST_IMAGE_KEY, self._image(obs, self.wrist_camera))
        if self.vector:
            out.set(VECTOR_KEY, torch.as_tensor(np.asarray(obs["object-state"]), dtype=torch.float32))
        if self.task.subtasks:
            out.set(SUBTASKS_DONE_KEY, torch.tensor([self._subtasks_done], dtype=torch.int64))
        out.set(INSTRUCTION_KEY, self.instruction)
        if self.device is not None and self.device != torch.device("cpu"):
            out = out.to(self.device)
        return out

    def _update_progress(self) -> tuple[bool, int]:
        """(success, sub-tasks newly completed), refreshing the chain's progress."""
        success = bool(self.sim_env._check_success())
        if not self.task.subtasks:
            return success, 0
        # _check_success() has just refreshed objects_in_bins.
        in_bins = self.sim_env.objects_in_bins
        before = self._subtasks_done
        while self._subtasks_done < len(self._chain_index) and in_bins[self._chain_index[self._subtasks_done]]:
            self._subtasks_done += 1
        success = success and self._subtasks_done == len(self._chain_index)
        return success, self._subtasks_done - before

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        make_robosuite_context_current(self.sim_env.sim)
        if self.camera_gate is not None:
            self.camera_gate.render = True  # resets always render
        obs = self.sim_env.reset()
        self._elapsed = 0
        self._subtasks_done = 0
        n_wordings = [len(self.task.wordings(i)) for i in range(len(self._wording))]
        self._wording = [int(self._np_rng.integers(n)) if self.paraphrase else 0 for n in n_wordings]
        success, _ = self._update_progress()
        out = self._observe(obs, success)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(ACTION_KEY).detach().cpu().numpy().astype(np.float64)
        make_robosuite_context_current(self.sim_env.sim)
        if self.camera_gate is not None:  # where the policy will not read this step's frames, the last ones again
            self.camera_gate.render = render_requested(tensordict)
        obs, _, _, _ = self.sim_env.step(np.clip(action, -1.0, 1.0))
        self._elapsed += 1
        success, newly_done = self._update_progress()
        reward = float(newly_done) if self.task.subtasks else float(success)
        out = self._observe(obs, success)
        terminated = success and self.terminate_on_success
        truncated = self._elapsed >= self.horizon and not terminated
        out.set("reward", torch.tensor([reward], dtype=torch.float32, device=out.device))
        out.set("terminated", torch.tensor([terminated], device=out.device))
        out.set("truncated", torch.tensor([truncated], device=out.device))
        out.set("done", torch.tensor([terminated or truncated], device=out.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # the placement samplers hold a reference to sim_env.rng: reseed it in place.
        self.sim_env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._np_rng = np.random.default_rng([seed, 1])

    def close(self, *, raise_if_closed: bool = True) -> None:
        sim_env = self.__dict__.get("sim_env")
        if sim_env is not None:
            sim_env.close()
            self.__dict__.pop("sim_env")
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task.name!r}, cameras={self.cameras}, size={self.size}, "
            f"horizon={self.horizon}, shift={self.shift!r})"
        )


def check_cameras(task: str, cameras: Sequence[str] | str | None) -> tuple[str, ...]:
    """The cameras ``robosuite/<task>`` renders for ``cameras`` (``None``: the defaults).

    Raises:
        ValueError: an unknown camera, a camera named twice, or more than one
            primary camera (only one primary and the wrist camera can be rendered).

    Examples:
        >>> check_cameras("Lift", ["agentview", "robot0_eye_in_hand"])
        ('agentview', 'robot0_eye_in_hand')
        >>> check_cameras("Lift", ["frontview", "agentview"])
        Traceback (most recent call last):
        ...
        ValueError: cameras=('frontview', 'agentview') names 2 primary cameras (frontview, agentview); at most one primary camera and 'robot0_eye_in_hand' can be rendered
    """
    if isinstance(cameras, str):
        cameras = (cameras,)
    cameras = _DEFAULT_CAMERAS if cameras is None else tuple(cameras)
    valid = TASKS[task].cameras
    for camera in cameras:
        if camera not in valid:
            raise ValueError(f"unknown camera {camera!r} for robosuite/{task}; valid cameras: {', '.join(valid)}")
    primary = [c for c in cameras if c != WRIST_CAMERA]
    if len(primary) > 1:
        raise ValueError(
            f"cameras={cameras!r} names {len(primary)} primary cameras ({', '.join(primary)}); "
            f"at most one primary camera and {WRIST_CAMERA!r} can be rendered"
        )
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras={cameras!r} names a camera twice")
    return cameras


def _factory(task: str, cameras=None, size: int = 64, shift=None, seed: int | None = None, **kwargs) -> EnvBase:
    """``make_env`` factory: the env, wrapped with the shift's observation transforms if any."""
    from worldagen_rl.envs.shifts import make_shift, shift_env

    shift = make_shift(shift, seed=kwargs.pop("shift_seed", seed))
    model_shift = shift.without_transforms() if shift is not None else None
    env = RobosuiteEnv(task, cameras=cameras, size=size, shift=model_shift, seed=seed, **kwargs)
    return shift_env(env, shift, model_applied=True) if shift is not None else env


for _task in TASKS.values():
    register(
        EnvInfo(
            name=f"robosuite/{_task.name}",
            factory=partial(_factory, _task.name),
            cameras=_task.cameras,
            default_cameras=_DEFAULT_CAMERAS,
            action_dim=7,
            state_dim=7,
            instruction=_task.instruction,
            paraphrases=_task.paraphrases,
            horizon=_task.horizon,
            subtasks=tuple(instruction for _, instruction, _ in _task.subtasks),
            check_cameras=partial(check_cameras, _task.name),
        )
    )
