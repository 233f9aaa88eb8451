"""The Lift expert: it solves the task through the real env, and shows a missed grasp then recovers."""

from __future__ import annotations

import pytest
import torch
from _experts_util import play_episode

from worldagen_rl.envs.experts import EXPERT_ACTION_KEY, ExpertPolicy, make_expert
from worldagen_rl.keys import SUCCESS_KEY


@pytest.mark.parametrize("seed", [20_001, 20_002])
def test_lift_expert_succeeds(lift_env, seed):
    td = play_episode(lift_env, ExpertPolicy(lift_env, seed=seed), seed)
    assert td["next", SUCCESS_KEY].any()
    assert td.shape[0] < 150  # the env's horizon is 200
    actions = td["action"]
    assert actions.dtype == torch.float32 and actions.shape[-1] == 7
    assert actions.abs().max() <= 1.0


def test_lift_expert_survives_noisy_execution(lift_env):
    policy = ExpertPolicy(lift_env, seed=3, noise_std=0.1)
    td = play_episode(lift_env, policy, 20_003)
    assert td["next", SUCCESS_KEY].any()
    # the executed action is the label plus noise, clipped
    assert not torch.equal(td["action"], td[EXPERT_ACTION_KEY])
    assert (td["action"] - td[EXPERT_ACTION_KEY]).abs().max() < 1.0


def test_demonstrations_differ_between_expert_seeds(lift_env):
    runs = [play_episode(lift_env, ExpertPolicy(lift_env, seed=s), 20_010)["action"] for s in (0, 1)]
    n = min(len(runs[0]), len(runs[1]))
    assert not torch.allclose(runs[0][:n], runs[1][:n])


def test_expert_is_deterministic_given_its_seed(lift_env):
    runs = [play_episode(lift_env, ExpertPolicy(lift_env, seed=5), 20_011)["action"] for _ in range(2)]
    assert torch.equal(runs[0], runs[1])


def test_lift_expert_shows_a_missed_grasp_then_recovers(lift_env):
    policy = ExpertPolicy(lift_env, seed=4, noise_std=0.1, expert_kwargs={"missed_grasps": 1.0})
    expert, sim = policy.expert, lift_env.sim_env
    lift_env.set_seed(20_020)
    td = lift_env.reset()
    rest_z = float(sim.sim.data.body_xpos[sim.cube_body_id][2])
    steered, last_steered = 0, None
    for t in range(200):
        td = lift_env.step(policy(td))
        cube_z = float(sim.sim.data.body_xpos[sim.cube_body_id][2])
        if expert.steered:
            steered += 1
            last_steered = t
            assert cube_z < rest_z + 0.005, "the steered attempt must miss the cube"
        elif steered and t == last_steered + 1:
            # the miss just ended: the hand closed on nothing above the cube; the label opens it
            assert expert._finger_gap(sim) < 0.005
            assert expert._eef(sim)[0][2] > rest_z + 0.02
            assert td[EXPERT_ACTION_KEY][-1] == -1.0
        if td["next", SUCCESS_KEY].item():
            break
        td = td["next"]
    assert 20 < steered < 150 and td["next", SUCCESS_KEY].item()


def test_missed_grasps_leave_the_other_episode_parameters_alone():
    plain, missing = make_expert("robosuite/Lift", seed=9), make_expert("robosuite/Lift", seed=9, missed_grasps=0.5)
    shown = []
    for _ in range(12):
        for name in ("hover", "grasp_dz", "close_steps", "lift_height", "speed"):
            assert getattr(plain, name) == getattr(missing, name)
        assert (plain.grasp_dxy == missing.grasp_dxy).all() and not plain.steered
        shown.append(missing.steered)
        plain.reset()
        missing.reset()
    assert any(shown) and not all(shown)
    with pytest.raises(ValueError, match="missed_grasps=1.5"):
        make_expert("robosuite/Lift", missed_grasps=1.5)
    with pytest.raises(TypeError):
        make_expert("robosuite/Door", missed_grasps=0.5)
