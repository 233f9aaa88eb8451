"""Distribution shifts: parsing, seeded scenes, the simulated quantity each one changes, undo."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from worldagen_rl.envs.registry import make_env
from worldagen_rl.envs.robosuite_env import RobosuiteEnv
from worldagen_rl.envs.shifts import (
    SHIFTS,
    ComposeShift,
    LayoutShift,
    MassShift,
    ShiftTargets,
    make_shift,
    shift_env,
)
from worldagen_rl.keys import IMAGE_KEY, WRIST_IMAGE_KEY
from worldagen_rl.envs.noise import ObservationNoise

SIZE = 32

_XML = """
<mujoco>
  <worldbody>
    <light name="sun" dir="0 0 -1" diffuse=".7 .7 .7"/>
    <camera name="fixed" pos="1 0 1" xyaxes="0 1 0 -1 0 1"/>
    <geom name="table_top" type="box" size="1 1 .1" rgba=".8 .8 .8 1"/>
    <body name="arm" pos="0 0 1"><joint name="hinge" type="hinge" damping="0.5"/>
      <geom type="capsule" size=".05 .2"/></body>
    <body name="cube" pos="0 0 .3"><freejoint/>
      <geom type="box" size=".05 .05 .05" mass="1" rgba="1 0 0 1"/>
      <body name="cube_child"><geom type="sphere" size=".01" mass=".1"/></body></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture()
def model():
    return mujoco.MjModel.from_xml_string(_XML)


# ------------------------------------------------------------------ parsing
def test_string_and_mapping_forms_agree():
    a = make_shift("mass:2.0+light:0.2..0.5+noise:0.1", seed=3)
    b = make_shift({"mass": 2.0, "light": [0.2, 0.5], "noise": 0.1}, seed=3)
    assert a.values == b.values
    assert a.values["mass"] == 2.0 and 0.2 <= a.values["light"] <= 0.5


@pytest.mark.parametrize("spec", [None, "", {}, []])
def test_no_shift_is_none(spec):
    assert make_shift(spec, seed=0) is None


@pytest.mark.parametrize(
    "spec, match",
    [
        ("mass:-1", "'mass': value -1.0"),
        ({"mass": 0.0}, "'mass': value 0.0"),
        ({"noise": 1.5}, "'noise': value 1.5"),
        ({"noise": -0.1}, "'noise'"),
        ({"table_color": [0.2, 1.2]}, "'table_color': value 1.2"),
        ({"light": [0.5, 0.2]}, "'light': range low 0.5 > high 0.2"),
        ("weight:2", "unknown shift 'weight'; valid shifts: mass, friction"),
        ("mass", "expected name:value"),
        ("mass:heavy", "'mass': cannot read the value 'heavy'"),
        ({"mass": "x"}, "'mass': value 'x' is not a number"),
        ("mass:2+mass:3", "'mass' is given more than once"),
    ],
)
def test_impossible_values_are_value_errors_naming_them(spec, match):
    with pytest.raises(ValueError, match=match):
        make_shift(spec, seed=0)


def test_every_shift_has_a_distinct_name_and_its_identity_is_valid():
    assert sorted(SHIFTS) == sorted(
        ["mass", "friction", "damping", "light", "light_dir", "table_color", "object_color",
         "camera_pos", "camera_rot", "noise", "layout", "pro_swap", "pro_object", "pro_lan", "pro_task", "pro_env"]
    )
    for name, cls in SHIFTS.items():
        assert cls.name == name
        cls(cls.identity)  # the unchanged world is a valid value


# ------------------------------------------------------------------- scenes
def test_a_range_is_sampled_once_per_seed_and_kept(model):
    a = make_shift({"mass": [0.5, 2.0], "friction": [0.5, 2.0]}, seed=7)
    b = make_shift({"mass": [0.5, 2.0], "friction": [0.5, 2.0]}, seed=7)
    c = make_shift({"mass": [0.5, 2.0], "friction": [0.5, 2.0]}, seed=8)
    assert a.values == b.values != c.values
    # adding a shift does not change the others' draws
    assert make_shift({"mass": [0.5, 2.0]}, seed=7).values["mass"] == a.values["mass"]
    first = a.apply(model)
    masses = model.body_mass.copy()
    first.restore(model)
    a.apply(model)
    assert np.array_equal(model.body_mass, masses)


def test_random_choices_are_the_same_every_time_the_scene_is_applied(model):
    scene = make_shift({"object_color": 1.0, "camera_pos": 0.05, "light_dir": 30}, seed=1)
    undo = scene.apply(model)
    shifted = (model.geom_rgba.copy(), model.cam_pos.copy(), model.light_dir.copy())
    undo.restore(model)
    scene.apply(model)
    for before, now in zip(shifted, (model.geom_rgba, model.cam_pos, model.light_dir)):
        assert np.array_equal(before, now)


