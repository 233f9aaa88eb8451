"""ContextActions: the executed actions reach the units' A slots (or the labels do), in a buffer, Compose, env."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepActionPolicy, StepEncodingEnv, step_window
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.transforms import ContextActions, TrajectoryUnits, action_scaling

N, M, UNITS = 1, 5, 3


def executed_window(batch=2, length=16, starts=None):
    """Windows whose executed action is the label plus 100 (so the two are told apart after any cut)."""
    window = step_window(batch, length, starts=starts)
    window["executed_action"] = window["action"] + 100.0
    return window


def test_units_cut_the_executed_actions_like_the_labels():
    window = executed_window(length=20, starts=torch.tensor([0, 7]))
    units = TrajectoryUnits(N, M, UNITS)(ContextActions()(window.clone()))
    action, executed = units["unit", "action"], units["unit", "executed_action"]
    pad = units["unit", "action_is_pad"]
    assert executed.shape == action.shape
    assert torch.equal(executed[~pad], action[~pad] + 100.0)
    assert (executed[pad] == 0).all() and (action[pad] == 0).all()


def test_a_window_across_two_episodes_pads_the_executed_actions_too():
    window = executed_window(batch=1, length=16)
    window["step_count"][0, 8:] = torch.arange(8).unsqueeze(-1)  # a new episode from position 8
    units = TrajectoryUnits(N, M, UNITS)(window)
    pad = units["unit", "action_is_pad"]
    assert pad[0, 2].tolist() == [False, False, True, True, True]  # unit 2 (steps 6-10) runs into the next episode
    assert (units["unit", "executed_action"][pad] == 0).all()


def test_executed_fills_in_the_labels_where_there_are_none_and_labels_drops_them():
    plain = step_window(2, 16)
    filled = ContextActions()(plain.clone())
    assert torch.equal(filled["executed_action"], plain["action"])
    kept = ContextActions("executed")(executed_window())
    assert torch.equal(kept["executed_action"], kept["action"] + 100.0)
    dropped = ContextActions("labels")(executed_window())
    assert "executed_action" not in dropped.keys()
    units = TrajectoryUnits(N, M, UNITS)(dropped)
    assert ("unit", "executed_action") not in units.keys(True)


def test_in_a_replay_buffer_and_a_compose_with_the_scaling():
    stats = {"action": {"min": torch.full((2,), -20.0), "max": torch.full((2,), 220.0)}}
    scale = action_scaling(stats, gripper=False, in_keys=["action", "executed_action"], in_keys_inv=[])
    rb = ReplayBuffer(
        storage=LazyTensorStorage(10),
        transform=Compose(ContextActions(), scale, TrajectoryUnits(N, M, UNITS)),
        batch_size=2,
    )
    stored = executed_window()
    rb.extend(stored)
    assert torch.equal(rb.storage[:]["executed_action"], stored["executed_action"])  # the inverse stores as given
    units = rb.sample()
    pad = units["unit", "action_is_pad"]
    action, executed = units["unit", "action"][~pad], units["unit", "executed_action"][~pad]
    # both in the scaled space: (a - 100) / 120, so the +100 becomes +100 / 120
    assert torch.allclose(executed - action, torch.full_like(action, 100.0 / 120.0), atol=1e-5)


def test_on_an_env_and_a_serial_env_it_passes_everything_through():
    env = TransformedEnv(StepEncodingEnv(max_steps=6), ContextActions())
    check_env_specs(env)
    rollout = env.rollout(6, StepActionPolicy())
    assert "executed_action" not in rollout.keys() and rollout["action"].shape == (6, 7)
    serial = TransformedEnv(SerialEnv(2, partial(StepEncodingEnv, max_steps=4)), ContextActions("labels"))
    check_env_specs(serial)
    assert serial.rollout(5, StepActionPolicy(), break_when_any_done=False).shape == (2, 5)


def test_errors_are_clear():
    with pytest.raises(ValueError, match=r"source must be one of \['executed', 'labels'\], got 'noisy'"):
        ContextActions("noisy")
    with pytest.raises(KeyError, match="lack 'action'"):
        ContextActions()(step_window(1, 8).exclude("action"))
