"""Scripted experts: waypoint controllers on privileged simulator state.

An expert reads the raw simulator (``base_env.sim_env`` of our envs: the
robosuite env object, or the ``.unwrapped`` gymnasium Fetch env) and returns
the action a learned policy would send, in the toolkit's layout:

* robosuite (Panda, OSC_POSE, ``controller="BASIC"``): 7 floats in [-1, 1],
  position delta (3, 1 = 5 cm), axis-angle delta in the world frame
  (3, 1 = 0.5 rad), gripper (+1 close, -1 open);
* Fetch: 4 floats in [-1, 1], position delta (3, 1 = 5 cm), gripper in the
  toolkit's convention (+1 close, -1 open; the env's transform flips
  Fetch's native sign).

Every expert is a small phase machine whose transitions look at the state,
never at the clock alone, so it recovers when it is driven with noisy
executed actions (label the clean action, execute ``clean + noise``) and
retries a missed grasp. Each episode draws a little randomness (speed,
heights, grasp offsets, waiting times) from the expert's seed, so
demonstrations are not identical.

Two ways to run an expert as a TorchRL policy:

* :class:`ExpertPolicy` (in-process env): a TensorDictModule-like callable
  that writes ``"action"`` (clean action plus optional execution noise) and
  the clean label under :data:`EXPERT_ACTION_KEY`.
* :class:`ExpertAction` (a :class:`~torchrl.envs.transforms.Transform`):
  appended to an env (inside a ``ParallelEnv`` worker too), it writes the
  expert's next action under :data:`EXPERT_ACTION_KEY` at reset and after
  every step; :class:`CopyExpertAction` is the matching policy that copies it
  to ``"action"`` (plus optional noise).

Examples:
    >>> import numpy as np
    >>> from worldagen_rl.envs.experts import make_expert, list_experts
    >>> "robosuite/Lift" in list_experts()
    True
    >>> expert = make_expert("gym/FetchReach", seed=0)
    >>> expert.action_dim
    4
"""

from __future__ import annotations

import math
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

#: where the expert's clean action is written (by :class:`ExpertAction` and
#: :class:`ExpertPolicy`): the label a behaviour-cloning loss should learn.
EXPERT_ACTION_KEY = ("expert", "action")
#: where the action to execute goes when it differs from the label (an expert
#: steered off its course to show a recovery, :attr:`ScriptedExpert.executed`).
EXPERT_EXECUTED_KEY = ("expert", "executed")

# OSC_POSE scales [-1, 1] to these deltas (robosuite's BASIC controller).
_POS_SCALE = 0.05
_ROT_SCALE = 0.5


# --------------------------------------------------------------------------
# small geometry helpers
# --------------------------------------------------------------------------


