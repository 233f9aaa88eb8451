"""The LIBERO-Object quickstart as committed cells: collect per task, pretrain per seed, evaluate per seed and split.

Run from the LIBERO venv (``scripts/libero_venv.sh``), at the checkout's root::

    MUJOCO_GL=egl .venv-libero/bin/python -m benchmarks.libero_quickstart --commit       # runs, resumes, commits
    MUJOCO_GL=egl .venv-libero/bin/python -m benchmarks.libero_quickstart --cells        # what is done, what is not
    .venv-libero/bin/python -m benchmarks.libero_quickstart --table                      # the tables from the cells

The plan (``docs/results/libero_quickstart/plan.yaml``: the recipe, its
overrides, the training seeds, the validation placements and the named test
subset of official initial states, the decision rule) was committed before
any cell ran. The whole quickstart is longer than a session, so it is cut
into cells that each fit in about an hour of one core (issue 34):
``collect-task<k>`` (task ``k``'s demonstrations, into the store a whole
``worldagen collect`` fills, with the same seeds), ``pretrain-s<seed>-<end>``
(one training seed up to step ``end``, resumed from its last checkpoint: the
run's own schedule, cut at checkpoints), ``curve-s<seed>-<step>-validation``
(the learning curve: an earlier checkpoint on the validation placements) and
``eval-s<seed>-<split>`` (the final weights under the benchmark's protocol:
``validation`` plays seeded placements, ``test`` the named official states). Each finished cell
writes one small JSON under ``cells/`` (its figures, seconds, peak memory, the
load average, the host, the command, the commit, what it read of its resolved
recipe and that part's digest, and the digest of the store or weights it read) and, with ``--commit``,
commits it at once; a rerun skips finished cells whose recipe digest is
today's and refuses to pool one whose digest differs. Stores and checkpoints
stay under ``runs/libero_quickstart/`` (out of git): the plan, the recipe and
the commit regenerate them, and on a machine that starts empty a cell does so
first (:func:`restore_inputs`), recording under ``regenerated`` whether each
store's and each earlier chunk's digest is the one committed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402,F401 - before LIBERO (robosuite first crashes when triton loads)

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from omegaconf import OmegaConf  # noqa: E402

from worldagen_rl.acting.metrics import SuccessRate  # noqa: E402
from worldagen_rl.io import json_digest, write_atomic  # noqa: E402
from worldagen_rl.recipe import load_recipe, recipe_dict, store_paths, task_names, with_values  # noqa: E402

from benchmarks._git import git_commit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "docs" / "results" / "libero_quickstart" / "plan.yaml"


class Plan:
    """The plan file, its cells in the order they run, and the recipe each cell runs.

    Examples:
        >>> plan = Plan(PLAN)
        >>> plan.cells()[10:16]
        ['pretrain-s0-1000', 'curve-s0-1000-validation', 'pretrain-s0-2000', 'curve-s0-2000-validation', 'pretrain-s0-3000', 'eval-s0-validation']
        >>> plan.recipe("eval-s1-test").eval.policy, list(plan.recipe("eval-s1-test").eval.init_states)
        ('runs/libero_quickstart/s1', [0, 10, 20, 30, 40])
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.spec = OmegaConf.load(self.path)
        self.results = self.path.parent
        # relative to the checkout (main() runs there): the recipe digest must not name the folder it ran in
        self.runs = Path("runs") / self.spec.study

    def recipe(self, cell: str):
        """The resolved recipe ``cell`` runs."""
        overrides = [*self.spec.overrides, f"data.store={self.runs / 'stores'}"]
        kind, *rest = cell.split("-")
        if kind in ("pretrain", "eval", "curve"):
            run = self.runs / rest[0]  # s<seed>: the seed's run folder
            overrides += [f"train.seed={rest[0].removeprefix('s')}", f"out_dir={run}"]
        if kind in ("eval", "curve"):
            split = rest[-1]
            overrides += [f"eval.split={split}", f"eval.policy={run}", f"out_dir={self.runs / cell}", "eval.videos=0"]
            if kind == "curve":  # an earlier checkpoint of the same run
                overrides += [f"eval.checkpoint={run / 'checkpoints' / f'step-{int(rest[1]):06d}'}"]
                overrides.remove(f"eval.policy={run}")
            if split == "test":
                states = list(self.spec.test_init_states)
                overrides += [f"eval.init_states=[{','.join(map(str, states))}]"]
            else:
                overrides += [f"eval.episodes={self.spec.validation_episodes}"]
        return load_recipe(ROOT / self.spec.recipe, overrides)

    def cells(self) -> list[str]:
        """Every cell, in the order they run: collections, then per seed its training chunks, curve, evaluations."""
        cfg = self.recipe("collect-task0")
        out = [f"collect-task{k}" for k in range(len(task_names(cfg)))]
        chunk, steps = int(self.spec.pretrain_chunk), int(cfg.train.steps)
        ends = [*range(chunk, steps, chunk), steps]
        for seed in self.spec.seeds:
            for end in ends:
                out.append(f"pretrain-s{seed}-{end}")
                if seed in self.spec.curve_seeds and end < steps:
                    out.append(f"curve-s{seed}-{end}-validation")
            out += [f"eval-s{seed}-validation", f"eval-s{seed}-test"]
        return out

    def cell_file(self, cell: str) -> Path:
        return self.results / "cells" / f"{cell}.json"

    def reads(self, cell: str) -> dict:
        """What ``cell`` reads of its recipe: a collection its ``env`` and ``data`` groups, training the groups
        that build and train the model too, an evaluation everything (the policy, the scenes, the protocol)."""
        cfg = recipe_dict(self.recipe(cell))
        groups = {"collect": ("env", "data"), "pretrain": ("env", "data", "model", "loss", "optim", "train")}
        kind = cell.split("-")[0]
        return {k: v for k, v in cfg.items() if k in groups[kind]} if kind in groups else cfg

    def digest(self, cell: str) -> str:
        """The sha256 of what ``cell`` reads (:meth:`reads`)."""
        return json_digest(self.reads(cell))

    def finished(self, cell: str) -> dict | None:
        """The cell's file where it holds today's recipe; ``None`` where it has none."""
        path = self.cell_file(cell)
        if not path.is_file():
            return None
        record = json.loads(path.read_text())
        if record["recipe_sha256"] != self.digest(cell):
            raise SystemExit(f"{path}: ran another recipe than today's plan gives; move it to cells/superseded/ "
                             "to run the cell again, or restore the plan")
        return record


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def restore_inputs(plan: Plan, cell: str) -> dict:
    """Regenerate what ``cell`` reads that a machine starting empty lacks, and say whether it is what the cells
    before it recorded.

    Stores and checkpoints stay out of git, so on a fresh machine a training or evaluation cell first re-collects
    each finished collection's task (the same seeds) and compares the store's digest with the one its cell
    committed. A training chunk whose run has no checkpoint trains from step 0 (the run's own schedule) and its
    earlier chunks' weights are compared after it (:func:`check_chunks`); an evaluation of a seed without its
    checkpoint trains the seed's whole run first. Returns what was regenerated and whether each digest matched.
    """
    from worldagen_rl.app.jobs import run_collect
    from worldagen_rl.train.pretrain import pretrain

    kind, *rest = cell.split("-")
    out: dict = {}
    if kind == "collect":
        return out
    collect = plan.recipe("collect-task0")
    for k, store in enumerate(store_paths(collect)):
        record = plan.finished(f"collect-task{k}")
        if record is None or (store / "meta.json").is_file():
            continue
        print(f"libero_quickstart: {cell} reads collect-task{k}'s store, absent here: collecting it again", flush=True)
        run_collect(collect, tasks=[k], progress=True)
        digest = json_digest(json.loads((store / "meta.json").read_text()))
        out.setdefault("stores", {})[f"collect-task{k}"] = {"store_sha256": digest,
                                                           "matches": digest == record["store_sha256"]}
    if kind in ("eval", "curve"):
        seed = rest[0]
        final = plan.recipe(f"pretrain-{seed}-0")
        step = int(rest[1]) if kind == "curve" else int(final.train.steps)
        if not (Path(final.out_dir) / "checkpoints" / f"step-{step:06d}").is_dir():
            print(f"libero_quickstart: {cell}: run {final.out_dir} has no step {step} here: training it again",
                  flush=True)
            pretrain(with_values(final, {"train": {"resume": True}}), progress=True)
            out["retrained"] = check_chunks(plan, seed, step)
    return out


