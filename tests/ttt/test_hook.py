import math

import pytest
import torch
from tensordict import NonTensorData

from worldagen_rl.keys import INSTRUCTION_KEY, NO_LANGUAGE, UNIT
from worldagen_rl.models.config import tiny
from worldagen_rl.models.worldagen import WorldAgen
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.ttt.adapt import WeightSnapshot, observation_loss
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.ttt.hook import OptimizerSettings, TTTHook, check_no_language, ttt_optimizer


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
        ttt_optimizer([torch.nn.Parameter(torch.zeros(1))], OptimizerSettings(lr=0.0))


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


def test_sgd_steps_lower_the_training_windows_loss(lora_model):
    model, adapters = lora_model
    loss, windows = _Loss(model), _windows(model)
    start = observation_loss(loss, windows)
    sgd = OptimizerSettings(lr=0.5, optimizer="sgd", momentum=0.5)
    history = TTTHook(model, adapters=adapters).run_steps(loss, windows, steps=5, optim=sgd)
    assert len(history) == 5 and observation_loss(loss, windows) < start


def test_early_stopping_stops_when_the_held_out_windows_stop_improving_and_keeps_the_best_step(lora_model):
    model, adapters = lora_model
    loss = _Loss(model)
    windows = _windows(model, batch=8)
    before = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    hook = TTTHook(model, adapters=adapters, val_fraction=0.25, patience=2)
    # a rate far too high: every step makes the held-out loss worse than the pretrained start
    history = hook.run_steps(loss, windows, steps=20, optim=OptimizerSettings(lr=1.0))
    stopper = hook.stepper.stopper
    assert stopper.stopped and len(history) < 20
    assert len(history) - stopper.best_step == 2  # patience steps without a better held-out loss
    assert len(stopper.history) == len(history) + 1  # before any step, then after each
    best = stopper.history[stopper.best_step]
    assert best == min(stopper.history) and all(v > best for v in stopper.history[stopper.best_step + 1:])
    assert hook.last_batch.shape[0] == 6  # trained on 6 windows, 2 held out
    # the weights kept are the best step's: its held-out loss again (the start's, bit for bit, if no step helped)
    assert observation_loss(loss, windows[6:]) == pytest.approx(best, rel=1e-6)
    if stopper.best_step == 0:
        after = adapters.state_dict("scene")
        assert all(torch.equal(before[k], after[k]) for k in before)


def test_val_fraction_must_leave_windows_to_train_on(lora_model):
    model, adapters = lora_model
    with pytest.raises(ValueError, match="leave none to train on"):
        TTTHook(model, adapters=adapters, val_fraction=0.9).run_steps(_Loss(model), _windows(model, batch=1), steps=2)
    with pytest.raises(ValueError, match="ttt.val_fraction"):
        TTTHook(model, adapters=adapters, val_fraction=1.0)


