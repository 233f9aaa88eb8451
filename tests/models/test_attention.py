"""The backbone's attention implementations (eager, SDPA, FlexAttention) apply the same mask."""

import pytest
import torch

from worldagen_rl.models import WorldAgen, WorldAgenConfig, tiny
from worldagen_rl.models.backbone import attention_inputs
from worldagen_rl.models.mask import UnitLayout, batch_mask
from worldagen_rl.objectives import WorldAgenLoss

PRED = [("unit", "pred", "action"), ("unit", "pred", "gripper_logit"), ("unit", "pred", "image"),
        ("unit", "pred", "wrist_image")]


def _batch(model):
    """Random inputs whose mask uses every rule: a padded history slot, an episode start, padded actions."""
    td = model.dummy_input(batch=3, seed=2)
    td["unit", "is_pad"] = torch.tensor([[True, False, False], [False, False, False], [False, False, False]])
    td["unit", "is_first"][1, 1] = True
    td["unit", "action_is_pad"][2, 0, 2:] = True
    return td


def _model(impl, **overrides):
    torch.manual_seed(0)
    return WorldAgen(tiny(attn_implementation=impl, **overrides))


def test_default_is_sdpa_and_bad_values_are_refused():
    assert tiny().attn_implementation == "sdpa"
    with pytest.raises(ValueError, match="attn_implementation.*'flash'"):
        WorldAgenConfig(attn_implementation="flash")
    with pytest.raises(ValueError, match="attn_implementation.*dropout"):
        WorldAgenConfig(attn_implementation="flex_attention", dropout=0.1)
    with pytest.raises(ValueError, match="attn_implementation.*GPT-2"):
        tiny(backbone="gpt2", attn_implementation="flex_attention")
    with pytest.raises(ValueError, match="'flash'"):
        attention_inputs(torch.ones(1, 1, 2, 2, dtype=torch.bool), "flash")


def test_eager_mask_is_additive_and_block_mask_matches_the_boolean_mask():
    layout = UnitLayout(n=1, m=5, obs_tokens=8)
    mask = batch_mask(layout, 3, is_pad=torch.tensor([[True, False, False], [False, False, False]]))
    additive = attention_inputs(mask, "eager")
    assert additive.dtype == torch.float32
    assert torch.equal(additive == 0, mask)
    block = attention_inputs(mask, "flex_attention")
    dense = block.to_dense()  # [B, H, q blocks, kv blocks]: True where a block has any allowed pair
    assert dense.shape[0] == mask.shape[0]
    assert block.mask_mod(torch.tensor(0), torch.tensor(0), torch.tensor(30), torch.tensor(5)) == mask[0, 0, 30, 5]


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_eager_and_sdpa_give_the_same_outputs_and_gradients(backbone):
    results = {}
    for impl in ("sdpa", "eager"):
        model = _model(impl, backbone=backbone).train()
        td = _batch(model)
        out = WorldAgenLoss(model)(td.clone())
        sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
        grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
        with torch.no_grad():
            results[impl] = (model.eval()(td.clone()), grads)
    (ref, ref_grads), (got, got_grads) = results["sdpa"], results["eager"]
    for key in PRED:
        torch.testing.assert_close(got[key], ref[key], atol=1e-5, rtol=1e-4, msg=lambda m: f"{key}: {m}")
    assert ref_grads.keys() == got_grads.keys() and ref_grads
    for name in ref_grads:
        torch.testing.assert_close(got_grads[name], ref_grads[name], atol=1e-5, rtol=1e-3, msg=lambda m: f"{name}: {m}")


@pytest.mark.slow  # torch.compile of the kernel: 36 s with a cold compile cache
def test_flex_attention_gives_the_same_outputs_and_actions():
    """Forward only: torch has no FlexAttention backward on the CPU."""
    sdpa, flex = _model("sdpa").eval(), _model("flex_attention").eval()
    td = _batch(sdpa)
    with torch.no_grad():
        ref, got = sdpa(td.clone()), flex(td.clone())
    for key in PRED:
        torch.testing.assert_close(got[key], ref[key], atol=1e-5, rtol=1e-4, msg=lambda m: f"{key}: {m}")
    # the acting cache runs the backbone on fewer queries than keys: the block mask is rectangular
    chunks = []
    for model in (sdpa, flex):
        actor = model.actor()
        first = model.dummy_input(batch=1, units=1, seed=5)
        first["unit", "is_first"][:] = True
        actor(first.clone())
        second = model.dummy_input(batch=1, units=2, seed=5)
        second["unit"][:, :1] = first["unit"]
        second["unit", "action"][:, 0] = 0.5
        chunks.append(actor(second)["vla_action", "chunk"])
        assert actor.stats["cached"] == 2
    torch.testing.assert_close(chunks[1], chunks[0], atol=1e-5, rtol=1e-4)
