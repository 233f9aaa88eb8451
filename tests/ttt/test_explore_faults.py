"""TTT exploration under faults: unstable physics in one exploration env, a dead ParallelEnv worker."""

import multiprocessing
import time

import pytest
import torch

import _toy_ttt
from worldagen_rl.ttt.hook import TTTHook
from worldagen_rl.ttt.loop import run_scenes


def _finite(td) -> list:
    return [k for k, v in td.items(True, True)
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()]


@pytest.mark.parametrize("fault", ["nan_state", "mujoco_warning"])
def test_an_unstable_exploration_is_left_out_and_the_others_adapt(fault, tmp_path, monkeypatch, capsys):
    parts = _toy_ttt.make_parts(fault=fault)
    batches, model_inputs = [], []
    original = TTTHook.optim_batch

    def spy(self, batch):
        batches.append(batch)
        return original(self, batch)

    monkeypatch.setattr(TTTHook, "optim_batch", spy)
    parts.model.register_forward_pre_hook(lambda module, args: model_inputs.extend(_finite(args[0])))
    (result,) = run_scenes(parts, _toy_ttt.settings(scenes=[{"mass": 2.0}]), tmp_path, progress=True)

    adaptation = result["adaptation"]
    assert adaptation["unstable"] >= 1  # every 3-step episode of the faulty env, 24 frames long
    assert adaptation["windows"] == 2, "only the sound exploration gives windows (2 per exploration)"
    assert adaptation["steps"] == 1 and result["after"]["world_model_loss"] != result["before"]["world_model_loss"]
    assert len(batches) == 1 and _finite(batches[0]) == []
    assert model_inputs == [], "a non-finite value reached the model"
    assert "exploration episode(s) ended by unstable physics, left out of the adaptation" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_dead_exploration_worker_is_one_clear_error(tmp_path):
    parts = _toy_ttt.make_parts(fault="crash", parallel=True)
    weights = {k: v.clone() for k, v in parts.model.state_dict().items()}
    t0 = time.monotonic()
    with pytest.raises(RuntimeError) as info:
        run_scenes(parts, _toy_ttt.settings(scenes=[{"mass": 2.0}]), tmp_path, progress=False)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("ttt Reach-0-mass2-seed0: an exploration env worker process died")
    assert message.endswith(f"the 0 finished scenes are kept in {tmp_path / 'scenes'}, run the same command "
                            "again to resume")
    assert time.monotonic() - t0 < 120
    # the scene's adapter is gone: the model is the pretrained one again
    assert list(parts.model.state_dict()) == list(weights)
    assert all(torch.equal(v, weights[k]) for k, v in parts.model.state_dict().items())
    deadline = time.monotonic() + 20
    while multiprocessing.active_children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert multiprocessing.active_children() == [], "the live worker was left running"
