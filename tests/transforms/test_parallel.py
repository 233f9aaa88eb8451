"""The online transforms inside ParallelEnv workers and around a ParallelEnv (slow: process start-up)."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepActionPolicy, StepEncodingEnv
from test_instruction import CountingEncoder, expected
from torchrl.envs import Compose, ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.keys import IMAGE_KEY, NO_LANGUAGE, STATE_KEY
from worldagen_rl.transforms import (
    EncodeInstruction,
    ObservationNoise,
    RelabelInstruction,
    StateNormalization,
    action_scaling,
)

STATS = {
    "action": {"min": -torch.ones(7) * 2, "max": torch.ones(7) * 2},
    "observation/state": {"mean": torch.zeros(7), "std": torch.ones(7) * 2},
}


def _online(seed=0):
    return Compose(
        action_scaling(STATS),
        StateNormalization.from_stats(STATS),
        ObservationNoise([0.1, 0.01], in_keys=[IMAGE_KEY, STATE_KEY], seed=seed),
        RelabelInstruction(),
        EncodeInstruction(CountingEncoder()),
    )


def _worker(seed):
    return TransformedEnv(StepEncodingEnv(max_steps=5, action_low=-2.0, action_high=2.0), _online(seed))


def _check(rollout):
    assert rollout["instruction_embedding"].shape[:2] == (2, 6)
    assert (rollout["instruction_embedding"] == expected(NO_LANGUAGE)).all()
    clean = torch.arange(6).remainder(5).float() / 2  # state[0] = t, normalised by std 2
    assert (rollout[STATE_KEY][..., 0] - clean).abs().max() < 0.1
    assert (rollout[STATE_KEY][..., 0] != clean).any()


@pytest.mark.slow
def test_online_transforms_in_parallel_workers():
    env = ParallelEnv(2, [partial(_worker, 0), partial(_worker, 1)])
    try:
        rollout = env.rollout(6, StepActionPolicy(), break_when_any_done=False)
        check_env_specs(env)
    finally:
        env.close()
    _check(rollout)
    # each worker was given its own seed: different noise
    assert (rollout[0][IMAGE_KEY] != rollout[1][IMAGE_KEY]).any()


@pytest.mark.slow
def test_online_transforms_around_a_parallel_env():
    base = partial(StepEncodingEnv, max_steps=5, action_low=-2.0, action_high=2.0)
    env = TransformedEnv(ParallelEnv(2, base), _online())
    try:
        rollout = env.rollout(6, StepActionPolicy(), break_when_any_done=False)
        check_env_specs(env)
    finally:
        env.close()
    _check(rollout)
