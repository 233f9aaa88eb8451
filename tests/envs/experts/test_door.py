"""The Door expert turns the latch and pulls the door open."""

from __future__ import annotations

import pytest
from _experts_util import assert_expert_succeeds


@pytest.mark.slow
def test_expert_succeeds():
    assert_expert_succeeds("robosuite/Door")