def _quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of the rotation matrix ``R`` (angle in [0, pi])."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if angle > math.pi - 1e-4:
        # near pi the antisymmetric part vanishes: read the axis off R + I
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        k = int(np.argmax(axis))
        col = (R[:, k] + np.eye(3)[:, k]) / 2.0
        axis = col / max(np.linalg.norm(col), 1e-9)
        return axis * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return axis / (2.0 * math.sin(angle)) * angle


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _down_frame(yaw: float, tilt: np.ndarray | None = None) -> np.ndarray:
    """Gripper-down orientation whose fingers close along world direction ``yaw``.

    The Panda's grip site closes its fingers along its local x axis and
    points its local z axis out of the hand.
    """
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0]) if tilt is None else tilt / np.linalg.norm(tilt)
    x = x - z * (x @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _nearest_yaw(candidate: float, current: float, period: float) -> float:
    """The angle ``candidate + k * period`` closest to ``current``."""
    return current + _wrap((candidate - current) * (2 * math.pi / period)) * period / (2 * math.pi)


def _yaw_of(mat: np.ndarray, axis: int = 0) -> float:
    v = mat[:, axis]
    return math.atan2(v[1], v[0])


# --------------------------------------------------------------------------
# the expert interface
# --------------------------------------------------------------------------


class ScriptedExpert:
    """Base class: a stateful scripted controller for one task.

    Subclasses implement :meth:`_act` (the phase machine) and may extend
    :meth:`_new_episode` (per-episode randomness). Call :meth:`reset` at the
    start of every episode; :meth:`act` also notices a new episode by itself
    when the simulator's clock goes back to zero.

    Args:
        seed: seeds the expert's own randomness (per-episode speed, heights,
            offsets, waiting times); the env is seeded separately.
        randomize: when ``False`` every episode uses the nominal parameters.
            Defaults to ``True``.

    Attributes:
        env_name: the registry name the expert is made for.
        action_dim: size of the returned action.
        phase: name of the current phase (for logging and tests).
        executed: the action to execute for the last :meth:`act` (float32): the
            returned label itself, unless the expert steers the episode off its
            own course to show a recovery (:class:`LiftExpert`'s ``missed_grasps``).

    Examples:
        >>> expert = make_expert("robosuite/Lift", seed=1)
        >>> expert.reset()
        >>> expert.phase
        'approach'
    """

    env_name: str = ""
    action_dim: int = 7

    def __init__(self, seed: int = 0, *, randomize: bool = True) -> None:
        self.seed = int(seed)
        self.randomize = bool(randomize)
        self._rng = np.random.default_rng(self.seed)
        self._last_time = math.inf
        self.executed: np.ndarray | None = None
        self.reset()

    # -- public API --------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: draw this episode's parameters, go to the first phase."""
        self.t = 0
        self.phase_t = 0
        self._last_time = math.inf
        self._new_episode()

    def act(self, sim_env) -> np.ndarray:
        """The next action for ``sim_env`` (float32, every entry in [-1, 1])."""
        now = float(self._sim_time(sim_env))
        if now < self._last_time and self.t > 0:
            self.reset()
        self._last_time = now
        action = np.asarray(self._act(sim_env), dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise RuntimeError(
                f"{type(self).__name__} produced an action of shape {action.shape}, "
                f"expected ({self.action_dim},)"
            )
        self.t += 1
        self.phase_t += 1
        label = np.clip(action, -1.0, 1.0).astype(np.float32)
        steer = self._steer(sim_env)
        self.executed = label if steer is None else np.clip(steer, -1.0, 1.0).astype(np.float32)
        return label

    # -- for subclasses ----------------------------------------------------
    def _new_episode(self) -> None:
        self.phase = self._first_phase
        self.gain = self._draw(0.8, 1.2, 1.0)

    _first_phase = "approach"

    def _act(self, sim_env) -> np.ndarray:
        raise NotImplementedError

    def _steer(self, sim_env) -> np.ndarray | None:
        """An action to execute instead of the label this step (``None``: execute the label)."""
        return None

    def _sim_time(self, sim_env) -> float:
        return sim_env.sim.data.time

    def _draw(self, low: float, high: float, nominal: float) -> float:
        return float(self._rng.uniform(low, high)) if self.randomize else float(nominal)

    def _goto(self, phase: str) -> None:
        self.phase = phase
        self.phase_t = 0


# --------------------------------------------------------------------------
# robosuite (Panda, OSC_POSE)
# --------------------------------------------------------------------------


class _PandaExpert(ScriptedExpert):
    """Helpers shared by the robosuite experts (Panda with OSC_POSE)."""

    action_dim = 7

    def _eef(self, env) -> tuple[np.ndarray, np.ndarray]:
        sid = env.robots[0].eef_site_id["right"]
        return env.sim.data.site_xpos[sid].copy(), env.sim.data.site_xmat[sid].reshape(3, 3).copy()

    def _finger_gap(self, env) -> float:
        idx = env.robots[0]._ref_gripper_joint_pos_indexes["right"]
        q = env.sim.data.qpos[idx]
        return float(q[0] - q[1])

    def _body_pose(self, env, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        return (
            env.sim.data.body_xpos[body_id].copy(),
            _quat_wxyz_to_mat(env.sim.data.body_xquat[body_id]),
        )

    def _pose_action(
        self,
        env,
        target_pos: np.ndarray,
        target_mat: np.ndarray | None,
        gripper: float,
        max_speed: float = 1.0,
        rot_gain: float = 1.0,
    ) -> np.ndarray:
        pos, mat = self._eef(env)
        dpos = (np.asarray(target_pos) - pos) * (self.gain / _POS_SCALE)
        norm = np.linalg.norm(dpos)
        if norm > max_speed:
            dpos *= max_speed / norm
        if target_mat is None:
            drot = np.zeros(3)
        else:
            drot = _rotvec(target_mat @ mat.T) * (rot_gain / _ROT_SCALE)
            drot = np.clip(drot, -1.0, 1.0)
        return np.concatenate([dpos, drot, [gripper]])

    @staticmethod
    def _ori_error(env_mat: np.ndarray, target_mat: np.ndarray) -> float:
        return float(np.linalg.norm(_rotvec(target_mat @ env_mat.T)))


class LiftExpert(_PandaExpert):
    """Lift: align with the cube's yaw (modulo 90 degrees), descend, close, lift.

    Phases: ``approach`` (above the cube, fingers open, yaw matched),
    ``descend``, ``grasp`` (close for about 10 steps), ``lift`` (raise; back
    to ``approach`` if the cube slips out of the hand).

    With ``missed_grasps > 0``, that share of the episodes first shows a
    miss and its recovery: a second, steered expert executes the first
    attempt with its grasp point 3.2-4.5 cm beside the cube (across the
    fingers, so they close on air), closes and rises 8-40 steps with the
    empty hand; then this expert takes over, opens, comes back and grasps.
    The labels (:meth:`act`'s return) are this expert's own actions on
    every step, the recovery ones during the miss too; only
    :attr:`executed` follows the steered attempt (DART-style: perturb what
    is executed, never what is learned). The draw uses its own generator,
    so the other episode parameters stay those of ``missed_grasps=0``.

    Keyword Args:
        missed_grasps: share of episodes that begin with a missed grasp, in
            [0, 1]. Defaults to ``0.0``.

    Examples:
        >>> LiftExpert(seed=0).action_dim
        7
        >>> LiftExpert(seed=0, missed_grasps=1.0).steered
        True
    """

    env_name = "robosuite/Lift"

    def __init__(self, seed: int = 0, *, randomize: bool = True, missed_grasps: float = 0.0) -> None:
        if not 0.0 <= missed_grasps <= 1.0:
            raise ValueError(f"LiftExpert: missed_grasps={missed_grasps} must be in [0, 1]")
        self.missed_grasps = float(missed_grasps)
        self._miss_rng = np.random.default_rng([int(seed), 11])
        self.miss_offset: np.ndarray | None = None  # (along, across the fingers), metres: this expert aims beside the cube
        self.notice_miss_after = 0  # lift steps before an empty hand sends it back to approach
        super().__init__(seed, randomize=randomize)

    @property
    def steered(self) -> bool:
        """Whether the episode's miss is still being executed (:attr:`executed` is not the label)."""
        return self._feint is not None

    def _new_episode(self) -> None:
        super()._new_episode()
        self.hover = self._draw(0.06, 0.12, 0.08)
        self.grasp_dz = self._draw(-0.008, 0.004, -0.002)
        self.grasp_dxy = self._rng.uniform(-0.004, 0.004, size=2) if self.randomize else np.zeros(2)
        self.close_steps = int(round(self._draw(9, 14, 11)))
        self.lift_height = self._draw(0.12, 0.2, 0.15)
        self.speed = self._draw(0.7, 1.0, 1.0)
        self.yaw = None
        self._feint: LiftExpert | None = None
        if self.missed_grasps > 0 and self._miss_rng.random() < self.missed_grasps:
            rng = self._miss_rng
            feint = LiftExpert(int(rng.integers(2**31)), randomize=self.randomize)
            side = rng.choice([-1.0, 1.0])
            feint.miss_offset = np.array([rng.uniform(-0.01, 0.01), side * rng.uniform(0.032, 0.045)])
            feint.notice_miss_after = 10_000  # it never notices: this expert takes over after the rise
            self._feint = feint
            self._feint_rise = int(rng.integers(8, 41))

    def _steer(self, env) -> np.ndarray | None:
        feint = self._feint
        if feint is None:
            return None
        action = feint.act(env)
        if (feint.phase == "lift" and feint.phase_t >= self._feint_rise) or feint.t >= 150:
            self._feint = None
        return action

    def _act(self, env) -> np.ndarray:
        cube_pos, cube_mat = self._body_pose(env, env.cube_body_id)
        pos, mat = self._eef(env)
        if self.yaw is None or self.phase == "approach":
            self.yaw = _nearest_yaw(_yaw_of(cube_mat), _yaw_of(mat), math.pi / 2)
        target_mat = _down_frame(self.yaw)
        grasp = cube_pos + np.array([*self.grasp_dxy, self.grasp_dz])
        if self.miss_offset is not None:
            grasp = grasp + target_mat[:, :2] @ self.miss_offset
        if self.phase == "approach":
            above = grasp + np.array([0.0, 0.0, self.hover])
            action = self._pose_action(env, above, target_mat, -1.0, self.speed)
            xy_err = np.linalg.norm((above - pos)[:2])
            if xy_err < 0.012 and abs(above[2] - pos[2]) < 0.03 and self._ori_error(mat, target_mat) < 0.15:
                self._goto("descend")
            return action
        if self.phase == "descend":
            action = self._pose_action(env, grasp, target_mat, -1.0, self.speed * 0.7)
            if np.linalg.norm((grasp - pos)[:2]) > 0.03:
                self._goto("approach")
            elif abs(grasp[2] - pos[2]) < 0.008 or (self.phase_t > 30 and grasp[2] - pos[2] > -0.015):
                self._goto("grasp")
            return action
        if self.phase == "grasp":
            action = self._pose_action(env, grasp, target_mat, 1.0, 0.5)
            if self.phase_t >= self.close_steps:
                self.lift_from = pos.copy()
                self._goto("lift")
            return action
        # lift
        target = self.lift_from + np.array([0.0, 0.0, self.lift_height])
        action = self._pose_action(env, target, target_mat, 1.0, self.speed * 0.6)
        missed = np.linalg.norm(cube_pos - pos) > 0.04 or self._finger_gap(env) < 0.005
        if missed and self.phase_t >= self.notice_miss_after:
            self._goto("approach")  # dropped or missed: open and try again
        return action


class _PandaPickPlace(_PandaExpert):
    """Pick an object and put it down at a place: the shared phase machine.

    Phases: ``approach`` (above the object, yaw matched, open), ``descend``,
    ``grasp``, ``lift``, ``carry`` (at a safe height above the place),
    ``lower``, ``release``, ``retreat``; then the next object, or ``done``.
    A grasp that fails (the object is not in the hand while lifting,
    carrying or lowering) sends the machine back to ``approach``.

    Subclasses define :meth:`_object` (the object to move now, or ``None``
    when all are placed), :meth:`_place` (where its centre goes) and may
    override :meth:`_grasp_yaw`, :meth:`_grasp_point`.
    """

    #: extra height of the carry above the place (m)
    carry_clearance = 0.10
    #: height above the place at which the object is let go (m)
    release_height = 0.01

    def _new_episode(self) -> None:
        super()._new_episode()
        self.hover = self._draw(0.06, 0.10, 0.08)
        self.grasp_dz = self._draw(-0.006, 0.004, -0.001)
        self.close_steps = int(round(self._draw(9, 13, 11)))
        self.open_steps = int(round(self._draw(5, 9, 7)))
        self.speed = self._draw(0.75, 1.0, 1.0)
        self.place_jitter = self._rng.uniform(-0.004, 0.004, size=2) if self.randomize else np.zeros(2)
        self.yaw = None
        self.hand_offset = np.zeros(3)
        self.current = None
        self.retreat_z = -math.inf
        self.retries = 0

    # -- hooks ---------------------------------------------------------------
    def _object(self, env) -> tuple[np.ndarray, np.ndarray] | None:
        raise NotImplementedError

    def _place(self, env) -> np.ndarray:
        raise NotImplementedError

    def _grasp_yaw(self, env, obj_pos: np.ndarray, obj_mat: np.ndarray, current: float) -> float:
        return _nearest_yaw(_yaw_of(obj_mat), current, math.pi / 2)

    def _grasp_point(self, env, obj_pos: np.ndarray, obj_mat: np.ndarray) -> np.ndarray:
        return obj_pos + np.array([0.0, 0.0, self.grasp_dz])

    def _in_hand(self, env, obj_pos: np.ndarray, pos: np.ndarray) -> bool:
        return np.linalg.norm(obj_pos - pos - self.hand_offset) < 0.03 and self._finger_gap(env) > 0.006

    # -- the machine ---------------------------------------------------------
    def _act(self, env) -> np.ndarray:
        pos, mat = self._eef(env)
        obj = self._object(env)
        if obj is None:
            self._goto("done")
        if self.phase in ("done", "retreat"):
            up = np.array([pos[0], pos[1], max(pos[2], self.retreat_z)])
            if self.phase == "retreat" and (self.phase_t > 12 or pos[2] >= up[2] - 0.01):
                self._goto("approach" if obj is not None else "done")
            return self._pose_action(env, up, self._hold_mat(mat), -1.0, self.speed)
        obj_pos, obj_mat = obj
        if self.yaw is None or self.phase == "approach":
            self.yaw = self._grasp_yaw(env, obj_pos, obj_mat, _yaw_of(mat))
        grasp_mat = self._grasp_frame(env, obj_pos)
        grasp = self._grasp_point(env, obj_pos, obj_mat)
        if self.phase == "approach":
            above = grasp + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((above - pos)[:2]) > 0.03 and pos[2] < above[2] - 0.03:
                # rise before travelling so the hand does not sweep through objects
                target = np.array([pos[0], pos[1], above[2]])
                return self._pose_action(env, target, grasp_mat, -1.0, self.speed)
            if (
                np.linalg.norm((above - pos)[:2]) < 0.012
                and abs(above[2] - pos[2]) < 0.03
                and self._ori_error(mat, grasp_mat) < 0.15
            ):
                self._goto("descend")
            return self._pose_action(env, above, grasp_mat, -1.0, self.speed)
        if self.phase == "descend":
            if np.linalg.norm((grasp - pos)[:2]) > 0.03:
                self._goto("approach")
            elif abs(grasp[2] - pos[2]) < 0.008 or (self.phase_t > 30 and grasp[2] - pos[2] > -0.015):
                self._goto("grasp")
            elif self.phase_t > 40:
                # a finger rests on a neighbour or a wall: rise and plan the grasp again
                self.retries += 1
                self._goto("approach")
            return self._pose_action(env, grasp, grasp_mat, -1.0, self.speed * 0.7)
        if self.phase == "grasp":
            if self.phase_t >= self.close_steps:
                self.hand_offset = obj_pos - pos
                self._goto("lift")
            return self._pose_action(env, grasp, grasp_mat, 1.0, 0.5)
        if not self._in_hand(env, obj_pos, pos):
            self._goto("approach")  # missed or dropped: open and try again
            return self._pose_action(env, pos + np.array([0, 0, 0.02]), None, -1.0)
        place = self._place(env)
        place = place + np.array([*self.place_jitter, 0.0])
        safe_z = self._safe_z(env)
        hand_target = place - self.hand_offset
        hold = self._carry_mat(env, mat)
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], safe_z])
            if pos[2] > safe_z - 0.03:
                self._goto("carry")
            return self._pose_action(env, target, hold, 1.0, self.speed * 0.8)
        if self.phase == "carry":
            target = np.array([hand_target[0], hand_target[1], safe_z])
            if np.linalg.norm((target - pos)[:2]) < 0.01:
                self._goto("lower")
            return self._pose_action(env, target, hold, 1.0, self.speed)
        if self.phase == "lower":
            target = hand_target + np.array([0.0, 0.0, self.release_height])
            if np.linalg.norm((target - pos)[:2]) > 0.03:
                self._goto("carry")
            elif abs(target[2] - pos[2]) < 0.01 or (self.phase_t > 40):
                self._goto("release")
            return self._pose_action(env, target, hold, 1.0, self.speed * 0.6)
        # release
        if self.phase_t >= self.open_steps:
            self.retreat_z = safe_z
            self._goto("retreat")
        return self._pose_action(env, pos, hold, -1.0, 0.3)

    def _safe_z(self, env) -> float:
        return float(self._place(env)[2] + self.carry_clearance)

    def _grasp_frame(self, env, obj_pos: np.ndarray) -> np.ndarray:
        return _down_frame(self.yaw)

    def _carry_mat(self, env, mat: np.ndarray) -> np.ndarray:
        return _down_frame(self.yaw)

    def _hold_mat(self, mat: np.ndarray) -> np.ndarray:
        return _down_frame(_yaw_of(mat))


