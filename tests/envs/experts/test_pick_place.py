"""The pick-and-place experts (Stack, PickPlaceCan, the four-object PickPlace) solve their tasks."""

from __future__ import annotations

import pytest
from _experts_util import assert_expert_succeeds


@pytest.mark.slow
@pytest.mark.parametrize("name", ["robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlace"])
def test_expert_succeeds(name):
    assert_expert_succeeds(name)
