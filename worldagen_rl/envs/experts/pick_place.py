"""robosuite pick-and-place tasks: one phase machine (pick, carry, place) for Stack, PickPlaceCan, PickPlace.

Examples:
    >>> [cls.env_name for cls in (StackExpert, PickPlaceCanExpert, PickPlaceChainExpert)]
    ['robosuite/Stack', 'robosuite/PickPlaceCan', 'robosuite/PickPlace']
"""

from __future__ import annotations

import math

import numpy as np

from worldagen_rl.envs.experts.base import register_expert
from worldagen_rl.envs.experts.panda import PandaExpert, down_frame, nearest_yaw, yaw_of


class _PandaPickPlace(PandaExpert):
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
        return nearest_yaw(yaw_of(obj_mat), current, math.pi / 2)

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
            self.yaw = self._grasp_yaw(env, obj_pos, obj_mat, yaw_of(mat))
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
        return down_frame(self.yaw)

    def _carry_mat(self, env, mat: np.ndarray) -> np.ndarray:
        return down_frame(self.yaw)

    def _hold_mat(self, mat: np.ndarray) -> np.ndarray:
        return down_frame(yaw_of(mat))


@register_expert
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


@register_expert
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



@register_expert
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
                base_yaw = yaw_of(obj_mat, axis=axis)
                yaw = nearest_yaw(base_yaw, current, math.pi)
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
            return down_frame(self.yaw)
        r = out / dist
        z = np.array([math.sin(lean) * r[0], math.sin(lean) * r[1], -math.cos(lean)])
        return down_frame(self.yaw, tilt=z)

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
        return down_frame(yaw_of(mat) + 0.5 * (q7 - float(np.clip(q7, -1.8, 1.8))))

    def _in_hand(self, env, obj_pos: np.ndarray, pos: np.ndarray) -> bool:
        # a tall box swings about the fingers: trust the fingers (not closed on
        # nothing) more than the object's distance
        return np.linalg.norm(obj_pos - pos) < 0.08 and self._finger_gap(env) > 0.008