# ---------------------------------------------------- the raw-model shifts
def test_targets_found_by_name(model):
    targets = ShiftTargets.from_model(model)
    names = [model.body(b).name for b in targets.object_bodies]
    assert names == ["cube", "cube_child"]
    assert [model.geom(g).name for g in targets.table_geoms] == ["table_top"]
    assert targets.cameras == (0,)


@pytest.mark.parametrize(
    "spec, field, changed, kept",
    [
        ("mass:2", "body_mass", lambda m, m0: np.allclose(m[[2, 3]], 2 * m0[[2, 3]]), lambda m, m0: m[1] == m0[1]),
        ("friction:0.5", "geom_friction", lambda m, m0: np.allclose(m[2:, 0], 0.5 * m0[2:, 0]),
         lambda m, m0: np.array_equal(m[:2], m0[:2]) and np.array_equal(m[:, 1:], m0[:, 1:])),
        ("damping:3", "dof_damping", lambda m, m0: m[0] == 3 * m0[0], lambda m, m0: np.array_equal(m[1:], m0[1:])),
        ("light:0.5", "light_diffuse", lambda m, m0: np.allclose(m, 0.5 * m0), lambda m, m0: True),
        ("light_dir:30", "light_dir", lambda m, m0: np.isclose(np.degrees(np.arccos(np.dot(m[0], m0[0]))), 30.0),
         lambda m, m0: np.isclose(np.linalg.norm(m[0]), 1.0)),
        ("table_color:1", "geom_rgba", lambda m, m0: not np.array_equal(m[0], m0[0]), lambda m, m0: np.array_equal(m[2:], m0[2:])),
        ("object_color:1", "geom_rgba", lambda m, m0: not np.array_equal(m[2], m0[2]), lambda m, m0: np.array_equal(m[:2], m0[:2])),
        ("camera_pos:0.05", "cam_pos", lambda m, m0: 0 < np.abs(m - m0).max() <= 0.05, lambda m, m0: True),
        ("camera_rot:10", "cam_quat", lambda m, m0: np.isclose(np.degrees(2 * np.arccos(abs(np.dot(m[0], m0[0])))), 10.0),
         lambda m, m0: True),
    ],
    ids=lambda x: x if isinstance(x, str) else "",
)
def test_each_model_shift_changes_its_quantity_and_undo_restores_it(model, spec, field, changed, kept):
    before = {name: np.array(getattr(model, name), copy=True) for name in dir(model) if _is_array_field(model, name)}
    undo = make_shift(spec, seed=0).apply(model)
    now = np.asarray(getattr(model, field))
    assert changed(now, before[field]), f"{spec} did not change {field} as expected"
    assert kept(now, before[field]), f"{spec} changed what it should keep in {field}"
    undo.restore(model)
    for name, value in before.items():
        assert np.array_equal(getattr(model, name), value), f"{spec}: {name} not restored"


def _is_array_field(model, name: str) -> bool:
    if name.startswith("_"):
        return False
    try:
        value = getattr(model, name)
    except Exception:
        return False
    return isinstance(value, np.ndarray) and value.dtype.kind == "f"


def test_a_shift_with_nothing_to_act_on_says_so():
    bare = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom type='sphere' size='1'/></worldbody></mujoco>")
    with pytest.raises(ValueError, match="'mass': the model has no object bodies"):
        make_shift("mass:2", seed=0).apply(bare)
    with pytest.raises(ValueError, match="'layout' needs the env"):
        make_shift("layout:2", seed=0).apply(bare)


# ------------------------------------------------------------ on robosuite
@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", size=SIZE, seed=0)
    yield env
    env.close()


def _first_obs(env, seed: int = 0):
    env.set_seed(seed)
    return env.reset()


