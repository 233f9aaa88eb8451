"""Test-time training: the exploration collector, the trainer hook and the TTT loop.

The LoRA adapters it trains are a model concern: :mod:`~worldagen_rl.models.adapters`.

* :mod:`~worldagen_rl.ttt.explore`: stage 1, a TorchRL ``Collector`` over the
  shifted scene and :class:`ExplorationWindows` (no-lang relabel, units);
* :mod:`~worldagen_rl.ttt.hook`: stage 2, the ``Trainer`` hook that steps
  ``loss_obs`` alone into the adapter alone;
* :mod:`~worldagen_rl.ttt.adapt`: one scene's adaptation, held-out loss;
* :mod:`~worldagen_rl.ttt.loop`: ``worldagen ttt`` over every scene.
"""

from worldagen_rl.ttt.adapt import AdaptationReport, WeightSnapshot, adapt, observation_loss
from worldagen_rl.ttt.explore import ExplorationWindows, exploration_collector, exploration_policy
from worldagen_rl.ttt.hook import ObservationLossStepper, TTTHook, check_no_language, ttt_optimizer
from worldagen_rl.ttt.loop import TTTParts, TTTSettings, run_scenes, run_ttt

__all__ = [
    "AdaptationReport", "ExplorationWindows", "ObservationLossStepper", "TTTHook", "TTTParts", "TTTSettings",
    "WeightSnapshot", "adapt", "check_no_language", "exploration_collector", "exploration_policy",
    "observation_loss", "run_scenes", "run_ttt", "ttt_optimizer",
]
