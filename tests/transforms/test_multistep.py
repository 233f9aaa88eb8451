"""UnitChunkExecutor's render flag: the steps it lets the env skip are exactly those whose frames nobody reads."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepEncodingEnv
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, TransformedEnv

from worldagen_rl.envs.render import render_on_request, render_requested
from worldagen_rl.keys import IMAGE_KEY, RENDER_KEY, WRIST_IMAGE_KEY
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.multistep import UnitChunkExecutor
from worldagen_rl.transforms.units import observation_indices

CAMERAS = (IMAGE_KEY, WRIST_IMAGE_KEY)


class LazyCameraEnv(StepEncodingEnv):
    """The step-encoding env whose cameras honour the render flag, as the simulators' do: a step with
    ``"render"`` False gives the last rendered frames again. ``rendered`` lists the steps it rendered."""

    def _reset(self, tensordict=None, **kwargs):
        out = super()._reset(tensordict, **kwargs)
        self._frames = {key: out.get(key).clone() for key in CAMERAS}
        self.rendered = [0]
        return out

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if render_requested(tensordict):
            self._frames = {key: out.get(key).clone() for key in CAMERAS}
            self.rendered.append(self._t)
        else:
            for key, frame in self._frames.items():
                out.set(key, frame.clone())
        return out


class ReadingPlanner(torch.nn.Module):
    """An actor that reads every frame of the history's view (and keeps them) and plans from the step."""

    def __init__(self, m: int) -> None:
        super().__init__()
        self.m = m
        self.seen: list[torch.Tensor] = []

    def forward(self, step_count, image, wrist):
        self.seen.append(torch.cat([image.flatten(-3), wrist.flatten(-3)], -1).clone())
        chunk = torch.zeros(*step_count.shape[:-1], self.m, 7)
        chunk[..., 0] = step_count.float()
        chunk[..., 1] = torch.arange(self.m).float()
        return chunk


def _play(n, m, history, causal, anchor, replan, ensemble, *, read_only, lengths=(11, 17), steps=30):
    envs = [LazyCameraEnv(max_steps=L) for L in lengths]
    unit_history = UnitHistory(n, m, history, causal=causal, anchor=anchor)
    env = TransformedEnv(SerialEnv(len(envs), [lambda e=e: e for e in envs]), Compose(InitTracker(), unit_history))
    planner = ReadingPlanner(m)
    actor = TensorDictModule(planner, in_keys=["step_count", ("unit", *IMAGE_KEY), ("unit", *WRIST_IMAGE_KEY)],
                             out_keys=[("vla_action", "chunk")])
    executor = UnitChunkExecutor(actor, n=n, m=m, replan_interval=replan, temporal_ensemble=ensemble,
                                 reads=unit_history if read_only else None)
    rollout = env.rollout(steps, executor, break_when_any_done=False)
    env.close(raise_if_closed=False)
    return rollout, planner.seen, [e.rendered for e in envs]


CLOCKS = [  # n, m, history, causal, anchor, replan_interval, temporal_ensemble; whether some steps skip
    ((1, 3, 2, False, "episode", None, None), True),
    ((1, 5, 1, False, "episode", None, None), True),
    ((2, 4, 1, True, "episode", None, None), True),
    ((1, 5, 1, False, "current", 2, None), False),  # plans at odd steps read t and t - 5: every frame
    ((1, 6, 1, False, "current", 3, None), True),  # plans at 1 + 3i read t and t - 6
    ((2, 4, 2, True, "current", 3, None), False),  # plans at 2, 5, 8 read t, t - 2, ..., t - 10: every frame
    ((1, 4, 1, False, "current", 1, None), False),
    ((1, 4, 1, False, "current", None, 0.5), False),
]


