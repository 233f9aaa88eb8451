"""The NutAssemblyRound expert drops the round nut over its peg."""

from __future__ import annotations

import pytest
from _experts_util import assert_expert_succeeds


@pytest.mark.slow
def test_expert_succeeds():
    assert_expert_succeeds("robosuite/NutAssemblyRound")
