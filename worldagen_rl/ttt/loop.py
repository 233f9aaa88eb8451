"""``worldagen ttt RECIPE.yaml``: for every scene, measure, explore, adapt, measure again.

A *scene* (DESIGN.md) is one sampled shift held fixed: each entry of
``ttt.scenes`` is a shift spec (:func:`~worldagen_rl.envs.shifts.make_shift`)
and each seed of ``ttt.seeds`` samples it once; exploration, held-out data
and evaluation all run in that same scene. Per scene:

1. *before*: the world model's ``loss_obs`` on held-out shifted expert
   trajectories, and the policy's success rate (Wilson 95% interval) and
   chain length;
2. explore (``ttt.explorations`` seeds x ``ttt.frames`` frames, one
   batched collector) and adapt (a fresh LoRA adapter, or full fine-tuning
   of the backbone), timed apart;
3. *after*: the same figures with the adapter active; the adapter is saved
   (``adapters/<scene>--<key12>.safetensors`` of the policy folder with ``worldagen ttt``,
   :attr:`TTTParts.adapter_dir`; ``key12`` the :func:`adaptation_key` of what made it,
   :func:`adapter_name`), bound to the policy's weights digest, never over another
   adapter (:func:`save_adapter`), its file and sha256 recorded in the scene result,
   and removed (full fine-tuning: the
   backbone is restored from its exact snapshot), so every scene starts from
   the pretrained model.

The world-model figure is ``loss_obs`` as the loss module returns it
(weighted by ``loss.obs_weight``, 0.1 by default: divide by it for the
pixel MSE that evaluation's ``world_model_error`` reports).

``ttt.trigger`` says which scenes adapt: ``always`` (every one, as above),
``never`` (none: the figures after are the ones before, exactly a run
without TTT) or ``auto``: the policy first acts ``ttt.detect_units`` units in
``ttt.explorations`` episodes of the scene with its world step on, and the
scene adapts only where the median of their live errors is above the
threshold of a :class:`~worldagen_rl.ttt.detect.ShiftDetector` calibrated on
unshifted validation episodes (computed once per run and kept in
``calibration.json``); the scene result says ``triggered`` and, under
``detection``, the score and the threshold. ``ttt.online`` replaces explore
then adapt by adaptation while acting
(:class:`~worldagen_rl.ttt.online.OnlineAdaptation`): the evaluation
episodes after are played from the same seeds as before, with one step into a
fresh adapter after each executed unit; the result's ``online`` holds the
steps and each step's ``loss_obs`` before and after.

Runs of one policy and scenes share work through ``ttt.heldout_dir``: the
held-out episodes, each scene's figures before TTT (``before/``, keyed by
:func:`before_key`) and each scene's exploration, adaptation and figures after
(``adapted/``, keyed by :func:`adaptation_key`), so that ``never`` plays
nothing and ``auto`` only probes where ``always`` has already adapted.

Written to ``<out_dir>/ttt/``: ``ttt.json`` (per scene and overall;
``ttt_partial.json`` holds the finished scenes while the run goes on),
``ttt.md`` (the table), ``ttt_before_after.png`` (a chart per shift),
``frames_<scene>.png`` (real next frames beside the predictions before and
after adaptation), ``scenes/<scene>.json`` (one finished scene each), and
the resolved recipe. A tqdm bar runs over the scenes; each finished scene's
before/after figures (``<scene>/before/success``, ``<scene>/after/world_model_loss``,
...) and its adaptation loss (``<scene>/adapt/loss_obs`` per optimiser step,
``<scene>/adapt/loss_obs_after``) go to the recipe's TorchRL logger
(``logger.backend``, experiment ``ttt``).

Resuming: a scene's result file is written atomically (a temporary file
renamed into place) after its adapter and frame grid, so it exists exactly
when the scene is finished. A run that is killed and started again keeps
every finished scene as it is and recomputes only the others, which then
come out as in an uninterrupted run: each scene depends on its own seed
alone. Every kept result is keyed on the policy's weights digest and on
the settings it reads, declared once in :data:`DEPENDS_ON`: a scene file
of another policy, or written under other settings that it depends on (rank,
lr, eval.episodes, ...), is refused with a message naming the file and the
setting, and one of settings it never reads is kept. A scene file from before
results recorded their policy (``docs/results/ttt_lift``) is kept on its
``ttt`` settings with a one-line warning.

Faults: the exploration env runs behind
:class:`~worldagen_rl.envs.runtime.UnstablePhysics`, so an exploration
episode whose physics goes unstable is ended, left out of the adaptation
windows and counted (``adaptation.unstable``), and the other explorations
go on; an env worker process that dies stops the run with a one-line
``RuntimeError`` naming the scene (the finished scenes are kept for the rerun);
a non-finite ``loss_obs`` is never stepped: the run stops with a
:class:`~worldagen_rl.errors.NonFiniteLossError` naming the scene, the
step and the loss term, the model back as pretrained.

The loop itself (:func:`run_scenes`) takes a :class:`TTTParts`: the model
and the factories it needs. :func:`ttt_parts` builds them from a recipe and
a pretrained checkpoint through acting: the policy in its env
(``worldagen_rl.acting.policy_env``) and its rollouts
(``worldagen_rl.acting.rollout``); tests build small ones by hand.
"""

from __future__ import annotations

import functools
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from omegaconf import OmegaConf

from worldagen_rl.envs.runtime import close_env, guard_physics, worker_died
from worldagen_rl.recipe import TTT_PRESETS, TTTConfig, check_writable, eval_seed, load_recipe, save_recipe, task_names
from worldagen_rl.io import json_digest, sha256_file, tensor_digest, write_atomic
from worldagen_rl.data.collect import collect_demos
from worldagen_rl.data.store import StoreError, TrajectoryStore, exclusive_lock
from worldagen_rl.errors import AdapterError, CheckpointError, NonFiniteLossError, RecipeError, WorldAgenError
from worldagen_rl.keys import UNIT
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.ttt.adapt import AdaptationReport, WeightSnapshot, adapt, observation_loss
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.ttt.explore import ExplorationWindows, exploration_collector, exploration_policy
from worldagen_rl.acting.loggers import make_logger
from worldagen_rl.acting.metrics import markdown_table, paired_comparison, wilson_interval
from worldagen_rl.acting.policy_env import load_policy, make_policy_env, policy_folder
from worldagen_rl.acting.rollout import EvalResult, play_episodes

__all__ = [
    "SceneResult",
    "TTTParts",
    "TTTSettings",
    "plot_before_after",
    "plot_frame_grid",
    "predict_frames",
    "read_scene",
    "log_scene",
    "run_scenes",
    "run_ttt",
    "save_adapter",
    "scene_name",
    "paired_success",
    "summarize",
    "ttt_parts",
    "acting_parts",
    "adapter_name",
    "calibrated_detector",
    "check_folder_writable",
    "DEPENDS_ON",
    "depends",
    "recipe_values",
    "write_report",
]


@dataclass
class TTTSettings(TTTConfig):
    """The ``ttt`` group of a recipe, as plain values: the fields and defaults of
    :class:`worldagen_rl.recipe.TTTConfig`, read from a resolved recipe.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> s = TTTSettings.from_recipe(load_recipe(None, ["ttt.rank=16"]))
        >>> s.rank, s.lr, s.steps, s.val_fraction, s.windows
        (16, 0.0005, 10, 0.25, 10)
    """

    @classmethod
    def from_recipe(cls, cfg) -> TTTSettings:
        """The recipe's ``ttt`` group, with its preset's values (``ttt.preset``) applied."""
        values = OmegaConf.to_container(cfg.ttt, resolve=True)
        known = {k: v for k, v in values.items() if k in cls.__dataclass_fields__}
        if known.get("preset"):
            known.update(TTT_PRESETS[known["preset"]])
        return cls(**known)