@pytest.mark.parametrize("clock,skips", CLOCKS)
def test_the_actor_reads_the_same_frames_when_only_the_flagged_steps_render(clock, skips):
    n, m, history, causal, anchor, replan, ensemble = clock
    full, seen_full, rendered_full = _play(*clock, read_only=False)
    lazy, seen_lazy, rendered_lazy = _play(*clock, read_only=True)
    # the same actions, hence the same plans, and every frame the actor read is the real one
    assert torch.equal(full["action"], lazy["action"])
    assert len(seen_full) == len(seen_lazy) and all(torch.equal(a, b) for a, b in zip(seen_full, seen_lazy))
    # and the frames of the episodes' own unit grid, what a teacher-forced error cuts from a kept rollout
    t = full["step_count"][..., 0]
    grid = set(observation_indices(torch.arange(40), n, m, causal).flatten().tolist())
    on_grid = torch.tensor([[s in grid for s in row] for row in t.tolist()])
    for key in CAMERAS:
        assert torch.equal(full[key][on_grid], lazy[key][on_grid])
    assert all(r == list(range(len(r))) for r in rendered_full)  # without the flag, every step
    for r in rendered_lazy:
        if skips:  # a strict subset: the skipping is real
            assert len(set(r)) < max(r) + 1
        else:
            assert r == list(range(len(r)))


def test_the_default_clock_renders_the_unit_starts_alone():
    # n = 1, m = 3: the plans are at steps 0, 1, 4, 7, ... and read those frames only
    _, _, rendered = _play(1, 3, 2, False, "episode", None, None, read_only=True, lengths=(30,), steps=20)
    assert sorted(set(rendered[0])) == [0, 1, 4, 7, 10, 13, 16, 19]


def test_the_flag_says_whether_the_next_observation_is_read_and_is_absent_without_a_history():
    rollout, _, _ = _play(1, 3, 1, False, "episode", None, None, read_only=True, lengths=(30,), steps=8)
    assert rollout[RENDER_KEY][0, :, 0].tolist() == [True, False, False, True, False, False, True, False]
    plain, _, _ = _play(1, 3, 1, False, "episode", None, None, read_only=False, lengths=(30,), steps=3)
    assert RENDER_KEY not in plain.keys()
    actor = TensorDictModule(ReadingPlanner(3), in_keys=["step_count", ("unit", *IMAGE_KEY), ("unit", *WRIST_IMAGE_KEY)],
                             out_keys=[("vla_action", "chunk")])
    with pytest.raises(ValueError, match="other units"):
        UnitChunkExecutor(actor, n=1, m=3, reads=UnitHistory(1, 5, 1))
    with pytest.raises(TypeError, match="UnitHistory"):
        UnitChunkExecutor(actor, n=1, m=3).set_reads(InitTracker())


def _lazy_worker(max_steps: int) -> LazyCameraEnv:
    return LazyCameraEnv(max_steps=max_steps)


def test_the_flag_reaches_the_workers_of_a_parallel_env_through_render_on_request():
    n, m = 1, 3
    workers = [partial(render_on_request, partial(_lazy_worker, L)) for L in (30, 30)]
    unit_history = UnitHistory(n, m, 1)
    env = TransformedEnv(ParallelEnv(2, workers), Compose(InitTracker(), unit_history))
    actor = TensorDictModule(ReadingPlanner(m), in_keys=["step_count", ("unit", *IMAGE_KEY), ("unit", *WRIST_IMAGE_KEY)],
                             out_keys=[("vla_action", "chunk")])
    try:
        rollout = env.rollout(9, UnitChunkExecutor(actor, n=n, m=m, reads=unit_history), break_when_any_done=False)
    finally:
        env.close()
    # the image of step t shows the step it was rendered at (channel 0): the last unit start at or before t
    t = rollout["step_count"][..., 0]
    shown = rollout[IMAGE_KEY][:, :, 0, 0, 0].long()
    expected = torch.where(t < 1, torch.zeros_like(t), 1 + ((t - 1) // m) * m)
    assert torch.equal(shown, expected)
