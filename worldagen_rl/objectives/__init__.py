"""Objectives: :class:`WorldAgenLoss`."""

from worldagen_rl.objectives.loss import WorldAgenLoss

__all__ = ["WorldAgenLoss"]