@dataclass
class TTTParts:
    """What the TTT loop needs from the rest of the toolkit.

    Attributes:
        model: the pretrained ``WorldAgen`` (adapted in place, restored after each scene).
        make_loss: ``make_loss(model) -> LossModule`` returning ``loss_obs``
            (called after the adapter is added, so the loss sees its parameters).
        windows: ``windows(count) -> ExplorationWindows``: cuts the exploration
            batch into ``count`` no-language windows per trajectory, with
            pretraining's ``TrajectoryUnits`` and the step transforms the
            exploration env has not applied already.
        explore_env: ``explore_env(task, scene, seed, count) -> (env, actor)``: the
            scene's env batched over ``count`` explorations (seeded from ``seed``)
            and the pretrained actor acting in it (for the policy kinds).
        heldout: ``heldout(task, scene, seed) -> TensorDict | None``: unit windows
            of shifted expert trajectories, for the world-model loss and the frame grid.
        rollouts: ``rollouts(task, scene, seed) -> TensorDict | None``: unit windows of the
            pretrained policy's own frames in the scene (what it sees when it acts), cut before
            any adaptation: the second held-out world-model figure (``world_model_loss_rollouts``).
            ``None``: not measured.
        evaluate: ``evaluate(task, scene, seed) -> dict`` with ``success``,
            ``success_low``, ``success_high``, ``episodes``, ``chain_length``:
            the policy's evaluation in the scene, with the model as it is now.
        tasks: the env names to adapt on.
        action_key: where the actor writes the action that the noise perturbs.
        adapter_dir: the folder of the scenes' adapters: ``worldagen ttt`` saves them in the
            policy folder's ``adapters/``, so that they travel with the policy
            (``None``: ``<out>/adapters``).
        calibration: ``calibration(task, units) -> [[error, ...], ...]``: the policy's live
            world-model errors (:func:`~worldagen_rl.ttt.detect.live_errors`) over the first
            ``units`` units of in-distribution episodes (unshifted validation scenes), one list
            per episode; what ``ttt.trigger=auto`` calibrates its detector on.
        probe: ``probe(task, scene, seed, units) -> [[error, ...], ...]``: the same in the scene,
            over ``ttt.explorations`` episodes of its own seeds: what ``auto`` judges the scene on.
        evaluate_online: ``evaluate_online(task, scene, seed, wrap) -> dict``: ``evaluate``'s
            episodes (the same seeds) with the acting policy passed through ``wrap`` first
            (``ttt.online``: :class:`~worldagen_rl.ttt.online.OnlineAdaptation`).

    Examples:
        :func:`ttt_parts` builds them from a recipe; ``tests/ttt/test_loop.py`` builds
        small ones by hand (a toy env, a tiny model) and runs :func:`run_scenes` on them.
    """

    model: nn.Module
    make_loss: Callable[[nn.Module], Any]
    windows: Callable[[int], ExplorationWindows]
    explore_env: Callable[[str, Any, int, int], tuple[Any, Any]]
    heldout: Callable[[str, Any, int], TensorDictBase | None]
    evaluate: Callable[[str, Any, int], dict]
    tasks: list[str]
    action_key: Any = "action"
    adapter_dir: Path | None = None  # where each scene's adapter is saved (None: <out>/adapters)
    calibration: Callable[[str, int], list[list[float]]] | None = None
    probe: Callable[[str, Any, int, int], list[list[float]]] | None = None
    evaluate_online: Callable[[str, Any, int, Callable], dict] | None = None
    rollouts: Callable[[str, Any, int], TensorDictBase | None] | None = None
    #: where each scene's figures before TTT are kept for other runs of the same policy and scenes (the TTT
    #: ablations' variants, never / always / auto, online): ``<before_dir>/<scene>-<before_key>.json``; ``None``: not kept
    before_dir: Path | None = None
    before_key: str = ""
    #: the policy's :attr:`~worldagen_rl.policy.WorldAgenPolicy.weights_digest`, which every kept result and saved
    #: adapter is bound to; empty: the digest of :attr:`model`'s state dict as the run starts
    policy_digest: str = ""
    #: the recipe's values outside ``ttt`` that kept results may depend on (:func:`recipe_values`), flat
    recipe: dict[str, Any] = field(default_factory=dict)

    def adapter_path(self, out: Path, name: str) -> Path:
        """Where adapter ``name`` (:func:`adapter_name`) is saved: :attr:`adapter_dir`, else ``<out>/adapters``."""
        return (self.adapter_dir or out / "adapters") / f"{name}.safetensors"


@dataclass
class SceneResult:
    """Before/after figures of one scene.

    Examples:
        >>> figures = {"success": 0.5, "world_model_loss": 0.01}
        >>> r = SceneResult("Lift-0-mass2-seed0", "robosuite/Lift", {"mass": 2.0}, 0, "lora",
        ...                 figures, figures, AdaptationReport("lora", windows=36, steps=1))
        >>> r.to_dict()["shift"], r.to_dict()["adaptation"]["windows"]
        ({'mass': 2.0}, 36)
    """

    scene: str
    task: str
    shift: dict[str, float]
    seed: int
    mode: str
    before: dict[str, Any]
    after: dict[str, Any]
    adaptation: AdaptationReport
    adapter_file: str | None = None
    triggered: bool = True
    detection: dict | None = None
    online: dict | None = None
    adapter_sha256: str | None = None  # io.sha256_file of adapter_file, as saved

    def to_dict(self) -> dict:
        return {
            "scene": self.scene,
            "task": self.task,
            "shift": self.shift,
            "seed": self.seed,
            "mode": self.mode,
            "before": self.before,
            "after": self.after,
            "explore_s": round(self.adaptation.explore_s, 3),
            "adapt_s": round(self.adaptation.adapt_s, 3),
            "adaptation": self.adaptation.to_dict(),
            "adapter_file": self.adapter_file,
            "adapter_sha256": self.adapter_sha256,
            "triggered": self.triggered,
            "detection": self.detection,
            "online": self.online,
        }


def scene_name(task: str, index: int, shift: dict[str, float], seed: int) -> str:
    """A file-safe, readable scene name (no ``.``: it also names the scene's LoRA adapter).

    Examples:
        >>> scene_name("robosuite/Lift", 0, {"mass": 2.0, "light": 0.25}, 1)
        'Lift-0-mass2-light0p25-seed1'
    """
    parts = "-".join(f"{k}{v:.3g}".replace(".", "p") for k, v in shift.items()) or "none"
    return f"{task.rsplit('/', 1)[-1]}-{index}-{parts}-seed{seed}".replace(" ", "")


# ------------------------------------------------------------------ measures
def predict_frames(model: nn.Module, windows: TensorDictBase, count: int, camera: str | None = None):
    """Real and predicted next frames of the first ``count`` windows' last unit, uint8 ``[count, H, W, 3]``.

    Args:
        model: the ``WorldAgen`` (run as it is now: base or adapted).
        windows: unit windows with world-model targets.
        count: frames to return.
        camera: which camera. Defaults to the model's first.

    Returns:
        ``(real, predicted)``.
    """
    from worldagen_rl.models.heads import unpatchify

    c = model.config
    camera = camera or c.cameras[0]
    batch = windows[:count].clone()
    was = model.training
    model.eval()
    with torch.no_grad():
        out = model(batch)
    model.train(was)
    pred = out.get((UNIT, "pred", camera))[:, -1, 0]  # last unit, first frame of the chunk
    pred = unpatchify(pred.float().clamp(0, 1), c.patch_size, c.image_size)
    real = batch.get((UNIT, "target", camera))[:, -1, 0]
    to_img = lambda x: x.permute(0, 2, 3, 1).cpu().numpy()  # noqa: E731
    return to_img(real), to_img((pred * 255).round().to(torch.uint8))


