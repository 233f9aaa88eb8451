"""TorchRL environments writing the canonical VLA keys (see :mod:`worldagen_rl.keys`).

* :mod:`~worldagen_rl.envs.registry`: :func:`make_env` by name, :func:`env_info`, :func:`register`.
* :mod:`~worldagen_rl.envs.runtime`: what every driver of an env shares (evaluation, TTT,
  collection): episode seeding, the unstable-physics guard, dead-worker handling. Imported
  on its own (``from worldagen_rl.envs.runtime import guard_physics``), not from here, so
  that ``import worldagen_rl.envs`` stays light.
"""

from worldagen_rl.envs.registry import EnvInfo, env_info, list_envs, make_env, register

__all__ = ["EnvInfo", "env_info", "list_envs", "make_env", "register"]
