"""Shift detection from the world model's prediction error on the policy's own live frames.

While the policy acts, the actor's world step predicts the next unit's frames;
when they arrive, their error is written under
:data:`~worldagen_rl.models.actor.WORLD_ERROR_KEY` (``("world", "error")``,
NaN on steps with no new prediction). An episode's score after ``k`` units is
the mean of its first ``k`` errors. :class:`ShiftDetector` is calibrated on
the scores of in-distribution rollouts (validation scenes): its threshold is
the ``1 - false_alarm`` quantile of those scores, so at most ``false_alarm``
of in-distribution episodes fire. Against a shifted scene's scores it reports
the AUROC (threshold-free) and the detection rate at that threshold, for each
``k``: after how many units of acting the detector can decide.

:func:`live_errors` rolls a policy out with its world step on and returns
each episode's errors (the chunk executor carries them into every step);
:func:`calibrate` and :func:`scene_score` are what ``ttt.trigger=auto``
decides with; :func:`run_detect` is ``worldagen detect``.

Examples:
    >>> det = ShiftDetector(false_alarm=0.05).calibrate([0.010, 0.011, 0.012, 0.013, 0.014] * 4)
    >>> det.threshold, det.fires(0.02), det.fires(0.012)
    (0.014, True, False)
    >>> auroc([0.03, 0.02], [0.01, 0.02])  # one tie counts a half
    0.875
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tqdm.auto import tqdm

from worldagen_rl.acting.loggers import make_logger
from worldagen_rl.acting.metrics import markdown_table
from worldagen_rl.acting.policy_env import load_policy
from worldagen_rl.acting.ray_backend import PolicyFiles, connect, finish, ray, remote, worker_folder, worker_info
from worldagen_rl.acting.rollout import play_episodes
from worldagen_rl.envs.shifts import make_shift
from worldagen_rl.errors import RecipeError
from worldagen_rl.io import write_atomic
from worldagen_rl.objectives.world_error import PIXEL_MSE
from worldagen_rl.recipe import eval_seed, recipe_dict, save_recipe, task_names, with_values
from worldagen_rl.transforms.units import unit_start

__all__ = ["RayErrors", "ShiftDetector", "auroc", "calibrate", "detect_groups", "detection_report", "episode_errors",
           "errors_on_worker", "live_errors", "log_detection", "scene_score", "scores_after"]


def auroc(positives: Sequence[float], negatives: Sequence[float]) -> float:
    """Area under the ROC curve of scores where a higher score means "shifted".

    The probability that a random positive scores above a random negative,
    ties counted a half (the Mann-Whitney U statistic over the pairs).

    Raises:
        ValueError: an empty set of positives or negatives.
    """
    pos, neg = np.asarray(positives, float), np.asarray(negatives, float)
    if pos.size == 0 or neg.size == 0:
        raise ValueError(f"auroc: needs scores of both kinds, got {pos.size} positives and {neg.size} negatives")
    ranks = _ranks(np.concatenate([pos, neg]))  # average ranks: ties share theirs
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2
    return float(u / (pos.size * neg.size))


def _ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, tied values given the mean of their ranks (what scipy.stats.rankdata does)."""
    order = np.argsort(values, kind="mergesort")
    ranks = np.empty(values.size, float)
    sorted_values = values[order]
    i = 0
    while i < values.size:
        j = i
        while j + 1 < values.size and sorted_values[j + 1] == sorted_values[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


@dataclass
class ShiftDetector:
    """Fires when an episode's world-model error is above what in-distribution episodes show.

    Args:
        false_alarm: the share of in-distribution episodes allowed to fire. Defaults to ``0.05``.

    Attributes:
        threshold: the calibrated score above which the detector fires (``None`` before calibration).
        calibration: the in-distribution scores it was calibrated on.

    Examples:
        >>> ShiftDetector(false_alarm=0.5).calibrate([1.0, 2.0, 3.0, 4.0]).threshold
        2.0
    """

    false_alarm: float = 0.05
    threshold: float | None = None
    calibration: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 0.0 < self.false_alarm < 1.0:
            raise ValueError(f"ShiftDetector: false_alarm must be in (0, 1), got {self.false_alarm}")

    def calibrate(self, scores: Iterable[float]) -> ShiftDetector:
        """Set the threshold from in-distribution scores: at most ``false_alarm`` of them lie above it."""
        values = sorted(float(s) for s in scores if math.isfinite(s))
        if not values:
            raise ValueError("ShiftDetector.calibrate: no finite in-distribution scores")
        # the smallest score that leaves at most floor(false_alarm * n) scores strictly above it
        allowed = math.floor(self.false_alarm * len(values))
        self.threshold = values[len(values) - 1 - allowed]
        self.calibration = values
        return self

    def fires(self, score: float) -> bool:
        """Whether ``score`` is above the threshold (a NaN score never fires)."""
        if self.threshold is None:
            raise RuntimeError("ShiftDetector: calibrate it on in-distribution scores first")
        return bool(score > self.threshold)

    def rate(self, scores: Iterable[float]) -> float:
        """The share of ``scores`` that fire."""
        values = [float(s) for s in scores]
        return sum(self.fires(s) for s in values) / len(values) if values else 0.0


def episode_errors(rollout) -> list[float]:
    """The world model's live errors of one rollout (a step TensorDict ``[T]``), in order, NaNs dropped."""
    from worldagen_rl.models.actor import WORLD_ERROR_KEY

    values = rollout.get(WORLD_ERROR_KEY, None)
    if values is None:
        raise KeyError(f"episode_errors: the rollout has no {WORLD_ERROR_KEY}; act with the world step on")
    flat = values.reshape(-1).tolist()
    return [v for v in flat if math.isfinite(v)]


def scores_after(errors: Sequence[Sequence[float]], units: int) -> list[float]:
    """Each episode's score after ``units`` units: the mean of its first ``units`` errors (NaN if it has none)."""
    return [float(np.mean(e[:units])) if len(e) else float("nan") for e in errors]


def detection_report(
    in_distribution: Sequence[Sequence[float]],
    shifted: dict[str, Sequence[Sequence[float]]],
    *,
    units: Sequence[int] = (1, 2, 4, 8),
    false_alarm: float = 0.05,
    in_distribution_test: Sequence[Sequence[float]] | None = None,
) -> dict:
    """AUROC and detection rate at ``false_alarm`` per shift family, after each number of acting units.

    Args:
        in_distribution: per calibration episode (validation scenes, no shift), its live errors.
        shifted: per shift family, per episode, its live errors.
        in_distribution_test: unshifted episodes of other scenes (test seeds) on which the
            false-alarm rate is measured; ``None``: on the calibration episodes themselves
            (at most ``false_alarm`` by construction, so not a measurement).

    Returns:
        ``{"false_alarm", "rows": [{"family", "units", "auroc", "detection_rate", "threshold",
        "false_alarm_rate", "episodes"}], "decides_after": {family: units}}``, where
        ``decides_after`` is the fewest units whose detection rate reaches 0.5 (``None``: never).
    """
    rows, decides = [], {}
    for family, episodes in shifted.items():
        decides[family] = None
        for k in units:
            calm = [s for s in scores_after(in_distribution, k) if math.isfinite(s)]
            hot = [s for s in scores_after(episodes, k) if math.isfinite(s)]
            if not calm or not hot:
                continue
            det = ShiftDetector(false_alarm).calibrate(calm)
            rate = det.rate(hot)
            held = calm if in_distribution_test is None else [
                s for s in scores_after(in_distribution_test, k) if math.isfinite(s)]
            rows.append({"family": family, "units": k, "auroc": auroc(hot, held), "detection_rate": rate,
                         "threshold": det.threshold, "false_alarm_rate": det.rate(held), "episodes": len(hot),
                         "false_alarm_measured_on": "calibration" if in_distribution_test is None else "held-out"})
            if decides[family] is None and rate >= 0.5:
                decides[family] = k
    return {"false_alarm": false_alarm, "rows": rows, "decides_after": decides}


def calibrate(errors: Sequence[Sequence[float]], units: int, false_alarm: float = 0.05) -> ShiftDetector:
    """The detector of ``ttt.trigger=auto``: calibrated on each in-distribution episode's score after ``units`` units.

    Args:
        errors: per in-distribution episode (unshifted validation scenes), its live errors in order.
        units: the units of acting a score averages (``ttt.detect_units``).
        false_alarm: the share of in-distribution episodes allowed to fire. Defaults to ``0.05``.

    Examples:
        >>> calibrate([[0.1, 0.3], [0.2, 0.2], [0.4, 0.0], [0.5, 0.5]], units=2, false_alarm=0.25).threshold
        0.2
    """
    return ShiftDetector(false_alarm).calibrate(s for s in scores_after(errors, units) if math.isfinite(s))


def scene_score(errors: Sequence[Sequence[float]], units: int) -> float:
    """A scene's score: the median over its episodes of each one's score after ``units`` units (NaN: none).

    The median of a few episodes fires on an unshifted scene less often than
    one episode does, so ``auto`` adapts an unshifted scene at most as often as
    the detector's false-alarm rate.

    Examples:
        >>> scene_score([[0.1, 0.3], [0.2, 0.2], [0.9, 0.9]], units=2)
        0.2
    """
    scores = [s for s in scores_after(errors, units) if math.isfinite(s)]
    return float(np.median(scores)) if scores else float("nan")


def live_errors(cfg, policy, task: str, seeds: Sequence[int], *, shift=None, units: int | None = None,
                progress: bool = False, desc: str = "detect") -> list[list[float]]:
    """The policy's live world-model errors in the episodes ``seeds`` of ``task`` (one list per episode).

    Each error is in the policy's :meth:`~worldagen_rl.policy.WorldAgenPolicy.error_unit` (the pixel
    MSE, unweighted: the chunk executor's :data:`~worldagen_rl.models.actor.WORLD_ERROR_KEY`, the
    same squared error on patches as :func:`~worldagen_rl.objectives.world_error.world_model_error`'s).

    The policy acts as evaluation makes it act (:func:`~worldagen_rl.acting.rollout.play_episodes`), with its
    world step on; with ``units``, each episode stops once it has given
    ``units`` errors (the error of unit ``j`` comes when unit ``j + 1`` starts).
    Episodes ended by unstable physics are left out.

    Raises:
        RecipeError: a policy without a world model (nothing to detect with).
    """
    c = policy.config
    if not c.world_model:
        raise RecipeError("recipe: eval.policy: the policy has no world model (model.world_model=false); "
                          "its live error is what detects a shift")
    override = {"eval": {"world_step": True}}
    if units is not None:
        steps = int(unit_start(torch.tensor(units), c.n, c.m)) + 1  # the step at which the units-th error comes
        override["env"] = {"horizon": min(steps, cfg.env.horizon) if cfg.env.horizon else steps}
    acting = with_values(cfg, override)
    seeds = [int(s) for s in seeds]
    _, _, rollouts = play_episodes(acting, policy, task, seeds, shift=shift, keep_rollouts=len(seeds),
                                   progress=progress, desc=desc)
    return [episode_errors(r)[:units] if units is not None else episode_errors(r) for r in rollouts]


def report_units(detect_units: int) -> list[int]:
    """The units of acting after which ``worldagen detect`` reports: 1, 2, 4, 8 and ``ttt.detect_units``.

    Examples:
        >>> report_units(4), report_units(12)
        ([1, 2, 4, 8], [1, 2, 4, 8, 12])
    """
    return sorted({1, 2, 4, 8, int(detect_units)})


def errors_on_worker(files: PolicyFiles, cfg, task: str, seeds: list[int], *, shift=None, units: int | None = None,
                     threads: int) -> dict:
    """One Ray task (also callable in-process): :func:`live_errors` of ``seeds`` with the policy of ``files``.

    Args:
        threads: the torch threads to act on (a reduction split over more threads rounds differently).

    Returns:
        ``{"errors": [[error, ...], ...], "worker": worker_info()}``.
    """
    torch.set_num_threads(threads)
    policy = files.load(worker_folder(files), text_encoder_path=cfg.model.text_encoder_path)
    return {"errors": live_errors(cfg, policy, task, seeds, shift=shift, units=units), "worker": worker_info()}


class RayErrors:
    """:func:`live_errors` played on Ray (``eval.backend=ray``): each group of episodes one Ray task.

    The policy folder travels by content (:class:`~worldagen_rl.acting.ray_backend.PolicyFiles`, checked against
    its digests on the worker); each task acts on ``train.threads`` torch threads, else on as many as the driver
    has, so that on one host its errors are the local ones. A task whose worker dies is run again, whole, up to
    ``ray.max_retries`` times.

    Args:
        cfg: the recipe (its ``ray`` group says where and how).
        policy: the policy the driver loaded.
    """

    def __init__(self, cfg, policy) -> None:
        connect(cfg.ray.address)
        self.retries = cfg.ray.max_retries
        self.files = ray.put(PolicyFiles.of(policy))
        self.remote = remote(errors_on_worker, cfg.ray)
        self.threads = cfg.train.threads or torch.get_num_threads()

    def submit(self, cfg, task: str, seeds, *, shift=None, units: int | None = None):
        """Send one group; returns its Ray reference (its result: :func:`errors_on_worker`'s)."""
        return self.remote.remote(self.files, cfg, task, [int(s) for s in seeds], shift=shift, units=units,
                                  threads=self.threads)

    def died(self, what: str, how: str) -> str:
        """The one line of a group whose worker died past its retries."""
        return f"{what}: the Ray worker playing its episodes {how}; run the same command again"

    def __call__(self, cfg, policy, task: str, seeds, *, shift=None, units: int | None = None, progress: bool = False,
                 desc: str = "detect") -> list[list[float]]:
        """:func:`live_errors`' errors, played on Ray (``policy`` is not sent: the one given at construction is)."""
        got: dict = {}
        finish({self.submit(cfg, task, seeds, shift=shift, units=units): desc}, got.__setitem__, died=self.died,
               retries=self.retries)
        return got[desc]["errors"]


def detect_groups(cfg) -> dict[str, tuple]:
    """The groups of episodes ``worldagen detect`` plays, by the key ``played.json`` keeps them under:
    ``{key: (task, seeds, shift)}``, in the order a local run plays them (:func:`run_detect` says which)."""
    episodes = cfg.eval.episodes
    groups: dict[str, tuple] = {}
    for t, task in enumerate(task_names(cfg)):
        first = cfg.eval.validation_seed + 1000 * t
        groups[f"{task} calibration"] = (task, range(first, first + episodes), None)
        for index, spec in enumerate(cfg.ttt.scenes):
            for seed in cfg.ttt.seeds:
                scene = make_shift(dict(spec), seed=seed)
                start = eval_seed(cfg) + 1000 * seed
                groups[f"{task} {index} {_family(scene)} seed {seed}"] = (task, range(start, start + episodes), scene)
                if cfg.eval.split == "test":  # a seed's unshifted test episodes: the same for every scene of that seed
                    groups.setdefault(f"{task} unshifted {cfg.eval.split} seed {seed}",
                                      (task, range(start, start + episodes), None))
    return groups


def _family(scene) -> str:
    return "+".join(scene.values) if scene is not None else "none"


def run_detect(cfg, *, progress: bool = True) -> dict:
    """``worldagen detect``: how well the policy's live world-model error detects each shift of ``ttt.scenes``.

    Per task, the policy (``load_policy``) acts with its world step on in

    * ``eval.episodes`` unshifted validation episodes (seeds ``eval.validation_seed + 1000 i + k``
      for task ``i``): the calibration, as ``ttt.trigger=auto`` calibrates;
    * every scene of ``ttt.scenes`` x ``ttt.seeds``: ``eval.episodes`` episodes each, from the
      seeds TTT evaluates the scene on (``eval_seed + 1000 * seed + k``), pooled per shift family;
    * with ``eval.split=test``, the same test episodes unshifted: the false-alarm rate is measured
      on them (else on the calibration episodes, which the table says).

    Each episode acts for the largest of :func:`report_units`. Written to
    ``<out_dir>/detect/``: ``detect.json`` (per task, :func:`detection_report`
    and the errors of every episode), ``detect.md`` (the table) and the
    resolved recipe; ``played.json`` keeps every finished group's errors, so that a rerun after a kill
    plays only the others (keyed on the policy's weights digest and the env and eval settings the episodes are
    played with). Each row's AUROC and detection rate go to the recipe's TorchRL logger
    (``logger.backend``, experiment ``detect``: :func:`log_detection`).

    With ``eval.backend=ray`` each group of episodes (:func:`detect_groups`) is a Ray task (:class:`RayErrors`),
    all sent at once; the driver alone writes ``played.json`` as they finish, and ``detect.json`` gains
    ``workers``: per group played in this run, where it ran (:func:`~worldagen_rl.acting.ray_backend.worker_info`).
    The bar advances per finished group.
    """
    settings_units = report_units(cfg.ttt.detect_units)
    most = max(settings_units)
    policy = load_policy(cfg)
    episodes = cfg.eval.episodes
    groups = detect_groups(cfg)
    payload = {"units": settings_units, "false_alarm": 0.05, "episodes": episodes, "tasks": {}}
    folder = Path(cfg.out_dir) / "detect"
    # what the played episodes depend on: the policy's weights, where and how it acts, which seeds
    acting = {f"{group}.{k}": v for group in ("env", "eval")
              for k, v in recipe_dict(getattr(cfg, group)).items()
              if f"{group}.{k}" not in ("eval.workers", "eval.videos", "eval.policy", "eval.checkpoint",
                                        "eval.backend")}
    played = _Played(folder / "played.json", {"units": most, "episodes": episodes, "policy": policy.weights_digest,
                                              "recipe": acting},
                     legacy={"units": most, "episodes": episodes, "policy": str(policy.folder)})
    logger = make_logger(cfg.logger, Path(cfg.out_dir), "detect")
    missing = {key: group for key, group in groups.items() if key not in played.groups}
    bar = tqdm(total=len(groups), initial=len(groups) - len(missing), desc="detect", unit="group",
               disable=not progress, dynamic_ncols=True)
    try:
        if cfg.eval.backend == "ray":
            on_ray = RayErrors(cfg, policy)
            workers = payload["workers"] = {}

            def finished(key: str, got: dict) -> None:
                played.add(key, got["errors"])
                workers[key] = got["worker"]
                bar.update(1)

            refs = {on_ray.submit(cfg, task, seeds, shift=scene, units=most): key
                    for key, (task, seeds, scene) in missing.items()}
            finish(refs, finished, died=on_ray.died, retries=on_ray.retries)
        for key, (task, seeds, scene) in missing.items() if cfg.eval.backend != "ray" else ():
            bar.set_postfix_str(key)
            played.add(key, live_errors(cfg, policy, task, seeds, shift=scene, units=most, progress=False,
                                        desc=f"detect {key}"))
            bar.update(1)
    finally:
        bar.close()
    for task in task_names(cfg):
        calm = played.groups[f"{task} calibration"]
        shifted: dict[str, list] = {}
        held: list | None = [] if cfg.eval.split == "test" else None
        for index, spec in enumerate(cfg.ttt.scenes):
            for seed in cfg.ttt.seeds:
                family = _family(make_shift(dict(spec), seed=seed))
                shifted.setdefault(family, []).extend(played.groups[f"{task} {index} {family} seed {seed}"])
                if held is not None:
                    held.extend(played.groups[f"{task} unshifted {cfg.eval.split} seed {seed}"])
        report = detection_report(calm, shifted, units=settings_units, in_distribution_test=held)
        payload["tasks"][task] = {**report, "errors": {"calibration": calm, "shifted": shifted,
                                                       "unshifted_test": held}}
    print(write_detect_report(payload, folder, cfg, error_unit=policy.error_unit()))
    log_detection(logger, payload)
    return payload


def log_detection(logger, payload: dict) -> None:
    """A detect report's figures to a TorchRL logger: ``<task>/<family>/auroc`` and ``.../detection_rate``, each at
    the step of its units of acting (``None``: nothing logged).

    Examples:
        >>> class Printer:
        ...     def log_scalar(self, name, value, step=None): print(name, value, step)
        >>> row = {"family": "light", "units": 2, "auroc": 0.75, "detection_rate": 0.5}
        >>> log_detection(Printer(), {"tasks": {"robosuite/Lift": {"rows": [row]}}})
        robosuite/Lift/light/auroc 0.75 2
        robosuite/Lift/light/detection_rate 0.5 2
    """
    if logger is None:
        return
    for task, report in payload["tasks"].items():
        for row in report["rows"]:
            for figure in ("auroc", "detection_rate"):
                logger.log_scalar(f"{task}/{row['family']}/{figure}", row[figure], step=row["units"])


class _Played:
    """The live errors of each finished group of episodes, kept in ``path`` so that a stopped ``worldagen detect``
    plays only the groups it had not finished (each group's episodes depend on their seeds alone). A file kept
    under other settings (units, episodes, policy) is set aside and the groups are played again; one kept under
    ``legacy`` (what files recorded before they named the policy by its weights digest) is read with a one-line
    warning."""

    def __init__(self, path, settings: dict, legacy: dict | None = None) -> None:
        self.path, self.settings, self.groups = Path(path), settings, {}
        if self.path.is_file():
            saved = json.loads(self.path.read_text())
            if _backend_left_out(saved.get("settings")) == settings:
                self.groups = saved["groups"]
            elif legacy is not None and saved.get("settings") == legacy:
                warnings.warn(f"{self.path}: played before detect keyed its episodes on the policy's weights; kept on "
                              "the policy's folder", stacklevel=2)
                self.groups = saved["groups"]

    def add(self, key: str, errors: list) -> None:
        self.groups[key] = errors
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path, json.dumps({"settings": self.settings, "groups": self.groups}))