def plot_frame_grid(real: np.ndarray, before: np.ndarray, after: np.ndarray, path: Path, title: str = "") -> Path:
    """Rows: real next frame, prediction before TTT, prediction after TTT; one column per window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = real.shape[0]
    fig, axes = plt.subplots(3, cols, figsize=(1.8 * cols, 5.6), squeeze=False)
    for row, (label, imgs) in enumerate((("real", real), ("before TTT", before), ("after TTT", after))):
        for col in range(cols):
            ax = axes[row][col]
            ax.imshow(imgs[col])
            ax.set_xticks([])
            ax.set_yticks([])
            if col == 0:
                ax.set_ylabel(label)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def by_family(results: list[dict]) -> dict[str, list[dict]]:
    """Scene results grouped by shift family (the shift's names joined, e.g. ``"mass"``), in order.

    Examples:
        >>> list(by_family([{"shift": {"mass": 2.0}}, {"shift": {"light": 0.3}}, {"shift": {}}]))
        ['mass', 'light', 'none']
    """
    groups: dict[str, list[dict]] = {}
    for r in results:
        groups.setdefault("+".join(r["shift"]) or "none", []).append(r)
    return groups


def plot_before_after(results: list[dict], path: Path) -> Path:
    """Per shift family, success rate (with its 95% interval) and world-model loss before/after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_family(results)
    names = list(groups)
    x = np.arange(len(names))
    fig, (ax_s, ax_w) = plt.subplots(1, 2, figsize=(max(6, 2.2 * len(names) + 2), 3.8))
    for offset, when, colour in ((-0.18, "before", "#999999"), (0.18, "after", "#2a7ab9")):
        rates, lows, highs, losses = [], [], [], []
        for name in names:
            pooled = _pooled_success(groups[name], when)
            rates.append(pooled["success"] if pooled["episodes"] else np.nan)
            lows.append(pooled["success"] - pooled["success_low"] if pooled["episodes"] else 0.0)
            highs.append(pooled["success_high"] - pooled["success"] if pooled["episodes"] else 0.0)
            rs = groups[name]
            vals = [r[when]["world_model_loss"] for r in rs if r[when]["world_model_loss"] is not None]
            losses.append(float(np.mean(vals)) if vals else np.nan)
        ax_s.bar(x + offset, rates, 0.36, yerr=[lows, highs], capsize=3, color=colour, label=f"{when} TTT")
        ax_w.bar(x + offset, losses, 0.36, color=colour, label=f"{when} TTT")
    for ax, label in ((ax_s, "success rate (95% CI)"), (ax_w, "held-out loss_obs")):
        ax.set_xticks(x, names, rotation=20, ha="right")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    ax_s.set_ylim(0, 1)
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _pooled_success(results: list[dict], when: str) -> dict:
    """Success pooled over scenes (episodes summed, Wilson 95% interval); ``None`` where none was rolled out."""
    rolled = [r[when] for r in results if r[when].get("episodes")]
    n = sum(d["episodes"] for d in rolled)
    if not n:
        return {"success": None, "success_low": None, "success_high": None, "episodes": 0}
    k = round(sum(d["success"] * d["episodes"] for d in rolled))
    lo, hi = wilson_interval(k, n)
    return {"success": round(k / n, 4), "success_low": round(lo, 3), "success_high": round(hi, 3), "episodes": n}


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def paired_success(results: list[dict]) -> dict | None:
    """Episodes solved after TTT and not before (``won``) and the reverse (``lost``), paired by scene and seed, with
    the exact McNemar p-value (:func:`~worldagen_rl.acting.metrics.paired_comparison`, after against before);
    ``None`` where a side has no per-episode outcomes.

    Raises:
        UnmatchedEpisodesError: a scene whose episodes after are not those before, naming them.

    Examples:
        >>> side = lambda *ok: {"per_episode": [{"seed": i, "success": v} for i, v in enumerate(ok)]}
        >>> paired_success([{"before": side(1, 0, 0), "after": side(1, 1, 0)}])
        {'pairs': 3, 'won': 1, 'lost': 0, 'p': 1.0}
    """
    if any(not r["before"].get("per_episode") or not r["after"].get("per_episode") for r in results):
        return None
    # a scene is named by its place in results (two scenes of one seed play the same seeds)
    after, before = ([{"scene": r.get("scene", i), "index": i, **e} for i, r in enumerate(results)
                      for e in r[when]["per_episode"]] for when in ("after", "before"))
    return paired_comparison(after, before, key=("index", "scene", "seed")).counts()


def summarize(results: list[dict]) -> dict:
    """Pooled figures over ``results``: success (Wilson interval), mean chain length, losses and times.

    ``loss_obs_change`` is the mean over scenes of each scene's after - before
    held-out loss (paired: the same windows before and after), with how many
    scenes it went down in; ``rollouts_change`` and ``rollouts_down`` say the
    same of the loss on the policy's own rollouts, and ``paired`` compares the
    episodes before and after (:func:`paired_success`).

    Examples:
        >>> side = lambda s, l: {"success": s, "episodes": 10, "chain_length": s, "world_model_loss": l}
        >>> rs = [{"before": side(0.5, 0.2), "after": side(0.7, 0.1), "explore_s": 1.0, "adapt_s": 2.0}]
        >>> o = summarize(rs)
        >>> o["after"]["success"], o["loss_obs_change"], o["loss_obs_down"], o["rollouts_change"]
        (0.7, -0.1, 1, None)
    """
    out = {"scenes": len(results)}
    for when in ("before", "after"):
        out[when] = {
            **_pooled_success(results, when),
            "chain_length": _mean(r[when].get("chain_length") for r in results),
            "world_model_loss": _mean(r[when]["world_model_loss"] for r in results),
            "world_model_loss_rollouts": _mean(r[when].get("world_model_loss_rollouts") for r in results),
        }
    for figure, name in (("world_model_loss", "loss_obs"), ("world_model_loss_rollouts", "rollouts")):
        changes = [r["after"][figure] - r["before"][figure] for r in results
                   if r["after"].get(figure) is not None and r["before"].get(figure) is not None]
        out[f"{name}_change"] = round(float(np.mean(changes)), 6) if changes else None
        out[f"{name}_down"] = sum(c < 0 for c in changes)
    out["paired"] = paired_success(results) if results else None
    out["triggered"] = sum(bool(r.get("triggered", True)) for r in results)
    out["explore_s_median"] = float(np.median([r["explore_s"] for r in results])) if results else 0.0
    out["adapt_s_median"] = float(np.median([r["adapt_s"] for r in results])) if results else 0.0
    return out


def write_report(results: list[dict], folder: Path, cfg=None) -> dict:
    """``ttt.json``, ``ttt.md`` and ``ttt_before_after.png`` in ``folder``; returns the JSON payload."""
    folder.mkdir(parents=True, exist_ok=True)
    families = by_family(results)
    payload = {"scenes": results, "families": {f: summarize(rs) for f, rs in families.items()},
               "overall": summarize(results)}
    write_atomic(folder / "ttt.json", json.dumps(payload, indent=2))
    (folder / "ttt_partial.json").unlink(missing_ok=True)

    def rate(d):
        if d.get("success") is None:
            return "-"
        if d.get("success_low") is None:
            return f"{100 * d['success']:.1f}%"
        return f"{100 * d['success']:.1f}% [{100 * d['success_low']:.1f}, {100 * d['success_high']:.1f}]"

    def loss(d, figure="world_model_loss"):
        return "-" if d.get(figure) is None else f"{d[figure]:.5f}"

    def chain(d):
        return "-" if d.get("chain_length") is None else f"{d['chain_length']:.2f}"

    def paired(p):
        return "-" if p is None else f"+{p['won']}/-{p['lost']} (p={p['p']:.3g})"

    def row(label, mode, before, after, explore, adapt, adapted="-", pairs=None):
        return {"scene": label, "mode": mode, "adapted": adapted, "loss_obs before": loss(before),
                "loss_obs after": loss(after), "rollouts before": loss(before, "world_model_loss_rollouts"),
                "rollouts after": loss(after, "world_model_loss_rollouts"),
                "success before": rate(before), "success after": rate(after), "paired": paired(pairs),
                "chain before": chain(before), "chain after": chain(after), "explore s": explore, "adapt s": adapt}

    def adapted(r):
        if not r.get("triggered", True):
            return "no (not triggered)" if r.get("detection") else "no"
        return "online" if r.get("online") else "yes"

    rows = [row(r["scene"], r["mode"], r["before"], r["after"], f"{r['explore_s']:.1f}", f"{r['adapt_s']:.2f}",
                adapted(r), paired_success([r])) for r in results]
    pooled = [(f"{f} ({len(families[f])} scenes)", s) for f, s in payload["families"].items()] if len(families) > 1 else []
    for label, summary in pooled + [(f"overall ({payload['overall']['scenes']})", payload["overall"])]:
        rows.append(row(label, results[0]["mode"] if results else "-", summary["before"], summary["after"],
                        f"{summary['explore_s_median']:.1f} (median)", f"{summary['adapt_s_median']:.2f} (median)",
                        f"{summary['triggered']} of {summary['scenes']}", summary["paired"]))
    table = markdown_table(rows)
    write_atomic(folder / "ttt.md", table + "\n")
    if results:
        plot_before_after(results, folder / "ttt_before_after.png")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    print(table)
    return payload


# ------------------------------------------------------------------- resuming
#: The recipe settings each kept TTT result is computed from, declared once: the scene results
#: (``scenes/``), the figures before TTT shared between runs (``<heldout_dir>/before``), a scene's
#: exploration, adaptation and figures after (``<heldout_dir>/adapted``), the adapters' names, a run's
#: calibration (``calibration.json``). A group's name (``env``, ``eval``) stands for all its keys but those
#: of :data:`_NOT_READ`. Every kept result is also keyed on its scene (its file's name) and on the policy's
#: weights digest; a setting in none of its lists never invalidates it.
DEPENDS_ON: dict[str, tuple[str, ...]] = {
    # the policy in the scene: evaluated, and measured on held-out expert windows and its own rollouts
    "before": ("env", "eval", "data.context_actions", "data.action_noise", "data.stop_after_success",
               "ttt.evaluate", "ttt.frames", "ttt.heldout_episodes", "ttt.rollout_episodes"),
    # explore the scene, then step a fresh adapter (or the backbone) on its windows
    "adaptation": ("ttt.explore", "ttt.explore_noise", "ttt.frames", "ttt.explorations", "ttt.windows", "ttt.mode",
                   "ttt.rank", "ttt.alpha", "ttt.dropout", "ttt.lr", "ttt.weight_decay", "ttt.clip_grad",
                   "ttt.steps", "ttt.optimizer", "ttt.momentum", "ttt.val_fraction", "ttt.patience"),
    # adapt while acting: one step into a fresh adapter per executed unit of the evaluation episodes
    "online": ("ttt.online", "ttt.mode", "ttt.rank", "ttt.alpha", "ttt.dropout", "ttt.lr", "ttt.weight_decay",
               "ttt.clip_grad", "ttt.optimizer", "ttt.momentum"),
    # whether the scene adapts at all, and (auto) what it is judged on
    "trigger": ("ttt.trigger",),
    "detection": ("ttt.detect_units",),
    # the in-distribution errors a run calibrates its shift detector on
    "calibration": ("env", "eval", "ttt.detect_units"),
}

#: keys of a group that no kept result reads: how many workers play the episodes, videos, and which policy
#: (the policy is the weights digest, wherever its folder is)
_NOT_READ = ("eval.workers", "eval.videos", "eval.policy", "eval.checkpoint", "eval.adapter")


def recipe_values(cfg) -> dict[str, Any]:
    """The recipe's values outside ``ttt`` that :data:`DEPENDS_ON` names, flat (``{"eval.episodes": 50, ...}``).

    Examples:
        >>> values = recipe_values(load_recipe(None, ["eval.episodes=3", "eval.workers=4"]))
        >>> values["eval.episodes"], "eval.workers" in values, "data.store" in values
        (3, False, False)
    """
    out = {}
    for key in sorted({k for keys in DEPENDS_ON.values() for k in keys if not k.startswith("ttt.")}):
        group, _, name = key.partition(".")
        values = OmegaConf.to_container(cfg[group], resolve=True)
        out.update({f"{group}.{k}": v for k, v in values.items() if (not name or k == name)})
    return {k: v for k, v in out.items() if k not in _NOT_READ}


def depends(kinds: Sequence[str], settings: TTTSettings, recipe: dict[str, Any]) -> dict[str, Any]:
    """The settings a kept result of ``kinds`` (keys of :data:`DEPENDS_ON`) is computed from, by dotted key.

    ``ttt`` values are read from ``settings``, the others from ``recipe`` (:func:`recipe_values`; a key it does
    not hold, as in the loop's tests, is left out).

    Examples:
        >>> depends(["trigger", "detection"], TTTSettings(trigger="auto"), {})
        {'ttt.trigger': 'auto', 'ttt.detect_units': 4}
        >>> depends(["calibration"], TTTSettings(), {"eval.episodes": 3, "data.store": "x"})
        {'eval.episodes': 3, 'ttt.detect_units': 4}
    """
    out: dict[str, Any] = {}
    for kind in kinds:
        for key in DEPENDS_ON[kind]:
            group, _, name = key.partition(".")
            if group == "ttt":
                out[key] = getattr(settings, name)
            else:
                out.update({k: v for k, v in recipe.items() if k == key or (not name and k.startswith(f"{group}."))})
    return out


def scene_kinds(settings: TTTSettings) -> tuple[str, ...]:
    """What a scene result of this run depends on (keys of :data:`DEPENDS_ON`): ``never`` neither explores nor
    adapts, ``online`` adapts on the evaluation episodes, ``auto`` also judges the scene first.

    Examples:
        >>> scene_kinds(TTTSettings(trigger="never")), scene_kinds(TTTSettings(online=True))
        (('before', 'trigger'), ('before', 'trigger', 'online'))
    """
    if settings.trigger == "never":
        return ("before", "trigger")
    kinds = ("before", "trigger", "online" if settings.online else "adaptation")
    return kinds + (("detection",) if settings.trigger == "auto" else ())


@functools.cache
def _defaults() -> dict[str, Any]:
    """Every dependency at its default: what a setting newer than a kept file was when the file was written."""
    return depends(list(DEPENDS_ON), TTTSettings(), recipe_values(load_recipe(None)))


def _record(settings: TTTSettings, policy: str, recipe: dict[str, Any]) -> dict:
    """What a scene file records of what made it: the ``ttt`` settings it depends on and its identity (the
    policy's weights digest and the other recipe values it depends on)."""
    values = depends(scene_kinds(settings), settings, recipe)
    return {"settings": {k.removeprefix("ttt."): v for k, v in values.items() if k.startswith("ttt.")},
            "identity": {"policy": policy, "recipe": {k: v for k, v in values.items() if not k.startswith("ttt.")}}}


def read_scene(path: Path, settings: TTTSettings, *, policy: str | None = None,
               recipe: dict[str, Any] | None = None) -> dict | None:
    """The finished scene stored at ``path`` (``None`` if it is not there).

    Args:
        path: ``<out>/scenes/<scene>.json``.
        settings: this run's settings; the file must have been written under the same ones, where the
            scene depends on them (:func:`scene_kinds`).
        policy: this run's policy's weights digest; the file must have been written by the same policy.
            ``None``: not checked.
        recipe: this run's :func:`recipe_values`, checked as ``settings`` are. ``None``: not checked.

    A file written before scene results recorded their policy (``docs/results/ttt_lift``) is read with a
    one-line warning, on its ``ttt`` settings alone.

    Raises:
        CheckpointError: the file is not a scene result (truncated or altered); names the file.
        RecipeError: the file was written by another policy, or with other settings; names the file and the setting.

    Examples:
        >>> import tempfile
        >>> read_scene(Path(tempfile.mkdtemp()) / "Lift-0-mass2-seed0.json", TTTSettings()) is None
        True
    """
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
        recorded, result = dict(saved["settings"]), dict(saved["result"])
        identity = saved.get("identity")
        if identity is not None:
            identity = {"policy": str(identity["policy"]), "recipe": dict(identity["recipe"])}
        missing = sorted({"scene", "task", "shift", "seed", "mode", "before", "after", "explore_s", "adapt_s"}
                         - set(result))
        if missing:
            raise KeyError(", ".join(missing))
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: not a TTT scene result ({type(err).__name__}: {err}); "
                              "delete it to run the scene again") from None
    if identity is None:
        warnings.warn(f"{path}: a scene result from before they recorded their policy; kept on its ttt settings "
                      "alone (its policy and env/eval settings cannot be checked)", stacklevel=2)
    elif policy is not None and identity["policy"] != policy:
        raise RecipeError(f"{path}: finished by the policy with weights sha256 {identity['policy'][:12]}, this run's "
                          f"policy is {policy[:12]}; use another out_dir")
    values = {f"ttt.{k}": v for k, v in recorded.items()} | (identity["recipe"] if identity else {})
    defaults = _defaults()
    for key, value in depends(scene_kinds(settings), settings, recipe or {}).items():
        if identity is None and not key.startswith("ttt."):
            continue  # not recorded
        # a setting newer than the file was at its default when the file was written
        was = values.get(key, defaults.get(key))
        if was != value:
            raise RecipeError(f"{path}: finished with {key}={was!r}, this run asks {key}={value!r}; use another "
                              "out_dir or the same settings")
    return result


