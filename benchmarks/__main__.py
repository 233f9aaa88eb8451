"""Run every benchmark: ``python -m benchmarks [--quick] [--only NAME ...]`` (also ``worldagen bench``).

Prints one table of every figure and writes
``benchmarks/results/<machine>-<date>.json``. Each benchmark is a module of
this folder with a ``run(quick: bool) -> dict`` function; a benchmark that
fails is reported as failed and the others still run; one whose
``skip_reason()`` returns a reason (``libero`` outside the LIBERO venv) is
reported as skipped with it. ``--quick`` runs the
:data:`QUICK` subset at quick sizes (a few minutes); ``--quick --only NAME``
runs any benchmark at its quick size.

``python -m benchmarks --gpu [--device cuda]`` runs the GPU figures instead
(:mod:`benchmarks.gpu`: at most 8 minutes, written to
``benchmarks/results/gpu-<device>-<date>.json`` and ``.md``).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import socket
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
#: in the order they run; the quick suite runs every one at its quick size
BENCHMARKS = ("envs", "store", "units", "model", "cache_bound", "sliding_cache", "growth", "attention", "control", "memory", "experts",
              "ttt", "convert", "soak", "render", "libero", "ray_eval")
#: what a bare ``--quick`` runs. Measured at quick sizes on the shared 2-core machine (load 3-5): envs 199 s and
#: experts 122 s, the other ten 282 s together; both are left out so that the quick suite stays under 5 minutes
#: (``--quick --only envs experts`` runs them at their quick sizes)
#: (``libero`` runs only in the LIBERO venv, elsewhere it is skipped with the reason; it builds four LIBERO envs)
#: (``render`` acts with a policy in Lift, both ways: about 2 minutes at its quick size, left out like envs)
#: (``ray_eval`` plays Lift locally and on a local Ray cluster, four ways: left out like render; skipped without ray)
QUICK = tuple(n for n in BENCHMARKS if n not in ("envs", "experts", "render", "libero", "ray_eval"))


def selection(only: list[str] | None, quick: bool) -> list[str]:
    """The benchmarks a run does: ``only`` if given, else :data:`QUICK` or :data:`BENCHMARKS`.

    Examples:
        >>> selection(None, quick=True) == list(QUICK), selection(["envs"], quick=True)
        (True, ['envs'])
    """
    if only:
        return list(only)
    return list(QUICK if quick else BENCHMARKS)


def machine() -> dict:
    """What the figures were measured on."""
    info = {
        "host": socket.gethostname(),
        "cpu": platform.processor() or platform.machine(),
        "cores": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    if hasattr(os, "getloadavg"):  # other jobs on the machine: the 1, 5, 15 minute load at the start
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    return info


def one_line(err: BaseException) -> str:
    """``Type: the message's first line``.

    Examples:
        >>> one_line(ValueError("bad\\nmore"))
        'ValueError: bad'
    """
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0] if lines else ''}".strip()


def flatten(prefix: str, value, out: dict) -> None:
    """Nested figures as ``a.b.c: value`` rows (lists of scalars kept as they are)."""
    if isinstance(value, dict):
        for key, sub in value.items():
            flatten(f"{prefix}.{key}" if prefix else str(key), sub, out)
    elif isinstance(value, list) and value and isinstance(value[0], dict):
        for i, sub in enumerate(value):
            flatten(f"{prefix}[{i}]", sub, out)
    else:
        out[prefix] = value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes: the whole suite in a few minutes")
    parser.add_argument("--only", nargs="*", default=None, help=f"a subset of {', '.join(BENCHMARKS)}")
    parser.add_argument("--out", default=None, help="the JSON file (default benchmarks/results/<machine>-<date>.json)")
    parser.add_argument("--gpu", action="store_true", help="the GPU figures (benchmarks/gpu.py) instead of the suite")
    parser.add_argument("--device", default="cuda", help="with --gpu: the device (default cuda)")
    args = parser.parse_args(argv)
    if args.gpu:
        sys.path.insert(0, str(HERE.parent))
        from benchmarks import gpu

        gpu_argv = ["--device", args.device, *(["--quick"] if args.quick else []), *(["--out", args.out] if args.out else [])]
        return gpu.main(gpu_argv + (["--only", *args.only] if args.only else []))
    names = selection(args.only, args.quick)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; expected some of {list(BENCHMARKS)}")
    sys.path.insert(0, str(HERE.parent))
    results = {"machine": machine(), "quick": args.quick, "date": datetime.date.today().isoformat(),
               "complete": False, "benchmarks": {}}
    out = Path(args.out) if args.out else HERE / "results" / f"{socket.gethostname()}-{results['date']}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    for name in names:
        # after every benchmark: a run killed (or crashed) midway keeps the figures it has
        out.write_text(json.dumps(results, indent=2, default=str))
        try:
            module = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"benchmarks.{name}":
                results["benchmarks"][name] = {"status": "absent"}
                continue
            results["benchmarks"][name] = {"status": "failed", "error": one_line(err)}
            continue
        except Exception as err:  # a benchmark that cannot even be imported must not stop the suite
            traceback.print_exc()
            results["benchmarks"][name] = {"status": "failed", "error": one_line(err)}
            continue
        reason = module.skip_reason() if hasattr(module, "skip_reason") else None
        if reason is not None:  # a section this environment cannot run (LIBERO outside its venv)
            results["benchmarks"][name] = {"status": "skipped", "reason": reason}
            continue
        if args.quick and hasattr(module, "RESULTS"):
            # a smoke-test run must not overwrite the module's published full-size figures
            module.RESULTS = Path(tempfile.mkdtemp(prefix="bench-")) / Path(module.RESULTS).name
        published = Path(module.RESULTS) if hasattr(module, "RESULTS") else None
        written = published.stat().st_mtime_ns if published is not None and published.exists() else None
        t0 = time.perf_counter()
        try:
            figures = module.run(quick=args.quick)
            results["benchmarks"][name] = {"status": "ok", "seconds": round(time.perf_counter() - t0, 1),
                                           "figures": figures}
            # the modules that write their published JSON only when run alone: the suite re-measures it too
            if published is not None and not args.quick and (
                    not published.exists() or published.stat().st_mtime_ns == written):
                published.parent.mkdir(parents=True, exist_ok=True)
                published.write_text(json.dumps(figures, indent=2, default=str))
        except Exception as err:  # one failing benchmark must not hide the others' figures
            traceback.print_exc()
            results["benchmarks"][name] = {"status": "failed", "error": one_line(err)}
    rows = {}
    for name, res in results["benchmarks"].items():
        if res["status"] == "ok":
            flatten(name, res["figures"], rows)
        else:
            detail = res.get("error", res.get("reason"))
            rows[name] = res["status"] + (f" ({detail})" if detail else "")
    width = max(len(k) for k in rows) if rows else 10
    print(f"\n{'figure'.ljust(width)}  value")
    for key, value in rows.items():
        shown = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{key.ljust(width)}  {shown}")
    results["complete"] = True
    out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nwrote {out}")
    failed = [n for n, r in results["benchmarks"].items() if r["status"] == "failed"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
