"""Scripted experts for LIBERO pick-and-place tasks (LIBERO-Object, LIBERO-Spatial, LIBERO-Goal's).

An expert reads the task's BDDL goal (``env.parsed_problem["goal_state"]``
of LIBERO's env, e.g. ``["in", "alphabet_soup_1", "basket_1_contain_region"]``
or ``["on", "akita_black_bowl_1", "plate_1"]``) and the scene's poses from the
simulator: the object poses are the ones LIBERO's observation dict copies
(``<obj>_pos`` / ``<obj>_quat`` are ``body_xpos`` / ``body_xquat`` of
``env.obj_body_id[obj]``, ``robot0_eef_pos`` the grip site, ``robot0_gripper_qpos``
the finger joints), read straight from ``sim.data`` so that no observation
has to be computed; a region's position is its site's. It returns LIBERO's
OSC_POSE action: 7 floats in [-1, 1], position delta (3, 1 = 5 cm),
axis-angle delta in the world frame (3, 1 = 0.5 rad), gripper (+1 close, -1 open).

The phase machine is the robosuite experts' pick-and-place one
(:class:`~worldagen_rl.envs.experts._PandaPickPlace`: approach, descend,
grasp, lift, carry, lower, release, retreat; a grasp that fails sends it
back to ``approach``). What is LIBERO's own is the plan, made from the
objects' collision geometry (their mesh vertices in the world):

* a grasp across the object's narrowest horizontal width, at its middle or
  3.5 cm below its top, whichever is higher; an object wider than the open
  hand (a bowl) is taken by its rim, on the side with most free room;
* travel heights that clear every object on the way (the hand's, and once
  the object is held, its bottom's);
* the place: the goal region's site (``In``: dropped from 3 cm above the
  container's rim) or the target object's centre (``On``: set down 1 cm
  above its top).

Execution noise is added by the caller (``collect_demos``, ``ExpertPolicy``),
as for every expert. ``missed_grasps`` is the robosuite experts' mechanism
(:class:`~worldagen_rl.envs.experts.LiftExpert`'s ``_steer``, imported):
that share of episodes first executes a steered attempt whose grasp point
is beside the object (across the fingers, past the object's half width by
1.2-2.5 cm, so the fingers close on air), closes and rises 8-40 steps with
the empty hand; the labels are this expert's own recovery all along.

Examples:
    >>> expert = LiberoObjectExpert(seed=0)
    >>> expert.action_dim, expert.phase
    (7, 'approach')
    >>> LiberoSpatialExpert(seed=0, missed_grasps=1.0).steered
    True
"""

from __future__ import annotations

import math
import os

import mujoco
import numpy as np

from worldagen_rl.envs.experts.base import register_expert
from worldagen_rl.envs.experts.lift import LiftExpert
from worldagen_rl.envs.experts.panda import down_frame, nearest_yaw, wrap_angle
from worldagen_rl.envs.experts.pick_place import _PandaPickPlace

__all__ = [
    "LIBERO_EXPERTS",
    "SETTLE_ACTION",
    "demonstration_start",
    "make_task_env",
    "run_episode",
    "LiberoGoalExpert",
    "LiberoObjectExpert",
    "LiberoPickPlaceExpert",
    "LiberoSpatialExpert",
    "libero_goal",
    "make_libero_expert",
    "unwrap_libero",
]

#: the open Panda hand's inner width (m): wider objects are taken by their rim
_HAND_OPEN = 0.08
#: clearance above obstacles while travelling (m)
_CLEARANCE = 0.03


def unwrap_libero(env):
    """LIBERO's BDDL env (the robosuite env with ``parsed_problem``) inside ``env``.

    Takes LIBERO's ``ControlEnv`` / ``OffScreenRenderEnv`` (``.env``), the env
    itself, or a wrapper exposing it as ``sim_env`` or ``_env``.

    Raises:
        TypeError: when no LIBERO env is found.

    Examples:
        >>> class Inner: parsed_problem = {"goal_state": []}
        >>> class Outer: env = Inner()
        >>> type(unwrap_libero(Outer())).__name__
        'Inner'
    """
    seen = env
    for _ in range(6):
        if hasattr(env, "parsed_problem"):
            return env
        nxt = None
        for name in ("env", "sim_env", "_env"):
            nxt = getattr(env, name, None)
            if nxt is not None:
                break
        if nxt is None:
            break
        env = nxt
    raise TypeError(f"{type(seen).__name__} holds no LIBERO BDDL env (no parsed_problem)")


