"""Growth: how training and acting cost grow with history length, image size and batch size.

Run as ``python benchmarks/growth.py [--quick]``. Prints one table per axis
and writes ``benchmarks/results/growth.json`` and ``growth.png`` (cost against
each axis, as ratios to the axis' first value).

The tiny preset, one axis changed at a time from N = 3 units, 64 px, batch 16:

* history length: N = 1, 2, 3, 6 units per training window, and acting at
  history k = N - 1 (a full context);
* image size: 32, 64, 96, 128 px (both cameras);
* batch size: 8, 16, 32, 64 training windows; acting with 1, 2, 4, 8 envs
  batched in one policy call.

Training cost: one forward + backward + AdamW step of ``WorldAgenLoss`` on
random windows (wall and CPU seconds, the step's matmul FLOPs counted by
``FlopCounterMode`` on the meta device, units/s). Acting cost: one agent step
(world step off), cached (the history already in the key/value cache) and
uncached (the full forward), and the FLOPs of each. The points of one axis are
timed interleaved, repeat by repeat, so that a change in the machine's load
hits all of them alike; every figure is a median and every ratio comes from
the same run. One thread (``torch.set_num_threads(1)``): the machine is shared.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):  # run as a script: make ``benchmarks`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402

from benchmarks.model import _history, _meta_step_flops, _step_fn  # noqa: E402
from worldagen_rl.models import WorldAgen, preset  # noqa: E402
from worldagen_rl.objectives import WorldAgenLoss  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "growth.json"

#: the point every axis starts from
BASE = {"units": 3, "image_size": 64, "batch": 16}
AXES = {"units": (1, 2, 3, 6), "image_size": (32, 64, 96, 128), "batch": (8, 16, 32, 64), "envs": (1, 2, 4, 8)}
QUICK_BASE = {"units": 2, "image_size": 32, "batch": 4}
QUICK_AXES = {"units": (1, 2), "image_size": (32, 64), "batch": (2, 4), "envs": (1, 2)}


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def interleaved(fns: dict, repeats: int, warmup: int = 1) -> dict:
    """Median wall and CPU seconds of each callable, timed round-robin.

    Examples:
        >>> out = interleaved({"noop": lambda: None}, repeats=3)
        >>> sorted(out["noop"])
        ['cpu_s', 's']
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for label, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[label].append(time.perf_counter() - t0)
            cpu[label].append(time.process_time() - c0)
    return {k: {"s": statistics.median(wall[k]), "cpu_s": statistics.median(cpu[k])} for k in fns}


def count_flops(fn) -> int:
    """FLOPs of the matmul-like ops one call of ``fn`` issues (2 per multiply-add)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def training_step(config, batch: int, device: str = "cpu"):
    """A callable running one training step of a fresh ``config`` model on random windows."""
    torch.manual_seed(0)
    model = WorldAgen(config).to(device).train()
    loss = WorldAgenLoss(model)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    return _step_fn(model, loss, optimizer, model.dummy_input(batch=batch).to(device))


def agent_steps(config, envs: int = 1) -> dict:
    """``{"cached": fn, "uncached": fn}``: one agent step for ``envs`` envs at history ``units - 1``.

    The cached step starts from the same cache every call (the history's
    keys/values, built once); a check after timing makes sure it was served
    from the cache and that both give the same chunk.
    """
    torch.manual_seed(0)
    model = WorldAgen(config).eval()
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    td = _history(model, cached, config.units - 1, batch=envs)
    saved = dict(cached._entries)

    def run_cached():
        cached._entries = dict(saved)
        return cached(td.clone())["vla_action", "chunk"]

    def run_uncached():
        return uncached(td.clone())["vla_action", "chunk"]

    def check() -> float:
        before = cached.stats["cached"]
        a = run_cached()
        if cached.stats["cached"] != before + envs:
            raise RuntimeError("the timed cached step was not served from the cache")
        return float((a - run_uncached()).abs().max())

    return {"cached": run_cached, "uncached": run_uncached, "check": check}


def _ratios(rows: list[dict], keys: tuple[str, ...]) -> None:
    for key in keys:
        first = rows[0][key]
        for row in rows:
            row[f"{key}_ratio"] = row[key] / first


def axis_figures(axis: str, values, base: dict, train_repeats: int, act_repeats: int) -> list[dict]:
    """Training and acting cost at each value of ``axis`` (the others at ``base``), timed interleaved."""
    points = []
    for value in values:
        point = dict(base, **{axis: value})
        config = preset("tiny", units=point["units"], image_size=point["image_size"])
        points.append((point, config))
    rows = []
    if axis != "envs":
        train = interleaved({i: training_step(c, p["batch"]) for i, (p, c) in enumerate(points)}, train_repeats)
        for i, (point, config) in enumerate(points):
            t = train[i]
            rows.append({
                axis: point[axis], "units": point["units"], "image_size": point["image_size"],
                "batch": point["batch"], "train_step_s": t["s"], "train_step_cpu_s": t["cpu_s"],
                "train_flops": _meta_step_flops(config, point["batch"]),
                "units_per_s": point["batch"] * point["units"] / t["s"],
                "units_per_cpu_s": point["batch"] * point["units"] / t["cpu_s"],
            })
        _ratios(rows, ("train_step_s", "train_flops", "units_per_s"))
    if axis == "batch":
        return rows  # acting batches envs, not training windows: the "envs" axis
    acting = {}
    for i, (point, config) in enumerate(points):
        fns = agent_steps(config, envs=point.get("envs", 1))
        acting[i] = fns
    timed = interleaved({(i, kind): acting[i][kind] for i in acting for kind in ("cached", "uncached")}, act_repeats)
    for i, (point, config) in enumerate(points):
        envs = point.get("envs", 1)
        act = {
            "k": config.units - 1, "envs": envs,
            "cached_ms": timed[i, "cached"]["s"] * 1e3, "uncached_ms": timed[i, "uncached"]["s"] * 1e3,
            "cached_cpu_ms": timed[i, "cached"]["cpu_s"] * 1e3, "uncached_cpu_ms": timed[i, "uncached"]["cpu_s"] * 1e3,
            "cached_flops": count_flops(acting[i]["cached"]), "uncached_flops": count_flops(acting[i]["uncached"]),
            "max_action_diff": acting[i]["check"](),
        }
        act["speedup"] = act["uncached_ms"] / act["cached_ms"]
        act["cached_ms_per_env"] = act["cached_ms"] / envs
        if axis == "envs":
            rows.append({axis: point[axis], "units": point["units"], "image_size": point["image_size"], **act})
        else:
            rows[i].update(act)
    _ratios(rows, ("cached_ms", "uncached_ms", "cached_flops", "uncached_flops"))
    return rows


def run(quick: bool = False) -> dict:
    """Every axis; ``quick`` runs two small points per axis with few repeats."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    base, axes = (QUICK_BASE, QUICK_AXES) if quick else (BASE, AXES)
    train_repeats, act_repeats = (2, 3) if quick else (5, 25)
    results = {"preset": "tiny", "threads": 1, "base": base, "load_average_start": load_average()}
    try:
        for axis, values in axes.items():
            t0 = time.perf_counter()
            results[axis] = axis_figures(axis, values, base, train_repeats, act_repeats)
            print(f"growth {axis}: {time.perf_counter() - t0:.0f} s", flush=True)
    finally:
        torch.set_num_threads(threads)
    results["load_average_end"] = load_average()
    return results


