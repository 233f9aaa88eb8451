"""The paper's TTT ablations on one shift family: LoRA rank, amount of TTT data, LoRA vs full fine-tuning.

Also the exploration policy (random actions, the actor with Gaussian noise, the actor alone), which the
paper does not ablate; how the adapter is stepped (``adaptation``: the paper's one step against early-stopped
steps, what the default was chosen from: ``recipes/lift/ttt_adaptation.yaml``); and TTT on demand
(``trigger``: never / always / auto) and online adaptation (``online``), the figures of
``recipes/lift/ttt_quickstart.yaml``.

``worldagen ttt-ablations RECIPE.yaml [key=value ...]`` runs ``worldagen ttt``
once per variant of :data:`ABLATIONS` on the recipe's scenes (give it one
shift family, e.g. ``recipes/lift/ttt_ablations.yaml``), each in its own folder
``<out_dir>/ttt_ablations/<variant>/`` so that a stopped run resumes variant by
variant and scene by scene. Every variant adapts the same pretrained checkpoint
(``eval.checkpoint``, else the run's last) and is measured on the same held-out
episodes (``<out_dir>/ttt_ablations/heldout``), so the variants differ only in
what is ablated. ``ablations.json`` and ``ablations.md`` pool each variant over
its scenes and seeds.

The amount of TTT data is, as in the paper's table, windows in all
(explorations x windows per exploration: 6, 90, 204, 340). A 60-frame
exploration holds 41 distinct windows of 20 steps, so 340 takes 5 explorations
of 120 frames (68 windows each): 10 parallel 60-frame explorers, each a worker
process of about 1.5 GB, ran this 24 GB machine out of memory.
"""

from __future__ import annotations

import json
from pathlib import Path

from worldagen_rl.acting.metrics import markdown_table
from worldagen_rl.io import write_atomic
from worldagen_rl.recipe import Recipe, with_values
from worldagen_rl.ttt import loop

#: variant name -> ``ttt`` overrides; the first of each group is shared with the others' defaults
ABLATIONS: dict[str, dict[str, dict]] = {
    "rank": {f"rank{r}": {"rank": r} for r in (16, 64, 128, 256)},
    "samples": {
        f"samples{e * w}": {"explorations": e, "windows": w, "frames": f}
        for e, w, f in ((6, 1, 60), (6, 15, 60), (6, 34, 60), (5, 68, 120))
    },
    "mode": {"lora": {"mode": "lora"}, "full": {"mode": "full"}},
    # not in the paper's tables: what the exploration policy's data does to the adaptation
    "explore": {e: {"explore": e} for e in ("random", "noisy_policy", "policy")},
    # how the adapter is stepped: the paper's one AdamW step against several steps chosen by early stopping
    # on a quarter of the exploration's own windows (the best step's weights kept, none if no step helped)
    "adaptation": {
        "paper": {"preset": "paper"},
        "adamw5e-4_es": {"lr": 5e-4, "steps": 10, "val_fraction": 0.25},
        "adamw1e-4_es": {"lr": 1e-4, "steps": 20, "val_fraction": 0.25},
    },
    # the optimiser at the default's 10 early-stopped steps: AdamW's step is lr x the gradient's sign; SGD's is lr x the
    # (clipped, norm <= ttt.clip_grad) gradient, so its rates are far larger (the first AdamW step moves LoRA r64's
    # 245,760 B weights by 5e-4 x sqrt(245,760) = 0.25 in norm, SGD at lr 1 by at most 0.1)
    "optimizer": {
        "adamw": {"optimizer": "adamw"},
        "sgd_lr1": {"optimizer": "sgd", "lr": 1.0, "momentum": 0.9},
        "sgd_lr10": {"optimizer": "sgd", "lr": 10.0, "momentum": 0.9},
    },
    # TTT on demand: never (the figures before), always, or where the shift detector fires
    "trigger": {t: {"trigger": t} for t in ("always", "never", "auto")},
    # explore then adapt (the paper) against adapting while acting, on the episodes themselves
    "online": {"explore_then_adapt": {"online": False}, "online": {"online": True}},
}


def variant_overrides(cfg, group: str, name: str) -> list[str]:
    """The recipe overrides of one variant: its ``ttt`` values, its folder, the shared checkpoint and held-out data.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> cfg = load_recipe(None, ["out_dir=runs/x", "eval.checkpoint=runs/x/checkpoints/step-000010"])
        >>> variant_overrides(cfg, "rank", "rank16")[:2]
        ['ttt.rank=16', 'out_dir=runs/x/ttt_ablations/rank/rank16']
        >>> variant_overrides(cfg, "rank", "rank64")[:2]  # the recipe's own rank: the shared baseline run
        ['ttt.rank=64', 'out_dir=runs/x/ttt_ablations/baseline']
    """
    values = ABLATIONS[group][name]
    root = Path(cfg.out_dir) / "ttt_ablations"
    # the recipe's policy (a run folder resolves to its last checkpoint), under the key that named it
    key, checkpoint = ("eval.policy", cfg.eval.policy) if cfg.eval.policy else (
        "eval.checkpoint", cfg.eval.checkpoint or str(Path(cfg.out_dir)))
    # the recipe's own settings (rank 64, LoRA, the exploration policy...) are one run, shared by every group
    folder = root / "baseline" if all(getattr(cfg.ttt, k) == v for k, v in values.items()) else root / group / name
    return [f"ttt.{k}={v}" for k, v in values.items()] + [
        f"out_dir={folder}",
        f"{key}={checkpoint}",
        f"ttt.heldout_dir={cfg.ttt.heldout_dir or root / 'heldout'}",
    ]