# ---------------------------------------------------------------------- loop
#: what a scene keeps of each side's figures; ``per_episode`` (seed and success of each episode) pairs the sides
_SIDE_KEYS = ("success", "success_low", "success_high", "episodes", "chain_length", "world_model_loss",
              "world_model_loss_rollouts", "unstable", "per_episode")


def _measure(parts: TTTParts, loss_module, heldout, task, scene, seed, evaluate: bool = True,
             figures: dict | None = None, rollouts=None) -> dict:
    if figures is None:
        figures = dict(parts.evaluate(task, scene, seed)) if evaluate else {"episodes": 0}
    figures["world_model_loss"] = observation_loss(loss_module, heldout) if heldout is not None else None
    figures["world_model_loss_rollouts"] = observation_loss(loss_module, rollouts) if rollouts is not None else None
    side = {k: figures.get(k) for k in _SIDE_KEYS}
    if side["per_episode"] is not None:
        side["per_episode"] = [{"seed": e["seed"], "success": bool(e["success"])} for e in side["per_episode"]]
    return side


def _kept(path: Path | None, compute: Callable[[], dict]) -> dict:
    """``compute()``'s JSON figures, read from ``path`` where another run left them, else computed and left
    there (atomically); ``path=None``: computed, not kept."""
    if path is None:
        return compute()
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(value, indent=2))
    return value


