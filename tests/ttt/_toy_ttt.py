"""A whole TTT setup on the toy env, small enough for a scene to run in a second or two.

Not a test module: the resume tests and the process they kill
(``_ttt_kill.py``) build the very same parts from it, so that a killed run
and its rerun see the same model, scenes and data.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import torch
from torchrl.envs import ParallelEnv, SerialEnv

sys.path.insert(0, str(Path(__file__).parents[1] / "data"))
import _toy_env  # noqa: E402  (by name: ParallelEnv workers unpickle its classes)

from worldagen_rl.models.config import tiny  # noqa: E402
from worldagen_rl.models.text import LearnedTextEncoder  # noqa: E402
from worldagen_rl.models.worldagen import WorldAgen  # noqa: E402
from worldagen_rl.objectives.loss import WorldAgenLoss  # noqa: E402
from worldagen_rl.transforms import EncodeInstruction, TrajectoryUnits  # noqa: E402
from worldagen_rl.ttt.adapt import observation_loss  # noqa: E402
from worldagen_rl.ttt.explore import ExplorationWindows  # noqa: E402
from worldagen_rl.ttt.settings import TTTParts, TTTSettings  # noqa: E402

SIZE = 32
SMALL = dict(depth=1, width=32, heads=2, kv_heads=2, head_dim=16, mlp_width=64, encoder_width=32, decoder_width=32)
#: three scenes: enough to kill before, inside and after the middle one
SCENES = [{"mass": 2.0}, {"light": [0.2, 0.5]}, {"friction": 0.5}]


def encoder() -> LearnedTextEncoder:
    return LearnedTextEncoder([_toy_env.INSTRUCTION])


def windows(count: int) -> ExplorationWindows:
    return ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), count,
                              step_transforms=[EncodeInstruction(encoder())])


def make_env(seed: int = 0, **kwargs):
    env = _toy_env.ToyReachEnv(size=SIZE, horizon=200, terminate_on_success=False, **kwargs)
    env.set_seed(seed)
    return env


class Evaluation:
    """Success when the world model fits the held-out windows; remembers every scene it measured."""

    def __init__(self, model, heldout):
        self.model, self.heldout, self.calls = model, heldout, []

    def __call__(self, task, scene, seed):
        self.calls.append((task, scene.values, seed))
        loss = observation_loss(WorldAgenLoss(self.model), self.heldout)
        return {"success": float(loss < 0.02), "success_low": 0.0, "success_high": 1.0, "episodes": 1,
                "chain_length": 0.0}


#: a fault of the toy env, by name: its keyword arguments for an env seeded ``seed``
FAULTS = {
    "nan_state": lambda seed: {"nan_seeds": [seed], "nan_step": 3},
    "mujoco_warning": lambda seed: {"warn_seeds": [seed], "nan_step": 3},
    "crash": lambda seed: {"crash_seeds": [seed]},
}


def make_parts(fault: str | None = None, parallel: bool = False) -> TTTParts:
    """The model (seeded), its held-out windows and the factories.

    Args:
        fault: a :data:`FAULTS` name for the last exploration env of every scene (the others are sound).
        parallel: explore in a ``ParallelEnv`` (else a ``SerialEnv``).
    """
    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=SIZE, instruction_dim=encoder().dim, **SMALL)).eval()
    env = make_env(seed=123)
    torch.manual_seed(123)
    heldout = windows(4)(env.rollout(40, break_when_any_done=False).unsqueeze(0))
    env.close()

    def explore_env(task, scene, seed, count):
        # the toy env has no physics to shift: the scene moves its exploration seeds, so that scenes differ
        first = 1000 * seed + round(100 * sum(scene.values.values()))
        factories = [functools.partial(make_env, seed=first + k) for k in range(count)]
        if fault is not None:
            last = first + count - 1
            factories[-1] = functools.partial(make_env, seed=last, **FAULTS[fault](last))
        return (ParallelEnv if parallel else SerialEnv)(count, factories), None

    return TTTParts(model=model, make_loss=WorldAgenLoss, windows=windows, explore_env=explore_env,
                    heldout=lambda task, scene, seed: heldout, evaluate=Evaluation(model, heldout),
                    tasks=["toy/Reach"])


def settings(**kw) -> TTTSettings:
    # random actions: the toy env comes with no actor; one step on every window: the mechanics
    base = dict(scenes=SCENES, explore="random", frames=24, windows=2, explorations=2, rank=8, lr=5e-3,
                heldout_episodes=1, seeds=[0], grid_frames=2, steps=1, val_fraction=0.0)
    base.update(kw)
    return TTTSettings(**base)
