"""robosuite NutAssemblyRound: carry the round nut by its handle and drop it over the peg.

Examples:
    >>> NutAssemblyRoundExpert.env_name
    'robosuite/NutAssemblyRound'
"""

from __future__ import annotations

import math

import numpy as np

from worldagen_rl.envs.experts.base import register_expert
from worldagen_rl.envs.experts.panda import PandaExpert, down_frame, wrap_angle, yaw_of


@register_expert
class NutAssemblyRoundExpert(PandaExpert):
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
            grasp_mat = down_frame(self.yaw)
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
        final_mat = down_frame(self.final_yaw)
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], carry_z - offset[2]])
            if pos[2] > target[2] - 0.02:
                self._goto("carry")
            return self._pose_action(env, target, down_frame(self.yaw), 1.0, self.speed * 0.8)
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
        turn = wrap_angle(want - yaw_of(nut_mat))
        current = yaw_of(mat)
        q7 = float(env.robots[0]._joint_positions[6])
        low, high = -2.7, 2.7
        best = None
        for k in (0.0, math.pi):
            d1 = wrap_angle(yaw_of(nut_mat, axis=1) + k - current)
            q_grasp = q7 - d1
            if not low < q_grasp < high:
                continue
            d2 = q_grasp - float(np.clip(q_grasp - turn, low, high))  # the turn the wrist allows
            cost = abs(d1) + 3.0 * abs(turn - d2)
            if best is None or cost < best[0]:
                best = (cost, d1, d2)
        if best is None:  # neither grasp fits the wrist: take the nearer one, no turn
            d1 = wrap_angle(yaw_of(nut_mat, axis=1) - current) % math.pi
            d1 = d1 - math.pi if d1 > math.pi / 2 else d1
            best = (0.0, d1, 0.0)
        _, d1, d2 = best
        self.yaw = current + d1
        self.final_yaw = self.yaw + d2

