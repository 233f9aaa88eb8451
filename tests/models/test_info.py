"""model_info: counts that can be checked by hand."""

from worldagen_rl.models import WorldAgen, tiny
from worldagen_rl.models.info import model_info


def test_tiny_info_matches_hand_counts():
    info = model_info("tiny")
    cfg = tiny()
    assert info["params_total"] == WorldAgen(cfg).num_parameters()
    assert info["tokens_per_unit"] == 1 + 1 + 5 + 8 + 8 + 5
    w, f, d, L = cfg.width, cfg.mlp_width, cfg.depth, cfg.units * info["tokens_per_unit"]
    qkvo = 2 * w * cfg.heads * cfg.head_dim + 2 * w * cfg.kv_heads * cfg.head_dim
    linear = d * L * 2 * (qkvo + 3 * w * f)
    attention = d * 2 * 2 * L * L * cfg.heads * cfg.head_dim  # QK^T and AV over the full L x L (masked, still computed)
    backbone = info["forward_flops_per_unit_by_module"]["backbone"] * cfg.units
    assert abs(backbone - (linear + attention)) / backbone < 1e-6


def test_paper_info_compares_with_the_paper():
    info = model_info("paper")
    comp = info["paper_comparison"]
    assert comp["paper_total"] == 370e6 and comp["paper_trainable"] == 120e6
    assert 90e6 < comp["ours_trainable_with_frozen_vit"] < 150e6
    assert info["params"]["image_encoder.vit"] > 85e6
    assert info["tokens_per_unit"] == 36


def test_module_flops_add_up_to_the_total():
    info = model_info("tiny")
    parts = info["forward_flops_per_unit_by_module"]
    assert "image_encoder" in parts and parts["image_encoder"] > 0
    assert abs(sum(parts.values()) - info["forward_flops_per_unit"]) / info["forward_flops_per_unit"] < 1e-6
