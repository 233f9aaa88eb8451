"""Model sizes and costs: parameters, tokens per unit, forward FLOPs per unit.

FLOPs are counted from the matmuls actually issued by one forward pass
(``torch.utils.flop_counter.FlopCounterMode``: every ``mm``, ``addmm``,
``bmm``, convolution and fused attention, 2 FLOPs per multiply-add; norms,
activations and other elementwise work are not counted), on a window of
``units`` units at batch 1, on the ``meta`` device (nothing is allocated).
"Per unit" divides by ``units``. A training step costs about 3x the forward
(the backward issues two matmuls per forward matmul).

``worldagen model-info PRESET`` prints :func:`model_info` with
:func:`print_model_info`.
"""

from __future__ import annotations

import dataclasses

import torch

from worldagen_rl.models.config import WorldAgenConfig, preset

__all__ = ["PAPER_FIGURES", "count_flops", "model_info", "print_model_info"]

#: what the paper reports for its model (CALVIN setting)
PAPER_FIGURES = {"params_total": 370e6, "params_trainable": 120e6}
#: sizes of the frozen text encoders, outside the model (the model reads their embeddings)
TEXT_ENCODER_PARAMS = {"clip": 63.2e6, "minilm": 22.7e6, "learned": 0}
#: the whole CLIP ViT-B/32 (text and image towers), which the authors' code loads
CLIP_VIT_B32_PARAMS = 151.3e6


def _build_meta(config: WorldAgenConfig):
    from worldagen_rl.models.worldagen import WorldAgen

    cfg = dataclasses.replace(config, encoder_path=None, backbone_path=None,
                              freeze_encoder=config.freeze_encoder or config.encoder_path is not None)
    with torch.device("meta"):
        return WorldAgen(cfg)


def count_flops(model, batch: int = 1, units: int | None = None) -> dict:
    """Forward matmul FLOPs of ``model`` on a dummy window, total and per top-level module."""
    from torch.utils.flop_counter import FlopCounterMode

    units = model.config.units if units is None else units
    device = next(model.parameters()).device
    td = model.dummy_input(batch=batch, units=units).to(device)
    counter = FlopCounterMode(display=False)
    with counter:
        model(td)
    flat = {name: int(sum(c.values())) for name, c in counter.get_flop_counts().items()}
    root = type(model).__name__
    per_module = {}
    for child, _ in model.named_children():
        prefix = f"{root}.{child}"
        names = [n for n in flat if n == prefix or n.startswith(prefix + ".")]
        if not names:
            continue
        # a module called through a method is tracked by its submodules only: sum the shallowest
        depth = min(n.count(".") for n in names)
        per_module[child] = sum(flat[n] for n in names if n.count(".") == depth)
    return {"total": int(counter.get_total_flops()), "modules": per_module}


def model_info(name_or_config: str | WorldAgenConfig = "tiny") -> dict:
    """Parameter counts, tokens and forward FLOPs of a preset (or a config).

    Returns:
        a dict with ``params_total``, ``params_trainable``, ``params`` per
        component, ``tokens_per_unit``, ``tokens_per_context``,
        ``forward_flops_per_unit`` (and ``..._by_module``), and for the
        ``paper`` preset a ``paper_comparison`` with the paper's 370M / 120M.

    Examples:
        >>> info = model_info("tiny")
        >>> info["tokens_per_unit"], info["params_total"] > 1e6
        (28, True)
    """
    config = preset(name_or_config) if isinstance(name_or_config, str) else name_or_config
    name = name_or_config if isinstance(name_or_config, str) else "custom"
    model = _build_meta(config)
    params = {child: sum(p.numel() for p in mod.parameters()) for child, mod in model.named_children()}
    params["embeddings and queries"] = sum(p.numel() for p in model.parameters(recurse=False))
    if model.image_encoder is not None and model.image_encoder.kind == "vit":
        vit = sum(p.numel() for p in model.image_encoder.vit.parameters())
        params["image_encoder.vit"] = vit
    flops = count_flops(model)
    units = config.units
    info = {
        "preset": name,
        "config": config.to_dict(),
        "params_total": model.num_parameters(),
        "params_trainable": model.num_parameters(trainable=True),
        "params": params,
        "tokens_per_unit": model.layout.size,
        "tokens_per_context": model.layout.size * units,
        "forward_flops_per_unit": flops["total"] / units,
        "forward_flops_per_unit_by_module": {k: v / units for k, v in flops["modules"].items()},
        "flops_counted": "matmuls only (mm, addmm, bmm, conv, fused attention), 2 per multiply-add, batch 1",
    }
    if name == "paper":
        info["paper_comparison"] = _paper_comparison(config, info)
    return info