@pytest.mark.parametrize(
    "spec",
    ["light:0.3", "light_dir:40", "table_color:1", "object_color:1", "camera_pos:0.05", "camera_rot:8"],
)
def test_visual_shifts_change_the_pixels_and_undo_restores_them(lift, spec):
    base = _first_obs(lift)
    undo = make_shift(spec, seed=0).apply_robosuite(lift.sim_env)
    try:
        shifted = _first_obs(lift)
    finally:
        undo.restore(lift.sim_env.sim.model._model)
        lift.sim_env.sim.forward()
    # the cube covers a handful of the 32x32 pixels: count the pixels that really changed
    diff = (shifted[IMAGE_KEY].float() - base[IMAGE_KEY].float()).abs().amax(0)
    changed = int((diff > 20).sum())
    assert changed >= 3, f"{spec} changed {changed} agentview pixels by more than 20 levels"
    if spec.startswith("camera"):  # the wrist camera rides on the robot, not on the world
        assert torch.equal(shifted[WRIST_IMAGE_KEY], base[WRIST_IMAGE_KEY])
    restored = _first_obs(lift)
    assert torch.equal(restored[IMAGE_KEY], base[IMAGE_KEY])
    assert torch.equal(restored[WRIST_IMAGE_KEY], base[WRIST_IMAGE_KEY])


def test_mass_and_friction_act_on_the_task_object(lift):
    model = lift.sim_env.sim.model._model
    cube = lift.sim_env.sim.model.body_name2id(lift.sim_env.cube.root_body)
    mass, friction = model.body_mass.copy(), model.geom_friction.copy()
    undo = make_shift("mass:3+friction:0.25", seed=0).apply_robosuite(lift.sim_env)
    try:
        assert np.isclose(model.body_mass[cube], 3 * mass[cube])
        others = np.arange(model.nbody) != cube
        assert np.array_equal(model.body_mass[others], mass[others])  # the robot keeps its mass
        cube_geoms = model.geom_bodyid == cube
        assert np.allclose(model.geom_friction[cube_geoms, 0], 0.25 * friction[cube_geoms, 0])
        assert np.array_equal(model.geom_friction[~cube_geoms], friction[~cube_geoms])
    finally:
        undo.restore(model)
    assert np.array_equal(model.body_mass, mass) and np.array_equal(model.geom_friction, friction)


def test_heavier_cube_moves_the_dynamics():
    """A 50x heavier cube pushed by the same arm motion ends elsewhere: the mass reaches the simulation."""
    ends = []
    for shift in (None, "mass:50"):
        env = RobosuiteEnv("Lift", cameras=(), seed=0, shift=shift)
        try:
            td = env.reset()
            sim = env.sim_env.sim
            cube = sim.model.body_name2id(env.sim_env.cube.root_body)
            start = sim.data.body_xpos[cube].copy()
            eef = td["observation", "state"][:3].numpy()
            # put the hand just behind the cube, then sweep it through along +x
            for target in (start + [-0.1, 0, 0.08], start + [-0.1, 0, 0.0], start + [0.15, 0, 0.0]):
                for _ in range(25):
                    eef = env.sim_env._get_observations()["robot0_eef_pos"]
                    action = np.zeros(7)
                    action[:3] = np.clip((target - eef) * 10, -1, 1)
                    action[-1] = 1.0
                    td.set("action", torch.as_tensor(action, dtype=torch.float32))
                    td = env.step(td)["next"]
            ends.append(sim.data.body_xpos[cube].copy())
        finally:
            env.close()
    assert np.linalg.norm(ends[0] - ends[1]) > 0.01


def test_layout_scales_the_placement_ranges_and_undo_restores_them(lift):
    sampler = lift.sim_env.placement_initializer
    x, y = list(sampler.x_range), list(sampler.y_range)
    undo = make_shift("layout:0", seed=0).apply_robosuite(lift.sim_env)
    try:
        assert sampler.x_range[0] == sampler.x_range[1] == (x[0] + x[1]) / 2
        positions = {tuple(np.round(_first_obs(lift, seed)[("observation", "vector")][:2].numpy(), 5)) for seed in range(3)}
        assert len(positions) == 1  # a zero range places the cube at one spot whatever the seed
    finally:
        undo.restore()
    assert list(sampler.x_range) == x and list(sampler.y_range) == y
    undo = make_shift("layout:3", seed=0).apply_robosuite(lift.sim_env)
    try:
        assert np.allclose(np.diff(sampler.y_range), 3 * np.diff(y))
    finally:
        undo.restore()


def test_layout_on_an_env_without_placement_is_a_value_error():
    with pytest.raises(ValueError, match="'layout': object has neither"):
        LayoutShift(2.0).apply_env(object(), 2.0, undo=None)


