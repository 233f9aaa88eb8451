"""Test-time training: the exploration collector, the trainer hook and the TTT loop.

The LoRA adapters it trains are a model concern: :mod:`~worldagen_rl.models.adapters`.

* :mod:`~worldagen_rl.ttt.explore`: stage 1, a TorchRL ``Collector`` over the
  shifted scene and :class:`ExplorationWindows` (no-lang relabel, units);
* :mod:`~worldagen_rl.ttt.hook`: stage 2, the ``Trainer`` hook that steps
  ``loss_obs`` alone into the adapter alone;
* :mod:`~worldagen_rl.ttt.adapt`: one scene's adaptation, held-out loss;
* :mod:`~worldagen_rl.ttt.loop`: ``worldagen ttt`` over every scene.

The names below load on first use (PEP 562): the policy puts a saved adapter
on its model through :mod:`~worldagen_rl.models.adapters` without importing the
TTT loop (which imports evaluation, which imports the policy).
"""

from worldagen_rl._lazy import lazy_exports

#: each exported name and the module that defines it
_EXPORTS = {
    "AdaptationReport": "adapt", "WeightSnapshot": "adapt", "adapt": "adapt", "observation_loss": "adapt",
    "ExplorationWindows": "explore", "exploration_collector": "explore", "exploration_policy": "explore",
    "ObservationLossStepper": "hook", "TTTHook": "hook", "check_no_language": "hook", "ttt_optimizer": "hook",
    "TTTParts": "loop", "TTTSettings": "loop", "run_scenes": "loop", "run_ttt": "loop",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