def _shared_before(parts: TTTParts, scene: str, measure: Callable[[], dict]) -> dict:
    """The scene's figures before TTT: read from :attr:`TTTParts.before_dir` where another run of the same
    policy, scene and measurement settings left them, else measured (and left there)."""
    path = None if parts.before_dir is None else Path(parts.before_dir) / f"{scene}-{parts.before_key}.json"
    return _kept(path, measure)


def adaptation_key(settings: TTTSettings, before: str, kind: str = "adaptation") -> str:
    """What a scene's adaptation gives depends on, hashed: the figures' own key (:func:`before_key`: the policy,
    the env, evaluation, the held-out data) and the ``ttt`` settings of ``DEPENDS_ON[kind]`` (``"adaptation"``:
    explore then adapt; ``"online"``). It keys the shared ``adapted/`` figures and names the scene's adapter.

    Examples:
        >>> s = lambda *o: TTTSettings.from_recipe(load_recipe(None, list(o)))
        >>> adaptation_key(s(), "k") == adaptation_key(s("ttt.trigger=auto", "ttt.seeds=[0,1]"), "k")
        True
        >>> adaptation_key(s(), "k") == adaptation_key(s("ttt.lr=0.001"), "k"), adaptation_key(s(), "k") == adaptation_key(s(), "j")
        (False, False)
    """
    return json_digest([before, depends([kind], settings, {})])[:12]


def adapter_name(scene: str, key: str) -> str:
    """A scene's adapter (its file ``adapters/<name>.safetensors``): the scene and the 12-hex key of what made it
    (:func:`adaptation_key`), so that runs with other settings or another policy never share a file.

    Examples:
        >>> adapter_name("Lift-0-mass2-seed0", "0123456789ab")
        'Lift-0-mass2-seed0--0123456789ab'
    """
    return f"{scene}--{key}"


def save_adapter(manager: AdapterManager, name: str, path: Path, base_digest: str) -> tuple[str, str]:
    """Save adapter ``name`` to ``path``, bound to the policy ``base_digest``; a finished adapter is never replaced.

    The file is written beside ``path`` and linked into place only where ``path`` does not exist, so two runs
    never tear or replace one another's file. An existing ``path`` holding the same tensors, settings and binding
    is the same adapter (the same scene, policy and settings give the same weights) and is kept; with others it
    is another run's, and the run stops without touching it.

    Returns:
        ``(path, sha256)``: the file (as a string, what the scene result records) and its
        :func:`~worldagen_rl.io.sha256_file`.

    Raises:
        AdapterError: ``path`` holds another adapter; names the file and both digests.

    Examples:
        >>> import tempfile
        >>> net = torch.nn.Module(); net.up_proj = torch.nn.Linear(2, 2)
        >>> adapters = AdapterManager(net, rank=1); adapters.add("s--k", seed=0)
        >>> path = Path(tempfile.mkdtemp()) / "adapters" / "s--k.safetensors"
        >>> file, digest = save_adapter(adapters, "s--k", path, "ab" * 32)
        >>> save_adapter(adapters, "s--k", path, "ab" * 32) == (file, digest)  # the same adapter: kept
        True
        >>> adapters.load(path, name="again", base_digest="cd" * 32)
        Traceback (most recent call last):
        ...
        worldagen_rl.errors.AdapterError: ...made on the policy with weights sha256 abababababab, not this one...
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    new = path.with_name(f".{path.name}.new")
    manager.save(name, new, peft=False, base_digest=base_digest)
    try:
        os.link(new, path)  # fails where path exists: the check and the write are one step
    except FileExistsError:
        # the header holds the tensors' digest, the settings and the binding (its key order varies from one
        # write to the next, so the files' bytes are compared through it)
        kept, made = _adapter_header(path), _adapter_header(new)
        if kept != made:
            raise AdapterError(
                f"{path}: a finished adapter of other weights (tensors sha256 {str(kept.get('sha256'))[:12]}, this "
                f"run's {made['sha256'][:12]}); an adapter is never overwritten: move the file away to adapt this "
                "scene again") from None
    finally:
        new.unlink(missing_ok=True)
    digest = sha256_file(path)
    manager.save_peft(name, path.with_suffix(""))
    return str(path), digest


def _adapter_header(path: Path) -> dict:
    """An adapter file's header (``{}`` where it is not a safetensors file)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError):
        return {}