def test_paper_preset_takes_exactly_one_step_at_a_non_zero_rate(lora_model):
    from worldagen_rl.recipe import RecipeError, load_recipe
    from worldagen_rl.ttt.settings import TTTSettings

    settings = TTTSettings.from_recipe(load_recipe(None, ["ttt.preset=paper", "ttt.steps=1"]))
    assert (settings.steps, settings.optimizer, settings.rank, settings.val_fraction) == (1, "adamw", 64, 0.0)
    assert settings.lr == 5e-4 > 0
    model, adapters = lora_model
    before = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    hook = TTTHook(model, adapters=adapters, val_fraction=settings.val_fraction)
    history = hook.run_steps(_Loss(model), _windows(model), steps=settings.steps, optim=settings.optim)
    assert len(history) == 1
    after = adapters.state_dict("scene")
    assert any(not torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(RecipeError, match="ttt.preset=paper fixes it to 1"):
        load_recipe(None, ["ttt.preset=paper", "ttt.steps=4"])


def test_the_shipped_default_explores_with_the_policy_and_the_paper_preset_at_random():
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.ttt.settings import TTTSettings

    shipped = TTTSettings.from_recipe(load_recipe("recipes/lift/ttt.yaml"))
    paper = TTTSettings.from_recipe(load_recipe("recipes/lift/ttt.yaml", ["ttt.preset=paper"]))
    assert (shipped.explore, paper.explore) == ("policy", "random")
    assert TTTSettings.from_recipe(load_recipe(None)).explore == "policy"
    # the paper's sweeps keep the exploration they were measured with
    for sweep in ("ttt_ablations", "ttt_adaptation", "ttt_validation"):
        assert TTTSettings.from_recipe(load_recipe(f"recipes/lift/{sweep}.yaml")).explore == "random"


def test_the_optimiser_is_one_record_whose_defaults_are_the_recipes():
    import dataclasses

    from worldagen_rl.recipe import TTTConfig, load_recipe
    from worldagen_rl.ttt.settings import TTTSettings

    default = TTTConfig()
    assert {f.name: getattr(OptimizerSettings(), f.name) for f in dataclasses.fields(OptimizerSettings)} == {
        f.name: getattr(default, f.name) for f in dataclasses.fields(OptimizerSettings)}
    settings = TTTSettings.from_recipe(load_recipe(None, ["ttt.lr=0.002", "ttt.optimizer=sgd", "ttt.momentum=0.9",
                                                          "ttt.clip_grad=0.5", "ttt.weight_decay=0.0"]))
    assert settings.optim == OptimizerSettings(lr=0.002, weight_decay=0.0, clip_grad=0.5, optimizer="sgd",
                                               momentum=0.9)
    opt = ttt_optimizer([torch.nn.Parameter(torch.zeros(1))], settings.optim)
    assert type(opt).__name__ == "SGD" and opt.param_groups[0]["lr"] == 0.002 and opt.param_groups[0]["momentum"] == 0.9


def test_the_guard_undoes_an_adaptation_that_raised_loss_obs_on_its_own_windows(lora_model):
    model, adapters = lora_model
    loss = _Loss(model)
    windows = _windows(model, batch=8)
    before = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    start = observation_loss(loss, windows[6:])
    hook = TTTHook(model, adapters=adapters, guard_fraction=0.25)
    # a rate far too high: the steps on windows 0-5 make the guard's windows 6-7 worse
    history = hook.run_steps(loss, windows, steps=3, optim=OptimizerSettings(lr=1.0))
    assert len(history) == 3 and hook.last_batch.shape[0] == 6  # the guard's windows were never trained on
    guard = hook.guard
    assert guard.loss[0] == pytest.approx(start, rel=1e-6) and guard.loss[1] > guard.loss[0]
    assert guard.kept is False
    after = adapters.state_dict("scene")
    assert all(torch.equal(before[k], after[k]) for k in before)  # undone: the fresh adapter, bit for bit


def test_the_guard_keeps_an_adaptation_that_lowered_loss_obs_on_its_windows(lora_model):
    model, adapters = lora_model
    loss = _Loss(model)
    windows = _windows(model, batch=8)
    windows = torch.cat([windows[:4], windows[:4]])  # the guard's windows repeat the training ones: steps help them
    before = {k: v.clone() for k, v in adapters.state_dict("scene").items()}
    hook = TTTHook(model, adapters=adapters, guard_fraction=0.5)
    hook.run_steps(loss, windows, steps=2, optim=OptimizerSettings(lr=5e-3))
    assert hook.guard.kept is True and hook.guard.loss[1] < hook.guard.loss[0]
    after = adapters.state_dict("scene")
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_the_guard_and_early_stopping_hold_out_disjoint_windows(lora_model):
    model, adapters = lora_model
    loss = _Loss(model)
    windows = _windows(model, batch=8)
    val, guarded = observation_loss(loss, windows[4:6]), observation_loss(loss, windows[6:])
    assert val != guarded
    hook = TTTHook(model, adapters=adapters, val_fraction=0.25, guard_fraction=0.25)
    hook.run_steps(loss, windows, steps=2, optim=OptimizerSettings(lr=1e-3))
    # in exploration order: windows 0-3 train, 4-5 stop early, 6-7 (the last explorations') guard
    assert hook.last_batch.shape[0] == 4
    assert hook.stepper.stopper.history[0] == pytest.approx(val, rel=1e-6)
    assert hook.guard.loss[0] == pytest.approx(guarded, rel=1e-6)
    with pytest.raises(ValueError, match="ttt.guard_fraction"):
        TTTHook(model, adapters=adapters, val_fraction=0.5, guard_fraction=0.5)


def test_obs_query_mode_trains_the_world_models_queries_and_nothing_else():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    hook = TTTHook(model, mode="obs_query")
    assert hook.trainable_names == ["obs_query", "obs_query_pos"]
    loss, windows = _Loss(model), _windows(model)
    start = observation_loss(loss, windows)
    history = hook.run_steps(loss, windows, steps=3, optim=OptimizerSettings(lr=1e-2))
    assert len(history) == 3 and sorted(hook.stepper.grad_names) == ["obs_query", "obs_query_pos"]
    after = model.state_dict()
    changed = sorted(k for k in before if not torch.equal(before[k], after[k]))
    assert changed == ["obs_query", "obs_query_pos"]
    assert observation_loss(loss, windows) < start
    assert all(p.requires_grad for p in model.parameters())  # the flags given back


def test_obs_query_mode_needs_a_world_model():
    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=32, depth=1, width=64, heads=2, kv_heads=2, mlp_width=128, encoder_width=64,
                           world_model=False))
    with pytest.raises(ValueError, match="ttt.mode=obs_query: the model has no world-model query embeddings"):
        TTTHook(model, mode="obs_query")
