"""The command line every benchmark module shares when run alone: ``python benchmarks/<name>.py [--quick]``."""

from __future__ import annotations

import argparse
import json
import tempfile
from collections.abc import Callable
from pathlib import Path


def standalone(
    doc: str,
    run: Callable[..., dict],
    print_table: Callable[[dict], None],
    results_path: Path,
    argv: list[str] | None = None,
    *,
    child: Callable[[dict], dict] | None = None,
    extra_output: Callable[[dict], Path] | None = None,
) -> int:
    """Parses ``--quick``, runs the benchmark, prints its table and writes its JSON.

    With ``--quick`` the JSON goes to a fresh temporary folder, never over the
    published full-size figures at ``results_path``.

    Args:
        doc: the module docstring (its first line is the ``--help`` text).
        run: the module's ``run(quick=...) -> dict``.
        print_table: prints the figures.
        results_path: where the JSON goes.
        argv: the arguments (``None``: ``sys.argv``).

    Keyword Args:
        child: for benchmarks that measure in fresh subprocesses: called with the
            JSON spec passed as ``--child`` (its result printed as JSON) instead of
            running the whole benchmark.
        extra_output: ``extra_output(results, results_path)`` writes another file
            beside the JSON (e.g. a plot) and returns its path.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp()) / "x.json"
        >>> standalone("x", lambda quick: {"quick": quick}, print, out, ["--quick"])
        {'quick': True}
        wrote ...x.json
        0
    """
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the small sizes the suite's --quick uses")
    if child is not None:
        parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if child is not None and args.child is not None:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    if args.quick:  # a smoke-test run must not overwrite the published full-size figures
        results_path = Path(tempfile.mkdtemp(prefix="bench-")) / results_path.name
    results = run(quick=args.quick)
    print_table(results)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    results_path.write_text(json.dumps(results, indent=2))
    written = [results_path] + ([extra_output(results, results_path)] if extra_output is not None else [])
    print("wrote " + " and ".join(str(p) for p in written))
    return 0
