"""The expert interface and the registry that maps an env name to its expert.

:class:`ScriptedExpert` is the phase machine every expert is: :meth:`~ScriptedExpert.act`
reads the raw simulator and returns the clean label; :attr:`~ScriptedExpert.executed` is
what to execute instead when the expert steers an episode off its own course to show a
recovery (the missed grasp of :class:`~worldagen_rl.envs.experts.lift.LiftExpert`).

A family module (``experts/lift.py``, ``experts/fetch.py``, ...) decorates each
of its experts with :func:`register_expert`; :func:`make_expert` then finds it by
its ``env_name``. A new family plugs in by being such a module and being imported
by the package's ``__init__`` (which imports every family, so that the registry is
complete as soon as ``worldagen_rl.envs.experts`` is imported).

Examples:
    >>> make_expert("robosuite/Lift", seed=0).action_dim
    7
    >>> "gym/FetchPush" in list_experts()
    True
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from worldagen_rl.envs.registry import suite_task

#: where the expert's clean action is written (by the expert policies,
#: :mod:`worldagen_rl.envs.experts.policies`): the label a behaviour-cloning loss should learn.
EXPERT_ACTION_KEY = ("expert", "action")
#: where the action to execute goes when it differs from the label (an expert
#: steered off its course to show a recovery, :attr:`ScriptedExpert.executed`).
EXPERT_EXECUTED_KEY = ("expert", "executed")


class ScriptedExpert:
    """Base class: a stateful scripted controller for one task.

    Subclasses implement :meth:`_act` (the phase machine) and may extend
    :meth:`_new_episode` (per-episode randomness). Call :meth:`reset` at the
    start of every episode; :meth:`act` also notices a new episode by itself
    when the simulator's clock goes back to zero.

    Args:
        seed: seeds the expert's own randomness (per-episode speed, heights,
            offsets, waiting times); the env is seeded separately.
        randomize: when ``False`` every episode uses the nominal parameters.
            Defaults to ``True``.

    Attributes:
        env_name: the registry name the expert is made for.
        action_dim: size of the returned action.
        phase: name of the current phase (for logging and tests).
        executed: the action to execute for the last :meth:`act` (float32): the
            returned label itself, unless the expert steers the episode off its
            own course to show a recovery
            (:class:`~worldagen_rl.envs.experts.lift.LiftExpert`'s ``missed_grasps``).
        shows_missed_grasps: whether the constructor takes ``missed_grasps`` (the
            share of episodes that begin with a missed grasp and its recovery).

    Examples:
        >>> expert = make_expert("robosuite/Lift", seed=1)
        >>> expert.reset()
        >>> expert.phase
        'approach'
    """

    env_name: str = ""
    action_dim: int = 7
    shows_missed_grasps: ClassVar[bool] = False

    def __init__(self, seed: int = 0, *, randomize: bool = True) -> None:
        self.seed = int(seed)
        self.randomize = bool(randomize)
        self._rng = np.random.default_rng(self.seed)
        self._last_time = math.inf
        self.executed: np.ndarray | None = None
        self.reset()

    # -- public API --------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: draw this episode's parameters, go to the first phase."""
        self.t = 0
        self.phase_t = 0
        self._last_time = math.inf
        self._new_episode()

    def act(self, sim_env) -> np.ndarray:
        """The next action for ``sim_env`` (float32, every entry in [-1, 1])."""
        now = float(self._sim_time(sim_env))
        if now < self._last_time and self.t > 0:
            self.reset()
        self._last_time = now
        action = np.asarray(self._act(sim_env), dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise RuntimeError(
                f"{type(self).__name__} produced an action of shape {action.shape}, "
                f"expected ({self.action_dim},)"
            )
        self.t += 1
        self.phase_t += 1
        label = np.clip(action, -1.0, 1.0).astype(np.float32)
        steer = self._steer(sim_env)
        self.executed = label if steer is None else np.clip(steer, -1.0, 1.0).astype(np.float32)
        return label

    # -- for subclasses ----------------------------------------------------
    def _new_episode(self) -> None:
        self.phase = self._first_phase
        self.gain = self._draw(0.8, 1.2, 1.0)

    _first_phase = "approach"

    def _act(self, sim_env) -> np.ndarray:
        raise NotImplementedError

    def _steer(self, sim_env) -> np.ndarray | None:
        """An action to execute instead of the label this step (``None``: execute the label)."""
        return None

    def _sim_time(self, sim_env) -> float:
        return sim_env.sim.data.time

    def _draw(self, low: float, high: float, nominal: float) -> float:
        return float(self._rng.uniform(low, high)) if self.randomize else float(nominal)

    def _goto(self, phase: str) -> None:
        self.phase = phase
        self.phase_t = 0


# env name -> expert class, filled by the family modules through register_expert
_EXPERTS: dict[str, type[ScriptedExpert]] = {}


def register_expert(cls: type[ScriptedExpert]) -> type[ScriptedExpert]:
    """Class decorator: make ``cls`` the expert :func:`make_expert` builds for ``cls.env_name``.

    Raises:
        ValueError: ``cls`` names no env, or another class already holds its env name.

    Examples:
        >>> @register_expert
        ... class HoldStill(ScriptedExpert):
        ...     env_name = "toy/HoldStill"
        ...     def _act(self, sim_env):
        ...         return np.zeros(self.action_dim)
        >>> make_expert("toy/HoldStill").env_name
        'toy/HoldStill'
        >>> _ = _EXPERTS.pop("toy/HoldStill")  # the doctest's class leaves the registry
    """
    name = cls.env_name
    if not name:
        raise ValueError(f"register_expert: {cls.__qualname__} sets no env_name")
    held = _EXPERTS.get(name)
    # the same class defined again (a reloaded module) replaces its older self
    if held is not None and (held.__module__, held.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"register_expert: {name!r} already has an expert, {held.__module__}.{held.__qualname__}")
    _EXPERTS[name] = cls
    return cls


def _expert_name(env_name: str) -> str:
    """The name an expert is registered under: a suite's task (``libero/libero_object/3``) takes its suite's."""
    if env_name in _EXPERTS:
        return env_name
    task = suite_task(env_name)
    return task[0] if task is not None else env_name


def list_experts() -> list[str]:
    """Env names that have a scripted expert, sorted."""
    return sorted(_EXPERTS)


def takes_missed_grasps(env_name: str) -> bool:
    """Whether ``env_name``'s expert can begin episodes with a missed grasp (``missed_grasps``).

    Examples:
        >>> takes_missed_grasps("robosuite/Lift"), takes_missed_grasps("robosuite/Door")
        (True, False)
    """
    return _EXPERTS.get(_expert_name(env_name), ScriptedExpert).shows_missed_grasps


def make_expert(env_name: str, seed: int = 0, **kwargs) -> ScriptedExpert:
    """The scripted expert for ``env_name`` (a registry name such as ``"robosuite/Lift"``).

    Args:
        env_name: registry name of the env.
        seed: seed of the expert's own randomness. Defaults to ``0``.
        **kwargs: passed to the expert's constructor (e.g. ``randomize=False``).

    Raises:
        ValueError: naming ``env_name`` and the envs that have an expert.

    Examples:
        >>> make_expert("robosuite/Lift", seed=3).env_name
        'robosuite/Lift'
    """
    try:
        cls = _EXPERTS[_expert_name(env_name)]
    except KeyError:
        raise ValueError(
            f"no scripted expert for env {env_name!r}; experts exist for: {', '.join(list_experts())}"
        ) from None
    return cls(seed=seed, **kwargs)
