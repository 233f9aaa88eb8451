"""worldagen_rl: WorldAgen (a unified agent + world model) on TorchRL.

The package is laid out by domain (see ``shared/DESIGN.md``):

* :mod:`worldagen_rl.envs`: TorchRL envs writing the canonical VLA keys.
* :mod:`worldagen_rl.transforms`: trajectory units (Algorithm 1) and friends.
* :mod:`worldagen_rl.data`: the on-disk trajectory store and dataset readers.
* :mod:`worldagen_rl.models`: the WorldAgen model and its mask.
* :mod:`worldagen_rl.objectives`: ``WorldAgenLoss``.
* :mod:`worldagen_rl.acting`: the policy in an env, rollouts, evaluation, metrics.
* :mod:`worldagen_rl.ttt`: test-time training.
* :mod:`worldagen_rl.train`: pretraining, checkpoints, distributed.
* :mod:`worldagen_rl.app`: the jobs behind ``worldagen collect`` / ``quickstart``, and studies.
* :mod:`worldagen_rl.cli`: the ``worldagen`` command.
"""

__version__ = "0.1.0"
