"""The backbone's no-grad Qwen3 path (acting) computes what the transformers blocks compute."""

import pytest
import torch
from _models_util import small_config
from torch import nn

from worldagen_rl.models.backbone import Backbone, KVRecorder


def _inputs(lq=9, lp=7, width=128, heads=4, head_dim=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    hidden = torch.randn(2, lq, width, generator=g)
    mask = torch.rand(2, 1, lq, lp + lq, generator=g) > 0.4
    mask[..., lp:] |= torch.eye(lq, dtype=torch.bool)  # every query reads itself
    positions = torch.arange(lp, lp + lq).expand(2, lq)
    past = [(torch.randn(2, heads, lp, head_dim, generator=g), torch.randn(2, heads, lp, head_dim, generator=g))
            for _ in range(2)]
    return hidden, mask, positions, past


def _both(backbone, *args):
    hidden, mask, positions, past = args
    rec_grad, rec_free = KVRecorder(past, 2), KVRecorder(past, 2)
    with torch.enable_grad():
        ref = backbone(hidden, mask, positions, cache=rec_grad)  # the transformers blocks
    with torch.inference_mode():
        got = backbone(hidden, mask, positions, cache=rec_free)
    return ref, got, rec_grad, rec_free


def test_no_grad_path_matches_the_transformers_blocks():
    torch.manual_seed(0)
    backbone = Backbone(small_config(), max_positions=64).eval()
    assert backbone._lean
    ref, got, rec_grad, rec_free = _both(backbone, *_inputs())
    assert torch.allclose(ref, got, atol=1e-6, rtol=0)
    for (k0, v0), (k1, v1) in zip(rec_grad.new, rec_free.new):
        assert torch.allclose(k0, k1, atol=1e-6, rtol=0) and torch.allclose(v0, v1, atol=1e-6, rtol=0)


def test_no_grad_path_calls_the_wrapped_projections():
    # LoRA (peft) replaces q_proj ... down_proj by wrapping modules: both paths must go through them
    torch.manual_seed(0)
    backbone = Backbone(small_config(), max_positions=64).eval()
    args = _inputs()
    plain, _, _, _ = _both(backbone, *args)

    class Shift(nn.Module):
        def forward(self, x):
            return x + 0.5

    for block in backbone.blocks:
        block.self_attn.q_proj = nn.Sequential(block.self_attn.q_proj, Shift())
        block.mlp.down_proj = nn.Sequential(block.mlp.down_proj, Shift())
    ref, got, _, _ = _both(backbone, *args)
    assert not torch.allclose(ref, plain, atol=1e-3)
    assert torch.allclose(ref, got, atol=1e-6, rtol=0)


@pytest.mark.parametrize("overrides", [dict(backbone="gpt2"), dict(kv_heads=2), dict(attn_implementation="eager")])
def test_other_backbones_keep_the_transformers_blocks(overrides):
    assert not Backbone(small_config(**overrides), max_positions=64)._lean
