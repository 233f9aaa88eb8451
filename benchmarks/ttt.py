"""TTT wall time per scene, tiny preset: exploration and one adaptation step, LoRA vs full fine-tuning.

Exploration is the paper's LIBERO setting (6 explorations x 60 frames of random actions in a shifted
Lift, two 64 px cameras), cut into 6 windows each (36 windows of 3 units); adaptation is one AdamW
step of ``loss_obs`` over all of them. Each adaptation figure is the median of 3 repeats.

Run as ``python benchmarks/ttt.py [--quick]``. Prints a table and writes ``benchmarks/results/ttt.json``.
:func:`shifted_lift` and :func:`timed_exploration` are the scene and the timed exploration that the GPU
run's ``ttt_scene`` part (``benchmarks/gpu.py``) measures too.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, SerialEnv

from worldagen_rl.envs.registry import make_env
from worldagen_rl.envs.shifts import make_shift
from worldagen_rl.models.config import tiny
from worldagen_rl.models.text import LearnedTextEncoder
from worldagen_rl.models.worldagen import WorldAgen
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.acting.metrics import markdown_table
from worldagen_rl.transforms import EncodeInstruction, TrajectoryUnits
from worldagen_rl.models import AdapterManager
from worldagen_rl.ttt import ExplorationWindows, TTTHook, WeightSnapshot, exploration_collector
from worldagen_rl.ttt import exploration_policy

RESULTS = Path(__file__).resolve().parent / "results" / "ttt.json"
#: the benchmark scene's instruction (Lift's)
INSTRUCTION = "lift the red cube"


def shifted_lift(size: int, explorations: int) -> list[Callable[[], EnvBase]]:
    """The benchmark's scene: one factory per exploration of Lift with the cube's mass doubled, seeds 50000...."""
    scene = make_shift({"mass": 2.0}, seed=0)
    return [functools.partial(make_env, "robosuite/Lift", size=size, shift=scene, seed=50_000 + k)
            for k in range(explorations)]


def timed_exploration(
    env: EnvBase, frames: int, windows: int, encoder, *, device: torch.device | str = "cpu"
) -> tuple[TensorDictBase, float, float]:
    """Explore ``env`` once with uniform random actions and cut the frames into TTT windows, each timed.

    The env should be reset already (its sub-envs built before the clock starts).

    Args:
        env: the batched env (one sub-env per exploration).
        frames: frames per exploration.
        windows: windows of 3 units (n=1, m=5) cut from each exploration.
        encoder: the text encoder of the instruction (``EncodeInstruction``'s).

    Keyword Args:
        device: where the windows go (the move is part of the cut's time). Defaults to ``"cpu"``.

    Returns:
        ``(windows, explore_s, cut_s)``.
    """
    torch.manual_seed(0)
    collector = exploration_collector(env, exploration_policy("random", env.full_action_spec["action"]), frames)
    t0 = time.perf_counter()
    batch = next(iter(collector))
    explore_s = time.perf_counter() - t0
    collector.shutdown()
    cut = ExplorationWindows(TrajectoryUnits(1, 5, 3), windows, step_transforms=[EncodeInstruction(encoder)])
    t0 = time.perf_counter()
    units = cut(batch).to(device)
    cut_s = time.perf_counter() - t0
    return units, explore_s, cut_s


def run(quick: bool = False) -> dict:
    """Measure and save the figures; ``quick`` shrinks the scene (a smoke test)."""
    size, frames, explorations, windows = (32, 30, 2, 3) if quick else (64, 60, 6, 6)
    encoder = LearnedTextEncoder([INSTRUCTION])
    env = SerialEnv(explorations, shifted_lift(size, explorations))
    env.reset()  # build the sub-envs before the clock starts
    units, explore_s, cut_s = timed_exploration(env, frames, windows, encoder)
    model = WorldAgen(tiny(image_size=size, instruction_dim=encoder.dim)).eval()
    adapt = {}
    for mode in ("lora", "full"):
        times = []
        for rep in range(3):
            manager = snapshot = None
            if mode == "lora":
                manager = AdapterManager(model, rank=64)
                manager.add(f"scene{rep}", seed=rep)
            else:
                snapshot = WeightSnapshot(model.backbone)
            hook = TTTHook(model, mode=mode, adapters=manager)
            t0 = time.perf_counter()
            hook.run_steps(WorldAgenLoss(model), units, steps=1)
            times.append(time.perf_counter() - t0)
            if manager is not None:
                manager.remove_all()
            else:
                snapshot.restore()
        adapt[mode] = statistics.median(times)
    out = {
        "quick": quick, "frames": frames * explorations, "windows": int(units.shape[0]), "size": size,
        "threads": torch.get_num_threads(), "explore_s": round(explore_s, 2), "cut_s": round(cut_s, 3),
        "adapt_lora_s": round(adapt["lora"], 3), "adapt_full_s": round(adapt["full"], 3),
        "scene_s": round(explore_s + cut_s + adapt["lora"], 2), "paper_libero_scene_s": 120,
    }
    print(markdown_table([out]))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small scene (a smoke test)")
    run(quick=parser.parse_args().quick)
