"""LIBERO env steps per second on its real simulator: two cameras at 64 and 128 px, the cameras off, and evaluation.

Run from the LIBERO venv (``scripts/libero_venv.sh``)::

    MUJOCO_GL=egl .venv-libero/bin/python -m benchmarks --only libero [--quick]   # or: python -m benchmarks.libero [--quick]

Elsewhere the section is skipped with the reason (LIBERO is not importable
beside robosuite 1.5.2). One task (``libero_object`` task 0, the protocol's
initial states, 10 settle steps at each reset), random actions in blocks;
each figure is the median over the blocks, after a warm-up, with
``steps_per_cpu_s`` (steps per CPU-second of this process, its render
threads included) beside the wall-clock rate, as ``benchmarks/envs.py``
does. Two cameras at 128 px are measured with the default render (MSAA,
shadows, reflections, skybox) too, for the fast render's ratio.

``meshes clustered``: the same with the visual meshes drawn on LIBERO's
recipes' grid (``env.mesh_cells=32``, :func:`~worldagen_rl.envs.render.cluster_visual_meshes`),
for its ratio in the same run (``clustered_speedup_64`` / ``_128``; ``eval_clustered``).

``eval``: env steps per second while a policy acts, evaluation's path, at
``recipes/libero_10``'s units (n=1, m=3) and 128 px with both cameras,
rendering every step vs only the frames the policy reads (one step in m),
with their ratio measured in the same run (:func:`benchmarks.render.eval_rates`;
target: at least 25 steps/s rendering only what is read). Writes
``benchmarks/results/libero.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# imports torchrl, which must come before LIBERO: robosuite first crashes when tensordict loads triton
from worldagen_rl.envs.libero_env import libero_available, make_libero_env  # noqa: E402

from benchmarks.render import RECIPES, eval_rates, recipe_units  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "libero.json"
SUITE, TASK = "libero_object", 0
#: the grid of the clustered visual meshes LIBERO's recipes draw (``env.mesh_cells``)
MESH_CELLS = 32
#: (label, cameras, size, fast render, mesh cells)
CASES = (
    ("two cameras 64 px", ("image", "wrist_image"), 64, True, None),
    ("two cameras 64 px, meshes clustered", ("image", "wrist_image"), 64, True, MESH_CELLS),
    ("two cameras 128 px", ("image", "wrist_image"), 128, True, None),
    ("two cameras 128 px, meshes clustered", ("image", "wrist_image"), 128, True, MESH_CELLS),
    ("two cameras 128 px, default render", ("image", "wrist_image"), 128, False, None),
    ("cameras off", (), 128, True, None),
)


def skip_reason() -> str | None:
    """Why this section cannot run here (``None``: it can).

    Examples:
        >>> skip_reason() is None or "LIBERO venv" in skip_reason()
        True
    """
    if libero_available():
        return None
    return ("LIBERO is not importable here (it needs robosuite 1.4): run from the LIBERO venv, "
            "scripts/libero_venv.sh then .venv-libero/bin/python -m benchmarks --only libero")


def _rates(env, steps: int, repeats: int, warmup: int) -> tuple[list[float], list[float]]:
    env.set_seed(0)
    env.reset()
    env.rollout(warmup, break_when_any_done=False)
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        env.rollout(steps, break_when_any_done=False)
        wall.append(steps / (time.perf_counter() - start))
        cpu.append(steps / max(time.process_time() - start_cpu, 1e-9))
    return wall, cpu


def run(quick: bool = False) -> dict:
    """Measures every case of :data:`CASES`; returns (and saves) the figures.

    Args:
        quick: shorter blocks (the 128 px default-render case is left out).
    """
    reason = skip_reason()
    if reason is not None:
        raise RuntimeError(reason)
    torch.set_num_threads(1)
    results: dict = {"suite": SUITE, "task_id": TASK, "quick": quick, "load_average_start": os.getloadavg(),
                     "cpu_count": os.cpu_count(), "cases": []}
    for label, cameras, size, fast, cells in CASES:
        if quick and not fast:
            continue
        on = bool(cameras)
        steps, repeats, warmup = ((10, 3, 5) if quick else (20, 5, 10)) if on else ((50, 3, 10) if quick else (100, 5, 20))
        t0 = time.perf_counter()
        env = make_libero_env(SUITE, TASK, size=size, cameras=cameras, fast_render=fast, seed=0,
                              **({"mesh_cells": cells} if cells else {}))
        build_s = time.perf_counter() - t0
        try:
            wall, cpu = _rates(env, steps, repeats, warmup)
        finally:
            env.close()
        row = {"case": label, "cameras": list(cameras), "size": size, "fast_render": fast, "mesh_cells": cells,
               "steps_per_s": statistics.median(wall), "steps_per_cpu_s": statistics.median(cpu),
               "blocks": [round(r, 2) for r in wall], "steps_per_block": steps, "build_s": round(build_s, 1)}
        results["cases"].append(row)
        print(f"{label:36s} {row['steps_per_s']:7.1f} steps/s ({row['steps_per_cpu_s']:.1f}/cpu-s), "
              f"blocks {row['blocks']}, built in {build_s:.1f} s", flush=True)
    units = recipe_units(RECIPES / "libero_10" / "pretrain.yaml")
    horizon, repeats = (30, 2) if quick else (90, 3)
    results["eval"] = eval_rates(units["task"], size=units["size"], cameras=["image", "wrist_image"], n=units["n"],
                                 m=units["m"], units=units["units"], horizon=horizon, episodes=1, repeats=repeats,
                                 env_only_steps=horizon)
    results["eval"]["recipe"] = units["recipe"]
    results["eval_clustered"] = eval_rates(units["task"], size=units["size"], cameras=["image", "wrist_image"],
                                           n=units["n"], m=units["m"], units=units["units"], horizon=horizon,
                                           episodes=1, repeats=repeats, env_only_steps=horizon,
                                           extra=[f"env.mesh_cells={MESH_CELLS}"])
    for name, label in (("eval", ""), ("eval_clustered", f", meshes clustered ({MESH_CELLS})")):
        row = results[name]
        row["target_25_steps_per_s"] = row["only_read"]["steps_per_s"] >= 25
        for mode in ("every_step", "only_read"):
            print(f"eval, m={row['m']}, 128 px{label}, {mode:10s} {row[mode]['steps_per_s']:7.1f} steps/s "
                  f"(env only {row[mode]['env_only_steps_per_s']:.1f}), blocks {row[mode]['blocks']}", flush=True)
        print(f"eval{label}, only what is read / every step: {row['ratio']:.2f} (env only {row['env_only_ratio']:.2f})")
    by = {r["case"]: r for r in results["cases"]}
    if "two cameras 128 px, default render" in by:
        fast, default = by["two cameras 128 px"], by["two cameras 128 px, default render"]
        results["fast_render_speedup_128"] = fast["steps_per_s"] / default["steps_per_s"]
        results["fast_render_speedup_128_per_cpu_s"] = fast["steps_per_cpu_s"] / default["steps_per_cpu_s"]
    for size in (64, 128):
        plain, clustered = by[f"two cameras {size} px"], by[f"two cameras {size} px, meshes clustered"]
        results[f"clustered_speedup_{size}"] = clustered["steps_per_s"] / plain["steps_per_s"]
        results[f"clustered_speedup_{size}_per_cpu_s"] = clustered["steps_per_cpu_s"] / plain["steps_per_cpu_s"]
    results["load_average_end"] = os.getloadavg()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2))
    print(f"load average {results['load_average_start']} -> {results['load_average_end']}, wrote {RESULTS}")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reason = skip_reason()
    if reason is not None:
        print(f"skipped: {reason}")
        sys.exit(0)
    run(quick=args.quick)
