"""The env runtime alone: episode seeding, the physics guard, dead-worker handling.

The env is the toy reach env of the collection tests (``tests/data/_toy_env.py``),
which blows up or raises a MuJoCo-like warning on the seeds it is told.
"""

import sys
from pathlib import Path

import torch
from torchrl.envs import Compose, SerialEnv, StepCounter, TransformedEnv

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))
from _toy_env import ToyReachEnv  # noqa: E402

from worldagen_rl.envs.runtime import (  # noqa: E402
    PHYSICS_UNSTABLE_KEY,
    SEED_KEY,
    EpisodeSeeds,
    UnstablePhysics,
    close_env,
    guard_physics,
    seeded_env,
    worker_died,
)
from worldagen_rl.keys import STATE_KEY  # noqa: E402


def test_episode_seeds_schedule_skips_tried_seeds():
    env = TransformedEnv(ToyReachEnv(), EpisodeSeeds(5, offset=1, stride=3, skip=[9]))
    resets = [env.reset() for _ in range(3)]
    assert [int(td["collect", "seed"]) for td in resets] == [6, 12, 15]
    # each episode starts as a fresh env seeded by hand with its seed does.
    for td in resets:
        direct = ToyReachEnv()
        direct.set_seed(int(td["collect", "seed"]))
        assert torch.equal(direct.reset()[STATE_KEY], td[STATE_KEY])


def test_seeded_env_workers_share_one_schedule():
    envs = [seeded_env(ToyReachEnv, 100, offset=w, stride=2) for w in range(2)]
    seeds = sorted(int(env.reset()[SEED_KEY]) for env in envs for _ in range(2))
    assert seeds == [100, 101, 102, 103]


def rollout(env, steps=6):
    td = env.reset()
    out = []
    for _ in range(steps):
        td = env.rand_step(td)
        out.append(td["next"].clone())
        td = td["next"]
    return out


def test_nan_state_ends_the_episode_with_finite_values():
    env = guard_physics(TransformedEnv(ToyReachEnv(nan_seeds=[0], nan_step=3), StepCounter()))
    assert isinstance(env.transform[0], UnstablePhysics)
    steps = rollout(env, 3)
    flags = [bool(s[PHYSICS_UNSTABLE_KEY]) for s in steps]
    assert flags == [False, False, True]
    assert bool(steps[-1]["terminated"]) and bool(steps[-1]["done"]) and not bool(steps[-1]["success"])
    assert torch.isfinite(steps[-1][STATE_KEY]).all()
    assert env.transform[0].events == [{"env": 0, "step": 2, "reason": f"non-finite {STATE_KEY}"}]


def test_mujoco_warning_flags_only_the_sub_env_that_warned():
    base = SerialEnv(2, [ToyReachEnv, lambda: ToyReachEnv(warn_seeds=[0], nan_step=2)])
    env = guard_physics(base)
    try:
        steps = rollout(env, 2)
    finally:
        close_env(env)
    assert steps[-1][PHYSICS_UNSTABLE_KEY].flatten().tolist() == [False, True]
    assert [e["env"] for e in env.transform.events] == [1]
    assert "MuJoCo warned" in env.transform.events[0]["reason"]


def test_guard_physics_adds_one_guard_in_front():
    env = guard_physics(guard_physics(TransformedEnv(ToyReachEnv(), Compose(StepCounter()))))
    kinds = [type(t) for t in env.transform]
    assert kinds == [UnstablePhysics, StepCounter]


def test_worker_died_reads_torchrl_messages_and_pipes():
    assert worker_died(RuntimeError("Cannot proceed, worker 1 dead."))
    assert worker_died(RuntimeError("At least one process failed: worker 0 (exit code 3)."))
    assert worker_died(BrokenPipeError()) and worker_died(EOFError())
    assert not worker_died(RuntimeError("shape mismatch")) and not worker_died(ValueError("dead"))


def test_close_env_twice_is_quiet():
    env = SerialEnv(1, [ToyReachEnv])
    env.reset()
    close_env(env)
    close_env(env)
    assert env.is_closed
