"""UnitHistory and UnitChunkExecutor: online units equal offline ones, per-env resets, the acting clock."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepActionPolicy, StepEncodingEnv
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.multistep import UnitChunkExecutor
from worldagen_rl.transforms.units import TrajectoryUnits

STEP_KEYS = ("observation", "action", "step_count", "language_instruction")


def reference_units(episode: TensorDictBase, n: int, m: int, causal: bool):
    """Every complete unit of one recorded episode, cut offline by TrajectoryUnits."""
    L = episode.shape[0]
    N = (L - n) // m
    assert N >= 1, "episode too short for a reference"
    # the episode from its step 0: aligned on step_count or not, the same units
    return TrajectoryUnits(n, m, N, causal=causal)(episode.select(*STEP_KEYS)), N


def split_episodes(rollout_1d: TensorDictBase):
    """Splits one env's rollout [T] at its resets (step_count == 0)."""
    starts = (rollout_1d["step_count"][:, 0] == 0).nonzero().flatten().tolist() + [rollout_1d.shape[0]]
    return [rollout_1d[a:b] for a, b in zip(starts[:-1], starts[1:]) if b > a]


def assert_online_equals_offline(rollout_1d, n, m, k, causal, full_rollouts=None):
    """Compares the view at every step with the offline units of the same episode.

    ``full_rollouts`` holds, per episode, a longer recording of the same episode (the
    env is deterministic) so the reference can cut every unit the view shows.
    """
    compared = 0
    for e, episode in enumerate(split_episodes(rollout_1d)):
        reference = full_rollouts[e] if full_rollouts is not None else episode
        ref, N = reference_units(reference, n, m, causal)
        for t in range(episode.shape[0]):
            view = episode[t]["unit"]
            assert int(episode[t]["step_count"]) == t
            j = 0 if t < n else 1 + (t - n) // m
            for i in range(k + 1):
                J = j - k + i
                slot = view[i]
                if J < 0:
                    assert bool(slot["is_pad"]) and slot["action_is_pad"].all() and int(slot["step_count"]) == 0
                    assert (slot["observation", "state"] == 0).all() and (slot["action"] == 0).all()
                    assert slot["language_instruction"] == ""
                    continue
                if J >= N:
                    continue
                r = ref["unit"][J]
                assert not bool(slot["is_pad"])
                for name in ("image", "wrist_image", "state", "vector"):
                    assert (slot["observation", name] == r["observation", name]).all(), (t, i, name)
                assert bool(slot["is_first"]) == bool(r["is_first"])
                assert int(slot["step_count"]) == int(r["step_count"])
                assert (slot["action_is_pad"] == r["action_is_pad"]).all()
                assert slot["language_instruction"] == r["language_instruction"]
                if i < k:
                    assert (slot["action"] == r["action"]).all(), (t, i)
                else:
                    assert (slot["action"] == 0).all()
                compared += 1
    return compared


def _env(n, m, k, causal=False, max_steps=30, **kw):
    return TransformedEnv(
        StepEncodingEnv(max_steps=max_steps, switch_every=4, **kw),
        UnitHistory(n, m, k, causal=causal),
    )


@pytest.mark.parametrize(
    "n,m,k,causal",
    [(1, 5, 2, False), (1, 3, 0, False), (1, 1, 3, False), (2, 3, 2, True), (3, 5, 1, True), (4, 4, 2, True)],
)
def test_online_history_equals_offline_units(n, m, k, causal):
    env = _env(n, m, k, causal)
    rollout = env.rollout(30, StepActionPolicy())
    assert rollout["unit"].batch_size == torch.Size([30, k + 1])
    compared = assert_online_equals_offline(rollout, n, m, k, causal)
    assert compared >= 20


def _cut(episode: TensorDictBase, r: int) -> TensorDictBase:
    """The episode taken to begin at its step ``r`` (what ``random_start`` / ``anchor="current"`` read)."""
    cut = episode[r:].clone()
    cut["step_count"] = cut["step_count"] - r
    return cut


