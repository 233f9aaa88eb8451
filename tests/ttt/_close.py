"""What the TTT tests that compare two processes' results share: equality with floats to 1e-5."""

import pytest


def close(got, want) -> bool:
    """Equal, floats to 1e-5 relative: the same scene in two processes can differ in the last bits
    (CPU kernels pick their vector paths by memory alignment)."""
    if isinstance(want, dict):
        return isinstance(got, dict) and set(got) == set(want) and all(close(got[k], want[k]) for k in want)
    if isinstance(want, list):
        return isinstance(got, list) and len(got) == len(want) and all(map(close, got, want))
    if isinstance(want, float):
        return got == pytest.approx(want, rel=1e-5, abs=1e-9)
    return got == want