class StackExpert(_PandaPickPlace):
    """Stack: pick the red cube (A) and set it on the green one (B), then let go.

    Examples:
        >>> StackExpert(seed=0).phase
        'approach'
    """

    env_name = "robosuite/Stack"
    carry_clearance = 0.08

    def _object(self, env):
        if self.phase == "done" or (self.phase == "retreat" and env._check_success()):
            return None
        return self._body_pose(env, env.cubeA_body_id)

    def _place(self, env) -> np.ndarray:
        b = env.sim.data.body_xpos[env.cubeB_body_id]
        return b + np.array([0.0, 0.0, env.cubeB.size[2] + env.cubeA.size[2] + 0.005])


class _BinExpert(_PandaPickPlace):
    """PickPlace family: carry objects from the left bin into their quadrant of the right bin.

    ``order`` lists the objects to move (robosuite names); each goes to its
    own quadrant (``env.target_bin_placements``) and is dropped from a few
    centimetres above the bin floor.
    """

    order: tuple[str, ...] = ()
    carry_clearance = 0.0
    release_height = 0.0
    wall_margin = 0.03

    def _new_episode(self) -> None:
        super()._new_episode()
        self.rest_h: dict[str, float] = {}
        self.drop = self._draw(0.015, 0.03, 0.02)
        self.carry_clearance = self._draw(0.03, 0.05, 0.04)
        self.placed: set[str] = set()

    def _name(self, env) -> str | None:
        if self.phase == "retreat" and self.current is not None:
            env._check_success()  # refreshes env.objects_in_bins
            if env.objects_in_bins[env.object_to_id[self.current.lower()]]:
                self.placed.add(self.current)
        if self.phase == "approach" or self.current is None:
            env._check_success()
            todo = [
                n for n in self.order
                if n not in self.placed and not env.objects_in_bins[env.object_to_id[n.lower()]]
            ]
            self.current = todo[0] if todo else None
        return self.current

    def _object(self, env):
        name = self._name(env)
        if name is None:
            return None
        pos, mat = self._body_pose(env, env.obj_body_id[name])
        if name not in self.rest_h:
            # the body origin's height above the floor when the object stands
            # (robosuite's bottom_offset is off by up to 2.5 cm for these meshes)
            self.rest_h[name] = float(np.clip(pos[2] - self._floor_z(env), 0.02, 0.09))
        return pos, mat

    def _rest(self, env) -> float:
        return self.rest_h.get(self.current, -self._obj_model(env).bottom_offset[2])

    def _obj_model(self, env):
        return env.objects[env.object_to_id[self.current.lower()]]

    def _quadrant(self, env) -> tuple[np.ndarray, np.ndarray]:
        """Low and high x, y corners of the current object's quadrant (as ``env.not_in_bin`` reads them)."""
        i = env.object_to_id[self.current.lower()]
        low = np.array(env.bin2_pos[:2], dtype=np.float64)
        if i in (0, 2):
            low[0] -= env.bin_size[0] / 2
        if i < 2:
            low[1] -= env.bin_size[1] / 2
        return low, low + np.asarray(env.bin_size[:2]) / 2

    def _place(self, env) -> np.ndarray:
        # the quadrant's point nearest the robot, a margin inside its walls:
        # the far quadrant's centre lies at the edge of the Panda's reach
        low, high = self._quadrant(env)
        margin = self._obj_model(env).horizontal_radius + self.wall_margin
        base = env.sim.data.body_xpos[env.sim.model.body_name2id("robot0_base")][:2]
        xy = np.clip(base, low + margin, high - margin)
        z = self._floor_z(env) + self._rest(env) + self.drop
        return np.array([xy[0], xy[1], z])

    def _floor_z(self, env) -> float:
        return float(env.bin2_pos[2] + 0.02)  # the floor slab is 2 cm thick above bin2_pos

    def _safe_z(self, env) -> float:
        # the object's bottom passes 4 cm above the bins' walls (6 cm above the floor)
        bottom = self._floor_z(env) + 0.10 + self.carry_clearance
        return float(bottom + self._rest(env) - self.hand_offset[2])


