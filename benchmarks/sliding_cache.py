"""What the key/value cache costs once the context slides, and what an approximate slide saves and changes.

Run as ``python benchmarks/sliding_cache.py [--quick] [--policy DIR ...]``. Prints tables and writes
``benchmarks/results/sliding_cache.json``.

While an episode's context grows, the cached agent step computes one unit
(``benchmarks/cache_bound.py``). Once it holds k + 1 units it slides: every
position moves and every layer's keys above the first depend on the unit
that left, so an exact step is the full forward over the context.
``eval.approximate_slide`` keeps the cache instead (the oldest unit's keys
dropped, the rest rotated one unit back; :class:`~worldagen_rl.models.actor.WorldAgenActor`).

* ``timing``: at the quickstart's model (its recipe's settings, random
  weights), one thread, batch 1, on a slid context: the exact step, the
  approximate one, and the current unit alone (the least any cached step
  costs). Medians of interleaved calls.
* ``policies`` (``--policy DIR``, a trained policy folder, as many as given):
  the policy plays Lift from the validation and the test scenes of its
  recipe twice, exact and approximate. On every planning step of the
  approximate arm the exact actor plans from the same history, so the table
  gives how far the actions move (max |delta| of the arm's actions, share of
  gripper commands that differ); the two arms' successes are paired by scene
  (exact McNemar).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):  # run as a script: the repo root holds the benchmarks package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402
from benchmarks.model import current_unit_alone, quickstart_settings  # noqa: E402
from worldagen_rl.models import WorldAgen, preset  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "sliding_cache.json"


def _slid_context(model, batch: int = 1):
    """``(previous, now)``: two full UnitHistory-like views, ``now`` the next unit's (the context slid by one)."""
    units = model.config.units
    td = model.dummy_input(batch=batch, units=units + 1, seed=1)
    td["unit", "is_first"][:] = False  # mid-episode: every slot a real unit
    td["unit", "action_is_pad"][:] = False

    def view(start):
        part = td.clone()
        part["unit"] = td["unit"][:, start : start + units].clone()
        part["unit", "action"][:, -1] = 0  # the current unit's A slot, as UnitHistory leaves it
        return part

    return view(0), view(1)


def timing_figures(repeats: int = 100, batch: int = 1, **overrides) -> dict:
    """Exact and approximate steps on a slid context, and the current unit alone, in ms.

    Examples:
        >>> row = timing_figures(repeats=1, depth=1, image_size=32)
        >>> row["approximate_ms"] > 0 and row["served_from_cache"]
        True
    """
    torch.manual_seed(0)
    model = WorldAgen(preset("tiny", **overrides)).eval()
    exact, approximate = model.actor(), model.actor(approximate_slide=True)
    previous, now = _slid_context(model, batch)
    approximate(previous.clone())  # a full context: its entry is kept, slid
    saved = dict(approximate._entries)
    alone = current_unit_alone(now)

    def run_approximate():
        approximate._entries = dict(saved)
        approximate(now.clone())

    fns = {"exact": lambda: exact(now.clone()), "approximate": run_approximate,
           "one_unit": lambda: exact(alone.clone())}
    for fn in fns.values():
        fn()
    samples = {label: [] for label in fns}
    for _ in range(repeats):  # interleaved: a change of load hits all alike
        for label, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[label].append(time.perf_counter() - t0)
    ms = {label: statistics.median(v) * 1e3 for label, v in samples.items()}
    approximate._entries = dict(saved)
    before = approximate.stats["cached"]
    a = approximate(now.clone())["vla_action", "chunk"]
    b = exact(now.clone())["vla_action", "chunk"]
    return {
        "units": model.config.units, "batch": batch, "exact_ms": ms["exact"], "approximate_ms": ms["approximate"],
        "one_unit_ms": ms["one_unit"], "saving": ms["exact"] / ms["approximate"],
        "approximate_over_one_unit": ms["approximate"] / ms["one_unit"],
        "served_from_cache": approximate.stats["cached"] == before + batch,
        "max_action_diff_random_weights": float((a - b)[..., :-1].abs().max()),
    }


