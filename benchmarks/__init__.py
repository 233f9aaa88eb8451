"""Benchmarks: each module has ``run(quick: bool) -> dict`` and prints a table when run alone."""
