"""Peak memory per preset: a training step and an agent step, each in a fresh process.

Run as ``python benchmarks/memory.py [--quick]``. Prints a table and writes
``benchmarks/results/memory.json``.

Each measurement runs in its own subprocess (``python -m benchmarks.memory
--child ...``), so that one measurement's allocations (and the allocator's
cached pages) never count in another's. On the CPU the figure is the
process's peak resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss``),
which counts every allocation torch makes (``tracemalloc`` sees only
Python's); it is reported whole and less the same process's peak after the
imports, before the model is built (torch's own libraries). On a GPU the
figure for training is ``torch.cuda.max_memory_allocated`` (the agent step
stays on the CPU: the actor builds its chunks there).

Measured: the tiny preset's training step at batch 64 (forward + backward +
AdamW, two steps so that the optimiser state exists) and its agent step
(cached, history k = 2, one env); the paper preset (frozen ViT-B encoder, as
``benchmarks/model.py`` trains it) at batch 1 and 2 and its agent step.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._standalone import standalone  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "memory.json"
ROOT = Path(__file__).resolve().parents[1]

#: (label, preset, what, batch, overrides)
MEASUREMENTS = (
    ("tiny train b64", "tiny", "train", 64, {}),
    ("tiny act k2", "tiny", "act", 1, {}),
    ("paper train b1", "paper", "train", 1, {"freeze_encoder": True}),
    ("paper train b2", "paper", "train", 2, {"freeze_encoder": True}),
    ("paper act k2", "paper", "act", 1, {"freeze_encoder": True}),
)
QUICK = (
    ("tiny train b8", "tiny", "train", 8, {}),
    ("tiny act k2", "tiny", "act", 1, {}),
)


def _max_rss_mb() -> float:
    """The process's peak resident set size in MiB (Linux reports KiB, macOS bytes)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


def subprocess_json(module: str, payload: dict, timeout: float = 900) -> dict:
    """Run ``python -m <module> --child '<payload JSON>'`` from the repository root; its last stdout line as JSON.

    Raises:
        RuntimeError: the child failed; the message ends with its last stderr line.
    """
    cmd = [sys.executable, "-m", module, "--child", json.dumps(payload)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    lines = proc.stdout.strip().splitlines()
    if proc.returncode or not lines:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"{module} child {payload} failed (exit {proc.returncode}): {last}")
    return json.loads(lines[-1])


def measure(preset_name: str, what: str, batch: int, overrides: dict) -> dict:
    """In this (fresh) process: build the model, run the step, return the peak memory figures."""
    import torch

    from worldagen_rl.models import WorldAgen, preset

    import worldagen_rl.models.actor  # noqa: F401
    import worldagen_rl.objectives  # noqa: F401
    from benchmarks.growth import agent_steps, training_step

    torch.set_num_threads(1)
    config = preset(preset_name, **overrides)
    with torch.device("meta"):  # the lazy imports (transformers' blocks, timm) count in the baseline
        params = WorldAgen(config).num_parameters()
    baseline = _max_rss_mb()
    # the acting cache runs on the CPU (the actor builds its chunks there): only training goes to a GPU
    cuda = torch.cuda.is_available() and what == "train"
    t0 = time.perf_counter()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    if what == "train":
        step = training_step(config, batch, device="cuda" if cuda else "cpu")
        step()
        step()
    elif what == "act":
        fns = agent_steps(config, envs=batch)
        fns["cached"]()
        fns["uncached"]()
    else:
        raise ValueError(f"what must be 'train' or 'act', got {what!r}")
    out = {
        "preset": preset_name, "what": what, "batch": batch, "overrides": overrides,
        "parameters": params, "parameters_mb_fp32": params * 4 / 2**20,
        "peak_rss_mb": _max_rss_mb(), "rss_after_imports_mb": baseline, "seconds": time.perf_counter() - t0,
        "device": "cuda" if cuda else "cpu",
    }
    out["peak_rss_above_imports_mb"] = out["peak_rss_mb"] - baseline
    if cuda:
        out["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def run(quick: bool = False) -> dict:
    """Every measurement, each in a fresh subprocess; ``quick``: the tiny preset at batch 8 and its agent step."""
    from benchmarks.growth import load_average

    results = {"method": "getrusage ru_maxrss per fresh process (cuda: max_memory_allocated)",
               "load_average_start": load_average(), "rows": []}
    for label, name, what, batch, overrides in QUICK if quick else MEASUREMENTS:
        row = {"label": label}
        try:
            row.update(subprocess_json("benchmarks.memory", {"preset": name, "what": what, "batch": batch,
                                                             "overrides": overrides}))
        except (RuntimeError, subprocess.TimeoutExpired) as err:
            row["error"] = str(err)
        results["rows"].append(row)
        print("memory", json.dumps(row), flush=True)
    results["load_average_end"] = load_average()
    return results


def print_table(results: dict) -> None:
    print(f"{'measurement':<16}{'params (M)':>11}{'peak RSS MiB':>14}{'after imports':>15}{'above imports':>15}"
          f"{'cuda MiB':>10}{'s':>7}")
    for r in results["rows"]:
        if "error" in r:
            print(f"{r['label']:<16}  failed: {r['error']}")
            continue
        cuda = f"{r['cuda_max_allocated_mb']:>10.0f}" if "cuda_max_allocated_mb" in r else f"{'-':>10}"
        print(f"{r['label']:<16}{r['parameters'] / 1e6:>11.2f}{r['peak_rss_mb']:>14.0f}{r['rss_after_imports_mb']:>15.0f}"
              f"{r['peak_rss_above_imports_mb']:>15.0f}{cuda}{r['seconds']:>7.1f}")
    print(f"method: {results['method']}; load average: {results['load_average_start']} -> {results['load_average_end']}")


def main(argv=None) -> int:
    return standalone(__doc__, run, print_table, RESULTS, argv,
                      child=lambda spec: measure(spec["preset"], spec["what"], spec["batch"], spec["overrides"]))

if __name__ == "__main__":
    raise SystemExit(main())
