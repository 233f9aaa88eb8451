"""Trajectory-unit throughput: units/s cut from the store as training samples them.

Run as ``python benchmarks/units.py [--quick]``. Prints a table and writes
``benchmarks/results/units.json``.

Setting (issue 4): n=1, m=5, N=3 (T = 16), two 64 px cameras, B=64 windows
per batch, a synthetic store of 100 episodes x 40 steps read through
:meth:`~worldagen_rl.data.store.TrajectoryStore.window_buffer` (TorchRL
``SliceSampler`` with random starts). Windows carry ``"step_count"``, so they
are :func:`~worldagen_rl.transforms.units.window_length` = 20 steps long
(N units from the first unit boundary at or after any start).

Rows, measured in the same process in turns (a block of batches of each row,
then the next block), so every row sees the same machine load:

* ``store + units``: sampling and ``TrajectoryUnits`` alone;
* ``store + training chain``: sampling and the chain training uses
  (``action_scaling`` forward-only, ``StateNormalization``, ``TrajectoryUnits``),
  with and without prefetching threads (the prefetching row runs blocks of
  20 batches: its 4-batch queue, refilled while the other rows run, can
  inflate its rate by at most a fifth);
* ``sampling only``: the same sampler without a transform (windows/s x N),
  so ``store + units`` over it is the share of time the transform adds;
* ``transform only``: ``TrajectoryUnits`` on a batch already in memory;
* ``python loop``: Algorithm 1 written as loops over rows and units on the
  same batch (checked equal to the transform's output), for the speed-up of
  the gather implementation.

Each row's ``over_training`` is its rate over the units/s that a real
optimiser step at the quickstart's settings consumes, measured first in the
same run (:func:`benchmarks.model.training_consumption`); the target is at
least 5x for the training chain without prefetching.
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

import torch
from tensordict import TensorDict
from torchrl.envs import Compose

from worldagen_rl.data.store import TrajectoryStore
from worldagen_rl.keys import CAMERA_KEYS, IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, WRIST_IMAGE_KEY
from worldagen_rl.transforms import StateNormalization, TrajectoryUnits, action_scaling, window_length

RESULTS = Path(__file__).resolve().parent / "results" / "units.json"
N_OBS, M_ACT, N_UNITS, BATCH, SIZE = 1, 5, 3, 64, 64
#: how many times the training step's consumption the training chain must deliver (issue 25)
TARGET_OVER_TRAINING = 5.0


def synthetic_store(path: Path, episodes: int, length: int, size: int = SIZE) -> TrajectoryStore:
    store = TrajectoryStore.create(path, env="bench/Synthetic", cameras=["image", "wrist_image"], image_size=size)
    g = torch.Generator().manual_seed(0)
    for k in range(episodes):
        ep = TensorDict({
            IMAGE_KEY: torch.randint(0, 256, (length, 3, size, size), dtype=torch.uint8, generator=g),
            WRIST_IMAGE_KEY: torch.randint(0, 256, (length, 3, size, size), dtype=torch.uint8, generator=g),
            STATE_KEY: torch.randn(length, 7, generator=g),
            "action": torch.rand(length, 7, generator=g) * 2 - 1,
        }, [length])
        ep.set_non_tensor(INSTRUCTION_KEY, f"task {k % 4}")
        store.add_episode(ep, seed=k)
    store.close()
    return TrajectoryStore.open(path)


def loop_units(window: TensorDict, n: int, m: int, N: int) -> dict:
    """Algorithm 1 with Python loops over rows and units (the reference the gather replaces)."""
    B = window.shape[0]
    steps = window["step_count"][..., 0]
    cams = [c for c, k in CAMERA_KEYS.items() if k in window.keys(True, True)]
    out = {("observation", c): [] for c in cams}
    out.update({("target", c): [] for c in cams})
    out[("observation", "state")], out["action"], out["action_is_pad"] = [], [], []

    def start(j):
        return 0 if j == 0 else n + (j - 1) * m

    def obs(j):
        length = n if j == 0 else m
        return [start(j) + (k * length) // n for k in range(n)]

    for b in range(B):
        t0 = int(steps[b, 0])
        j0 = 0
        while t0 > 0 and start(j0) < t0:
            j0 += 1
        for i in range(N):
            j = j0 + i
            o = [s - t0 for s in obs(j)]
            tg = [s - t0 for s in obs(j + 1)]
            for c in cams:
                out[("observation", c)].append(window[b][CAMERA_KEYS[c]][o])
                out[("target", c)].append(window[b][CAMERA_KEYS[c]][tg])
            out[("observation", "state")].append(window[b][STATE_KEY][o])
            length = n if j == 0 else m
            action = torch.zeros(m, window["action"].shape[-1])
            action[:length] = window[b]["action"][start(j) - t0: start(j) - t0 + length]
            out["action"].append(action)
            out["action_is_pad"].append(torch.arange(m) >= length)
    return {k: torch.stack(v).view(B, N, *v[0].shape) for k, v in out.items()}


def _interleaved(fns: dict, calls: dict, blocks: int, per_call: int) -> dict:
    """Units/s of each function, timed in turns (block after block) so all see the same machine load."""
    for fn in fns.values():
        fn()
    rates = {name: [] for name in fns}
    for _ in range(blocks):
        for name, fn in fns.items():
            t = time.perf_counter()
            for _ in range(calls[name]):
                fn()
            rates[name].append(calls[name] * per_call / (time.perf_counter() - t))
    return {name: (statistics.median(r), min(r)) for name, r in rates.items()}


def run(quick: bool = False) -> dict:
    """Measure and save the figures; ``quick`` shrinks every run (a smoke test)."""
    root = Path(tempfile.mkdtemp(prefix="units_bench_"))
    n, m, N, B = N_OBS, M_ACT, N_UNITS, BATCH
    L = window_length(n, m, N)
    episodes, length = (20, 40) if quick else (100, 40)
    blocks, batches = (3, 3) if quick else (7, 10)
    units_per_batch = B * N
    from benchmarks.model import training_consumption

    training = training_consumption(quick)
    training_rate = training["units_per_s"]
    results: dict = {
        "quick": quick, "n": n, "m": m, "num_units": N, "T": n + N * m, "slice_len": L, "batch_size": B,
        "image_size": SIZE, "cameras": 2, "episodes": episodes, "episode_length": length,
        "training": training,
    }
    rows = []
    try:
        store = synthetic_store(root / "synthetic", episodes, length)
        units = TrajectoryUnits(n, m, N)
        chain = Compose(action_scaling(store, in_keys_inv=[]), StateNormalization.from_stats(store), TrajectoryUnits(n, m, N))
        gen = torch.Generator().manual_seed(0)
        window = store.window_buffer(L, B, generator=gen).sample()
        reference = loop_units(window, n, m, N)
        cut = units(window)["unit"]
        for key, value in reference.items():
            if not torch.equal(cut[key], value):
                raise AssertionError(f"loop reference and TrajectoryUnits differ at {key}")
        buffers = {
            ("store + units", None): store.window_buffer(L, B, transform=units, generator=gen),
            ("store + training chain", None): store.window_buffer(L, B, transform=chain, generator=gen),
            ("store + training chain", 4): store.window_buffer(L, B, transform=chain, prefetch=4, generator=gen),
            ("sampling only (windows x N)", None): store.window_buffer(L, B, generator=gen),
        }
        fns = {key: rb.sample for key, rb in buffers.items()}
        fns[("transform only", None)] = lambda: units(window)
        fns[("python loop (reference)", None)] = lambda: loop_units(window, n, m, N)
        calls = {key: batches for key in fns}
        calls[("python loop (reference)", None)] = max(1, batches // 5)
        # prefetching threads refill their queue (4 batches) while the other rows run: blocks
        # of 5x the queue bound that head start to a fifth of a block
        calls[("store + training chain", 4)] = 20
        measured = _interleaved(fns, calls, blocks, units_per_batch)
        for (name, prefetch), (rate, low) in measured.items():
            rows.append({"row": name, "prefetch": prefetch, "units_per_s": round(rate, 1), "min_units_per_s": round(low, 1)})
        results["gather_over_loop"] = round(
            measured[("transform only", None)][0] / measured[("python loop (reference)", None)][0], 1
        )
        results["training_chain_over_sampling"] = round(
            measured[("store + training chain", None)][0] / measured[("sampling only (windows x N)", None)][0], 3
        )
        store.close()
    finally:
        shutil.rmtree(root, ignore_errors=True)
    for row in rows:
        row["over_training"] = round(row["units_per_s"] / training_rate, 1)
    results["rows"] = rows
    chain = next(r for r in rows if r["row"] == "store + training chain" and r["prefetch"] is None)
    results["over_training"] = chain["over_training"]
    results[f"over_training_ge_{TARGET_OVER_TRAINING:g}"] = chain["over_training"] >= TARGET_OVER_TRAINING
    results["load_average"] = os.getloadavg()
    results["cpu_count"] = os.cpu_count()
    results["torch_threads"] = torch.get_num_threads()

    print(f"\ntrajectory units, n={n} m={m} N={N} (T={n + N * m}, slice {L}), B={B}, two {SIZE} px cameras, "
          f"{episodes} x {length} steps; the training step ({training['settings']}, batch "
          f"{training['batch_windows']}) consumes {training_rate:.0f} units/s, measured in this run")
    print(f"{'row':>30} {'prefetch':>9} {'units/s':>10} {'min':>10} {'x training':>11}")
    for r in rows:
        print(f"{r['row']:>30} {str(r['prefetch']):>9} {r['units_per_s']:>10} {r['min_units_per_s']:>10} {r['over_training']:>11}")
    print(f"gather / python loop: {results['gather_over_loop']}x; training chain / sampling only: "
          f"{results['training_chain_over_sampling']}; training chain / training: {results['over_training']}x "
          f"(target >= {TARGET_OVER_TRAINING:g}x); load average {results['load_average']}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(json.dumps(results))
    print(f"wrote {RESULTS}")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small runs (a smoke test)")
    run(quick=parser.parse_args().quick)


if __name__ == "__main__":
    main()
