"""``worldagen ttt RECIPE.yaml``: for every scene, measure, explore, adapt, measure again.

A *scene* (DESIGN.md) is one sampled shift held fixed: each entry of
``ttt.scenes`` is a shift spec (:func:`~worldagen_rl.envs.shifts.make_shift`)
and each seed of ``ttt.seeds`` samples it once; exploration, held-out data
and evaluation all run in that same scene. Per scene (:func:`run_scenes`):

1. *before*: the world model's ``loss_obs`` on held-out shifted expert
   trajectories, and the policy's success rate (Wilson 95% interval) and
   chain length;
2. explore (``ttt.explorations`` seeds x ``ttt.frames`` frames, one
   batched collector) and adapt (a fresh LoRA adapter, full fine-tuning
   of the backbone, or ``ttt.mode=obs_query``: the world model's query
   embeddings alone), timed apart;
3. *after*: the same figures with the adapter active; the adapter is saved
   (``adapters/<scene>--<key12>.safetensors`` of the policy folder with ``worldagen ttt``,
   :attr:`~worldagen_rl.ttt.settings.TTTParts.adapter_dir`) and removed (full fine-tuning and
   obs_query: the weights are restored from their exact snapshot), so every scene starts from
   the pretrained model.

``ttt.trigger`` says which scenes adapt: ``always`` (every one, as above),
``never`` (none: the figures after are the ones before, exactly a run
without TTT) or ``auto``: the policy first acts ``ttt.detect_units`` units in
``ttt.explorations`` episodes of the scene with its world step on, and the
scene adapts only where the median of their live errors is above the
threshold of a :class:`~worldagen_rl.ttt.detect.ShiftDetector` calibrated on
unshifted validation episodes (computed once per run and kept in
``calibration.json``); the scene result says ``triggered`` and, under
``detection``, the score and the threshold. ``ttt.guard_fraction`` keeps an
adaptation only where it helped the scene by the scene's own evidence: that share of the
exploration's windows (the last explorations', never trained or stopped on) is measured before the
first step and after the last (:class:`~worldagen_rl.ttt.hook.AdaptationGuard`); where ``loss_obs``
there did not fall, the adaptation is undone, no adapter is saved and the figures after are the ones
before (the result's ``adaptation.guard_kept``; the report counts the refusals). ``auto`` applies the
same check to the scenes it triggers. ``ttt.online`` replaces explore
then adapt by adaptation while acting
(:class:`~worldagen_rl.ttt.online.OnlineAdaptation`): the evaluation
episodes after are played from the same seeds as before, with one step into a
fresh adapter after each executed unit; the result's ``online`` holds the
steps and each step's ``loss_obs`` before and after.

Faults: the exploration env runs behind
:class:`~worldagen_rl.envs.runtime.UnstablePhysics`, so an exploration
episode whose physics goes unstable is ended, left out of the adaptation
windows and counted (``adaptation.unstable``), and the other explorations
go on; an env worker process that dies stops the run with a one-line
``RuntimeError`` naming the scene (the finished scenes are kept for the rerun);
a non-finite ``loss_obs`` is never stepped: the run stops with a
:class:`~worldagen_rl.errors.NonFiniteLossError` naming the scene, the
step and the loss term, the model back as pretrained.

With ``eval.backend=ray`` (:class:`RayScenes`, docs/ray.md) every scene not finished yet is one Ray task,
:func:`play_scene` on a worker (:func:`scene_on_worker`), and this process alone writes the adapters, frame grids
and scene files as the scenes finish, so a rerun resumes from what ``out_dir`` holds as a local one does.

The rest of a run, one module each:

* :mod:`~worldagen_rl.ttt.settings`: the ``ttt`` settings, the parts the loop takes, a scene's result;
* :mod:`~worldagen_rl.ttt.parts`: those parts built from a recipe and a pretrained policy (envs, windows,
  held-out data, evaluation);
* :mod:`~worldagen_rl.ttt.identity`: which kept result is which (what each depends on, declared on the
  recipe's fields), resuming a stopped run, sharing work between runs, saving adapters;
* :mod:`~worldagen_rl.ttt.report`: the tables, plots and JSON under ``<out_dir>/ttt/``, and the logger.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import torch
from tqdm.auto import tqdm

from worldagen_rl.acting.loggers import make_logger
from worldagen_rl.acting.policy_env import policy_folder
from worldagen_rl.acting.ray_backend import PolicyFiles, finish, remote, worker_folder, worker_info
from worldagen_rl.data.store import exclusive_lock
from worldagen_rl.envs.runtime import guard_physics, worker_died
from worldagen_rl.envs.shifts import make_shift
from worldagen_rl.errors import CheckpointError, NonFiniteLossError, RecipeError, WorldAgenError
from worldagen_rl.io import tensor_digest, write_atomic
from worldagen_rl.models.adapters import AdapterManager, find_backbone
from worldagen_rl.objectives.world_error import world_model_error
from worldagen_rl.recipe import check_writable, with_values
from worldagen_rl.ttt.adapt import AdaptationReport, WeightSnapshot, adapt
from worldagen_rl.ttt.detect import RayErrors, calibrate, scene_score
from worldagen_rl.ttt.explore import exploration_collector, exploration_policy
from worldagen_rl.ttt.identity import (
    adapter_name, calibration_key, place_adapter, read_scene, save_adapter, scene_key, scene_record, shared_adaptation,
    shared_before,
)
from worldagen_rl.ttt.online import OnlineAdaptation
from worldagen_rl.ttt.parts import exploration_lock, policy_parts, shutdown_collector, ttt_parts, ttt_policy
from worldagen_rl.ttt.report import log_scene, plot_frame_grid, predict_frames, write_report
from worldagen_rl.ttt.settings import SceneResult, TTTParts, TTTSettings, scene_name

__all__ = ["RayScenes", "calibrated_detector", "check_folder_writable", "detect_scene", "play_scene", "run_scenes",
           "run_ttt", "scene_adapters", "scene_on_worker"]


#: what a scene keeps of each side's figures; ``per_episode`` (seed and success of each episode) pairs the sides
_SIDE_KEYS = ("success", "success_low", "success_high", "episodes", "chain_length", "world_model_loss",
              "world_model_loss_rollouts", "unstable", "per_episode")


def _measure(parts: TTTParts, loss_module, heldout, task, scene, seed, evaluate: bool = True,
             figures: dict | None = None, rollouts=None) -> dict:
    if figures is None:
        figures = dict(parts.evaluate(task, scene, seed)) if evaluate else {"episodes": 0}
    # loss_obs as the loss weights it (the JSON's world_model_loss keys; the report names the unit)
    figures["world_model_loss"] = world_model_error(loss_module, heldout, weighted=True).value
    figures["world_model_loss_rollouts"] = world_model_error(loss_module, rollouts, weighted=True).value
    side = {k: figures.get(k) for k in _SIDE_KEYS}
    if side["per_episode"] is not None:
        side["per_episode"] = [{"seed": e["seed"], "success": bool(e["success"])} for e in side["per_episode"]]
    return side


def run_scenes(parts: TTTParts, settings: TTTSettings, out: Path, *, progress: bool = True,
               logger=None, on_ray: RayScenes | None = None) -> list[dict]:
    """Measure, explore, adapt and measure again for every task x scene x seed.

    A scene whose result file ``out/scenes/<scene>.json`` exists (a run that
    was stopped and started again) is kept as it is, not run again.

    Args:
        parts: the model and factories (:class:`TTTParts`).
        settings: the ``ttt`` group (:class:`TTTSettings`).
        out: the folder for adapters, frame grids and scene results.
        progress: a tqdm bar over the scenes and a line per scene. Defaults to ``True``.
        logger: a TorchRL logger for each finished scene's figures (:func:`~worldagen_rl.ttt.report.log_scene`).
            Defaults to ``None``.
        on_ray: play the scenes not finished yet as Ray tasks (:class:`RayScenes`, ``eval.backend=ray``), all sent
            at once, each one :func:`play_scene` on a worker; this process alone writes the adapters, frame grids
            and scene files, as the scenes finish, and each result records its worker (``worker``). ``None``: one
            after the other in this process. Defaults to ``None``.

    Returns:
        one :meth:`SceneResult.to_dict` per scene, in the order of ``parts.tasks`` x ``ttt.scenes`` x ``ttt.seeds``.
    """
    if not settings.scenes:
        raise ValueError("ttt.scenes: expected at least one shift (e.g. [{mass: 2.0}]), got none")
    for index, spec in enumerate(settings.scenes):  # every scene is checked before any work
        try:
            make_shift(dict(spec), seed=0)
        except (ValueError, TypeError) as err:
            raise ValueError(f"ttt.scenes[{index}]: {err}") from None
    out.mkdir(parents=True, exist_ok=True)
    digest = parts.policy_digest or tensor_digest(parts.model.state_dict())  # before any adapter is added
    todo = [(task, index, seed) for task in parts.tasks for index in range(len(settings.scenes))
            for seed in settings.seeds]
    names = [_name(settings, *scene) for scene in todo]
    done: dict[int, dict] = {}  # by place in todo
    bar = tqdm(total=len(todo), desc="ttt", unit="scene", disable=not progress, dynamic_ncols=True)

    def kept_in() -> str:
        return f"the {len(done)} finished scenes are kept in {out / 'scenes'}"

    def finished(i: int, result: dict, seconds: float) -> None:
        # the scene's commit point: from here on a stopped run keeps it (written last, atomically)
        done[i] = result
        scene_file = out / "scenes" / f"{names[i]}.json"
        scene_file.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(scene_file, json.dumps({**scene_record(settings, digest, parts.recipe), "result": result},
                                            indent=2))
        write_atomic(out / "ttt_partial.json", json.dumps({"scenes": [done[j] for j in sorted(done)]}, indent=2))
        log_scene(logger, result)
        bar.update(1)
        if progress:
            before, after = result["before"], result["after"]
            said = "" if result["triggered"] else "not triggered: "
            tqdm.write(
                f"[ttt] {names[i]}: {said}loss_obs {before['world_model_loss']} -> {after['world_model_loss']}, "
                f"success {before['success']} -> {after['success']}, explore {result['explore_s']:.1f}s, "
                f"adapt {result['adapt_s']:.2f}s, scene {seconds:.1f}s"
            )

    try:
        for i, name in enumerate(names):
            scene_file = out / "scenes" / f"{name}.json"
            kept = read_scene(scene_file, settings, policy=digest, recipe=parts.recipe)
            if kept is not None:
                done[i] = kept
                bar.update(1)
                if progress:
                    tqdm.write(f"[ttt] {name}: finished by an earlier run, kept ({scene_file})")
        pending = [i for i in range(len(todo)) if i not in done]
        detectors: dict = {}  # per task, calibrated once (ttt.trigger=auto)
        if on_ray is None:
            manager = scene_adapters(parts.model, settings)
            for i in pending:
                bar.set_postfix_str(names[i])
                t_scene = time.perf_counter()
                result = play_scene(parts, settings, out, manager, *todo[i], digest=digest, detectors=detectors,
                                    kept=kept_in(), progress=progress)
                finished(i, result, time.perf_counter() - t_scene)
        else:
            if settings.trigger == "auto":  # calibrated here (its episodes on Ray), before any scene is sent
                for task in dict.fromkeys(todo[i][0] for i in pending):
                    detectors[task] = calibrated_detector(parts, settings, out, task, digest)
            refs = {on_ray.submit(*todo[i], detectors=detectors, kept=f"the finished scenes are kept in "
                                  f"{out / 'scenes'}"): i for i in pending}
            finish(refs, lambda i, got: finished(i, on_ray.place(got, parts, out), got["seconds"]),
                   died=lambda i, how: (f"ttt {names[i]}: the Ray worker playing the scene {how}; {kept_in()}, "
                                        "run the same command again to resume"),
                   retries=on_ray.retries)
    finally:
        bar.close()
    return [done[i] for i in range(len(todo))]


def scene_adapters(model, settings: TTTSettings) -> AdapterManager | None:
    """The manager of the scenes' LoRA adapters on ``model`` (``None``: ``ttt.mode`` full or obs_query)."""
    if settings.mode != "lora":
        return None
    return AdapterManager(model, rank=settings.rank, alpha=settings.alpha, dropout=settings.dropout)


