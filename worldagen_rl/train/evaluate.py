"""Evaluation: roll the trained actor out through a TorchRL collector.

The env (batched when ``eval.workers > 1``) is wrapped with the same
transforms training used (state normalisation, instruction encoding) and
with :class:`~worldagen_rl.transforms.UnitHistory`, which builds the unit
TensorDict the model reads; the actor's chunks are executed step by step by
:class:`~worldagen_rl.transforms.UnitChunkExecutor`: open loop over each
unit's chunk by default; with ``eval.replan_interval < m`` or
``eval.temporal_ensemble`` it re-plans inside units on a sliding unit grid
(``UnitHistory(anchor="current")``, for models trained with
``data.random_start``). Reported: success rate with a 95%
interval, the chain length of chained tasks, episode length, the world
model's prediction error on the rollouts, a JSON file and a markdown table,
mp4 videos of the first episodes and a PNG grid of predicted next frames
beside the real ones. Seeds are fixed and saved: the same checkpoint and
seed give the same figures. Each task's figures (``<task>/success``,
``success_low``, ``success_high``, ``episode_length``, ``world_model_error``)
and its clips also go to the recipe's TorchRL logger (``logger.backend``,
experiment ``eval``), at the checkpoint's training step.

Faults: every rollout runs behind :class:`~worldagen_rl.envs.runtime.UnstablePhysics`,
so an episode whose physics goes unstable (NaN or exploding state, MuJoCo
bad-state warnings) in one env is ended, counted as failed and reported
(``unstable`` in the figures) while the other envs go on, and no NaN reaches
the model; an env worker process that dies stops the evaluation with a
one-line ``RuntimeError`` naming it, never a hang.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from worldagen_rl.envs.runtime import PHYSICS_UNSTABLE_KEY, SEED_KEY, close_env
from worldagen_rl.keys import IMAGE_KEY, SUBTASKS_DONE_KEY, SUCCESS_KEY
from worldagen_rl.recipe import changed_keys, eval_seed, flat_keys, load_recipe, save_recipe, task_names
from worldagen_rl.io import json_digest, sha256_file, write_atomic
from worldagen_rl.train.factory import check_trained_envs, make_policy_env
from worldagen_rl.train.metrics import SuccessRate, average_chain_length, markdown_table


@dataclass
class EpisodeResult:
    """One finished evaluation episode.

    Attributes:
        success: whether the task was solved (never for an unstable episode).
        length: env steps.
        subtasks_done: sub-tasks finished (chained tasks; else 0 or 1).
        seed_slot: the episode's index among its env's episodes.
        seed: the seed the episode was played from (``None`` when the env
            does not say, :data:`~worldagen_rl.envs.runtime.SEED_KEY`).
        unstable: the episode was ended by unstable physics (counted as failed).

    Examples:
        >>> EpisodeResult(success=False, length=3, unstable=True).unstable
        True
    """

    success: bool
    length: int
    subtasks_done: int = 0
    seed_slot: int = 0
    seed: int | None = None
    unstable: bool = False


@dataclass
class EvalResult:
    """Every episode of one task's evaluation, and what they add up to.

    :meth:`summary` is the task's row of ``eval.json``: the rates, and under
    ``per_episode`` each episode's seed, success, length, sub-tasks and
    ``unstable`` flag, in the order of ``episodes`` (seed order from a seeded eval).

    Examples:
        >>> r = EvalResult("toy/Reach", [EpisodeResult(True, 4, seed=7), EpisodeResult(False, 9, seed=8)])
        >>> r.summary()["success"], [e["seed"] for e in r.summary()["per_episode"] if not e["success"]]
        (0.5, [8])
    """

    task: str
    episodes: list[EpisodeResult]
    world_model_error: float | None = None
    seconds: float = 0.0

    @property
    def success(self) -> SuccessRate:
        return SuccessRate.of(e.success for e in self.episodes)

    def summary(self) -> dict:
        rate = self.success
        return {
            "task": self.task,
            "success": rate.rate,
            "success_low": rate.low,
            "success_high": rate.high,
            "episodes": rate.episodes,
            "chain_length": average_chain_length(e.subtasks_done for e in self.episodes),
            "episode_length": float(np.mean([e.length for e in self.episodes])) if self.episodes else 0.0,
            "world_model_error": self.world_model_error,
            "unstable": sum(e.unstable for e in self.episodes),
            "seconds": round(self.seconds, 1),
            # which scenes fail, not only how many (LeRobot's eval_info keeps the same per episode)
            "per_episode": [
                {"seed": e.seed, "success": e.success, "length": e.length,
                 "subtasks_done": e.subtasks_done, "unstable": e.unstable}
                for e in self.episodes
            ],
        }


def _finished_episodes(batch: TensorDictBase) -> list[tuple[int, EpisodeResult, int]]:
    """(env index, result, end position) of every episode that ends inside ``batch`` [E, T]."""
    done = batch.get(("next", "done")).squeeze(-1)
    success = batch.get(("next", SUCCESS_KEY)).squeeze(-1)
    step_count = batch.get(("next", "step_count")).squeeze(-1) if ("next", "step_count") in batch.keys(True) else None
    chain = batch.get(("next", SUBTASKS_DONE_KEY), None)
    unstable = batch.get(("next", *PHYSICS_UNSTABLE_KEY), None)
    seeds = batch.get(("next", *SEED_KEY), None)
    out = []
    for env_i, t in done.nonzero().tolist():
        length = int(step_count[env_i, t]) if step_count is not None else t + 1
        bad = bool(unstable[env_i, t].any()) if unstable is not None else False
        solved = bool(success[env_i, t]) and not bad
        out.append(
            (
                env_i,
                EpisodeResult(
                    success=solved,
                    length=length,
                    subtasks_done=int(chain[env_i, t].item()) if chain is not None else int(solved),
                    seed=int(seeds[env_i, t].item()) if seeds is not None else None,
                    unstable=bad,
                ),
                t,
            )
        )
    return out


def rollout_episodes(
    env,
    policy,
    episodes: int,
    *,
    frames_per_batch: int | None = None,
    keep_frames: int = 0,
    keep_rollouts: int = 0,
    progress: bool = True,
    desc: str = "eval",
    on_episodes: Callable[[int], None] | None = None,
    seeds: Sequence[int] | None = None,
) -> tuple[list[EpisodeResult], list[np.ndarray], list[TensorDictBase]]:
    """Run ``policy`` in ``env`` through a TorchRL ``Collector`` until ``episodes`` have ended.

    With ``seeds`` (an env from :func:`~worldagen_rl.train.factory.make_policy_env`,
    whose steps carry their episode's seed), the episodes are exactly those
    seeds, in their order, whatever the number of workers; an episode started
    from another seed is played but not counted. Without, episodes are taken in
    a fixed order (env index first, then time), so the same seeds give the same
    list whatever the timing of the workers, but not whatever their number. ``env``
    gets an :class:`~worldagen_rl.envs.runtime.UnstablePhysics` guard in front
    of its transforms (:func:`~worldagen_rl.envs.runtime.guard_physics`, once):
    an unstable episode ends as a failure with ``unstable=True`` and is
    neither kept as a rollout nor filmed.

    Args:
        on_episodes: called after each collected batch with the number of
            episodes finished so far (progress hooks, the soak benchmark).
        seeds: the episodes to play, by seed (``len(seeds) == episodes``).

    Returns:
        the episode results, the primary-camera frames of the first
        ``keep_frames`` episodes of env 0 (uint8 [T, H, W, 3] each), and the
        step TensorDicts of the first ``keep_rollouts`` finished episodes.

    Raises:
        RuntimeError: one line naming ``desc`` and the dead worker, when an
            env worker process dies; or naming a seed that no env will play.
        ValueError: ``seeds`` that are not ``episodes`` distinct seeds, or for an env
            that does not write :data:`~worldagen_rl.envs.runtime.SEED_KEY`.
    """
    from torchrl.collectors import Collector

    from worldagen_rl.envs.runtime import guard_physics, worker_died

    if seeds is not None:
        seeds = [int(s) for s in seeds]
        if len(seeds) != episodes or len(set(seeds)) != episodes:
            raise ValueError(f"{desc}: seeds must be {episodes} distinct seeds, got {len(seeds)} ({len(set(seeds))} distinct)")
        if SEED_KEY not in env.observation_spec.keys(True, True):
            raise ValueError(f"{desc}: seeds given but the env writes no {SEED_KEY}: build it with make_policy_env")
    env = guard_physics(env)
    num_envs = env.batch_size[0] if env.batch_size else 1
    per_env = -(-episodes // num_envs)
    frames_per_batch = frames_per_batch or 64 * num_envs
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1, split_trajs=False)
    results: list[list[EpisodeResult]] = [[] for _ in range(num_envs)]
    by_seed: dict[int, EpisodeResult] = {}
    wanted = set(seeds) if seeds is not None else set()

    def accept(env_i: int, result: EpisodeResult) -> bool:
        if seeds is None:
            return len(results[env_i]) < per_env
        return result.seed in wanted and result.seed not in by_seed

    def finished() -> bool:
        if seeds is None:
            return all(len(r) >= per_env for r in results)
        return len(by_seed) == episodes

    frames: list[np.ndarray] = []
    rollouts: list[TensorDictBase] = []
    pending = [[] for _ in range(num_envs)]  # env 0's frames and each env's steps of the running episode
    bar = tqdm(total=episodes, desc=desc, unit="ep", disable=not progress, dynamic_ncols=True)
    try:
        for batch in collector:
            if batch.ndim == 1:
                batch = batch.unsqueeze(0)
            ends = _finished_episodes(batch)
            starts = [0] * num_envs
            for env_i, result, t in sorted(ends, key=lambda e: (e[0], e[2])):
                piece = batch[env_i, starts[env_i] : t + 1]
                if accept(env_i, result):
                    result.seed_slot = len(results[env_i])
                    results[env_i].append(result)
                    if seeds is not None:
                        by_seed[result.seed] = result
                    bar.update(1)
                    if result.unstable:
                        tqdm.write(f"{desc}: env {env_i} episode {result.seed_slot} ended by unstable physics "
                                   f"at step {result.length}; counted as failed")
                    elif len(rollouts) < keep_rollouts:
                        rollouts.append(torch.cat([*pending[env_i], piece.clone()], 0) if pending[env_i] else piece.clone())
                    if env_i == 0 and len(frames) < keep_frames and not result.unstable:
                        steps = [*pending[0], piece]
                        imgs = torch.cat([s.get(IMAGE_KEY) for s in steps], 0)
                        frames.append(imgs.permute(0, 2, 3, 1).cpu().numpy())
                pending[env_i] = []
                starts[env_i] = t + 1
            for env_i in range(num_envs):
                if starts[env_i] < batch.shape[1] and (keep_rollouts or (env_i == 0 and keep_frames)):
                    pending[env_i].append(batch[env_i, starts[env_i] :].clone())
            if on_episodes is not None:
                on_episodes(sum(len(r) for r in results))
            if finished():
                break
            if seeds is not None:
                # each env's seeds only grow: a seed below every env's current one is never played
                current = batch.get(SEED_KEY).reshape(num_envs, -1).max(dim=1).values.min().item()
                lost = sorted(s for s in wanted - by_seed.keys() if s < current)
                if lost:
                    raise RuntimeError(f"{desc}: no env will play seed {lost[0]} any more (the envs are past it); "
                                       "the env's seed schedule skipped it")
    except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError) as err:
        if not worker_died(err):
            raise
        done = sum(len(r) for r in results)
        raise RuntimeError(
            f"{desc}: an env worker process died after {done} of {episodes} episodes ({type(err).__name__}: {err}); "
            "nothing was written, run the same command again (eval.workers=1 shows the env's own error)"
        ) from err
    finally:
        bar.close()
        try:
            collector.shutdown(close_env=False)  # the caller owns the env
        except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError, ValueError, OSError):
            pass  # a collector over a dead worker cannot shut down cleanly; the error above is the one to see
    if seeds is not None:
        return [by_seed[s] for s in seeds], frames, rollouts
    ordered = [r for env_results in results for r in env_results][:episodes]
    return ordered, frames, rollouts


def save_videos(frames: list[np.ndarray], folder: Path, fps: int = 20, scale: int = 4) -> list[Path]:
    """Write each episode's frames as an mp4 (nearest-neighbour upscaled for viewing)."""
    import imageio.v2 as imageio

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, clip in enumerate(frames):
        clip = clip.repeat(scale, axis=1).repeat(scale, axis=2)
        path = folder / f"episode_{i:03d}.mp4"
        imageio.mimwrite(path, list(clip), fps=fps, macro_block_size=1)
        paths.append(path)
    return paths


def write_results(results: list[dict], folder: Path, cfg: DictConfig | None = None, name: str = "eval") -> None:
    """JSON + markdown table (+ the resolved recipe) of per-task results."""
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
                "world-model error": "-" if r["world_model_error"] is None else f"{r['world_model_error']:.5f}",
                "unstable": r.get("unstable", 0),
            }
        )
    table = markdown_table(rows)
    write_atomic(folder / f"{name}.md", table + "\n")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    print(table)