def policy_figures(folder: str | Path, episodes: dict[str, int] | None = None, progress: bool = True) -> dict:
    """The trained policy ``folder`` in Lift, exact and approximate, on its recipe's validation and test scenes."""
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.recipe import eval_seed, load_recipe, task_names
    from worldagen_rl.acting.rollout import play_episodes
    from worldagen_rl.acting.metrics import paired_comparison, wilson_interval

    episodes = episodes or {"validation": 30, "test": 50}
    folder = Path(folder)
    policy = WorldAgenPolicy.from_pretrained(folder)
    out = {"policy": str(folder), "splits": {}}
    for split, count in episodes.items():
        arms, rows, diffs = {}, {}, []
        for arm in ("exact", "approximate"):
            # the recipe the policy was trained and evaluated with (its env, its eval settings), one worker
            cfg = load_recipe(folder / "recipe.yaml", [f"eval.split={split}", "eval.workers=1", "eval.videos=0",
                                                       f"eval.approximate_slide={arm == 'approximate'}"])
            task = task_names(cfg)[0]
            seeds = range(eval_seed(cfg), eval_seed(cfg) + count)
            wrap = _compared(policy, diffs) if arm == "approximate" else None
            played, _, _ = play_episodes(cfg, policy, task, seeds, wrap=wrap, progress=progress,
                                         desc=f"{split} {arm}")
            arms[arm] = [bool(e.success) for e in played]
            rows[arm] = [{"seed": e.seed, "success": e.success} for e in played]
        paired = paired_comparison(rows["approximate"], rows["exact"], key="seed")
        arm_steps = torch.stack([d[0] for d in diffs]) if diffs else torch.zeros(0)
        grip = torch.stack([d[1] for d in diffs]) if diffs else torch.zeros(0)
        out["splits"][split] = {
            "first_seed": int(seeds[0]), "episodes": count,
            **{f"{arm}_success": sum(v) for arm, v in arms.items()},
            **{f"{arm}_interval": list(wilson_interval(sum(v), count)) for arm, v in arms.items()},
            "approximate_won": paired.won, "approximate_lost": paired.lost, "mcnemar_p": paired.p,
            "planning_steps": len(diffs),
            "arm_action_diff_max": float(arm_steps.max()) if len(diffs) else None,
            "arm_action_diff_median": float(arm_steps.median()) if len(diffs) else None,
            "gripper_differs": float(grip.float().mean()) if len(diffs) else None,
            "outcomes": arms,
        }
    return out


def _compared(policy, diffs: list):
    """``wrap`` for :func:`play_episodes`: the approximate actor acts; the exact one plans from the same history."""
    exact = policy.actor(world_step=False, cache=False)

    def wrap(executor):
        actor = executor.actor
        act = actor._act

        def both(td):
            chunk, extras = act(td)
            ref, _ = exact._act(td)
            diffs.append(((chunk - ref)[..., :-1].abs().amax(), (chunk[..., -1] != ref[..., -1]).float().mean()))
            return chunk, extras

        actor._act = both
        return executor

    return wrap


def run(quick: bool = False, policies: list[str] | None = None, episodes: dict[str, int] | None = None,
        results_file: Path = RESULTS) -> dict:
    """The timing at the quickstart's model, then each policy's Lift figures (``episodes`` per split).

    Given no policies at full size (the suite's run), the policies' figures of ``results_file`` are kept.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        overrides = {"depth": 1, "image_size": 32} if quick else quickstart_settings()[0]
        results = {"timing": timing_figures(repeats=3 if quick else 200, **overrides), "quickstart_model": overrides}
        print("timing", json.dumps(results["timing"]), flush=True)
        results["policies"] = [policy_figures(p, episodes) for p in policies or []]
    finally:
        torch.set_num_threads(threads)
    results["load_average"] = list(os.getloadavg())
    if not policies and not quick:
        results.update(_published_policies(results_file))
    return results


def _published_policies(path: Path) -> dict:
    """The policies' figures of the published file, for a run given no policy folders (``python -m benchmarks``).

    They take trained policy folders, which no checkout holds; a suite run re-measures the timing and keeps
    them as measured, with the commands that measured them (``runs``), instead of writing none.
    """
    if not path.is_file():
        return {}
    published = json.loads(path.read_text())
    if not published.get("policies"):
        return {}
    return {"policies": published["policies"], "runs": published.get("runs", []),
            "policies_kept_from": f"{path.name}: measured by the runs listed there, not by this one"}


def print_table(results: dict) -> None:
    t = results["timing"]
    print(f"slid context of {t['units']} units, batch {t['batch']}: exact {t['exact_ms']:.2f} ms, approximate "
          f"{t['approximate_ms']:.2f} ms ({t['saving']:.2f}x less), current unit alone {t['one_unit_ms']:.2f} ms")
    for p in results.get("policies", []):
        print(f"\n{p['policy']}")
        print(f"{'split':>11}{'episodes':>9}{'exact':>8}{'approx':>8}{'won/lost':>10}{'McNemar p':>11}"
              f"{'max |da|':>10}{'median |da|':>13}{'gripper differs':>17}")
        for split, s in p["splits"].items():
            print(f"{split:>11}{s['episodes']:>9}{s['exact_success']:>8}{s['approximate_success']:>8}"
                  f"{s['approximate_won']:>5}/{s['approximate_lost']:<4}{s['mcnemar_p']:>11.3g}"
                  f"{s['arm_action_diff_max']:>10.4f}{s['arm_action_diff_median']:>13.4f}{s['gripper_differs']:>17.1%}")
    print("\nload average:", results.get("load_average"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--policy", action="append", default=[], help="a trained policy folder (repeatable)")
    parser.add_argument("--episodes", action="append", default=[], metavar="SPLIT=N",
                        help="episodes of a split (repeatable; default validation=30 and test=50)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"where the JSON goes (default {RESULTS})")
    known, rest = parser.parse_known_args(argv)
    episodes = {s.split("=")[0]: int(s.split("=")[1]) for s in known.episodes} or None
    return standalone(__doc__, lambda quick: run(quick, known.policy, episodes), print_table, known.out, rest)


if __name__ == "__main__":
    raise SystemExit(main())
