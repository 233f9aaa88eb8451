"""Shared fixtures: a small synthetic trajectory store (no simulator) and tiny transformers backbones."""

import pytest
import torch
from tensordict import TensorDict
from transformers import GPT2Config, GPT2Model, Qwen3Config, Qwen3Model

from worldagen_rl.data.store import TrajectoryStore


def make_store(path, episodes=6, steps=30, size=32, seed=0, instructions=("lift the red cube",),
               executed=None, extra=None, env="robosuite/Lift", action_dim=7):
    """A store whose images move with the actions, so there is something to learn.

    ``executed(action) -> tensor``, when given, writes ``"executed_action"`` beside the labels.
    """
    g = torch.Generator().manual_seed(seed)
    store = TrajectoryStore.create(path, env=env, cameras=["image", "wrist_image"], image_size=size, extra=extra)
    for e in range(episodes):
        action = torch.rand(steps, action_dim, generator=g) * 2 - 1
        state = torch.cumsum(action, 0) * 0.01
        ramp = (torch.arange(steps)[:, None, None, None] * 4 + e * 7) % 255
        image = (ramp + torch.zeros(steps, 3, size, size)).to(torch.uint8)
        episode = TensorDict(
            {
                ("observation", "image"): image,
                ("observation", "wrist_image"): 255 - image,
                ("observation", "state"): state,
                "action": action,
                "success": torch.zeros(steps, 1, dtype=torch.bool),
            },
            batch_size=[steps],
        )
        if executed is not None:
            episode.set("executed_action", executed(action))
        episode.set_non_tensor("language_instruction", instructions[e % len(instructions)])
        store.add_episode(episode, seed=e, success=True)
    store.close()
    return path


@pytest.fixture
def synthetic_store(tmp_path):
    return make_store(tmp_path / "demos")


@pytest.fixture(scope="session")
def store_factory():
    """:func:`make_store` itself, for tests that build stores of their own."""
    return make_store


# -- tiny random-init transformers backbones, for the adapter (tests/models) and TTT hook (tests/ttt) tests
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