def play_episodes(cfg: DictConfig, policy, task: str, seeds, *, shift=None, wrap=None, keep_frames: int = 0,
                  keep_rollouts: int = 0, progress: bool = True, desc: str | None = None):
    """Play ``policy`` in ``task`` from the episode ``seeds`` (consecutive), in the env evaluation builds.

    The one path by which evaluation, TTT's scenes, online TTT and shift
    detection act: :func:`~worldagen_rl.train.factory.make_policy_env`, then
    :func:`rollout_episodes`; the env is closed after, also after a dead worker.

    The env renders only the frames the policy reads (and those of the
    episodes' unit grid, which the world-model error of kept rollouts reads),
    every frame where videos are kept (``keep_frames``) or online TTT learns
    from the live frames (``wrap``).

    Args:
        shift: the scene's shift (``None``: the recipe's ``env.shift``).
        wrap: ``wrap(actor) -> policy`` acts instead of the actor (online TTT).

    Returns:
        :func:`rollout_episodes`' episodes, frames and rollouts.
    """
    seeds = [int(s) for s in seeds]
    env, actor = make_policy_env(cfg, policy, task, seed=seeds[0], shift=shift,
                                 render_all=bool(keep_frames) or wrap is not None)
    try:
        return rollout_episodes(env, wrap(actor) if wrap is not None else actor, len(seeds), seeds=seeds,
                                keep_frames=keep_frames, keep_rollouts=keep_rollouts, progress=progress,
                                desc=desc or f"eval {task}")
    finally:
        close_env(env)  # also after a dead worker: the live ones are stopped