def _name(settings: TTTSettings, task: str, index: int, seed: int) -> str:
    scene = make_shift(dict(settings.scenes[index]), seed=seed)
    return scene_name(task, index, scene.values if scene is not None else {}, seed)


def play_scene(parts: TTTParts, settings: TTTSettings, out: Path, manager: AdapterManager | None, task: str,
               index: int, seed: int, *, digest: str, detectors: dict, kept: str = "", progress: bool = True) -> dict:
    """One scene (``ttt.scenes[index]`` sampled by ``seed``): the figures before, its trigger, exploration and
    adaptation, the figures after; its adapter and frame grid saved, the model back as pretrained.

    The work of :func:`run_scenes`, in this process or on a Ray worker (:func:`scene_on_worker`); the scene file is
    the caller's to write.

    Args:
        manager: the adapters (:func:`scene_adapters`; ``None``: full fine-tuning).
        digest: the policy's weights digest, which the adapter is bound to.
        detectors: per task, the shift detector of ``ttt.trigger=auto``, calibrated into it where it has none.
        kept: what an error stopping the run says of the finished scenes.

    Returns:
        the scene's :meth:`SceneResult.to_dict`.
    """
    model = parts.model
    scene = make_shift(dict(settings.scenes[index]), seed=seed)
    shift = scene.values if scene is not None else {}
    name = scene_name(task, index, shift, seed)
    heldout = parts.heldout(task, scene, seed)
    # the policy's own frames, collected once and while the model is still as pretrained
    collect_rollouts = functools.cache(
        lambda: parts.rollouts(task, scene, seed) if parts.rollouts is not None else None)
    base_loss = parts.make_loss(model)
    before = shared_before(parts, scene_name(task, 0, shift, seed), lambda: _measure(
        parts, base_loss, heldout, task, scene, seed, settings.evaluate, rollouts=collect_rollouts()))
    key = scene_key(settings, digest, parts.before_key, parts.recipe)
    adapter = adapter_name(name, key)
    triggered, detection, online = settings.trigger != "never", None, None
    adapter_sha256 = None
    if settings.trigger == "auto":
        detection = detect_scene(parts, settings, out, task, scene, seed, detectors, digest)
        triggered = detection["fires"]
    if not triggered:  # nothing changes: the figures after are the ones before
        after, report, adapter_file = before, AdaptationReport(settings.mode, windows=0, steps=0), None
    elif settings.online:
        after, report, (adapter_file, adapter_sha256), online = _adapt_online(
            parts, settings, out, manager, adapter, digest, task, scene, seed, heldout, collect_rollouts())
    else:
        def explore_and_adapt():  # not called where another run adapted the scene already
            rollouts = collect_rollouts()  # before the adapter exists
            frames = settings.grid_frames if heldout is not None else 0
            grid = predict_frames(model, heldout, frames) if frames else None  # real, and before TTT
            return _explore_and_adapt(parts, settings, out, manager, name, adapter, digest, task, scene,
                                      seed, heldout, kept, grid, progress, rollouts, before=before)

        after, report, adapter_file, adapter_sha256 = shared_adaptation(
            parts, settings, scene_name(task, 0, shift, seed), key, explore_and_adapt, progress)
    return SceneResult(name, task, shift, seed, settings.mode, before, after, report, adapter_file,
                       triggered=triggered, detection=detection, online=online,
                       adapter_sha256=adapter_sha256).to_dict()


