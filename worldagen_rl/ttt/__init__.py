"""Test-time training: the exploration collector, LoRA adapters, the trainer hook and the TTT loop.

* :mod:`~worldagen_rl.ttt.explore`: stage 1, a TorchRL ``Collector`` over the
  shifted scene and :class:`ExplorationWindows` (no-lang relabel, units);
* :mod:`~worldagen_rl.ttt.adapters`: named peft LoRA adapters per scene;
* :mod:`~worldagen_rl.ttt.hook`: stage 2, the ``Trainer`` hook that steps
  ``loss_obs`` alone into the adapter alone;
* :mod:`~worldagen_rl.ttt.adapt`: one scene's adaptation, held-out loss;
* :mod:`~worldagen_rl.ttt.loop`: ``worldagen ttt`` over every scene.
"""

from worldagen_rl.ttt.adapt import AdaptationReport, WeightSnapshot, adapt, observation_loss
from worldagen_rl.ttt.adapters import AdapterError, AdapterManager, find_backbone, lora_targets
from worldagen_rl.ttt.explore import ExplorationWindows, exploration_collector, exploration_policy
from worldagen_rl.ttt.hook import ObservationLossStepper, TTTHook, check_no_language, ttt_optimizer
from worldagen_rl.ttt.loop import TTTParts, TTTSettings, run_scenes, run_ttt

__all__ = [
    "AdaptationReport",
    "AdapterError",
    "AdapterManager",
    "ExplorationWindows",
    "ObservationLossStepper",
    "TTTHook",
    "TTTParts",
    "TTTSettings",
    "WeightSnapshot",
    "adapt",
    "check_no_language",
    "exploration_collector",
    "exploration_policy",
    "find_backbone",
    "lora_targets",
    "observation_loss",
    "run_scenes",
    "run_ttt",
    "ttt_optimizer",
]