def eval_task(cfg: DictConfig, policy, task_index: int, *, episodes: int | None = None, keep_frames: int = 0,
              keep_rollouts: int = 0, progress: bool = True) -> tuple[EvalResult, list, list]:
    """Roll ``policy`` out on task ``task_index`` of the recipe, seeds ``first + 1000 * task_index + k``.

    ``first`` is the split's first scene (:func:`~worldagen_rl.recipe.eval_seed`).

    Args:
        policy: the :class:`~worldagen_rl.policy.WorldAgenPolicy` (:func:`~worldagen_rl.train.factory.load_policy`,
            or :meth:`~worldagen_rl.policy.WorldAgenPolicy.acting_copy` during training).
        episodes: episodes to play. Defaults to ``eval.episodes``.

    Returns:
        the :class:`EvalResult` and :func:`rollout_episodes`' frames and rollouts.
    """
    episodes = episodes or cfg.eval.episodes
    task = task_names(cfg)[task_index]
    t0 = time.perf_counter()
    first = eval_seed(cfg) + 1000 * task_index
    played, frames, rollouts = play_episodes(cfg, policy, task, range(first, first + episodes), keep_frames=keep_frames,
                                             keep_rollouts=keep_rollouts, progress=progress, desc=f"eval {task}")
    return EvalResult(task, played, seconds=time.perf_counter() - t0), frames, rollouts


