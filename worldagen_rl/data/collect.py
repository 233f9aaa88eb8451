"""Roll scripted experts out into a :class:`~worldagen_rl.data.store.TrajectoryStore`.

:func:`collect_demos` runs ``workers`` copies of an env (a TorchRL
``SerialEnv`` of one, or a ``ParallelEnv``), each wrapped with
:class:`~worldagen_rl.envs.runtime.EpisodeSeeds`: inside the worker, that transform seeds every episode
from the worker's share of the schedule ``seed, seed + 1, ...`` (episode
``k`` uses seed ``seed + k``), runs the scripted expert on the raw simulator
and writes its clean action under
:data:`~worldagen_rl.envs.experts.EXPERT_ACTION_KEY` and the episode's seed
under :data:`~worldagen_rl.envs.runtime.SEED_KEY`. The main process executes the clean action plus
Gaussian noise (``action_noise``, drawn from a generator seeded by the
episode's seed) and stores the clean action as the label (``"action"``)
and what it executed beside it (``"executed_action"``): the targets are the
labels, while the context's past actions are what the frames followed, as
they are when the policy acts.

An episode ends when the env says so, ``stop_after_success`` steps after the
task is first solved, at ``max_steps``, or when the state stops being finite
(unstable physics: that episode is counted as failed and reported, the other
workers go on, nothing of it reaches the store). Only successful episodes are
kept unless ``keep_failed``.

The seeding, the test of unstable physics and the handling of a dead
worker are the env runtime that evaluation and TTT share
(:mod:`worldagen_rl.envs.runtime`).

Every attempt is recorded in the store as it ends, so a run that is killed
and started again skips the seeds already tried and continues until the
store holds ``num_episodes`` episodes; an episode in flight at the kill is
simply rolled out again.

Examples:
    >>> import tempfile
    >>> from worldagen_rl.data.collect import collect_demos
    >>> report = collect_demos("robosuite/Lift", tempfile.mkdtemp() + "/lift", 1,
    ...     size=32, cameras=["agentview"], progress=False)  # doctest: +SKIP
    >>> report.episodes_in_store  # doctest: +SKIP
    1
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from worldagen_rl.data.store import OUTCOME_KEYS, StoreError, TrajectoryStore
from worldagen_rl.envs import env_info, make_env
from worldagen_rl.envs.registry import start_kwargs
from worldagen_rl.envs.experts import EXPERT_ACTION_KEY, EXPERT_EXECUTED_KEY, takes_missed_grasps
from worldagen_rl.envs.runtime import EXPLODED_STATE, SEED_KEY, UNSTABLE_KEY, EpisodeSeeds, close_env, worker_died
from worldagen_rl.io import ignore_file_size_signal
from worldagen_rl.keys import ACTION_KEY, CAMERA_KEYS, EXECUTED_ACTION_KEY, STATE_KEY, SUCCESS_KEY

__all__ = ["CollectReport", "collect_demos"]


class _WorkerEnv:
    """Picklable factory of one worker's env (for ``SerialEnv`` / ``ParallelEnv``)."""

    def __init__(self, env_name, env_factory, env_kwargs, seeds_kwargs) -> None:
        self.env_name = env_name
        self.env_factory = env_factory
        self.env_kwargs = env_kwargs
        self.seeds_kwargs = seeds_kwargs

    def __call__(self) -> EnvBase:
        factory = make_env if self.env_factory is None else self.env_factory
        env = factory(self.env_name, **self.env_kwargs)
        labelled = EXPERT_ACTION_KEY in env.observation_spec.keys(True, True)
        if labelled and self.seeds_kwargs.get("expert_kwargs"):
            raise ValueError(f"{self.env_name}: the env labels its own steps, so expert options "
                             f"{sorted(self.seeds_kwargs['expert_kwargs'])} cannot apply")
        return TransformedEnv(
            env, EpisodeSeeds(**self.seeds_kwargs, env_name=None if labelled else self.env_name), auto_unwrap=True
        )


