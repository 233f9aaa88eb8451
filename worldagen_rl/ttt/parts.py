"""The parts of a TTT run from a recipe and a pretrained policy: envs, windows, held-out data, evaluation.

The loop (:func:`~worldagen_rl.ttt.loop.run_scenes`) takes a :class:`~worldagen_rl.ttt.settings.TTTParts`:
the model and the factories it needs. :func:`ttt_parts` builds them from a recipe and a pretrained checkpoint
through acting: the policy in its env (``worldagen_rl.acting.policy_env``) and its rollouts
(``worldagen_rl.acting.rollout``), each factory a method of one :class:`RecipeParts`; tests build small ones by
hand. A scene's data are seeded apart (:data:`EXPLORE_SEED`, ...), so that exploration, detection, held-out
demonstrations, the policy's own held-out rollouts and evaluation never share an episode.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch

from worldagen_rl.acting.policy_env import load_policy, make_policy_env
from worldagen_rl.acting.rollout import EvalResult, play_episodes
from worldagen_rl.data.collect import collect_demos
from worldagen_rl.data.store import StoreError, TrajectoryStore
from worldagen_rl.envs.runtime import close_env, guard_physics
from worldagen_rl.errors import RecipeError
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.recipe import eval_seed, scene_kwargs, task_names
from worldagen_rl.ttt.detect import live_errors
from worldagen_rl.ttt.explore import ExplorationWindows, exploration_collector, exploration_policy
from worldagen_rl.ttt.identity import before_key, recipe_values
from worldagen_rl.ttt.settings import TTTParts, scene_name

__all__ = ["DETECT_SEED", "EXPLORE_SEED", "HELDOUT_SEED", "ROLLOUT_SEED", "RecipeParts", "exploration_lock",
           "heldout_windows", "policy_parts", "shutdown_collector", "ttt_parts", "ttt_policy"]

#: seed offsets of a scene's data, so that exploration, held-out demonstrations,
#: evaluation and the pretraining demonstrations (``data.seed + k``) never share an episode
EXPLORE_SEED = 50_000
DETECT_SEED = 60_000
HELDOUT_SEED = 70_000
ROLLOUT_SEED = 80_000


def ttt_parts(cfg, checkpoint: str | None = None) -> TTTParts:
    """The :class:`~worldagen_rl.ttt.settings.TTTParts` of a recipe, through acting (:class:`RecipeParts`).

    The model is the policy's (``load_policy``: ``eval.policy``, a policy or run folder, else the run's last
    checkpoint), whose unit layout, scaling and instruction encoding every part uses; its adapters are saved
    in the policy folder's ``adapters/``, the figures before TTT kept in ``<ttt.heldout_dir>/before``.

    Raises:
        RecipeError: the recipe sets ``eval.adapter`` (TTT adapts the pretrained policy itself).
    """
    return policy_parts(cfg, ttt_policy(cfg, checkpoint))


def ttt_policy(cfg, checkpoint: str | None = None):
    """The pretrained policy TTT adapts (``load_policy``).

    Raises:
        RecipeError: the recipe sets ``eval.adapter`` (TTT adapts the pretrained policy itself).
    """
    if cfg.eval.adapter:
        raise RecipeError(f"recipe: eval.adapter: {cfg.eval.adapter!r}; TTT adapts the pretrained policy itself "
                          "(evaluate a saved adapter with `worldagen eval eval.adapter=...`)")
    return load_policy(cfg, checkpoint)


def policy_parts(cfg, policy, errors: Callable = live_errors) -> TTTParts:
    """:func:`ttt_parts` of a policy already loaded (a Ray worker's, ``eval.backend=ray``), its live errors played
    by ``errors`` (:func:`~worldagen_rl.ttt.detect.live_errors`, or the driver's
    :class:`~worldagen_rl.ttt.detect.RayErrors`)."""
    made = RecipeParts(cfg, policy, errors)
    return TTTParts(
        model=policy.model, make_loss=WorldAgenLoss, windows=made.windows, explore_env=made.explore_env,
        heldout=made.heldout, rollouts=made.rollouts, evaluate=made.evaluate, evaluate_online=made.evaluate,
        calibration=made.calibration, probe=made.probe, tasks=task_names(cfg),
        before_dir=made.heldout_root / "before", before_key=before_key(cfg, policy.weights_digest),
        policy_digest=policy.weights_digest, recipe=recipe_values(cfg), adapter_dir=policy.folder / "adapters",
    )


class RecipeParts:
    """The factories of :func:`ttt_parts` for one recipe and policy, one method each.

    * :meth:`explore_env`: the acting env of evaluation (``make_policy_env``: state and action scaling,
      instruction encoding, unit history, the chunk executor as actor), in the scene, batched over
      ``ttt.explorations`` workers seeded from ``50000 + 1000 * seed``; its steps are already scaled, so
      exploration windows (:meth:`windows`) only re-encode the relabelled instruction before ``TrajectoryUnits``;
    * :meth:`heldout`: ``ttt.heldout_episodes`` scripted-expert episodes in the scene (``collect_demos``, seeds
      from ``70000 + 1000 * seed``, stored under ``ttt.heldout_dir``, by default ``<out_dir>/ttt/heldout/``), cut
      with pretraining's full window transforms;
    * :meth:`rollouts`: ``ttt.rollout_episodes`` episodes of ``ttt.frames`` steps of the pretrained policy acting
      in the scene (the exploration env with the actor alone, seeds from ``80000 + 1000 * seed``), collected
      before any adaptation and cut on a fixed unit grid as the held-out expert episodes are;
    * :meth:`evaluate`: ``eval.episodes`` episodes in the scene, seeds ``first + 1000 * seed + k`` for
      ``k < eval.episodes`` (``first`` the split's seed, :func:`~worldagen_rl.recipe.eval_seed`;
      :func:`~worldagen_rl.acting.rollout.play_episodes`), the same episodes whatever ``eval.workers``; with
      ``wrap``, the acting policy wrapped (``ttt.online``);
    * :meth:`calibration` and :meth:`probe`: what acts with the policy to detect a shift (``ttt.trigger=auto``).

    Args:
        cfg: the resolved recipe.
        policy: the pretrained :class:`~worldagen_rl.policy.WorldAgenPolicy`.
        errors: what plays the episodes of :meth:`calibration` and :meth:`probe`. Defaults to
            :func:`~worldagen_rl.ttt.detect.live_errors` (in this process).
    """

    def __init__(self, cfg, policy, errors: Callable = live_errors) -> None:
        self.cfg, self.policy, self.errors = cfg, policy, errors
        self.pipeline = policy.window_transforms(context_actions=cfg.data.context_actions,
                                                 random_start=cfg.data.random_start)
        self.heldout_pipeline = policy.heldout_transforms(context_actions=cfg.data.context_actions)
        #: where the held-out episodes (and the kept figures, ``before/``, ``adapted/``) are kept
        self.heldout_root = Path(cfg.ttt.heldout_dir or Path(cfg.out_dir) / "ttt" / "heldout")

    def windows(self, count: int) -> ExplorationWindows:
        # the exploration env's steps are scaled already: only the relabelled instruction is encoded again
        return ExplorationWindows(self.pipeline.units, count, step_transforms=[self.pipeline.encode])

    def explore_env(self, task, scene, seed, count):
        return make_policy_env(self.cfg, self.policy, task, seed=EXPLORE_SEED + 1000 * seed, shift=scene,
                               workers=count)

    def heldout(self, task, scene, seed):
        cfg = self.cfg
        if cfg.ttt.heldout_episodes < 1:
            return None
        shift = scene.values if scene is not None else {}
        folder = self.heldout_root / scene_name(task, 0, shift, seed)
        # runs sharing ttt.heldout_dir (the ablations' variants) read a finished store without the writer's
        # lock, and wait while another run writes it
        while _episodes_in(folder) < cfg.ttt.heldout_episodes:
            try:
                collect_demos(
                    task, folder, cfg.ttt.heldout_episodes, seed=HELDOUT_SEED + 1000 * seed,
                    action_noise=cfg.data.action_noise, stop_after_success=cfg.data.stop_after_success,
                    keep_failed=True,  # the world model's data: an unsolved episode is as good as a solved one
                    cameras=list(cfg.env.cameras) or None, size=cfg.env.size, max_steps=cfg.env.horizon,
                    env_kwargs=scene_kwargs(cfg.env, scene) or None,
                    progress=False,
                )
                break
            except StoreError as err:
                if "being written by another process" not in str(err):
                    raise
                time.sleep(5.0)
        store = TrajectoryStore.open(folder)
        try:
            cutter = heldout_windows(self.heldout_pipeline.units, self.heldout_pipeline.step_transforms)
            # the first ttt.heldout_episodes: a store shared with a run that asked for more holds more
            episodes = (ep for _, ep in zip(range(cfg.ttt.heldout_episodes), store.episodes()))
            pieces = [cutter(ep.unsqueeze(0)) for ep in episodes if ep.shape[0] >= cutter.window_length]
        finally:
            store.close()
        return torch.cat(pieces, 0) if pieces else None

    def rollouts(self, task, scene, seed):
        count = self.cfg.ttt.rollout_episodes
        if count < 1:
            return None
        lock = exploration_lock(self.cfg.ttt.heldout_dir)  # its workers, as an exploration's, one run at a time
        try:
            env, actor = make_policy_env(self.cfg, self.policy, task, seed=ROLLOUT_SEED + 1000 * seed, shift=scene,
                                         workers=count)
            env = guard_physics(env)
            acting = exploration_policy("policy", env.full_action_spec["action"], actor)
            collector = exploration_collector(env, acting, self.cfg.ttt.frames)
            try:
                batch = next(iter(collector))
            finally:
                shutdown_collector(collector, env)
        finally:
            if lock is not None:
                os.close(lock)
        # the steps are scaled already (the acting env's): only the relabelled instruction is encoded again
        return heldout_windows(self.heldout_pipeline.units, [self.heldout_pipeline.encode])(batch)

    def evaluate(self, task, scene, seed, wrap=None) -> dict:
        first = eval_seed(self.cfg) + 1000 * seed
        episodes, _, _ = play_episodes(self.cfg, self.policy, task, range(first, first + self.cfg.eval.episodes),
                                       shift=scene, wrap=wrap, progress=False,
                                       desc=f"ttt {'online' if wrap else 'eval'} {task}")
        return EvalResult(task, episodes).summary()

    def calibration(self, task, units):
        """``eval.episodes`` unshifted episodes of task ``i`` from the validation seeds
        ``eval.validation_seed + 1000 i + k`` (the episodes of ``worldagen eval`` on the validation split), each
        acting ``units`` units."""
        first = self.cfg.eval.validation_seed + 1000 * task_names(self.cfg).index(task)
        return self.errors(self.cfg, self.policy, task, range(first, first + self.cfg.eval.episodes), units=units,
                           desc=f"ttt calibration {task}")

    def probe(self, task, scene, seed, units):
        """``ttt.explorations`` episodes in the scene, seeds ``60000 + 1000 * seed + k``."""
        first = DETECT_SEED + 1000 * seed
        return self.errors(self.cfg, self.policy, task, range(first, first + self.cfg.ttt.explorations),
                           shift=scene, units=units, desc=f"ttt detect {task}")


def _episodes_in(folder: Path) -> int:
    """Episodes of the store in ``folder`` (0 where there is none yet, or it cannot be read now)."""
    if not (folder / "meta.json").is_file():
        return 0
    try:
        store = TrajectoryStore.open(folder)
    except (StoreError, OSError, ValueError):
        return 0
    try:
        return store.num_episodes
    finally:
        store.close()


def heldout_windows(units, step_transforms, count: int = 8) -> ExplorationWindows:
    """The cutter of held-out episodes: ``count`` windows each, on the episode's own unit grid.

    Pretraining's ``units`` may start each window's grid at a random step
    (``data.random_start``); the held-out figure must be the same windows in
    every run and every variant, so its grid is fixed.

    Examples:
        >>> from worldagen_rl.transforms import TrajectoryUnits
        >>> cut = heldout_windows(TrajectoryUnits(1, 5, 3, random_start=True), [])
        >>> cut.units.random_start, cut.windows
        (False, 8)
    """
    return ExplorationWindows(units.fixed_grid(), count, step_transforms=step_transforms)


def exploration_lock(heldout_dir: str) -> int | None:
    """Runs sharing ``ttt.heldout_dir`` (the ablations' variants, run side by side) explore one at a time:
    an exploration's worker processes take about 1.5 GB each. Blocks until the lock is free; ``None``: no
    shared folder."""
    if not heldout_dir:
        return None
    Path(heldout_dir).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(heldout_dir) / ".explore.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def shutdown_collector(collector, env) -> None:
    """Stop an exploration's collector and its env's workers, also where a worker died."""
    try:
        collector.shutdown()
    except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError, ValueError, OSError):
        close_env(env)  # a dead worker: stop the live ones, keep the error that matters
