"""The quickstart at 600 steps over training seeds 0-2: pooled success, time and memory from the cell files.

    python docs/results/quickstart_steps/summarize.py      # prints the table, writes summary.json

Each ``steps600-s<seed>.json`` holds one training seed's run (``worldagen quickstart ... train.steps=600``),
its validation episodes (the quickstart's own evaluation) and, once measured, its test episodes
(``worldagen eval recipes/lift/quickstart.yaml eval.policy=<run>/checkpoints/step-000600 eval.split=test``).
"""

import json
from pathlib import Path

from worldagen_rl.acting.metrics import wilson_interval

HERE = Path(__file__).resolve().parent


def main() -> dict:
    cells = [json.loads(p.read_text()) for p in sorted(HERE.glob("steps600-s*.json"))]
    summary = {"cells": [c["cell"] for c in cells]}
    rows = []
    for split in ("validation", "test"):
        have = [c for c in cells if split in c]
        won = sum(sum(e["success"] for e in c[split]["per_episode"]) for c in have)
        total = sum(len(c[split]["per_episode"]) for c in have)
        if not total:
            continue
        low, high = wilson_interval(won, total)
        per_seed = [f"{sum(e['success'] for e in c[split]['per_episode'])}/{len(c[split]['per_episode'])}" for c in have]
        summary[split] = {"successes": won, "episodes": total, "success": won / total, "low": low, "high": high,
                          "per_seed": per_seed}
        rows.append(f"| {split} | {', '.join(per_seed)} | {won}/{total} = {won / total:.1%} [{low:.1%}, {high:.1%}] |")
    summary["seconds"] = {c["cell"]: c["quickstart"]["total_s"] for c in cells}
    summary["peak_memory_mb"] = {c["cell"]: c["quickstart"]["peak_memory_mb"] for c in cells}
    (HERE / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print("| split | per training seed | pooled (Wilson 95%) |\n| --- | --- | --- |\n" + "\n".join(rows))
    for c in cells:
        q = c["quickstart"]
        print(f"{c['cell']}: collect {q['collect_s']} s, pretrain {q['pretrain_s']} s, eval {q['eval_s']} s, "
              f"total {q['total_s']} s (wall {c['wall_clock']}), peak {q['peak_memory_mb']} MB"
              + ("" if c.get("idle_machine") else " (shared machine)"))
    return summary


if __name__ == "__main__":
    main()
