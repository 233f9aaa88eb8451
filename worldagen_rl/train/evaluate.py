"""Pretraining's use of acting: whether the recipe's envs can be built here, and evaluation during training.

Both keep the python, numpy and torch RNGs as they were
(:func:`~worldagen_rl.train.checkpoint.kept_rng`), so the training stream is
the same with or without them. The evaluation itself is acting's
(:func:`~worldagen_rl.acting.rollout.eval_task`; ``worldagen eval`` is
:func:`~worldagen_rl.acting.evaluate.run_eval`).
"""

from __future__ import annotations

import numpy as np
import torch

from worldagen_rl.acting.metrics import SuccessRate
from worldagen_rl.acting.policy_env import env_kwargs
from worldagen_rl.acting.rollout import eval_task
from worldagen_rl.envs.registry import env_info, make_env
from worldagen_rl.envs.runtime import close_env
from worldagen_rl.recipe import Recipe, task_names
from worldagen_rl.train.checkpoint import kept_rng


def unbuildable_env(cfg: Recipe) -> str | None:
    """Why the recipe's envs cannot be built here (an unregistered name, a simulator not installed), or ``None``.

    Builds each env once (and closes it), with the RNGs left as they were.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> unbuildable_env(load_recipe(None, ["env.name=calvin/D"]))
        'calvin/D is not a registered env'
    """
    for name in task_names(cfg):
        try:
            env_info(name)
        except ValueError:
            return f"{name} is not a registered env"
        try:
            with kept_rng():
                close_env(make_env(name, **env_kwargs(cfg.env)))
        except ImportError as err:
            return f"{name} cannot be built here ({str(err).splitlines()[0] if str(err) else type(err).__name__})"
    return None


def evaluate_during_training(cfg: Recipe, parts, episodes: int) -> dict:
    """Evaluation inside pretraining (``train.eval_every``): the current weights, every task, no file written.

    Acts with a CPU copy of the policy's weights (:meth:`~worldagen_rl.policy.WorldAgenPolicy.acting_copy`)
    on ``episodes`` episodes per task from the eval seeds, with the python, numpy and torch
    RNGs as they were before (:func:`~worldagen_rl.train.checkpoint.kept_rng`): the
    training stream, hence its losses, is the same as without evaluation.

    Returns:
        ``success``, ``success_low``, ``success_high`` (Wilson 95%), ``episodes`` and
        ``episode_length`` pooled over the tasks, and each task's :meth:`~worldagen_rl.acting.rollout.EvalResult.summary`
        (without ``per_episode``) under ``tasks``.
    """
    device = next(parts.model.parameters()).device
    with kept_rng(device), torch.no_grad():
        acting = parts.policy.acting_copy()
        results = [eval_task(cfg, acting, i, episodes=episodes, progress=False)[0] for i in range(len(parts.tasks))]
    played = [e for r in results for e in r.episodes]
    rate = SuccessRate.of(e.success for e in played)
    tasks = [{k: v for k, v in r.summary().items() if k != "per_episode"} for r in results]
    return {"success": rate.rate, "success_low": rate.low, "success_high": rate.high, "episodes": rate.episodes,
            "episode_length": float(np.mean([e.length for e in played])) if played else 0.0, "tasks": tasks}


__all__ = ["evaluate_during_training", "unbuildable_env"]
