"""LIBERO-PRO's perturbations as shift families: reading, validation and suite selection (no simulator).

The simulator side (each family building, stepping and playing its perturbed
suite's initial states) is ``tests/envs/test_libero_pro_sim.py``, in the LIBERO venv.
"""

import mujoco
import pytest
from torchrl.envs import GymEnv

from worldagen_rl.envs.libero_env import (
    LIBERO_PRO_BASE_SUITES,
    LIBERO_PRO_PERTURBATIONS,
    LIBERO_PRO_SUITES,
    MAX_STEPS,
    libero_scene,
    make_libero_env,
)
from worldagen_rl.envs.registry import env_info, make_env
from worldagen_rl.envs.shifts import SHIFTS, LiberoProShift, make_shift, shift_env
from worldagen_rl.errors import RecipeError, ShiftError
from worldagen_rl.recipe import check_shift
from worldagen_rl.ttt.settings import scene_name

FAMILIES = {f"pro_{p}": p for p in ("swap", "object", "lan", "task", "env")}


def _one_line_exit_2(err, *words):
    message = str(err.value)
    assert err.value.exit_code == 2 and "\n" not in message
    for word in words:
        assert word in message, (word, message)


def test_the_families_are_registered_shifts():
    assert {name for name, cls in SHIFTS.items() if issubclass(cls, LiberoProShift)} == set(FAMILIES)
    assert LIBERO_PRO_PERTURBATIONS == tuple(FAMILIES.values())
    for name, perturbation in FAMILIES.items():
        assert SHIFTS[name].perturbation == perturbation and SHIFTS[name].identity == 0.0


@pytest.mark.parametrize("name", list(FAMILIES))
def test_string_and_mapping_forms_agree(name):
    assert make_shift(f"{name}:1", seed=0).values == make_shift({name: 1}, seed=0).values == {name: 1.0}
    assert make_shift({name: True}, seed=0).values == {name: 1.0}  # a recipe's `pro_lan: true`
    assert make_shift(f"{name}:0+light:0.5", seed=0).values == {name: 0.0, "light": 0.5}


@pytest.mark.parametrize(
    "spec, match",
    [
        ("pro_swap:0.5", r"shift 'pro_swap': value 0.5 is neither 1 \(LIBERO-PRO's swap perturbation\) nor 0"),
        ("pro_lan:2", "shift 'pro_lan': value 2.0 is outside"),
        ("pro_env:-1", "shift 'pro_env': value -1.0 is outside"),
        ("pro_object:0..1", "shift 'pro_object': a LIBERO-PRO perturbation is 1 .on. or 0 .off., not a range"),
        ("pro_task:yes", "shift 'pro_task': cannot read the value 'yes'"),
        ({"pro_swap": 1, "pro_lan": 1}, "shifts 'pro_swap' and 'pro_lan': LIBERO-PRO ships each perturbation"),
    ],
)
def test_bad_values_name_the_shift(spec, match):
    with pytest.raises(ValueError, match=match):
        make_shift(spec, seed=0)


def test_recipes_validate_them_as_every_shift():
    check_shift({"pro_lan": 1, "light": 0.5}, "ttt.scenes[0]", "libero.yaml")
    with pytest.raises(RecipeError, match=r"libero.yaml: env.shift.pro_swap: shift 'pro_swap': value 0.5 is neither"):
        check_shift({"pro_swap": 0.5}, "env.shift", "libero.yaml")


def test_metadata_marks_what_each_family_changes():
    changes = {name: (SHIFTS[name].changes_frames, SHIFTS[name].changes_instruction, SHIFTS[name].changes_goal)
               for name in FAMILIES}
    assert changes == {
        "pro_swap": (True, False, False),
        "pro_object": (True, False, False),
        "pro_lan": (False, True, False),  # the instruction only: TTT on it is a negative control
        "pro_task": (True, True, True),
        "pro_env": (True, False, False),
    }
    assert make_shift("pro_lan:1", seed=0).changes_frames is False
    assert make_shift("pro_lan:1+camera_rot:5", seed=0).changes_frames is True
    assert all(cls.changes_frames for name, cls in SHIFTS.items() if name != "pro_lan")