def _shared_adaptation(parts: TTTParts, settings: TTTSettings, scene: str, key: str, compute: Callable[[], tuple],
                       progress: bool = False) -> tuple:
    """A scene's ``(after, report, adapter_file, adapter_sha256)``: read from ``<before_dir>/../adapted`` where
    another run of the same policy, scene and adaptation settings (``key``) left them (``ttt.trigger=auto`` where
    ``always`` already adapted), else explored, adapted and measured (and left there). Exploring and adapting a
    scene is seeded by the scene alone, so both runs would give the same figures; the adapter file and frame grid
    are the first run's."""
    path = None if parts.before_dir is None else Path(parts.before_dir).parent / "adapted" / f"{scene}-{key}.json"
    if progress and path is not None and path.is_file():
        tqdm.write(f"[ttt] {scene}: explored and adapted by an earlier run with the same settings, kept ({path})")

    def computed() -> dict:
        after, report, adapter_file, adapter_sha256 = compute()
        return {"after": after, "adaptation": report.to_dict(), "adapter_file": adapter_file,
                "adapter_sha256": adapter_sha256}

    kept = _kept(path, computed)
    return kept["after"], AdaptationReport(**kept["adaptation"]), kept["adapter_file"], kept.get("adapter_sha256")


def before_key(cfg, policy_digest: str) -> str:
    """What a scene's figures before TTT depend on (``DEPENDS_ON["before"]``) and the policy's weights digest,
    hashed: runs of the same policy, wherever its folder, share them; a policy retrained in place does not.

    Examples:
        >>> a, b = load_recipe(None), load_recipe(None, ["ttt.lr=0.1", "ttt.trigger=never", "eval.workers=4"])
        >>> before_key(a, "p") == before_key(b, "p"), before_key(a, "p") == before_key(load_recipe(None, ["eval.episodes=3"]), "p")
        (True, False)
        >>> before_key(a, "p") == before_key(a, "q")
        False
    """
    values = depends(["before"], TTTSettings.from_recipe(cfg), recipe_values(cfg))
    return json_digest({"policy": policy_digest, **values})[:12]


def log_scene(logger, result: dict) -> None:
    """A finished scene's figures to a TorchRL logger: ``<scene>/<before|after>/<figure>`` at step 0,
    ``<scene>/adapt/loss_obs`` at each optimiser step and ``<scene>/adapt/loss_obs_after`` after the last.

    Examples:
        >>> class Printer:
        ...     def log_scalar(self, name, value, step=None): print(name, value, step)
        >>> side = {"success": 0.5, "world_model_loss": 0.02, "episodes": 2}
        >>> log_scene(Printer(), {"scene": "s", "before": side, "after": side,
        ...                       "adaptation": {"loss_obs": [0.03], "loss_obs_after": 0.01}})
        s/before/success 0.5 0
        s/before/world_model_loss 0.02 0
        s/after/success 0.5 0
        s/after/world_model_loss 0.02 0
        s/adapt/loss_obs 0.03 0
        s/adapt/loss_obs_after 0.01 0
    """
    if logger is None:
        return
    name = result["scene"]
    for when in ("before", "after"):
        for key in ("success", "success_low", "success_high", "chain_length", "world_model_loss"):
            value = result[when].get(key)
            if value is not None and (key == "world_model_loss" or result[when].get("episodes")):
                logger.log_scalar(f"{name}/{when}/{key}", value, step=0)
    adaptation = result["adaptation"]
    for i, value in enumerate(adaptation.get("loss_obs") or []):
        logger.log_scalar(f"{name}/adapt/loss_obs", value, step=i)
    if adaptation.get("loss_obs_after") is not None:
        logger.log_scalar(f"{name}/adapt/loss_obs_after", adaptation["loss_obs_after"], step=0)


def run_scenes(parts: TTTParts, settings: TTTSettings, out: Path, *, progress: bool = True,
               logger=None) -> list[dict]:
    """Measure, explore, adapt and measure again for every task x scene x seed.

    A scene whose result file ``out/scenes/<scene>.json`` exists (a run that
    was stopped and started again) is kept as it is, not run again.

    Args:
        parts: the model and factories (:class:`TTTParts`).
        settings: the ``ttt`` group (:class:`TTTSettings`).
        out: the folder for adapters, frame grids and scene results.
        progress: a tqdm bar over the scenes and a line per scene. Defaults to ``True``.
        logger: a TorchRL logger for each finished scene's figures (:func:`log_scene`).
            Defaults to ``None``.

    Returns:
        one :meth:`SceneResult.to_dict` per scene.
    """
    from worldagen_rl.envs.shifts import make_shift

    if not settings.scenes:
        raise ValueError("ttt.scenes: expected at least one shift (e.g. [{mass: 2.0}]), got none")
    for index, spec in enumerate(settings.scenes):  # every scene is checked before any work
        try:
            make_shift(dict(spec), seed=0)
        except (ValueError, TypeError) as err:
            raise ValueError(f"ttt.scenes[{index}]: {err}") from None
    out.mkdir(parents=True, exist_ok=True)
    model = parts.model
    digest = parts.policy_digest or tensor_digest(model.state_dict())  # before any adapter is added
    manager = None
    if settings.mode == "lora":
        manager = AdapterManager(model, rank=settings.rank, alpha=settings.alpha, dropout=settings.dropout)
    results = []
    detectors: dict = {}  # per task, calibrated once (ttt.trigger=auto)
    total = len(parts.tasks) * len(settings.scenes) * len(settings.seeds)
    bar = tqdm(total=total, desc="ttt", unit="scene", disable=not progress, dynamic_ncols=True)
    for task in parts.tasks:
        for index, spec in enumerate(settings.scenes):
            for seed in settings.seeds:
                scene = make_shift(dict(spec), seed=seed)
                shift = scene.values if scene is not None else {}
                name = scene_name(task, index, shift, seed)
                scene_file = out / "scenes" / f"{name}.json"
                kept = read_scene(scene_file, settings, policy=digest, recipe=parts.recipe)
                if kept is not None:
                    results.append(kept)
                    bar.update(1)
                    if progress:
                        tqdm.write(f"[ttt] {name}: finished by an earlier run, kept ({scene_file})")
                    continue
                bar.set_postfix_str(name)
                t_scene = time.perf_counter()
                heldout = parts.heldout(task, scene, seed)
                # the policy's own frames, collected once and while the model is still as pretrained
                collect_rollouts = functools.cache(
                    lambda: parts.rollouts(task, scene, seed) if parts.rollouts is not None else None)
                base_loss = parts.make_loss(model)
                before = _shared_before(parts, scene_name(task, 0, shift, seed), lambda: _measure(
                    parts, base_loss, heldout, task, scene, seed, settings.evaluate, rollouts=collect_rollouts()))
                # what made the scene's adaptation: the policy, the figures' settings and the adaptation's
                base = json_digest({"policy": digest, "before": parts.before_key,
                                    **depends(["before"], settings, parts.recipe)})[:12]
                key = adaptation_key(settings, base, "online" if settings.online else "adaptation")
                adapter = adapter_name(name, key)
                triggered, detection, online = settings.trigger != "never", None, None
                adapter_sha256 = None
                if settings.trigger == "auto":
                    detection = _detect(parts, settings, out, task, scene, seed, detectors, digest)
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
                                                  seed, heldout, len(results), grid, progress, rollouts)

                    after, report, adapter_file, adapter_sha256 = _shared_adaptation(
                        parts, settings, scene_name(task, 0, shift, seed), key, explore_and_adapt, progress)
                result = SceneResult(name, task, shift, seed, settings.mode, before, after, report, adapter_file,
                                     triggered=triggered, detection=detection, online=online,
                                     adapter_sha256=adapter_sha256)
                results.append(result.to_dict())
                # the scene's commit point: from here on a stopped run keeps it (written last, atomically)
                scene_file.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(scene_file, json.dumps({**_record(settings, digest, parts.recipe),
                                                      "result": results[-1]}, indent=2))
                write_atomic(out / "ttt_partial.json", json.dumps({"scenes": results}, indent=2))
                log_scene(logger, results[-1])
                bar.update(1)
                if progress:
                    said = "" if triggered else "not triggered: "
                    tqdm.write(
                        f"[ttt] {name}: {said}loss_obs {before['world_model_loss']} -> {after['world_model_loss']}, "
                        f"success {before['success']} -> {after['success']}, explore {report.explore_s:.1f}s, "
                        f"adapt {report.adapt_s:.2f}s, scene {time.perf_counter() - t_scene:.1f}s"
                    )
    bar.close()
    return results


