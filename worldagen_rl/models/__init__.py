"""The WorldAgen model: config, encoders, mask, backbone, heads, actor, and its LoRA adapters.

The names below load on first use (PEP 562), so that reading the config
(``worldagen_rl.models.config``, which the recipe schema is built from) does
not import torch and transformers.

Examples:
    >>> from worldagen_rl.models import WorldAgen, tiny
    >>> model = WorldAgen(tiny(depth=1))
    >>> model.config.tokens_per_unit
    28
"""

from worldagen_rl._lazy import lazy_exports

#: each exported name and the module that defines it
_EXPORTS = {
    "WorldAgenActor": "actor",
    "AdapterManager": "adapters", "find_backbone": "adapters", "lora_targets": "adapters",
    "PRESETS": "config", "WorldAgenConfig": "config", "paper": "config", "preset": "config", "tiny": "config",
    "model_info": "info", "print_model_info": "info",
    "Token": "mask", "UnitLayout": "mask", "attention_mask": "mask", "batch_mask": "mask",
    "CLIPTextEncoder": "text", "LearnedTextEncoder": "text", "MiniLMTextEncoder": "text", "make_text_encoder": "text",
    "WorldAgen": "worldagen",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
