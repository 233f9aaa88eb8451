"""Env steps per second: every registered env and camera setting, fast vs default render, ParallelEnv.

Run as ``python benchmarks/envs.py [--quick]``. Prints a table and writes
``benchmarks/results/envs.json``. Each figure is the median over repeated
blocks of random-action steps (after a warm-up that covers robosuite's numba
compilation), so one busy moment of a shared machine does not set it; the
fast/default and ParallelEnv ratios are measured in the same run. Beside the
wall-clock rate, ``steps_per_cpu_s`` divides by the CPU time of this process
(its render threads included): on a machine shared with other jobs it shows
what one free core gives, where the wall-clock rate shows the share it got. An env that
is not registered (yet) is skipped with a note.

Targets (issue 2, a 2-core machine): Lift with two 64 px cameras >= 30 steps/s,
Fetch with one camera >= 150, FrankaKitchen with one camera >= 30, and a
ParallelEnv of 2 workers faster than 1.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402

from worldagen_rl.envs.registry import env_info, make_env  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "envs.json"

#: (registry name, cameras (None = the env's defaults, "one" = its first default), target steps/s)
CASES = (
    ("robosuite/Lift", None, 30.0),
    ("robosuite/Lift", "one", None),
    ("robosuite/Lift", (), None),
    ("robosuite/Stack", None, None),
    ("robosuite/PickPlaceCan", None, None),
    ("robosuite/NutAssemblyRound", None, None),
    ("robosuite/Door", None, None),
    ("robosuite/PickPlace", None, None),
    ("gym/FetchReach", "one", 150.0),
    ("gym/FetchPush", "one", 150.0),
    ("gym/FetchPickAndPlace", "one", 150.0),
    ("gym/FetchSlide", "one", 150.0),
    ("gym/FrankaKitchen", "one", 30.0),
)
#: envs measured with the default (MSAA, shadows, reflections) render too
RENDER_CASES = ("robosuite/Lift", "gym/FetchPickAndPlace", "gym/FrankaKitchen")
QUICK_CASES = ("robosuite/Lift", "gym/FetchPickAndPlace", "gym/FrankaKitchen")


def _cameras(name: str, cameras):
    if cameras == "one":
        return tuple(env_info(name).default_cameras[:1])
    return cameras


def _steps_per_second(env, steps: int, repeats: int, warmup: int) -> tuple[list[float], list[float]]:
    """Wall-clock and CPU-time rates of ``repeats`` blocks of ``steps`` random-action steps."""
    env.set_seed(0)
    env.reset()
    env.rollout(warmup, break_when_any_done=False)
    frames = env.batch_size.numel() if len(env.batch_size) else 1
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        env.rollout(steps, break_when_any_done=False)
        wall.append(steps * frames / (time.perf_counter() - start))
        cpu.append(steps * frames / max(time.process_time() - start_cpu, 1e-9))
    return wall, cpu


def _measure(make, steps: int, repeats: int, warmup: int) -> dict:
    env = make()
    try:
        wall, cpu = _steps_per_second(env, steps, repeats, warmup)
    finally:
        env.close()
    return {
        "steps_per_s": statistics.median(wall),
        # steps per CPU-second of this process (its render threads included): what one free
        # core gives, nearly independent of how many other jobs share the machine.
        "steps_per_cpu_s": statistics.median(cpu),
        "blocks": [round(r, 2) for r in wall],
    }


def _registered(name: str) -> str | None:
    try:
        env_info(name)
    except (ValueError, ImportError) as err:
        return f"not registered: {err}".splitlines()[0][:160]
    return None


def run(quick: bool = False) -> dict:
    """Measures every case; returns (and saves) the figures.

    Args:
        quick: Lift, FetchPickAndPlace and FrankaKitchen only, with shorter blocks.

    Returns:
        ``{"envs": [...], "render": [...], "wrapper": {...}, "parallel": {...}, "load_average": ...}``.
    """
    torch.set_num_threads(1)
    steps, repeats, warmup = (20, 3, 20) if quick else (50, 5, 30)
    results: dict = {"quick": quick, "steps_per_block": steps, "blocks": repeats, "envs": [], "render": []}
    for name, cameras, target in CASES:
        if quick and (name not in QUICK_CASES or cameras not in (None, "one")):
            continue
        row = {"env": name, "cameras": None, "size": 64, "target": target}
        note = _registered(name)
        if note is None:
            cams = _cameras(name, cameras)
            row["cameras"] = list(cams) if cams is not None else list(env_info(name).default_cameras)
            try:
                row.update(_measure(partial(make_env, name, cameras=cams, size=64, seed=0), steps, repeats, warmup))
                if target is not None:
                    row["meets_target"] = row["steps_per_s"] >= target
                    row["meets_target_per_cpu_s"] = row["steps_per_cpu_s"] >= target
            except Exception as err:  # a broken env must not hide the others' figures
                note = f"failed: {type(err).__name__}: {err}".splitlines()[0][:200]
        if note is not None:
            row["note"] = note
        results["envs"].append(row)
        _print_row(row)

    for name in RENDER_CASES:
        if _registered(name) is not None:
            results["render"].append({"env": name, "note": "not registered"})
            continue
        cams = _cameras(name, None if name.startswith("robosuite") else "one")
        row = {"env": name, "cameras": list(cams or env_info(name).default_cameras)}
        try:
            for label, fast in (("fast", True), ("default", False)):
                make = partial(make_env, name, cameras=cams, size=64, seed=0, fast_render=fast)
                # the default render of FrankaKitchen runs at about 1 step/s: keep its blocks short
                figures = _measure(make, 10, 3, 10)
                row[label], row[f"{label}_per_cpu_s"] = figures["steps_per_s"], figures["steps_per_cpu_s"]
            row["speedup"] = row["fast"] / row["default"]
            row["speedup_per_cpu_s"] = row["fast_per_cpu_s"] / row["default_per_cpu_s"]
        except Exception as err:
            row["note"] = f"failed: {type(err).__name__}: {err}".splitlines()[0][:200]
        results["render"].append(row)
        print(f"render {name:28s} fast {row.get('fast', float('nan')):7.1f}  default "
              f"{row.get('default', float('nan')):7.1f}  x{row.get('speedup', float('nan')):.2f} "
              f"(per cpu-s x{row.get('speedup_per_cpu_s', float('nan')):.2f})")

    results["wrapper"] = _wrapper_overhead(steps, repeats, warmup)
    w = results["wrapper"]
    print(f"robosuite Lift two 64 px cameras: raw robosuite step {w['raw']:.1f} steps/s "
          f"({w['raw_per_cpu_s']:.1f}/cpu-s), RobosuiteEnv.rollout {w['env']:.1f} steps/s "
          f"({w['env_per_cpu_s']:.1f}/cpu-s), ratio {w['ratio']:.2f}")

    make_lift = partial(make_env, "robosuite/Lift", size=64, seed=0)
    parallel = {"env": "robosuite/Lift", "cameras": list(env_info("robosuite/Lift").default_cameras)}
    for workers in (1, 2):
        parallel[f"workers_{workers}"] = _measure(
            partial(ParallelEnv, workers, make_lift), steps, repeats, warmup
        )["steps_per_s"]
    parallel["ratio_2_over_1"] = parallel["workers_2"] / parallel["workers_1"]
    results["parallel"] = parallel
    print(f"ParallelEnv Lift (env steps/s, all workers): 1 worker {parallel['workers_1']:.1f}, "
          f"2 workers {parallel['workers_2']:.1f}, ratio {parallel['ratio_2_over_1']:.2f}")
    results["load_average"] = os.getloadavg()
    results["cpu_count"] = os.cpu_count()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(f"load average {results['load_average']}, wrote {RESULTS}")
    return results


def _wrapper_overhead(steps: int, repeats: int, warmup: int) -> dict:
    """Lift (two 64 px cameras, fast render): the raw robosuite step loop vs our env, interleaved."""
    import numpy as np

    from worldagen_rl.envs.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv("Lift", size=64, seed=0)
    try:
        env.rollout(warmup, break_when_any_done=False)
        raw, ours, raw_cpu, ours_cpu = [], [], [], []
        action = np.zeros(7)
        for _ in range(repeats):
            env.reset()
            start, start_cpu = time.perf_counter(), time.process_time()
            for _ in range(steps):
                env.sim_env.step(action)
            raw.append(steps / (time.perf_counter() - start))
            raw_cpu.append(steps / (time.process_time() - start_cpu))
            env.reset()
            start, start_cpu = time.perf_counter(), time.process_time()
            env.rollout(steps, break_when_any_done=False)
            ours.append(steps / (time.perf_counter() - start))
            ours_cpu.append(steps / (time.process_time() - start_cpu))
    finally:
        env.close()
    med = statistics.median
    return {
        "raw": med(raw),
        "env": med(ours),
        "ratio": med(ours) / med(raw),
        "raw_per_cpu_s": med(raw_cpu),
        "env_per_cpu_s": med(ours_cpu),
    }


def _print_row(row: dict) -> None:
    cams = ",".join(row["cameras"]) if row.get("cameras") else "-"
    if "note" in row:
        print(f"{row['env']:28s} {cams:32s} {row['note']}")
        return
    target = f">= {row['target']:.0f}" if row.get("target") else ""
    verdict = {True: "ok", False: "BELOW"}.get(row.get("meets_target"), "")
    verdict_cpu = {True: "ok", False: "BELOW"}.get(row.get("meets_target_per_cpu_s"), "")
    print(f"{row['env']:28s} {cams:32s} {row['steps_per_s']:8.1f} steps/s {verdict:5s} "
          f"{row['steps_per_cpu_s']:8.1f} steps/cpu-s {verdict_cpu:5s} {target}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="three envs, shorter blocks")
    run(quick=parser.parse_args().quick)
