"""The LIBERO scripted experts on every official initial state: one JSON cell per (suite, task).

Each cell runs the suite's expert (:mod:`worldagen_rl.envs.experts.libero`)
from each of the task's 50 official initial states (``set_init_state``),
10 settle no-op steps, then at most the suite's max steps
(:data:`worldagen_rl.envs.libero_env.MAX_STEPS`: 280 object, 220 spatial),
cameras off, and writes ``docs/results/libero_experts/<suite>-task<k>.json``:
the per-episode success and steps, seconds, the command, the git commit and
the expert's settings. Episode ``i`` uses expert seed ``i``. A cell is
rewritten after every episode and a state it holds is not run again, so a
killed run resumes where it stopped, and ``--states 10`` then ``--states 50``
measures every task on a few states first and completes them later;
``--commit`` commits each cell once it holds the states asked for. ``--table``
writes the per-task table (``README.md`` beside the cells) from the cells
there are.

Run from the LIBERO venv (``docs/libero.md``)::

    MUJOCO_GL=egl /work/main/.venv-libero/bin/python -m benchmarks.libero_experts \\
        --suites libero_object libero_spatial --commit
    python -m benchmarks.libero_experts --table
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path

from worldagen_rl.envs.libero_env import EPISODES_PER_TASK, MAX_STEPS, SETTLE_STEPS
from worldagen_rl.io import write_atomic

from benchmarks._git import git_commit

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "libero_experts"
TASKS_PER_SUITE = 10
SUITES = ("libero_object", "libero_spatial")


def cell_path(results: Path, suite: str, task_id: int) -> Path:
    """Where the cell of ``(suite, task_id)`` lives.

    Examples:
        >>> cell_path(Path("r"), "libero_object", 3).name
        'libero_object-task3.json'
    """
    return results / f"{suite}-task{task_id}.json"


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def run_cell(suite: str, task_id: int, states: list[int], *, path: Path | None = None, missed_grasps: float = 0.0,
             noise_std: float = 0.0, commit: str | None = None, verbose: bool = True) -> dict:
    """Run the expert of ``suite`` from ``states`` (official initial states) of ``task_id``; the cell's dict.

    With ``path``, the states the cell there already holds are kept and not run again, and the cell is
    rewritten after every episode (a killed run loses one episode at most).
    """
    import libero  # noqa: F401 - the LIBERO venv only (after torch, which worldagen_rl imported)
    import mujoco

    from worldagen_rl.envs.experts.libero import make_libero_expert, make_task_env, run_episode

    old = _load(path) if path is not None else None
    expert_settings = {"class": None, "seed": "the state's index", "randomize": True,
                       "missed_grasps": missed_grasps, "noise_std": noise_std}
    if old is not None and old["expert"] | {"class": None} != expert_settings:
        raise ValueError(f"{path}: its expert settings {old['expert']} are not this run's {expert_settings}")
    done = {} if old is None else {i: (ok, n, sec) for i, ok, n, sec in
                                   zip(old["states"], old["success"], old["steps"], old["seconds"])}
    commits = [] if old is None else list(old["git_commit"].split(", "))
    commit = commit if commit is not None else git_commit()
    if commit not in commits and any(i not in done for i in states):
        commits.append(commit)
    start = time.perf_counter()
    # a soft reset between episodes (the model is not rebuilt: 0.1 s instead of about 7 here); its
    # episodes are the hard reset's, bit for bit (tests/envs/experts/test_libero_experts.py)
    env, bench = make_task_env(suite, task_id, hard_reset=False)
    build_seconds = time.perf_counter() - start
    init = bench.get_task_init_states(task_id)
    max_steps = MAX_STEPS[suite]
    cell = None
    for i in states:
        expert = make_libero_expert(f"libero/{suite}", seed=i, missed_grasps=missed_grasps)
        expert_settings["class"] = type(expert).__name__
        if i not in done:
            t0 = time.perf_counter()
            out = run_episode(env, expert, max_steps=max_steps, init_state=init[i], settle_steps=SETTLE_STEPS,
                              noise_std=noise_std, noise_seed=i)
            done[i] = (bool(out["success"]), int(out["steps"]), round(time.perf_counter() - t0, 3))
            if verbose:
                print(f"{suite} task {task_id} state {i}: {'ok' if out['success'] else 'FAILED'} in "
                      f"{out['steps']} steps ({done[i][2]:.1f} s)", flush=True)
        order = sorted(done)
        success = [done[k][0] for k in order]
        steps = [done[k][1] for k in order]
        seconds = [done[k][2] for k in order]
        cell = {
            "suite": suite,
            "task_id": task_id,
            "language": bench.get_task(task_id).language,
            "states": order,
            "success": success,
            "steps": steps,
            "seconds": seconds,
            "success_rate": sum(success) / len(success),
            "env_build_seconds": round(build_seconds, 2),
            "env_steps_per_second": round(sum(steps) / max(sum(seconds), 1e-9), 1),
            "protocol": {"settle_steps": SETTLE_STEPS, "max_steps": max_steps, "cameras": False, "hard_reset": False,
                         "init_states": "official (suite.get_task_init_states)"},
            "expert": dict(expert_settings),
            "command": " ".join(shlex.quote(a) for a in [Path(sys.executable).name, "-m", "benchmarks.libero_experts",
                                                          *sys.argv[1:]]),
            "git_commit": ", ".join(commits),
            "versions": {"mujoco": mujoco.__version__, "python": sys.version.split()[0]},
        }
        if path is not None:
            write_atomic(path, json.dumps(cell, indent=1) + "\n")
    env.close()
    return cell


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def render_table(cells: list[dict]) -> str:
    """The per-task markdown table of ``cells`` (dicts as :func:`run_cell` writes), with each suite's mean.

    Examples:
        >>> cell = {"suite": "libero_object", "task_id": 0, "language": "pick it", "success": [True, False],
        ...         "steps": [100, 280], "seconds": [5.0, 12.0]}
        >>> print(render_table([cell]).splitlines()[2])
        | libero_object | 0 | pick it | 1/2 | 50% | 9-91% | 190 |
    """
    lines = ["| suite | task | instruction | solved | success | 95% Wilson | mean steps |",
             "|---|---|---|---|---|---|---|"]
    summary = []
    for suite in sorted({c["suite"] for c in cells}):
        rows = sorted((c for c in cells if c["suite"] == suite), key=lambda c: c["task_id"])
        rates = []
        for c in rows:
            k, n = sum(c["success"]), len(c["success"])
            lo, hi = _wilson(k, n)
            rates.append(k / n)
            lines.append(f"| {suite} | {c['task_id']} | {c['language']} | {k}/{n} | {100 * k / n:.0f}% | "
                         f"{100 * lo:.0f}-{100 * hi:.0f}% | {sum(c['steps']) / n:.0f} |")
        episodes = sum(len(c["success"]) for c in rows)
        summary.append(f"- {suite}: {len(rows)} tasks, {episodes} episodes, mean of the task rates "
                       f"{100 * sum(rates) / len(rates):.1f}%, lowest task {100 * min(rates):.0f}%")
    return "\n".join(lines + [""] + summary) + "\n"


def write_table(results: Path = RESULTS) -> Path:
    """Write ``README.md`` (the table of every cell in ``results``) and return its path."""
    cells = [json.loads(p.read_text()) for p in sorted(results.glob("*-task*.json"))]
    head = ("# LIBERO scripted experts on the official initial states\n\n"
            "Made by `python -m benchmarks.libero_experts --table` from the cells beside it (one JSON per task: "
            "per-episode success, steps, seconds, the command and commit). Protocol: each official initial "
            "state, 10 settle no-op steps, the suite's max steps (280 object, 220 spatial), cameras off, "
            "no execution noise, expert seed = the state's index.\n\n")
    path = results / "README.md"
    write_atomic(path, head + render_table(cells))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suites", nargs="+", default=list(SUITES), choices=list(MAX_STEPS))
    parser.add_argument("--tasks", nargs="+", type=int, default=list(range(TASKS_PER_SUITE)))
    parser.add_argument("--states", type=int, default=EPISODES_PER_TASK, help="the first N official states")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--commit", action="store_true", help="git-commit each finished cell")
    parser.add_argument("--table", action="store_true", help="only write the table from the cells there are")
    args = parser.parse_args(argv)
    if args.table:
        print(write_table(args.results).read_text())
        return 0
    args.results.mkdir(parents=True, exist_ok=True)
    states = list(range(args.states))
    commit = git_commit()  # the code this process runs, whatever is committed while it runs
    for task_id in args.tasks:  # the suites side by side, so that a cut-short run has some of each
        for suite in args.suites:
            path = cell_path(args.results, suite, task_id)
            old = _load(path)
            if old is not None and set(states) <= set(old["states"]):
                print(f"{path.name}: {len(old['states'])} states measured, skipped", flush=True)
                continue
            cell = run_cell(suite, task_id, states, path=path, commit=commit)
            print(f"{path.name}: {sum(cell['success'])}/{len(cell['states'])}", flush=True)
            if args.commit:
                subprocess.run(["git", "add", str(path)], cwd=ROOT, check=True)
                subprocess.run(["git", "commit", "-q", "-m",
                                f"libero experts: {suite} task {task_id} on official states 0-{max(cell['states'])}, "
                                f"{sum(cell['success'])}/{len(cell['states'])} solved", "--", str(path)],
                               cwd=ROOT, check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
