"""The LIBERO scripted experts on the real simulator (in the LIBERO venv), and their table.

The simulator tests need LIBERO (``docs/libero.md``: its own venv, robosuite
1.4); elsewhere they are skipped with that reason. One env per task is built
for the whole module (building one takes 8-25 s here).
"""

import importlib.util
import json

import numpy as np
import pytest

from benchmarks.libero_experts import main as bench_main
from benchmarks.libero_experts import render_table
from worldagen_rl.envs.libero_env import MAX_STEPS
from worldagen_rl.envs.experts.libero import (
    LiberoObjectExpert,
    LiberoSpatialExpert,
    demonstration_start,
    libero_goal,
    make_libero_expert,
    make_task_env,
    run_episode,
)

HAS_LIBERO = importlib.util.find_spec("libero") is not None
_skip_without_libero = pytest.mark.skipif(
    not HAS_LIBERO, reason="LIBERO is not installed here: it runs in its own venv (docs/libero.md)"
)


def needs_libero(test):
    """A test on LIBERO's simulator: marked ``libero`` (``-m libero`` in the LIBERO venv), skipped without it."""
    return pytest.mark.libero(_skip_without_libero(test))


@pytest.fixture(scope="module")
def object_env():
    env, bench = make_task_env("libero_object", 0, hard_reset=False)
    yield env, bench.get_task_init_states(0)
    env.close()


@pytest.fixture(scope="module")
def spatial_env():
    env, bench = make_task_env("libero_spatial", 0, hard_reset=False)
    yield env, bench.get_task_init_states(0)
    env.close()


# --------------------------------------------------------------------------
# without the simulator
# --------------------------------------------------------------------------


def test_goal_other_than_one_in_or_on_is_refused():
    class Env:
        parsed_problem = {"goal_state": [["Open", "wooden_cabinet_1_top_region"]]}

    with pytest.raises(ValueError, match="one In/On goal"):
        libero_goal(Env())


def test_missed_grasps_out_of_range_and_unknown_suite_are_refused():
    with pytest.raises(ValueError, match="missed_grasps"):
        LiberoObjectExpert(missed_grasps=1.5)
    with pytest.raises(ValueError, match="libero/libero_object"):
        make_libero_expert("libero/libero_90")


def test_missed_grasps_draw_is_seeded_and_its_own():
    # the same seed steers the same episodes; the other episode parameters are those of missed_grasps=0
    def draws(seed, share):
        e = LiberoSpatialExpert(seed, missed_grasps=share)
        out = []
        for _ in range(20):
            e.reset()
            out.append((e.steered, e.hover, e.close_steps))
        return out

    a, b, plain = draws(4, 0.5), draws(4, 0.5), draws(4, 0.0)
    assert a == b
    assert 0 < sum(s for s, _, _ in a) < 20
    assert [(h, c) for _, h, c in a] == [(h, c) for _, h, c in plain]


def test_table_gives_each_task_and_the_suite_mean(tmp_path):
    cells = [
        {"suite": "libero_object", "task_id": k, "language": f"task {k}", "success": [True] * k + [False] * (4 - k),
         "steps": [100] * 4, "seconds": [1.0] * 4}
        for k in (1, 3)
    ]
    table = render_table(cells)
    assert "| libero_object | 1 | task 1 | 1/4 | 25% |" in table
    assert "| libero_object | 3 | task 3 | 3/4 | 75% |" in table
    assert "mean of the task rates 50.0%, lowest task 25%" in table
    for c in cells:
        (tmp_path / f"libero_object-task{c['task_id']}.json").write_text(json.dumps(c))
    assert bench_main(["--table", "--results", str(tmp_path)]) == 0
    assert (tmp_path / "README.md").read_text().endswith(table)


# --------------------------------------------------------------------------
# on the simulator
# --------------------------------------------------------------------------


@needs_libero
@pytest.mark.parametrize("state", [0, 1])
def test_object_expert_solves_official_states(object_env, state):
    env, init = object_env
    out = run_episode(env, make_libero_expert("libero/libero_object", seed=state), max_steps=MAX_STEPS["libero_object"],
                      init_state=init[state])
    assert out["success"], f"libero_object task 0, official state {state}: not solved in {out['steps']} steps"