def libero_goal(env) -> tuple[str, str, str]:
    """The task's pick-and-place goal ``(predicate, object, place)`` from its parsed BDDL problem.

    Only single ``In`` / ``On`` goals are pick-and-place tasks; other goals raise.

    Raises:
        ValueError: naming the goal when it is not one ``In`` or ``On``.

    Examples:
        >>> class Env: parsed_problem = {"goal_state": [["On", "akita_black_bowl_1", "plate_1"]]}
        >>> libero_goal(Env())
        ('on', 'akita_black_bowl_1', 'plate_1')
    """
    goal = unwrap_libero(env).parsed_problem["goal_state"]
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0].lower() not in ("in", "on"):
        raise ValueError(f"LIBERO pick-and-place experts take one In/On goal, this task's is {goal}")
    pred, obj, place = goal[0]
    return pred.lower(), obj, place


# --------------------------------------------------------------------------
# scene geometry, from the collision geoms
# --------------------------------------------------------------------------


class _Scene:
    """World-frame points of each object's collision geoms (one model; positions read live)."""

    def __init__(self, env) -> None:
        self.env = env
        self.model = env.sim.model._model
        self.data = env.sim.data._data
        m = self.model
        self._geoms: dict[str, list[tuple[int, np.ndarray]]] = {}
        children: dict[int, list[int]] = {}
        for b in range(1, m.nbody):
            children.setdefault(int(m.body_parentid[b]), []).append(b)
        body_geoms: dict[int, list[int]] = {}
        for g in range(m.ngeom):
            if m.geom_contype[g] or m.geom_conaffinity[g]:
                body_geoms.setdefault(int(m.geom_bodyid[g]), []).append(g)
        for name, bid in env.obj_body_id.items():
            stack, geoms = [bid], []
            while stack:
                b = stack.pop()
                stack.extend(children.get(b, []))
                for g in body_geoms.get(b, []):
                    geoms.append((g, self._local_points(m, g)))
            self._geoms[name] = geoms

    @staticmethod
    def _local_points(m, g: int) -> np.ndarray:
        size = m.geom_size[g]
        kind = m.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_MESH:
            mid = m.geom_dataid[g]
            start, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            return np.asarray(m.mesh_vert[start : start + n], dtype=np.float64)
        corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            return corners * size
        if kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
            t = np.linspace(0, 2 * math.pi, 12, endpoint=False)
            h = size[1] + (size[0] if kind == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0)
            ring = np.stack([size[0] * np.cos(t), size[0] * np.sin(t)], axis=1)
            return np.concatenate([np.c_[ring, np.full(12, -h)], np.c_[ring, np.full(12, h)]])
        return corners * size[0]  # spheres, ellipsoids: their bounding cube

    def points(self, name: str) -> np.ndarray:
        d = self.data
        pts = [d.geom_xpos[g] + local @ d.geom_xmat[g].reshape(3, 3).T for g, local in self._geoms.get(name, [])]
        return np.concatenate(pts) if pts else np.asarray(d.xpos[self.env.obj_body_id[name]])[None].copy()

    def aabb(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        p = self.points(name)
        return p.min(0), p.max(0)

    def top_along(self, a: np.ndarray, b: np.ndarray, radius: float, skip: set[str]) -> float:
        """Highest top among the objects within ``radius`` of the xy segment ``a``-``b`` (``-inf``: none)."""
        top = -math.inf
        for name in self._geoms:
            if name in skip:
                continue
            lo, hi = self.aabb(name)
            if _segment_box_distance(a[:2], b[:2], lo[:2], hi[:2]) < radius:
                top = max(top, float(hi[2]))
        return top


def _segment_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    ts = np.linspace(0.0, 1.0, 21)[:, None]
    pts = a + ts * (b - a)
    gap = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return float(np.linalg.norm(gap, axis=1).min())


# --------------------------------------------------------------------------
# the expert
# --------------------------------------------------------------------------


class LiberoPickPlaceExpert(_PandaPickPlace):
    """Pick the goal's object and put it in (or on) the goal's place, in any LIBERO pick-and-place task.

    See the module docstring for the plan. Reads LIBERO's env through
    :func:`unwrap_libero`, so :meth:`act` takes LIBERO's ``ControlEnv`` /
    ``OffScreenRenderEnv`` or the robosuite env inside it. Call
    :meth:`reset` after setting an initial state (a new episode is also
    noticed when the simulator's clock goes back).

    Args:
        seed: seeds the expert's own randomness (speed, heights, offsets,
            waiting times, which episodes miss their first grasp). Defaults to ``0``.

    Keyword Args:
        randomize: when ``False`` every episode uses the nominal parameters.
            Defaults to ``True``.
        missed_grasps: share of episodes that begin with a missed grasp, in
            [0, 1]. Defaults to ``0.0``.

    Examples:
        >>> expert = LiberoPickPlaceExpert(seed=3, randomize=False)
        >>> expert.hover, expert.close_steps
        (0.08, 11)
    """

    carry_clearance = _CLEARANCE
    release_height = 0.0
    #: the suite whose max steps apply (see :data:`worldagen_rl.envs.libero_env.MAX_STEPS`)
    suite = ""

    shows_missed_grasps = True

    def __init__(self, seed: int = 0, *, randomize: bool = True, missed_grasps: float = 0.0) -> None:
        if not 0.0 <= missed_grasps <= 1.0:
            raise ValueError(f"{type(self).__name__}: missed_grasps={missed_grasps} must be in [0, 1]")
        self.missed_grasps = float(missed_grasps)
        self._miss_rng = np.random.default_rng([int(seed), 11])
        # (along, across the fingers) beyond the object's half width, metres: set on a steered attempt
        self.miss_margin: np.ndarray | None = None
        self._scene: _Scene | None = None
        super().__init__(seed, randomize=randomize)

    steered = LiftExpert.steered

    def _new_episode(self) -> None:
        super()._new_episode()
        self.drop = self._draw(0.02, 0.04, 0.03)
        self.depth = self._draw(0.03, 0.04, 0.035)  # grasp this far below the top (tall objects)
        self.rim_depth = self._draw(0.025, 0.035, 0.03)  # and a rim this far below its top
        self.plan = None
        self.bottom_below_hand = 0.0
        self.carry_top = None
        self.lifted_for = 0  # steps since the grasp closed
        self._z_trace: list[float] = []
        self._feint = None
        if self.missed_grasps > 0 and self._miss_rng.random() < self.missed_grasps:
            rng = self._miss_rng
            feint = type(self)(int(rng.integers(2**31)), randomize=self.randomize)
            side = rng.choice([-1.0, 1.0])
            feint.miss_margin = np.array([rng.uniform(-0.01, 0.01), side * rng.uniform(0.012, 0.025)])
            self._feint = feint
            self._feint_rise = int(rng.integers(8, 41))

    # -- LIBERO's env --------------------------------------------------------
    def act(self, sim_env) -> np.ndarray:
        return super().act(unwrap_libero(sim_env))

    def _steer(self, env) -> np.ndarray | None:
        # LiftExpert._steer, but the rise is counted from the grasp: here the lift phase ends at
        # the carry height, which an empty hand may reach before its 8-40 steps are up
        feint = self._feint
        if feint is None:
            return None
        action = feint.act(env)
        if (feint.lifted_for >= self._feint_rise) or feint.t >= 150:
            self._feint = None
        return action

    def _eef(self, env) -> tuple[np.ndarray, np.ndarray]:
        sid = env.robots[0].eef_site_id  # robosuite 1.4: one arm, an int
        return env.sim.data.site_xpos[sid].copy(), env.sim.data.site_xmat[sid].reshape(3, 3).copy()

    def _finger_gap(self, env) -> float:
        q = env.sim.data.qpos[env.robots[0]._ref_gripper_joint_pos_indexes]
        return float(q[0] - q[1])

    def _scene_of(self, env) -> _Scene:
        if self._scene is None or self._scene.model is not env.sim.model._model:
            self._scene = _Scene(env)  # LIBERO rebuilds the model at every reset (hard_reset)
        return self._scene

    # -- the plan --------------------------------------------------------------
    def _plan(self, env, pos: np.ndarray, current_yaw: float) -> dict:
        """Where and how to grasp the goal's object from the hand's pose now."""
        _, name, _ = libero_goal(env)
        scene = self._scene_of(env)
        pts = scene.points(name)
        lo, hi = pts.min(0), pts.max(0)
        xy = pts[:, :2]
        best = None
        for k in range(36):
            theta = k * math.pi / 36
            u = np.array([math.cos(theta), math.sin(theta)])
            v = np.array([-u[1], u[0]])
            pu, pv = xy @ u, xy @ v
            width = pu.max() - pu.min()
            turn = abs(wrap_angle(2 * (theta - current_yaw))) / 2  # closing axis: modulo pi
            score = width + 0.01 * turn
            if best is None or score < best[0]:
                centre = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
                best = (score, theta, width, centre, (pv.max() - pv.min()) / 2)
        _, theta, width, centre, half_across = best
        height = hi[2] - lo[2]
        if width <= _HAND_OPEN - 0.015:
            yaw = nearest_yaw(theta, current_yaw, math.pi)
            z = max(lo[2] + height / 2, hi[2] - self.depth)
            grasp = np.array([centre[0], centre[1], z])
            return {"name": name, "yaw": yaw, "grasp": grasp, "half_across": half_across, "rim": False}
        # too wide for the hand: take the rim, fingers closing along the radius, where there is most room
        middle = (lo[:2] + hi[:2]) / 2
        radius = min(hi[0] - lo[0], hi[1] - lo[1]) / 2
        base = env.sim.data.body_xpos[env.sim.model.body_name2id(env.robots[0].robot_model.root_body)][:2]
        best = None
        for k in range(16):
            phi = k * 2 * math.pi / 16
            u = np.array([math.cos(phi), math.sin(phi)])
            point = middle + u * (radius - 0.008)
            room = self._room(scene, point, name)
            reach = np.linalg.norm(point - base)
            score = min(room, 0.08) - 0.3 * max(reach - 0.55, 0.0) - 0.005 * abs(wrap_angle(2 * (phi - current_yaw))) / 2
            if best is None or score > best[0]:
                best = (score, phi, point)
        _, phi, point = best
        grasp = np.array([point[0], point[1], hi[2] - self.rim_depth])
        return {"name": name, "yaw": nearest_yaw(phi, current_yaw, math.pi), "grasp": grasp,
                "half_across": radius, "rim": True}

    @staticmethod
    def _room(scene: _Scene, point: np.ndarray, skip: str) -> float:
        room = math.inf
        for other in scene._geoms:
            if other == skip:
                continue
            lo, hi = scene.aabb(other)
            gap = np.maximum(np.maximum(lo[:2] - point, point - hi[:2]), 0.0)
            room = min(room, float(np.linalg.norm(gap)))
        return room

    # -- hooks of the pick-and-place machine -----------------------------------
    def _object(self, env):
        if self.phase == "done" or (self.phase == "retreat" and env._check_success()):
            return None
        _, name, _ = libero_goal(env)
        bid = env.obj_body_id[name]
        pos, mat = self._body_pose(env, bid)
        if self.phase == "approach" or self.plan is None:
            hand, hand_mat = self._eef(env)
            self.plan = self._plan(env, hand, math.atan2(hand_mat[1, 0], hand_mat[0, 0]))
            self.plan["from"] = pos.copy()
            # travel above whatever lies between the hand and the grasp
            scene = self._scene_of(env)
            top = scene.top_along(hand, self.plan["grasp"], 0.06, {name})
            self.hover_now = max(self.hover, top + _CLEARANCE + 0.02 - self.plan["grasp"][2])
        return pos, mat

    def _grasp_yaw(self, env, obj_pos, obj_mat, current: float) -> float:
        return self.plan["yaw"]

    def _grasp_point(self, env, obj_pos, obj_mat) -> np.ndarray:
        # the plan was made in the world; it follows the object if it moves
        point = self.plan["grasp"] + (obj_pos - self.plan["from"]) + np.array([0.0, 0.0, self.grasp_dz])
        if self.miss_margin is not None:
            along, across = self.miss_margin
            across = math.copysign(self.plan["half_across"] + 0.01 + abs(across), across)
            point = point + down_frame(self.yaw)[:, :2] @ np.array([along, across])
        return point

    def _act(self, env) -> np.ndarray:
        hover = self.hover
        if self.plan is not None and self.phase in ("approach", "descend"):
            self.hover = self.hover_now
        phase = self.phase
        if phase in ("descend", "lower") and self._stalled(env):
            # the fingers rest on the object (or the object on its place) short of the target: go on
            self._goto("grasp" if phase == "descend" else "release")
            phase = self.phase
        try:
            action = super()._act(env)
        finally:
            self.hover = hover
        if phase == "grasp" and self.phase == "lift":
            self._grasped(env)
        if self.phase in ("lift", "carry", "lower"):
            self.lifted_for += 1
        return action

    def _stalled(self, env) -> bool:
        """Whether the hand has stopped going down in this phase (3 steps within 2 mm, after 8 steps)."""
        z = float(self._eef(env)[0][2])
        if self.phase_t == 0:
            self._z_trace = []
        self._z_trace = (self._z_trace + [z])[-4:]
        return self.phase_t >= 8 and len(self._z_trace) == 4 and max(self._z_trace) - min(self._z_trace) < 0.002

    def _grasped(self, env) -> None:
        """At the end of the grasp: how far the held object reaches below the hand, the way to carry it."""
        scene = self._scene_of(env)
        name = self.plan["name"]
        pos, _ = self._eef(env)
        lo, hi = scene.aabb(name)
        self.bottom_below_hand = float(pos[2] - lo[2])
        self.obj_bottom_offset = float(env.sim.data.body_xpos[env.obj_body_id[name]][2] - lo[2])
        dest = self._dest_xy(env)
        radius = float(max(hi[0] - lo[0], hi[1] - lo[1]) / 2)
        top = scene.top_along(pos, np.array([dest[0], dest[1], 0.0]), radius, {name})
        self.carry_top = max(top, float(lo[2]))

    def _dest_xy(self, env) -> np.ndarray:
        _, _, place = libero_goal(env)
        if place in env.obj_body_id:
            return np.asarray(env.sim.data.body_xpos[env.obj_body_id[place]][:2]).copy()
        return np.asarray(env.sim.data.get_site_xpos(place)[:2]).copy()

    def _place_top(self, env) -> float:
        """Height of what the object is set on or dropped into: the place's object top, or its container's rim."""
        _, _, place = libero_goal(env)
        scene = self._scene_of(env)
        if place in env.obj_body_id:
            return float(scene.aabb(place)[1][2])
        parent = getattr(env.object_sites_dict.get(place), "parent_name", None)
        if parent in env.obj_body_id:
            return float(scene.aabb(parent)[1][2])
        return float(env.sim.data.get_site_xpos(place)[2])

    def _place(self, env) -> np.ndarray:
        pred, _, _ = libero_goal(env)
        xy = self._dest_xy(env)
        gap = self.drop if pred == "in" else 0.01
        z = self._place_top(env) + gap + getattr(self, "obj_bottom_offset", 0.0)
        return np.array([xy[0], xy[1], z])

    def _safe_z(self, env) -> float:
        top = max(self._place_top(env), self.carry_top if self.carry_top is not None else -math.inf)
        # a bowl held by its rim tilts, and its far side hangs lower than its bottom was at the grasp
        droop = 0.05 if self.plan is not None and self.plan["rim"] else 0.0
        return float(top + self.carry_clearance + droop + self.bottom_below_hand)

    def _in_hand(self, env, obj_pos: np.ndarray, pos: np.ndarray) -> bool:
        if self.miss_margin is not None:
            return True  # a steered attempt never notices its miss: the expert takes over after the rise
        # a bowl held by its rim swings about the fingers: its origin (at its foot) moves more than a held box's
        reach = 0.06 if self.plan is not None and self.plan["rim"] else 0.03
        return np.linalg.norm(obj_pos - pos - self.hand_offset) < reach and self._finger_gap(env) > 0.002


@register_expert
class LiberoObjectExpert(LiberoPickPlaceExpert):
    """LIBERO-Object: put the named grocery item into the basket (``In(item, basket_1_contain_region)``).

    Examples:
        >>> LiberoObjectExpert().env_name
        'libero/libero_object'
    """

    env_name = "libero/libero_object"
    suite = "libero_object"


@register_expert
class LiberoSpatialExpert(LiberoPickPlaceExpert):
    """LIBERO-Spatial: put the named black bowl on the plate (``On(akita_black_bowl_1, plate_1)``).

    Examples:
        >>> LiberoSpatialExpert().env_name
        'libero/libero_spatial'
    """

    env_name = "libero/libero_spatial"
    suite = "libero_spatial"


@register_expert
class LiberoGoalExpert(LiberoPickPlaceExpert):
    """LIBERO-Goal's pick-and-place tasks: one ``In`` / ``On`` goal (the bowl on the stove, the wine bottle on the
    rack, ...); the suite's other tasks (open a drawer, turn on the stove, a drawer to open before the bowl goes
    in) need articulation this expert does not do, and a goal other than one ``In`` / ``On`` is refused.

    Examples:
        >>> LiberoGoalExpert().env_name
        'libero/libero_goal'
    """

    env_name = "libero/libero_goal"
    suite = "libero_goal"


#: the LIBERO experts by registry name
LIBERO_EXPERTS: dict[str, type[LiberoPickPlaceExpert]] = {
    cls.env_name: cls for cls in (LiberoObjectExpert, LiberoSpatialExpert, LiberoGoalExpert)
}


def make_libero_expert(env_name: str, seed: int = 0, **kwargs) -> LiberoPickPlaceExpert:
    """The scripted expert of a LIBERO suite (``"libero/libero_object"``, ``"libero/libero_spatial"``,
    ``"libero/libero_goal"``: its pick-and-place tasks).

    One expert serves every task of its suite: it reads the task's goal from the env it acts on.

    Raises:
        ValueError: naming the suites that have an expert.

    Examples:
        >>> make_libero_expert("libero/libero_spatial", seed=2, missed_grasps=0.5).missed_grasps
        0.5
    """
    try:
        cls = LIBERO_EXPERTS[env_name]
    except KeyError:
        raise ValueError(f"no LIBERO expert for {env_name!r}; experts exist for: {', '.join(sorted(LIBERO_EXPERTS))}") from None
    return cls(seed=seed, **kwargs)


# --------------------------------------------------------------------------
# driving an expert on LIBERO's own env (measurements, tests, demonstration starts)
# --------------------------------------------------------------------------

#: the no-op LIBERO's evaluation sends while the scene settles: no motion, gripper open
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)


