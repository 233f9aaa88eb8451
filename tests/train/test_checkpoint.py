"""Checkpoints: exact round trip, atomic pointer, clear errors, no pickle."""

import pytest
import torch

from worldagen_rl.acting.run_folder import latest_checkpoint, resolve_checkpoint
from worldagen_rl.train.checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint


def _trained(seed=0):
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    for _ in range(3):
        model(torch.randn(5, 4)).pow(2).mean().backward()
        opt.step()
        opt.zero_grad()
        sched.step()
    return model, opt, sched


def _step(model, opt, sched):
    loss = model(torch.randn(5, 4)).pow(2).mean()
    loss.backward()
    opt.step()
    opt.zero_grad()
    sched.step()
    return loss.item()


def test_round_trip_continues_identically(tmp_path):
    model, opt, sched = _trained()
    save_checkpoint(tmp_path, step=3, model=model, optimizer=opt, scheduler=sched, recipe={"a": 1})
    expected = [_step(model, opt, sched) for _ in range(3)]

    model2, opt2, sched2 = _trained(seed=1)  # different weights and moments
    state = load_checkpoint(latest_checkpoint(tmp_path), model=model2, optimizer=opt2, scheduler=sched2,
                            restore_rng=True)
    assert state["step"] == 3
    # the RNG of the data is restored too, so the same batches come next
    got = [_step(model2, opt2, sched2) for _ in range(3)]
    assert got == expected


def test_pointer_moves_only_after_complete(tmp_path):
    model, opt, _ = _trained()
    save_checkpoint(tmp_path, step=1, model=model, optimizer=opt)
    save_checkpoint(tmp_path, step=2, model=model, optimizer=opt)
    assert latest_checkpoint(tmp_path).name == "step-000002"
    assert latest_checkpoint(tmp_path / "nothing") is None
    # a leftover temporary folder from a killed write is ignored and replaced
    (tmp_path / "checkpoints" / ".step-000003.tmp").mkdir()
    assert latest_checkpoint(tmp_path).name == "step-000002"
    save_checkpoint(tmp_path, step=3, model=model, optimizer=opt)
    assert latest_checkpoint(tmp_path).name == "step-000003"


@pytest.mark.parametrize("victim", ["model.safetensors", "training_state/tensors.safetensors",
                                    "training_state/state.json"])
def test_truncated_file_names_it(tmp_path, victim):
    model, opt, _ = _trained()
    ckpt = save_checkpoint(tmp_path, step=1, model=model, optimizer=opt)
    path = ckpt / victim
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=victim.split("/")[-1]):
        load_checkpoint(ckpt, model=model, optimizer=opt)
    assert path.read_bytes() == data[: len(data) // 2], "nothing is overwritten"


def test_wrong_model_names_the_file(tmp_path):
    model, opt, _ = _trained()
    ckpt = save_checkpoint(tmp_path, step=1, model=model)
    with pytest.raises(CheckpointError, match="model.safetensors.*does not match"):
        load_checkpoint(ckpt, model=torch.nn.Linear(3, 3))


def test_no_pickle_anywhere(tmp_path, monkeypatch):
    import pickle

    model, opt, sched = _trained()
    ckpt = save_checkpoint(tmp_path, step=1, model=model, optimizer=opt, scheduler=sched)

    def forbidden(*args, **kwargs):
        raise AssertionError("pickle was used")

    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(torch, "load", forbidden)
    load_checkpoint(ckpt, model=model, optimizer=opt, scheduler=sched, restore_rng=True)
    assert set(rng_state()) == {"python", "numpy", "torch"}


def test_resolve_checkpoint_accepts_folder_pointer_and_run(tmp_path):
    model, opt, sched = _trained()
    save_checkpoint(tmp_path, step=1, model=model)
    save_checkpoint(tmp_path, step=2, model=model)
    newest = tmp_path / "checkpoints" / "step-000002"
    older = tmp_path / "checkpoints" / "step-000001"
    assert resolve_checkpoint(tmp_path) == newest
    assert resolve_checkpoint(tmp_path / "checkpoints" / "last") == newest
    assert resolve_checkpoint(older) == older
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        resolve_checkpoint(tmp_path / "nowhere")
    (tmp_path / "checkpoints" / "last").write_text("step-000009")
    with pytest.raises(CheckpointError, match="step-000009"):
        resolve_checkpoint(tmp_path)
