"""The tables of docs/results/ttt_guard/README.md from the scene files, and the verdict of plan.md's rule.

    python docs/results/ttt_guard/make_table.py [FOLDER]   (FOLDER: guarded/ and unguarded/ beside it; default here)

Guarded TTT is not worse than no TTT on a family where, over its paired episodes, lost - won <= 5% of them and the
exact two-sided McNemar p > 0.05; the same on all of them pooled (plan.md, committed before the runs).
Writes tables.json beside the scene folders and prints the markdown tables.
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
from worldagen_rl.acting.metrics import markdown_table, wilson_interval  # noqa: E402
from worldagen_rl.ttt.report import by_family, paired_success, summarize  # noqa: E402

FAMILIES = ("object_color", "light_dir")  # named in plan.md before the runs
MARGIN = 0.05  # lost - won at most this share of the paired episodes


def scenes(folder: Path) -> list[dict]:
    return [json.loads(p.read_text())["result"] for p in sorted((folder / "ttt" / "scenes").glob("*.json"))]


def rate(results: list[dict], side: str) -> tuple[int, int]:
    episodes = [e["success"] for r in results for e in r[side]["per_episode"]]
    return sum(episodes), len(episodes)


def shown(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {100 * k / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def verdict(pair: dict) -> dict:
    allowed = int(MARGIN * pair["pairs"])
    holds = pair["lost"] - pair["won"] <= allowed and pair["p"] > 0.05
    return {"allowed_net_losses": allowed, "not_worse": holds}


def figures(results: list[dict]) -> dict:
    summary = summarize(results)
    (kb, n), (ka, _) = rate(results, "before"), rate(results, "after")
    pair = paired_success(results)
    return {"scenes": len(results), "episodes": n, "success_before": kb, "success_after": ka, "paired": pair,
            **verdict(pair),
            "refused": sum(not r["adaptation"].get("guard_kept", True) for r in results),
            "expert_loss": [summary["before"]["world_model_loss"], summary["after"]["world_model_loss"]],
            "rollouts_loss": [summary["before"]["world_model_loss_rollouts"],
                              summary["after"]["world_model_loss_rollouts"]]}


def main(root: Path) -> dict:
    runs = {name: scenes(root / name) for name in ("guarded", "unguarded") if (root / name).is_dir()}
    out = {}
    for name, results in runs.items():
        fam = by_family(results)
        out[name] = {f: figures(fam[f]) for f in FAMILIES if f in fam}
        if all(f in fam for f in FAMILIES):
            out[name]["pooled"] = figures(results)
        out[name]["per_scene"] = [{
            "scene": r["scene"], "kept": r["adaptation"].get("guard_kept"),
            "guard_loss": r["adaptation"].get("guard_loss"), "best_step": r["adaptation"].get("best_step"),
            "expert_loss": [r["before"]["world_model_loss"], r["after"]["world_model_loss"]],
            "success": [rate([r], "before")[0], rate([r], "after")[0], rate([r], "before")[1]]} for r in results]
    rows = []
    for name, groups in out.items():
        for f, g in groups.items():
            if f == "per_scene":
                continue
            p = g["paired"]
            rows.append({"run": name, "family": f, "scenes": g["scenes"],
                         "refused": g["refused"] if name == "guarded" else "-",
                         "success before (no TTT)": shown(g["success_before"], g["episodes"]),
                         "success after": shown(g["success_after"], g["episodes"]),
                         "won/lost": f"{p['won']}/{p['lost']}", "McNemar p": f"{p['p']:.3g}",
                         "lost - won (at most)": f"{p['lost'] - p['won']} ({g['allowed_net_losses']})",
                         "not worse than no TTT": "yes" if g["not_worse"] else "no",
                         "expert loss before -> after": "{:.5f} -> {:.5f}".format(*g["expert_loss"]),
                         "rollouts loss before -> after": "{:.5f} -> {:.5f}".format(*g["rollouts_loss"])})
    print(markdown_table(rows))
    print()
    scene_rows = [{"scene": s["scene"], "kept": {True: "yes", False: "no (refused)", None: "-"}[s["kept"]],
                   "guard loss before -> after": "{:.6f} -> {:.6f}".format(*s["guard_loss"]) if s["guard_loss"] else "-",
                   "best step": s["best_step"], "success before -> after": f"{s['success'][0]} -> {s['success'][1]} of {s['success'][2]}"}
                  for s in out.get("guarded", {}).get("per_scene", [])]
    if scene_rows:
        print(markdown_table(scene_rows))
    (root / "tables.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
