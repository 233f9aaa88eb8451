"""The env runtime that evaluation, test-time training and demonstration collection share.

Three concerns of running an env, whoever drives it:

* **Episode seeding.** :class:`EpisodeSeeds` seeds every episode of an env
  from a schedule ``base, base + 1, ...`` split over the workers of a batched
  env (worker ``w`` of ``W`` plays episodes ``w, w + W, ...``) and writes the
  episode's seed under :data:`SEED_KEY`; :func:`seeded_env` wraps a factory so
  that it pickles into a ``ParallelEnv`` worker. An episode then depends on
  its seed alone, however many workers share the schedule.
* **The physics guard.** :class:`UnstablePhysics` ends an episode whose
  simulation blew up (a non-finite value, a state beyond
  :data:`EXPLODED_STATE`, a MuJoCo bad-state warning) with ``terminated``,
  flags it under :data:`PHYSICS_UNSTABLE_KEY` and zeroes its non-finite
  values, so nothing non-finite reaches the transforms and the model.
  :func:`guard_physics` puts one in front of an env's transforms;
  :class:`GuardedFactory` gives each ``ParallelEnv`` worker its own.
* **Dead workers.** :func:`worker_died` tells TorchRL's report of a dead env
  worker from other errors; :func:`close_env` closes a batched env even then.

Examples:
    >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
    >>> env = guard_physics(seeded_env(ContinuousActionVecMockEnv, 7))
    >>> td = env.rand_step(env.reset())
    >>> int(td["next", "collect", "seed"]), bool(td["next", "physics", "unstable"])
    (7, False)
    >>> close_env(env)
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform

from worldagen_rl.envs.experts import EXPERT_ACTION_KEY, EXPERT_EXECUTED_KEY, make_expert
from worldagen_rl.keys import ACTION_KEY, STATE_KEY, SUCCESS_KEY

__all__ = [
    "EXPLODED_STATE",
    "EpisodeSeeds",
    "GuardedFactory",
    "PHYSICS_UNSTABLE_KEY",
    "SEED_KEY",
    "UNSTABLE_KEY",
    "UnstablePhysics",
    "bad_state_warnings",
    "close_env",
    "guard_physics",
    "seeded_env",
    "worker_died",
]

#: the seed of the worker's current episode, written at reset and after every step.
SEED_KEY = ("collect", "seed")
#: True once MuJoCo has warned about a bad qpos / qvel / qacc in this episode
#: (MuJoCo then resets the simulation by itself, so the state stays finite but is garbage).
UNSTABLE_KEY = ("collect", "unstable")
# mjtWarning values of mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC.
_BAD_STATE_WARNINGS = (4, 5, 6)
#: a state entry beyond this in magnitude is treated like a NaN: the simulation has blown up.
EXPLODED_STATE = 1e6
#: True on the step at which :class:`UnstablePhysics` ended the episode (bool ``[1]``).
PHYSICS_UNSTABLE_KEY = ("physics", "unstable")


def bad_state_warnings(env: EnvBase | None) -> int:
    """MuJoCo's bad qpos / qvel / qacc warning count of an env's simulator (0 without one).

    Reads robosuite's ``env.sim_env.sim.data`` or a gymnasium MuJoCo env's
    ``env.sim_env.unwrapped.data``.
    """
    sim_env = getattr(env, "sim_env", None)
    data = getattr(getattr(sim_env, "sim", None), "data", None)  # robosuite
    if data is None:
        data = getattr(getattr(sim_env, "unwrapped", sim_env), "data", None)  # gymnasium MujocoEnv
    data = getattr(data, "_data", data)  # robosuite wraps mujoco.MjData
    warning = getattr(data, "warning", None)
    if warning is None:
        return 0
    return sum(int(warning[i].number) for i in _BAD_STATE_WARNINGS)


# --------------------------------------------------------------------------
# seeding and the physics guard
# --------------------------------------------------------------------------


class EpisodeSeeds(Transform):
    """Seeds every episode of an env from a schedule and labels it with a scripted expert.

    Meant to run inside each worker of a batched env: worker ``w`` of ``W``
    plays the episodes ``k = w, w + W, w + 2W, ...`` (seed ``base + k``),
    skipping the seeds in ``skip``. Before each reset it calls
    ``base_env.set_seed(base + k)`` and builds a fresh expert with that seed,
    so an episode depends on its seed alone (unlike
    :class:`~worldagen_rl.envs.experts.ExpertAction`, whose expert's randomness
    runs on across episodes: there an episode would depend on the ones its
    worker played before, and a resumed run would differ). It writes :data:`SEED_KEY`
    (int64 ``[1]``), :data:`UNSTABLE_KEY` (bool ``[1]``: MuJoCo warned about a
    bad state since the reset, read from ``base_env.sim_env`` where there is
    one) and, when ``env_name`` is given, the expert's next action under
    :data:`EXPERT_ACTION_KEY` and the action to execute under
    :data:`~worldagen_rl.envs.experts.EXPERT_EXECUTED_KEY` (the same unless the
    expert steers the episode to show a recovery), at reset and after every step.

    Args:
        base: the schedule's first seed.

    Keyword Args:
        offset: this worker's first episode index. Defaults to ``0``.
        stride: distance between this worker's episode indices. Defaults to ``1``.
        skip: seeds never to play (those a previous run already tried). Defaults to ``()``.
        env_name: registry name whose expert (:func:`worldagen_rl.envs.experts.make_expert`)
            labels the steps; ``None`` when the env writes :data:`EXPERT_ACTION_KEY`
            itself. Defaults to ``None``.
        expert_kwargs: more keyword arguments for that expert (e.g. ``missed_grasps``).
            Defaults to ``None``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), EpisodeSeeds(10, offset=1, stride=2, skip=[11]))
        >>> [int(env.reset()["collect", "seed"]) for _ in range(3)]
        [13, 15, 17]
    """

    def __init__(
        self,
        base: int,
        *,
        offset: int = 0,
        stride: int = 1,
        skip: Sequence[int] = (),
        env_name: str | None = None,
        expert_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[SEED_KEY])
        self.expert_kwargs = dict(expert_kwargs or {})
        if stride < 1 or offset < 0:
            raise ValueError(f"EpisodeSeeds: need offset >= 0 and stride >= 1, got {offset} and {stride}")
        self.base, self.offset, self.stride = int(base), int(offset), int(stride)
        self.skip = frozenset(int(s) for s in skip)
        self.env_name = env_name
        self._next_index = self.offset
        self.seed: int | None = None
        self.expert = None
        self._warnings_at_reset = 0

    def _next_seed(self) -> int:
        while True:
            seed = self.base + self._next_index
            self._next_index += self.stride
            if seed not in self.skip:
                return seed

    def _base_env(self) -> EnvBase:
        parent = self.parent
        return parent.base_env if parent is not None else None

    def _reset_env_preprocess(self, tensordict):
        self.seed = self._next_seed()
        self._base_env().set_seed(self.seed)
        return tensordict

    def _mujoco_warnings(self) -> int:
        """MuJoCo's bad-state warning count of the base env's simulator (0 without one)."""
        return bad_state_warnings(self._base_env())

    def _write(self, out: TensorDictBase) -> TensorDictBase:
        out.set(SEED_KEY, torch.tensor([self.seed], dtype=torch.int64))
        out.set(UNSTABLE_KEY, torch.tensor([self._mujoco_warnings() > self._warnings_at_reset]))
        if self.expert is not None:
            sim_env = self._base_env().sim_env
            try:
                action = torch.as_tensor(self.expert.act(sim_env), dtype=torch.float32)
                executed = torch.as_tensor(self.expert.executed, dtype=torch.float32)
            except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                # an expert reading a blown-up simulator; the collector sees the NaN and ends the episode.
                action = executed = torch.full(self._action_shape, float("nan"))
            out.set(EXPERT_ACTION_KEY, action)
            out.set(EXPERT_EXECUTED_KEY, executed)
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._warnings_at_reset = self._mujoco_warnings()
        if self.env_name is not None:
            self.expert = make_expert(self.env_name, seed=self.seed, **self.expert_kwargs)
            self.expert.reset()
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[SEED_KEY] = Unbounded(shape=(1,), dtype=torch.int64, device=observation_spec.device)
        observation_spec[UNSTABLE_KEY] = Categorical(2, shape=(1,), dtype=torch.bool, device=observation_spec.device)
        if self.env_name is not None:
            action_spec = self.parent.full_action_spec[ACTION_KEY]
            self._action_shape = tuple(action_spec.shape)
            observation_spec[EXPERT_ACTION_KEY] = action_spec.clone()
            observation_spec[EXPERT_EXECUTED_KEY] = action_spec.clone()
        return observation_spec


class UnstablePhysics(Transform):
    """Ends an episode whose physics went unstable, and keeps its numbers out of everything downstream.

    After every step, a sub-env is unstable when any floating entry of its
    next step is non-finite, its state exceeds ``1e6`` in magnitude, MuJoCo
    warned of a bad qpos / qvel / qacc since its reset (MuJoCo then resets
    the simulation by itself, so the state stays finite but is garbage), or
    a guard inside its worker process already said so. Such a sub-env's step
    gets ``terminated`` and ``done``, ``success`` false,
    :data:`PHYSICS_UNSTABLE_KEY` true and its non-finite values replaced by
    zeros; the collector then resets it while the other sub-envs go on. Each
    event is also kept in :attr:`events` (``{"env", "step", "reason"}``).

    Put it first in the env's transforms (:func:`guard_physics` does), so
    that the transforms after it never see the bad values. MuJoCo's warnings
    are read where the simulator lives in this process (an unbatched env or
    a ``SerialEnv``'s sub-envs); inside a ``ParallelEnv``, give each worker
    its own guard (:class:`GuardedFactory`): the outer guard honours its flag.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), UnstablePhysics())
        >>> td = env.rand_step(env.reset())
        >>> bool(td["next", "physics", "unstable"]), env.transform.events
        (False, [])
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[PHYSICS_UNSTABLE_KEY])
        self.events: list[dict] = []
        self._warnings_at_reset: list[int] = []
        self._steps: torch.Tensor | None = None

    def _sims(self) -> list[EnvBase | None]:
        """The envs whose simulator this process can read, one per sub-env (``None``: unreadable)."""
        base = self.parent.base_env if self.parent is not None else None
        if isinstance(base, ParallelEnv):
            return [None] * base.batch_size.numel()
        if isinstance(base, SerialEnv):
            # SerialEnv keeps its sub-envs in this process (a private attribute: TorchRL exposes no accessor)
            return [getattr(e, "base_env", e) for e in getattr(base, "_envs", [])] or [None] * base.batch_size.numel()
        return [base]

    def _batch(self, td: TensorDictBase) -> int:
        return td.batch_size.numel() if td.batch_dims else 1

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        count = self._batch(tensordict_reset)
        warnings = [bad_state_warnings(e) for e in self._sims()]
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or not self._warnings_at_reset or self._steps is None:
            self._warnings_at_reset = warnings
            self._steps = torch.zeros(count, dtype=torch.int64)
        else:
            for i in reset.reshape(count, -1).any(-1).nonzero().flatten().tolist():
                self._warnings_at_reset[i] = warnings[i]
                self._steps[i] = 0
        flag = torch.zeros((*tensordict_reset.batch_size, 1), dtype=torch.bool)
        tensordict_reset.set(PHYSICS_UNSTABLE_KEY, flag)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        count = self._batch(next_tensordict)
        # (mask over the sub-envs, reason), in order of precedence; named only when something is wrong
        checks: list[tuple[torch.Tensor, str]] = []
        inner = next_tensordict.get(PHYSICS_UNSTABLE_KEY, None)
        if inner is not None:
            checks.append((inner.reshape(count, -1).any(-1), "unstable physics (reported by the env's own guard)"))
        for key, value in next_tensordict.items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                checks.append((~torch.isfinite(value.reshape(count, -1)).all(-1), f"non-finite {key}"))
        state = next_tensordict.get(STATE_KEY) if STATE_KEY in next_tensordict.keys(True, True) else None
        if state is not None:
            exploded = torch.nan_to_num(state.reshape(count, -1), nan=0.0).abs().amax(-1) > EXPLODED_STATE
            checks.append((exploded, f"{STATE_KEY} (|x| > {EXPLODED_STATE:g})"))
        reasons: list[str | None] = [None] * count
        if checks and bool(torch.stack([mask for mask, _ in checks]).any()):
            for mask, reason in checks:
                for i in mask.nonzero().flatten().tolist():
                    reasons[i] = reasons[i] or reason
        for i, sim in enumerate(self._sims()):
            if sim is not None and i < len(self._warnings_at_reset) and bad_state_warnings(sim) > self._warnings_at_reset[i]:
                reasons[i] = reasons[i] or "MuJoCo warned of a bad qpos/qvel/qacc"
        if self._steps is None or len(self._steps) != count:
            self._steps = torch.zeros(count, dtype=torch.int64)
        self._steps += 1
        bad = torch.tensor([r is not None for r in reasons])
        for i in bad.nonzero().flatten().tolist():
            self.events.append({"env": i, "step": int(self._steps[i]) - 1, "reason": reasons[i]})
        out = next_tensordict
        if bad.any():
            mask = bad.reshape((*next_tensordict.batch_size, 1)) if next_tensordict.batch_dims else bad
            for key, value in list(out.items(True, True)):
                if isinstance(value, torch.Tensor) and value.is_floating_point():
                    out.set(key, torch.nan_to_num(value, nan=0.0, posinf=0.0, neginf=0.0))
            if state is not None:
                out.set(STATE_KEY, out.get(STATE_KEY).clamp(-EXPLODED_STATE, EXPLODED_STATE))
            for key in ("terminated", "done"):
                if key in out.keys():
                    out.set(key, out.get(key) | mask.reshape(out.get(key).shape))
            if SUCCESS_KEY in out.keys():
                out.set(SUCCESS_KEY, out.get(SUCCESS_KEY) & ~mask.reshape(out.get(SUCCESS_KEY).shape))
        out.set(PHYSICS_UNSTABLE_KEY, bad.reshape((*next_tensordict.batch_size, 1)))
        return out

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[PHYSICS_UNSTABLE_KEY] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec


