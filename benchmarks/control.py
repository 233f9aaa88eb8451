"""Control rate: closed-loop env steps per second through the evaluation path, against 15-20 Hz.

Run as ``python benchmarks/control.py [--quick]``. Prints a table and writes
``benchmarks/results/control.json``.

The env and policy are what ``worldagen eval`` runs
(:func:`worldagen_rl.acting.policy_env.make_policy_env` on the default recipe:
robosuite/Lift, its two default cameras at 64 px, one env): the env step
renders both cameras, the transforms build the unit history, and the
:class:`~worldagen_rl.transforms.multistep.UnitChunkExecutor` queries the
actor at each unit (every ``m`` steps after unit 0) and replays the chunk
in between. The model is the tiny preset with random weights (the rate does
not depend on the weights) and identity state / action scaling.

Each measurement runs in a fresh process (one warm-up rollout: robosuite's
first steps compile numba code; then a timed ``env.rollout``; forward hooks
time every policy call and every actor query inside it), repeated with the
settings interleaved; the figures are medians over the repeats. Figures:

* ``closed_loop_hz``: env steps per wall second, policy included: the rate a
  robot would be controlled at, against the 15-20 Hz real robots run at
  (robosuite's Lift itself runs its controller at 20 Hz);
* ``policy_hz``: steps per second of policy time alone (the model-only rate
  at the unit clock, replay steps included);
* ``actor_ms_per_query`` and ``replan_every_step_hz`` (``1000 /
  actor_ms_per_query``): the model-only rate if it re-planned every step;
* ``env_ms_per_step``: everything else per step (physics, rendering,
  transforms, the rollout loop).

Measured with the world step off (the acting default of the benchmarks) and
on (the evaluation recipe's default, which also predicts the next frames).
One torch thread; rendering runs on Mesa's llvmpipe.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402

from benchmarks.growth import load_average  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "control.json"
#: the control rates real robot arms run their learned policies at
ROBOT_HZ = (15.0, 20.0)


class _Clock:
    """Forward pre/post hooks that add up a module's call time and count its calls."""

    def __init__(self, module: torch.nn.Module):
        self.seconds, self.calls, self._t0 = 0.0, 0, None
        self._handles = [module.register_forward_pre_hook(self._start), module.register_forward_hook(self._stop)]

    def _start(self, module, args):
        self._t0 = time.perf_counter()

    def _stop(self, module, args, output):
        self.seconds += time.perf_counter() - self._t0
        self.calls += 1

    def reset(self) -> None:
        self.seconds, self.calls = 0.0, 0

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def policy_env(world_step: bool, size: int = 64, task: str = "robosuite/Lift", seed: int = 0, **model_overrides):
    """``(env, actor, policy)`` as ``worldagen eval`` builds them, for a random tiny model."""
    from worldagen_rl.envs.registry import env_info
    from worldagen_rl.models import WorldAgen
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.acting.policy_env import make_policy_env
    from worldagen_rl.train.factory import model_config, text_encoder_for

    overrides = [f"env.name={task}", f"env.size={size}", "eval.workers=1", f"eval.world_step={str(world_step).lower()}"]
    cfg = load_recipe(None, overrides)
    info = env_info(task)
    cameras = ["image", "wrist_image"]  # the key contract's names of the env's two default cameras
    text_encoder, vocabulary = text_encoder_for(cfg.model, [info.instruction, *info.paraphrases])
    config = model_config(cfg, cameras=cameras, state_dim=info.state_dim, action_dim=info.action_dim,
                          instruction_dim=text_encoder.dim)
    if model_overrides:
        from dataclasses import replace

        config = replace(config, **model_overrides)
    torch.manual_seed(seed)
    model = WorldAgen(config).eval()
    stats = {
        "observation/state": {"min": -torch.ones(info.state_dim), "max": torch.ones(info.state_dim),
                              "mean": torch.zeros(info.state_dim), "std": torch.ones(info.state_dim)},
        "action": {"min": -torch.ones(info.action_dim), "max": torch.ones(info.action_dim),
                   "mean": torch.zeros(info.action_dim), "std": torch.ones(info.action_dim)},
    }
    policy = WorldAgenPolicy(model, stats=stats, vocabulary=vocabulary, text_encoder=text_encoder)
    env, actor = make_policy_env(cfg, policy, task, seed=seed)
    return env, actor, policy