class PickPlaceCanExpert(_BinExpert):
    """PickPlaceCan: put the can into its quadrant of the right bin.

    Examples:
        >>> PickPlaceCanExpert(seed=0).order
        ('Can',)
    """

    env_name = "robosuite/PickPlaceCan"
    order = ("Can",)

    def _grasp_yaw(self, env, obj_pos, obj_mat, current: float) -> float:
        return current if self.yaw is None else self.yaw  # a cylinder: any closing axis


def _axis_rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


class DoorExpert(_PandaExpert):
    """Door (latched): grasp the lever, turn it past the latch, pull the door open.

    The grasp pose is held fixed in the lever's frame; the hand follows the
    lever as it turns about the latch axis (``handle_qpos`` must pass about
    1.25 rad before the latch clears), then follows the door about its hinge.
    Phases: ``orient`` (turn the hand to point into the door, in quarter
    turns), ``approach`` (in front of the lever), ``insert``, ``grasp``,
    ``turn``, ``pull``; a slipped grasp goes back to ``approach``.

    Examples:
        >>> DoorExpert(seed=0).phase
        'orient'
    """

    env_name = "robosuite/Door"
    _first_phase = "orient"

    def _new_episode(self) -> None:
        super()._new_episode()
        self.lever_x = self._draw(0.085, 0.115, 0.10)  # along the lever, from the latch axis
        self.grasp_dz = self._draw(-0.004, 0.004, 0.0)
        self.depth = self._draw(-0.005, 0.005, 0.0)  # fingers' reach past the lever's centre
        self.standoff = self._draw(0.07, 0.10, 0.08)
        self.close_steps = int(round(self._draw(9, 13, 11)))
        self.turn_to = self._draw(1.40, 1.50, 1.45)
        self.turn_rate = self._draw(0.10, 0.16, 0.12)
        self.pull_rate = self._draw(0.05, 0.08, 0.06)
        self.speed = self._draw(0.75, 1.0, 1.0)
        self.grip_local = None
        self.start_pos = None
        self.waypoint = 0
        self.q_cmd = None

    def _frames(self, env):
        d = env.sim.data
        latch = env.object_body_ids["latch"]
        hinge_id = env.sim.model.joint_name2id(env.door.joints[0])
        return (
            d.xpos[latch].copy(),
            d.xmat[latch].reshape(3, 3).copy(),
            d.xanchor[hinge_id].copy(),
            d.xaxis[hinge_id].copy(),
            float(d.qpos[env.handle_qpos_addr]),
            float(d.qpos[env.hinge_qpos_addr]),
        )

    def _lever_pose(self, env, dq: float, dh: float, local_pos: np.ndarray, local_mat: np.ndarray):
        """World pose of a frame fixed to the lever after turning it by ``dq`` and the door by ``dh``."""
        lpos, lmat, hpos, haxis, _, _ = self._frames(env)
        R = _axis_rot(lmat[:, 1], dq) @ lmat  # the latch turns about its local y
        pos, mat = lpos + R @ local_pos, R @ local_mat
        H = _axis_rot(haxis, dh)
        return hpos + H @ (pos - hpos), H @ mat

    def _act(self, env) -> np.ndarray:
        pos, mat = self._eef(env)
        lpos, lmat, _, _, q, h = self._frames(env)
        if self.phase in ("orient", "approach", "insert", "grasp"):
            # the hand points into the door along the latch axis, fingers closing across
            # the lever's height: turning the lever is then a roll of the wrist
            z = lmat[:, 1]
            # (fingers along the lever's +z: the wrist then has room to roll the full turn)
            x = lmat[:, 2]
            grasp_mat = np.stack([x, np.cross(z, x), z], axis=1)
            grasp = lpos + lmat @ np.array([self.lever_x, -0.10 + self.depth, self.grasp_dz])
            if self.phase == "orient":
                # from gripper-down to pointing into the door is a half turn, whose
                # direction OSC cannot tell; go by quarter turns the wrist can follow
                if self.start_pos is None:
                    self.start_pos = pos
                flipped = _axis_rot(z, math.pi) @ grasp_mat
                waypoints = (flipped, _axis_rot(z, -math.pi / 2) @ flipped, grasp_mat)
                if self._ori_error(mat, waypoints[self.waypoint]) < 0.15:
                    if self.waypoint == len(waypoints) - 1:
                        self._goto("approach")
                    else:
                        self.waypoint += 1
                return self._pose_action(env, self.start_pos, waypoints[self.waypoint], -1.0, 0.5, rot_gain=0.5)
            if self.phase == "approach":
                before = grasp - z * self.standoff
                if np.linalg.norm(before - pos) < 0.012 and self._ori_error(mat, grasp_mat) < 0.12:
                    self._goto("insert")
                return self._pose_action(env, before, grasp_mat, -1.0, self.speed)
            if self.phase == "insert":
                off = (pos - grasp) - z * ((pos - grasp) @ z)
                if np.linalg.norm(off) > 0.02:
                    self._goto("approach")
                elif np.linalg.norm(grasp - pos) < 0.008 or self.phase_t > 30:
                    self._goto("grasp")
                return self._pose_action(env, grasp, grasp_mat, -1.0, self.speed * 0.6)
            # grasp
            if self.phase_t >= self.close_steps:
                # the hand's pose in the lever's frame, held from now on
                self.grip_local = (lmat.T @ (grasp - lpos), lmat.T @ grasp_mat)
                self.q_cmd = None
                self._goto("turn")
            return self._pose_action(env, grasp, grasp_mat, 1.0, 0.5)
        local_pos, local_mat = self.grip_local
        expected, _ = self._lever_pose(env, 0.0, 0.0, local_pos, local_mat)
        if np.linalg.norm(expected - pos) > 0.04:
            self.grip_local = None
            self._goto("approach")  # slipped off the lever
            return self._pose_action(env, pos + np.array([0.0, 0.0, 0.03]), None, -1.0)
        if self.phase == "turn":
            # the commanded angle runs ahead of the lever's by up to 0.35 rad, so a
            # lever slipping in the fingers is still pushed past the latch
            if self.q_cmd is None:
                self.q_cmd = q
            self.q_cmd = min(self.q_cmd + self.turn_rate, self.turn_to + 0.1)
            dq = float(np.clip(self.q_cmd - q, -0.35, 0.35))
            if q > 1.3:
                self._goto("pull")
            target, target_mat = self._lever_pose(env, dq, 0.0, local_pos, local_mat)
            return self._pose_action(env, target, target_mat, 1.0, self.speed)
        # pull: keep the handle down and swing the door about its hinge
        dq = float(np.clip(self.turn_to - q, -self.turn_rate, self.turn_rate))
        dh = float(np.clip(0.39 - h, 0.0, self.pull_rate))
        target, target_mat = self._lever_pose(env, dq, dh, local_pos, local_mat)
        return self._pose_action(env, target, target_mat, 1.0, self.speed)


