import math

import pytest
import torch
from tensordict import NonTensorData

from worldagen_rl.keys import INSTRUCTION_KEY, NO_LANGUAGE, UNIT
from worldagen_rl.models.config import tiny
from worldagen_rl.models.worldagen import WorldAgen
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.ttt.adapt import WeightSnapshot, observation_loss
from worldagen_rl.ttt.adapters import AdapterManager
from worldagen_rl.ttt.hook import TTTHook, check_no_language, ttt_optimizer


class _Loss(WorldAgenLoss):
    """WorldAgenLoss; with ``nan_arm`` its loss_arm is NaN (so any step that used it would poison the weights)."""

    def __init__(self, model, nan_arm=False):
        super().__init__(model)
        self.nan_arm = nan_arm

    def forward(self, td):
        out = super().forward(td)
        if self.nan_arm:
            out["loss_arm"] = out["loss_arm"] * float("nan")
        return out


def _model(seed=0):
    torch.manual_seed(seed)
    return WorldAgen(tiny(image_size=32, depth=2, width=64, heads=2, kv_heads=2, mlp_width=128, encoder_width=64)).eval()


def _windows(model, batch=4, instruction=NO_LANGUAGE):
    td = model.dummy_input(batch=batch, seed=1)
    td[UNIT, INSTRUCTION_KEY] = NonTensorData(instruction, batch_size=td[UNIT].batch_size)
    return td


def _base_state(model):
    return {k.replace(".base_layer", ""): v.clone() for k, v in model.state_dict().items() if "lora_" not in k}


@pytest.fixture
def lora_model():
    model = _model()
    adapters = AdapterManager(model, rank=8)
    adapters.add("scene", seed=0)
    return model, adapters


def test_one_step_changes_lora_and_nothing_else(lora_model):
    model, adapters = lora_model
    before_base = _base_state(model)
    before_lora = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    hook = TTTHook(model, adapters=adapters)
    history = hook.run_steps(_Loss(model), _windows(model), steps=1)
    assert len(history) == 1 and math.isfinite(history[0]["loss"])
    after_lora = adapters.state_dict("scene")
    changed = [k for k in before_lora if not torch.equal(before_lora[k], after_lora[k])]
    # every B moves off zero (A moves too, through the decoupled weight decay)
    assert {k for k in changed if k.endswith("lora_B")} == {k for k in before_lora if k.endswith("lora_B")}
    after_base = _base_state(model)
    assert after_base.keys() == before_base.keys()
    for key, value in before_base.items():
        assert torch.equal(value, after_base[key]), key  # bit-identical, actor head included
    assert any(k.startswith("action_head.") for k in before_base)


def test_gradients_reach_only_lora(lora_model):
    model, adapters = lora_model
    hook = TTTHook(model, adapters=adapters)
    hook.run_steps(_Loss(model), _windows(model), steps=1)
    lora = {n for n, _ in model.named_parameters() if "lora_" in n}
    assert set(hook.trainable_names) == lora
    assert set(hook.stepper.grad_names) == lora


def test_only_loss_obs_is_backpropagated(lora_model):
    model, adapters = lora_model
    hook = TTTHook(model, adapters=adapters)
    history = hook.run_steps(_Loss(model, nan_arm=True), _windows(model), steps=1)  # loss_arm is NaN
    assert math.isfinite(history[0]["loss"])
    assert all(torch.isfinite(p).all() for p in adapters.parameters("scene"))
    assert any(bool(p.abs().sum() > 0) for n, p in adapters.state_dict("scene").items() if n.endswith("lora_B"))


def test_observation_loss_goes_down_over_a_few_steps(lora_model):
    model, adapters = lora_model
    loss = _Loss(model)
    windows = _windows(model)
    start = observation_loss(loss, windows)
    hook = TTTHook(model, adapters=adapters)
    history = hook.run_steps(loss, windows, steps=4)
    end = observation_loss(loss, windows)
    assert [h["loss"] for h in history] == sorted((h["loss"] for h in history), reverse=True)
    assert end < start
    assert history[0]["loss"] == pytest.approx(start, rel=1e-5)


def test_state_after_adaptation(lora_model):
    model, adapters = lora_model
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    model.train()
    TTTHook(model, adapters=adapters).run_steps(_Loss(model), _windows(model), steps=1)
    assert not model.training and not any(m.training for m in model.modules())
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags


def test_batch_with_an_instruction_is_refused(lora_model):
    model, adapters = lora_model
    before = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    hook = TTTHook(model, adapters=adapters)
    with pytest.raises(ValueError, match="'lift the cube'"):
        hook.run_steps(_Loss(model), _windows(model, instruction="lift the cube"), steps=1)
    assert all(torch.equal(v, adapters.state_dict("scene")[k]) for k, v in before.items())
    assert not model.training


def test_zero_learning_rate_is_refused():
    with pytest.raises(ValueError, match="ttt.lr"):
        ttt_optimizer([torch.nn.Parameter(torch.zeros(1))], lr=0.0)


def test_lora_mode_needs_an_active_adapter():
    model = _model()
    with pytest.raises(ValueError, match="active adapter"):
        TTTHook(model, adapters=AdapterManager(model, rank=2))
    with pytest.raises(ValueError, match="ttt.mode"):
        TTTHook(model, mode="heads")


def test_check_no_language_on_a_mixed_batch():
    from tensordict import NonTensorStack, TensorDict

    td = TensorDict(batch_size=[2])
    td[UNIT] = TensorDict(batch_size=[2, 2])
    td[UNIT, INSTRUCTION_KEY] = NonTensorStack(
        NonTensorStack(NonTensorData(NO_LANGUAGE), NonTensorData(NO_LANGUAGE)),
        NonTensorStack(NonTensorData(NO_LANGUAGE), NonTensorData("open the door")),
    )
    with pytest.raises(ValueError, match="open the door"):
        check_no_language(td)


def test_full_fine_tuning_scope_and_exact_restore():
    model = _model()
    heads_before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("backbone.")}
    snapshot = WeightSnapshot(model.backbone)
    hook = TTTHook(model, mode="full")
    hook.run_steps(_Loss(model), _windows(model), steps=1)
    backbone = {n for n, _ in model.named_parameters() if n.startswith("backbone.")}
    assert set(hook.stepper.grad_names) == backbone
    assert not snapshot.matches()
    for key, value in model.state_dict().items():
        if key in heads_before:
            assert torch.equal(value, heads_before[key]), key
    snapshot.restore()
    assert snapshot.matches()
