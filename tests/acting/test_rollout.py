"""Evaluation under faults: unstable physics in one env of a batched env, a dead ParallelEnv worker.

The env is the toy reach env in the real acting stack (instruction encoding,
unit history, the chunk executor over a tiny WorldAgen's actor), rolled out
by :func:`rollout_episodes`, the function ``worldagen eval`` runs.
"""

import functools
import multiprocessing
import sys
import time
from pathlib import Path

import pytest
import torch
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import RandomPolicy

sys.path.insert(0, str(Path(__file__).parents[1] / "ttt"))
import _toy_ttt  # noqa: E402

from worldagen_rl.envs.runtime import SEED_KEY, GuardedFactory, UnstablePhysics, close_env, seeded_env  # noqa: E402
from worldagen_rl.acting.rollout import EvalResult, rollout_episodes  # noqa: E402
from worldagen_rl.transforms.history import UnitHistory  # noqa: E402
from worldagen_rl.transforms.instruction import EncodeInstruction  # noqa: E402
from worldagen_rl.transforms.multistep import UnitChunkExecutor  # noqa: E402

HORIZON = 12


def acting(base, model):
    """The eval stack of ``make_policy_env`` around a batched toy env, and the actor's policy."""
    env = TransformedEnv(base, Compose(InitTracker(), StepCounter(max_steps=HORIZON),
                                       EncodeInstruction(_toy_ttt.encoder()), UnitHistory(1, 5, 2)))
    return env, UnitChunkExecutor(model.actor(), n=1, m=5)


def finite_inputs_only(model):
    """A forward pre-hook that records every non-finite float the model is given."""
    seen = []

    def check(module, args):
        for key, value in args[0].items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point() and not torch.isfinite(value).all():
                seen.append(key)

    model.register_forward_pre_hook(check)
    return seen


def physics_guard(env):
    """The guard ``rollout_episodes`` put first among the env's transforms."""
    guard = env.transform[0]
    assert isinstance(guard, UnstablePhysics)
    return guard


@pytest.fixture
def model():
    torch.manual_seed(0)
    return _toy_ttt.make_parts().model


@pytest.mark.parametrize("fault", [dict(nan_seeds=[0], nan_step=3), dict(warn_seeds=[0], nan_step=3)],
                         ids=["nan_state", "mujoco_warning"])
def test_unstable_env_ends_its_episodes_as_failed_and_the_other_goes_on(model, fault):
    bad_inputs = finite_inputs_only(model)
    base = SerialEnv(2, [functools.partial(_toy_ttt.make_env, seed=0),
                         functools.partial(_toy_ttt.make_env, seed=0, **fault)])
    env, policy = acting(base, model)
    try:
        # one batch: just the 2 x HORIZON steps env 0 needs for its two episodes
        episodes, _, rollouts = rollout_episodes(env, policy, 4, keep_rollouts=4, progress=False,
                                                 frames_per_batch=2 * 2 * HORIZON)
    finally:
        close_env(env)
    assert [(e.unstable, e.length) for e in episodes] == [(False, HORIZON)] * 2 + [(True, 3)] * 2
    assert not any(e.success for e in episodes[2:])
    summary = EvalResult("toy/Reach", episodes).summary()
    assert summary["unstable"] == 2 and summary["episodes"] == 4
    assert [(e["unstable"], e["length"], e["success"]) for e in summary["per_episode"]] == \
        [(e.unstable, e.length, e.success) for e in episodes]
    assert bad_inputs == [], "a non-finite value reached the model"
    events = physics_guard(env).events
    # (the collector runs on to the end of its batch: env 1 blows up again in every episode)
    assert len(events) >= 2 and {(e["env"], e["step"]) for e in events} == {(1, 2)}
    reason = "non-finite" if "nan_seeds" in fault else "MuJoCo warned"
    assert all(reason in e["reason"] for e in events), events
    assert len(rollouts) == 2 and all(r.shape[0] == HORIZON for r in rollouts), "unstable episodes are not kept"
    for rollout in rollouts:
        for key, value in rollout.items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                assert torch.isfinite(value).all(), key


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_unstable_worker_of_a_parallel_env(model):
    bad_inputs = finite_inputs_only(model)
    # MuJoCo's warnings are only readable inside the worker: each worker has its own guard
    factories = [GuardedFactory(functools.partial(_toy_ttt.make_env, seed=0)),
                 GuardedFactory(functools.partial(_toy_ttt.make_env, seed=0, warn_seeds=[0]))]
    env, policy = acting(ParallelEnv(2, factories), model)
    try:
        episodes, _, _ = rollout_episodes(env, policy, 4, progress=False)
    finally:
        close_env(env)
    assert [e.unstable for e in episodes] == [False, False, True, True]
    assert bad_inputs == []
    assert all("env's own guard" in e["reason"] for e in physics_guard(env).events)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_dead_worker_is_one_clear_error_not_a_hang():
    factories = [functools.partial(_toy_ttt.make_env, seed=0),
                 functools.partial(_toy_ttt.make_env, seed=0, crash_seeds=[0])]
    env = TransformedEnv(ParallelEnv(2, factories), StepCounter(max_steps=HORIZON))
    t0 = time.monotonic()
    try:
        with pytest.raises(RuntimeError) as info:
            rollout_episodes(env, RandomPolicy(env.full_action_spec), 4, progress=False, desc="eval toy/Reach")
    finally:
        close_env(env)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("eval toy/Reach: an env worker process died after 0 of 4 episodes")
    assert message.endswith("run the same command again (eval.workers=1 shows the env's own error)")
    assert time.monotonic() - t0 < 120
    deadline = time.monotonic() + 20
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert multiprocessing.active_children() == [], "the live worker was left running"