# --------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------


@dataclass
class CollectReport:
    """What a :func:`collect_demos` run did.

    Attributes:
        store_path: the store's folder.
        env_name: the env's registry name.
        episodes_in_store: episodes the store holds at the end.
        episodes_before: episodes it held when the run started (> 0: a resumed run).
        attempts: episodes rolled out to the end by this run.
        kept: episodes this run added to the store.
        successes: successful attempts of this run.
        failed_seeds: seeds of this run's unsuccessful attempts.
        unstable: ``{"seed", "step", "key"}`` for each episode ended by unstable physics
            (a non-finite or exploding entry, or a MuJoCo bad-state warning).
        steps: env steps taken by this run (all workers, discarded episodes included).
        seconds: wall time of the run.
        startup_seconds: the part of ``seconds`` spent starting the envs (up to the first reset).
        finished: whether the store reached ``num_episodes``; ``False`` when
            ``max_attempts`` ran out first.

    Examples:
        >>> report = CollectReport("demos", "robosuite/Lift", episodes_in_store=4, episodes_before=1,
        ...                        attempts=4, kept=3, successes=3, failed_seeds=[2], steps=200,
        ...                        seconds=12.0, startup_seconds=2.0)
        >>> report.steps_per_second, report.success_rate
        (20.0, 0.75)
    """

    store_path: str
    env_name: str
    episodes_in_store: int
    episodes_before: int
    attempts: int = 0
    kept: int = 0
    successes: int = 0
    failed_seeds: list[int] = field(default_factory=list)
    unstable: list[dict] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    startup_seconds: float = 0.0
    finished: bool = True

    @property
    def steps_per_second(self) -> float:
        """Env steps per second of wall time once the envs are up (store writes included)."""
        rolling = self.seconds - self.startup_seconds
        return self.steps / rolling if rolling > 0 else 0.0

    @property
    def success_rate(self) -> float:
        """Successful attempts over attempts (``nan`` before any attempt)."""
        return self.successes / self.attempts if self.attempts else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict, with ``steps_per_second`` and ``success_rate``."""
        out = asdict(self)
        out.update(steps_per_second=self.steps_per_second, success_rate=self.success_rate)
        return out


# --------------------------------------------------------------------------
# the run's settings, and the store they belong to
# --------------------------------------------------------------------------

#: the settings a resumed run must share with the run that began its store, in the order they are checked
_RESUME_KEYS = ("seed", "action_noise", "stop_after_success", "size", "cameras", "missed_grasps", "shift")


@dataclass(frozen=True)
class _Settings:
    """One run's checked settings; the ones that depend on the store or the env are filled in as they are known."""

    env_name: str
    num_episodes: int
    workers: int
    seed: int
    action_noise: float
    missed_grasps: float
    keep_failed: bool
    stop_after_success: int
    size: int
    cameras: list[str] | None
    shift: dict
    keep_executed: bool = True
    max_steps: int | None = None
    max_attempts: int | None = None

    @property
    def expert_kwargs(self) -> dict[str, float]:
        return {"missed_grasps": self.missed_grasps} if self.missed_grasps else {}

    def record(self) -> dict[str, Any]:
        """What the store records of the run that begins it (its ``extra["collect"]``)."""
        return {"seed": self.seed, "action_noise": self.action_noise, "missed_grasps": self.missed_grasps,
                "stop_after_success": self.stop_after_success, "shift": self.shift,
                "keep_failed": self.keep_failed, "max_steps": self.max_steps, "size": self.size,
                "cameras": None if self.cameras is None else list(self.cameras)}


