import pytest
import torch
from tensordict import NonTensorData, TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded

from worldagen_rl.keys import INSTRUCTION_KEY, NO_LANGUAGE, UNIT
from worldagen_rl.transforms import TrajectoryUnits
from worldagen_rl.transforms.units import unit_start
from worldagen_rl.ttt.explore import ExplorationWindows, evenly_spaced, exploration_policy, trajectory_steps
from worldagen_rl.ttt.hook import check_no_language


def _steps(E=2, T=40, done_at=()):
    """Collected-looking steps whose state[0] is the global step index and state[1] the row."""
    t = torch.arange(T, dtype=torch.float32)
    state = torch.zeros(E, T, 7)
    state[..., 0] = t
    state[..., 1] = torch.arange(E, dtype=torch.float32).view(E, 1)
    done = torch.zeros(E, T, 1, dtype=torch.bool)
    for e, step in done_at:
        done[e, step] = True
    return TensorDict(
        {
            ("observation", "image"): torch.zeros(E, T, 3, 8, 8, dtype=torch.uint8),
            ("observation", "state"): state,
            "action": torch.zeros(E, T, 7),
            INSTRUCTION_KEY: NonTensorData("lift the red cube", batch_size=[E, T]),
            ("next", "done"): done,
        },
        batch_size=[E, T],
    )


def test_trajectory_steps_restart_after_done():
    ids, steps = trajectory_steps(_steps(E=1, T=6, done_at=[(0, 2)]))
    assert ids.tolist() == [[0, 0, 0, 1, 1, 1]]
    assert steps.tolist() == [[0, 1, 2, 0, 1, 2]]


def test_windows_follow_each_trajectory_and_carry_no_language():
    units = TrajectoryUnits(n=1, m=5, num_units=3)
    cut = ExplorationWindows(units, windows=3)
    batch = _steps(E=2, T=40, done_at=[(0, 15)])  # row 0: trajectories of 16 and 24 steps
    out = cut(batch)
    assert out.batch_size == torch.Size([6]) and out[UNIT].batch_size == torch.Size([6, 3])
    check_no_language(out)
    assert batch[INSTRUCTION_KEY] == "lift the red cube"  # the collected data is left as it was
    L = cut.window_length
    for w, (row, start) in enumerate(cut.starts):
        if row == 0:
            assert start >= 16  # the 16-step trajectory is shorter than a window
        assert start + L <= 40
        seg_start = 16 if (row == 0 and start >= 16) else 0
        # unit j's observation is the episode step of the unit grid of its own trajectory
        first = -(-(start - seg_start - 1) // 5) + 1 if start > seg_start else 0
        expect = seg_start + unit_start(torch.arange(first, first + 3), 1, 5).float()
        got = out[UNIT, "observation", "state"][w, :, 0, 0]
        assert torch.equal(got, expect), (row, start)
        assert bool((out[UNIT, "observation", "state"][w, :, 0, 1] == row).all())
    assert not out[UNIT, "target_is_pad"].any()


def test_too_short_explorations_name_the_lengths():
    cut = ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), windows=2)
    with pytest.raises(ValueError, match=r"exploration 0: no trajectory of 20 steps.*\[12\].*ttt.frames"):
        cut(_steps(E=1, T=12))
    with pytest.raises(ValueError, match="ttt.windows"):
        ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), windows=0)


def test_evenly_spaced_starts():
    assert evenly_spaced(6, 0, 40) == [0, 8, 16, 24, 32, 40]
    assert evenly_spaced(3, 0, 0) == [0]


def test_step_transforms_run_after_the_relabel():
    seen = []

    def encode(td):
        seen.append(td[INSTRUCTION_KEY])
        return td

    ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), windows=1, step_transforms=[encode])(_steps(E=1))
    assert seen == [NO_LANGUAGE]


def test_exploration_policies():
    spec = Bounded(-torch.ones(7), torch.ones(7))
    random = exploration_policy("random", spec)
    a = random(TensorDict())["action"]
    assert a.shape == (7,) and bool(a.abs().max() <= 1)

    actor = TensorDictModule(lambda x: torch.full((7,), 0.9), in_keys=["x"], out_keys=["action"])
    noisy = exploration_policy("noisy_policy", spec, actor, noise=0.5)
    torch.manual_seed(0)
    acts = torch.stack([noisy(TensorDict(x=torch.zeros(1)))["action"] for _ in range(50)])
    assert bool(acts.abs().max() <= 1) and float(acts.std()) > 0.05  # noisy, projected into the spec
    assert exploration_policy("policy", spec, actor) is actor
    with pytest.raises(ValueError, match="needs the pretrained actor"):
        exploration_policy("policy", spec)
    with pytest.raises(ValueError, match="ttt.explore"):
        exploration_policy("curious", spec)