def unbuildable_env(cfg: DictConfig) -> str | None:
    """Why the recipe's envs cannot be built here (an unregistered name, a simulator not installed), or ``None``.

    Builds each env once (and closes it), with the RNGs left as they were.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> unbuildable_env(load_recipe(None, ["env.name=calvin/D"]))
        'calvin/D is not a registered env'
    """
    from worldagen_rl.envs.runtime import close_env
    from worldagen_rl.envs.registry import env_info, make_env
    from worldagen_rl.train.checkpoint import kept_rng
    from worldagen_rl.train.factory import env_kwargs

    for name in task_names(cfg):
        try:
            env_info(name)
        except ValueError:
            return f"{name} is not a registered env"
        try:
            with kept_rng():
                close_env(make_env(name, **env_kwargs(cfg)))
        except ImportError as err:
            return f"{name} cannot be built here ({str(err).splitlines()[0] if str(err) else type(err).__name__})"
    return None


def evaluate_during_training(cfg: DictConfig, parts, episodes: int) -> dict:
    """Evaluation inside pretraining (``train.eval_every``): the current weights, every task, no file written.

    Acts with a CPU copy of the policy's weights (:meth:`~worldagen_rl.policy.WorldAgenPolicy.acting_copy`)
    on ``episodes`` episodes per task from the eval seeds, with the python, numpy and torch
    RNGs as they were before (:func:`~worldagen_rl.train.checkpoint.kept_rng`): the
    training stream, hence its losses, is the same as without evaluation.

    Returns:
        ``success``, ``success_low``, ``success_high`` (Wilson 95%), ``episodes`` and
        ``episode_length`` pooled over the tasks, and each task's :meth:`EvalResult.summary`
        (without ``per_episode``) under ``tasks``.
    """
    from worldagen_rl.train.checkpoint import kept_rng

    device = next(parts.model.parameters()).device
    with kept_rng(device), torch.no_grad():
        acting = parts.policy.acting_copy()
        results = [eval_task(cfg, acting, i, episodes=episodes, progress=False)[0] for i in range(len(parts.tasks))]
    played = [e for r in results for e in r.episodes]
    rate = SuccessRate.of(e.success for e in played)
    tasks = [{k: v for k, v in r.summary().items() if k != "per_episode"} for r in results]
    return {"success": rate.rate, "success_low": rate.low, "success_high": rate.high, "episodes": rate.episodes,
            "episode_length": float(np.mean([e.length for e in played])) if played else 0.0, "tasks": tasks}


