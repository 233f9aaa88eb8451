"""An expert as a TorchRL policy: in-process (ExpertPolicy), or as a transform in the env's workers."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.envs import make_env
from worldagen_rl.envs.experts import (
    EXPERT_ACTION_KEY,
    CopyExpertAction,
    ExpertAction,
    ExpertEnvFactory,
    infer_env_name,
)
from worldagen_rl.keys import SUCCESS_KEY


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
    env = ParallelEnv(2, ExpertEnvFactory("gym/FetchPickAndPlace", cameras=()))
    try:
        env.set_seed(20_030)
        td = env.rollout(50, CopyExpertAction(), break_when_any_done=False)
        assert td["next", SUCCESS_KEY].any(-2).all()  # both workers succeed at some step
    finally:
        env.close()
