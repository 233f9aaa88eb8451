"""The benchmark suite runs at --quick sizes and writes well-formed figures (no timing assertions)."""

import json
import math
import numbers
from pathlib import Path

import pytest

from benchmarks.__main__ import BENCHMARKS, main


def _numbers(value):
    if isinstance(value, dict):
        for sub in value.values():
            yield from _numbers(sub)
    elif isinstance(value, list):
        for sub in value:
            yield from _numbers(sub)
    elif isinstance(value, numbers.Number) and not isinstance(value, bool):
        yield value


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("name", ["units", "model", "store"])
def test_quick_benchmark_writes_figures(tmp_path, name, capsys):
    out = tmp_path / "results.json"
    published = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / f"{name}.json"
    before = published.read_bytes() if published.exists() else None
    assert main(["--quick", "--only", name, "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["quick"] is True and results["machine"]["torch"]
    entry = results["benchmarks"][name]
    assert entry["status"] == "ok", entry
    figures = list(_numbers(entry["figures"]))
    assert figures and all(math.isfinite(v) for v in figures)
    assert "figure" in capsys.readouterr().out
    after = published.read_bytes() if published.exists() else None
    assert after == before, "a quick run overwrote the published full-size figures"


def test_unknown_benchmark_is_refused():
    with pytest.raises(SystemExit):
        main(["--only", "nothing"])
    assert "units" in BENCHMARKS
