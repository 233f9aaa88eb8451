"""Evaluation on Ray against local, on this machine: the same eval at 1 and 2 workers, and what Ray adds per episode.

One Lift task's episodes, played by an untrained policy of the ``tiny`` preset
(every episode runs to the horizon, so each costs the same), through
evaluation's own path (:func:`~worldagen_rl.acting.rollout.eval_task`), four ways:

* ``local_1``: ``eval.backend=local``, ``eval.workers=1`` (one env in this process);
* ``local_2``: ``eval.workers=2`` (a ``ParallelEnv`` of two env processes);
* ``ray_1``: ``eval.backend=ray`` on a local Ray cluster of 2 CPUs, each task reserving both
  (``ray.num_cpus=2``: one shard at a time);
* ``ray_2``: the same cluster, ``ray.num_cpus=1`` (two shards at once).

Ray plays ``episodes / 4`` seeds a shard (4 shards). Each way is played once to
warm up (Ray's worker processes start and import the package), then ``repeats``
times, the four ways in turn so that a busy moment of the shared machine falls
on each; the figures are the medians. Ray's cost per episode is
``(ray_1 - local_1) / episodes``, the same work on one core either way; each
shard's own seconds (loading the policy from the object store, then building
the env and playing) say where it goes. The cluster's start (``ray.init``) and
the first, cold run are reported beside them.

Beside the figures, :func:`estimate` (labelled ``ESTIMATE``) scales measured
per-episode and per-cell costs to 10 and 100 machines of this kind.

Run as ``python -m benchmarks --only ray_eval`` (skipped without the ``ray``
extra) or ``python benchmarks/ray_eval.py [--quick]``; a full run writes
``docs/results/ray/ray_eval.json`` and its table, ``docs/results/ray/README.md``
(``--table`` makes the estimate and the table again from the figures written). (Not ``ray.py``: run as a script, this
folder would come first on ``sys.path`` and the name would hide the ``ray`` package.)
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torchrl  # noqa: E402,F401  (before robosuite: see worldagen_rl.envs.libero_env)
import torch  # noqa: E402

from worldagen_rl.acting.ray_backend import RayEpisodes, cpu_model  # noqa: E402
from worldagen_rl.acting.rollout import eval_task, play_episodes  # noqa: E402
from worldagen_rl.policy import WorldAgenPolicy  # noqa: E402
from worldagen_rl.recipe import load_recipe  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = ROOT / "docs" / "results" / "ray" / "ray_eval.json"
WAYS = ("local_1", "local_2", "ray_1", "ray_2")
#: machines of this kind the estimate scales to, and the CPUs each has
MACHINES = (10, 100)
CPUS_PER_MACHINE = 2


def skip_reason() -> str | None:
    """Why this benchmark cannot run here (``None``: it can)."""
    if importlib.util.find_spec("ray") is None:
        return "needs the ray extra (pip install -e '.[ray]')"
    return None


def _policy_folder(size: int) -> Path:
    from benchmarks.render import tiny_policy

    folder = Path(tempfile.mkdtemp(prefix="bench-ray-")) / "policy"
    tiny_policy(size, n=1, m=4, units=3).save_pretrained(folder)
    return folder


def _cpu() -> float:
    """CPU seconds of this process and of its children that have ended (a ``ParallelEnv``'s workers)."""
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else []


def run(quick: bool = False) -> dict:
    import ray

    episodes, repeats, horizon, size = (4, 1, 20, 32) if quick else (8, 3, 40, 32)
    shard = max(episodes // 4, 1)
    torch.set_num_threads(1)  # one core per env process locally, as each Ray task has
    folder = _policy_folder(size)
    policy = WorldAgenPolicy.from_pretrained(folder)
    base = [f"env.size={size}", f"env.horizon={horizon}", f"eval.episodes={episodes}", "eval.videos=0",
            "eval.world_step=false", "train.threads=1", f"ray.shard_episodes={shard}", "logger.backend="]
    cfgs = {
        "local_1": load_recipe(None, [*base, "eval.workers=1"]),
        "local_2": load_recipe(None, [*base, "eval.workers=2"]),
        "ray_1": load_recipe(None, [*base, "eval.backend=ray", "ray.num_cpus=2"]),
        "ray_2": load_recipe(None, [*base, "eval.backend=ray", "ray.num_cpus=1"]),
    }
    t0 = time.perf_counter()
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    players = {way: (RayEpisodes(cfg, policy) if way.startswith("ray") else play_episodes) for way, cfg in cfgs.items()}
    walls: dict[str, list[float]] = {w: [] for w in WAYS}
    cpus: dict[str, list[float]] = {w: [] for w in WAYS}
    shards: dict[str, list[dict]] = {w: [] for w in WAYS}
    loads, cold, outcomes = [], {}, {}
    for rep in range(repeats + 1):
        for way in (WAYS if rep % 2 else WAYS[::-1]):  # the order alternates: a trend in the load falls on each
            loads.append(_load())
            t, cpu = time.perf_counter(), _cpu()
            result, _, _ = eval_task(cfgs[way], policy, 0, progress=False, play=players[way])
            wall = time.perf_counter() - t
            # this process's and its env workers' CPU seconds, and the Ray workers' own (not children of this one)
            used = _cpu() - cpu + (sum(s["cpu"] for s in players[way].seconds) if way.startswith("ray") else 0.0)
            outcomes.setdefault(way, [(e.seed, e.success, e.length) for e in result.episodes])
            if rep == 0:
                cold[way] = round(wall, 2)
                continue
            walls[way].append(wall)
            cpus[way].append(used)
            if way.startswith("ray"):
                shards[way] += players[way].seconds
    loads.append(_load())
    same = all(outcomes[w] == outcomes["local_1"] for w in WAYS)
    median = {w: statistics.median(walls[w]) for w in WAYS}
    figures = {
        "episodes": episodes, "horizon": horizon, "shard_episodes": shard, "repeats": repeats,
        "wall_s": {w: round(median[w], 2) for w in WAYS},
        "episodes_per_s": {w: round(episodes / median[w], 3) for w in WAYS},
        "speedup_2_over_1": {"local": round(median["local_1"] / median["local_2"], 2),
                             "ray": round(median["ray_1"] / median["ray_2"], 2)},
        "cpu_s_per_episode": {w: round(statistics.median(cpus[w]) / episodes, 3) for w in WAYS},
        "ray_overhead_per_episode_s": round((median["ray_1"] - median["local_1"]) / episodes, 3),
        "ray_overhead_cpu_s_per_episode": round((statistics.median(cpus["ray_1"]) - statistics.median(cpus["local_1"]))
                                                / episodes, 3),
        "local_episode_s": round(median["local_1"] / episodes, 3),
        "ray_shard_s": {w: {k: round(statistics.median(s[k] for s in shards[w]), 3) for k in ("load", "play", "cpu")}
                        for w in ("ray_1", "ray_2")},
        "ray_init_s": round(init_s, 2),
        "cold_wall_s": cold,
        "same_episodes_every_way": same,
        "load_average": {"min": min(min(x) for x in loads if x), "max": max(max(x) for x in loads if x),
                         "samples_1min": [x[0] for x in loads if x]},
        "host": {"node": os.uname().nodename, "processor": cpu_model(), "cpus": os.cpu_count()},
        "command": "python benchmarks/ray_eval.py" + (" --quick" if quick else ""),
        "commit": _commit(),
    }
    figures["estimate"] = estimate(figures)
    if not quick:  # the published figures and their table, together
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(figures, indent=2))
        (RESULTS.parent / "README.md").write_text(readme(figures))
    return figures


def _commit() -> dict:
    import subprocess

    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--", "worldagen_rl", "benchmarks"))}


def readme(f: dict) -> str:
    """The results folder's README: the measured table, then the estimate, from the figures alone."""
    w, e = f["wall_s"], f["estimate"]
    rows = [("local, 1 env worker", "local_1"), ("local, 2 env workers (ParallelEnv)", "local_2"),
            ("Ray, 1 task at a time (ray.num_cpus=2)", "ray_1"), ("Ray, 2 tasks at a time (ray.num_cpus=1)", "ray_2")]
    load = f["load_average"]
    lines = [
        "# Evaluation on Ray against local, on this machine",
        "",
        f"Measured by `{f['command']}` (also `python -m benchmarks --only ray_eval`) at commit "
        f"`{f['commit']['commit'][:12]}`{' (uncommitted changes)' if f['commit']['dirty'] else ''} on `{f['host']['node']}` "
        f"({f['host']['processor']}, {f['host']['cpus']} CPUs), shared with other jobs: 1-minute load average "
        f"{load['min']} to {load['max']} during the run. Raw figures: [ray_eval.json](ray_eval.json).",
        "",
        f"The same Lift eval ({f['episodes']} episodes of {f['horizon']} steps, an untrained tiny policy, "
        f"`train.threads=1`; Ray: shards of {f['shard_episodes']} seeds on a local cluster of 2 CPUs), "
        f"median of {f['repeats']} runs after a warm-up run; every way played the same episodes: "
        f"{'yes' if f['same_episodes_every_way'] else 'NO'}.",
        "",
        "| how | wall s | episodes/s | CPU s per episode |",
        "| --- | --- | --- | --- |",
        *[f"| {label} | {w[k]:.1f} | {f['episodes_per_s'][k]:.3f} | {f['cpu_s_per_episode'][k]:.2f} |"
          for label, k in rows],
        "",
        "On a machine whose 2 cores other jobs share (the load above), the wall times measure the machine's "
        "business as much as the backends; the CPU seconds (this process, its env workers and the Ray workers' own) "
        "measure the work.",
        "",
        f"- 2 workers over 1: x{f['speedup_2_over_1']['local']} locally, x{f['speedup_2_over_1']['ray']} on Ray.",
        f"- Ray's cost per episode (1 worker, the same work on one core): {f['ray_overhead_per_episode_s']:.3f} s of "
        f"wall time over {f['local_episode_s']:.3f} s a local episode, "
        f"{f['ray_overhead_cpu_s_per_episode']:.3f} CPU s over {f['cpu_s_per_episode']['local_1']:.3f}. "
        f"Each shard spends {f['ray_shard_s']['ray_1']['load']:.2f} s "
        f"loading the policy from the object store (1 worker; {f['ray_shard_s']['ray_2']['load']:.2f} s with 2), then "
        f"builds its env and plays ({f['ray_shard_s']['ray_1']['play']:.1f} s); a local run builds its env once a task.",
        f"- Start-up: `ray.init` of the local cluster {f['ray_init_s']:.1f} s; the first (cold) runs "
        f"{f['cold_wall_s']['ray_1']:.1f} s and {f['cold_wall_s']['ray_2']:.1f} s against {w['ray_1']:.1f} s and "
        f"{w['ray_2']:.1f} s warm (the cold run starts the workers, which import the package).",
        "",
        "## ESTIMATE (not measured): more machines of this kind",
        "",
        f"{e['label']}; {e['cpus_per_machine']} CPUs a machine, every task independent: wall time = "
        "ceil(tasks / CPUs) x a task, never under the longest task, plus the start-up "
        f"({e['start_s']} s: `ray.init` and the cold run's extra).",
        "",
        "| work | one machine | 10 machines | 100 machines | what bounds it |",
        "| --- | --- | --- | --- | --- |",
    ]

    def hours(sec):
        return f"{sec / 3600:.1f} h" if sec >= 3600 else f"{sec / 60:.0f} min"

    for key, label in (("libero_suite_500", "LIBERO suite protocol, 500 episodes (shards of 10)"),
                       ("ttt_table_15", "TTT table, 15 scenes"), ("lift_study", "Lift study, 18 cells")):
        if key in e:
            r = e[key]
            lines.append(f"| {label} | {hours(r['one_machine_s'])} | {hours(r['machines_10_s'])} | "
                         f"{hours(r['machines_100_s'])} | {r['bound']} |")
    lines += ["", "Inputs (measured, named in `ray_eval.json` under `estimate`): "
              + "; ".join(f"{k}: {e[k]['source']}" for k in ("libero_suite_500", "ttt_table_15", "lift_study") if k in e)
              + f". Not measured: {e['not_measured']}.", ""]
    if "libero_suite_500" in e:
        r = e["libero_suite_500"]
        lines.insert(-2, f"With one episode a task (`ray.shard_episodes=1`), the LIBERO protocol would take "
                         f"{hours(r['machines_10_one_episode_shards_s'])} on 10 machines and "
                         f"{hours(r['machines_100_one_episode_shards_s'])} on 100.")
        lines.insert(-2, "")
    return "\n".join(lines)


def _cells_seconds(study: str) -> list[dict]:
    return [json.loads(p.read_text())["seconds"] for p in sorted((ROOT / "docs" / "results" / study / "cells").glob("*.json"))]


def _scaled(units: int, unit_s: float, longest_s: float, fixed_s: float, machines: int) -> float:
    """Wall seconds of ``units`` independent tasks of ``unit_s`` each on ``machines`` x 2 CPUs, never under the
    longest task, plus a fixed start-up."""
    slots = machines * CPUS_PER_MACHINE
    return fixed_s + max(math.ceil(units / slots) * unit_s, longest_s)


def estimate(figures: dict) -> dict:
    """ESTIMATE: what a LIBERO suite protocol, a TTT table and the Lift study would take on 10 and 100 machines.

    From measured costs only (each input named in the result): Ray's start-up and per-shard costs from
    ``figures`` (this benchmark), the Lift study's per-cell seconds (its committed cell files,
    ``docs/results/wm_lift/cells``), LIBERO's env steps per second (``benchmarks/results/libero.json``,
    two cameras at 128 px) and a TTT scene's exploration and adaptation (``benchmarks/results/ttt.json``).
    Every task is independent, so the wall time is ``ceil(tasks / CPUs) x task`` (never under the longest
    task) plus the start-up; what bounds it is named per row.
    """
    shard_fixed = figures["ray_shard_s"]["ray_2"]["load"]
    start = figures["ray_init_s"] + max(figures["cold_wall_s"]["ray_2"] - figures["wall_s"]["ray_2"], 0)
    out: dict = {"label": "ESTIMATE (not measured): measured per-task costs scaled to more machines of this kind",
                 "cpus_per_machine": CPUS_PER_MACHINE, "start_s": round(start, 1)}
    cells = _cells_seconds("wm_lift")
    if cells:
        per_cell = [sum(c.values()) for c in cells]
        out["lift_study"] = {
            "cells": len(cells), "cell_s_median": round(statistics.median(per_cell), 1), "cell_s_max": round(max(per_cell), 1),
            "one_machine_s": round(_scaled(len(cells), statistics.median(per_cell), max(per_cell), 0, 1), 0),
            **{f"machines_{m}_s": round(_scaled(len(cells), statistics.median(per_cell), max(per_cell), start, m), 0)
               for m in MACHINES},
            "bound": f"{len(cells)} cells fill {math.ceil(len(cells) / CPUS_PER_MACHINE)} machines: beyond that the "
                     "longest cell (mostly its pretraining, which one cell cannot split) is the wall time",
            "source": "docs/results/wm_lift/cells/*.json seconds (collect + pretrain + validation + test)",
        }
    libero = ROOT / "benchmarks" / "results" / "libero.json"
    if libero.is_file():
        steps_s = _libero_steps_per_s(json.loads(libero.read_text()))
        if steps_s:
            episode = 300 / steps_s  # an episode of up to a few hundred steps: 300, every one to its limit
            shards_of = 10
            shard_s = shard_fixed + shards_of * episode
            out["libero_suite_500"] = {
                "episode_steps": 300, "env_steps_per_s": steps_s, "episode_s": round(episode, 1),
                "shards": 500 // shards_of, "shard_episodes": shards_of,
                "one_machine_s": round(_scaled(50, shard_s, shard_s, 0, 1), 0),
                **{f"machines_{m}_s": round(_scaled(500 // shards_of, shard_s, shard_s, start, m), 0) for m in MACHINES},
                **{f"machines_{m}_one_episode_shards_s": round(_scaled(500, shard_fixed + episode, shard_fixed + episode,
                                                                      start, m), 0) for m in MACHINES},
                "bound": f"the simulator: {math.ceil(50 / (MACHINES[0] * CPUS_PER_MACHINE))} rounds of shards on "
                         f"{MACHINES[0]} machines, one shard of {shards_of} episodes in series on {MACHINES[1]} "
                         "(ray.shard_episodes=1 splits it further, each task then paying its env build)",
                "source": "benchmarks/results/libero.json eval.only_read steps/s (a tiny policy acting in libero_10, "
                          "two cameras at 128 px)",
            }
    ttt = ROOT / "benchmarks" / "results" / "ttt.json"
    if ttt.is_file() and cells:
        t = json.loads(ttt.read_text())
        # a Lift episode as the study's cells played them: their test split's seconds over its 50 episodes
        episode = statistics.median(c["test"] / 50 for c in cells)
        scene = t["scene_s"] + 2 * 17 * episode  # explore + adapt, then 17 paired episodes a side
        out["ttt_table_15"] = {
            "scene_s": round(scene, 1), "scenes": 15, "lift_episode_s": round(episode, 2),
            "one_machine_s": round(_scaled(15, scene, scene, 0, 1), 0),
            **{f"machines_{m}_s": round(_scaled(15, scene, scene, start, m), 0) for m in MACHINES},
            "bound": f"15 scenes fill {math.ceil(15 / CPUS_PER_MACHINE)} machines: beyond that one scene (its "
                     "exploration, adaptation and 34 episodes in series) is the wall time",
            "source": "benchmarks/results/ttt.json scene_s (explore + adapt) + 34 Lift episodes at the wm_lift "
                      "cells' seconds per test episode",
        }
    out["not_measured"] = ("the policy's transfer over a network (here the object store is in one machine's memory: "
                           f"{figures['ray_shard_s']['ray_2']['load']:.2f} s a shard to write and load it), the "
                           "driver's own limit (one ray.wait per finished shard: milliseconds), a cluster's start")
    return out


def _libero_steps_per_s(data: dict) -> float | None:
    """Env steps per second of a policy acting in LIBERO through evaluation's path (``benchmarks/results/libero.json``:
    libero_10, two cameras at 128 px, rendering the frames the policy reads)."""
    value = data.get("eval", {}).get("only_read", {}).get("steps_per_s")
    return float(value) if isinstance(value, (int, float)) else None


if __name__ == "__main__":
    if "--table" in sys.argv:  # the estimate and the README again from the measured figures already written
        figures = json.loads(RESULTS.read_text())
        figures["estimate"] = estimate(figures)
        RESULTS.write_text(json.dumps(figures, indent=2))
        (RESULTS.parent / "README.md").write_text(readme(figures))
    else:
        figures = run(quick="--quick" in sys.argv)
        print(json.dumps(figures, indent=2))
    print(readme(figures))
