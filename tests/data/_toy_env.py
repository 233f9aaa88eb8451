"""A tiny env in the canonical key layout, with its own expert, for the store and collection tests.

Not a test module (no ``test_`` prefix): the collection tests and their
subprocesses import it, so it must stay importable from ``tests/data``.
"""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

INSTRUCTION = "reach the goal"


class ToyReachEnv(EnvBase):
    """A point moving toward a seeded goal; writes ("expert", "action") itself.

    Keyword Args:
        size: image size (two cameras, 3 x size x size uint8).
        horizon: truncation length.
        terminate_on_success: end the episode on success.
        nan_seeds: episodes with these seeds get a NaN state at ``nan_step``.
        nan_step: the step at which those episodes blow up.
        warn_seeds: episodes with these seeds raise a MuJoCo-like bad-qacc warning
            (in ``sim_env.data.warning``) at ``nan_step`` and jump back to their start.
        fail_seeds: episodes whose expert pushes away from the goal (never solved).
        crash_seeds: episodes whose process dies (``os._exit``) at step 2, like a worker
            killed by a segfault in the simulator.
        step_delay: seconds slept per step (so that a test can kill mid-run).
    """

    def __init__(self, *, size=8, horizon=40, terminate_on_success=True, nan_seeds=(), nan_step=3,
                 warn_seeds=(), fail_seeds=(), crash_seeds=(), step_delay=0.0, cameras=None):
        super().__init__(batch_size=torch.Size([]))
        self.size, self.horizon, self.terminate_on_success = size, horizon, terminate_on_success
        self.nan_seeds, self.nan_step, self.fail_seeds = set(nan_seeds), nan_step, set(fail_seeds)
        self.step_delay = step_delay
        self.warn_seeds = set(warn_seeds)
        self.crash_seeds = set(crash_seeds)
        # the shape of mujoco.MjData.warning: 8 entries with a .number count each.
        self.sim_env = SimpleNamespace(data=SimpleNamespace(warning=[SimpleNamespace(number=0) for _ in range(8)]))
        image = Bounded(0, 255, shape=(3, size, size), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(image=image, wrist_image=image.clone(), state=Unbounded(shape=(7,))),
            expert=Composite(action=Bounded(-1.0, 1.0, shape=(7,))),
            language_instruction=NonTensor(shape=(), example_data=INSTRUCTION),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self._seed = 0
        self._rng = torch.Generator().manual_seed(0)

    def _set_seed(self, seed):
        self._seed = int(seed)
        self._rng = torch.Generator().manual_seed(int(seed))

    def _obs(self):
        pos, goal = self.pos, self.goal
        state = torch.cat([pos, torch.zeros(3), torch.tensor([-1.0])])
        if self.seed_now in self.nan_seeds and self.t >= self.nan_step:
            state = state * float("nan")
        expert = torch.zeros(7)
        direction = (goal - pos) / 0.1
        expert[:3] = (-direction if self.seed_now in self.fail_seeds else direction).clamp(-1, 1)
        expert[6] = -1.0
        shade = ((pos + 1) * 100).clamp(0, 255).to(torch.uint8)
        image = shade.view(3, 1, 1).expand(3, self.size, self.size).clone()
        success = bool((pos - goal).norm() < 0.05)
        td = TensorDict(
            {("observation", "image"): image, ("observation", "wrist_image"): 255 - image,
             ("observation", "state"): state, ("expert", "action"): expert,
             "success": torch.tensor([success])}, [])
        td.set_non_tensor("language_instruction", INSTRUCTION)
        return td, success

    def _reset(self, tensordict=None, **kwargs):
        self.seed_now = self._seed
        self.t = 0
        self.pos = torch.rand(3, generator=self._rng) - 0.5
        self.start = self.pos.clone()
        self.goal = torch.rand(3, generator=self._rng) - 0.5
        td, _ = self._obs()
        td.update(self.full_done_spec.zero())
        return td

    def _step(self, tensordict):
        if self.step_delay:
            time.sleep(self.step_delay)
        if self.seed_now in self.crash_seeds and self.t == 2:
            os._exit(3)
        self.pos = (self.pos + 0.1 * tensordict["action"][:3]).clamp(-1, 1)
        self.t += 1
        if self.seed_now in self.warn_seeds and self.t == self.nan_step:
            self.sim_env.data.warning[6].number += 1  # mjWARN_BADQACC
            self.pos = self.start.clone()
        td, success = self._obs()
        terminated = success and self.terminate_on_success
        truncated = self.t >= self.horizon and not terminated
        td.set("reward", torch.tensor([float(success)]))
        td.set("terminated", torch.tensor([terminated]))
        td.set("truncated", torch.tensor([truncated]))
        td.set("done", torch.tensor([terminated or truncated]))
        return td


def make_toy_env(name, *, cameras=None, size=8, **kwargs):
    """``env_factory`` for :func:`~worldagen_rl.data.collect.collect_demos`."""
    return ToyReachEnv(size=size, **kwargs)