def _explore_and_adapt(parts: TTTParts, settings: TTTSettings, out: Path, manager, name, adapter, digest, task, scene,
                       seed, heldout, finished: int, grid, progress: bool, rollouts=None):
    """Explore the scene, adapt (a fresh adapter named ``adapter``, or the backbone), measure again; the model back
    as it was.

    Returns:
        ``(after, report, adapter_file, adapter_sha256)`` (``None`` for the two last with full fine-tuning).
    """
    model = parts.model
    snapshot = None
    adapter_sha256 = None
    if manager is not None:
        manager.add(adapter, seed=seed)
    else:
        snapshot = WeightSnapshot(_backbone(model))
    adapter_file = None
    collector = None
    try:
        loss_module = parts.make_loss(model)
        lock = _exploration_lock(settings.heldout_dir)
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
                adapters=manager, steps=settings.steps, lr=settings.lr,
                weight_decay=settings.weight_decay, clip_grad=settings.clip_grad,
                optimizer=settings.optimizer, momentum=settings.momentum,
                val_fraction=settings.val_fraction, patience=settings.patience,
            )
        except NonFiniteLossError as err:
            raise NonFiniteLossError(
                f"ttt {name}: {err}; the model is left as pretrained and the {finished} finished "
                f"scenes are kept in {out / 'scenes'}"
            ) from None
        except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError) as err:
            if not worker_died(err):
                raise
            raise RuntimeError(
                f"ttt {name}: an exploration env worker process died ({type(err).__name__}: {err}); "
                f"the {finished} finished scenes are kept in {out / 'scenes'}, run the same "
                "command again to resume"
            ) from err
        finally:
            # the exploration's worker processes (about 1.5 GB each) end before the evaluation after
            if collector is not None:
                shutdown, collector = collector, None
                _shutdown(shutdown, env)
            if lock is not None:
                os.close(lock)
        if report.unstable and progress:
            tqdm.write(f"[ttt] {name}: {report.unstable} exploration episode(s) ended by unstable "
                       "physics, left out of the adaptation")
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
            _shutdown(collector, env)
        if manager is not None and adapter in manager.names:
            manager.remove(adapter)
        if snapshot is not None:
            snapshot.restore()
    return after, report, adapter_file, adapter_sha256


def _shutdown(collector, env) -> None:
    try:
        collector.shutdown()
    except (RuntimeError, EOFError, BrokenPipeError, ConnectionResetError, ValueError, OSError):
        close_env(env)  # a dead worker: stop the live ones, keep the error that matters


def _exploration_lock(heldout_dir: str) -> int | None:
    """Runs sharing ``ttt.heldout_dir`` (the ablations' variants, run side by side) explore one at a time:
    an exploration's worker processes take about 1.5 GB each. Blocks until the lock is free; ``None``: no
    shared folder."""
    import fcntl

    if not heldout_dir:
        return None
    Path(heldout_dir).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(heldout_dir) / ".explore.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def _adapt_online(parts: TTTParts, settings: TTTSettings, out: Path, manager, name, digest, task, scene, seed,
                  heldout, rollouts=None):
    """``ttt.online``: the evaluation episodes with one step per executed unit into a fresh adapter (``name``),
    removed after.

    Returns:
        ``(after, report, (adapter_file, adapter_sha256), online)``: the figures of those episodes and the
        held-out loss with the adapter as they left it, an :class:`AdaptationReport` of the steps, the saved
        adapter and its digest, and the :class:`~worldagen_rl.ttt.online.OnlineReport` as a dict.
    """
    from worldagen_rl.ttt.online import OnlineAdaptation

    if parts.evaluate_online is None:
        raise ValueError("ttt.online: these TTT parts cannot act with a wrapped policy (TTTParts.evaluate_online)")
    model = parts.model
    manager.add(name, seed=seed)
    made: list[OnlineAdaptation] = []
    try:
        loss_module = parts.make_loss(model)

        def wrap(policy):
            made.append(OnlineAdaptation(
                policy, loss_module, manager.parameters(name), parts.windows(1), lr=settings.lr,
                weight_decay=settings.weight_decay, optimizer=settings.optimizer, momentum=settings.momentum,
                clip_grad=settings.clip_grad,
            ))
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


