"""Shared helpers for the model tests."""

from worldagen_rl.models import tiny


def small_config(**overrides):
    """A fast variant of the tiny preset for tests: 32 px, 2 blocks."""
    base = dict(depth=2, image_size=32, patch_size=16, encoder_patch_size=8, decoder_width=32)
    base.update(overrides)
    return tiny(**base)
