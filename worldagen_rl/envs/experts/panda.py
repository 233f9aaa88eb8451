"""The Panda arm under robosuite's OSC_POSE controller: frames, rotations, and the experts' base class.

Shared by every expert that drives a Panda with OSC_POSE (robosuite's tasks
here, and LIBERO's, which run on robosuite too).

Examples:
    >>> yaw = yaw_of(down_frame(0.3))
    >>> round(yaw, 6)
    0.3
"""

from __future__ import annotations

import math

import numpy as np

from worldagen_rl.envs.experts.base import ScriptedExpert

# OSC_POSE scales [-1, 1] to these deltas (robosuite's BASIC controller).
_POS_SCALE = 0.05
_ROT_SCALE = 0.5


def quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of the unit quaternion ``q`` in MuJoCo's (w, x, y, z) order.

    Examples:
        >>> quat_wxyz_to_mat(np.array([1.0, 0.0, 0.0, 0.0])).tolist() == np.eye(3).tolist()
        True
    """
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of the rotation matrix ``R`` (angle in [0, pi]).

    Examples:
        >>> np.round(rotvec(axis_rot(np.array([0.0, 0.0, 1.0]), 0.5)), 6).tolist()
        [0.0, 0.0, 0.5]
    """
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


def wrap_angle(angle: float) -> float:
    """``angle`` brought into [-pi, pi).

    Examples:
        >>> round(wrap_angle(3 * math.pi / 2), 6) == round(-math.pi / 2, 6)
        True
    """
    return (angle + math.pi) % (2 * math.pi) - math.pi


def down_frame(yaw: float, tilt: np.ndarray | None = None) -> np.ndarray:
    """Gripper-down orientation whose fingers close along world direction ``yaw``.

    The Panda's grip site closes its fingers along its local x axis and
    points its local z axis out of the hand; ``tilt`` (a direction) replaces
    the straight-down z axis.

    Examples:
        >>> down_frame(0.0)[:, 2].tolist()
        [0.0, 0.0, -1.0]
    """
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0]) if tilt is None else tilt / np.linalg.norm(tilt)
    x = x - z * (x @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def nearest_yaw(candidate: float, current: float, period: float) -> float:
    """The angle ``candidate + k * period`` closest to ``current``.

    Examples:
        >>> round(nearest_yaw(0.1, math.pi / 2, math.pi / 2), 6)
        1.670796
    """
    return current + wrap_angle((candidate - current) * (2 * math.pi / period)) * period / (2 * math.pi)


def yaw_of(mat: np.ndarray, axis: int = 0) -> float:
    """World yaw of the column ``axis`` of the rotation matrix ``mat``.

    Examples:
        >>> round(yaw_of(down_frame(1.2)), 6)
        1.2
    """
    v = mat[:, axis]
    return math.atan2(v[1], v[0])


def axis_rot(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` about the vector ``axis`` (Rodrigues; ``axis`` need not be unit).

    Examples:
        >>> np.round(axis_rot(np.array([0.0, 0.0, 2.0]), math.pi / 2) @ [1.0, 0.0, 0.0], 6).tolist()
        [0.0, 1.0, 0.0]
    """
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


class PandaExpert(ScriptedExpert):
    """Base of the experts that drive a Panda with OSC_POSE: hand pose, finger gap, pose-servo actions.

    Subclasses implement :meth:`~worldagen_rl.envs.experts.base.ScriptedExpert._act`
    (and register with :func:`~worldagen_rl.envs.experts.base.register_expert`).

    Examples:
        >>> PandaExpert.action_dim
        7
    """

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
            quat_wxyz_to_mat(env.sim.data.body_xquat[body_id]),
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
            drot = rotvec(target_mat @ mat.T) * (rot_gain / _ROT_SCALE)
            drot = np.clip(drot, -1.0, 1.0)
        return np.concatenate([dpos, drot, [gripper]])

    @staticmethod
    def _ori_error(env_mat: np.ndarray, target_mat: np.ndarray) -> float:
        return float(np.linalg.norm(rotvec(target_mat @ env_mat.T)))

