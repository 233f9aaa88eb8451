"""``eval.backend=ray``: the episodes of a task as Ray tasks, each a shard of seeds played by the local code.

The driver puts the policy folder's content into Ray's object store once
(:class:`PolicyFiles`: its top-level files and the active adapter, not a path
that only the driver has); each task writes them into a folder of its worker,
loads them with :meth:`~worldagen_rl.policy.WorldAgenPolicy.from_pretrained`
(which checks every file against the manifest), refuses weights whose digest
is not the driver's :attr:`~worldagen_rl.policy.WorldAgenPolicy.weights_digest`,
and plays its seeds through :func:`~worldagen_rl.acting.rollout.play_episodes`,
the path a local evaluation takes, in an env built from the task's first seed
(a shift with a range samples the same scene as locally). The driver merges the
shards in seed order: on one host, with the same ``train.threads``, the
per-episode list is the local one. Each shard says where it ran
(:func:`worker_info`: host, processor, process).

Faults are Ray's: a shard whose worker process dies is run again
(``ray.max_retries``), whole, and only its last run's episodes are kept, so an
episode is never lost nor counted twice; an error inside a shard (a bad env,
another policy) is not retried and stops the evaluation with that error.
Progress advances per finished shard (``ray.wait``).

The same pieces send TTT's scenes (:class:`~worldagen_rl.ttt.loop.RayScenes`) and detect's groups of episodes
(:class:`~worldagen_rl.ttt.detect.RayErrors`): :func:`remote` makes a function a Ray task with the recipe's
resources and retries, :func:`finish` waits on the tasks and hands each result to the driver as it comes.

Ray is the ``ray`` extra (``pip install -e ".[ray]"``); without it this module
imports, and :func:`connect` refuses in one line.

Examples:
    >>> shards([100, 101, 102, 103, 104], 2)
    [[100, 101], [102, 103], [104]]
    >>> sorted(worker_info())
    ['host', 'pid', 'processor']
"""

from __future__ import annotations

import hashlib
import os
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from worldagen_rl.acting.rollout import play_episodes
from worldagen_rl.errors import CheckpointError
from worldagen_rl.io import sha256_file
from worldagen_rl.policy import ADAPTERS, WorldAgenPolicy
from worldagen_rl.recipe import RayConfig, Recipe, RecipeError

try:
    import ray
except ImportError:  # the ray extra: only eval.backend=ray needs it
    ray = None


def connect(address: str | None = None, asked: str = "eval.backend: ray") -> None:
    """Join the cluster at ``address`` (a recipe's ``ray.address``), else ``RAY_ADDRESS``'s, else start a local one.

    Once per process: a process that has called ``ray.init`` itself keeps its cluster.

    Raises:
        RecipeError: one line naming what ``asked`` for Ray, where the ``ray`` package is not installed.
    """
    if ray is None:
        raise RecipeError(f'recipe: {asked} needs the ray package, which is not installed here: '
                          'pip install -e ".[ray]"')
    if not ray.is_initialized():
        ray.init(address=address or os.environ.get("RAY_ADDRESS") or None, include_dashboard=False)


def cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux, where ``platform.processor()`` is often empty)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def worker_info() -> dict:
    """Where this process runs: ``{"host", "processor", "pid"}``."""
    return {"host": platform.node(), "processor": cpu_model(), "pid": os.getpid()}


def shards(seeds: Sequence[int], size: int) -> list[list[int]]:
    """``seeds`` cut into consecutive shards of ``size`` (the last one shorter)."""
    seeds = [int(s) for s in seeds]
    return [seeds[i:i + size] for i in range(0, len(seeds), size)]


