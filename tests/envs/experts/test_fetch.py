"""The Fetch experts solve their tasks through the real envs."""

from __future__ import annotations

import pytest
from _experts_util import assert_expert_succeeds, play_episode

from worldagen_rl.envs.experts import ExpertPolicy
from worldagen_rl.keys import SUCCESS_KEY


@pytest.mark.parametrize("seed", [20_001, 20_002, 20_003])
def test_fetch_pick_and_place_expert_succeeds(fetch_env, seed):
    td = play_episode(fetch_env, ExpertPolicy(fetch_env, seed=seed), seed)
    assert td["next", SUCCESS_KEY].any()
    assert td["action"].shape[-1] == 4


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gym/FetchReach", "gym/FetchPush"])
def test_expert_succeeds(name):
    assert_expert_succeeds(name)
