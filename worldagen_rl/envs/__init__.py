"""TorchRL environments writing the canonical VLA keys (see :mod:`worldagen_rl.keys`)."""

from worldagen_rl.envs.registry import EnvInfo, env_info, list_envs, make_env, register

__all__ = ["EnvInfo", "env_info", "list_envs", "make_env", "register"]