def scene_on_worker(files: PolicyFiles, cfg, task: str, index: int, seed: int, *, threads: int, detectors: dict,
                    kept: str = "") -> dict:
    """One Ray task (also callable in-process): :func:`play_scene` with the policy of ``files``, in a folder of its
    own that it removes after; what the driver writes comes back as bytes.

    The scene's held-out episodes are collected into that folder, and no figures are shared with other runs
    there (``ttt.heldout_dir``'s ``before/`` and ``adapted/`` are the driver's machine's): a scene's figures
    depend on its seed alone, so they are those of a local run.

    Args:
        threads: the torch threads to act and adapt on (a reduction split over more threads rounds differently).
        detectors: per task, the driver's calibrated shift detector (``ttt.trigger=auto``).

    Returns:
        ``{"result": the scene's result (its adapter_file this worker's), "adapter": the adapter file's bytes,
        "peft": its peft folder's files, "frames": the frame grid's PNG (``None`` where there is none),
        "worker": worker_info(), "seconds": the scene's wall time here}``.
    """
    t0 = time.perf_counter()
    torch.set_num_threads(threads)
    scratch = Path(tempfile.mkdtemp(prefix="worldagen-ttt-"))
    try:
        policy = files.load(worker_folder(files), text_encoder_path=cfg.model.text_encoder_path)
        cfg = with_values(cfg, {"ttt": {"heldout_dir": str(scratch / "heldout")}})
        settings = TTTSettings.from_recipe(cfg)
        parts = dataclasses.replace(policy_parts(cfg, policy), adapter_dir=scratch / "adapters", before_dir=None)
        torch.manual_seed(settings.seeds[0] if settings.seeds else 0)  # as run_ttt seeds a local run
        result = play_scene(parts, settings, scratch, scene_adapters(parts.model, settings), task, index, seed,
                            digest=policy.weights_digest, detectors=dict(detectors), kept=kept, progress=False)
        adapter = peft = None
        if result["adapter_file"] is not None:
            file = Path(result["adapter_file"])
            adapter = file.read_bytes()
            peft = {p.name: p.read_bytes() for p in sorted(file.with_suffix("").iterdir()) if p.is_file()}
        grid = scratch / f"frames_{result['scene']}.png"
        return {"result": result, "adapter": adapter, "peft": peft,
                "frames": grid.read_bytes() if grid.is_file() else None, "worker": worker_info(),
                "seconds": time.perf_counter() - t0}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