def _checked_settings(env_name: str, num_episodes: int, *, workers: int, seed: int, action_noise: float,
                      missed_grasps: float, keep_failed: bool, stop_after_success: int, size: int,
                      cameras: Sequence[str] | None, env_kwargs: dict | None) -> _Settings:
    """The run's settings, each argument checked (a ``ValueError`` names the first bad one)."""
    if num_episodes < 0:
        raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    if stop_after_success < 0:
        raise ValueError(f"stop_after_success must be >= 0, got {stop_after_success}")
    if not 0.0 <= missed_grasps <= 1.0:
        raise ValueError(f"missed_grasps must be in [0, 1], got {missed_grasps}")
    if missed_grasps and not takes_missed_grasps(env_name):
        raise ValueError(f"missed_grasps: the {env_name} expert cannot show a missed grasp; "
                         f"only robosuite/Lift's can (use missed_grasps=0)")
    # a shift reaches the env through env_kwargs (a spec or a ComposeShift): recorded, so a resumed
    # run cannot mix scenes
    shift = (env_kwargs or {}).get("shift")
    return _Settings(
        env_name=env_name, num_episodes=num_episodes, workers=workers, seed=seed, action_noise=action_noise,
        missed_grasps=float(missed_grasps), keep_failed=keep_failed, stop_after_success=stop_after_success,
        size=size, cameras=list(cameras) if cameras is not None else None,
        shift=dict(getattr(shift, "values", shift) or {}),
    )


def _open_to_resume(store_path: Path, settings: _Settings) -> TrajectoryStore | None:
    """The store at ``store_path``, opened to go on (``None``: there is none yet).

    Raises:
        StoreError: it is a store of another env, or was begun with other settings
            (a resumed run must make the episodes the first run would have made).
    """
    if not (store_path / "meta.json").exists():
        return None
    store = TrajectoryStore.open(store_path, writable=True)
    if store.info["env"] != settings.env_name:
        store.close()
        raise StoreError(f"{store_path / 'meta.json'}: a store of {store.info['env']!r}, not of {settings.env_name!r}")
    recorded = (store.info.get("extra") or {}).get("collect") or {}
    recorded = {"missed_grasps": 0.0, "shift": {}, **recorded}  # stores from before they existed had none
    asked = settings.record()
    for name in _RESUME_KEYS:
        if name in recorded and recorded[name] != asked[name]:
            store.close()
            raise StoreError(
                f"{store_path / 'meta.json'}: collected with {name}={recorded[name]!r}, this run asks "
                f"{name}={asked[name]!r}; use another store or the same settings"
            )
    return store


def _keeps_executed_actions(store: TrajectoryStore | None, store_path: Path) -> bool:
    """Whether the run stores the executed actions: a store begun without them goes on without them
    (one schema per store), with a warning to the caller of :func:`collect_demos`."""
    if store is None or store.num_episodes == 0 or EXECUTED_ACTION_KEY in store.schema:
        return True
    warnings.warn(
        f"{store_path}: its episodes lack {EXECUTED_ACTION_KEY!r} (collected before it was stored); "
        "resuming without it, so training reads the labels in the context's past actions "
        "(collect a new store to have the executed ones)",
        stacklevel=3,
    )
    return False


def _with_limits(settings: _Settings, max_steps: int | None, max_attempts: int | None, registered: bool) -> _Settings:
    """``settings`` with the longest episode (the registered env's horizon, else 500) and the attempts allowed."""
    if max_steps is None:
        max_steps = env_info(settings.env_name).horizon if registered else 500
    if max_attempts is None:
        max_attempts = 3 * settings.num_episodes + 2 * settings.workers
    return replace(settings, max_steps=max_steps, max_attempts=max_attempts)


def _create_store(store_path: Path, env: EnvBase, settings: _Settings, env_kwargs: dict,
                  registered: bool) -> TrajectoryStore:
    """A new store for the episodes of ``env`` (its cameras and image size as the env renders them)."""
    robosuite = settings.env_name.startswith("robosuite/")
    return TrajectoryStore.create(
        store_path,
        env=settings.env_name,
        **_store_settings(env, settings.env_name, registered),
        embodiment_id="panda" if robosuite else None,
        # robosuite's default control rate; its envs here never change it.
        control_frequency_hz=float(env_kwargs.get("control_freq", 20)) if robosuite else None,
        extra={"collect": settings.record()},
    )


