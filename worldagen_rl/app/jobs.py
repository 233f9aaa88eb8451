"""The jobs behind ``worldagen collect`` and ``worldagen quickstart``."""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path

from worldagen_rl.recipe import Recipe, RecipeError, save_recipe, scene_kwargs, store_paths, task_names, with_values
from worldagen_rl.acting.metrics import markdown_table


def run_collect(cfg: Recipe, *, progress: bool = True, env_factory=None, tasks=None) -> list:
    """Collect expert demonstrations for every task of the recipe into ``data.store``.

    With several tasks, each task gets a sub-store ``data.store/<task>``, and the
    window sampler reads them together. ``env.shift`` is applied: the experts act in
    the shifted scene (one scene, drawn from ``data.seed`` where the spec gives a
    range), which the store records, so a resumed collection keeps it.
    ``data.store/collect_recipe.json`` is written when episodes were added, and
    left as it is when the stores already held what was asked.

    Keyword Args:
        progress: show a bar per task. Defaults to ``True``.
        env_factory: passed to :func:`~worldagen_rl.data.collect.collect_demos`
            (tests); ``None``: the registry's envs. Defaults to ``None``.
        tasks: indices into the recipe's tasks to collect now (each store exactly as a
            whole run fills it: task ``i`` keeps its seeds); ``None``: every task. Defaults to ``None``.

    Raises:
        RecipeError: a store could not be filled in its attempts (the message
            says how many episodes it holds of how many, and why), or ``env.shift``
            is not a valid shift.
    """
    import warnings

    from worldagen_rl.data.collect import collect_demos
    from worldagen_rl.envs.shifts import make_shift

    spec = dict(cfg.env.shift) or None
    try:
        scene = make_shift(spec, seed=cfg.data.seed) if spec else None
    except ValueError as err:
        raise RecipeError(f"recipe: env.shift: {err}") from None
    reports = []
    for i, (name, store) in enumerate(zip(task_names(cfg), store_paths(cfg))):
        if tasks is not None and i not in tasks:
            continue
        report = collect_demos(
            name,
            store,
            cfg.data.episodes,
            workers=cfg.data.workers,
            seed=cfg.data.seed + 1_000_000 * i,
            action_noise=cfg.data.action_noise,
            missed_grasps=cfg.data.missed_grasps,
            keep_failed=cfg.data.keep_failed,
            stop_after_success=cfg.data.stop_after_success,
            cameras=tuple(cfg.env.cameras) or None,
            size=cfg.env.size,
            max_steps=cfg.env.horizon,
            env_kwargs=scene_kwargs(cfg.env, scene) or None,
            env_factory=env_factory,
            progress=progress,
        )
        reports.append(report)
        if report.episodes_before > cfg.data.episodes:
            warnings.warn(f"{store}: holds {report.episodes_before} episodes of {name}, more than the "
                          f"data.episodes={cfg.data.episodes} asked for; pretraining reads all of them", stacklevel=2)
        if report.episodes_in_store < cfg.data.episodes:
            if report.kept:
                _save_collect_recipe(cfg)
            unstable = len(report.unstable)
            failed = report.attempts - report.successes - unstable
            raise RecipeError(
                f"recipe: data.episodes: {store} holds {report.episodes_in_store} of the {cfg.data.episodes} "
                f"{name} episodes asked for: this run's {report.attempts} attempts added {report.kept} "
                f"({failed} failed, {unstable} unstable); run it again to go on, or ease the task "
                "(data.action_noise, env.shift) or set data.keep_failed=true"
            )
    if any(r.kept for r in reports) or not (Path(cfg.data.store) / "collect_recipe.json").is_file():
        _save_collect_recipe(cfg)
    return reports


def _save_collect_recipe(cfg: Recipe) -> None:
    Path(cfg.data.store).mkdir(parents=True, exist_ok=True)
    save_recipe(cfg, Path(cfg.data.store) / "collect_recipe.json")


def peak_memory_mb() -> float:
    """Peak resident memory of this process and its finished children, in MiB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024


def quickstart_recipe() -> Path:
    """The quickstart's recipe, ``recipes/lift/quickstart.yaml``: what ``worldagen quickstart`` runs without one.

    Found beside the package (the checkout an editable install or ``PYTHONPATH`` points at), as
    ``worldagen bench`` finds the benchmarks.

    Raises:
        RecipeError: the package is not in a checkout (a plain wheel ships no recipes).

    Examples:
        >>> quickstart_recipe().relative_to(quickstart_recipe().parents[2]).as_posix()
        'recipes/lift/quickstart.yaml'
    """
    path = Path(__file__).resolve().parents[2] / "recipes" / "lift" / "quickstart.yaml"
    if not path.is_file():
        raise RecipeError(f"quickstart: no recipe given and no {path} beside the package (an install without the "
                          "checkout's recipes/); pass a recipe: worldagen quickstart RECIPE.yaml")
    return path


def quickstart(cfg: Recipe, *, progress: bool = True) -> dict:
    """Collect expert demonstrations, pretrain the tiny model and evaluate it.

    Its recipe, ``recipes/lift/quickstart.yaml`` (:func:`quickstart_recipe`, what
    ``worldagen quickstart`` runs without one), does Lift from two 64 px cameras and
    proprioception: 100 demonstrations, 600 optimiser steps, 50 evaluation
    episodes on seeds never used for demonstrations.
    Every stage resumes if the command is run again after a kill.
    """
    from worldagen_rl.acting.evaluate import run_eval
    from worldagen_rl.train.pretrain import pretrain

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    t = time.perf_counter()
    run_collect(cfg, progress=progress)
    times["collect_s"] = time.perf_counter() - t
    t = time.perf_counter()
    resumed = with_values(cfg, {"train": {"resume": True}})
    train_summary = pretrain(resumed, progress=progress)
    times["pretrain_s"] = time.perf_counter() - t
    t = time.perf_counter()
    result = run_eval(cfg, progress=progress)
    times["eval_s"] = time.perf_counter() - t
    summary = {
        "task": cfg.env.name,
        "success": result["overall"]["success"],
        "episodes": result["overall"]["episodes"],
        "train_steps": train_summary["steps"],
        "units_per_s": round(train_summary["units_per_s"], 1),
        **{k: round(v, 1) for k, v in times.items()},
        "total_s": round(sum(times.values()), 1),
        "peak_memory_mb": round(peak_memory_mb(), 1),
    }
    (out / "quickstart.json").write_text(json.dumps(summary, indent=2))
    print()
    print(markdown_table([summary]))
    return summary