def check_chunks(plan: Plan, seed: str, upto: int) -> dict:
    """Whether the weights of ``seed``'s checkpoints up to step ``upto`` are those its finished training cells
    committed (``weights_sha256``), by chunk cell."""
    from worldagen_rl.policy import WorldAgenPolicy

    run = Path(plan.recipe(f"pretrain-{seed}-0").out_dir)
    out = {}
    for cell in plan.cells():
        if not cell.startswith(f"pretrain-{seed}-") or int(cell.split("-")[-1]) > upto:
            continue
        record, ckpt = plan.finished(cell), run / "checkpoints" / f"step-{int(cell.split('-')[-1]):06d}"
        if record is not None and ckpt.is_dir():
            out[cell] = WorldAgenPolicy.from_pretrained(ckpt).weights_digest == record["weights_sha256"]
    return out


def run_cell(plan: Plan, cell: str) -> dict:
    """Run ``cell`` (resuming whatever of it is on disk, regenerating what it reads: :func:`restore_inputs`) and
    return its record."""
    from worldagen_rl.acting.evaluate import run_eval
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.app.jobs import peak_memory_mb, run_collect
    from worldagen_rl.train.pretrain import pretrain

    cfg = plan.recipe(cell)
    kind = cell.split("-")[0]
    record = {"cell": cell, "load_before": _load()}
    start = time.perf_counter()
    regenerated = restore_inputs(plan, cell)
    if kind == "collect":
        k = int(cell.removeprefix("collect-task"))
        (report,) = run_collect(cfg, tasks=[k], progress=True)
        store = store_paths(cfg)[k]
        record["figures"] = {key: report.to_dict()[key] for key in
                             ("env_name", "episodes_in_store", "attempts", "successes", "steps", "steps_per_second")}
        record["store_sha256"] = json_digest(json.loads((store / "meta.json").read_text()))
    elif kind == "pretrain":
        # one chunk of one run: resumed from its last checkpoint, stopped at the chunk's end (a checkpoint
        # step: the schedule is the whole run's, train.steps)
        end = int(cell.split("-")[-1])
        last = Path(cfg.out_dir) / "checkpoints" / "last"
        done = int(last.read_text().strip().removeprefix("step-")) if last.is_file() else 0
        stop = None if end >= cfg.train.steps else end - done
        summary = pretrain(with_values(cfg, {"train": {"resume": True}}), progress=True, stop_after=stop)
        record["figures"] = {k: v for k, v in summary.items() if isinstance(v, (int, float, str))}
        record["figures"]["losses"] = summary.get("losses")
        record["figures"]["resumed_from_step"] = done
        ckpt = Path(cfg.out_dir) / "checkpoints" / f"step-{end:06d}"
        record["weights_sha256"] = WorldAgenPolicy.from_pretrained(ckpt).weights_digest
        if done == 0 and end > int(plan.spec.pretrain_chunk):  # its earlier chunks ran on another machine
            regenerated["retrained"] = check_chunks(plan, cell.split("-")[1], end - 1)
    else:
        result = run_eval(cfg, progress=True)
        rows = result["tasks"]
        record["figures"] = {
            "split": result["split"], "overall": result["overall"],
            "per_task": [{"task": r["task"], "success": r["success"], "low": r["success_low"],
                          "high": r["success_high"], "episodes": r["episodes"], "seconds": r["seconds"],
                          "episode_length": r["episode_length"], "world_model_error": r["world_model_error"],
                          "per_episode": r["per_episode"]} for r in rows],
        }
        record["weights_sha256"] = rows[0]["policy_sha256"]
    if regenerated:
        record["regenerated"] = regenerated  # what a machine starting empty made again, and whether it matched
    record.update(
        seconds=round(time.perf_counter() - start, 1), peak_memory_mb=round(peak_memory_mb(), 1),
        load_after=_load(), host=platform.node(), processor=platform.processor() or platform.machine(),
        recipe_sha256=plan.digest(cell), recipe=plan.reads(cell), plan=str(plan.path.relative_to(ROOT)),
        command=" ".join(shlex.quote(a) for a in [Path(sys.executable).name, "-m", "benchmarks.libero_quickstart",
                                                  *sys.argv[1:]]),
        git_commit=git_commit(),
    )
    return record


