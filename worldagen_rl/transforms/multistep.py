"""The acting clock: unit 0 executes n actions, every later unit m (or ``replan_interval``).

TorchRL's :class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper`
executes an action chunk one env step at a time and re-plans on ``"is_init"``
or after a fixed number of steps. WorldAgen's first chunk (unit 0) is
shorter than the others (``n`` actions, padded to ``m``), so
:class:`UnitChunkExecutor` re-plans after ``n`` steps for the first chunk of
an episode and after ``m`` for every later one. The env clock is unchanged:
one action per env step.

With ``replan_interval=r < m`` it re-plans every ``r`` steps (receding
horizon). Re-planning inside a unit of the episode's own grid would read the
same unit again, so this goes with ``UnitHistory(anchor="current")``, whose
grid slides so that every step starts a unit (and a model trained with
``TrajectoryUnits(random_start=True)``). ``temporal_ensemble=k`` re-plans at
every step and executes, for each step, the average of every chunk's
prediction for it, weighted ``exp(-k i)`` from the oldest (``i = 0``) to the
newest, as ACT does (Zhao et al., 2023); TorchRL has no such executor.

Rendering only what is read: given the :class:`~worldagen_rl.transforms.history.UnitHistory`
its actor reads (``reads=``), the executor writes
:data:`~worldagen_rl.keys.RENDER_KEY` beside each action, True exactly where
the observation that step returns will be read: by the history's view at a
step where the actor plans (the frames it holds, which the actor's cache and
world step read too), or as a unit of the episode's own grid (what a
teacher-forced world-model error cuts from kept rollouts; with the default
clock these are the same frames). The env skips its camera render elsewhere
(:mod:`worldagen_rl.envs.render`): with ``n = 1`` and ``m`` steps a unit, one
step in ``m`` renders; with ``replan_interval=1`` or a temporal ensemble, every step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from worldagen_rl.keys import RENDER_KEY
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.units import check_unit_sizes, observation_indices

__all__ = ["UnitChunkExecutor"]


def _replace_last(key: NestedKey, new: str) -> NestedKey:
    return new if isinstance(key, str) else (*key[:-1], new)


class UnitChunkExecutor(MultiStepActorWrapper):
    """Executes the actor's ``m``-step chunks on WorldAgen's unit clock.

    The wrapped actor writes a chunk ``[*B, m, A]`` (by default under
    ``("vla_action", "chunk")``). It is queried when an episode starts
    (``"is_init"``, from :class:`~torchrl.envs.transforms.InitTracker`), then
    after ``n`` executed actions (the end of unit 0), then every ``m``; in
    between, the cached chunk is replayed one action per step. Each env of a
    batch keeps its own clock. The index of the chunk being executed (0 for
    unit 0) is kept under ``"chunk_index"`` beside ``"counter"``. An actor with
    a world step (:class:`~worldagen_rl.models.actor.WorldAgenActor`) writes the
    live error of its last prediction when it plans; the executor carries it
    into the step under ``("world", "error")`` (NaN on the steps where it did
    not plan), so that a rollout holds the error of every unit. An unbatched
    env's step (``env.rollout(T, executor)`` on a plain env) is played as a
    batch of one: the actor always reads ``[B, units]``.

    Args:
        actor (TensorDictModuleBase): the policy writing the chunk.
        n (int): observation chunk length, the length of unit 0's chunk.
        m (int): action chunk length, the actor's chunk length.

    Keyword Args:
        replan_interval (int, optional): re-plan after this many actions of a
            chunk (``1 <= r <= m``; unit 0's chunk after ``min(n, r)``).
            Defaults to ``None`` (``m``: open loop over each chunk).
        temporal_ensemble (float, optional): ACT's weight ``k >= 0``: re-plan
            every step and execute the weighted average of the chunks'
            predictions for the step (a chunk of unit 0 predicts only its first
            ``n``). Needs ``replan_interval`` ``None`` or 1. Defaults to ``None``.
        binary_dims (sequence of int): action dimensions that are a sign
            (the gripper, +1 / -1): their ensembled average is thresholded
            back to +1 / -1. Defaults to ``(-1,)``.
        reads (UnitHistory, optional): the history the actor reads: write
            :data:`~worldagen_rl.keys.RENDER_KEY` (bool ``[*B, 1]``) at each
            step, whether the observation it returns will be read (or later,
            :meth:`set_reads`). Defaults to ``None`` (no flag: every step renders).
        action_keys, chunk_keys, init_key: as in
            :class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> def plan(step):  # a chunk whose entries say when they were planned
        ...     return step.float().unsqueeze(-2).expand(*step.shape[:-1], 3, 1).clone()
        >>> actor = TensorDictModule(plan, in_keys=["step"], out_keys=[("vla_action", "chunk")])
        >>> policy = UnitChunkExecutor(actor, n=1, m=3)
        >>> td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        >>> planned_at = []
        >>> for t in range(7):
        ...     td["step"] = torch.tensor([[t]])
        ...     td = policy(td)
        ...     planned_at.append(int(td["action"]))
        ...     td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        >>> planned_at  # re-planned at steps 0, 1, 4 (unit boundaries), 7, ...
        [0, 1, 1, 1, 4, 4, 4]
        >>> policy = UnitChunkExecutor(actor, n=1, m=3, temporal_ensemble=0.0, binary_dims=())
        >>> td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        >>> executed = []
        >>> for t in range(5):
        ...     td["step"] = torch.tensor([[t]])
        ...     td = policy(td)
        ...     executed.append(round(float(td["action"]), 2))
        ...     td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        >>> executed  # the mean over the chunks planned at t - 2, t - 1, t (unit 0's only for step 0)
        [0.0, 1.0, 1.5, 2.0, 3.0]
        >>> from worldagen_rl.transforms.history import UnitHistory
        >>> policy = UnitChunkExecutor(actor, n=1, m=3, reads=UnitHistory(n=1, m=3, history=2))
        >>> td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        >>> read = []
        >>> for t in range(7):
        ...     td["step"] = torch.tensor([[t]])
        ...     td = policy(td)
        ...     read.append(int(td["render"]))  # will the observation of step t + 1 be read?
        ...     td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        >>> read  # the frames of steps 1, 4, 7: where the next plans read
        [1, 0, 0, 1, 0, 0, 1]
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        n: int,
        m: int,
        *,
        replan_interval: int | None = None,
        temporal_ensemble: float | None = None,
        binary_dims: tuple[int, ...] = (-1,),
        action_keys: list[NestedKey] | None = None,
        chunk_keys: list[NestedKey] | None = None,
        init_key: NestedKey | None = None,
        reads: UnitHistory | None = None,
    ) -> None:
        check_unit_sizes(n, m)
        if replan_interval is not None and not (1 <= int(replan_interval) <= m and int(replan_interval) == replan_interval):
            raise ValueError(f"UnitChunkExecutor: replan_interval={replan_interval} must be an integer in [1, m={m}].")
        if temporal_ensemble is not None:
            if temporal_ensemble < 0:
                raise ValueError(f"UnitChunkExecutor: temporal_ensemble={temporal_ensemble} must be >= 0.")
            if replan_interval not in (None, 1):
                raise ValueError(
                    f"UnitChunkExecutor: temporal_ensemble re-plans every step; replan_interval={replan_interval} "
                    "must be None or 1."
                )
            replan_interval = 1
        super().__init__(
            actor,
            n_steps=m,
            action_keys=action_keys,
            chunk_keys=chunk_keys,
            init_key=init_key,
        )
        self.n, self.m = int(n), int(m)
        self.interval = int(replan_interval) if replan_interval is not None else self.m
        self.temporal_ensemble = None if temporal_ensemble is None else float(temporal_ensemble)
        self.binary_dims = tuple(binary_dims)
        self._chunks: torch.Tensor | None = None  # [B, m (age), m, A]: the chunk planned `age` steps ago
        self._valid: torch.Tensor | None = None  # [B, m (age), m]
        self.set_reads(reads)

    @property
    def chunk_index_key(self) -> NestedKey:
        """Where the index of the chunk being executed is kept (0 for unit 0)."""
        return _replace_last(self.init_key, "chunk_index")

    @property
    def reads(self) -> UnitHistory | None:
        """The history the actor reads (``None``: no render flag is written); set with :meth:`set_reads`."""
        return self._reads

    def set_reads(self, history: UnitHistory | None) -> UnitChunkExecutor:
        """Writes :data:`~worldagen_rl.keys.RENDER_KEY` from now on, for the frames ``history`` holds
        where the actor plans (``None``: stop writing it). Returns the executor."""
        if history is not None and not isinstance(history, UnitHistory):
            raise TypeError(f"UnitChunkExecutor.set_reads: a UnitHistory or None, got {type(history).__name__}")
        if history is not None and (history.n, history.m) != (self.n, self.m):
            raise ValueError(f"UnitChunkExecutor(n={self.n}, m={self.m}): reads a history of other units "
                             f"(n={history.n}, m={history.m})")
        # the env's transform, not a part of this module (no submodule: not in its state, not moved with it)
        object.__setattr__(self, "_reads", history)
        self._read = None  # [S] bool: whether the frame of episode step s is read
        return self

    @property
    def out_keys(self):
        return [*super().out_keys, self.chunk_index_key, *self._passed_keys(),
                *([RENDER_KEY] if self._reads is not None else [])]

    def _read_table(self, size: int) -> torch.Tensor:
        """``[>= size]`` bool: whether the frame of each episode step is read (see the module's docstring)."""
        if self._read is None or self._read.numel() < size:
            size = max(size, 2 * self._read.numel() if self._read is not None else 256)
            # a plan reads frames at most `capacity` steps back: the plans up to there decide every step < size
            span = size + self._reads.capacity
            first = min(self.n, self.interval)
            plans = torch.cat([torch.zeros(1, dtype=torch.long), torch.arange(first, span, self.interval)])
            grid = observation_indices(torch.arange(span), self.n, self.m, self._reads.causal)
            steps = torch.cat([self._reads.read_steps(plans).flatten(), grid.flatten()])
            read = torch.zeros(size, dtype=torch.bool)
            read[steps[(steps >= 0) & (steps < size)]] = True
            self._read = read
        return self._read

    def _write_render(self, tensordict: TensorDictBase) -> None:
        """Writes whether the observation each row's step returns (that of step t + 1) will be read."""
        counter = tensordict.get(self.counter_key).long()  # actions of the current chunk run, this one included
        chunk_index = tensordict.get(self.chunk_index_key)
        start = torch.where(chunk_index == 0, 0, min(self.n, self.interval) + (chunk_index - 1) * self.interval)
        following = start + counter  # t + 1
        read = self._read_table(int(following.max()) + 1).to(following.device)
        tensordict.set(RENDER_KEY, read[following].reshape(*tensordict.shape, 1))

    def _passed_keys(self) -> list:
        """The actor's per-row outputs besides its chunk that each step carries (the world step's live error)."""
        from worldagen_rl.models.actor import WORLD_ERROR_KEY

        return [WORLD_ERROR_KEY] if WORLD_ERROR_KEY in getattr(self.actor, "out_keys", ()) else []

    def _init(self, tensordict: TensorDictBase) -> None:
        is_init = tensordict.get(self.init_key, default=None)
        if is_init is None:
            raise KeyError(
                f"UnitChunkExecutor: no {self.init_key!r} entry; add torchrl's InitTracker to the env."
            )
        counter = tensordict.get(self.counter_key, None)
        chunk_index = tensordict.get(self.chunk_index_key, None)
        if counter is None or chunk_index is None:
            if not is_init.all():
                raise self._NO_INIT_ERR
            counter = torch.zeros_like(is_init, dtype=torch.int32)
            chunk_index = torch.zeros_like(is_init, dtype=torch.long)
        length = torch.where(chunk_index == 0, min(self.n, self.interval), self.interval)
        finished = counter >= length
        replan = is_init | finished
        chunk_index = torch.where(is_init, torch.zeros_like(chunk_index), chunk_index + finished.long())
        # the parent re-queries the actor where the init entry is True: hand it the replan mask
        proxy = tensordict.clone(False)
        proxy.set(self.init_key, replan)
        proxy.set(self.counter_key, counter)
        passed = self._passed_keys()
        outputs = []
        hook = self.actor.register_forward_hook(lambda module, args, out: outputs.append(out)) if passed else None
        try:
            super()._init(proxy)
        finally:
            if hook is not None:
                hook.remove()
        tensordict.update(proxy.exclude(self.init_key))
        tensordict.set(self.chunk_index_key, chunk_index)
        for key in passed:  # the planning rows' value, NaN on the others
            rows = replan.reshape(tensordict.shape)
            value = torch.full(tensordict.shape, float("nan"), device=replan.device)
            if outputs and outputs[-1].get(key, None) is not None:
                value[rows] = outputs[-1].get(key).reshape(-1).to(value)
            tensordict.set(key, value)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not tensordict.batch_dims:
            # an unbatched env: its unit history [units] would read as a batch of units
            return tensordict.update(self.forward(tensordict.unsqueeze(0)).squeeze(0))
        tensordict = super().forward(tensordict)
        if self.temporal_ensemble is not None:
            self._ensemble(tensordict)
        if self._reads is not None:
            self._write_render(tensordict)
        return tensordict

    def _ensemble(self, tensordict: TensorDictBase) -> None:
        """Replaces each action by the weighted mean of every live chunk's prediction for this step."""
        for action_key, cache_key in self._actor_keys_map.items():
            chunk = tensordict.get(cache_key)  # [*B, m, A], planned at this step
            batch = chunk.shape[:-2]
            flat = chunk.reshape(-1, self.m, chunk.shape[-1])
            rows = flat.shape[0]
            is_init = tensordict.get(self.init_key).reshape(rows)
            if self._chunks is None or self._chunks.shape[0] != rows or self._chunks.shape[-1] != flat.shape[-1]:
                self._chunks = flat.new_zeros(rows, self.m, self.m, flat.shape[-1])
                self._valid = torch.zeros(rows, self.m, self.m, dtype=torch.bool, device=flat.device)
            self._valid[is_init] = False
            self._chunks = torch.roll(self._chunks, 1, dims=1)
            self._valid = torch.roll(self._valid, 1, dims=1)
            self._chunks[:, 0] = flat
            first = tensordict.get(self.chunk_index_key).reshape(rows) == 0
            self._valid[:, 0] = True
            self._valid[first, 0, self.n:] = False  # unit 0's chunk plans only n actions
            age = torch.arange(self.m, device=flat.device)
            # the prediction for this step of the chunk planned `age` steps ago is its row `age`
            preds = self._chunks[:, age, age]  # [B, m (age), A]
            valid = self._valid[:, age, age]  # [B, m]
            # ACT: w = exp(-k i), i = 0 for the oldest live prediction
            older = (valid.flip(1).long().cumsum(1) - 1).flip(1)  # i: the live predictions older than this one
            weight = torch.exp(-self.temporal_ensemble * older.to(flat.dtype)) * valid
            action = (weight.unsqueeze(-1) * preds).sum(1) / weight.sum(1, keepdim=True)
            for dim in self.binary_dims:
                action[:, dim] = torch.where(action[:, dim] > 0, 1.0, -1.0).to(action.dtype)
            tensordict.set(action_key, action.reshape(*batch, -1))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n={self.n}, m={self.m}, replan_interval={self.interval}, "
            f"temporal_ensemble={self.temporal_ensemble}, actor={self.actor})"
        )