@pytest.mark.parametrize("suite", LIBERO_PRO_BASE_SUITES)
@pytest.mark.parametrize("name", list(FAMILIES))
def test_a_shift_plays_the_perturbed_suite_and_the_suite_name_is_an_alias(suite, name):
    perturbed = f"{suite}_{FAMILIES[name]}"
    assert perturbed in LIBERO_PRO_SUITES
    base, played, scene = libero_scene(suite, {name: 1, "light": 0.5}, seed=3)
    assert (base, played, scene.values, scene.seed) == (suite, perturbed, {name: 1.0, "light": 0.5}, 3)
    assert libero_scene(suite, {name: 0}, seed=3)[1] == suite  # 0: the suite itself
    # the registered name libero/<suite>_<perturbation> is the suite with the shift
    base, played, alias = libero_scene(perturbed, {"light": 0.5}, seed=3)
    assert (base, played, alias.values) == (suite, perturbed, {name: 1.0, "light": 0.5})
    assert libero_scene(perturbed, None)[:2] == (suite, perturbed)
    assert env_info(f"libero/{perturbed}").horizon == MAX_STEPS[suite]


def test_no_shift_and_other_shifts_leave_the_suite_as_it_is():
    assert libero_scene("libero_object", None) == ("libero_object", "libero_object", None)
    assert libero_scene("libero_90", "light:0.5", seed=0)[:2] == ("libero_90", "libero_90")
    assert libero_scene("libero_object_with_mug", None)[:2] == ("libero_object_with_mug", "libero_object_with_mug")


@pytest.mark.parametrize(
    "suite, shift, words",
    [
        ("libero_90", "pro_swap:1", ["shift 'pro_swap'", "not libero/libero_90"]),
        ("libero_object_swap", "pro_lan:1", ["shift 'pro_lan'", "libero/libero_object_swap is LIBERO-PRO's swap"]),
        ("libero_object_swap", "pro_swap:1", ["shift 'pro_swap'", "libero/libero_object_swap"]),
        ("libero_object_with_mug", "pro_env:1", ["shift 'pro_env'", "libero/libero_object_with_mug is a perturbed"]),
    ],
)
def test_a_family_the_suite_cannot_take_is_refused_in_one_line(suite, shift, words):
    with pytest.raises(ShiftError) as err:
        libero_scene(suite, shift, seed=0)
    _one_line_exit_2(err, *words)
    # building the env refuses it too, before LIBERO itself is needed (this runs without it)
    with pytest.raises(ShiftError) as err:
        make_libero_env(suite, 0, shift=shift, cameras=())
    _one_line_exit_2(err, *words)


def test_a_hand_given_base_env_refuses_a_family():
    # the refusal comes before the base env is used: it plays its own task file
    with pytest.raises(ShiftError) as err:
        make_libero_env("libero_object", 0, shift="pro_swap:1", base_env=object())
    _one_line_exit_2(err, "shift 'pro_swap'", "base_env")


def test_a_non_libero_env_refuses_a_family_in_one_line_naming_it():
    env = None
    with pytest.raises(ShiftError) as err:
        env = make_env("robosuite/Lift", cameras=(), shift="pro_swap:1", seed=0)
    assert env is None
    _one_line_exit_2(err, "shift 'pro_swap'", "swap perturbation", "robosuite/Lift is not a LIBERO env")
    with pytest.raises(ShiftError) as err:
        make_env("gym/FetchReach", cameras=(), shift="pro_task:1", seed=0)
    _one_line_exit_2(err, "shift 'pro_task'", "gym/FetchReach is not a LIBERO env")
    with pytest.raises(ShiftError) as err:
        shift_env(GymEnv("Pendulum-v1"), "pro_lan:1")
    _one_line_exit_2(err, "shift 'pro_lan'", "GymEnv is not a LIBERO env")
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
    with pytest.raises(ShiftError) as err:
        make_shift("pro_env:1+mass:2", seed=0).apply(model, scene="gym/FetchPush")
    _one_line_exit_2(err, "shift 'pro_env'", "gym/FetchPush is not a LIBERO env")
    assert model.body_mass[1] == pytest.approx(mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>").body_mass[1])  # nothing applied


def test_ttt_and_detect_name_scenes_by_family_with_no_special_case():
    scene = make_shift({"pro_swap": 1}, seed=0)
    assert scene_name("libero/libero_object", 0, scene.values, 0) == "libero_object-0-pro_swap1-seed0"
    assert "+".join(make_shift({"pro_lan": 1, "light": 0.5}, seed=0).values) == "pro_lan+light"  # detect's family