def _backend_left_out(settings):
    """Kept settings as they are keyed now: files written before ``eval.backend`` was left out of their key held it
    (it is no part of what an episode measured: a Ray worker plays the local episodes)."""
    if isinstance(settings, dict) and isinstance(settings.get("recipe"), dict):
        return {**settings, "recipe": {k: v for k, v in settings["recipe"].items() if k != "eval.backend"}}
    return settings


def write_detect_report(payload: dict, folder, cfg=None, *, error_unit: str = PIXEL_MSE) -> str:
    """``detect.json`` (``payload``) and ``detect.md`` (a row per task, family and units) in ``folder``; returns the table.

    The scores and thresholds are live world-model errors in ``error_unit`` (the policy's
    :meth:`~worldagen_rl.policy.WorldAgenPolicy.error_unit`: the pixel MSE the chunk executor
    measures), named in the threshold column's header.

    Examples:
        >>> import tempfile
        >>> calm = [[0.01, 0.01]] * 20
        >>> report = detection_report(calm, {"light": [[0.03, 0.03]] * 4}, units=(1, 2))
        >>> table = write_detect_report({"tasks": {"toy/Reach": report}}, tempfile.mkdtemp())
        >>> table.splitlines()[0].split(" | ")[5]
        'threshold (pixel MSE)'
        >>> table.splitlines()[2]
        '| toy/Reach | light | 1 | 1.000 | 100.0% | 0.01 | 0.0% (calibration) | 4 | 1 |'
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / "detect.json", json.dumps(payload, indent=2))
    rows = []
    for task, report in payload["tasks"].items():
        for r in report["rows"]:
            decides = report["decides_after"].get(r["family"])
            rows.append({"task": task, "family": r["family"], "units": r["units"], "AUROC": f"{r['auroc']:.3f}",
                         "detected at 5% false alarm": f"{100 * r['detection_rate']:.1f}%",
                         f"threshold ({error_unit})": f"{r['threshold']:.4g}",
                         "false alarm": f"{100 * r['false_alarm_rate']:.1f}% ({r['false_alarm_measured_on']})",
                         "episodes": r["episodes"], "decides after (units)": "never" if decides is None else decides})
    table = markdown_table(rows) if rows else "no episode gave a live error (episodes shorter than two units?)"
    write_atomic(folder / "detect.md", table + "\n")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    return table
