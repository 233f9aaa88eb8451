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
seed give the same figures.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from worldagen_rl.keys import IMAGE_KEY, SUBTASKS_DONE_KEY, SUCCESS_KEY
from worldagen_rl.recipe import save_recipe
from worldagen_rl.train.metrics import SuccessRate, average_chain_length, markdown_table


@dataclass
class EpisodeResult:
    """One finished evaluation episode."""

    success: bool
    length: int
    subtasks_done: int = 0
    seed_slot: int = 0


@dataclass
class EvalResult:
    """Every episode of one task's evaluation, and what they add up to."""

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
            "seconds": round(self.seconds, 1),
        }


def _finished_episodes(batch: TensorDictBase) -> list[tuple[int, EpisodeResult, int]]:
    """(env index, result, end position) of every episode that ends inside ``batch`` [E, T]."""
    done = batch.get(("next", "done")).squeeze(-1)
    success = batch.get(("next", SUCCESS_KEY)).squeeze(-1)
    step_count = batch.get(("next", "step_count")).squeeze(-1) if ("next", "step_count") in batch.keys(True) else None
    chain = batch.get(("next", SUBTASKS_DONE_KEY), None)
    out = []
    for env_i, t in done.nonzero().tolist():
        length = int(step_count[env_i, t]) if step_count is not None else t + 1
        out.append(
            (
                env_i,
                EpisodeResult(
                    success=bool(success[env_i, t]),
                    length=length,
                    subtasks_done=int(chain[env_i, t].item()) if chain is not None else int(bool(success[env_i, t])),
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
) -> tuple[list[EpisodeResult], list[np.ndarray], list[TensorDictBase]]:
    """Run ``policy`` in ``env`` through a TorchRL ``Collector`` until ``episodes`` have ended.

    Episodes are taken in a fixed order (env index first, then time), so the
    same seeds give the same list whatever the timing of the workers.

    Returns:
        the episode results, the primary-camera frames of the first
        ``keep_frames`` episodes of env 0 (uint8 [T, H, W, 3] each), and the
        step TensorDicts of the first ``keep_rollouts`` finished episodes.
    """
    from torchrl.collectors import Collector

    num_envs = env.batch_size[0] if env.batch_size else 1
    per_env = -(-episodes // num_envs)
    frames_per_batch = frames_per_batch or 64 * num_envs
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1, split_trajs=False)
    results: list[list[EpisodeResult]] = [[] for _ in range(num_envs)]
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
                if len(results[env_i]) < per_env:
                    result.seed_slot = len(results[env_i])
                    results[env_i].append(result)
                    bar.update(1)
                    if len(rollouts) < keep_rollouts:
                        rollouts.append(torch.cat([*pending[env_i], piece.clone()], 0) if pending[env_i] else piece.clone())
                    if env_i == 0 and len(frames) < keep_frames:
                        steps = [*pending[0], piece]
                        imgs = torch.cat([s.get(IMAGE_KEY) for s in steps], 0)
                        frames.append(imgs.permute(0, 2, 3, 1).cpu().numpy())
                pending[env_i] = []
                starts[env_i] = t + 1
            for env_i in range(num_envs):
                if starts[env_i] < batch.shape[1] and (keep_rollouts or (env_i == 0 and keep_frames)):
                    pending[env_i].append(batch[env_i, starts[env_i] :].clone())
            if all(len(r) >= per_env for r in results):
                break
    finally:
        bar.close()
        collector.shutdown(close_env=False)  # the caller owns the env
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
    (folder / f"{name}.json").write_text(json.dumps(results, indent=2))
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
            }
        )
    table = markdown_table(rows)
    (folder / f"{name}.md").write_text(table + "\n")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    print(table)


def run_eval(cfg: DictConfig, *, progress: bool = True, checkpoint: str | None = None) -> dict:
    """``worldagen eval``: evaluate a checkpoint on every task of the recipe."""
    from worldagen_rl.train.factory import make_policy_env, load_trained

    torch.manual_seed(cfg.eval.seed)
    model, parts = load_trained(cfg, checkpoint or cfg.eval.checkpoint or None)
    out = Path(cfg.out_dir) / "eval"
    results = []
    outcomes = []  # every episode of every task, for the overall rate
    for task_i, task in enumerate(parts.tasks):
        t0 = time.perf_counter()
        env, policy = make_policy_env(cfg, parts, task, seed=cfg.eval.seed + 1000 * task_i)
        episodes, frames, rollouts = rollout_episodes(
            env, policy, cfg.eval.episodes, keep_frames=cfg.eval.videos, keep_rollouts=4 if cfg.eval.world_step else 0,
            progress=progress, desc=f"eval {task}",
        )
        env.close()
        result = EvalResult(task, episodes, seconds=time.perf_counter() - t0)
        outcomes += [e.success for e in episodes]
        if cfg.eval.world_step and rollouts:
            from worldagen_rl.train.factory import world_model_error

            result.world_model_error, grid = world_model_error(cfg, parts, rollouts, return_grid=True)
            if grid is not None:
                out.mkdir(parents=True, exist_ok=True)
                grid.savefig(out / f"{task.replace('/', '_')}_world_model.png", dpi=120)
        save_videos(frames, out / "videos" / task.replace("/", "_"))
        results.append(result.summary())
    rate = SuccessRate.of(outcomes)
    write_results(results, out, cfg)
    return {"tasks": results, "overall": {"success": rate.rate, "low": rate.low, "high": rate.high,
                                          "episodes": rate.episodes}}


__all__ = ["EpisodeResult", "EvalResult", "rollout_episodes", "run_eval", "save_videos", "write_results"]
