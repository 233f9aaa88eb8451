"""Test-time training: the exploration collector, the trainer hook and the TTT loop.

The LoRA adapters it trains are a model concern: :mod:`~worldagen_rl.models.adapters`.

* :mod:`~worldagen_rl.ttt.explore`: stage 1, a TorchRL ``Collector`` over the
  shifted scene and :class:`ExplorationWindows` (no-lang relabel, units);
* :mod:`~worldagen_rl.ttt.hook`: stage 2, the ``Trainer`` hook that steps
  ``loss_obs`` alone into the adapter alone;
* :mod:`~worldagen_rl.ttt.adapt`: one scene's adaptation, held-out loss;
* :mod:`~worldagen_rl.ttt.loop`: ``worldagen ttt`` over every scene, with its settings and parts
  (:mod:`~worldagen_rl.ttt.settings`, :mod:`~worldagen_rl.ttt.parts`), the identity of what it keeps
  (:mod:`~worldagen_rl.ttt.identity`) and its report (:mod:`~worldagen_rl.ttt.report`).
"""

from worldagen_rl.ttt.adapt import AdaptationReport, WeightSnapshot, adapt, observation_loss
from worldagen_rl.ttt.explore import ExplorationWindows, exploration_collector, exploration_policy
from worldagen_rl.ttt.hook import ObservationLossStepper, OptimizerSettings, TTTHook, check_no_language, ttt_optimizer
from worldagen_rl.ttt.loop import run_scenes, run_ttt
from worldagen_rl.ttt.settings import TTTParts, TTTSettings

__all__ = [
    "AdaptationReport", "ExplorationWindows", "ObservationLossStepper", "OptimizerSettings", "TTTHook", "TTTParts",
    "TTTSettings", "WeightSnapshot", "adapt", "check_no_language", "exploration_collector", "exploration_policy",
    "observation_loss", "run_scenes", "run_ttt", "ttt_optimizer",
]
