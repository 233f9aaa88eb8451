"""TorchRL transforms: trajectory units (Algorithm 1), the online unit history, the acting clock,
instruction relabelling and encoding, action and state scaling (and, from
:mod:`~worldagen_rl.envs.noise`, the sensor-noise shift ``ObservationNoise``).

Offline (replay buffer), on step-level windows ``[B, L]``::

    Compose(ContextActions(), action_scaling(stats, in_keys=["action", "executed_action"], in_keys_inv=[]),
            StateNormalization.from_stats(stats), TrajectoryUnits(n, m, N))

Online (env), the same scaling, then the history the model reads::

    Compose(InitTracker(), action_scaling(stats), StateNormalization.from_stats(stats),
            UnitHistory(n, m, N - 1))    # acted by UnitChunkExecutor(model, n, m)
"""

from worldagen_rl.transforms.context import ContextActions
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.instruction import EncodeInstruction, RelabelInstruction
from worldagen_rl.transforms.multistep import UnitChunkExecutor
from worldagen_rl.envs.noise import ObservationNoise
from worldagen_rl.transforms.scaling import StateNormalization, action_scaling, load_stats
from worldagen_rl.transforms.units import (
    TrajectoryUnits,
    action_indices,
    gather_units,
    observation_indices,
    target_indices,
    unit_containing,
    unit_start,
    window_length,
)

__all__ = [
    "ContextActions",
    "EncodeInstruction",
    "ObservationNoise",
    "RelabelInstruction",
    "StateNormalization",
    "TrajectoryUnits",
    "UnitChunkExecutor",
    "UnitHistory",
    "action_indices",
    "action_scaling",
    "gather_units",
    "load_stats",
    "observation_indices",
    "target_indices",
    "unit_containing",
    "unit_start",
    "window_length",
]