class RayScenes:
    """TTT's scenes as Ray tasks (``eval.backend=ray``), for :func:`run_scenes`.

    The policy folder travels by content (:class:`~worldagen_rl.acting.ray_backend.PolicyFiles`, loaded and checked
    against its digests on the worker); each scene is :func:`scene_on_worker`, reserving ``ray.num_cpus`` CPUs and
    ``ray.num_gpus`` GPUs, acting and adapting on ``train.threads`` torch threads (else as many as the driver has),
    and run again, whole, up to ``ray.max_retries`` times where its worker dies. The calibration of
    ``ttt.trigger=auto`` is played on Ray too (:attr:`errors`).

    Args:
        cfg: the recipe (its ``ray`` group says where and how).
        policy: the policy the driver loaded.
    """

    def __init__(self, cfg, policy) -> None:
        self.cfg = cfg
        #: :func:`~worldagen_rl.ttt.detect.live_errors` on Ray: the driver's calibration episodes
        self.errors = RayErrors(cfg, policy)
        self.files, self.threads, self.retries = self.errors.files, self.errors.threads, self.errors.retries
        self.remote = remote(scene_on_worker, cfg.ray)

    def submit(self, task: str, index: int, seed: int, *, detectors: dict, kept: str = ""):
        """Send one scene; returns its Ray reference (its result: :func:`scene_on_worker`'s)."""
        return self.remote.remote(self.files, self.cfg, task, index, seed, threads=self.threads,
                                  detectors=detectors, kept=kept)

    @staticmethod
    def place(got: dict, parts: TTTParts, out: Path) -> dict:
        """A finished scene's adapter and frame grid written on this machine (where a local run writes them); its
        result, naming them, with its worker."""
        result = dict(got["result"])
        if got["adapter"] is not None:
            name = Path(result["adapter_file"]).stem
            result["adapter_file"], result["adapter_sha256"] = place_adapter(
                got["adapter"], got["peft"], parts.adapter_path(out, name))
        if got["frames"] is not None:
            write_atomic(out / f"frames_{result['scene']}.png", got["frames"])
        return {**result, "worker": got["worker"]}


