"""robosuite Lift: the cube-lifting expert, and the missed grasps it can show and recover from.

Examples:
    >>> LiftExpert(seed=0, missed_grasps=0.5).missed_grasps
    0.5
"""

from __future__ import annotations

import math

import numpy as np

from worldagen_rl.envs.experts.base import register_expert
from worldagen_rl.envs.experts.panda import PandaExpert, down_frame, nearest_yaw, yaw_of


@register_expert
class LiftExpert(PandaExpert):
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
    shows_missed_grasps = True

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
            self.yaw = nearest_yaw(yaw_of(cube_mat), yaw_of(mat), math.pi / 2)
        target_mat = down_frame(self.yaw)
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