def _detect(parts: TTTParts, settings: TTTSettings, out: Path, task, scene, seed, detectors: dict,
            digest: str = "") -> dict:
    """``ttt.trigger=auto``: the scene's score after ``ttt.detect_units`` units of acting, against the threshold."""
    from worldagen_rl.ttt.detect import scene_score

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
    (the policy ``digest``, else :attr:`TTTParts.policy_digest`, and ``DEPENDS_ON["calibration"]``),
    the errors per episode and the threshold), so a resumed run judges its scenes on the same
    threshold; an entry of another key is computed again, one written before entries had a key
    is read with a one-line warning where its units are this run's.
    """
    from worldagen_rl.ttt.detect import calibrate

    path = out / "calibration.json"
    key = json_digest({"policy": digest or parts.policy_digest,
                       **depends(["calibration"], settings, parts.recipe)})[:12]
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


def _backbone(model: nn.Module) -> nn.Module:
    from worldagen_rl.models.adapters import find_backbone

    return find_backbone(model)


# ---------------------------------------------------------------- recipe glue
#: seed offsets of a scene's data, so that exploration, held-out demonstrations,
#: evaluation and the pretraining demonstrations (``data.seed + k``) never share an episode
EXPLORE_SEED = 50_000
DETECT_SEED = 60_000
HELDOUT_SEED = 70_000
ROLLOUT_SEED = 80_000


def _episodes_in(folder: Path) -> int:
    """Episodes of the store in ``folder`` (0 where there is none yet, or it cannot be read now)."""
    from worldagen_rl.data.store import StoreError, TrajectoryStore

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
    from worldagen_rl.transforms import TrajectoryUnits

    fixed = TrajectoryUnits(units.n, units.m, units.num_units, causal=units.causal)
    return ExplorationWindows(fixed, count, step_transforms=step_transforms)


def ttt_parts(cfg, checkpoint: str | None = None) -> TTTParts:
    """The :class:`TTTParts` of a recipe, through the training factory and evaluation.

    * model: the policy's (``load_policy``: ``eval.policy``, a policy or run folder, else the run's last
      checkpoint), whose unit layout, scaling and instruction encoding every stack below uses;
    * exploration env: the acting env of evaluation (``make_policy_env``:
      state and action scaling, instruction encoding, unit history, the chunk
      executor as actor), in the scene, batched over ``ttt.explorations``
      workers seeded from ``50000 + 1000 * seed``; its steps are already
      scaled, so exploration windows only re-encode the relabelled
      instruction before ``TrajectoryUnits``;
    * held-out data: ``ttt.heldout_episodes`` scripted-expert episodes in the
      scene (``collect_demos``, seeds from ``70000 + 1000 * seed``, stored under
      ``ttt.heldout_dir``, by default ``<out_dir>/ttt/heldout/``), cut with
      pretraining's full window transforms;
    * held-out rollouts: ``ttt.rollout_episodes`` episodes of ``ttt.frames`` steps of the pretrained
      policy acting in the scene (the exploration env with the actor alone, seeds from
      ``80000 + 1000 * seed``), collected before any adaptation and cut on a fixed unit grid as the
      held-out expert episodes are;
    * evaluation: ``eval.episodes`` episodes in the scene, seeds
      ``first + 1000 * seed + k`` for ``k < eval.episodes`` (``first`` the split's seed,
      :func:`~worldagen_rl.recipe.eval_seed`; :func:`~worldagen_rl.acting.rollout.play_episodes`),
      the same episodes whatever ``eval.workers``.
    """
    if cfg.eval.adapter:
        raise RecipeError(f"recipe: eval.adapter: {cfg.eval.adapter!r}; TTT adapts the pretrained policy itself "
                          "(evaluate a saved adapter with `worldagen eval eval.adapter=...`)")
    policy = load_policy(cfg, checkpoint)
    pipeline = policy.window_transforms(context_actions=cfg.data.context_actions, random_start=cfg.data.random_start)
    units, step_transforms = pipeline.units, pipeline.step_transforms
    out = Path(cfg.out_dir) / "ttt"

    def windows(count: int) -> ExplorationWindows:
        # the exploration env's steps are scaled already: only the relabelled instruction is encoded again
        return ExplorationWindows(units, count, step_transforms=[pipeline.encode])

    def explore_env(task, scene, seed, count):
        return make_policy_env(cfg, policy, task, seed=EXPLORE_SEED + 1000 * seed, shift=scene, workers=count)

    def heldout(task, scene, seed):
        if cfg.ttt.heldout_episodes < 1:
            return None
        shift = scene.values if scene is not None else {}
        folder = Path(cfg.ttt.heldout_dir or out / "heldout") / scene_name(task, 0, shift, seed)
        # runs sharing ttt.heldout_dir (the ablations' variants) read a finished store without the writer's
        # lock, and wait while another run writes it
        while _episodes_in(folder) < cfg.ttt.heldout_episodes:
            try:
                collect_demos(
                    task, folder, cfg.ttt.heldout_episodes, seed=HELDOUT_SEED + 1000 * seed,
                    action_noise=cfg.data.action_noise, stop_after_success=cfg.data.stop_after_success,
                    keep_failed=True,  # the world model's data: an unsolved episode is as good as a solved one
                    cameras=list(cfg.env.cameras) or None, size=cfg.env.size, max_steps=cfg.env.horizon,
                    env_kwargs={"shift": scene} if scene is not None else None, progress=False,
                )
                break
            except StoreError as err:
                if "being written by another process" not in str(err):
                    raise
                time.sleep(5.0)
        store = TrajectoryStore.open(folder)
        try:
            cutter = heldout_windows(units, step_transforms)
            # the first ttt.heldout_episodes: a store shared with a run that asked for more holds more
            episodes = (ep for _, ep in zip(range(cfg.ttt.heldout_episodes), store.episodes()))
            pieces = [cutter(ep.unsqueeze(0)) for ep in episodes if ep.shape[0] >= cutter.window_length]
        finally:
            store.close()
        return torch.cat(pieces, 0) if pieces else None

    def rollouts(task, scene, seed):
        count = cfg.ttt.rollout_episodes
        if count < 1:
            return None
        lock = _exploration_lock(cfg.ttt.heldout_dir)  # its workers, as an exploration's, one run at a time
        try:
            env, actor = make_policy_env(cfg, policy, task, seed=ROLLOUT_SEED + 1000 * seed, shift=scene,
                                                 workers=count)
            env = guard_physics(env)
            acting = exploration_policy("policy", env.full_action_spec["action"], actor)
            collector = exploration_collector(env, acting, cfg.ttt.frames)
            try:
                batch = next(iter(collector))
            finally:
                _shutdown(collector, env)
        finally:
            if lock is not None:
                os.close(lock)
        # the steps are scaled already (the acting env's): only the relabelled instruction is encoded again
        return heldout_windows(units, [pipeline.encode])(batch)

    def evaluate(task, scene, seed, wrap=None):
        first = eval_seed(cfg) + 1000 * seed
        episodes, _, _ = play_episodes(cfg, policy, task, range(first, first + cfg.eval.episodes), shift=scene,
                                       wrap=wrap, progress=False, desc=f"ttt {'online' if wrap else 'eval'} {task}")
        return EvalResult(task, episodes).summary()

    return TTTParts(
        model=policy.model, make_loss=WorldAgenLoss, windows=windows, explore_env=explore_env, heldout=heldout,
        rollouts=rollouts, evaluate=evaluate,
        before_dir=Path(cfg.ttt.heldout_dir or out / "heldout") / "before",
        before_key=before_key(cfg, policy.weights_digest), policy_digest=policy.weights_digest,
        recipe=recipe_values(cfg), evaluate_online=evaluate, tasks=task_names(cfg),
        adapter_dir=policy.folder / "adapters",
        **acting_parts(cfg, policy),
    )


def acting_parts(cfg, policy) -> dict:
    """The :class:`TTTParts` that act with the policy to detect a shift (``ttt.trigger=auto``).

    * calibration: ``eval.episodes`` unshifted episodes of task ``i`` from the validation
      seeds ``eval.validation_seed + 1000 i + k`` (the episodes of ``worldagen eval`` on
      the validation split), each acting ``units`` units;
    * probe: ``ttt.explorations`` episodes in the scene, seeds ``60000 + 1000 * seed + k``.

    (``evaluate_online`` is :func:`ttt_parts`' ``evaluate`` itself, with the acting
    policy wrapped: evaluation's episodes, the same seeds.)
    """
    from worldagen_rl.recipe import task_names
    from worldagen_rl.ttt.detect import live_errors

    def calibration(task, units):
        first = cfg.eval.validation_seed + 1000 * task_names(cfg).index(task)
        return live_errors(cfg, policy, task, range(first, first + cfg.eval.episodes), units=units,
                           desc=f"ttt calibration {task}")

    def probe(task, scene, seed, units):
        first = DETECT_SEED + 1000 * seed
        return live_errors(cfg, policy, task, range(first, first + cfg.ttt.explorations), shift=scene, units=units,
                           desc=f"ttt detect {task}")

    return {"calibration": calibration, "probe": probe}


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
                          "folder somewhere writable, or give ttt.mode=full, which saves no adapter")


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
        try:
            parts = ttt_parts(cfg, checkpoint)  # else the recipe's policy, as `worldagen eval` resolves it
        except WorldAgenError as err:
            if err.exit_code == 2:  # a policy or recipe refused before any work: leave nothing behind
                (out / ".lock").unlink(missing_ok=True)
                for folder in made:
                    if not any(folder.iterdir()):
                        folder.rmdir()
            raise
        logger = make_logger(cfg.logger, Path(cfg.out_dir), "ttt")
        results = run_scenes(parts, settings, out, progress=progress, logger=logger)
        return write_report(results, out, cfg)
    finally:
        os.close(lock)