def control_figures(steps: int, world_step: bool, warmup: int = 25, size: int = 64) -> dict:
    """One timed closed-loop rollout of ``steps`` env steps (after a warm-up rollout)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    env, policy, parts = policy_env(world_step, size=size)
    policy_clock, actor_clock = _Clock(policy), _Clock(policy.actor)
    try:
        with torch.no_grad():
            env.rollout(warmup, policy=policy, break_when_any_done=False)
            policy_clock.reset()
            actor_clock.reset()
            t0, c0 = time.perf_counter(), time.process_time()
            td = env.rollout(steps, policy=policy, break_when_any_done=False)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        policy_clock.remove()
        actor_clock.remove()
        env.close()
    done = int(td.numel())
    actor_ms = actor_clock.seconds / max(actor_clock.calls, 1) * 1e3
    out = {
        "task": "robosuite/Lift", "cameras": list(parts.cameras), "image_size": size, "preset": "tiny",
        "world_step": world_step, "steps": done, "actor_queries": actor_clock.calls,
        "m": parts.model.config.m, "units": parts.model.config.units,
        "wall_s": wall, "cpu_s": cpu,
        "closed_loop_hz": done / wall,
        "closed_loop_hz_per_cpu_s": done / cpu,
        "policy_ms_per_step": policy_clock.seconds / done * 1e3,
        "policy_hz": done / policy_clock.seconds,
        "actor_ms_per_query": actor_ms,
        "replan_every_step_hz": 1e3 / actor_ms,
        "env_ms_per_step": (wall - policy_clock.seconds) / done * 1e3,
    }
    out["meets_15hz"] = out["closed_loop_hz"] >= ROBOT_HZ[0]
    out["meets_20hz"] = out["closed_loop_hz"] >= ROBOT_HZ[1]
    return out


def _median_row(samples: list[dict]) -> dict:
    """Per-field medians of repeated rows (non-numeric fields from the first), the closed-loop rates kept."""
    row = {}
    for key, value in samples[0].items():
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        row[key] = statistics.median(s[key] for s in samples) if numeric else value
    row["repeats"] = len(samples)
    row["closed_loop_hz_each"] = [s["closed_loop_hz"] for s in samples]
    row["meets_15hz"] = row["closed_loop_hz"] >= ROBOT_HZ[0]
    row["meets_20hz"] = row["closed_loop_hz"] >= ROBOT_HZ[1]
    return row


def run(quick: bool = False) -> dict:
    """The closed-loop rate with the world step off and on, each rollout in a fresh process.

    ``quick``: one short rollout, world step off.
    """
    from benchmarks.memory import subprocess_json

    settings = (False,) if quick else (False, True)
    steps, warmup, repeats = (30, 10, 1) if quick else (200, 25, 3)
    results = {"threads": 1, "robot_hz": list(ROBOT_HZ), "load_average_start": load_average(), "rows": []}
    samples = {ws: [] for ws in settings}
    for _ in range(repeats):
        for world_step in settings:
            row = subprocess_json("benchmarks.control", {"steps": steps, "world_step": world_step, "warmup": warmup})
            samples[world_step].append(row)
            print("control", json.dumps(row), flush=True)
    results["rows"] = [_median_row(samples[ws]) for ws in settings]
    results["load_average_end"] = load_average()
    return results


def print_table(results: dict) -> None:
    print(f"robosuite/Lift, two 64 px cameras, tiny preset, 1 torch thread; real robots: "
          f"{results['robot_hz'][0]:.0f}-{results['robot_hz'][1]:.0f} Hz")
    print(f"{'world step':>10}{'steps':>7}{'closed-loop Hz':>16}{'per CPU-s':>11}{'env ms/step':>13}"
          f"{'policy ms/step':>16}{'policy Hz':>11}{'actor ms/query':>16}{'re-plan Hz':>12}{'>= 15 Hz':>10}")
    for r in results["rows"]:
        print(f"{str(r['world_step']):>10}{r['steps']:>7}{r['closed_loop_hz']:>16.1f}{r['closed_loop_hz_per_cpu_s']:>11.1f}"
              f"{r['env_ms_per_step']:>13.2f}{r['policy_ms_per_step']:>16.2f}{r['policy_hz']:>11.1f}"
              f"{r['actor_ms_per_query']:>16.2f}{r['replan_every_step_hz']:>12.1f}{str(r['meets_15hz']):>10}")
    print(f"load average: {results['load_average_start']} -> {results['load_average_end']}")


def _child(spec: dict) -> dict:
    torch.set_num_threads(1)
    return control_figures(spec["steps"], spec["world_step"], warmup=spec["warmup"])


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv, child=_child)

if __name__ == "__main__":
    raise SystemExit(main())
