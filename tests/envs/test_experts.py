"""Scripted experts: they solve their tasks through the real envs, and run as TorchRL policies."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.envs import make_env
from worldagen_rl.envs.experts import (
    EXPERT_ACTION_KEY,
    CopyExpertAction,
    ExpertAction,
    ExpertEnvFactory,
    ExpertPolicy,
    infer_env_name,
    list_experts,
    make_expert,
)
from worldagen_rl.keys import SUCCESS_KEY

ALL_TASKS = (
    "robosuite/Lift",
    "robosuite/Stack",
    "robosuite/PickPlaceCan",
    "robosuite/PickPlace",
    "robosuite/NutAssemblyRound",
    "robosuite/Door",
    "gym/FetchReach",
    "gym/FetchPush",
    "gym/FetchPickAndPlace",
)


def _episode(env, policy, seed: int):
    env.set_seed(seed)
    policy.reset()
    return env.rollout(100_000, policy, break_when_any_done=True)


@pytest.fixture(scope="module")
def lift_env():
    env = make_env("robosuite/Lift", cameras=())
    yield env
    env.close()


@pytest.fixture(scope="module")
def fetch_env():
    env = make_env("gym/FetchPickAndPlace", cameras=())
    yield env
    env.close()


def test_every_task_has_an_expert():
    assert sorted(ALL_TASKS) == list_experts()


def test_unknown_env_names_the_env():
    with pytest.raises(ValueError, match="robosuite/Nope"):
        make_expert("robosuite/Nope")


@pytest.mark.parametrize("seed", [20_001, 20_002])
def test_lift_expert_succeeds(lift_env, seed):
    td = _episode(lift_env, ExpertPolicy(lift_env, seed=seed), seed)
    assert td["next", SUCCESS_KEY].any()
    assert td.shape[0] < 150  # the env's horizon is 200
    actions = td["action"]
    assert actions.dtype == torch.float32 and actions.shape[-1] == 7
    assert actions.abs().max() <= 1.0


def test_lift_expert_survives_noisy_execution(lift_env):
    policy = ExpertPolicy(lift_env, seed=3, noise_std=0.1)
    td = _episode(lift_env, policy, 20_003)
    assert td["next", SUCCESS_KEY].any()
    # the executed action is the label plus noise, clipped
    assert not torch.equal(td["action"], td[EXPERT_ACTION_KEY])
    assert (td["action"] - td[EXPERT_ACTION_KEY]).abs().max() < 1.0


@pytest.mark.parametrize("seed", [20_001, 20_002, 20_003])
def test_fetch_pick_and_place_expert_succeeds(fetch_env, seed):
    td = _episode(fetch_env, ExpertPolicy(fetch_env, seed=seed), seed)
    assert td["next", SUCCESS_KEY].any()
    assert td["action"].shape[-1] == 4


def test_demonstrations_differ_between_expert_seeds(lift_env):
    runs = [_episode(lift_env, ExpertPolicy(lift_env, seed=s), 20_010)["action"] for s in (0, 1)]
    n = min(len(runs[0]), len(runs[1]))
    assert not torch.allclose(runs[0][:n], runs[1][:n])


def test_expert_is_deterministic_given_its_seed(lift_env):
    runs = [_episode(lift_env, ExpertPolicy(lift_env, seed=5), 20_011)["action"] for _ in range(2)]
    assert torch.equal(runs[0], runs[1])


def test_expert_notices_a_new_episode(lift_env):
    expert = make_expert("robosuite/Lift", seed=0)
    sim = lift_env.sim_env  # make_env returns the RobosuiteEnv itself when there is no shift
    lift_env.set_seed(1)
    lift_env.reset()
    for _ in range(40):
        lift_env.step(TensorDict({"action": torch.as_tensor(expert.act(sim))}, []))
    assert expert.phase != "approach"
    lift_env.reset()  # no expert.reset(): the simulator's clock went back
    expert.act(sim)
    assert expert.phase == "approach" and expert.t == 1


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


def test_infer_env_name(lift_env, fetch_env):
    assert infer_env_name(lift_env) == "robosuite/Lift"
    assert infer_env_name(fetch_env) == "gym/FetchPickAndPlace"


def test_expert_action_transform_labels_every_step():
    env = TransformedEnv(make_env("gym/FetchReach", cameras=()), ExpertAction("gym/FetchReach", seed=0))
    check_env_specs(env)
    env.set_seed(20_020)
    td = env.rollout(20, CopyExpertAction(), break_when_any_done=True)
    assert td["next", SUCCESS_KEY].any()
    assert torch.equal(td["action"], td[EXPERT_ACTION_KEY])
    assert (EXPERT_ACTION_KEY[0], EXPERT_ACTION_KEY[1]) in td["next"].keys(True)
    env.close()


def test_expert_action_rejects_a_mismatched_env():
    env = TransformedEnv(make_env("gym/FetchReach", cameras=()), ExpertAction("robosuite/Lift"))
    with pytest.raises(ValueError, match="entries"):
        env.observation_spec
    env.close()


def test_copy_expert_action_noise_and_errors():
    label = torch.zeros(64, 7)
    gen = torch.Generator().manual_seed(0)
    out = CopyExpertAction(noise_std=0.1, generator=gen)(TensorDict({EXPERT_ACTION_KEY: label}, [64]))
    assert 0.05 < out["action"].std() < 0.2
    with pytest.raises(KeyError, match="ExpertAction"):
        CopyExpertAction()(TensorDict({}, []))
    with pytest.raises(ValueError, match="noise_std"):
        CopyExpertAction(noise_std=-1)


@pytest.mark.slow
def test_expert_action_in_parallel_env():
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(2, ExpertEnvFactory("gym/FetchPickAndPlace", cameras=()))
    try:
        env.set_seed(20_030)
        td = env.rollout(50, CopyExpertAction(), break_when_any_done=False)
        assert td["next", SUCCESS_KEY].any(-2).all()  # both workers succeed at some step
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in ALL_TASKS if n not in ("robosuite/Lift", "gym/FetchPickAndPlace")])
def test_expert_succeeds(name):
    env = make_env(name, cameras=())
    try:
        for seed in (20_001, 20_002):
            td = _episode(env, ExpertPolicy(env, seed=seed), seed)
            assert td["next", SUCCESS_KEY].any(), f"{name} failed on seed {seed}"
    finally:
        env.close()