def _explore_and_adapt(parts: TTTParts, settings: TTTSettings, out: Path, manager, name, adapter, digest, task, scene,
                       seed, heldout, kept: str, grid, progress: bool, rollouts=None, *, before: dict):
    """Explore the scene, adapt (a fresh adapter named ``adapter``, or the backbone), measure again; the model back
    as it was. An adaptation the guard refuses (``ttt.guard_fraction``) was undone: the figures after are
    ``before``, and no adapter is saved.

    Returns:
        ``(after, report, adapter_file, adapter_sha256)`` (``None`` for the two last with full fine-tuning).
    """
    model = parts.model
    snapshot = None
    adapter_sha256 = None
    if manager is not None:
        manager.add(adapter, seed=seed)
    else:  # full fine-tuning or the world model's queries: an exact copy to put back
        snapshot = WeightSnapshot(find_backbone(model) if settings.mode == "full" else model)
    adapter_file = None
    collector = None
    try:
        loss_module = parts.make_loss(model)
        lock = exploration_lock(settings.heldout_dir)
        try:
            env, actor = parts.explore_env(task, scene, seed, settings.explorations)
            env = guard_physics(env)
            policy = exploration_policy(
                settings.explore, env.full_action_spec[parts.action_key], actor,
                noise=settings.explore_noise, action_key=parts.action_key,
            )
            torch.manual_seed(seed)
            collector = exploration_collector(env, policy, settings.frames)
            report, _ = adapt(
                model, loss_module, collector, parts.windows(settings.windows),
                total_frames=settings.frames * settings.explorations, mode=settings.mode,
                adapters=manager, steps=settings.steps, optim=settings.optim,
                val_fraction=settings.val_fraction, patience=settings.patience,
                guard_fraction=settings.guard_fraction,
            )
        except NonFiniteLossError as err:
            raise NonFiniteLossError(
                f"ttt {name}: {err}; the model is left as pretrained and {kept}"
            ) from None
        except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError) as err:
            if not worker_died(err):
                raise
            raise RuntimeError(
                f"ttt {name}: an exploration env worker process died ({type(err).__name__}: {err}); "
                f"{kept}, run the same command again to resume"
            ) from err
        finally:
            # the exploration's worker processes (about 1.5 GB each) end before the evaluation after
            if collector is not None:
                shutdown, collector = collector, None
                shutdown_collector(shutdown, env)
            if lock is not None:
                os.close(lock)
        if report.unstable and progress:
            tqdm.write(f"[ttt] {name}: {report.unstable} exploration episode(s) ended by unstable "
                       "physics, left out of the adaptation")
        if report.guard_kept is False:  # undone: the policy is the pretrained one, as a scene not triggered
            if progress:
                tqdm.write(f"[ttt] {name}: the guard refused the adaptation (loss_obs on its windows "
                           f"{report.guard_loss[0]:.4g} -> {report.guard_loss[1]:.4g}); the policy stays as pretrained")
            return before, report, None, None
        after = _measure(parts, loss_module, heldout, task, scene, seed, settings.evaluate, rollouts=rollouts)
        if grid is not None:
            real, pred_before = grid
            _, pred_after = predict_frames(model, heldout, len(real))
            plot_frame_grid(real, pred_before, pred_after, out / f"frames_{name}.png", title=name)
        if manager is not None:
            adapter_file, adapter_sha256 = save_adapter(manager, adapter, parts.adapter_path(out, adapter), digest)
    finally:
        # whatever happened, the next scene starts from the pretrained model
        if collector is not None:
            shutdown_collector(collector, env)
        if manager is not None and adapter in manager.names:
            manager.remove(adapter)
        if snapshot is not None:
            snapshot.restore()
    return after, report, adapter_file, adapter_sha256