def _commit(path: Path, message: str) -> None:
    subprocess.run(["git", "add", str(path)], cwd=ROOT, check=True)
    subprocess.run(["git", "commit", "-q", "-m", message, "--", str(path)], cwd=ROOT, check=True)


def table(plan: Plan) -> str:
    """The README of the results folder, from the cell files alone."""
    lines = ["# The LIBERO-Object quickstart, as committed cells", "",
             "Made by `python -m benchmarks.libero_quickstart --table` from `cells/` (plan: `plan.yaml`).", "",
             "| cell | figure | seconds | peak MiB | load before |", "| --- | --- | --- | --- | --- |"]
    pooled: dict[str, list[bool]] = {}
    for cell in plan.cells():
        path = plan.cell_file(cell)
        if not path.is_file():
            lines.append(f"| {cell} | not run yet | | | |")
            continue
        r = json.loads(path.read_text())
        f = r["figures"]
        if cell.startswith("collect"):
            figure = f"{f['episodes_in_store']} demos of {f['attempts']} attempts, {f['steps_per_second']:.1f} steps/s"
        elif cell.startswith("pretrain"):
            figure = f"steps {f['resumed_from_step']}-{f['steps']}, losses {f.get('losses')}"
        else:
            o = f["overall"]
            figure = f"{f['split']}: {o['success']:.1%} [{o['low']:.1%}, {o['high']:.1%}] of {o['episodes']}"
            if cell.startswith("eval"):  # the curve's earlier checkpoints are not pooled
                pooled.setdefault(f["split"], []).extend(e["success"] for t in f["per_task"] for e in t["per_episode"])
        lines.append(f"| {cell} | {figure} | {r['seconds']:.0f} | {r['peak_memory_mb']:.0f} | {r['load_before'][0]} |")
    for split, outcomes in pooled.items():
        rate = SuccessRate.of(outcomes)
        lines.append(f"\nPooled {split} success over the finished seeds: {rate.rate:.1%} [{rate.low:.1%}, "
                     f"{rate.high:.1%}] (Wilson 95%) of {rate.episodes} episodes.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", type=Path, default=PLAN)
    parser.add_argument("--only", choices=("collect", "pretrain", "curve", "eval"), help="run only cells of this kind")
    parser.add_argument("--limit", type=int, help="stop after this many cells")
    parser.add_argument("--commit", action="store_true", help="git-commit each finished cell file")
    parser.add_argument("--cells", action="store_true", help="list the cells and whether each is finished")
    parser.add_argument("--table", action="store_true", help="only write the table from the cells there are")
    args = parser.parse_args(argv)
    plan_path = args.plan.resolve()
    os.chdir(ROOT)
    plan = Plan(plan_path)
    if args.cells:
        for cell in plan.cells():
            print(f"{cell}: {'done' if plan.finished(cell) else 'pending'}")
        return 0
    ran = 0
    for cell in ([] if args.table else plan.cells()):
        if (args.only and not cell.startswith(args.only)) or plan.finished(cell) is not None:
            continue
        if args.limit is not None and ran >= args.limit:
            break
        print(f"libero_quickstart: {cell}", flush=True)
        record = run_cell(plan, cell)
        path = plan.cell_file(cell)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(record, indent=1) + "\n")
        if args.commit:
            _commit(path, f"libero quickstart: cell {cell} ({record['seconds']:.0f} s)")
        ran += 1
    readme = plan.results / "README.md"
    readme.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(readme, table(plan))
    print(readme.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
