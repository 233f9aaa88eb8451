"""gymnasium-robotics Fetch (v4, 50-step episodes): Reach, Push, PickAndPlace.

A 4-d action: position delta (3, 1 = 5 cm of the mocap target) and the
gripper in the toolkit's convention (+1 close).

Examples:
    >>> [cls.env_name for cls in (FetchReachExpert, FetchPushExpert, FetchPickAndPlaceExpert)]
    ['gym/FetchReach', 'gym/FetchPush', 'gym/FetchPickAndPlace']
"""

from __future__ import annotations

import numpy as np

from worldagen_rl.envs.experts.base import ScriptedExpert, register_expert

# Fetch scales [-1, 1] to these position deltas (m).
_POS_SCALE = 0.05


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


@register_expert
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


@register_expert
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


@register_expert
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

