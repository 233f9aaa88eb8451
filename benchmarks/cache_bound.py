"""How far an exact key/value cache can speed up the tiny agent step: by batch, eager and compiled.

Run as ``python benchmarks/cache_bound.py [--quick]``. Prints a table and
writes ``benchmarks/results/cache_bound.json``.

A cached agent step still computes the current unit, so the full forward
over the k + 1-unit context against the current unit alone bounds what any
exact cache can gain (``speedup_bound``). On this CPU at batch 1 that bound
is set by cost that does not grow with the number of units (each op's
dispatch and Python, small matmuls that cost about the same for 20 rows as
for 80), so this benchmark measures it two more ways:

* ``bound``: the forward (``model.run``, world step off) eager and compiled
  by inductor as one graph with its C++ wrapper (``cpp_wrapper=True``: no
  Python between kernels), at batch 1 and 4 (four envs in one actor call).
* ``actor``: the real cached and uncached actor steps at the same batches,
  as ``benchmarks/model.py`` times them (calls interleaved, medians).

One thread throughout (one robot's actor; the matrices are too small to
share). Compilation time is reported as ``first_calls_s``.
"""

from __future__ import annotations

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
from benchmarks.model import agent_step_figures, current_unit_alone  # noqa: E402
from worldagen_rl.models import WorldAgen, preset  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "cache_bound.json"


def forward_bound_figures(name: str = "tiny", k: int = 3, batches=(1, 4), repeats: int = 50,
                          backends=("eager", "inductor"), **overrides) -> list[dict]:
    """The full forward over k + 1 units and over the current unit alone, per batch and backend.

    Examples:
        >>> rows = forward_bound_figures(k=1, batches=(1,), repeats=1, backends=("eager",), depth=1, image_size=32)
        >>> sorted(rows[0])[:3], rows[0]["speedup_bound"] > 0
        (['backend', 'batch', 'context_ms'], True)
    """
    import torch._inductor.config as inductor_config

    config = preset(name, units=k + 1, **overrides)
    torch.manual_seed(0)
    model = WorldAgen(config).eval()
    rows = []
    for batch in batches:
        td = model.dummy_input(batch=batch, units=k + 1, seed=1)
        td["unit", "is_first"][:, 0] = True
        inputs = {"context": model.read(td), "one_unit": model.read(current_unit_alone(td))}

        def forward(x):
            return model.run(x, world=False)["action"]

        fns, first_calls_s = {}, {}
        with torch.inference_mode(), inductor_config.patch(cpp_wrapper=True):
            for backend in backends:
                fns[backend] = forward if backend == "eager" else torch.compile(forward, dynamic=False)
                t0 = time.perf_counter()
                for x in inputs.values():
                    fns[backend](x)  # inductor compiles once per input shape here
                first_calls_s[backend] = time.perf_counter() - t0
            calls = [(backend, label) for backend in backends for label in inputs]
            for backend, label in calls:
                fns[backend](inputs[label])
            samples = {call: [] for call in calls}
            for _ in range(repeats):  # every call interleaved: a change of load hits all alike
                for backend, label in calls:
                    t0 = time.perf_counter()
                    fns[backend](inputs[label])
                    samples[backend, label].append(time.perf_counter() - t0)
            ref = forward(inputs["context"])
            diffs = {backend: float((ref - fn(inputs["context"])).abs().max()) for backend, fn in fns.items()}
        for backend in backends:
            times = {label: statistics.median(samples[backend, label]) * 1e3 for label in inputs}
            rows.append({
                "preset": name, "k": k, "batch": batch, "backend": backend,
                "context_ms": times["context"], "one_unit_ms": times["one_unit"],
                "speedup_bound": times["context"] / times["one_unit"],
                "first_calls_s": first_calls_s[backend], "max_action_diff_vs_eager": diffs[backend],
            })
        torch._dynamo.reset()  # nothing compiled is kept for the next batch
    return rows


def run(quick: bool = False) -> dict:
    """Both tables; ``quick`` uses a one-block model at 32 px, batch 1, a few repeats."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    small = {"depth": 1, "image_size": 32} if quick else {}
    batches = (1,) if quick else (1, 4)
    try:
        results = {"bound": forward_bound_figures("tiny", batches=batches, repeats=3 if quick else 200, **small)}
        print("bound", json.dumps(results["bound"]), flush=True)
        results["actor"] = [row for b in batches
                            for row in agent_step_figures("tiny", ks=(3,), repeats=3 if quick else 200, batch=b, **small)]
    finally:
        torch.set_num_threads(threads)
    results["load_average"] = list(os.getloadavg())  # other jobs on the machine at the end
    return results


def print_table(results: dict) -> None:
    print("full forward, k + 1 units vs the current unit alone (what an exact cache can gain at most)")
    print(f"{'k':>3}{'batch':>6}{'backend':>10}{'context ms':>12}{'1 unit ms':>11}{'bound':>7}{'first calls s':>15}")
    for r in results["bound"]:
        print(f"{r['k']:>3}{r['batch']:>6}{r['backend']:>10}{r['context_ms']:>12.2f}{r['one_unit_ms']:>11.2f}"
              f"{r['speedup_bound']:>7.2f}{r['first_calls_s']:>15.1f}")
    print("\nthe actor (eager), cached vs uncached")
    print(f"{'k':>3}{'batch':>6}{'cached ms':>11}{'uncached ms':>13}{'speed-up':>10}{'1 unit ms':>11}{'bound':>7}")
    for r in results["actor"]:
        print(f"{r['k']:>3}{r['batch']:>6}{r['cached_ms']:>11.2f}{r['uncached_ms']:>13.2f}{r['speedup']:>10.2f}"
              f"{r['one_unit_ms']:>11.2f}{r['speedup_bound']:>7.2f}")
    print("\nload average:", results.get("load_average"))


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv)


if __name__ == "__main__":
    raise SystemExit(main())