@dataclass(frozen=True)
class PolicyFiles:
    """A policy folder by content: its top-level files and the active adapter, to load on any machine.

    Examples:
        >>> import tempfile
        >>> from worldagen_rl.models import WorldAgen
        >>> from worldagen_rl.models.config import tiny
        >>> stats = {"observation/state": {s: torch.zeros(7) for s in ("min", "mean")}
        ...          | {"max": torch.ones(7), "std": torch.ones(7)}}
        >>> stats["action"] = {"min": -torch.ones(7), "max": torch.ones(7), "mean": torch.zeros(7), "std": torch.ones(7)}
        >>> model = WorldAgen(tiny(instruction_dim=3, depth=1, width=32, heads=2, kv_heads=2, head_dim=16))
        >>> folder = WorldAgenPolicy(model, stats=stats, vocabulary=["lift"]).save_pretrained(tempfile.mkdtemp())
        >>> policy = WorldAgenPolicy.from_pretrained(folder)
        >>> files = PolicyFiles.of(policy)
        >>> files.load(tempfile.mkdtemp()).weights_digest == policy.weights_digest
        True
    """

    files: dict[str, bytes]
    weights_digest: str
    adapter: str | None = None
    adapter_sha256: str | None = None

    @property
    def key(self) -> str:
        """The sha256 of every file, names included: which folder a worker writes them into."""
        digest = hashlib.sha256()
        for name in sorted(self.files):
            digest.update(name.encode() + b"\0" + hashlib.sha256(self.files[name]).digest())
        return digest.hexdigest()

    @classmethod
    def of(cls, policy: WorldAgenPolicy) -> PolicyFiles:
        """The files of a policy loaded from a folder (with its adapter, where one is on)."""
        if policy.folder is None:
            raise CheckpointError("a policy built in memory has no folder to send to Ray's workers: save it first")
        files = {p.name: p.read_bytes() for p in sorted(Path(policy.folder).iterdir()) if p.is_file()}
        adapter = sha = None
        if policy.adapter_path is not None:
            adapter = f"{ADAPTERS}/{Path(policy.adapter_path).name}"
            files[adapter] = Path(policy.adapter_path).read_bytes()
            sha = sha256_file(policy.adapter_path)
        return cls(files, policy.weights_digest, adapter, sha)

    def load(self, folder: str | Path, *, text_encoder_path: str | None = None) -> WorldAgenPolicy:
        """Write the files under ``folder`` and load the policy, checked against the driver's digests.

        Raises:
            CheckpointError: weights or an adapter whose digest is not the driver's.
        """
        folder = Path(folder)
        for name, data in self.files.items():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            if not (folder / name).is_file() or (folder / name).read_bytes() != data:
                (folder / name).write_bytes(data)  # the folder is this process's own (worker_folder)
        policy = WorldAgenPolicy.from_pretrained(folder, text_encoder_path=text_encoder_path)
        if policy.weights_digest != self.weights_digest:
            raise CheckpointError(f"{folder}: weights {policy.weights_digest[:12]} on this worker, "
                                  f"{self.weights_digest[:12]} on the driver")
        if self.adapter is not None:
            if sha256_file(folder / self.adapter) != self.adapter_sha256:
                raise CheckpointError(f"{folder / self.adapter}: not the driver's adapter")
            policy.load_adapter(folder / self.adapter)
        return policy


def worker_folder(files: PolicyFiles) -> Path:
    """This process's folder for ``files`` (written by its first task, read by its later ones; one per
    process, so that two workers on one machine never write the same file at once)."""
    root = Path(tempfile.gettempdir()) / f"worldagen-ray-{os.getuid()}" / f"{files.key[:16]}-{os.getpid()}"
    root.mkdir(parents=True, exist_ok=True)
    return root


def play_shard(files: PolicyFiles, cfg: Recipe, task: str, seeds: list[int], *, scene_seed: int,
               threads: int, shift=None, keep_frames: int = 0, keep_rollouts: int = 0,
               starts: dict | None = None) -> dict:
    """One Ray task's work (also callable in-process): load the policy, play ``seeds`` as a local eval would.

    Args:
        threads: the torch threads to act on (a reduction split over more threads rounds differently).

    Returns:
        ``{"episodes": [EpisodeResult, ...], "frames": [...], "rollouts": [...], "worker": worker_info(),
        "seconds": {"load": ..., "play": ..., "cpu": ...}}``: the policy's load, the env's build plus the
        episodes, and this process's CPU seconds for both.
    """
    t0, cpu0 = time.perf_counter(), time.process_time()
    torch.set_num_threads(threads)
    torch.manual_seed(scene_seed)
    policy = files.load(worker_folder(files), text_encoder_path=cfg.model.text_encoder_path)
    t1 = time.perf_counter()
    played, frames, rollouts = play_episodes(cfg, policy, task, seeds, shift=shift, scene_seed=scene_seed,
                                             keep_frames=keep_frames, keep_rollouts=keep_rollouts, progress=False,
                                             starts=starts)
    return {"episodes": played, "frames": frames, "rollouts": rollouts, "worker": worker_info(),
            "seconds": {"load": t1 - t0, "play": time.perf_counter() - t1, "cpu": time.process_time() - cpu0}}


def remote(function: Callable, ray_cfg: RayConfig):
    """``function`` as a Ray task with a recipe's ``ray`` group's resources (``ray.num_cpus``, ``ray.num_gpus``),
    run again up to ``ray.max_retries`` times where its worker process dies (never for an error it raises)."""
    return ray.remote(function).options(num_cpus=ray_cfg.num_cpus, num_gpus=ray_cfg.num_gpus,
                                        max_retries=ray_cfg.max_retries, retry_exceptions=False)


#: how a Ray task's worker process dies (a segfault, an OOM kill, a lost node): Ray runs the task again
_DIED = () if ray is None else (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                                ray.exceptions.OutOfMemoryError)