@pytest.mark.parametrize("n,m,k,causal", [(1, 5, 2, False), (1, 3, 1, False), (2, 4, 2, True)])
def test_sliding_history_equals_the_units_of_the_episode_cut_where_its_grid_starts(n, m, k, causal):
    rollout = TransformedEnv(
        StepEncodingEnv(max_steps=30, switch_every=4), UnitHistory(n, m, k, causal=causal, anchor="current")
    ).rollout(30, StepActionPolicy())
    compared = 0
    for t in range(rollout.shape[0]):
        r = t if t < n else (t - n) % m
        ref, N = reference_units(_cut(rollout, r), n, m, causal)
        j = 0 if t - r < n else 1 + (t - r - n) // m
        view = rollout[t]["unit"]
        assert int(view[-1]["step_count"]) == t  # the current unit starts now
        for i in range(k + 1):
            J, slot = j - k + i, view[i]
            assert bool(slot["is_pad"]) == (J < 0)
            if J < 0 or J >= N:
                continue
            ref_unit = ref["unit"][J]
            for name in ("image", "wrist_image", "state", "vector"):
                assert (slot["observation", name] == ref_unit["observation", name]).all(), (t, i, name)
            assert int(slot["step_count"]) == int(ref_unit["step_count"]) + r
            assert bool(slot["is_first"]) == bool(ref_unit["is_first"])
            assert (slot["action_is_pad"] == ref_unit["action_is_pad"]).all()
            assert slot["language_instruction"] == ref_unit["language_instruction"]
            if i < k:
                assert (slot["action"] == ref_unit["action"]).all(), (t, i)
            compared += 1
    assert compared >= 40


def test_n_greater_than_one_needs_causal_and_sizes_are_checked():
    with pytest.raises(ValueError, match="n=2 > 1 needs causal=True"):
        UnitHistory(2, 3, 1)
    with pytest.raises(ValueError, match="n=4.*m=3"):
        UnitHistory(4, 3, 1, causal=True)
    with pytest.raises(ValueError, match="history=-1"):
        UnitHistory(1, 3, -1)
    with pytest.raises(ValueError, match="anchor.*'now'"):
        UnitHistory(1, 3, 1, anchor="now")
    with pytest.raises(RuntimeError, match="TrajectoryUnits"):
        UnitHistory(1, 3, 1)(StepEncodingEnv().reset())
    with pytest.raises(KeyError, match="wrist_image"):
        TransformedEnv(StepEncodingEnv(wrist=False), UnitHistory(1, 3, 1, cameras=["wrist_image"])).observation_spec


def test_env_contract_single():
    env = _env(1, 3, 2, max_steps=8)
    check_env_specs(env)
    spec = env.observation_spec["unit"]
    assert spec.shape == torch.Size([3])
    assert spec["observation", "image"].shape == torch.Size([3, 1, 3, 4, 4])
    assert spec["action"].shape == torch.Size([3, 3, 7])


def _lengths_env(lengths, n, m, k, causal=False, batched=SerialEnv, **kw):
    makers = [partial(StepEncodingEnv, max_steps=L, switch_every=4) for L in lengths]
    return TransformedEnv(batched(len(lengths), makers, **kw), UnitHistory(n, m, k, causal=causal))


def _full_episodes(lengths, num_episodes):
    """Deterministic recordings of each env's episodes (same content every time)."""
    out = []
    for L in lengths:
        env = StepEncodingEnv(max_steps=L, switch_every=4)
        eps = []
        for _ in range(num_episodes):
            eps.append(env.rollout(L, StepActionPolicy()))
        out.append(eps)
    return out


