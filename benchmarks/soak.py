"""Soak: 500 evaluation episodes in one process, resident memory sampled every 50; does it grow?

A tiny WorldAgen is trained for a few steps on a few FetchReach expert
episodes (``collect_demos`` and ``worldagen pretrain`` in a temporary
run folder), then acts through the real evaluation path: ``load_policy`` ->
``make_policy_env`` (state scaling, instruction encoding, unit history, the
chunk executor, the physics guard) -> one ``rollout_episodes`` collector run
of all the episodes. Every ``sample_every`` finished episodes the garbage
collector runs and the process's resident set size (RSS) is read (psutil,
else ``/proc/self/statm``).

Reported: the RSS at each sample, its growth from the first sample to the
last (MB and %), the least-squares slope in MB per 100 episodes, the
residual standard deviation of that fit (the noise), and ``flat``: whether
the fitted growth over the run is within 3 residual standard deviations or
under 1% of the first sample.

Run as ``python benchmarks/soak.py [--quick]`` (quick: 60 episodes sampled
every 10). Prints a table and writes ``benchmarks/results/soak.json``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results" / "soak.json"
TASK = "gym/FetchReach"
#: a tiny model and a short horizon: the soak is about memory over many episodes, not about the policy
RECIPE = [
    f"env.name={TASK}", "env.size=32", "env.horizon=30", "data.episodes=2", "data.stop_after_success=24",
    "data.batch_size=4",
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "train.steps=3", "train.checkpoint_every=3", "train.threads=1", "logger.backend=",
    "eval.workers=1", "eval.videos=0",
]


def rss_mb() -> float:
    """This process's resident set size in MB."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def growth(episodes: list[int], rss: list[float]) -> dict:
    """Growth of the RSS samples from the first to the last, and a least-squares line through them.

    Examples:
        >>> g = growth([50, 100, 150], [100.0, 101.0, 102.0])
        >>> g["growth_mb"], g["growth_pct"], g["slope_mb_per_100"], g["flat"]
        (2.0, 2.0, 2.0, False)
    """
    x, y = np.asarray(episodes, dtype=float), np.asarray(rss, dtype=float)
    slope, intercept = np.polyfit(x, y, 1) if len(x) > 1 else (0.0, float(y[0]))
    residual = y - (slope * x + intercept)
    noise = float(np.sqrt((residual**2).sum() / max(1, len(x) - 2)))
    fitted = float(slope * (x[-1] - x[0]))
    return {
        "growth_mb": round(float(y[-1] - y[0]), 2),
        "growth_pct": round(float(100 * (y[-1] - y[0]) / y[0]), 2),
        "slope_mb_per_100": round(float(100 * slope), 3),
        "fitted_growth_mb": round(fitted, 2),
        "residual_std_mb": round(noise, 3),
        "flat": bool(abs(fitted) <= max(3 * noise, 0.01 * y[0])),
    }


def run(quick: bool = False) -> dict:
    """Run the soak; ``quick``: 60 episodes sampled every 10 (a smoke test)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from worldagen_rl.recipe import eval_seed, load_recipe
    from worldagen_rl.acting.rollout import rollout_episodes
    from worldagen_rl.acting.policy_env import load_policy, make_policy_env
    from worldagen_rl.data.collect import collect_demos
    from worldagen_rl.train.pretrain import pretrain

    episodes, every = (60, 10) if quick else (500, 50)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    samples: list[tuple[int, float]] = []
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        cfg = load_recipe(None, [f"out_dir={tmp}/run", f"data.store={tmp}/demos", *RECIPE])
        t0 = time.perf_counter()
        # the expert solves FetchReach in a few steps: stop_after_success records on after it, so that windows fit
        collect_demos(TASK, cfg.data.store, cfg.data.episodes, size=cfg.env.size, max_steps=cfg.env.horizon,
                      stop_after_success=cfg.data.stop_after_success, progress=False)
        pretrain(cfg, progress=False)
        env, policy = make_policy_env(cfg, load_policy(cfg), TASK, seed=eval_seed(cfg))
        setup_s = time.perf_counter() - t0

        next_at = [every]

        def sample(done: int) -> None:  # after each collector batch: episodes finished so far
            if done >= next_at[0]:
                gc.collect()
                samples.append((done, rss_mb()))
                next_at[0] = (done // every + 1) * every

        gc.collect()
        rss_start = rss_mb()
        t0 = time.perf_counter()
        try:
            results, _, _ = rollout_episodes(env, policy, episodes, progress=False, desc="soak", on_episodes=sample)
        finally:
            env.close(raise_if_closed=False)
        seconds = time.perf_counter() - t0
    torch.set_num_threads(threads)
    steps = sum(r.length for r in results)
    out = {
        "quick": quick,
        "task": TASK,
        "episodes": len(results),
        "steps": steps,
        "sample_every": every,
        "rss_before_mb": round(rss_start, 1),
        "rss_mb": {str(e): round(m, 1) for e, m in samples},
        **growth([e for e, _ in samples], [m for _, m in samples]),
        "unstable_episodes": sum(r.unstable for r in results),
        "steps_per_s": round(steps / seconds, 1),
        "seconds": round(seconds, 1),
        "setup_s": round(setup_s, 1),
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }
    from worldagen_rl.acting.metrics import markdown_table

    print(markdown_table([{"episodes": e, "RSS MB": f"{m:.1f}", "vs first": f"{m - samples[0][1]:+.1f}"}
                          for e, m in samples]))
    print(f"\ngrowth {out['growth_mb']:+.2f} MB ({out['growth_pct']:+.2f}%) from episode {samples[0][0]} to "
          f"{samples[-1][0]}; slope {out['slope_mb_per_100']:+.3f} MB / 100 episodes, noise "
          f"{out['residual_std_mb']:.3f} MB: {'flat' if out['flat'] else 'GROWING'}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="60 episodes sampled every 10 (a smoke test)")
    run(quick=parser.parse_args().quick)