def _checkpoint_step(ckpt) -> int | None:
    """The training step of a checkpoint folder ``step-XXXXXX`` (``None`` for another name)."""
    name = Path(ckpt).name if ckpt is not None else ""
    return int(name[5:]) if name.startswith("step-") and name[5:].isdigit() else None


#: eval settings that say how an evaluation runs or what it shows, not what it measures (the policy's path and
#: adapter name are replaced by their digests)
_NOT_MEASURED = ("eval.workers", "eval.videos", "eval.checkpoint", "eval.policy", "eval.adapter")


def measured_with(cfg: DictConfig, identity: dict) -> dict:
    """What an evaluation's figures depend on: the policy's weights (and adapter), the env and eval settings.

    Flat ``{"env.size": 64, ..., "policy_sha256": ...}``, without what only says how it runs
    (``eval.workers``: the episodes are the same scenes whatever the workers) or what it shows.

    Examples:
        >>> cfg = load_recipe(None, ["eval.workers=2"])
        >>> with_ = measured_with(cfg, {"policy_sha256": "ab"})
        >>> with_["eval.episodes"], "eval.workers" in with_, with_["policy_sha256"]
        (50, False, 'ab')
    """
    settings = {**flat_keys(OmegaConf.to_container(cfg.env, resolve=True), "env."),
                **flat_keys(OmegaConf.to_container(cfg.eval, resolve=True), "eval.")}
    settings = {k: v for k, v in settings.items() if k not in _NOT_MEASURED}
    settings["policy_sha256"] = identity["policy_sha256"]
    settings["adapter_sha256"] = identity.get("adapter_sha256")
    return settings


def _legacy_differs(rows: list, cfg: DictConfig, identity: dict, seed: int, tasks: list[str]) -> list[str]:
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


def run_eval(cfg: DictConfig, *, progress: bool = True, checkpoint: str | None = None) -> dict:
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
    """
    from worldagen_rl.train.factory import load_policy, log_clips, make_logger

    seed = eval_seed(cfg)
    split = cfg.eval.split if cfg.eval.seed is None else "custom"
    torch.manual_seed(seed)
    policy = load_policy(cfg, checkpoint)  # refuses an env it was not trained on (unless eval.allow_other_env)
    envs = check_trained_envs(cfg, policy, policy.folder)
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
    results = []
    for task_i, task in enumerate(tasks):
        result, frames, rollouts = eval_task(cfg, policy, task_i, keep_frames=cfg.eval.videos,
                                             keep_rollouts=4 if cfg.eval.world_step else 0, progress=progress)
        if cfg.eval.world_step and rollouts:
            result.world_model_error, grid = policy.world_model_error(rollouts, return_grid=True)
            if grid is not None:
                out.mkdir(parents=True, exist_ok=True)
                grid.savefig(out / f"{task.replace('/', '_')}_world_model.png", dpi=120)
        save_videos(frames, out / "videos" / task.replace("/", "_"))
        results.append({**result.summary(), "split": split, "first_seed": seed + 1000 * task_i, **identity,
                        "other_env": task in envs["other_envs"]})
        if logger is not None:
            for key in ("success", "success_low", "success_high", "episode_length", "world_model_error"):
                if results[-1][key] is not None:
                    logger.log_scalar(f"{task}/{key}", results[-1][key], step=step)
            log_clips(logger, task, frames, step=step)
    write_results(results, out, cfg)
    return _summary(results, split)


__all__ = [
    "EpisodeResult", "EvalResult", "eval_task", "evaluate_during_training", "play_episodes", "rollout_episodes",
    "run_eval", "save_videos", "unbuildable_env", "write_results",
]
