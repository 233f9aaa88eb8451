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


# -- backbone_path: a transformers folder, loaded strictly ----------------------------------------


def _qwen3_folder(path, config, causal_lm=False):
    """What ``save_pretrained`` writes for a Qwen3 of ``config``'s sizes (the layout of a downloaded model)."""
    from transformers import Qwen3Config, Qwen3ForCausalLM, Qwen3Model

    hf = Qwen3Config(vocab_size=8, hidden_size=config.width, intermediate_size=config.mlp_width,
                     num_hidden_layers=config.depth, num_attention_heads=config.heads,
                     num_key_value_heads=config.kv_heads, head_dim=config.head_dim, tie_word_embeddings=False)
    torch.manual_seed(0)
    model = (Qwen3ForCausalLM if causal_lm else Qwen3Model)(hf)
    model.save_pretrained(path)
    return model


def _rewrite(folder, change):
    from safetensors.torch import load_file, save_file

    file = folder / "model.safetensors"
    state = load_file(str(file))
    change(state)
    save_file(state, str(file), metadata={"format": "pt"})


def test_a_pretrained_backbone_loads_every_tensor(tmp_path):
    config = small_config(depth=1)
    saved = _qwen3_folder(tmp_path / "qwen", config).state_dict()
    backbone = Backbone(small_config(depth=1, backbone_path=str(tmp_path / "qwen")), max_positions=16)
    own = backbone.model.state_dict()
    assert own and all(torch.equal(v, saved[k]) for k, v in own.items())


def test_a_causal_lm_folder_loads_without_its_head(tmp_path):
    _qwen3_folder(tmp_path / "lm", small_config(depth=1), causal_lm=True)  # holds lm_head.weight
    Backbone(small_config(depth=1, backbone_path=str(tmp_path / "lm")), max_positions=16)


@pytest.mark.parametrize("change, named", [
    (lambda s: s.pop("layers.0.mlp.up_proj.weight"), "1 missing (layers.0.mlp.up_proj.weight)"),
    (lambda s: s.update({"layers.0.extra.weight": torch.zeros(2)}), "1 unexpected (layers.0.extra.weight)"),
    (lambda s: s.update({"norm.weight": torch.zeros(3)}), "1 of another shape, file vs model (norm.weight [3] vs [128])"),
], ids=["missing", "unexpected", "shape"])
def test_a_backbone_folder_that_does_not_match_is_refused_naming_the_tensor(tmp_path, change, named):
    from worldagen_rl.errors import CheckpointError

    folder = tmp_path / "qwen"
    _qwen3_folder(folder, small_config(depth=1))
    _rewrite(folder, change)
    with pytest.raises(CheckpointError) as info:
        Backbone(small_config(depth=1, backbone_path=str(folder)), max_positions=16)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{folder}: does not match Qwen3Model: ")
    assert named in message