@pytest.mark.parametrize("n,m,k,causal", [(1, 3, 2, False), (2, 3, 1, True)])
def test_batched_env_resets_each_history_on_its_own(n, m, k, causal):
    lengths = [5, 9, 14]
    check_env_specs(_lengths_env(lengths, n, m, k, causal))
    env = _lengths_env(lengths, n, m, k, causal)  # fresh: episode indices start at 0
    rollout = env.rollout(30, StepActionPolicy(), break_when_any_done=False)
    full = _full_episodes(lengths, 7)
    for b in range(len(lengths)):
        # the episode index lives in state[1]: a reset env starts a new episode, the others go on
        assert assert_online_equals_offline(rollout[b], n, m, k, causal, full_rollouts=full[b]) > 0
        episodes = split_episodes(rollout[b])
        assert len(episodes) == -(-30 // lengths[b])


def test_serial_env_of_histories():
    env = SerialEnv(2, [partial(_env, 1, 3, 1, max_steps=4), partial(_env, 1, 3, 1, max_steps=7)])
    rollout = env.rollout(16, StepActionPolicy(), break_when_any_done=False)
    check_env_specs(env)
    full = _full_episodes([4, 7], 4)
    for b in range(2):
        assert assert_online_equals_offline(rollout[b], 1, 3, 1, False, full_rollouts=full[b]) > 0
    env.close()


@pytest.mark.slow
def test_parallel_env_with_one_history():
    # the recommended layout: the history outside the workers, per-env reset masks
    env = _lengths_env([4, 7], 1, 3, 1, batched=ParallelEnv)
    try:
        rollout = env.rollout(16, StepActionPolicy(), break_when_any_done=False)
        check_env_specs(env)
    finally:
        env.close()
    full = _full_episodes([4, 7], 4)
    for b in range(2):
        assert assert_online_equals_offline(rollout[b], 1, 3, 1, False, full_rollouts=full[b]) > 0


@pytest.mark.slow
def test_parallel_env_of_histories():
    # one history per worker; torchrl 0.14.1's shared buffers cannot carry the nested
    # NonTensor instruction of the units through step_mdp, hence use_buffers=False
    env = ParallelEnv(
        2, [partial(_env, 1, 3, 1, max_steps=4), partial(_env, 1, 3, 1, max_steps=7)], use_buffers=False
    )
    try:
        rollout = env.rollout(16, StepActionPolicy(), break_when_any_done=False)
        check_env_specs(env)
    finally:
        env.close()
    full = _full_episodes([4, 7], 4)
    for b in range(2):
        assert assert_online_equals_offline(rollout[b], 1, 3, 1, False, full_rollouts=full[b]) > 0


# ------------------------------------------------------------------------------------
# the acting clock
# ------------------------------------------------------------------------------------


class ChunkPlanner(torch.nn.Module):
    """A dummy actor: a chunk [*B, m, A] whose entry r says (planning step, r, current unit's frame)."""

    def __init__(self, m: int, action_dim: int = 7) -> None:
        super().__init__()
        self.m, self.action_dim = m, action_dim
        self.calls = 0

    def forward(self, step_count, unit_state):
        self.calls += 1
        chunk = torch.zeros(*step_count.shape[:-1], self.m, self.action_dim)
        chunk[..., 0] = step_count.float()  # broadcast over the chunk
        chunk[..., 1] = torch.arange(self.m).float()
        chunk[..., 2] = unit_state[..., -1, -1, 0].unsqueeze(-1)  # current unit, its last frame's step
        return chunk


@pytest.mark.parametrize("n,m,causal", [(1, 5, False), (1, 3, False), (2, 3, True), (3, 3, True)])
def test_chunk_executor_runs_the_unit_clock(n, m, causal):
    lengths = [7, 12]
    makers = [partial(StepEncodingEnv, max_steps=L) for L in lengths]
    env = TransformedEnv(SerialEnv(2, makers), Compose(InitTracker(), UnitHistory(n, m, 1, causal=causal)))
    planner = ChunkPlanner(m)
    actor = TensorDictModule(
        planner, in_keys=["step_count", ("unit", "observation", "state")], out_keys=[("vla_action", "chunk")]
    )
    policy = UnitChunkExecutor(actor, n=n, m=m)
    rollout = env.rollout(30, policy, break_when_any_done=False)
    t = rollout["step_count"][..., 0]
    planned_at = rollout["action"][..., 0].long()
    offset = rollout["action"][..., 1].long()
    unit_start = torch.where(t < n, torch.zeros_like(t), n + ((t - n) // m) * m)
    assert (planned_at == unit_start).all()  # re-planned exactly at unit boundaries, per env
    assert (offset == t - unit_start).all()  # open loop: the chunk's r-th action at step s_j + r
    assert (offset < torch.where(t < n, n, m)).all()  # unit 0 runs n actions, later units m
    # at planning time the history's current unit is the one starting there: its last frame is s_j
    assert (rollout["action"][..., 2].long() == unit_start).all()
    assert rollout["chunk_index"][..., 0].tolist() == [
        [0 if s < n else 1 + (s - n) // m for s in row] for row in t.tolist()
    ]


def test_chunk_executor_needs_init_tracker():
    actor = TensorDictModule(lambda s: s.float().unsqueeze(-2).expand(*s.shape[:-1], 3, 7), ["step_count"], [("vla_action", "chunk")])
    env = StepEncodingEnv()
    with pytest.raises(KeyError, match="InitTracker"):
        env.rollout(3, UnitChunkExecutor(actor, n=1, m=3))
    with pytest.raises(ValueError, match="n=4.*m=3"):
        UnitChunkExecutor(actor, n=4, m=3)


def test_chunk_executor_in_a_collector():
    # the clock survives the collector's batch boundaries and per-env resets
    from torchrl.collectors import Collector

    n, m = 1, 3
    makers = [partial(StepEncodingEnv, max_steps=7), partial(StepEncodingEnv, max_steps=12)]
    env = TransformedEnv(SerialEnv(2, makers), Compose(InitTracker(), UnitHistory(n, m, 1)))
    actor = TensorDictModule(
        ChunkPlanner(m), in_keys=["step_count", ("unit", "observation", "state")], out_keys=[("vla_action", "chunk")]
    )
    collector = Collector(env, UnitChunkExecutor(actor, n=n, m=m), frames_per_batch=20, total_frames=60)
    batches = 0
    for batch in collector:
        t = batch["step_count"][..., 0]
        start = torch.where(t < n, torch.zeros_like(t), n + ((t - n) // m) * m)
        assert (batch["action"][..., 0].long() == start).all()
        batches += 1
    collector.shutdown()
    assert batches == 3


@pytest.mark.parametrize("n,m,r", [(1, 5, 2), (1, 5, 1), (2, 4, 3), (1, 3, 3)])
def test_chunk_executor_replans_every_r_steps_on_a_sliding_grid(n, m, r):
    lengths = [9, 14]
    makers = [partial(StepEncodingEnv, max_steps=L) for L in lengths]
    env = TransformedEnv(
        SerialEnv(2, makers), Compose(InitTracker(), UnitHistory(n, m, 1, causal=n > 1, anchor="current"))
    )
    actor = TensorDictModule(
        ChunkPlanner(m), in_keys=["step_count", ("unit", "observation", "state")], out_keys=[("vla_action", "chunk")]
    )
    rollout = env.rollout(30, UnitChunkExecutor(actor, n=n, m=m, replan_interval=r), break_when_any_done=False)
    t = rollout["step_count"][..., 0]
    first = min(n, r)
    planned = torch.where(t < first, torch.zeros_like(t), first + ((t - first) // r) * r)
    assert (rollout["action"][..., 0].long() == planned).all()
    assert (rollout["action"][..., 1].long() == t - planned).all()
    # on the sliding grid, the unit read when planning at step s is the one starting at s
    assert (rollout["action"][..., 2].long() == planned).all()


def test_temporal_ensemble_averages_every_live_chunk_with_act_weights():
    n, m, k = 1, 4, 0.5
    makers = [partial(StepEncodingEnv, max_steps=6), partial(StepEncodingEnv, max_steps=11)]
    env = TransformedEnv(SerialEnv(2, makers), Compose(InitTracker(), UnitHistory(n, m, 1, anchor="current")))

    class Planner(torch.nn.Module):
        def forward(self, step_count):
            t = step_count.float()  # chunk row r planned at step s predicts s * 10 + r, gripper sign(s - 3)
            rows = torch.arange(m).float()
            chunk = torch.zeros(*step_count.shape[:-1], m, 7)
            chunk[..., 0] = t * 10 + rows
            chunk[..., -1] = torch.where(t > 3, 1.0, -1.0)
            return chunk

    actor = TensorDictModule(Planner(), in_keys=["step_count"], out_keys=[("vla_action", "chunk")])
    policy = UnitChunkExecutor(actor, n=n, m=m, temporal_ensemble=k)
    rollout = env.rollout(20, policy, break_when_any_done=False)
    for b in range(2):
        for t_env, action in zip(rollout[b]["step_count"][:, 0].tolist(), rollout[b]["action"]):
            # live predictions for step t: chunks planned at s = t-m+1..t (s >= 0; s = 0 plans only n)
            planned = [s for s in range(max(0, t_env - m + 1), t_env + 1) if s > 0 or t_env < n]
            weights = torch.exp(-k * torch.arange(len(planned)).float())  # oldest first
            preds = torch.tensor([s * 10 + (t_env - s) for s in planned]).float()
            assert action[0] == pytest.approx(float((weights * preds).sum() / weights.sum()), abs=1e-5)
            gripper = float((weights * torch.tensor([1.0 if s > 3 else -1.0 for s in planned])).sum())
            assert action[-1] == (1.0 if gripper > 0 else -1.0)


def test_chunk_executor_rejects_bad_intervals():
    actor = TensorDictModule(lambda s: s.float().unsqueeze(-2).expand(*s.shape[:-1], 3, 7), ["step_count"], [("vla_action", "chunk")])
    for bad in (0, 4, 1.5):
        with pytest.raises(ValueError, match=f"replan_interval={bad}"):
            UnitChunkExecutor(actor, n=1, m=3, replan_interval=bad)
    with pytest.raises(ValueError, match="replan_interval=2 must be None or 1"):
        UnitChunkExecutor(actor, n=1, m=3, replan_interval=2, temporal_ensemble=0.01)
    with pytest.raises(ValueError, match="temporal_ensemble=-1"):
        UnitChunkExecutor(actor, n=1, m=3, temporal_ensemble=-1)