class NutAssemblyRoundExpert(_PandaExpert):
    """NutAssemblyRound: grasp the nut's handle, turn its handle towards the robot, drop it over the peg.

    With the handle facing the robot the hand stays inside the arm's reach
    when the nut is over the peg (otherwise a joint limit stops it about
    3 cm short). Phases: ``settle`` (the nut comes to rest after reset),
    ``approach``, ``descend``, ``grasp``, ``lift``, ``carry`` (turning the nut
    on the way), ``steady`` (wait until it stops swinging), ``lower``,
    ``release``, ``retreat``; a dropped nut sends it back to ``approach``.

    Examples:
        >>> NutAssemblyRoundExpert(seed=0).phase
        'settle'
    """

    env_name = "robosuite/NutAssemblyRound"
    _first_phase = "settle"

    def _new_episode(self) -> None:
        super()._new_episode()
        self.settle_steps = int(round(self._draw(6, 12, 8)))
        self.handle_x = self._draw(0.06, 0.072, 0.066)  # grasp point on the handle, nut frame
        self.grasp_dz = self._draw(-0.004, 0.003, 0.0)
        self.hover = self._draw(0.06, 0.09, 0.07)
        self.close_steps = int(round(self._draw(9, 13, 11)))
        self.open_steps = int(round(self._draw(5, 9, 7)))
        self.clearance = self._draw(0.03, 0.05, 0.04)
        self.speed = self._draw(0.75, 1.0, 1.0)
        self.yaw = None
        self.final_yaw = None

    def _nut(self, env):
        return self._body_pose(env, env.obj_body_id["RoundNut"])

    def _peg(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[env.peg2_body_id].copy()

    def _act(self, env) -> np.ndarray:
        pos, mat = self._eef(env)
        nut_pos, nut_mat = self._nut(env)
        peg = self._peg(env)
        if self.phase == "settle":
            if self.phase_t >= self.settle_steps:
                self._goto("approach")
            return self._pose_action(env, pos, None, -1.0)
        if self.phase in ("approach", "descend", "grasp"):
            if self.phase == "approach" or self.yaw is None:
                self._plan_yaw(env, nut_pos, nut_mat, mat)
            grasp_mat = _down_frame(self.yaw)
            grasp = nut_pos + nut_mat @ np.array([self.handle_x, 0.0, 0.0]) + np.array([0, 0, self.grasp_dz])
            if self.phase == "approach":
                above = grasp + np.array([0.0, 0.0, self.hover])
                if self._ori_error(mat, grasp_mat) > 0.3:
                    # turn the wrist before travelling: a large turn on the way
                    # folds the arm against the limit of its sixth joint
                    return self._pose_action(env, pos, grasp_mat, -1.0, rot_gain=0.5)
                if np.linalg.norm((above - pos)[:2]) > 0.03:
                    travel = np.array([above[0], above[1], max(pos[2], above[2])])
                    return self._pose_action(env, travel, grasp_mat, -1.0, self.speed)
                if (
                    np.linalg.norm((above - pos)[:2]) < 0.01
                    and abs(above[2] - pos[2]) < 0.03
                    and self._ori_error(mat, grasp_mat) < 0.1
                ):
                    self._goto("descend")
                return self._pose_action(env, above, grasp_mat, -1.0, self.speed)
            if self.phase == "descend":
                if np.linalg.norm((grasp - pos)[:2]) > 0.02:
                    self._goto("approach")
                elif abs(grasp[2] - pos[2]) < 0.006 or (self.phase_t > 30 and grasp[2] - pos[2] > -0.015):
                    self._goto("grasp")
                return self._pose_action(env, grasp, grasp_mat, -1.0, self.speed * 0.6)
            if self.phase_t >= self.close_steps:
                self._goto("lift")
            return self._pose_action(env, grasp, grasp_mat, 1.0, 0.5)
        offset = nut_pos - pos  # the nut's centre from the hand, as it hangs now
        in_hand = np.linalg.norm(offset) < 0.11 and self._finger_gap(env) > 0.004
        if self.phase in ("lift", "carry", "steady", "lower") and not in_hand:
            self.yaw = None
            self._goto("approach")
            return self._pose_action(env, pos + np.array([0.0, 0.0, 0.02]), None, -1.0)
        carry_z = peg[2] + 0.1 + 0.01 + self.clearance  # the nut's bottom above the peg's top
        final_mat = _down_frame(self.final_yaw)
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], carry_z - offset[2]])
            if pos[2] > target[2] - 0.02:
                self._goto("carry")
            return self._pose_action(env, target, _down_frame(self.yaw), 1.0, self.speed * 0.8)
        if self.phase == "carry":
            target = np.array([peg[0] - offset[0], peg[1] - offset[1], carry_z - offset[2]])
            turned = self._ori_error(mat, final_mat) < 0.05
            if np.linalg.norm((peg - nut_pos)[:2]) < 0.01 and turned:
                self._goto("steady")
            return self._pose_action(env, target, final_mat, 1.0, self.speed, rot_gain=0.6)
        if self.phase == "steady":
            target = np.array([peg[0] - offset[0], peg[1] - offset[1], carry_z - offset[2]])
            nut_vel = env.sim.data.cvel[env.obj_body_id["RoundNut"]]
            err = np.linalg.norm((peg - nut_pos)[:2])
            # still (or, under execution noise, as still as it gets) and centred over the peg
            if (np.linalg.norm(nut_vel) < 0.05 and err < 0.006) or (self.phase_t > 20 and err < 0.01):
                self._goto("lower")
            return self._pose_action(env, target, final_mat, 1.0, 0.5)
        if self.phase == "lower":
            floor = env.table_offset[2] + 0.02  # the nut's centre once it rests around the peg
            target = np.array([peg[0] - offset[0], peg[1] - offset[1], floor - offset[2]])
            if np.linalg.norm((peg - nut_pos)[:2]) > 0.015 and nut_pos[2] > peg[2] + 0.1:
                self._goto("steady")
            elif nut_pos[2] < floor + 0.015 or self.phase_t > 60:
                self._goto("release")
            return self._pose_action(env, target, final_mat, 1.0, self.speed * 0.4)
        if self.phase == "release":
            if self.phase_t >= self.open_steps:
                self._goto("retreat")
            return self._pose_action(env, pos, final_mat, -1.0, 0.3)
        up = np.array([pos[0], pos[1], carry_z + 0.05])
        return self._pose_action(env, up, final_mat, -1.0, self.speed * 0.6)

    def _plan_yaw(self, env, nut_pos, nut_mat, mat) -> None:
        """Choose the grasp yaw (fingers across the handle, two choices half a turn
        apart) and the turn that points the handle at the robot, keeping the last
        wrist joint inside its range (it turns by minus the hand's yaw change)."""
        base = env.sim.data.body_xpos[env.sim.model.body_name2id("robot0_base")]
        want = math.atan2(*(base - self._peg(env))[1::-1])  # handle pointing at the robot
        turn = _wrap(want - _yaw_of(nut_mat))
        current = _yaw_of(mat)
        q7 = float(env.robots[0]._joint_positions[6])
        low, high = -2.7, 2.7
        best = None
        for k in (0.0, math.pi):
            d1 = _wrap(_yaw_of(nut_mat, axis=1) + k - current)
            q_grasp = q7 - d1
            if not low < q_grasp < high:
                continue
            d2 = q_grasp - float(np.clip(q_grasp - turn, low, high))  # the turn the wrist allows
            cost = abs(d1) + 3.0 * abs(turn - d2)
            if best is None or cost < best[0]:
                best = (cost, d1, d2)
        if best is None:  # neither grasp fits the wrist: take the nearer one, no turn
            d1 = _wrap(_yaw_of(nut_mat, axis=1) - current) % math.pi
            d1 = d1 - math.pi if d1 > math.pi / 2 else d1
            best = (0.0, d1, 0.0)
        _, d1, d2 = best
        self.yaw = current + d1
        self.final_yaw = self.yaw + d2


