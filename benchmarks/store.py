"""Trajectory store figures: collection steps/s (1 vs 2 workers) and window sampling throughput.

Run as ``python benchmarks/store.py [--quick]``. Prints a table and writes
``benchmarks/results/store.json``.

* Collection: :func:`~worldagen_rl.data.collect.collect_demos` on
  ``robosuite/Lift`` with its two 64 px cameras rendered, the scripted expert
  labelling every step and every kept episode written to the store; steps/s
  counts every env step over the wall time after the envs are up. 1 and 2
  workers run one after the other in the same process, so their ratio is
  measured under the same machine load; so is a bare loop of the same env and
  expert (no noise, no checks, no store), which shows what collection itself costs.
* Window sampling: a store of synthetic episodes (two 64 px cameras, state,
  action, instruction) read through
  :meth:`~worldagen_rl.data.store.TrajectoryStore.window_buffer` with ``T = 16``
  and 32 windows per batch; the figure is the median over blocks of batches, with
  and without prefetching threads, against the windows/s that a real optimiser
  step at the quickstart's settings consumes, measured in the same run
  (:func:`benchmarks.model.training_consumption`; issue 3: sampling must be far
  above it, issue 25: at least 5x).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from worldagen_rl.data.collect import collect_demos  # noqa: E402
from worldagen_rl.data.store import TrajectoryStore  # noqa: E402
from worldagen_rl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, WRIST_IMAGE_KEY  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "store.json"
#: how many times the training step's consumption the plain sampler must deliver (issue 25)
TARGET_OVER_TRAINING = 5.0


def bench_collection(root: Path, workers: int, episodes: int) -> dict:
    report = collect_demos("robosuite/Lift", root / f"lift_w{workers}", episodes, workers=workers, size=64,
                           seed=1000, progress=False)
    return {
        "workers": workers,
        "episodes": report.episodes_in_store,
        "attempts": report.attempts,
        "successes": report.successes,
        "steps": report.steps,
        "startup_s": round(report.startup_seconds, 2),
        "rolling_s": round(report.seconds - report.startup_seconds, 2),
        "steps_per_s": round(report.steps_per_second, 2),
    }


def bench_bare_loop(steps: int) -> float:
    """Steps/s of the same env + expert without collect_demos around it (no noise, no store)."""
    from torchrl.envs import SerialEnv
    from torchrl.envs.utils import step_mdp

    from worldagen_rl.data.collect import _WorkerEnv
    from worldagen_rl.envs.experts import EXPERT_ACTION_KEY

    env = SerialEnv(1, [_WorkerEnv("robosuite/Lift", None, {"size": 64, "terminate_on_success": False},
                                   {"base": 1000})])
    try:
        td = env.reset()
        start = time.perf_counter()
        for _ in range(steps):
            td.set("action", td.get(EXPERT_ACTION_KEY))
            td = step_mdp(env.step(td), exclude_action=False)
            if td.get("done").any():
                td = env.reset()
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def synthetic_store(path: Path, episodes: int, length: int, size: int = 64) -> tuple[TrajectoryStore, float]:
    store = TrajectoryStore.create(path, env="bench/Synthetic", cameras=["image", "wrist_image"], image_size=size)
    g = torch.Generator().manual_seed(0)
    write = []
    for k in range(episodes):
        ep = TensorDict({
            IMAGE_KEY: torch.randint(0, 256, (length, 3, size, size), dtype=torch.uint8, generator=g),
            WRIST_IMAGE_KEY: torch.randint(0, 256, (length, 3, size, size), dtype=torch.uint8, generator=g),
            STATE_KEY: torch.randn(length, 7, generator=g),
            "action": torch.rand(length, 7, generator=g) * 2 - 1,
            "reward": torch.zeros(length, 1),
            "success": torch.zeros(length, 1, dtype=torch.bool),
        }, [length])
        ep.set_non_tensor(INSTRUCTION_KEY, f"task {k % 4}")
        t = time.perf_counter()
        store.add_episode(ep, seed=k)
        write.append(time.perf_counter() - t)
    store.close()
    return TrajectoryStore.open(path), statistics.median(write)


def bench_windows(store: TrajectoryStore, *, slice_len: int, batch_size: int, prefetch, blocks: int, per_block: int,
                  keys=None) -> dict:
    rb = store.window_buffer(slice_len, batch_size, prefetch=prefetch, keys=keys,
                             generator=torch.Generator().manual_seed(0))
    for _ in range(3):
        rb.sample()
    rates = []
    for _ in range(blocks):
        t = time.perf_counter()
        for _ in range(per_block):
            rb.sample()
        rates.append(per_block * batch_size / (time.perf_counter() - t))
    return {
        "slice_len": slice_len,
        "batch_size": batch_size,
        "prefetch": prefetch,
        "keys": "all" if keys is None else [str(k) for k in keys],
        "windows_per_s": round(statistics.median(rates), 1),
        "min_windows_per_s": round(min(rates), 1),
    }


def run(quick: bool = False) -> dict:
    """Measure and save the figures; ``quick`` shrinks every run (a smoke test)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the training loop reads windows: one thread beside the model
    root = Path(tempfile.mkdtemp(prefix="store_bench_"))
    results: dict = {"quick": quick}
    try:
        from benchmarks.model import training_consumption

        torch.set_num_threads(threads)  # the training step at the threads pretraining uses
        training = training_consumption(quick)
        results["training"] = training
        training_rate = training["windows_per_s"]
        torch.set_num_threads(1)
        episodes = 2 if quick else 6
        collection = [bench_collection(root, 1, episodes), bench_collection(root, 2, episodes)]
        results["collection"] = collection
        results["collection_ratio_2_over_1"] = round(collection[1]["steps_per_s"] / collection[0]["steps_per_s"], 3)
        bare = bench_bare_loop(40 if quick else 150)
        torch.set_num_threads(1)
        results["bare_env_expert_steps_per_s"] = round(bare, 2)
        results["collect_over_bare_1_worker"] = round(collection[0]["steps_per_s"] / bare, 3)

        n, T = (12, 100) if quick else (60, 150)
        store, write_s = synthetic_store(root / "synthetic", n, T)
        mb = sum(f.stat().st_size for f in (root / "synthetic").rglob("*.memmap")) / 2**20
        results["synthetic_store"] = {"episodes": n, "steps": n * T, "megabytes": round(mb, 1),
                                      "median_add_episode_s": round(write_s, 4),
                                      "write_mb_per_s": round(mb / n / write_s, 1)}
        blocks, per_block = (3, 5) if quick else (7, 20)
        windows = [
            bench_windows(store, slice_len=16, batch_size=32, prefetch=None, blocks=blocks, per_block=per_block),
            bench_windows(store, slice_len=16, batch_size=32, prefetch=4, blocks=blocks, per_block=per_block),
            bench_windows(store, slice_len=16, batch_size=32, prefetch=None, blocks=blocks, per_block=per_block,
                          keys=[IMAGE_KEY, STATE_KEY, "action"]),
        ]
        for row in windows:
            row["over_training"] = round(row["windows_per_s"] / training_rate, 1)
        results["windows"] = windows
        results["over_training"] = windows[0]["over_training"]  # the plain sampler, every key
        results[f"over_training_ge_{TARGET_OVER_TRAINING:g}"] = windows[0]["over_training"] >= TARGET_OVER_TRAINING
        lift = TrajectoryStore.open(root / "lift_w1")
        if max(lift.episode_lengths) >= 16:
            row = bench_windows(lift, slice_len=16, batch_size=32, prefetch=None, blocks=blocks, per_block=per_block)
            row["store"] = "robosuite/Lift (collected above)"
            row["over_training"] = round(row["windows_per_s"] / training_rate, 1)
            results["windows_lift"] = row
        results["torch_threads"] = torch.get_num_threads()
    finally:
        shutil.rmtree(root, ignore_errors=True)
        torch.set_num_threads(threads)
    results["load_average"] = os.getloadavg()
    results["cpu_count"] = os.cpu_count()

    print("\ncollection, robosuite/Lift, two 64 px cameras, expert + store writes")
    print(f"{'workers':>8} {'episodes':>9} {'steps':>7} {'startup s':>10} {'steps/s':>9}")
    for row in collection:
        print(f"{row['workers']:>8} {row['episodes']:>9} {row['steps']:>7} {row['startup_s']:>10} {row['steps_per_s']:>9}")
    print(f"ratio 2 workers / 1 worker: {results['collection_ratio_2_over_1']}")
    print(f"bare env + expert loop (1 env, no store): {results['bare_env_expert_steps_per_s']} steps/s; "
          f"collect_demos / bare: {results['collect_over_bare_1_worker']}")
    s = results["synthetic_store"]
    print(f"\nsynthetic store: {s['episodes']} episodes, {s['steps']} steps, {s['megabytes']} MB, "
          f"add_episode {s['median_add_episode_s']} s ({s['write_mb_per_s']} MB/s)")
    t = results["training"]
    print(f"\nwindow sampling (T=16, B=32, 64 px); the training step ({t['settings']}, batch {t['batch_windows']}, "
          f"{t['threads']} threads) consumes {t['windows_per_s']:.1f} windows/s, measured in this run")
    print(f"{'store':>10} {'prefetch':>9} {'keys':>28} {'windows/s':>10} {'min':>8} {'x training':>11}")
    rows = [("synthetic", r) for r in windows] + ([("lift", results["windows_lift"])] if "windows_lift" in results else [])
    for name, r in rows:
        keys = "all" if r["keys"] == "all" else ",".join(k.split("'")[-2] if "'" in k else k for k in r["keys"])
        print(f"{name:>10} {str(r['prefetch']):>9} {keys:>28} {r['windows_per_s']:>10} {r['min_windows_per_s']:>8} "
              f"{r['over_training']:>11}")
    print(f"plain sampler / training: {results['over_training']}x (target >= {TARGET_OVER_TRAINING:g}x)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(f"load average {results['load_average']}, wrote {RESULTS}")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small runs (a smoke test)")
    run(quick=parser.parse_args().quick)


if __name__ == "__main__":
    main()
