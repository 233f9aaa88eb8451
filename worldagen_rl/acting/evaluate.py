"""``worldagen eval``: evaluate a policy on every task of the recipe, and never write over a finished evaluation.

Each task's episodes are played by :func:`~worldagen_rl.acting.rollout.eval_task`
from the split's fixed seeds. Reported: success rate with a 95%
interval, the chain length of chained tasks, episode length, the world
model's prediction error on the rollouts, a JSON file and a markdown table,
mp4 videos of the first episodes and a PNG grid of predicted next frames
beside the real ones. Seeds are fixed and saved: the same checkpoint and
seed give the same figures. Each task's figures (``<task>/success``,
``success_low``, ``success_high``, ``episode_length``, ``world_model_error``)
and its clips also go to the recipe's TorchRL logger (``logger.backend``,
experiment ``eval``), at the checkpoint's training step.
"""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

from worldagen_rl.acting.loggers import log_clips, make_logger
from worldagen_rl.acting.metrics import SuccessRate, markdown_table
from worldagen_rl.acting.policy_env import load_checked_policy
from worldagen_rl.acting.ray_backend import RayEpisodes
from worldagen_rl.acting.rollout import eval_task, play_episodes, save_videos
from worldagen_rl.io import json_digest, sha256_file, write_atomic
from worldagen_rl.objectives.world_error import PIXEL_MSE
from worldagen_rl.recipe import (Recipe, changed_keys, eval_seed, flat_keys, recipe_dict, save_recipe,
                                 task_names)


def write_results(results: list[dict], folder: Path, cfg: Recipe | None = None, name: str = "eval", *,
                  error_unit: str = PIXEL_MSE) -> None:
    """JSON + markdown table (+ the resolved recipe) of per-task results.

    The table's world-model error column names ``error_unit`` (the policy's
    :meth:`~worldagen_rl.policy.WorldAgenPolicy.error_unit`); the JSON keeps the plain number.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> row = {"task": "toy/Reach", "success": 0.5, "success_low": 0.1, "success_high": 0.9, "episodes": 2,
        ...        "chain_length": 1.0, "episode_length": 9.0, "world_model_error": 0.01234}
        >>> folder = Path(tempfile.mkdtemp())
        >>> write_results([row], folder)  # doctest: +ELLIPSIS
        | task | ... | world-model error (pixel MSE) | unstable |
        ...
        >>> json.loads((folder / "eval.json").read_text())[0]["world_model_error"]
        0.01234
    """
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / f"{name}.json", json.dumps(results, indent=2))  # a killed run leaves no torn file
    rows = []
    for r in results:
        rows.append(
            {
                "task": r["task"],
                "success [95% CI]": f"{100 * r['success']:.1f}% [{100 * r['success_low']:.1f}, {100 * r['success_high']:.1f}]",
                "episodes": r["episodes"],
                "chain length": f"{r['chain_length']:.2f}",
                "episode length": f"{r['episode_length']:.1f}",
                f"world-model error ({error_unit})":
                    "-" if r["world_model_error"] is None else f"{r['world_model_error']:.5f}",
                "unstable": r.get("unstable", 0),
            }
        )
    table = markdown_table(rows)
    write_atomic(folder / f"{name}.md", table + "\n")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    print(table)


def _checkpoint_step(ckpt) -> int | None:
    """The training step of a checkpoint folder ``step-XXXXXX`` (``None`` for another name)."""
    name = Path(ckpt).name if ckpt is not None else ""
    return int(name[5:]) if name.startswith("step-") and name[5:].isdigit() else None


#: eval settings that say how an evaluation runs or what it shows, not what it measures (the policy's path and
#: adapter name are replaced by their digests)
_NOT_MEASURED = ("eval.workers", "eval.videos", "eval.checkpoint", "eval.policy", "eval.adapter", "eval.backend")