class PickPlaceChainExpert(_BinExpert):
    """PickPlace, four objects in the chain's order: Cereal, Milk, Bread, Can.

    The cereal goes first: once knocked flat it cannot be grasped (the hand
    opens 8 cm). For each object the closing axis is chosen among those the
    hand can span (the cereal box only across its 3 cm side) to keep the
    fingers away from its neighbours and the bin's walls; a missed grasp is
    seen from the fingers and retried. About 700-1000 steps for all four.

    Examples:
        >>> PickPlaceChainExpert(seed=0).order
        ('Cereal', 'Milk', 'Bread', 'Can')
    """

    env_name = "robosuite/PickPlace"
    order = ("Cereal", "Milk", "Bread", "Can")
    #: half extents (m) along the object body's x and y (the cereal's and the bread's
    #: meshes are turned 90 degrees in their bodies), and the closing axes the hand can span
    _SHAPES = {
        "Cereal": ((0.05, 0.015), (1,)),
        "Milk": ((0.02, 0.02), (0, 1)),
        "Bread": ((0.024, 0.02), (0, 1)),
        "Can": ((0.025, 0.025), None),  # round: any yaw
    }

    def _grasp_yaw(self, env, obj_pos, obj_mat, current: float) -> float:
        (hx, hy), axes = self._SHAPES[self.current]
        if axes is None:
            candidates = [(current + k * math.pi / 8, 0.025) for k in range(-4, 4)]
        else:
            candidates = []
            for axis in axes:
                base_yaw = _yaw_of(obj_mat, axis=axis)
                yaw = _nearest_yaw(base_yaw, current, math.pi)
                candidates.append((yaw, (hx, hy)[axis]))
        others = [
            env.sim.data.body_xpos[env.obj_body_id[o.name]][:2]
            for o in env.objects
            if o.name != self.current
        ]
        low = np.array([env.bin1_pos[0] - env.bin_size[0] / 2, env.bin1_pos[1] - env.bin_size[1] / 2])
        high = low + np.asarray(env.bin_size[:2])

        def finger_clearances(yaw: float, half: float) -> list[float]:
            u = np.array([math.cos(yaw), math.sin(yaw)])
            out = []
            for sign in (1.0, -1.0):
                finger = obj_pos[:2] + sign * u * (half + 0.02)
                worst = min(float(np.min(finger - low)), float(np.min(high - finger)))
                for other in others:
                    worst = min(worst, float(np.linalg.norm(finger - other)) - 0.03)
                out.append(worst)
            return out

        def clearance(yaw: float, half: float) -> float:
            return min(finger_clearances(yaw, half))

        if self.yaw is not None and self.phase != "approach":
            return self.yaw
        q7 = float(env.robots[0]._joint_positions[6])  # turns by minus the hand's yaw change

        def score(yaw: float, half: float) -> float:
            wrist = 0.0 if abs(q7 - (yaw - current)) < 2.6 else -1.0
            return clearance(yaw, half) - 0.02 * abs(yaw - current) + wrist

        _, yaw, half = max((score(y, h), y, h) for y, h in candidates)
        # slide the grasp centre away from a crowded finger: the far finger may
        # come as close as the object's face, the near one gains the room
        plus, minus = finger_clearances(yaw, half)
        room = min(max(0.0, 0.035 - half), 0.025)
        need = float(np.clip(0.015 - min(plus, minus), 0.0, room) + self.retries * 0.01)
        u = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        self.grasp_shift = -u * min(need, room) if plus < minus else u * min(need, room)
        return yaw

    #: grasp height above the floor for the tall objects standing up (near their top:
    #: the hand then stays inside the arm's reach at the far side of the bin)
    _GRIP_HEIGHT = {"Cereal": 0.115, "Milk": 0.12}

    def _grasp_point(self, env, obj_pos: np.ndarray, obj_mat: np.ndarray) -> np.ndarray:
        point = super()._grasp_point(env, obj_pos, obj_mat) + self.grasp_shift
        height = self._GRIP_HEIGHT.get(self.current)
        rest = self.rest_h.get(self.current)
        if height is not None and rest is not None and obj_pos[2] - self._floor_z(env) > 0.8 * rest and obj_mat[2, 2] > 0.9:
            point[2] = max(point[2], self._floor_z(env) + height)
        return point

    def _grasp_frame(self, env, obj_pos: np.ndarray) -> np.ndarray:
        # the far side of the bin is at the edge of the arm's reach with the hand
        # pointing straight down: lean it out by up to 30 degrees there
        base = env.sim.data.body_xpos[env.sim.model.body_name2id("robot0_base")]
        out = obj_pos[:2] - base[:2]
        dist = float(np.linalg.norm(out))
        lean = math.radians(30.0) * float(np.clip((dist - 0.68) / 0.10, 0.0, 1.0))
        if lean == 0.0:
            return _down_frame(self.yaw)
        r = out / dist
        z = np.array([math.sin(lean) * r[0], math.sin(lean) * r[1], -math.cos(lean)])
        return _down_frame(self.yaw, tilt=z)

    def _new_episode(self) -> None:
        super()._new_episode()
        self.grasp_shift = np.zeros(3)
        self.retries = 0

    def _carry_mat(self, env, mat: np.ndarray) -> np.ndarray:
        # crossing from one bin to the other turns the first joint by up to a
        # radian; holding the hand's world yaw would drive the last wrist joint
        # into its limit, so let the object turn in the hand and steer that joint
        # back towards the middle of its range instead
        q7 = float(env.robots[0]._joint_positions[6])
        return _down_frame(_yaw_of(mat) + 0.5 * (q7 - float(np.clip(q7, -1.8, 1.8))))

    def _in_hand(self, env, obj_pos: np.ndarray, pos: np.ndarray) -> bool:
        # a tall box swings about the fingers: trust the fingers (not closed on
        # nothing) more than the object's distance
        return np.linalg.norm(obj_pos - pos) < 0.08 and self._finger_gap(env) > 0.008


# --------------------------------------------------------------------------
# gymnasium-robotics Fetch (v4, 50-step episodes)
# --------------------------------------------------------------------------


