"""A tiny pure-torch env writing the canonical keys, whose every entry encodes its own time step.

Used by the transform tests so they need no simulator. At episode step ``t``
of episode ``e``:

* ``("observation", "image")``: channel 0 = ``t % 256``, channel 1 = ``t // 256``,
  channel 2 = ``e % 256``;
* ``("observation", "wrist_image")``: the image with channel 0 = ``(t + 100) % 256``;
* ``("observation", "state")``: ``[t, e, 0.5, ...]``;
* ``("observation", "vector")``: ``[t, -t]``;
* ``"language_instruction"``: ``f"task {t // switch_every}"`` (chained tasks);
* ``"step_count"``: ``t``.

The episode terminates after ``max_steps`` steps. Actions are free; the
policy used by the tests writes ``t`` into the action so that stored actions
encode their step too.
"""

from __future__ import annotations

import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from worldagen_rl.keys import STEP_COUNT_KEY


def step_image(t: int, episode: int, size: int, offset: int = 0) -> torch.Tensor:
    image = torch.empty(3, size, size, dtype=torch.uint8)
    image[0] = (t + offset) % 256
    image[1] = t // 256
    image[2] = episode % 256
    return image


class StepEncodingEnv(EnvBase):
    """An env whose observations are their own step index (see the module docstring)."""

    def __init__(
        self,
        max_steps: int = 30,
        size: int = 4,
        state_dim: int = 7,
        action_dim: int = 7,
        action_low: float = -1.0,
        action_high: float = 1.0,
        switch_every: int | None = None,
        vector: bool = True,
        wrist: bool = True,
        state_low: float | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.max_steps, self.size = max_steps, size
        self.state_dim, self.switch_every = state_dim, switch_every
        self.vector, self.wrist = vector, wrist
        image = Bounded(0, 255, shape=(3, size, size), dtype=torch.uint8)
        obs = {"image": image}
        if wrist:
            obs["wrist_image"] = image.clone()
        if state_low is None:
            obs["state"] = Unbounded(shape=(state_dim,), dtype=torch.float32)
        else:
            obs["state"] = Bounded(state_low, 1e6, shape=(state_dim,), dtype=torch.float32)
        if vector:
            obs["vector"] = Unbounded(shape=(2,), dtype=torch.float32)
        self.observation_spec = Composite(
            observation=Composite(obs),
            language_instruction=NonTensor(shape=(), example_data="task 0"),
            step_count=Bounded(0, 1 << 30, shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(action_low, action_high, shape=(action_dim,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,))
        self._t = 0
        self._episode = -1
        self.received: list[torch.Tensor] = []  # every action the env was stepped with

    def _obs(self) -> TensorDict:
        t, e = self._t, self._episode
        state = torch.full((self.state_dim,), 0.5)
        state[0], state[1] = float(t), float(e)
        obs = {"image": step_image(t, e, self.size), "state": state}
        if self.wrist:
            obs["wrist_image"] = step_image(t, e, self.size, offset=100)
        if self.vector:
            obs["vector"] = torch.tensor([float(t), -float(t)])
        task = 0 if self.switch_every is None else t // self.switch_every
        return TensorDict(
            {
                "observation": obs,
                "language_instruction": NonTensorData(f"task {task}"),
                STEP_COUNT_KEY: torch.tensor([t]),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._t = 0
        self._episode += 1
        out = self._obs()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.received.append(tensordict.get("action").clone())
        self._t += 1
        out = self._obs()
        done = torch.tensor([self._t >= self.max_steps])
        out.set("reward", torch.zeros(1))
        out.set("done", done)
        out.set("terminated", done.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        pass


class StepActionPolicy(torch.nn.Module):
    """Writes ``action = [t, 0.1 * t, 0, ...]`` (clipped to ``high``) from ``"step_count"``."""

    def __init__(self, action_dim: int = 7) -> None:
        super().__init__()
        self.action_dim = action_dim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t = tensordict.get(STEP_COUNT_KEY).float()
        action = torch.zeros(*t.shape[:-1], self.action_dim)
        action[..., 0] = t[..., 0]
        action[..., 1] = 0.1 * t[..., 0]
        tensordict.set("action", action)
        return tensordict


def step_window(
    batch: int,
    length: int,
    starts: torch.Tensor | None = None,
    size: int = 2,
    state_dim: int = 3,
    action_dim: int = 2,
    switch_every: int | None = None,
    with_step_count: bool = True,
    embed_dim: int | None = None,
) -> TensorDict:
    """Windows ``[batch, length]`` starting at episode steps ``starts``, each entry encoding its step.

    Actions are ``[t, 0.1 t, ...]``, the state ``[t, row, ...]``, images as
    :func:`step_image` (channel 1 holds ``t // 256``), the instruction
    ``task {t // switch_every}``, the embedding ``[t, ...]``.
    """
    if starts is None:
        starts = torch.zeros(batch, dtype=torch.long)
    t = starts.view(-1, 1) + torch.arange(length)  # [B, L]
    rows = torch.arange(batch).view(-1, 1).expand(batch, length)
    image = torch.empty(batch, length, 3, size, size, dtype=torch.uint8)
    image[:, :, 0] = (t % 256).to(torch.uint8).view(batch, length, 1, 1)
    image[:, :, 1] = (t // 256).to(torch.uint8).view(batch, length, 1, 1)
    image[:, :, 2] = (rows % 256).to(torch.uint8).view(batch, length, 1, 1)
    wrist = image.clone()
    wrist[:, :, 0] = ((t + 100) % 256).to(torch.uint8).view(batch, length, 1, 1)
    state = torch.zeros(batch, length, state_dim)
    state[..., 0] = t.float()
    state[..., 1] = rows.float()
    action = torch.zeros(batch, length, action_dim)
    action[..., 0] = t.float()
    action[..., 1] = 0.1 * t.float()
    data = {
        ("observation", "image"): image,
        ("observation", "wrist_image"): wrist,
        ("observation", "state"): state,
        ("observation", "vector"): torch.stack([t.float(), -t.float()], -1),
        "action": action,
        "episode": rows.clone(),
    }
    if with_step_count:
        data[STEP_COUNT_KEY] = t.unsqueeze(-1)
    if embed_dim is not None:
        data["instruction_embedding"] = t.float().unsqueeze(-1).expand(batch, length, embed_dim).clone()
    td = TensorDict(data, batch_size=[batch, length])
    if switch_every is not None:
        from tensordict import NonTensorStack

        td.set(
            "language_instruction",
            NonTensorStack.from_list([[f"task {int(x) // switch_every}" for x in row] for row in t]),
        )
    else:
        td.set_non_tensor("language_instruction", "task 0")
    return td
