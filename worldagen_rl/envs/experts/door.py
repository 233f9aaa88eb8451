"""robosuite Door (latched): turn the lever past the latch, then pull the door about its hinge.

Examples:
    >>> DoorExpert.env_name
    'robosuite/Door'
"""

from __future__ import annotations

import math

import numpy as np

from worldagen_rl.envs.experts.base import register_expert
from worldagen_rl.envs.experts.panda import PandaExpert, axis_rot


@register_expert
class DoorExpert(PandaExpert):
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
        R = axis_rot(lmat[:, 1], dq) @ lmat  # the latch turns about its local y
        pos, mat = lpos + R @ local_pos, R @ local_mat
        H = axis_rot(haxis, dh)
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
                flipped = axis_rot(z, math.pi) @ grasp_mat
                waypoints = (flipped, axis_rot(z, -math.pi / 2) @ flipped, grasp_mat)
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