def seeded_env(factory: Callable[[], EnvBase], base: int, *, offset: int = 0, stride: int = 1) -> TransformedEnv:
    """``factory()`` behind :class:`EpisodeSeeds` (no expert): worker ``offset`` of ``stride`` of a seed schedule.

    Module-level so that ``functools.partial(seeded_env, factory, base, offset=w, stride=W)``
    pickles into a ``ParallelEnv`` worker; evaluation gives each worker one, so that episode ``k``
    uses seed ``base + k`` however many workers share the schedule.

    Examples:
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = seeded_env(ContinuousActionVecMockEnv, 100, offset=1, stride=2)
        >>> [int(env.reset()["collect", "seed"]) for _ in range(2)]
        [101, 103]
    """
    # auto_unwrap: one TransformedEnv over the simulator, whose seed EpisodeSeeds sets
    return TransformedEnv(factory(), EpisodeSeeds(base, offset=offset, stride=stride), auto_unwrap=True)


class GuardedFactory:
    """A picklable env factory whose env comes wrapped in :class:`UnstablePhysics`.

    For the workers of a ``ParallelEnv``, whose simulators the main process
    cannot read: ``ParallelEnv(2, [GuardedFactory(partial(make_env, name)) ...])``.

    Args:
        factory: a picklable ``factory() -> EnvBase``.

    Examples:
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> type(GuardedFactory(ContinuousActionVecMockEnv)().transform).__name__
        'UnstablePhysics'
    """

    def __init__(self, factory: Callable[[], EnvBase]) -> None:
        self.factory = factory

    def __call__(self) -> TransformedEnv:
        return TransformedEnv(self.factory(), UnstablePhysics())

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.factory!r})"