def measured_with(cfg: Recipe, identity: dict) -> dict:
    """What an evaluation's figures depend on: the policy's weights (and adapter), the env and eval settings.

    Flat ``{"env.size": 64, ..., "policy_sha256": ...}``, without what only says how it runs
    (``eval.workers``, ``eval.backend``: the episodes are the same scenes whatever plays them) or what it shows.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> cfg = load_recipe(None, ["eval.workers=2"])
        >>> with_ = measured_with(cfg, {"policy_sha256": "ab"})
        >>> with_["eval.episodes"], "eval.workers" in with_, with_["policy_sha256"]
        (50, False, 'ab')
    """
    settings = {**flat_keys(recipe_dict(cfg.env), "env."),
                **flat_keys(recipe_dict(cfg.eval), "eval.")}
    settings = {k: v for k, v in settings.items() if k not in _NOT_MEASURED}
    settings["policy_sha256"] = identity["policy_sha256"]
    settings["adapter_sha256"] = identity.get("adapter_sha256")
    return settings


def _legacy_differs(rows: list, cfg: Recipe, identity: dict, seed: int, tasks: list[str]) -> list[str]:
    """What an ``eval.json`` from before ``measured_with`` says of itself that differs from today's run."""
    want = [(task, cfg.eval.episodes, seed + 1000 * i, identity["policy"], cfg.eval.adapter or None)
            for i, task in enumerate(tasks)]
    have = [(r.get("task"), r.get("episodes"), r.get("first_seed"), r.get("policy", identity["policy"]),
             r.get("adapter")) for r in rows]
    names = ("task", "eval.episodes", "first seed", "policy", "eval.adapter")
    return sorted({n for w, h in zip(want, have) for n, a, b in zip(names, w, h) if a != b}
                  | ({"tasks"} if len(want) != len(have) else set()))


def _summary(rows: list[dict], split: str) -> dict:
    outcomes = [e["success"] for r in rows for e in r.get("per_episode", [])]
    rate = SuccessRate.of(outcomes)
    return {"tasks": rows, "split": split,
            "overall": {"success": rate.rate, "low": rate.low, "high": rate.high, "episodes": rate.episodes}}


def _finished(out: Path, today: dict, legacy: Callable[[list], list[str]]) -> list[dict] | None:
    """The rows of ``out/eval.json`` if it measured what this run would, else ``None``; an ``eval.json`` of
    another evaluation is moved to ``out/superseded/`` first (a finished result is never written over)."""
    file = out / "eval.json"
    if not file.is_file():
        return None
    try:
        rows = json.loads(file.read_text())
        stored = [r.get("measured_with") for r in rows]
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError):
        rows, stored = None, [None]
    if rows is not None and all(s is not None for s in stored):
        differs = sorted({k for s in stored for k in changed_keys(s, today)})
    elif rows is not None:
        differs = legacy(rows)
        if not differs:
            warnings.warn(f"{file}: written before evaluations recorded what they measured; kept, as its policy, "
                          "tasks, episodes and seeds are this run's", stacklevel=3)
    else:
        differs = ["an unreadable file"]
    if not differs:
        return rows
    kept = out / "superseded" / f"eval-{json_digest(rows)[:12]}"
    kept.mkdir(parents=True, exist_ok=True)
    for name in ("eval.json", "eval.md", "recipe.json"):
        if (out / name).is_file():
            shutil.move(str(out / name), str(kept / name))
    print(f"{file}: another evaluation ({', '.join(differs[:4])}{', ...' if len(differs) > 4 else ''} differ); "
          f"moved to {kept}, not written over")
    return None