# ---------------------------------------------------------- through the env
def test_shifted_env_differs_and_unshifted_env_is_identical():
    plain = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0)
    identity = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0,
                            shift={"mass": 1.0, "light": 1.0, "table_color": 0.0, "camera_pos": 0.0})
    shifted = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0, shift={"light": 0.3, "mass": 2.0})
    try:
        a, b, c = plain.reset(), identity.reset(), shifted.reset()
        assert torch.equal(a[IMAGE_KEY], b[IMAGE_KEY])
        assert not torch.equal(a[IMAGE_KEY], c[IMAGE_KEY])
        m0, m1 = plain.sim_env.sim.model._model, identity.sim_env.sim.model._model
        for name in ("body_mass", "light_diffuse", "geom_rgba", "mat_rgba", "cam_pos", "dof_damping"):
            assert np.array_equal(getattr(m0, name), getattr(m1, name)), name
        assert not np.array_equal(m0.body_mass, shifted.sim_env.sim.model._model.body_mass)
    finally:
        for env in (plain, identity, shifted):
            env.close()


def test_make_env_appends_observation_noise():
    env = make_env("robosuite/Lift", cameras=("agentview",), size=SIZE, seed=0, shift="noise:0.1")
    plain = make_env("robosuite/Lift", cameras=("agentview",), size=SIZE, seed=0)
    try:
        assert isinstance(env, TransformedEnv)
        assert any(isinstance(t, ObservationNoise) for t in env.transform)
        noisy, clean = env.reset()[IMAGE_KEY].float() / 255, plain.reset()[IMAGE_KEY].float() / 255
        assert 0.05 < (noisy - clean).std() < 0.15
    finally:
        env.close()
        plain.close()


def test_noise_cannot_be_applied_inside_the_env():
    with pytest.raises(ValueError, match="noise acts on observations"):
        RobosuiteEnv("Lift", cameras=(), shift="noise:0.1")
    with pytest.raises(ValueError, match="apply mass when building the env"):
        shift_env(object(), "mass:2", seed=0)


@pytest.mark.parametrize("shift, match", [("mass:-2", "'mass'"), ({"noise": 2.0}, "'noise'"), ("gravity:2", "'gravity'")])
def test_bad_shift_fails_at_construction(shift, match):
    with pytest.raises(ValueError, match=match):
        make_env("robosuite/Lift", cameras=(), shift=shift)


def test_compose_shift_objects_pass_through():
    scene = ComposeShift([MassShift(2.0)], seed=0)
    assert make_shift(scene) is scene
    assert make_shift(MassShift(2.0), seed=0).values == {"mass": 2.0}
    assert "mass:2" in repr(scene)


def test_set_shift_switches_scenes_and_none_restores_the_unshifted_env(lift):
    base = _first_obs(lift)
    model = lift.sim_env.sim.model._model
    mass = model.body_mass.copy()
    try:
        lift.set_shift("light:0.3+mass:2", seed=0)
        dim = _first_obs(lift)
        assert dim[IMAGE_KEY].float().mean() < base[IMAGE_KEY].float().mean() - 5
        lift.set_shift({"table_color": 1.0}, seed=0)  # the light and mass shifts are undone first
        assert np.array_equal(model.body_mass, mass)
        assert not torch.equal(_first_obs(lift)[IMAGE_KEY], base[IMAGE_KEY])
        with pytest.raises(ValueError, match="noise acts on observations"):
            lift.set_shift("noise:0.1")
    finally:
        lift.set_shift(None)
    assert lift.shift is None
    assert torch.equal(_first_obs(lift)[IMAGE_KEY], base[IMAGE_KEY])


def test_shifted_env_passes_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = make_env("robosuite/Lift", cameras=("agentview",), size=SIZE, seed=0, shift="noise:0.1+light:0.5")
    try:
        check_env_specs(env)
    finally:
        env.close()


_EVERY_MODEL_SHIFT = {
    "mass": 2.0, "friction": 0.5, "damping": 2.0, "light": 0.5, "light_dir": 20.0, "table_color": 1.0,
    "object_color": 1.0, "camera_pos": 0.02, "camera_rot": 5.0, "layout": 2.0,
}


@pytest.mark.parametrize("task", ["Stack", "PickPlaceCan", "NutAssemblyRound", "Door", "PickPlace"])
def test_every_shift_finds_its_targets_in_every_task(task):
    env = RobosuiteEnv(task, cameras=(), seed=0)
    model = env.sim_env.sim.model._model
    fields = ("body_mass", "geom_friction", "dof_damping", "light_diffuse", "light_dir", "geom_rgba",
              "mat_rgba", "cam_pos", "cam_quat")
    before = {name: np.array(getattr(model, name), copy=True) for name in fields}
    try:
        env.set_shift(_EVERY_MODEL_SHIFT, seed=0)
        for name in fields:
            assert not np.array_equal(getattr(model, name), before[name]), f"{task}: {name} unchanged"
        env.reset()
        env.set_shift(None)
        for name in fields:
            assert np.array_equal(getattr(model, name), before[name]), f"{task}: {name} not restored"
    finally:
        env.close()