class _FetchExpert(ScriptedExpert):
    """Helpers shared by the Fetch experts: 4-d action, gripper +1 closes."""

    action_dim = 4

    def _new_episode(self) -> None:
        super()._new_episode()
        # the mocap lags its target: a proportional gain above 1 settles faster
        self.gain = self._draw(1.6, 2.2, 1.8)

    def _sim_time(self, env) -> float:
        return env.data.time

    def _state(self, env) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Gripper position, object position, goal, finger opening (metres)."""
        obs = env._get_obs()["observation"]
        goal = np.asarray(env.goal, dtype=np.float64).copy()
        if not env.has_object:  # FetchReach: gripper pos, finger joints, velocities
            return obs[0:3].copy(), obs[0:3].copy(), goal, float(obs[3] + obs[4])
        return obs[0:3].copy(), obs[3:6].copy(), goal, float(obs[9] + obs[10])

    def _move(self, grip: np.ndarray, target: np.ndarray, gripper: float, max_speed: float = 1.0) -> np.ndarray:
        d = (np.asarray(target) - grip) * (self.gain / _POS_SCALE)
        norm = np.max(np.abs(d))
        if norm > max_speed:
            d *= max_speed / norm
        return np.concatenate([d, [gripper]])


class FetchReachExpert(_FetchExpert):
    """FetchReach: move the gripper to the goal and hold it there.

    Examples:
        >>> FetchReachExpert(seed=0).action_dim
        4
    """

    env_name = "gym/FetchReach"
    _first_phase = "reach"

    def _new_episode(self) -> None:
        super()._new_episode()
        self.speed = self._draw(0.6, 1.0, 1.0)

    def _act(self, env) -> np.ndarray:
        grip, _, goal, _ = self._state(env)
        return self._move(grip, goal, -1.0, self.speed)


class FetchPushExpert(_FetchExpert):
    """FetchPush: get behind the block (seen from the goal), lower, push, stop at the goal.

    Phases: ``approach`` (high, behind the block), ``lower``, ``push``
    (re-aimed every step; it rises and re-approaches when the block drifts off
    the line), ``hold`` (within 1.5 cm of the goal).

    Examples:
        >>> FetchPushExpert(seed=0).action_dim
        4
    """

    env_name = "gym/FetchPush"
    _BLOCK_HALF = 0.025

    def _new_episode(self) -> None:
        super()._new_episode()
        self.back = self._draw(0.055, 0.07, 0.06)
        # the fingers reach ~4 cm below the grip site: pass over the block higher than that
        self.hover = self._draw(0.07, 0.09, 0.08)
        self.push_speed = self._draw(0.5, 0.8, 0.6)

    def _act(self, env) -> np.ndarray:
        grip, obj, goal, _ = self._state(env)
        to_goal = (goal - obj)[:2]
        dist = float(np.linalg.norm(to_goal))
        if dist < 0.015:
            self._goto("hold")
        if self.phase == "hold":
            if dist > 0.03:
                self._goto("approach")
            up = np.array([grip[0], grip[1], obj[2] + 0.02])
            return self._move(grip, up, 1.0, 0.3) * np.array([0, 0, 1, 1])
        u = to_goal / max(dist, 1e-6)
        behind = np.array([*(obj[:2] - u * self.back), obj[2]])
        rel = (obj - grip)[:2]
        lateral = abs(rel[0] * u[1] - rel[1] * u[0])
        along = float(rel @ u)
        if self.phase == "approach":
            target = behind + np.array([0.0, 0.0, self.hover])
            if grip[2] < target[2] - 0.015 and np.linalg.norm((target - grip)[:2]) > 0.02:
                # rise on the spot first: a straight line would sweep through the block
                return self._move(grip, np.array([grip[0], grip[1], target[2]]), 1.0)
            if np.linalg.norm((target - grip)[:2]) < 0.01:
                self._goto("lower")
            return self._move(grip, target, 1.0)
        if self.phase == "lower":
            if np.linalg.norm((behind - grip)[:2]) > 0.02:
                self._goto("approach")
            elif grip[2] - obj[2] < 0.01:
                self._goto("push")
            return self._move(grip, behind, 1.0)
        # push: the fingertip aims through the block's centre towards the goal
        if lateral > 0.012 or along < 0.01:
            self._goto("approach")
            return self._move(grip, grip + np.array([0.0, 0.0, 0.05]), 1.0)
        contact = self._BLOCK_HALF + 0.01
        # slow down near the goal: the block slides on after the last touch
        step = min(0.5 * dist, 0.03)
        speed = self.push_speed * float(np.clip(dist / 0.06, 0.3, 1.0))
        target = np.array([*(obj[:2] - u * contact + u * step), obj[2]])
        # steer the line: push slightly across to cancel the block's lateral offset
        target[:2] += (rel - along * u) * 1.0
        return self._move(grip, target, 1.0, speed)


class FetchPickAndPlaceExpert(_FetchExpert):
    """FetchPickAndPlace: above the block, descend, close, carry to the goal, hold.

    Phases: ``approach``, ``descend``, ``grasp``, ``carry`` (back to
    ``approach`` when the block is not between the fingers).

    Examples:
        >>> FetchPickAndPlaceExpert(seed=0).action_dim
        4
    """

    env_name = "gym/FetchPickAndPlace"

    def _new_episode(self) -> None:
        super()._new_episode()
        self.hover = self._draw(0.03, 0.06, 0.04)
        self.close_steps = int(round(self._draw(3, 5, 4)))
        # the fingertips reach the table when the grip site is ~5 mm below the block's centre
        self.grasp_dz = self._draw(0.0, 0.008, 0.004)

    def _act(self, env) -> np.ndarray:
        grip, obj, goal, opening = self._state(env)
        grasp = obj + np.array([0.0, 0.0, self.grasp_dz])
        if self.phase == "descend":
            self.last_opening = opening
        if self.phase == "approach":
            target = grasp + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((target - grip)[:2]) < 0.01 and grip[2] - grasp[2] < self.hover + 0.02:
                self._goto("descend")
            return self._move(grip, target, -1.0)
        if self.phase == "descend":
            if np.linalg.norm((grasp - grip)[:2]) > 0.02:
                self._goto("approach")
            elif abs(grasp[2] - grip[2]) < 0.01:
                self._goto("grasp")
            return self._move(grip, grasp, -1.0)
        if self.phase == "grasp":
            # closed once the fingers stop moving on the block (or close on nothing)
            settled = self.phase_t >= 3 and abs(opening - self.last_opening) < 0.001
            self.last_opening = opening
            if (settled and self.phase_t >= self.close_steps) or self.phase_t >= 15:
                self._goto("carry")
            return self._move(grip, grasp, 1.0)
        # carry
        if np.linalg.norm(obj - grip) > 0.03 or opening < 0.02:
            self._goto("approach")
            return self._move(grip, grip + np.array([0.0, 0.0, 0.03]), -1.0)
        return self._move(grip, goal + (grip - obj), 1.0)


# --------------------------------------------------------------------------
# running an expert as a TorchRL policy
# --------------------------------------------------------------------------


def _base_env(env):
    return env.base_env if hasattr(env, "base_env") else env


def _sim_env_of(env):
    sim_env = getattr(_base_env(env), "sim_env", None)
    if sim_env is None:
        raise TypeError(
            f"{type(_base_env(env)).__name__} exposes no `sim_env`: scripted experts read the raw "
            "simulator (robosuite env or gymnasium .unwrapped env) through base_env.sim_env"
        )
    return sim_env


def infer_env_name(env) -> str:
    """The registry name of one of our envs (``"robosuite/Lift"``, ``"gym/FetchPush"``).

    Raises:
        ValueError: when ``env`` is not a robosuite or Fetch env of this toolkit.

    Examples:
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> infer_env_name(GymRoboticsEnv("FetchReach-v4"))
        'gym/FetchReach'
    """
    base = _base_env(env)
    task = getattr(base, "task", None)
    if task is not None and hasattr(task, "name") and hasattr(base, "sim_env"):
        return f"robosuite/{task.name}"
    spec = getattr(getattr(base, "_env", None), "spec", None)
    if spec is not None and spec.id:
        return f"gym/{spec.id.split('-v')[0]}"
    raise ValueError(f"cannot tell the registry name of {type(base).__name__}; pass env_name=")


class ExpertPolicy(TensorDictModuleBase):
    """A scripted expert as a policy for an in-process env (TensorDictModule-like).

    Reads the simulator behind ``env`` (``env.base_env.sim_env``), writes the
    expert's clean action under ``expert_key`` and the executed action
    (:attr:`ScriptedExpert.executed`, the clean action unless the expert
    steers a recovery, plus Gaussian noise of std ``noise_std``, clipped to [-1, 1])
    under ``"action"``. A new episode is noticed from the simulator's clock,
    so ``env.rollout(n, policy)`` works across resets. Not picklable into
    worker processes: there, use :class:`ExpertAction` + :class:`CopyExpertAction`.

    Args:
        env: one of our envs (``make_env(...)``), transformed or not.
        env_name: registry name of its expert; inferred from ``env`` when
            ``None``. Defaults to ``None``.

    Keyword Args:
        seed: seed of the expert's and the noise's randomness. Defaults to ``0``.
        noise_std: std of the execution noise. Defaults to ``0.0``.
        action_key: where the executed action goes. Defaults to ``"action"``.
        expert_key: where the clean label goes. Defaults to :data:`EXPERT_ACTION_KEY`.
        expert_kwargs: more keyword arguments for the expert (e.g. ``missed_grasps``).
            Defaults to ``None``.

    Examples:
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> env = GymRoboticsEnv("FetchReach-v4")
        >>> policy = ExpertPolicy(env, "gym/FetchReach", noise_std=0.1)
        >>> td = env.rollout(3, policy, break_when_any_done=False)
        >>> td["expert", "action"].shape
        torch.Size([3, 4])
    """

    def __init__(
        self,
        env,
        env_name: str | None = None,
        *,
        seed: int = 0,
        noise_std: float = 0.0,
        action_key="action",
        expert_key=EXPERT_ACTION_KEY,
        expert_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        if noise_std < 0:
            raise ValueError(f"ExpertPolicy: noise_std={noise_std} must be >= 0")
        self.__dict__["env"] = env  # a reference, not a submodule of the policy
        self.env_name = env_name if env_name is not None else infer_env_name(env)
        self.expert = make_expert(self.env_name, seed=seed, **(expert_kwargs or {}))
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng([seed, 7])
        self.action_key = action_key
        self.expert_key = expert_key
        self.in_keys: list = []
        self.out_keys = [action_key, expert_key]

    def reset(self) -> None:
        """Start a new episode now (the clock check does this by itself)."""
        self.expert.reset()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        clean = self.expert.act(_sim_env_of(self.env))
        executed = self.expert.executed
        if self.noise_std > 0:
            executed = np.clip(executed + self._rng.normal(0.0, self.noise_std, clean.shape), -1.0, 1.0)
        device = tensordict.device
        tensordict.set(self.expert_key, torch.as_tensor(clean, dtype=torch.float32, device=device))
        tensordict.set(self.action_key, torch.as_tensor(executed, dtype=torch.float32, device=device))
        return tensordict


class ExpertAction(Transform):
    """Writes a scripted expert's next action under :data:`EXPERT_ACTION_KEY` at reset and after each step.

    Append it to an env (inside each ``ParallelEnv`` worker, so the expert
    lives next to its simulator); the policy then only copies the label to
    ``"action"`` (:class:`CopyExpertAction`). The expert reads
    ``parent.base_env.sim_env``; it is reset at every env reset, and its own
    randomness runs on from ``seed`` across episodes.

    Args:
        env_name: registry name of the env, e.g. ``"robosuite/Lift"``.
        seed: seed of the expert's randomness. Defaults to ``0``.

    Keyword Args:
        out_key: where the label goes. Defaults to :data:`EXPERT_ACTION_KEY`.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> env = TransformedEnv(GymRoboticsEnv("FetchReach-v4"), ExpertAction("gym/FetchReach", seed=1))
        >>> td = env.rollout(3, CopyExpertAction())
        >>> bool((td["action"] == td["expert", "action"]).all())
        True
    """

    def __init__(self, env_name: str, seed: int = 0, *, out_key=EXPERT_ACTION_KEY) -> None:
        super().__init__(in_keys=[], out_keys=[out_key])
        self.env_name = env_name
        self.seed = int(seed)
        self.expert = make_expert(env_name, seed=self.seed)
        self.out_key = out_key

    def _label(self, out: TensorDictBase) -> TensorDictBase:
        action = self.expert.act(_sim_env_of(self.parent))
        out.set(self.out_key, torch.as_tensor(action, dtype=torch.float32, device=out.device))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.expert.reset()
        return self._label(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self.parent.full_action_spec["action"]
        if action_spec.shape[-1] != self.expert.action_dim:
            raise ValueError(
                f"ExpertAction({self.env_name!r}): the env's action has {action_spec.shape[-1]} "
                f"entries, the expert writes {self.expert.action_dim}"
            )
        observation_spec[self.out_key] = action_spec.clone()
        return observation_spec


class CopyExpertAction(TensorDictModuleBase):
    """Policy that executes the label :class:`ExpertAction` wrote, plus optional noise.

    Args:
        noise_std: std of the Gaussian execution noise (the result is clipped
            to [-1, 1]). Defaults to ``0.0``.

    Keyword Args:
        in_key: the label. Defaults to :data:`EXPERT_ACTION_KEY`.
        out_key: the executed action. Defaults to ``"action"``.
        generator: torch generator for the noise. Defaults to ``None``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("expert", "action"): torch.zeros(2, 7)}, batch_size=[2])
        >>> CopyExpertAction(noise_std=0.1)(td)["action"].shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        noise_std: float = 0.0,
        *,
        in_key=EXPERT_ACTION_KEY,
        out_key="action",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if noise_std < 0:
            raise ValueError(f"CopyExpertAction: noise_std={noise_std} must be >= 0")
        self.noise_std = float(noise_std)
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = tensordict.get(self.in_keys[0], None)
        if label is None:
            raise KeyError(
                f"CopyExpertAction: no {self.in_keys[0]!r} in the tensordict; append "
                "ExpertAction(env_name) to the env (inside each worker)"
            )
        action = label
        if self.noise_std > 0:
            noise = torch.randn(label.shape, generator=self.generator, dtype=label.dtype, device=label.device)
            action = (label + self.noise_std * noise).clamp(-1.0, 1.0)
        tensordict.set(self.out_keys[0], action)
        return tensordict


