"""TorchRL transforms: trajectory units (Algorithm 1), the online unit history, chunk execution,
instruction relabelling and encoding, action and state scaling, observation noise."""

from worldagen_rl.transforms.noise import ObservationNoise
from worldagen_rl.transforms.units import TrajectoryUnits, window_length

__all__ = ["ObservationNoise", "TrajectoryUnits", "window_length"]
