"""A registry of named environments: ``make_env("robosuite/Lift", ...)``.

Each env module registers its tasks with :func:`register` when it is
imported; :func:`make_env` and :func:`list_envs` import them lazily so that
``import worldagen_rl`` stays cheap.

Examples:
    >>> from worldagen_rl.envs.registry import list_envs
    >>> "robosuite/Lift" in [info.name for info in list_envs()]
    True
"""

from __future__ import annotations

import importlib
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from torchrl.envs import EnvBase

# modules whose import registers envs; each one owns its names.
_ENV_MODULES = (
    "worldagen_rl.envs.robosuite_env",
    "worldagen_rl.envs.gym_robotics",
    "worldagen_rl.envs.libero_env",  # registers libero/<suite>; LIBERO itself is imported only when built
)


@dataclass(frozen=True)
class EnvInfo:
    """What a registered env is, without building it.

    Args:
        name: the registry name, e.g. ``"robosuite/Lift"``.
        factory: ``factory(cameras=..., size=..., shift=..., seed=..., **kwargs) -> EnvBase``.
        cameras: camera names the env can render, the default ones first.
        default_cameras: the cameras rendered when none are asked for.
        action_dim: size of ``"action"``.
        state_dim: size of ``("observation", "state")``.
        instruction: the task's instruction (the first sub-task's for a chain).
        paraphrases: other wordings of the instruction.
        horizon: the task's standard episode length in env steps.
        subtasks: the sub-task instructions of a chained task, in order.
        check_cameras: ``check_cameras(cameras)`` raises a ``ValueError`` for
            cameras the env cannot render together (recipes are checked with
            it before any env is built); ``None``: names alone are checked.
    """

    name: str
    factory: Callable[..., EnvBase] = field(repr=False)
    cameras: tuple[str, ...]
    default_cameras: tuple[str, ...]
    action_dim: int
    state_dim: int
    instruction: str
    paraphrases: tuple[str, ...] = ()
    horizon: int = 500
    subtasks: tuple[str, ...] = ()
    check_cameras: Optional[Callable[[tuple[str, ...]], Any]] = field(default=None, repr=False, compare=False)


_REGISTRY: dict[str, EnvInfo] = {}


def register(info: EnvInfo) -> EnvInfo:
    """Add ``info`` to the registry (a name may be registered once)."""
    if info.name in _REGISTRY and _REGISTRY[info.name] is not info:
        raise ValueError(f"env {info.name!r} is already registered")
    _REGISTRY[info.name] = info
    return info


def _load_all() -> None:
    for module in _ENV_MODULES:
        importlib.import_module(module)


def list_envs() -> list[EnvInfo]:
    """Every registered env, sorted by name."""
    _load_all()
    return [_REGISTRY[name] for name in sorted(_REGISTRY)]


def env_info(name: str) -> EnvInfo:
    """The :class:`EnvInfo` of ``name``; a ``ValueError`` naming it if unknown."""
    _load_all()
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise ValueError(f"unknown env {name!r}; registered envs: {known}") from None


def make_env(name: str, **kwargs) -> EnvBase:
    """Build the registered env ``name``.

    Keyword Args:
        cameras (sequence of str, optional): cameras to render; defaults to
            the env's ``default_cameras``.
        size (int, optional): image height and width in pixels. Defaults to ``64``.
        shift (Shift or str, optional): a distribution shift (see
            :mod:`worldagen_rl.envs.shifts`). Defaults to ``None``.
        seed (int, optional): seed of the first reset.
        **kwargs: passed on to the env's factory.

    Raises:
        ValueError: an unknown name, or a ``size`` that is not a positive integer.

    Examples:
        >>> make_env("robosuite/Lift", size=32.5)
        Traceback (most recent call last):
        ...
        ValueError: make_env: size: expected a positive integer (pixels), got 32.5
    """
    size = kwargs.get("size")
    if size is not None and (isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 1):
        raise ValueError(f"make_env: size: expected a positive integer (pixels), got {size!r}")
    info = env_info(name)
    return info.factory(**kwargs)