def seeded_toy(workers, base, **seeds_kwargs):
    """The toy env batched over ``workers`` as ``make_policy_env`` builds it: worker w plays seeds base + w, base + w + W..."""
    from worldagen_rl.envs.runtime import EpisodeSeeds

    factories = [functools.partial(seeded_env, functools.partial(_toy_ttt.make_env, seed=base), base,
                                   offset=w, stride=workers) for w in range(workers)]
    if seeds_kwargs:  # a schedule that skips seeds
        factories = [lambda: TransformedEnv(_toy_ttt.make_env(), EpisodeSeeds(base, **seeds_kwargs))]
    return SerialEnv(len(factories), factories)


def test_the_episodes_of_a_seed_schedule_do_not_depend_on_the_number_of_workers(model):
    seen = {}
    for workers in (1, 2, 3):
        env, policy = acting(seeded_toy(workers, 100), model)
        try:
            episodes, _, rollouts = rollout_episodes(env, policy, 4, seeds=range(100, 104), keep_rollouts=8,
                                                     progress=False)
        finally:
            close_env(env)
        assert [e.seed for e in episodes] == [100, 101, 102, 103]
        first_states = {int(r[0][SEED_KEY]): r[0]["observation", "state"].tolist() for r in rollouts}
        seen[workers] = [(e.seed, e.length, e.success, first_states.get(e.seed)) for e in episodes]
    assert seen[1] == seen[2] == seen[3]
    assert len({str(s[3]) for s in seen[1]}) == 4, "each seed is its own scene"


def test_a_seed_no_env_will_play_is_one_clear_error(model):
    env, policy = acting(seeded_toy(1, 100, skip=[101]), model)
    try:
        with pytest.raises(RuntimeError, match="no env will play seed 101"):
            rollout_episodes(env, policy, 3, seeds=[100, 101, 102], progress=False, desc="eval toy/Reach")
        with pytest.raises(ValueError, match="3 distinct seeds"):
            rollout_episodes(env, policy, 3, seeds=[100, 100, 102], progress=False)
    finally:
        close_env(env)
    plain, policy = acting(SerialEnv(1, [_toy_ttt.make_env]), model)
    try:
        with pytest.raises(ValueError, match="writes no"):
            rollout_episodes(plain, policy, 1, seeds=[0], progress=False)
    finally:
        close_env(plain)