def make_task_env(suite: str, task_id: int, *, cameras: bool = False, **kwargs):
    """LIBERO's ``OffScreenRenderEnv`` of one task, cameras off by default, and the suite object.

    Needs the LIBERO venv (``docs/libero.md``).

    Returns:
        ``(env, suite)``: the env and ``benchmark.get_benchmark_dict()[suite]()``
        (for ``get_task_init_states``).
    """
    from libero.libero import benchmark, get_libero_path  # the LIBERO venv only
    from libero.libero.envs import OffScreenRenderEnv

    bench = benchmark.get_benchmark_dict()[suite]()
    task = bench.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    if not cameras:
        kwargs.update(has_offscreen_renderer=False, use_camera_obs=False)
    env = OffScreenRenderEnv(bddl_file_name=bddl, **kwargs)
    if not cameras:
        env.env.has_offscreen_renderer = False  # OffScreenRenderEnv forces it on
    return env, bench


def _reset(env):
    """``env.reset()``; after a soft one (``hard_reset=False``) the gripper's command memory starts afresh too.

    A hard reset rebuilds the model and with it the gripper (whose ``current_action``
    integrates the open/close commands); a soft one keeps that memory from the last
    episode, which would make an episode depend on the one before. Zeroed, a soft
    reset's episode is the hard reset's (tests/envs/experts/test_libero_experts.py).
    """
    obs = env.reset()
    inner = unwrap_libero(env)
    if not getattr(inner, "hard_reset", True):
        for robot in inner.robots:
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
    return obs


