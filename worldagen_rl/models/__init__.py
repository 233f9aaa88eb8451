"""The WorldAgen model: config, encoders, mask, backbone, heads, actor.

Examples:
    >>> from worldagen_rl.models import WorldAgen, tiny
    >>> model = WorldAgen(tiny(depth=1))
    >>> model.config.tokens_per_unit
    28
"""

from worldagen_rl.models.actor import WorldAgenActor
from worldagen_rl.models.config import PRESETS, WorldAgenConfig, paper, preset, tiny
from worldagen_rl.models.info import model_info, print_model_info
from worldagen_rl.models.mask import Token, UnitLayout, attention_mask, batch_mask
from worldagen_rl.models.text import (
    CLIPTextEncoder,
    LearnedTextEncoder,
    MiniLMTextEncoder,
    make_text_encoder,
)
from worldagen_rl.models.worldagen import WorldAgen

__all__ = [
    "CLIPTextEncoder",
    "LearnedTextEncoder",
    "MiniLMTextEncoder",
    "PRESETS",
    "Token",
    "UnitLayout",
    "WorldAgen",
    "WorldAgenActor",
    "WorldAgenConfig",
    "attention_mask",
    "batch_mask",
    "make_text_encoder",
    "model_info",
    "paper",
    "preset",
    "print_model_info",
    "tiny",
]