def _adapt_online(parts: TTTParts, settings: TTTSettings, out: Path, manager, name, digest, task, scene, seed,
                  heldout, rollouts=None):
    """``ttt.online``: the evaluation episodes with one step per executed unit into a fresh adapter (``name``),
    removed after.

    Returns:
        ``(after, report, (adapter_file, adapter_sha256), online)``: the figures of those episodes and the
        held-out loss with the adapter as they left it, an :class:`AdaptationReport` of the steps, the saved
        adapter and its digest, and the :class:`~worldagen_rl.ttt.online.OnlineReport` as a dict.
    """
    if parts.evaluate_online is None:
        raise ValueError("ttt.online: these TTT parts cannot act with a wrapped policy (TTTParts.evaluate_online)")
    model = parts.model
    manager.add(name, seed=seed)
    made: list[OnlineAdaptation] = []
    try:
        loss_module = parts.make_loss(model)

        def wrap(policy):
            made.append(OnlineAdaptation(
                policy, loss_module, manager.parameters(name), parts.windows(1), optim=settings.optim))
            return made[-1]

        figures = dict(parts.evaluate_online(task, scene, seed, wrap))
        after = _measure(parts, loss_module, heldout, task, scene, seed, figures=figures, rollouts=rollouts)
        saved = save_adapter(manager, name, parts.adapter_path(out, name), digest)
    finally:
        if name in manager.names:
            manager.remove(name)  # the next scene starts from the pretrained model
    online = made[-1].report if made else None
    steps = online.steps if online else 0
    report = AdaptationReport(
        "lora", windows=steps, steps=steps, loss_obs=list(online.loss_obs) if online else [],
        loss_obs_after=online.loss_obs_after[-1] if online and online.loss_obs_after else None,
        trainable=sum(p.numel() for p in made[-1].params) if made else 0, adapt_s=online.adapt_s if online else 0.0,
    )
    return after, report, saved, online.to_dict() if online else None


