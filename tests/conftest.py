"""A small synthetic trajectory store (no simulator), for the training, evaluation, TTT and regression tests."""

import pytest
import torch
from tensordict import TensorDict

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
