"""Tiny random-init transformers backbones for the adapter and hook tests; offscreen rendering for the env tests."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco reads it when first imported: before any test module here

import pytest  # noqa: E402
import torch  # noqa: E402
from transformers import GPT2Config, GPT2Model, Qwen3Config, Qwen3Model  # noqa: E402


def make_qwen3(seed: int = 0, width: int = 32) -> Qwen3Model:
    torch.manual_seed(seed)
    cfg = Qwen3Config(
        hidden_size=width, intermediate_size=2 * width, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, head_dim=8, vocab_size=8,
    )
    return Qwen3Model(cfg).eval()


def make_gpt2(seed: int = 0, width: int = 32) -> GPT2Model:
    torch.manual_seed(seed)
    cfg = GPT2Config(n_embd=width, n_layer=2, n_head=4, n_positions=16, vocab_size=8, bos_token_id=0, eos_token_id=0)
    return GPT2Model(cfg).eval()


BACKBONES = {"qwen3": make_qwen3, "gpt2": make_gpt2}


@pytest.fixture
def tiny_qwen3():
    """A factory: ``tiny_qwen3(seed=0, width=32)``."""
    return make_qwen3


@pytest.fixture(params=sorted(BACKBONES))
def backbone_factory(request):
    return BACKBONES[request.param]