def detect_scene(parts: TTTParts, settings: TTTSettings, out: Path, task, scene, seed, detectors: dict,
                 digest: str = "") -> dict:
    """``ttt.trigger=auto``: the scene's score after ``ttt.detect_units`` units of acting, against the threshold
    of the task's detector (calibrated once per run into ``detectors``: :func:`calibrated_detector`)."""
    if parts.probe is None or parts.calibration is None:
        raise ValueError("ttt.trigger=auto: these TTT parts cannot act with the world step (TTTParts.probe, "
                         "TTTParts.calibration)")
    if task not in detectors:
        detectors[task] = calibrated_detector(parts, settings, out, task, digest)
    detector = detectors[task]
    errors = parts.probe(task, scene, seed, settings.detect_units)
    score = scene_score(errors, settings.detect_units)
    return {"fires": detector.fires(score), "score": score, "threshold": detector.threshold,
            "units": settings.detect_units, "episodes": len(errors), "false_alarm": detector.false_alarm}


def calibrated_detector(parts: TTTParts, settings: TTTSettings, out: Path, task: str, digest: str = ""):
    """The task's :class:`~worldagen_rl.ttt.detect.ShiftDetector`, calibrated once per run.

    The in-distribution errors (``parts.calibration``) are kept in
    ``out/calibration.json`` (per task: the units, the key of what they were played with
    (:func:`~worldagen_rl.ttt.identity.calibration_key`: the policy ``digest``, else
    :attr:`TTTParts.policy_digest`, and the settings it depends on),
    the errors per episode and the threshold), so a resumed run judges its scenes on the same
    threshold; an entry of another key is computed again, one written before entries had a key
    is read with a one-line warning where its units are this run's.
    """
    path = out / "calibration.json"
    key = calibration_key(digest or parts.policy_digest, settings, parts.recipe)
    saved = json.loads(path.read_text()) if path.is_file() else {}
    entry = saved.get(task)
    if entry is not None and "key" not in entry and entry.get("units") == settings.detect_units:
        warnings.warn(f"{path}: {task}'s calibration is from before calibrations recorded their policy; kept on "
                      "its units alone", stacklevel=2)
    elif entry is None or entry.get("units") != settings.detect_units or entry.get("key") != key:
        entry = {"units": settings.detect_units, "key": key,
                 "errors": parts.calibration(task, settings.detect_units)}
    detector = calibrate(entry["errors"], settings.detect_units)
    if saved.get(task) != {**entry, "threshold": detector.threshold}:
        saved[task] = {**entry, "threshold": detector.threshold}
        write_atomic(path, json.dumps(saved, indent=2))
    return detector


