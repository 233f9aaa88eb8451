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
from dataclasses import dataclass, field, replace
from functools import partial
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
        task_count: the tasks of a suite (LIBERO's 10): task ``k`` is the env
            ``<name>/<k>``, resolved on first use (:func:`env_info`). ``0``: the env is one task.
        official_states: the initial states the benchmark fixes per task for
            testing (LIBERO's 50); the factory then takes ``init_state_mode`` and
            ``seed_states`` (:func:`start_kwargs`). ``0``: none, every
            episode is drawn from its seed.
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
    task_count: int = 0
    official_states: int = 0


_REGISTRY: dict[str, EnvInfo] = {}
#: the tasks of suites resolved so far (``<suite>/<k>``); not listed by :func:`list_envs`
_TASKS: dict[str, EnvInfo] = {}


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


def suite_task(name: str) -> tuple[str, int] | None:
    """``(suite, k)`` where ``name`` is task ``k`` of a registered suite (``"libero/libero_object/3"``), else ``None``.

    Examples:
        >>> suite_task("libero/libero_object/3"), suite_task("robosuite/Lift")
        (('libero/libero_object', 3), None)
    """
    _load_all()
    suite, _, k = name.rpartition("/")
    info = _REGISTRY.get(suite)
    if info is None or not k.isdigit() or not 0 <= int(k) < info.task_count:
        return None
    return suite, int(k)


def env_info(name: str) -> EnvInfo:
    """The :class:`EnvInfo` of ``name``; a ``ValueError`` naming it if unknown.

    Task ``k`` of a suite (``"<suite>/<k>"``, :attr:`EnvInfo.task_count`) is
    resolved on first use: the suite's info, its factory bound to ``task_id=k``.

    Examples:
        >>> info = env_info("libero/libero_object/3")
        >>> info.name, info.task_count, info.official_states
        ('libero/libero_object/3', 0, 50)
    """
    _load_all()
    if name not in _REGISTRY and name not in _TASKS and (task := suite_task(name)) is not None:
        suite = _REGISTRY[task[0]]
        _TASKS[name] = replace(suite, name=name, factory=partial(suite.factory, task_id=task[1]), task_count=0)
    try:
        return _REGISTRY[name] if name in _REGISTRY else _TASKS[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise ValueError(f"unknown env {name!r}; registered envs: {known} (a suite's task k: <suite>/<k>)") from None


def start_kwargs(task: str, seed_states: dict[int, int] | None = None) -> dict:
    """The env keyword arguments that start ``task``'s episodes: official states by seed, else seeded draws.

    Examples:
        >>> start_kwargs("libero/libero_object/0", {500000: 7}), start_kwargs("robosuite/Lift")
        ({'init_state_mode': 'seeded', 'seed_states': {500000: 7}}, {})

    ``{}`` for an env without official states (its seed draws the scene);
    else ``init_state_mode="seeded"`` with ``seed_states`` (episode seed ->
    official state) or, without them, ``init_state_mode="placement"``.
    """
    if not env_info(task).official_states:
        return {}
    if seed_states is None:
        return {"init_state_mode": "placement"}
    return {"init_state_mode": "seeded", "seed_states": dict(seed_states)}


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