def run_eval(cfg: Recipe, *, progress: bool = True, checkpoint: str | None = None) -> dict:
    """``worldagen eval``: evaluate a policy on every task of the recipe.

    The policy is ``eval.policy`` (a policy folder, or a run folder's last
    checkpoint), else ``eval.checkpoint`` or ``out_dir``'s last checkpoint; with
    ``eval.adapter`` it acts with that saved adapter. The scenes are those of
    ``eval.split`` (validation by default; ``eval.split=test`` for reported
    figures only), or from ``eval.seed`` when it is set; each task's row of
    ``eval.json`` names its split and first seed.

    An env the policy was not trained on (its ``trained_on``; a shift of a trained
    env is not another env) is refused before any work unless ``eval.allow_other_env=true``.
    Each row records what made it: the policy folder and its weights' sha256
    (``policy_sha256``), the envs it was trained on (``trained_on``), whether
    another env was allowed (``allow_other_env``) and whether this task is one
    (``other_env``), and with an adapter its name, file and sha256, and under
    ``measured_with`` what its figures depend on (:func:`measured_with`).

    A finished ``eval.json`` is never written over: where it measured what this
    run would (the same weights, adapter, scenes and settings) its figures are
    returned and 0 episodes played; else it is moved to ``eval/superseded/``
    first. One from before ``measured_with`` counts as this run's where its
    policy, tasks, episodes and seeds are (with a one-line notice).

    With ``eval.backend=ray`` each task's episodes are Ray tasks of ``ray.shard_episodes`` seeds
    (:class:`~worldagen_rl.acting.ray_backend.RayEpisodes`): the same episodes and figures, and each
    row records under ``workers`` which host and processor played which seeds.
    """
    seed = eval_seed(cfg)
    split = cfg.eval.split if cfg.eval.seed is None else "custom"
    torch.manual_seed(seed)
    # refuses an env it was not trained on (unless eval.allow_other_env); envs: that one check's record
    policy, envs = load_checked_policy(cfg, checkpoint)
    identity = {"policy": str(policy.folder), "policy_sha256": policy.weights_digest,
                "trained_on": envs["trained_on"], "allow_other_env": envs["allow_other_env"]}
    if cfg.eval.adapter:
        identity.update(adapter=cfg.eval.adapter, adapter_file=str(policy.adapter_path),
                        adapter_sha256=sha256_file(policy.adapter_path))
    out = Path(cfg.out_dir) / "eval"
    today = measured_with(cfg, identity)
    tasks = task_names(cfg)
    kept = _finished(out, today, lambda rows: _legacy_differs(rows, cfg, identity, seed, tasks))
    if kept is not None:  # the same policy, scenes and settings: the figures are those already measured
        print(f"{out / 'eval.json'}: this evaluation is finished (the same policy, scenes and settings); 0 episodes played")
        return _summary(kept, split)
    identity["measured_with"] = today
    logger = make_logger(cfg.logger, Path(cfg.out_dir), "eval")
    step = _checkpoint_step(policy.folder)
    play = RayEpisodes(cfg, policy) if cfg.eval.backend == "ray" else play_episodes
    results = []
    for task_i, task in enumerate(tasks):
        result, frames, rollouts = eval_task(cfg, policy, task_i, keep_frames=cfg.eval.videos,
                                             keep_rollouts=4 if cfg.eval.world_step else 0, progress=progress,
                                             play=play)
        if cfg.eval.world_step and rollouts:
            error, grid = policy.world_model_error(rollouts, return_grid=True)
            result.world_model_error = error.value
            if grid is not None:
                out.mkdir(parents=True, exist_ok=True)
                grid.savefig(out / f"{task.replace('/', '_')}_world_model.png", dpi=120)
        save_videos(frames, out / "videos" / task.replace("/", "_"))
        results.append({**result.summary(), "split": split, "first_seed": seed + 1000 * task_i, **identity,
                        "other_env": task in envs["other_envs"]})
        if play is not play_episodes:  # which host and processor played which seeds
            results[-1]["workers"] = play.workers
        if logger is not None:
            for key in ("success", "success_low", "success_high", "episode_length", "world_model_error"):
                if results[-1][key] is not None:
                    logger.log_scalar(f"{task}/{key}", results[-1][key], step=step)
            log_clips(logger, task, frames, step=step)
    write_results(results, out, cfg, error_unit=policy.error_unit())
    return _summary(results, split)


__all__ = ["measured_with", "run_eval", "write_results"]
