"""The command line every benchmark module shares when run alone: ``python benchmarks/<name>.py [--quick]``."""

from __future__ import annotations

import argparse
import json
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
        extra_output: writes another file from the results (e.g. a plot) and
            returns its path.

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
    results = run(quick=args.quick)
    print_table(results)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    results_path.write_text(json.dumps(results, indent=2))
    written = [results_path] + ([extra_output(results)] if extra_output is not None else [])
    print("wrote " + " and ".join(str(p) for p in written))
    return 0