def finish(refs: dict, done: Callable[[Any, Any], None], *, died: Callable[[Any, str], str], retries: int) -> None:
    """Wait for the Ray tasks ``refs`` (``{ref: key}``) and call ``done(key, result)`` as each one finishes.

    The driver's half of every task sent to Ray (an eval's shards, TTT's scenes, detect's groups): ``done``
    writes, logs and moves the bar in this process, in the order the tasks finish (``ray.wait``).

    Args:
        died: ``died(key, how) -> message``: the one line of a task whose worker died more than ``retries``
            times (``how`` says how often and of what), raised as a ``RuntimeError``.
        retries: the task's ``max_retries``, for that message.

    Raises:
        RuntimeError: a task's worker died past its retries. An error inside a task (or in ``done``) is raised
            as it is. Either way the tasks still running are cancelled.
    """
    waiting = list(refs)
    try:
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            for ref in ready:
                try:
                    result = ray.get(ref)  # an error inside the task is raised here, as it would be locally
                except _DIED as err:
                    how = f"died {retries + 1} times (ray.max_retries={retries}; {type(err).__name__})"
                    raise RuntimeError(died(refs[ref], how)) from err
                done(refs[ref], result)
    except BaseException:
        for ref in waiting:
            ray.cancel(ref, force=True)
        raise


class RayEpisodes:
    """Plays episodes as Ray tasks: a drop-in for :func:`~worldagen_rl.acting.rollout.play_episodes`.

    Args:
        cfg: the recipe (its ``ray`` group says where and how). Each shard acts on ``train.threads``
            torch threads, else on as many as the driver has (``train.threads=1`` on a cluster).
        policy: the policy the driver loaded; its folder's content goes to the object store once.

    Attributes:
        workers: per shard of the last call, its seeds and where it ran (:func:`worker_info`).
        seconds: per shard of the last call, its worker's seconds (:func:`play_shard`).
    """

    def __init__(self, cfg: Recipe, policy: WorldAgenPolicy):
        connect(cfg.ray.address)
        self.ray_cfg = cfg.ray
        self.files = ray.put(PolicyFiles.of(policy))
        self.remote = remote(play_shard, cfg.ray)
        # train.threads, else the driver's own: on one host the episodes are then the local run's
        self.threads = cfg.train.threads or torch.get_num_threads()
        self.workers: list[dict] = []
        self.seconds: list[dict] = []

    def __call__(self, cfg: Recipe, policy, task: str, seeds, *, shift=None, wrap=None, keep_frames: int = 0,
                 keep_rollouts: int = 0, progress: bool = True, desc: str | None = None, starts: dict | None = None):
        """:func:`~worldagen_rl.acting.rollout.play_episodes`' episodes, frames and rollouts, played on Ray.

        The frames and rollouts are those of the first episodes in seed order (a local run with
        ``eval.workers=1`` keeps the same ones). ``policy`` is not sent: the workers load the one given
        at construction.
        """
        if wrap is not None:
            raise RecipeError("recipe: eval.backend: ray plays the policy itself; a wrapped actor (online TTT, "
                              "ttt.online=true) acts in this process only: play it here, or play the whole TTT "
                              "scene on a worker (worldagen ttt eval.backend=ray)")
        seeds = [int(s) for s in seeds]
        parts = shards(seeds, self.ray_cfg.shard_episodes)
        refs = {}
        before = 0
        for i, part in enumerate(parts):
            frames_here = max(0, min(len(part), keep_frames - before))
            rollouts_here = max(0, min(len(part), keep_rollouts - before))
            before += len(part)
            ref = self.remote.remote(self.files, cfg, task, part, scene_seed=seeds[0], threads=self.threads,
                                     shift=shift, keep_frames=frames_here, keep_rollouts=rollouts_here,
                                     starts=starts)
            refs[ref] = i
        done: dict[int, dict] = {}
        bar = tqdm(total=len(seeds), desc=desc or f"eval {task} (ray)", unit="ep", disable=not progress,
                   dynamic_ncols=True)

        def finished(i: int, shard: dict) -> None:
            done[i] = shard
            bar.update(len(parts[i]))

        def died(i: int, how: str) -> str:
            return (f"{desc or task}: the Ray worker playing seeds {parts[i][0]}..{parts[i][-1]} {how}; nothing was "
                    "written, run the same command again")

        try:
            finish(refs, finished, died=died, retries=self.ray_cfg.max_retries)
        finally:
            bar.close()
        ordered = [done[i] for i in range(len(parts))]
        self.workers = [{"seeds": [p[0], p[-1]], **d["worker"]} for p, d in zip(parts, ordered)]
        self.seconds = [d["seconds"] for d in ordered]
        episodes = [e for d in ordered for e in d["episodes"]]
        frames = [f for d in ordered for f in d["frames"]][:keep_frames]
        rollouts = [r for d in ordered for r in d["rollouts"]][:keep_rollouts]
        return episodes, frames, rollouts


__all__ = ["PolicyFiles", "RayEpisodes", "connect", "cpu_model", "finish", "play_shard", "remote", "shards", "worker_folder",
           "worker_info"]