def _store_settings(env: EnvBase, env_name: str, registered: bool) -> dict[str, Any]:
    spec = env.observation_spec
    keys = set(spec.keys(True, True))
    store_cameras = [name for name, key in CAMERA_KEYS.items() if key in keys]
    image_size = None
    if store_cameras:
        image_size = list(spec[CAMERA_KEYS[store_cameras[0]]].shape[-2:])
    instruction = env_info(env_name).instruction if registered else None
    return {"cameras": store_cameras, "image_size": image_size, "instruction": instruction}


# --------------------------------------------------------------------------
# the env and its workers
# --------------------------------------------------------------------------


def _env_kwargs(settings: _Settings, env_kwargs: dict | None, registered: bool) -> dict[str, Any]:
    """The keyword arguments of the env factory: the caller's, the image size and cameras, and no end at success.

    A benchmark with official initial states starts every demonstration from a
    seeded draw of its placement sampler, never from one of those states (:func:`start_kwargs`).
    """
    kwargs = {**(start_kwargs(settings.env_name) if registered else {}), **(env_kwargs or {})}
    if registered and settings.env_name.startswith(("robosuite/", "gym/")):  # their factories all take it
        kwargs.setdefault("terminate_on_success", False)
    kwargs.update(size=settings.size)
    if settings.cameras is not None:
        kwargs.update(cameras=list(settings.cameras))
    return kwargs


def _seeds_tried(store: TrajectoryStore | None) -> list[int]:
    """The seeds a resumed run skips: every one an earlier run of the store rolled out."""
    return sorted({a["seed"] for a in store.attempts if a["seed"] is not None}) if store is not None else []


def _worker_envs(settings: _Settings, env_factory: Callable[..., EnvBase] | None, env_kwargs: dict,
                 skip: list[int]) -> EnvBase:
    """``workers`` copies of the env, each seeding its share of the episodes and labelling them with the expert."""
    factories = [
        _WorkerEnv(settings.env_name, env_factory, env_kwargs,
                   dict(base=settings.seed, offset=w, stride=settings.workers, skip=skip,
                        expert_kwargs=settings.expert_kwargs))
        for w in range(settings.workers)
    ]
    if settings.workers == 1:
        return SerialEnv(1, factories)
    # each worker builds its own env and reports its specs: no throwaway envs in this process.
    return ParallelEnv(settings.workers, factories, metadata_from_workers=True, use_buffers=False)


# --------------------------------------------------------------------------
# the loop: play the episodes, keep or drop each as it ends
# --------------------------------------------------------------------------


class _Episode:
    """The steps of one worker's current episode, as they come."""

    def __init__(self, seed: int, action_noise: float) -> None:
        self.seed = seed
        self.steps: list[TensorDict] = []
        self.success_at: int | None = None
        self.noise = torch.Generator().manual_seed(seed)
        self.action_noise = action_noise


def _unstable_workers(nxt: TensorDictBase, clean: torch.Tensor) -> list[str | None]:
    """Per worker, why its step looks like unstable physics (``None``: it does not)."""
    workers = nxt.shape[0]
    reasons: list[str | None] = [None] * workers

    def flag(mask: torch.Tensor, reason: str) -> None:
        for w in mask.nonzero().squeeze(-1).tolist():
            reasons[w] = reasons[w] or reason

    for key, value in nxt.exclude("collect").items(True, True):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            flag(~torch.isfinite(value.reshape(workers, -1)).all(-1), str(key))
    state = nxt.get(STATE_KEY, None)
    if state is not None:
        flag(state.reshape(workers, -1).abs().amax(-1) > EXPLODED_STATE, f"{STATE_KEY} (|x| > {EXPLODED_STATE:g})")
    flag(~torch.isfinite(clean.reshape(workers, -1)).all(-1), str(EXPERT_ACTION_KEY))
    unstable = nxt.get(UNSTABLE_KEY, None)
    if unstable is not None:
        flag(unstable.reshape(workers, -1).any(-1), "state (MuJoCo warned of a bad qpos/qvel/qacc)")
    return reasons


