"""What a TTT run reports: ``<out_dir>/ttt/`` and the logger.

Written to ``<out_dir>/ttt/`` by :func:`write_report`: ``ttt.json`` (per scene and overall, pooled per
shift family: :func:`summarize`; ``ttt_partial.json`` holds the finished scenes while the run goes on),
``ttt.md`` (the table), ``ttt_before_after.png`` (a chart per shift family: :func:`plot_before_after`) and
the resolved recipe; the loop writes ``frames_<scene>.png`` (real next frames beside the predictions before
and after adaptation: :func:`predict_frames`, :func:`plot_frame_grid`) and ``scenes/<scene>.json`` (one
finished scene each). Each finished scene's before/after figures (``<scene>/before/success``,
``<scene>/after/world_model_loss``, ...) and its adaptation loss (``<scene>/adapt/loss_obs`` per optimiser
step, ``<scene>/adapt/loss_obs_after``) go to the recipe's TorchRL logger (``logger.backend``, experiment
``ttt``: :func:`log_scene`).

The world-model figures (``world_model_loss``, ``world_model_loss_rollouts``) are
:func:`~worldagen_rl.objectives.world_error.world_model_error` with ``weighted=True``:
``loss_obs`` as the loss module returns it, weighted by ``obs_weight`` (0.1 by
default: divide by it for the pixel MSE that evaluation's ``world_model_error``
reports). ``ttt.md`` names that unit in its loss columns' headers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from worldagen_rl.acting.metrics import markdown_table, paired_comparison, wilson_interval
from worldagen_rl.io import write_atomic
from worldagen_rl.keys import UNIT
from worldagen_rl.objectives.world_error import LOSS_OBS
from worldagen_rl.models.heads import unpatchify
from worldagen_rl.recipe import save_recipe

__all__ = ["by_family", "log_scene", "paired_success", "plot_before_after", "plot_frame_grid", "predict_frames",
           "summarize", "write_report"]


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
    episodes before and after (:func:`paired_success`). With the guard on
    (``ttt.guard_fraction``), ``guard_refused`` counts the scenes whose adaptation it undid.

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
    guarded = [r for r in results if r.get("adaptation", {}).get("guard_kept") is not None]
    if guarded:  # ttt.guard_fraction: how often the guard undid a scene's adaptation
        out["guard_refused"] = sum(r["adaptation"]["guard_kept"] is False for r in guarded)
    out["explore_s_median"] = float(np.median([r["explore_s"] for r in results])) if results else 0.0
    out["adapt_s_median"] = float(np.median([r["adapt_s"] for r in results])) if results else 0.0
    return out


def write_report(results: list[dict], folder: Path, cfg=None, *, error_unit: str = LOSS_OBS) -> dict:
    """``ttt.json``, ``ttt.md`` and ``ttt_before_after.png`` in ``folder``; returns the JSON payload.

    ``error_unit`` is the unit of the scenes' world-model figures
    (:func:`~worldagen_rl.objectives.world_error.world_model_error`'s, ``weighted``), named in the
    headers of ``ttt.md``'s loss columns; by default ``loss_obs`` of an unstated ``obs_weight``.
    """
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
        return {"scene": label, "mode": mode, "adapted": adapted, f"loss_obs before ({error_unit})": loss(before),
                f"loss_obs after ({error_unit})": loss(after),
                f"rollouts before ({error_unit})": loss(before, "world_model_loss_rollouts"),
                f"rollouts after ({error_unit})": loss(after, "world_model_loss_rollouts"),
                "success before": rate(before), "success after": rate(after), "paired": paired(pairs),
                "chain before": chain(before), "chain after": chain(after), "explore s": explore, "adapt s": adapt}

    def adapted(r):
        if not r.get("triggered", True):
            return "no (not triggered)" if r.get("detection") else "no"
        if r.get("adaptation", {}).get("guard_kept") is False:
            return "no (refused by the guard)"
        return "online" if r.get("online") else "yes"

    def adapted_count(summary):
        said = f"{summary['triggered']} of {summary['scenes']}"
        return f"{said}, {summary['guard_refused']} refused by the guard" if "guard_refused" in summary else said

    rows = [row(r["scene"], r["mode"], r["before"], r["after"], f"{r['explore_s']:.1f}", f"{r['adapt_s']:.2f}",
                adapted(r), paired_success([r])) for r in results]
    pooled = [(f"{f} ({len(families[f])} scenes)", s) for f, s in payload["families"].items()] if len(families) > 1 else []
    for label, summary in pooled + [(f"overall ({payload['overall']['scenes']})", payload["overall"])]:
        rows.append(row(label, results[0]["mode"] if results else "-", summary["before"], summary["after"],
                        f"{summary['explore_s_median']:.1f} (median)", f"{summary['adapt_s_median']:.2f} (median)",
                        adapted_count(summary), summary["paired"]))
    table = markdown_table(rows)
    write_atomic(folder / "ttt.md", table + "\n")
    if results:
        plot_before_after(results, folder / "ttt_before_after.png")
    if cfg is not None:
        save_recipe(cfg, folder / "recipe.json")
    print(table)
    return payload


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

