"""TrajectoryUnits: Algorithm 1's index sets, alignment to the episode's unit grid, the transform contract."""

from __future__ import annotations

import pytest
import torch
from _step_env import step_window
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.envs import Compose
from torchrl.envs.transforms import ExcludeTransform

from worldagen_rl.transforms.units import (
    TrajectoryUnits,
    action_indices,
    observation_indices,
    window_length,
)

# ----------------------------------------------------------------------------------
# the paper's formulas, written out independently of the module (plain Python)
# ----------------------------------------------------------------------------------


def paper_start(j, n, m):
    return 0 if j == 0 else n + (j - 1) * m


def paper_obs(j, n, m, causal):
    s = paper_start(j, n, m)
    if causal:
        # n frames spaced uniformly over the m steps ending at s, before step 0 -> o_0
        return [max(0, s - ((n - 1 - k) * m) // n) for k in range(n)]
    length = n if j == 0 else m
    return [s + (k * length) // n for k in range(n)]  # UniformSubsample(a, b, n)


def paper_actions(j, n, m):
    s = paper_start(j, n, m)
    length = n if j == 0 else m
    return [s + r for r in range(length)]


def paper_first_unit(t0, n, m, causal):
    """The first unit of the episode whose every frame lies at or after t0."""
    j = 0
    while min(paper_obs(j, n, m, causal)) < t0 or (t0 > 0 and paper_start(j, n, m) < t0):
        j += 1
    return j


def decode_image_steps(images: torch.Tensor) -> torch.Tensor:
    return images[..., 0, 0, 0].long() + 256 * images[..., 1, 0, 0].long()


def check_units(units, starts, n, m, N, causal, switch_every=None, wrist_offset=100):
    B = len(starts)
    for b in range(B):
        j0 = paper_first_unit(int(starts[b]), n, m, causal)
        for i in range(N):
            j = j0 + i
            obs = paper_obs(j, n, m, causal)
            tgt = paper_obs(j + 1, n, m, causal)
            acts = paper_actions(j, n, m)
            u = units["unit"][b, i]
            assert u["observation", "state"][:, 0].long().tolist() == obs
            assert u["observation", "state"][:, 1].long().tolist() == [b] * n
            assert decode_image_steps(u["observation", "image"]).tolist() == obs
            assert (u["observation", "wrist_image"][:, 0, 0, 0].long() == (torch.tensor(obs) + wrist_offset) % 256).all()
            assert u["observation", "vector"][:, 0].long().tolist() == obs
            assert decode_image_steps(u["target", "image"]).tolist() == tgt
            assert u["target", "vector"][:, 0].long().tolist() == tgt
            pad = u["action_is_pad"].tolist()
            assert pad == [r >= len(acts) for r in range(m)]
            assert u["action"][: len(acts), 0].long().tolist() == acts
            assert (u["action"][len(acts):] == 0).all()
            assert bool(u["is_first"]) == (j == 0)
            assert not bool(u["is_pad"]) and not bool(u["target_is_pad"])
            s = paper_start(j, n, m)
            assert int(u["step_count"]) == s
            expected_task = "task 0" if switch_every is None else f"task {s // switch_every}"
            assert u["language_instruction"] == expected_task


chunks = st.integers(1, 5).flatmap(lambda n: st.tuples(st.just(n), st.integers(n, 7)))


@settings(max_examples=60, deadline=None)
@given(nm=chunks, N=st.integers(1, 4), causal=st.booleans(), data=st.data())
def test_index_sets_match_the_paper_at_any_window_start(nm, N, causal, data):
    n, m = nm
    B = data.draw(st.integers(1, 3))
    start = st.one_of(st.just(0), st.integers(0, 3 * m + n))
    starts = torch.tensor(data.draw(st.lists(start, min_size=B, max_size=B)))
    extra = data.draw(st.integers(0, 3))
    L = window_length(n, m, N, causal) + extra
    window = step_window(B, L, starts=starts, switch_every=3, embed_dim=2)
    units = TrajectoryUnits(n, m, N, causal=causal)(window)
    assert units.batch_size == torch.Size([B]) and units["unit"].batch_size == torch.Size([B, N])
    check_units(units, starts, n, m, N, causal, switch_every=3)
    j0 = torch.tensor([paper_first_unit(int(t), n, m, causal) for t in starts])
    first_steps = [[paper_start(int(j) + i, n, m) for i in range(N)] for j in j0]
    assert units["unit", "instruction_embedding"][..., 0].long().tolist() == first_steps


@settings(max_examples=30, deadline=None)
@given(nm=chunks, N=st.integers(1, 3), causal=st.booleans(), data=st.data())
def test_random_start_cuts_the_units_of_the_episode_begun_at_some_step_below_m(nm, N, causal, data):
    n, m = nm
    B = 64
    starts = torch.tensor(data.draw(st.lists(st.integers(0, 2 * m + n), min_size=B, max_size=B)))
    window = step_window(B, window_length(n, m, N, causal), starts=starts)
    torch.manual_seed(data.draw(st.integers(0, 2**16)))
    units = TrajectoryUnits(n, m, N, causal=causal, random_start=True)(window)
    seen = set()
    for b, t0 in enumerate(starts.tolist()):
        obs = units["unit", "observation", "state"][b, :, :, 0].long().tolist()
        acts = units["unit", "action"][b, :, :, 0].long()
        targets = decode_image_steps(units["unit", "target", "image"][b]).tolist()
        first = units["unit", "is_first"][b].tolist()

        def is_the_episode_begun_at(p):
            # the episode begun at step p: its unit j is the paper's unit j shifted by p
            j0 = paper_first_unit(max(t0 - p, 0), n, m, causal)
            for i in range(N):
                real = [s + p for s in paper_actions(j0 + i, n, m)]
                if (obs[i] != [s + p for s in paper_obs(j0 + i, n, m, causal)]
                        or acts[i, : len(real)].tolist() != real
                        or targets[i] != [s + p for s in paper_obs(j0 + i + 1, n, m, causal)]
                        or first[i] != (j0 + i == 0)):
                    return False
            return True

        begun_at = [p for p in range(m) if is_the_episode_begun_at(p)]
        assert begun_at, (b, t0, obs)
        seen.update(begun_at)
    assert len(seen) > 1 or m == 1  # the start is drawn, not fixed


def test_random_start_draws_every_start_below_m_and_needs_step_count():
    n, m, N = 1, 5, 3
    window = step_window(400, window_length(n, m, N), starts=torch.full((400,), 20))
    units = TrajectoryUnits(n, m, N, random_start=True)(window)
    first = units["unit", "step_count"][:, 0, 0]
    assert sorted(((first - n) % m).unique().tolist()) == list(range(m))
    with pytest.raises(ValueError, match="random_start=True needs.*step_count"):
        TrajectoryUnits(n, m, N, random_start=True)(step_window(1, 16, with_step_count=False).exclude("episode"))


@settings(max_examples=40, deadline=None)
@given(nm=chunks, N=st.integers(1, 4), causal=st.booleans())
def test_window_from_step_zero_is_algorithm_1(nm, N, causal):
    # no step_count: the window is the episode's start and T = n + N*m steps suffice
    n, m = nm
    T = n + N * m
    window = step_window(2, T, with_step_count=False).exclude("episode")
    units = TrajectoryUnits(n, m, N, causal=causal)(window)
    for b in range(2):
        for i in range(N):
            u = units["unit"][b, i]
            assert u["observation", "state"][:, 0].long().tolist() == paper_obs(i, n, m, causal)
            assert decode_image_steps(u["target", "image"]).tolist() == paper_obs(i + 1, n, m, causal)
            acts = paper_actions(i, n, m)
            assert u["action"][: len(acts), 0].long().tolist() == acts
    with pytest.raises(ValueError, match=f"L={T - 1}.*T = n \\+ N\\*m = {T}"):
        TrajectoryUnits(n, m, N, causal=causal)(window[:, : T - 1])


@settings(max_examples=30, deadline=None)
@given(nm=chunks, N=st.integers(1, 3), causal=st.booleans())
def test_window_length_is_tight(nm, N, causal):
    # window_length suffices for every start (the property test above) and one step less does not
    n, m = nm
    L = window_length(n, m, N, causal)
    starts = torch.arange(0, 2 * m + n + 1)
    transform = TrajectoryUnits(n, m, N, causal=causal)
    transform(step_window(len(starts), L, starts=starts))
    failures = 0
    for t0 in starts:
        try:
            transform(step_window(1, L - 1, starts=t0.view(1)))
        except ValueError as err:
            assert f"L={L - 1}" in str(err) and f"N={N}" in str(err)
            failures += 1
    assert failures > 0


def test_paper_example_n1_m5():
    # CALVIN's setting: n=1, m=5, 3 units, T=16
    window = step_window(1, 16, with_step_count=False)
    units = TrajectoryUnits(1, 5, 3)(window)["unit"]
    assert units["observation", "state"][0, :, 0, 0].tolist() == [0, 1, 6]
    assert decode_image_steps(units["target", "image"][0, :, 0]).tolist() == [1, 6, 11]
    assert units["action"][0, :, :, 0].tolist() == [[0, 0, 0, 0, 0], [1, 2, 3, 4, 5], [6, 7, 8, 9, 10]]
    assert units["action_is_pad"][0, 0].tolist() == [False, True, True, True, True]
    assert units["is_first"][0].tolist() == [True, False, False]


def test_uniform_subsample_is_distinct_and_ascending():
    for n in range(1, 7):
        for m in range(n, 9):
            idx = observation_indices(torch.arange(1, 4), n, m)
            assert (idx.diff(dim=-1) > 0).all()
            steps, pad = action_indices(torch.arange(1, 4), n, m)
            assert (idx >= steps[:, :1]).all() and (idx <= steps[:, -1:]).all()
            assert not pad.any()


@pytest.mark.parametrize("n,m", [(2, 3), (3, 5), (4, 4), (2, 7)])
def test_causal_observations_never_follow_the_chunk_start(n, m):
    # data-level check of the causal option: O_i holds no frame observed while A_i runs
    N = 4
    for t0 in range(0, 2 * m + n):
        window = step_window(1, window_length(n, m, N, causal=True), starts=torch.tensor([t0]))
        units = TrajectoryUnits(n, m, N, causal=True)(window)
        chunk_start = units["unit", "action"][0, :, 0, 0].long()  # first executed action's step
        frames = units["unit", "observation", "state"][0, :, :, 0].long()
        assert (frames <= chunk_start.unsqueeze(-1)).all()
        assert (frames > chunk_start.unsqueeze(-1) - m).all()
        # the world target of unit i is the next unit's causal chunk: none after A_i's end + 1
        target = decode_image_steps(units["unit", "target", "image"][0])
        assert (target <= (chunk_start + units["unit", "action_is_pad"][0].logical_not().sum(-1)).unsqueeze(-1)).all()
    # Algorithm 1 exactly (the default) does put such frames into O_i when n > 1
    window = step_window(1, window_length(n, m, N), starts=torch.tensor([0]))
    units = TrajectoryUnits(n, m, N)(window)
    frames = units["unit", "observation", "state"][0, :, :, 0].long()
    assert (frames > units["unit", "action"][0, :, :1, 0].long()).any()


def test_bad_sizes_name_the_numbers():
    with pytest.raises(ValueError, match="n=6.*m=5"):
        TrajectoryUnits(6, 5, 3)
    with pytest.raises(ValueError, match="N=0"):
        TrajectoryUnits(1, 5, 0)
    with pytest.raises(ValueError, match="slice_len=10.*16"):
        TrajectoryUnits(1, 5, 3, slice_len=10)
    with pytest.raises(ValueError, match="unknown cameras"):
        TrajectoryUnits(1, 5, 3, cameras=["top"])
    with pytest.raises(ValueError, match="L=19.*episode step 2.*needs 20.*sampler_slice_len"):
        TrajectoryUnits(1, 5, 3)(step_window(2, 19, starts=torch.tensor([0, 2])))


def test_window_spanning_two_episodes_pads_what_it_touches():
    window = step_window(1, 20, starts=torch.tensor([3]))
    # the episode ends after step 14: later steps belong to the next episode
    window["episode"][0, 12:] = 1
    window["step_count"][0, 12:, 0] = torch.arange(8)
    units = TrajectoryUnits(1, 5, 3)(window)["unit"]
    # units start at steps 6, 11, 16: unit 2 lies in the next episode
    assert units["is_pad"][0].tolist() == [False, False, True]
    assert units["target_is_pad"][0].tolist() == [False, True, True]
    assert units["action_is_pad"][0, 1].tolist() == [False, False, False, False, True]
    assert (units["action"][0, 1, 4] == 0).all() and (units["action"][0, 2] == 0).all()


def test_plain_tensordict_batch_shapes():
    t = TrajectoryUnits(1, 3, 2)
    window = step_window(4, t.min_length, with_step_count=False)
    single = t(window[0])
    assert single.batch_size == torch.Size([]) and single["unit"].batch_size == torch.Size([2])
    stacked = torch.stack([window, window], 0)  # [2, 4, L]
    out = t(stacked)
    assert out.batch_size == torch.Size([2, 4]) and out["unit"].batch_size == torch.Size([2, 4, 2])
    assert (out[1]["unit", "observation", "state"] == t(window)["unit", "observation", "state"]).all()
    flat = TrajectoryUnits(1, 3, 2, slice_len=t.min_length)(window.reshape(-1))
    assert flat["unit"].batch_size == torch.Size([4, 2])


def test_only_named_cameras_are_cut():
    window = step_window(1, 7, with_step_count=False)
    units = TrajectoryUnits(1, 3, 2, cameras=["image"])(window)
    assert ("unit", "observation", "image") in units.keys(True)
    assert ("unit", "observation", "wrist_image") not in units.keys(True)
    assert ("unit", "target", "wrist_image") not in units.keys(True)


def _episodes(num, length, switch_every=None):
    eps = [step_window(1, length, switch_every=switch_every)[0] for _ in range(num)]
    for e, ep in enumerate(eps):
        ep["episode"] = torch.full((length,), e)
        ep["observation", "state"][:, 1] = e
    return torch.cat(eps, 0)


@pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
def test_replay_buffer_with_slice_sampler(storage, tmp_path):
    n, m, N = 1, 5, 3
    units = TrajectoryUnits(n, m, N)
    W = units.sampler_slice_len
    B = 8
    kwargs = {"scratch_dir": tmp_path} if storage is LazyMemmapStorage else {}
    rb = ReplayBuffer(
        storage=storage(1000, **kwargs),
        sampler=SliceSampler(slice_len=W, traj_key="episode", strict_length=True),
        batch_size=B * W,
        transform=TrajectoryUnits(n, m, N, slice_len=W),
    )
    rb.extend(_episodes(6, 30, switch_every=4))
    torch.manual_seed(0)
    seen_first = set()
    for _ in range(5):
        out = rb.sample()
        assert out["unit"].batch_size == torch.Size([B, N])
        steps = out["unit", "step_count"][..., 0]
        # every row: consecutive units of its own episode
        assert ((steps[:, 1:] - steps[:, :-1]) == torch.where(steps[:, :-1] == 0, n, m)).all()
        state = out["unit", "observation", "state"]
        assert (state[..., 0, 0].long() == steps).all()
        assert (state[..., 0, 1].long() == out["episode"].unsqueeze(-1)).all()
        if storage is LazyTensorStorage:
            # torchrl 0.14.1's LazyMemmapStorage keeps one string for a whole
            # NonTensorStack, so per-step instructions are checked in memory only
            expected = [[f"task {int(s) // 4}" for s in row] for row in steps]
            assert out["unit", "language_instruction"] == expected
        seen_first |= set(steps[:, 0].tolist())
    assert len(seen_first) > 2


def test_store_window_buffer(tmp_path):
    # the trajectory store's sampler: [B, L] windows through a TensorDictReplayBuffer,
    # which writes its "index" info into the transformed sample
    from worldagen_rl.data.store import TrajectoryStore

    store = TrajectoryStore.create(tmp_path / "s", env="toy/Step", cameras=["image", "wrist_image"], image_size=2)
    for e in range(4):
        ep = step_window(1, 25, switch_every=3)[0].exclude("episode", "step_count")
        ep["observation", "state"][:, 1] = e
        store.add_episode(ep, seed=e)
    units = TrajectoryUnits(1, 5, 3)
    rb = store.window_buffer(units.sampler_slice_len, 16, transform=units)
    out = rb.sample()
    assert out["unit"].batch_size == torch.Size([16, 3]) and out["index"].shape[:2] == (16, 20)
    steps = out["unit", "step_count"][..., 0]
    assert (out["unit", "observation", "state"][..., 0, 0].long() == steps).all()
    assert (out["unit", "observation", "state"][..., 0, 1].long() == out["episode"].unsqueeze(-1)).all()
    expected = [[f"task {int(s) // 3}" for s in row] for row in steps]
    assert out["unit", "language_instruction"] == expected
    store.close()


def test_compose_and_forward_only():
    t = Compose(TrajectoryUnits(1, 3, 2), ExcludeTransform(("unit", "step_count")))
    out = t(step_window(2, 10, starts=torch.tensor([0, 5])))
    assert out["unit"].batch_size == torch.Size([2, 2])
    assert ("unit", "step_count") not in out.keys(True)
    # the inverse (used by ReplayBuffer.extend) leaves stored steps untouched
    window = step_window(2, 10)
    assert TrajectoryUnits(1, 3, 2).inv(window.clone()).batch_size == window.batch_size
    with pytest.raises(RuntimeError, match="UnitHistory"):
        TrajectoryUnits(1, 3, 2)._call(window)


def test_plain_window_dict_without_optional_keys():
    # no vector, no wrist camera, no instruction: those keys are simply absent
    window = TensorDict(
        {("observation", "image"): torch.zeros(1, 7, 3, 2, 2, dtype=torch.uint8),
         ("observation", "state"): torch.zeros(1, 7, 3),
         "action": torch.zeros(1, 7, 2)},
        batch_size=[1, 7],
    )
    units = TrajectoryUnits(1, 3, 2)(window)
    keys = set(units["unit"].keys(True, True))
    assert ("observation", "vector") not in keys and "language_instruction" not in keys
    assert ("target", "image") in keys


def test_inside_a_module_chain():
    # TorchRL's "transform in a model" contract: transforms are modules taking a TensorDict
    from worldagen_rl.transforms import StateNormalization, action_scaling

    stats = {"action": {"min": -torch.ones(2), "max": torch.ones(2) * 3}, "observation/state": {"mean": torch.zeros(3), "std": torch.ones(3)}}
    chain = torch.nn.Sequential(
        action_scaling(stats, in_keys_inv=[]), StateNormalization.from_stats(stats), TrajectoryUnits(1, 3, 2)
    )
    window = step_window(2, 7, with_step_count=False)
    out = chain(window.clone())
    plain = TrajectoryUnits(1, 3, 2)(window)
    assert torch.equal(out["unit", "observation", "state"], plain["unit", "observation", "state"])
    # arm action 0 -> (a - 1) / 2; the gripper (last dim) passes through
    expected = (plain["unit", "action"][..., 0] - 1) / 2
    assert torch.allclose(out["unit", "action"][..., 0][~plain["unit", "action_is_pad"]], expected[~plain["unit", "action_is_pad"]])
    assert torch.equal(out["unit", "action"][..., 1], plain["unit", "action"][..., 1])