def _action_bounds(env: EnvBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The low and high bounds of the env's action (``None``: unbounded)."""
    spec = env.full_action_spec[ACTION_KEY]
    low = getattr(spec.space, "low", None) if hasattr(spec, "space") else None
    high = getattr(spec.space, "high", None) if hasattr(spec, "space") else None
    return low, high


def _executed_actions(td: TensorDictBase, current: list[_Episode], action_noise: float, low, high
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """The experts' clean labels, and what to execute: the executed action plus each episode's noise, in bounds."""
    clean = td.get(EXPERT_ACTION_KEY).clone()
    noise = torch.stack([torch.randn(clean.shape[1:], generator=ep.noise) for ep in current])
    executed = td.get(EXPERT_EXECUTED_KEY, clean) + action_noise * noise
    if low is not None:
        executed = torch.maximum(torch.minimum(executed, high), low)
    # a NaN label (expert on a broken sim) must not be sent to the simulator.
    return clean, torch.nan_to_num(executed, nan=0.0)


def _record_step(td: TensorDictBase, clean: torch.Tensor, executed: torch.Tensor, current: list[_Episode],
                 store: TrajectoryStore, report: CollectReport, settings: _Settings, bar) -> torch.Tensor:
    """Add the step just taken to each worker's episode; end the episodes it ends. Returns which ended."""
    workers = settings.workers
    nxt = td.get("next")
    reasons = _unstable_workers(nxt, clean)
    rows = td.exclude("next", "collect", "expert")
    if settings.keep_executed:
        rows.set(EXECUTED_ACTION_KEY, executed)
    rows.set(ACTION_KEY, clean)
    outcomes = nxt.select(*OUTCOME_KEYS, strict=False)
    rows.update(outcomes)
    successes = outcomes.get(SUCCESS_KEY, torch.zeros(workers, 1, dtype=torch.bool)).reshape(workers, -1).any(-1)
    dones = outcomes.get("done").reshape(workers, -1).any(-1)
    ended = torch.zeros(workers, dtype=torch.bool)
    for w, ep in enumerate(current):
        if reasons[w] is not None:
            _drop_unstable(ep, reasons[w], store, report)
            ended[w] = True
            continue
        t = len(ep.steps)
        ep.steps.append(rows[w].clone())
        if successes[w] and ep.success_at is None:
            ep.success_at = t
        done = bool(dones[w])
        solved_long_ago = ep.success_at is not None and t - ep.success_at >= settings.stop_after_success
        cut = solved_long_ago or t + 1 >= settings.max_steps
        if done or cut:
            ended[w] = True
            _end_episode(ep, cut and not done, store, report, settings, bar)
    return ended


def _drop_unstable(ep: _Episode, reason: str, store: TrajectoryStore, report: CollectReport) -> None:
    """End an episode whose physics went unstable: a failed attempt, none of its steps stored."""
    t = len(ep.steps)
    report.unstable.append({"seed": ep.seed, "step": t, "key": reason})
    report.attempts += 1
    report.failed_seeds.append(ep.seed)
    store.record_attempt(seed=ep.seed, success=False, length=t + 1, reason=f"unstable {reason}")


def _end_episode(ep: _Episode, truncated: bool, store: TrajectoryStore, report: CollectReport,
                 settings: _Settings, bar) -> None:
    """Count a finished episode, and store it (while the store needs episodes) if it succeeded or failures are kept."""
    solved = ep.success_at is not None
    report.attempts += 1
    report.successes += int(solved)
    if not solved:
        report.failed_seeds.append(ep.seed)
    need = store.num_episodes < settings.num_episodes
    if need and (solved or settings.keep_failed):
        _write_episode(ep, truncated, store)
        report.kept += 1
        if bar is not None:
            bar.update(1)
    elif need:
        store.record_attempt(seed=ep.seed, success=solved, length=len(ep.steps), reason="failed")


def _write_episode(ep: _Episode, truncated: bool, store: TrajectoryStore) -> None:
    """Add ``ep`` to the store; one cut short (``truncated``) ends done on its last step."""
    episode = torch.stack(ep.steps)
    if truncated:
        episode["done"][-1] = True
        if "truncated" in episode.keys():
            episode["truncated"][-1] = True
    store.add_episode(episode, seed=ep.seed, success=ep.success_at is not None, info={"success_step": ep.success_at})


def _show_progress(bar, report: CollectReport, started: float) -> None:
    if bar is not None:
        rolling = time.perf_counter() - started - report.startup_seconds
        bar.set_postfix(steps_s=f"{report.steps / max(rolling, 1e-9):.1f}",
                        ok=f"{report.successes}/{report.attempts}", refresh=False)


def _start_next_episodes(env: EnvBase, td: TensorDictBase, ended: torch.Tensor, current: list[_Episode],
                         action_noise: float) -> TensorDictBase:
    """Reset the workers whose episode ended; each begins the next episode of its share of the seeds."""
    td.set("_reset", ended.unsqueeze(-1))
    td = env.reset(td)
    for w in ended.nonzero().squeeze(-1).tolist():
        current[w] = _Episode(int(td[SEED_KEY][w]), action_noise)
    return td


def _roll_out(env: EnvBase, td: TensorDictBase, store: TrajectoryStore, report: CollectReport,
              settings: _Settings, bar, started: float) -> None:
    """Step the workers from their first reset ``td`` until the store is full or the attempts run out."""
    low, high = _action_bounds(env)
    current = [_Episode(int(td[SEED_KEY][w]), settings.action_noise) for w in range(settings.workers)]
    while True:
        clean, executed = _executed_actions(td, current, settings.action_noise, low, high)
        td.set(ACTION_KEY, executed)
        td = env.step(td)
        report.steps += settings.workers
        ended = _record_step(td, clean, executed, current, store, report, settings, bar)
        _show_progress(bar, report, started)
        if store.num_episodes >= settings.num_episodes:
            return
        if report.attempts >= settings.max_attempts:
            report.finished = False
            return
        td = step_mdp(td, exclude_action=False)
        if ended.any():
            td = _start_next_episodes(env, td, ended, current, settings.action_noise)


# --------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------



def collect_demos(
    env_name: str,
    store_path: str | os.PathLike,
    num_episodes: int,
    *,
    workers: int = 1,
    seed: int = 0,
    action_noise: float = 0.1,
    missed_grasps: float = 0.0,
    keep_failed: bool = False,
    stop_after_success: int = 8,
    cameras: Sequence[str] | None = None,
    size: int = 64,
    max_steps: int | None = None,
    max_attempts: int | None = None,
    env_kwargs: dict | None = None,
    env_factory: Callable[..., EnvBase] | None = None,
    progress: bool = True,
) -> CollectReport:
    """Roll a scripted expert out until the store at ``store_path`` holds ``num_episodes`` episodes.

    Creates the store if it does not exist; otherwise continues it (it must
    be a store of ``env_name`` collected with the same ``seed``,
    ``action_noise``, ``stop_after_success``, ``size`` and ``cameras``),
    skipping every seed already tried.

    Args:
        env_name: registry name of the env (and of its expert), e.g. ``"robosuite/Lift"``.
        store_path: folder of the trajectory store.
        num_episodes: episodes the store must hold at the end.

    Keyword Args:
        workers: env copies; ``> 1`` runs them in a ``ParallelEnv``. Defaults to ``1``.
        seed: seed of episode 0; episode ``k`` uses ``seed + k``. Defaults to ``0``.
        action_noise: std of the Gaussian noise added to the executed action
            (the stored label is the clean expert action). Defaults to ``0.1``.
        missed_grasps: share of episodes whose first grasp the expert misses on
            purpose and then recovers from, labelled with the recovery
            (:class:`~worldagen_rl.envs.experts.LiftExpert`; only experts that take
            it). Defaults to ``0.0``.
        keep_failed: keep unsuccessful episodes too. Defaults to ``False``.
        stop_after_success: steps recorded after the task is first solved. Defaults to ``8``.
        cameras: cameras to render (the env's names); ``None``: the env's defaults.
            Defaults to ``None``.
        size: image height and width. Defaults to ``64``.
        max_steps: longest episode; ``None``: the registered env's horizon (500 with
            an ``env_factory``). Defaults to ``None``.
        max_attempts: episodes this run may roll out before giving up; ``None``:
            ``3 * num_episodes + 2 * workers``. Defaults to ``None``.
        env_kwargs: more keyword arguments for the env factory. Robosuite and
            gymnasium-robotics envs get ``terminate_on_success=False`` unless it is
            set here, so that the steps after success can be recorded. Defaults to ``None``.
        env_factory: ``env_factory(env_name, cameras=..., size=..., **env_kwargs) -> EnvBase``
            (picklable when ``workers > 1``); ``None``: :func:`worldagen_rl.envs.make_env`.
            Defaults to ``None``.
        progress: show a tqdm bar (episodes, steps/s, ETA). Defaults to ``True``.

    Returns:
        A :class:`CollectReport`.

    Raises:
        StoreError: ``store_path`` is a store of another env or of other settings, or damaged.
        WriteError: the disk refused a file (full, a file-size limit): named, the store keeps
            its finished episodes, and the same command goes on once there is room.
        ValueError: a bad argument (named).
    """
    settings = _checked_settings(
        env_name, num_episodes, workers=workers, seed=seed, action_noise=action_noise, missed_grasps=missed_grasps,
        keep_failed=keep_failed, stop_after_success=stop_after_success, size=size, cameras=cameras,
        env_kwargs=env_kwargs,
    )
    store_path = Path(store_path)
    ignore_file_size_signal()  # a file-size limit then fails the write, and the store says which in one line
    started = time.perf_counter()
    # closing a batched env raises this process's torch threads (TorchRL hands the
    # workers' threads back); the caller's setting must survive a collection.
    threads = torch.get_num_threads()

    store = _open_to_resume(store_path, settings)
    before = store.num_episodes if store is not None else 0
    settings = replace(settings, keep_executed=_keeps_executed_actions(store, store_path))
    report = CollectReport(str(store_path), env_name, episodes_in_store=before, episodes_before=before)
    if before >= num_episodes:
        if store is not None:
            store.close()
        return report

    registered = env_factory is None
    settings = _with_limits(settings, max_steps, max_attempts, registered)
    kwargs = _env_kwargs(settings, env_kwargs, registered)
    env = _worker_envs(settings, env_factory, kwargs, skip=_seeds_tried(store))
    bar = None
    try:
        td = env.reset()
        report.startup_seconds = time.perf_counter() - started
        if store is None:
            store = _create_store(store_path, env, settings, kwargs, registered)
        if progress:
            bar = tqdm(total=num_episodes, initial=before, unit="ep", desc=f"collect {env_name}", dynamic_ncols=True)
        _roll_out(env, td, store, report, settings, bar, started)
    except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError) as err:
        if not worker_died(err):
            raise
        kept = store.num_episodes if store is not None else 0
        raise RuntimeError(
            f"collect {env_name}: an env worker process died ({type(err).__name__}: {err}); {store_path} keeps its {kept} "
            "finished episodes, run the same command again to resume"
        ) from err
    finally:
        if bar is not None:
            bar.close()
        close_env(env)
        torch.set_num_threads(threads)
        report.seconds = time.perf_counter() - started
        if store is not None:
            report.episodes_in_store = store.num_episodes
            store.close()
    return report
