"""Success of the scripted experts on seeds never used while writing them.

Each task runs ``episodes`` episodes through the real env (``make_env(name,
cameras=())``: no rendering, the env's own horizon, ending on success) on
seeds ``10_000 + k`` (the experts were written on seeds below 300), with the
expert acting through :class:`~worldagen_rl.envs.experts.ExpertPolicy`.
Success is the env's ``success`` flag (for the PickPlace chain: all four
objects in their bins). Prints a table and writes
``benchmarks/results/experts.json``; a run restricted to some tasks updates
their rows and keeps the others.

Run: ``python benchmarks/experts.py [--quick] [--tasks robosuite/Lift ...]
[--episodes 50] [--noise 0.0]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from worldagen_rl.envs import make_env
from worldagen_rl.envs.experts import ExpertPolicy, list_experts
from worldagen_rl.keys import SUBTASKS_DONE_KEY, SUCCESS_KEY

RESULTS = Path(__file__).parent / "results" / "experts.json"
SEED_BASE = 10_000


def run_task(name: str, episodes: int, noise: float = 0.0, seed_base: int = SEED_BASE, verbose: bool = False) -> dict:
    """Roll the expert of ``name`` out for ``episodes`` seeded episodes; success and timing."""
    env = make_env(name, cameras=())
    policy = ExpertPolicy(env, name, seed=seed_base, noise_std=noise)
    successes, lengths, subtasks, failed_seeds = [], [], [], []
    steps, seconds = 0, 0.0
    for k in range(episodes):
        seed = seed_base + k
        env.set_seed(seed)
        policy.reset()
        start = time.perf_counter()
        td = env.rollout(100_000, policy, break_when_any_done=True)
        seconds += time.perf_counter() - start
        ok = bool(td["next", SUCCESS_KEY].any())
        successes.append(ok)
        lengths.append(td.shape[0])
        steps += td.shape[0]
        if ("next", SUBTASKS_DONE_KEY) in td.keys(True):
            subtasks.append(int(td["next", SUBTASKS_DONE_KEY].max()))
        if not ok:
            failed_seeds.append(seed)
        if verbose:
            print(f"  {name} seed {seed}: {'ok' if ok else 'FAILED'} in {td.shape[0]} steps", flush=True)
    env.close()
    row = {
        "episodes": episodes,
        "success": float(np.mean(successes)),
        "successes": int(np.sum(successes)),
        "mean_length": float(np.mean(lengths)),
        "steps_per_s": steps / max(seconds, 1e-9),
        "seeds": [seed_base, seed_base + episodes - 1],
        "failed_seeds": failed_seeds,
        "noise_std": noise,
        "env": "make_env (worldagen_rl envs, no cameras)",
    }
    if subtasks:
        row["mean_subtasks_done"] = float(np.mean(subtasks))
    return row


def run(
    quick: bool = False,
    tasks: list[str] | None = None,
    episodes: int | None = None,
    noise: float = 0.0,
    verbose: bool = False,
) -> dict:
    """Success, mean episode length and steps/s of every expert.

    Args:
        quick: 5 episodes per task instead of 50.
        tasks: registry names to run; every expert when ``None``.
        episodes: episodes per task (overrides ``quick``).
        noise: std of the execution noise added to the expert's actions.
        verbose: print every episode's outcome.

    Returns:
        ``{task: row}``, each row with ``success``, ``mean_length``, ``steps_per_s``, ...
    """
    torch.set_num_threads(1)
    n = episodes if episodes is not None else (5 if quick else 50)
    results = {}
    for name in tasks or list_experts():
        results[name] = run_task(name, n, noise, verbose=verbose)
        print(_table({name: results[name]}, header=not results or len(results) == 1), flush=True)
    return results


def _table(results: dict, header: bool = True) -> str:
    lines = []
    if header:
        lines.append(f"{'task':<28} {'success':>9} {'episodes':>9} {'mean len':>9} {'steps/s':>8}")
    for name, r in results.items():
        lines.append(
            f"{name:<28} {r['success']:>8.0%} {r['episodes']:>9d} {r['mean_length']:>9.1f} {r['steps_per_s']:>8.0f}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 episodes per task")
    parser.add_argument("--tasks", nargs="*", default=None, help="registry names (default: all experts)")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--noise", type=float, default=0.0, help="execution noise std")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--verbose", action="store_true", help="print every episode")
    args = parser.parse_args()
    results = run(args.quick, args.tasks, args.episodes, args.noise, args.verbose)
    merged = json.loads(args.out.read_text()) if args.out.exists() else {}
    merged.update(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(merged, indent=2) + "\n")
    print()
    print(_table(merged))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
