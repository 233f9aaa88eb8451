"""Helpers of the experts' tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

from worldagen_rl.envs import make_env
from worldagen_rl.envs.experts import ExpertPolicy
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


def play_episode(env, policy, seed: int):
    """One episode of ``policy`` on ``env`` from the env seed ``seed``, to its end."""
    env.set_seed(seed)
    policy.reset()
    return env.rollout(100_000, policy, break_when_any_done=True)


def assert_expert_succeeds(name: str, seeds=(20_001, 20_002)) -> None:
    """The expert of ``name`` solves its task from each env seed in ``seeds``."""
    env = make_env(name, cameras=())
    try:
        for seed in seeds:
            td = play_episode(env, ExpertPolicy(env, seed=seed), seed)
            assert td["next", SUCCESS_KEY].any(), f"{name} failed on seed {seed}"
    finally:
        env.close()