def check_folder_writable(folder: Path, what: str) -> None:
    """Check that ``folder`` is, or can be made, a folder this process writes in (its nearest existing parent is).

    Raises:
        RecipeError: it cannot be; one line naming ``what`` and the folder.

    Examples:
        >>> import tempfile
        >>> file = Path(tempfile.mkdtemp()) / "taken"
        >>> _ = file.write_text("")
        >>> try:
        ...     check_folder_writable(file / "adapters", "the policy's adapters")
        ... except RecipeError as err:
        ...     print(str(err).replace(str(file), "FILE"))
        the policy's adapters: FILE/adapters: FILE is a file, expected a folder
    """
    path = Path(folder).absolute()
    nearest = next(p for p in (path, *path.parents) if p.exists() or p == p.parent)
    if not nearest.is_dir():
        raise RecipeError(f"{what}: {folder}: {nearest} is {'a file' if nearest.is_file() else 'not a folder'}, "
                          "expected a folder")
    if not os.access(nearest, os.W_OK | os.X_OK):
        raise RecipeError(f"{what}: {folder}: cannot write in {nearest} (permission denied); copy the policy "
                          "folder somewhere writable, or give ttt.mode=full or obs_query, which save no adapter")


def run_ttt(cfg, *, progress: bool = True, checkpoint: str | None = None) -> dict:
    """``worldagen ttt``: every scene of the recipe; writes ``<out_dir>/ttt/`` and returns its JSON.

    One run per folder: a second ``worldagen ttt`` on the same ``out_dir`` is a
    ``CheckpointError`` naming the folder and the first run's pid (an ``flock``,
    released by the OS if the first run is killed).
    """
    settings = TTTSettings.from_recipe(cfg)
    # what the run writes in, before any work: out_dir, the shared held-out folder, and the policy's adapters/
    check_writable(cfg, ["out_dir", "ttt.heldout_dir"], "recipe")
    try:
        folder = policy_folder(cfg, checkpoint)
    except RecipeError:
        folder = None  # no such policy: said where the policy is loaded, once this run holds out_dir
    if folder is not None and settings.mode == "lora":
        check_folder_writable(folder / "adapters", "the policy's adapters")
    out = Path(cfg.out_dir) / "ttt"
    made = [p for p in (out, *out.parents) if not p.exists()]  # the folders this run creates, deepest first
    out.mkdir(parents=True, exist_ok=True)
    lock = exclusive_lock(out, f"the TTT folder {out}", error=CheckpointError)
    try:
        torch.manual_seed(settings.seeds[0] if settings.seeds else 0)
        on_ray = None
        try:
            if cfg.eval.backend == "ray":  # the scenes as Ray tasks, the calibration's episodes too
                policy = ttt_policy(cfg, checkpoint)
                on_ray = RayScenes(cfg, policy)
                parts = policy_parts(cfg, policy, errors=on_ray.errors)
            else:
                parts = ttt_parts(cfg, checkpoint)  # else the recipe's policy, as `worldagen eval` resolves it
        except WorldAgenError as err:
            if err.exit_code == 2:  # a policy or recipe refused before any work: leave nothing behind
                (out / ".lock").unlink(missing_ok=True)
                for folder in made:
                    if not any(folder.iterdir()):
                        folder.rmdir()
            raise
        logger = make_logger(cfg.logger, Path(cfg.out_dir), "ttt")
        results = run_scenes(parts, settings, out, progress=progress, logger=logger, on_ray=on_ray)
        unit = world_model_error(parts.make_loss(parts.model), None, weighted=True).unit  # what the figures are in
        return write_report(results, out, cfg, error_unit=unit)
    finally:
        os.close(lock)