class ExpertEnvFactory:
    """Picklable env factory for worker processes: ``make_env(env_name, **env_kwargs)`` + :class:`ExpertAction`.

    Args:
        env_name: registry name, e.g. ``"robosuite/Lift"``.
        seed: seed of the expert's randomness. Defaults to ``0``.
        **env_kwargs: passed to :func:`~worldagen_rl.envs.registry.make_env`.

    Examples:
        >>> factory = ExpertEnvFactory("gym/FetchReach", cameras=())
        >>> env = factory()
        >>> env.rollout(2, CopyExpertAction(), break_when_any_done=False)["expert", "action"].shape
        torch.Size([2, 4])
        >>> env.close()
    """

    def __init__(self, env_name: str, seed: int = 0, **env_kwargs) -> None:
        self.env_name = env_name
        self.seed = int(seed)
        self.env_kwargs = env_kwargs

    def __call__(self):
        from torchrl.envs import TransformedEnv

        from worldagen_rl.envs.registry import make_env

        env = make_env(self.env_name, **self.env_kwargs)
        return TransformedEnv(env, ExpertAction(self.env_name, self.seed))


# --------------------------------------------------------------------------
# registry of experts
# --------------------------------------------------------------------------

_EXPERTS: dict[str, type[ScriptedExpert]] = {
    cls.env_name: cls
    for cls in (LiftExpert, StackExpert, PickPlaceCanExpert, PickPlaceChainExpert, DoorExpert, NutAssemblyRoundExpert, FetchReachExpert, FetchPushExpert, FetchPickAndPlaceExpert)
}


def list_experts() -> list[str]:
    """Env names that have a scripted expert, sorted."""
    return sorted(_EXPERTS)


def takes_missed_grasps(env_name: str) -> bool:
    """Whether ``env_name``'s expert can begin episodes with a missed grasp (``missed_grasps``).

    Examples:
        >>> takes_missed_grasps("robosuite/Lift"), takes_missed_grasps("robosuite/Door")
        (True, False)
    """
    return issubclass(_EXPERTS.get(env_name, ScriptedExpert), LiftExpert)


def make_expert(env_name: str, seed: int = 0, **kwargs) -> ScriptedExpert:
    """The scripted expert for ``env_name`` (a registry name such as ``"robosuite/Lift"``).

    Args:
        env_name: registry name of the env.
        seed: seed of the expert's own randomness. Defaults to ``0``.
        **kwargs: passed to the expert's constructor (e.g. ``randomize=False``).

    Raises:
        ValueError: naming ``env_name`` and the envs that have an expert.

    Examples:
        >>> make_expert("robosuite/Lift", seed=3).env_name
        'robosuite/Lift'
    """
    try:
        cls = _EXPERTS[env_name]
    except KeyError:
        raise ValueError(
            f"no scripted expert for env {env_name!r}; experts exist for: {', '.join(list_experts())}"
        ) from None
    return cls(seed=seed, **kwargs)