def demonstration_start(env, seed: int, *, settle_steps: int = 10):
    """A demonstration's first observation: a seeded draw of LIBERO's BDDL placement sampler.

    ``env.seed(seed)`` seeds the sampler (LIBERO's ``seed`` seeds NumPy's
    global generator, which its region samplers draw from), ``env.reset()``
    samples a placement with no initial state set, then ``settle_steps``
    no-op steps let it settle. Never an official initial state: those are
    for testing (``set_init_state``).

    Returns:
        the observation dict after settling.
    """
    env.seed(int(seed))
    obs = _reset(env)
    for _ in range(settle_steps):
        obs, _, _, _ = env.step(list(SETTLE_ACTION))
    return obs


def run_episode(
    env,
    expert: LiberoPickPlaceExpert,
    *,
    max_steps: int,
    init_state: np.ndarray | None = None,
    seed: int | None = None,
    settle_steps: int = 10,
    noise_std: float = 0.0,
    noise_seed: int = 0,
    on_step=None,
) -> dict:
    """One episode of ``expert`` on LIBERO's ``env``, ended at success or after ``max_steps`` steps.

    The episode starts at ``init_state`` (an official initial state: the
    measurement; set after ``env.reset()``, as LIBERO's evaluation does) or, when it is ``None``, at :func:`demonstration_start`
    with ``seed``; then ``settle_steps`` no-op steps, as LIBERO's evaluation
    does, which do not count against ``max_steps``. The env executes the
    expert's :attr:`~worldagen_rl.envs.experts.ScriptedExpert.executed`
    action plus Gaussian noise of std ``noise_std`` (clipped to [-1, 1]).

    Returns:
        ``{"success", "steps", "labels", "executed"}``: whether the task's
        success check passed, the steps taken, and the actions (arrays ``[steps, 7]``).
    """
    if init_state is None:
        if seed is None:
            raise ValueError("run_episode: give an official init_state or a seed for a sampled placement")
        demonstration_start(env, seed, settle_steps=settle_steps)
    else:
        # as LIBERO's evaluation does: a reset first (robot, controller, gripper and the episode's
        # clock start afresh, so an episode does not depend on the one before), then the state
        _reset(env)
        env.set_init_state(init_state)
        # the solver's warm start is not part of the state: left from the reset's random placement
        # it would make two episodes from one state differ
        unwrap_libero(env).sim.data.qacc_warmstart[:] = 0.0
        for _ in range(settle_steps):
            env.step(list(SETTLE_ACTION))
    expert.reset()
    rng = np.random.default_rng([int(noise_seed), 7])
    labels, executed = [], []
    success = False
    steps = 0
    while steps < max_steps:
        label = expert.act(env)
        action = expert.executed
        if noise_std > 0:
            action = np.clip(action + rng.normal(0.0, noise_std, action.shape), -1.0, 1.0)
        labels.append(label)
        executed.append(np.asarray(action, dtype=np.float32))
        env.step(np.asarray(action, dtype=np.float64))
        steps += 1
        if on_step is not None:
            on_step(env, expert)
        if env.check_success():
            success = True
            break
    return {"success": success, "steps": steps, "labels": np.array(labels), "executed": np.array(executed)}