def family_rows(results: dict[str, dict[str, dict]]) -> list[dict]:
    """One table row per variant and shift family (each variant's ``families``), as :func:`ablation_rows` pools them.

    Examples:
        >>> side = lambda l: {"world_model_loss": l, "success": None, "success_low": None, "episodes": 0}
        >>> o = {"scenes": 3, "before": side(0.2), "after": side(0.1), "loss_obs_change": -0.1,
        ...      "loss_obs_down": 3, "explore_s_median": 14.0, "adapt_s_median": 1.2}
        >>> [r["family"] for r in family_rows({"rank": {"rank16": {"families": {"mass": o, "light": o}}}})]
        ['mass', 'light']
    """
    rows = []
    for group, variants in results.items():
        for name, payload in variants.items():
            for family, summary in payload.get("families", {}).items():
                (row,) = ablation_rows({group: {name: {"overall": summary}}})
                rows.append({"ablation": group, "variant": name, "family": family,
                             **{k: v for k, v in row.items() if k not in ("ablation", "variant")}})
    return rows


def ablation_rows(results: dict[str, dict[str, dict]]) -> list[dict]:
    """One table row per variant from each variant's ``ttt.json`` payload.

    Examples:
        >>> side = lambda l: {"world_model_loss": l, "success": None, "success_low": None, "episodes": 0}
        >>> o = {"scenes": 3, "before": side(0.2), "after": side(0.1), "loss_obs_change": -0.1,
        ...      "loss_obs_down": 3, "explore_s_median": 14.0, "adapt_s_median": 1.2}
        >>> ablation_rows({"rank": {"rank16": {"overall": o}}})[0]["loss_obs after"]
        '0.100000'
    """

    def rate(d):
        return "-" if d.get("success") is None else f"{100 * d['success']:.1f}% ({d['episodes']} ep)"

    rows = []
    for group, variants in results.items():
        for name, payload in variants.items():
            o = payload["overall"]
            rel = (o["loss_obs_change"] / o["before"]["world_model_loss"]
                   if o["loss_obs_change"] is not None and o["before"]["world_model_loss"] else None)
            roll = (o["rollouts_change"] / o["before"]["world_model_loss_rollouts"]
                    if o.get("rollouts_change") is not None and o["before"].get("world_model_loss_rollouts") else None)
            paired = o.get("paired")
            rows.append({
                "ablation": group,
                "variant": name,
                "scenes": str(o["scenes"]),
                "loss_obs before": f"{o['before']['world_model_loss']:.6f}",
                "loss_obs after": f"{o['after']['world_model_loss']:.6f}",
                "change": "-" if rel is None else f"{100 * rel:+.2f}%",
                "down in": f"{o['loss_obs_down']}/{o['scenes']}",
                "rollouts change": "-" if roll is None else f"{100 * roll:+.2f}%",
                "rollouts down in": "-" if roll is None else f"{o['rollouts_down']}/{o['scenes']}",
                "success before": rate(o["before"]),
                "success after": rate(o["after"]),
                "paired": "-" if paired is None else f"+{paired['won']}/-{paired['lost']} (p={paired['p']:.3g})",
                "explore s": f"{o['explore_s_median']:.1f}",
                "adapt s": f"{o['adapt_s_median']:.2f}",
            })
    return rows


def run_ablations(cfg: Recipe, groups: list[str] | None = None) -> dict:
    """Run every variant of ``groups`` (default: all of :data:`ABLATIONS`) and write the tables.

    Args:
        cfg: the resolved recipe (its ``ttt.scenes`` are the shift family ablated); each variant is it with the
            variant's values (:func:`variant_overrides`).
        groups: which ablations to run (default: the recipe's ``ttt.ablations``, else all).

    Returns:
        ``{group: {variant: ttt.json payload}}``, also written to
        ``<out_dir>/ttt_ablations/ablations.json`` beside ``ablations.md``.
    """
    groups = list(groups or cfg.ttt.ablations or ABLATIONS)
    unknown = [g for g in groups if g not in ABLATIONS]
    if unknown:
        raise ValueError(f"ttt ablations: unknown {unknown[0]!r}; expected some of {', '.join(ABLATIONS)}")
    root = Path(cfg.out_dir) / "ttt_ablations"
    results: dict[str, dict[str, dict]] = {}
    done: dict[str, dict] = {}
    for group in groups:
        for name in ABLATIONS[group]:
            print(f"[ttt-ablations] {group}: {name}", flush=True)
            variant = with_values(cfg, variant_overrides(cfg, group, name))
            if variant.out_dir not in done:  # the baseline, once run for one group, serves the others
                done[variant.out_dir] = loop.run_ttt(variant)
            results.setdefault(group, {})[name] = done[variant.out_dir]
            root.mkdir(parents=True, exist_ok=True)
            write_atomic(root / "ablations.json", json.dumps(results, indent=2))
    table = markdown_table(ablation_rows(results))
    write_atomic(root / "ablations.md", table + "\n")
    write_atomic(root / "ablations_families.md", markdown_table(family_rows(results)) + "\n")
    print(table)
    return results