def guard_physics(env: EnvBase) -> TransformedEnv:
    """``env`` with an :class:`UnstablePhysics` first among its transforms (added once).

    Returns the same ``TransformedEnv`` when ``env`` is one (the guard is
    inserted in front of its transforms), else a new one around ``env``.

    Examples:
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = guard_physics(guard_physics(ContinuousActionVecMockEnv()))
        >>> type(env.transform).__name__
        'UnstablePhysics'
    """
    if not isinstance(env, TransformedEnv):
        return TransformedEnv(env, UnstablePhysics())
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if not any(isinstance(t, UnstablePhysics) for t in transforms):
        env.insert_transform(0, UnstablePhysics())
    return env


#: how TorchRL words a dead env worker: ParallelEnv's "Cannot proceed, worker N dead." and
#: its process check's "At least one process failed: worker N (exit code C)."
_DEAD_WORKER_MESSAGES = ("dead", "At least one process failed")


def worker_died(err: BaseException) -> bool:
    """Whether ``err`` is how TorchRL reports a dead env worker (one of its messages, or its pipe closing).

    Examples:
        >>> worker_died(RuntimeError("Cannot proceed, worker 1 dead.")), worker_died(RuntimeError("bad shape"))
        (True, False)
    """
    if isinstance(err, (EOFError, BrokenPipeError, ConnectionResetError)):
        return True
    return isinstance(err, RuntimeError) and any(m in str(err) for m in _DEAD_WORKER_MESSAGES)



def close_env(env: EnvBase) -> None:
    """Close a (batched) env, even one with a dead worker (then stop the live ones)."""
    try:
        env.close(raise_if_closed=False)
    except (ValueError, RuntimeError, OSError, EOFError, BrokenPipeError):
        # TorchRL cannot close a ParallelEnv whose worker died; the error that
        # killed the run is the one to report, so stop what is left and go on.
        for process in getattr(env, "_workers", None) or []:
            try:
                if process.is_alive():
                    process.terminate()
                    process.join(timeout=10)
            except ValueError:  # TorchRL's partial close already closed this process object
                continue