@needs_libero
@pytest.mark.parametrize("state", [0, 1])
def test_spatial_expert_solves_official_states(spatial_env, state):
    env, init = spatial_env
    out = run_episode(env, make_libero_expert("libero/libero_spatial", seed=state),
                      max_steps=MAX_STEPS["libero_spatial"], init_state=init[state])
    assert out["success"], f"libero_spatial task 0, official state {state}: not solved in {out['steps']} steps"


@needs_libero
def test_same_seed_same_actions_and_noise_is_honoured(object_env):
    env, init = object_env

    def run(seed, noise):
        expert = LiberoObjectExpert(seed, missed_grasps=0.0)
        return run_episode(env, expert, max_steps=30, init_state=init[2], noise_std=noise, noise_seed=seed)

    a, b, other, clean = run(5, 0.1), run(5, 0.1), run(6, 0.1), run(5, 0.0)
    np.testing.assert_array_equal(a["labels"], b["labels"])
    np.testing.assert_array_equal(a["executed"], b["executed"])
    assert not np.array_equal(a["executed"], other["executed"])
    np.testing.assert_array_equal(clean["executed"], clean["labels"])
    noise = a["executed"] - a["labels"]
    inside = np.abs(a["executed"]) < 0.99  # away from the clip at +-1
    assert 0.07 < noise[inside].std() < 0.13


@needs_libero
def test_soft_reset_episode_is_the_hard_reset_one(object_env):
    # the measurement resets softly between episodes (fast); its episodes must be the standard hard reset's
    soft_env, init = object_env
    hard_env, _ = make_task_env("libero_object", 0)  # LIBERO's default: hard_reset=True
    try:
        def run(env, state):
            return run_episode(env, LiberoObjectExpert(3), max_steps=25, init_state=init[state], noise_std=0.1)["executed"]

        hard = [run(hard_env, s) for s in (3, 4, 3)]
        soft = [run(soft_env, s) for s in (3, 4, 3)]
    finally:
        hard_env.close()
    for h, s in zip(hard, soft):
        np.testing.assert_array_equal(h, s)
    np.testing.assert_array_equal(soft[0], soft[2])


@needs_libero
def test_missed_grasp_is_executed_then_recovered(spatial_env):
    env, init = spatial_env
    expert = LiberoSpatialExpert(seed=1, missed_grasps=1.0)
    steered = []
    out = run_episode(env, expert, max_steps=MAX_STEPS["libero_spatial"], init_state=init[0],
                      on_step=lambda env, e: steered.append(e.steered))
    assert steered[0] and not steered[-1], "the episode begins steered and ends with the expert in charge"
    n = steered.index(False)
    differs = np.any(out["executed"][:n] != out["labels"][:n], axis=1)
    assert differs.mean() > 0.5, "while steered, what is executed is the missed attempt, not the label"
    assert (out["executed"][:n, -1] > 0).any(), "the steered attempt closes the hand"
    np.testing.assert_array_equal(out["executed"][n + 1:], out["labels"][n + 1:])
    assert out["success"], f"the expert did not recover from the missed grasp in {out['steps']} steps"


@needs_libero
def test_demonstration_starts_are_seeded_placements_never_official_states(object_env):
    env, init = object_env
    n = env.env.sim.model.nq
    official = np.asarray(init)[:, 1 : 1 + n]  # flattened sim state: time, qpos, qvel
    starts = []
    for seed in range(3):
        demonstration_start(env, seed, settle_steps=0)
        starts.append(env.get_sim_state()[1 : 1 + n].copy())
    demonstration_start(env, 0, settle_steps=0)
    np.testing.assert_allclose(env.get_sim_state()[1 : 1 + n], starts[0], atol=1e-9)  # seeded
    assert np.abs(starts[1] - starts[2]).max() > 1e-3, "two seeds gave the same placement"
    for seed, start in enumerate(starts):
        nearest = np.abs(official - start).max(axis=1).min()
        assert nearest > 1e-3, f"demonstration seed {seed} starts at an official initial state (max diff {nearest:.2e})"
