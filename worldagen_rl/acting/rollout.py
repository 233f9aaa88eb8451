"""Rollouts: the policy acts in its env through a TorchRL collector, episode by episode, from fixed seeds.

:func:`play_episodes` is the one path by which evaluation, TTT's scenes,
online TTT and shift detection act: the env of
:func:`~worldagen_rl.acting.policy_env.make_policy_env` (batched when
``eval.workers > 1``), wrapped with the transforms training used and with
:class:`~worldagen_rl.transforms.UnitHistory`, which builds the unit
TensorDict the model reads; the actor's chunks are executed step by step by
:class:`~worldagen_rl.transforms.UnitChunkExecutor`: open loop over each
unit's chunk by default; with ``eval.replan_interval < m`` or
``eval.temporal_ensemble`` it re-plans inside units on a sliding unit grid
(``UnitHistory(anchor="current")``, for models trained with
``data.random_start``). Each episode's result (:class:`EpisodeResult`:
success, length, sub-tasks, seed) is kept in seed order (:class:`EvalResult`).

Faults: every rollout runs behind :class:`~worldagen_rl.envs.runtime.UnstablePhysics`,
so an episode whose physics goes unstable (NaN or exploding state, MuJoCo
bad-state warnings) in one env is ended, counted as failed and reported
(``unstable`` in the figures) while the other envs go on, and no NaN reaches
the model; an env worker process that dies stops the rollout with a
one-line ``RuntimeError`` naming it, never a hang.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from worldagen_rl.acting.metrics import SuccessRate, average_chain_length
from worldagen_rl.acting.policy_env import make_policy_env
from worldagen_rl.acting.protocol import episode_starts
from worldagen_rl.envs.runtime import PHYSICS_UNSTABLE_KEY, SEED_KEY, close_env, guard_physics, worker_died
from worldagen_rl.keys import IMAGE_KEY, SUBTASKS_DONE_KEY, SUCCESS_KEY
from worldagen_rl.recipe import Recipe, eval_seed, task_names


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
        init_state: the benchmark's official initial state it started from
            (:mod:`worldagen_rl.acting.protocol`); ``None`` for a scene drawn from its seed.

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
    init_state: int | None = None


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
                 "subtasks_done": e.subtasks_done, "unstable": e.unstable,
                 **({"init_state": e.init_state} if e.init_state is not None else {})}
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

    With ``seeds`` (an env from :func:`~worldagen_rl.acting.policy_env.make_policy_env`,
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


def play_episodes(cfg: Recipe, policy, task: str, seeds, *, shift=None, wrap=None, keep_frames: int = 0,
                  keep_rollouts: int = 0, progress: bool = True, desc: str | None = None,
                  scene_seed: int | None = None, starts: dict | None = None):
    """Play ``policy`` in ``task`` from the episode ``seeds`` (consecutive), in the env evaluation builds.

    The one path by which evaluation, TTT's scenes, online TTT and shift
    detection act: :func:`~worldagen_rl.acting.policy_env.make_policy_env`, then
    :func:`rollout_episodes`; the env is closed after, also after a dead worker.

    The env renders only the frames the policy reads (and those of the
    episodes' unit grid, which the world-model error of kept rollouts reads),
    every frame where videos are kept (``keep_frames``) or online TTT learns
    from the live frames (``wrap``).

    Args:
        shift: the scene's shift (``None``: the recipe's ``env.shift``).
        wrap: ``wrap(actor) -> policy`` acts instead of the actor (online TTT).
        scene_seed: the seed the env is built from (``None``: the first of ``seeds``): a shard of a
            task's seeds gives the task's first, so that a shift with a range is the same scene.
        starts: how a benchmark with official initial states starts the episodes
            (:func:`~worldagen_rl.envs.registry.start_kwargs`; default: seeded draws).

    Returns:
        :func:`rollout_episodes`' episodes, frames and rollouts.
    """
    seeds = [int(s) for s in seeds]
    env, actor = make_policy_env(cfg, policy, task, seed=seeds[0], shift=shift, scene_seed=scene_seed,
                                 render_all=bool(keep_frames) or wrap is not None, starts=starts)
    try:
        return rollout_episodes(env, wrap(actor) if wrap is not None else actor, len(seeds), seeds=seeds,
                                keep_frames=keep_frames, keep_rollouts=keep_rollouts, progress=progress,
                                desc=desc or f"eval {task}")
    finally:
        close_env(env)  # also after a dead worker: the live ones are stopped


def eval_task(cfg: Recipe, policy, task_index: int, *, episodes: int | None = None, keep_frames: int = 0,
              keep_rollouts: int = 0, progress: bool = True,
              play: Callable = play_episodes) -> tuple[EvalResult, list, list]:
    """Roll ``policy`` out on task ``task_index`` of the recipe, seeds ``first + 1000 * task_index + k``.

    ``first`` is the split's first scene (:func:`~worldagen_rl.recipe.eval_seed`). On the
    test split of a benchmark with official initial states, episode ``k`` plays the
    ``k``-th of ``eval.init_states`` (:func:`~worldagen_rl.acting.protocol.episode_starts`).

    Args:
        policy: the :class:`~worldagen_rl.policy.WorldAgenPolicy` (:func:`~worldagen_rl.acting.policy_env.load_policy`,
            or :meth:`~worldagen_rl.policy.WorldAgenPolicy.acting_copy` during training).
        episodes: episodes to play. Defaults to ``eval.episodes``.
        play: what plays them, :func:`play_episodes`' signature. Defaults to :func:`play_episodes`
            (:class:`~worldagen_rl.acting.ray_backend.RayEpisodes` plays them on Ray).

    Returns:
        the :class:`EvalResult` and :func:`rollout_episodes`' frames and rollouts.
    """
    episodes = episodes or cfg.eval.episodes
    task = task_names(cfg)[task_index]
    t0 = time.perf_counter()
    starts = episode_starts(cfg.eval, task, eval_seed(cfg) + 1000 * task_index, episodes)
    played, frames, rollouts = play(cfg, policy, task, starts.seeds, keep_frames=keep_frames,
                                    keep_rollouts=keep_rollouts, progress=progress, desc=f"eval {task}",
                                    starts=starts.env_kwargs)
    for episode in played:
        episode.init_state = starts.state_of(episode.seed)
    return EvalResult(task, played, seconds=time.perf_counter() - t0), frames, rollouts


__all__ = ["EpisodeResult", "EvalResult", "eval_task", "play_episodes", "rollout_episodes", "save_videos"]