def _paper_comparison(config: WorldAgenConfig, info: dict) -> dict:
    frozen_cfg = dataclasses.replace(config, freeze_encoder=True)
    model = _build_meta(frozen_cfg)
    trainable = model.num_parameters(trainable=True)
    in_model = model.num_parameters()
    text = TEXT_ENCODER_PARAMS[config.text_encoder]
    return {
        "paper_total": PAPER_FIGURES["params_total"],
        "paper_trainable": PAPER_FIGURES["params_trainable"],
        "ours_trainable_with_frozen_vit": trainable,
        "ours_total_with_clip_text_tower": in_model + text,
        "ours_total_with_whole_clip": in_model + CLIP_VIT_B32_PARAMS,
        "explanation": (
            f"Trainable: {trainable / 1e6:.0f}M here against the paper's 120M: the backbone "
            f"({info['params']['backbone'] / 1e6:.0f}M: 24 x (q/k/v/o at 12 heads x 128 = 1536 wide "
            "over a 384 hidden, 2.4M, + a 3 x 384 x 1536 MLP, 1.8M)), one Perceiver resampler at the "
            "ViT width with latents per camera and the 2-block ViT decoder. The missing ~10M is most "
            "likely the authors' larger resampler (Seer's has several layers) and heads, which this "
            "preset does not copy (an estimate: their weights were not available here). "
            f"Total: the model holds {in_model / 1e6:.0f}M with the frozen ViT-B/16 "
            f"(86M); adding CLIP's text tower (63M) gives {(in_model + text) / 1e6:.0f}M, adding the "
            f"whole CLIP ViT-B/32 (151M, as the authors' code loads it, image tower unused) gives "
            f"{(in_model + CLIP_VIT_B32_PARAMS) / 1e6:.0f}M, the closest to the paper's 370M."
        ),
    }


def _fmt(n: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.2f}{unit}"
    return f"{n:.0f}"


def print_model_info(name_or_config: str | WorldAgenConfig = "tiny") -> dict:
    """Print :func:`model_info` as a table and return it.

    Examples:
        >>> _ = print_model_info("tiny")  # doctest: +ELLIPSIS
        WorldAgen preset 'tiny'...
    """
    info = model_info(name_or_config)
    cfg = info["config"]
    print(f"WorldAgen preset {info['preset']!r}: {cfg['backbone']} x{cfg['depth']}, width {cfg['width']}, "
          f"{cfg['heads']} heads x {cfg['head_dim']}, n={cfg['n']} m={cfg['m']} units={cfg['units']}")
    print(f"  parameters      {_fmt(info['params_total'])} total, {_fmt(info['params_trainable'])} trainable")
    for part, count in info["params"].items():
        print(f"    {part:<24} {_fmt(count)}")
    print(f"  tokens          {info['tokens_per_unit']} per unit, {info['tokens_per_context']} per context")
    print(f"  forward FLOPs   {_fmt(info['forward_flops_per_unit'])} per unit ({info['flops_counted']})")
    for part, count in info["forward_flops_per_unit_by_module"].items():
        print(f"    {part:<24} {_fmt(count)}")
    if "paper_comparison" in info:
        comp = info["paper_comparison"]
        print(f"  vs the paper    370M total / 120M trainable; here {_fmt(comp['ours_trainable_with_frozen_vit'])} "
              f"trainable with the ViT frozen, {_fmt(comp['ours_total_with_whole_clip'])} with the whole CLIP")
        print("  " + comp["explanation"])
    return info
