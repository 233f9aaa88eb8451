"""Acting: the trained policy in an env, its rollouts, and the figures they add up to.

The floor between :mod:`worldagen_rl.policy` and the two that use it,
:mod:`worldagen_rl.train` and :mod:`worldagen_rl.ttt` (siblings: neither
imports the other):

* :mod:`~worldagen_rl.acting.run_folder`: which checkpoint a run folder's ``last`` / ``best`` names;
* :mod:`~worldagen_rl.acting.policy_env`: the policy a recipe acts with, checked
  against it, and the env it acts in (:func:`~worldagen_rl.acting.policy_env.make_policy_env`);
* :mod:`~worldagen_rl.acting.rollout`: episodes through a TorchRL collector, from fixed seeds;
* :mod:`~worldagen_rl.acting.metrics`: success rates with Wilson intervals, the paired comparison
  of two arms on matched episodes, tables;
* :mod:`~worldagen_rl.acting.outcomes`: evaluation results of ours and LeRobot's as one outcome record per
  episode, and two of them compared on the same scenes (``worldagen compare``);
* :mod:`~worldagen_rl.acting.loggers`: the run's TorchRL logger and its video clips;
* :mod:`~worldagen_rl.acting.ray_backend`: ``eval.backend=ray``, a task's episodes as Ray tasks of seed shards,
  the policy sent by content;
* :mod:`~worldagen_rl.acting.evaluate`: ``worldagen eval``.
"""