def print_table(results: dict) -> None:
    for axis, label in (("units", "history N"), ("image_size", "image px")):
        print(f"\n{label:>10}{'train s':>9}{'x':>6}{'GFLOP':>8}{'x':>6}{'units/s':>9}"
              f"{'k':>3}{'cached ms':>11}{'x':>6}{'uncached ms':>13}{'x':>6}{'speed-up':>10}")
        for r in results[axis]:
            print(f"{r[axis]:>10}{r['train_step_s']:>9.3f}{r['train_step_s_ratio']:>6.2f}{r['train_flops'] / 1e9:>8.2f}"
                  f"{r['train_flops_ratio']:>6.2f}{r['units_per_s']:>9.1f}{r['k']:>3}{r['cached_ms']:>11.2f}"
                  f"{r['cached_ms_ratio']:>6.2f}{r['uncached_ms']:>13.2f}{r['uncached_ms_ratio']:>6.2f}{r['speedup']:>10.2f}")
    print(f"\n{'batch':>10}{'train s':>9}{'x':>6}{'GFLOP':>8}{'x':>6}{'units/s':>9}{'units/CPU-s':>13}")
    for r in results["batch"]:
        print(f"{r['batch']:>10}{r['train_step_s']:>9.3f}{r['train_step_s_ratio']:>6.2f}{r['train_flops'] / 1e9:>8.2f}"
              f"{r['train_flops_ratio']:>6.2f}{r['units_per_s']:>9.1f}{r['units_per_cpu_s']:>13.1f}")
    print(f"\n{'envs':>10}{'k':>3}{'cached ms':>11}{'x':>6}{'ms/env':>8}{'uncached ms':>13}{'x':>6}{'speed-up':>10}")
    for r in results["envs"]:
        print(f"{r['envs']:>10}{r['k']:>3}{r['cached_ms']:>11.2f}{r['cached_ms_ratio']:>6.2f}{r['cached_ms_per_env']:>8.2f}"
              f"{r['uncached_ms']:>13.2f}{r['uncached_ms_ratio']:>6.2f}{r['speedup']:>10.2f}")
    print(f"\nload average: {results['load_average_start']} -> {results['load_average_end']}")


def plot(results: dict, path: str | Path) -> Path:
    """Cost ratios against each axis (log-log), one panel per axis; returns the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("units", "history length N (units)"), ("image_size", "image side (px)"),
              ("batch", "training batch (windows)"), ("envs", "acting batch (envs)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.4))
    series = (("train_step_s_ratio", "train step time"), ("train_flops_ratio", "train FLOPs"),
              ("cached_ms_ratio", "cached agent step"), ("uncached_ms_ratio", "uncached agent step"),
              ("cached_flops_ratio", "cached FLOPs"), ("uncached_flops_ratio", "uncached FLOPs"))
    for ax, (axis, label) in zip(axes, panels):
        rows = results[axis]
        x = [r[axis] for r in rows]
        for i, (key, name) in enumerate(series):
            if key in rows[0]:
                ax.plot(x, [r[key] for r in rows], marker="o", label=name, color=f"C{i}",
                        linestyle="--" if "flops" in key else "-")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log", base=2)
        ax.set_xlabel(label)
        ax.set_ylabel("cost / cost at the first point")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"tiny preset, 1 thread; load {results['load_average_start']}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv,
                      extra_output=lambda results, path: plot(results, path.with_suffix(".png")))

if __name__ == "__main__":
    raise SystemExit(main())
