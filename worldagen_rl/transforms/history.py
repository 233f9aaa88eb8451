"""The online side of the trajectory units: a rolling history of the last k units inside a rollout.

``UnitHistory`` is an env transform. At every step it records the new
observation (cameras, state, vector, instruction) and the action just
executed, per env of a batched env, in a ring buffer indexed by the episode
step; it then cuts the current unit and the ``k`` before it with the same
index code as the offline :class:`~worldagen_rl.transforms.units.TrajectoryUnits`
(:func:`~worldagen_rl.transforms.units.gather_units`), and writes them under
``"unit"`` with batch ``[*B, k + 1]``: the current unit last, its action
zeros (it has not been planned yet), ``("unit", "is_pad")`` True for history
slots that the episode has not reached, ``("unit", "step_count")`` the episode
step at which each unit starts (as offline).

The current unit at episode step ``t`` is the unit containing ``t``: the
view changes at unit boundaries (``0, n, n + m, ...``), where the acting
clock re-plans (see :class:`~worldagen_rl.transforms.multistep.UnitChunkExecutor`).
Its observation chunk must exist at the unit's first step, so acting with
``n > 1`` requires ``causal=True`` (DESIGN.md "Decisions").

With ``anchor="current"`` the grid slides instead: at every step the episode
is taken to begin ``r`` steps in (``r = (t - n) mod m``, or ``t`` itself
before step ``n``), so that the current step starts a unit and the units before it are
the ``m``-step stretches that end there. Re-planning at any step then reads a
fresh unit, which is what ``UnitChunkExecutor(replan_interval=...)`` needs;
training sees such grids with ``TrajectoryUnits(random_start=True)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Binary, Composite, NonTensor, Unbounded
from torchrl.envs.transforms import Transform

from worldagen_rl.keys import (
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    CAMERA_KEYS,
    INSTRUCTION_EMBEDDING_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_COUNT_KEY,
    UNIT,
    VECTOR_KEY,
)
from worldagen_rl.transforms.units import (
    check_unit_sizes,
    gather_units,
    observation_indices,
    unit_containing,
    unit_start,
)

__all__ = ["UnitHistory"]

_INSTRUCTION_ID = "instruction_id"


def _unbatched(spec, batch_dims: int):
    """The spec of one element of a batched spec (its feature dimensions only)."""
    return spec[(0,) * batch_dims] if batch_dims else spec.clone()


class UnitHistory(Transform):
    """Keeps the last ``history`` units and the current one, and writes them under ``"unit"``.

    Each env of a batched env (or of a :class:`~torchrl.envs.SerialEnv` /
    :class:`~torchrl.envs.ParallelEnv` wrapped by it) has its own history,
    cleared when that env is reset (the ``"_reset"`` mask); inside the workers
    of a ParallelEnv each worker keeps its own (there, build the ParallelEnv
    with ``use_buffers=False``: torchrl 0.14.1's shared buffers lazily stack
    the units' nested instruction strings, which its ``step_mdp`` cannot
    copy; a UnitHistory around the ParallelEnv needs nothing of the kind).

    Actions are recorded as they reach this transform on their way to the
    env, i.e. in the action space of the transforms outside it: place it after
    :class:`~torchrl.envs.transforms.ActionScaling` so the history holds the
    scaled actions the model predicts.

    Args:
        n (int): observation chunk length (``1 <= n <= m``).
        m (int): action chunk length.
        history (int): k, the number of past units kept besides the current one.
        causal (bool, optional): cut observation chunks by the causal rule
            (required when ``n > 1``). Defaults to ``False``.
        anchor (str, optional): ``"episode"`` (the episode's own unit grid: the
            view changes at unit boundaries) or ``"current"`` (the grid slides so
            that the current step starts a unit). Defaults to ``"episode"``.

    Keyword Args:
        cameras (sequence of str, optional): the cameras to keep (names of
            :data:`~worldagen_rl.keys.CAMERA_KEYS`). Defaults to those in the
            env's observation spec.

    Raises:
        ValueError: ``n > m``, ``history < 0``, or ``n > 1`` without ``causal``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from torchrl.envs.transforms import Compose, RenameTransform
        >>> def make_env(**kwargs):
        ...     return TransformedEnv(
        ...         ContinuousActionVecMockEnv(),
        ...         Compose(
        ...             RenameTransform(["observation"], ["state"]),
        ...             RenameTransform(["state"], [("observation", "state")]),
        ...             UnitHistory(n=1, m=3, history=2, **kwargs),
        ...         ),
        ...     )
        >>> rollout = make_env().rollout(5)
        >>> rollout["unit", "observation", "state"].shape  # [T, k + 1, n, S]
        torch.Size([5, 3, 1, 7])
        >>> rollout["unit", "is_pad"][:, :].tolist()  # units 0, 1, 1, 1, 2
        [[True, True, False], [True, False, False], [True, False, False], [True, False, False], [False, False, False]]
        >>> rollout["unit", "step_count"][:, -1, 0].tolist()  # the current unit's first step
        [0, 1, 1, 1, 4]
        >>> make_env(anchor="current").rollout(5)["unit", "step_count"][:, -1, 0].tolist()  # it starts now
        [0, 1, 2, 3, 4]
    """

    def __init__(
        self,
        n: int,
        m: int,
        history: int,
        causal: bool = False,
        *,
        cameras: Sequence[str] | None = None,
        anchor: str = "episode",
    ) -> None:
        check_unit_sizes(n, m)
        if anchor not in ("episode", "current"):
            raise ValueError(f"UnitHistory: anchor must be 'episode' or 'current', got {anchor!r}.")
        if int(history) != history or history < 0:
            raise ValueError(f"UnitHistory: history={history} must be an integer >= 0.")
        if n > 1 and not causal:
            raise ValueError(
                f"UnitHistory: acting with n={n} > 1 needs causal=True: under Algorithm 1 "
                "the observation chunk of a unit holds frames observed while its own "
                "actions run, which do not exist when the chunk is planned."
            )
        if cameras is not None:
            unknown = [c for c in cameras if c not in CAMERA_KEYS]
            if unknown:
                raise ValueError(f"UnitHistory: unknown cameras {unknown}; known: {list(CAMERA_KEYS)}.")
        super().__init__(in_keys=[], out_keys=[UNIT])
        self.n, self.m, self.history, self.causal = int(n), int(m), int(history), bool(causal)
        self.cameras = None if cameras is None else list(cameras)
        self.anchor = anchor
        # ring capacity: the oldest needed frame is at most (k + 1) m + m - 1 steps back
        self.capacity = (self.history + 2) * self.m
        self._vocab: dict[str, int] = {}
        self._strings: list[str] = []
        self._ring: TensorDict | None = None
        self._t: torch.Tensor | None = None
        self._pending: tuple[torch.Tensor, torch.Tensor | None] | None = None

    # ---------------------------------------------------------------- state

    def _step_keys(self, td: TensorDictBase) -> dict:
        keys = td.keys(True, True)
        cameras = self.cameras
        if cameras is None:
            cameras = [c for c, k in CAMERA_KEYS.items() if k in keys]
        out = {CAMERA_KEYS[c]: None for c in cameras}
        out[STATE_KEY] = None
        for key in (VECTOR_KEY, INSTRUCTION_EMBEDDING_KEY):
            if key in keys:
                out[key] = None
        for key in out:
            if key not in keys:
                raise KeyError(f"UnitHistory: key {key} is missing from the env's data {list(keys)}.")
        return out

    def _instruction_ids(self, td: TensorDictBase, numel: int) -> torch.Tensor | None:
        value = td.get(INSTRUCTION_KEY, None)
        if value is None:
            return None
        if isinstance(value, NonTensorStack):
            strings = value.view(-1).tolist()
        elif isinstance(value, NonTensorData):
            strings = [value.data] * numel
        else:
            strings = [value] * numel if isinstance(value, str) else list(value)
        ids = []
        for s in strings:
            if s not in self._vocab:
                self._vocab[s] = len(self._strings)
                self._strings.append(s)
            ids.append(self._vocab[s])
        return torch.tensor(ids, dtype=torch.long)

    def _allocate(self, td: TensorDictBase, numel: int, action_shape, action_dtype) -> None:
        C = self.capacity
        ring = TensorDict(batch_size=[numel, C], device=td.device)
        for key in self._step_keys(td):
            value = td.get(key).reshape(numel, *td.get(key).shape[td.ndim:])
            ring.set(key, torch.zeros(numel, C, *value.shape[1:], dtype=value.dtype, device=value.device))
        ring.set(ACTION_KEY, torch.zeros(numel, C, *action_shape, dtype=action_dtype, device=td.device))
        ring.set(_INSTRUCTION_ID, torch.full((numel, C), -1, dtype=torch.long, device=td.device))
        self._ring = ring
        self._t = torch.zeros(numel, dtype=torch.long, device=td.device)

    def _record(self, td: TensorDictBase, mask: torch.Tensor) -> None:
        """Writes the observation in ``td`` at each masked env's current step."""
        numel = mask.numel()
        rows = mask.nonzero().squeeze(-1)
        if rows.numel() == 0:
            return
        slots = self._t[rows] % self.capacity
        for key in self._ring.keys(True, True):
            if key in (ACTION_KEY, _INSTRUCTION_ID):
                continue
            value = td.get(key)
            value = value.reshape(numel, *value.shape[td.ndim:])
            self._ring.get(key)[rows, slots] = value[rows].to(self._ring.get(key).dtype)
        ids = self._instruction_ids(td, numel)
        if ids is not None:
            self._ring.get(_INSTRUCTION_ID)[rows, slots] = ids[rows].to(self._t.device)

    # ---------------------------------------------------------------- the view

    def _grid(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(unit_ids [..., k + 1], shift [...])``: the units of the view at episode step ``t``
        (negative where the episode has not reached them) and where their grid starts."""
        shift = torch.zeros_like(t)
        if self.anchor == "current":
            shift = torch.where(t < self.n, t, (t - self.n) % self.m)
        j = unit_containing(t - shift, self.n, self.m)
        return j.unsqueeze(-1) + torch.arange(-self.history, 1, device=j.device), shift

    def read_steps(self, t: torch.Tensor) -> torch.Tensor:
        """The episode steps whose frames the view at episode step ``t`` holds, ``[..., (k + 1) n]``.

        Each unit's observation chunk (the causal rule where set), on the
        episode's grid or, with ``anchor="current"``, on the grid that starts
        at ``t``; ``-1`` for history slots the episode has not reached. A
        policy that reads the view only where it plans reads these frames
        alone (:class:`~worldagen_rl.transforms.multistep.UnitChunkExecutor`
        renders only them).

        Examples:
            >>> UnitHistory(n=1, m=3, history=2).read_steps(torch.tensor([4, 7])).tolist()
            [[0, 1, 4], [1, 4, 7]]
            >>> UnitHistory(n=1, m=3, history=1, anchor="current").read_steps(torch.tensor([5])).tolist()
            [[2, 5]]
        """
        unit_ids, shift = self._grid(t)
        steps = observation_indices(unit_ids.clamp_min(0), self.n, self.m, self.causal) + shift[..., None, None]
        steps = steps.masked_fill((unit_ids < 0).unsqueeze(-1), -1)
        return steps.flatten(-2)

    def _view(self, batch_shape: torch.Size) -> TensorDict:
        k, C = self.history, self.capacity
        unit_ids, shift = self._grid(self._t)
        empty = unit_ids < 0

        def to_position(grid_steps: torch.Tensor) -> torch.Tensor:
            return (grid_steps + shift.view(-1, *([1] * (grid_steps.ndim - 1)))) % C

        content, first_pos = gather_units(
            self._ring,
            unit_ids.clamp_min(0),
            to_position,
            n=self.n,
            m=self.m,
            causal=self.causal,
            cameras=self.cameras,
            targets=False,
        )
        content.set(ACTION_KEY, content.get(ACTION_KEY).clone())
        content.get(ACTION_KEY)[:, -1] = 0  # the current unit's chunk is still to be planned

        def blank(value: torch.Tensor) -> torch.Tensor:
            mask = empty.view(*empty.shape, *([1] * (value.ndim - empty.ndim)))
            return value.masked_fill(mask, 0)

        content = content.apply(blank)
        starts = unit_start(unit_ids, self.n, self.m).clamp_min(0) + shift.unsqueeze(-1)
        content.set(STEP_COUNT_KEY, starts.masked_fill(empty, 0).unsqueeze(-1))
        content.set("is_pad", empty)
        content.set(ACTION_IS_PAD_KEY, content.get(ACTION_IS_PAD_KEY) | empty.unsqueeze(-1))
        if self._strings:
            rows = torch.arange(unit_ids.shape[0], device=unit_ids.device).unsqueeze(-1)
            ids = self._ring.get(_INSTRUCTION_ID)[rows, first_pos].masked_fill(empty, -1)
            table = self._strings + [""]
            strings = [[table[i] for i in row] for row in ids.tolist()]
            content.set(INSTRUCTION_KEY, NonTensorStack.from_list(strings))
        return content.reshape(*batch_shape, k + 1)

    # ---------------------------------------------------------------- transform API

    def _reset_mask(self, tensordict: TensorDictBase | None, numel: int, device) -> torch.Tensor:
        reset_key = "_reset"
        if self.parent is not None and self.parent.reset_keys:
            reset_key = self.parent.reset_keys[0]
        value = None if tensordict is None else tensordict.get(reset_key, None)
        if value is None or self._t is None:
            return torch.ones(numel, dtype=torch.bool, device=device)
        return value.reshape(numel).to(device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict_reset.batch_size
        numel = batch_shape.numel()
        if self._ring is None or self._ring.shape[0] != numel:
            action_spec = self.parent.full_action_spec[ACTION_KEY] if self.parent is not None else None
            if action_spec is None:
                raise RuntimeError("UnitHistory must be attached to an environment.")
            feature = action_spec.shape[len(batch_shape):]
            self._allocate(tensordict_reset, numel, feature, action_spec.dtype)
        mask = self._reset_mask(tensordict, numel, self._t.device)
        self._t = self._t.masked_fill(mask, 0)
        # forget the reset envs' past actions (their observations are overwritten as they come)
        self._ring.get(ACTION_KEY)[mask] = 0
        self._record(tensordict_reset, mask)
        tensordict_reset.set(UNIT, self._view(batch_shape))
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the action as it passes this transform on its way to the env
        action = tensordict.get(ACTION_KEY, None)
        if action is not None:
            self._pending = (action, tensordict.get("_step", None))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._ring is None:
            raise RuntimeError("UnitHistory: step() before reset().")
        batch_shape = next_tensordict.batch_size
        numel = batch_shape.numel()
        if self._pending is not None:
            action, stepped = self._pending
        else:
            action, stepped = tensordict.get(ACTION_KEY), tensordict.get("_step", None)
        self._pending = None
        mask = torch.ones(numel, dtype=torch.bool, device=self._t.device)
        if stepped is not None:
            mask = stepped.reshape(numel).to(mask.device)
        rows = mask.nonzero().squeeze(-1)
        action = action.reshape(numel, *action.shape[len(batch_shape):])
        slots = self._t[rows] % self.capacity
        self._ring.get(ACTION_KEY)[rows, slots] = action[rows].to(self._ring.get(ACTION_KEY).dtype)
        self._t = self._t + mask.long()
        self._record(next_tensordict, mask)
        next_tensordict.set(UNIT, self._view(batch_shape))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "UnitHistory keeps per-episode state and works inside an environment; "
            "to cut units from stored windows use worldagen_rl.transforms.TrajectoryUnits."
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        batch = observation_spec.shape
        shape = (*batch, self.history + 1)
        unit = Composite(shape=shape, device=observation_spec.device)
        keys = observation_spec.keys(True, True)
        cameras = self.cameras
        if cameras is None:
            cameras = [c for c, k in CAMERA_KEYS.items() if k in keys]
        names = {c: CAMERA_KEYS[c] for c in cameras}
        names["state"] = STATE_KEY
        if VECTOR_KEY in keys:
            names["vector"] = VECTOR_KEY
        for name, key in names.items():
            if key not in keys:
                raise KeyError(f"UnitHistory: key {key} is not in the observation spec {list(keys)}.")
            leaf = _unbatched(observation_spec[key], len(batch))
            unit[("observation", name)] = leaf.expand(*shape, self.n, *leaf.shape)
        action_spec = parent.full_action_spec[ACTION_KEY] if parent is not None else None
        if action_spec is not None:
            feature = action_spec.shape[len(batch):]
            unit[ACTION_KEY] = Unbounded(shape=(*shape, self.m, *feature), dtype=action_spec.dtype, device=action_spec.device)
        unit[ACTION_IS_PAD_KEY] = Binary(shape=(*shape, self.m), dtype=torch.bool, device=observation_spec.device)
        unit[STEP_COUNT_KEY] = Unbounded(shape=(*shape, 1), dtype=torch.int64, device=observation_spec.device)
        unit["is_first"] = Binary(shape=shape, dtype=torch.bool, device=observation_spec.device)
        unit["is_pad"] = Binary(shape=shape, dtype=torch.bool, device=observation_spec.device)
        if INSTRUCTION_EMBEDDING_KEY in keys:
            leaf = _unbatched(observation_spec[INSTRUCTION_EMBEDDING_KEY], len(batch))
            unit[INSTRUCTION_EMBEDDING_KEY] = leaf.expand(*shape, *leaf.shape)
        if INSTRUCTION_KEY in keys:
            unit[INSTRUCTION_KEY] = NonTensor(shape=shape, example_data="", device=observation_spec.device)
        observation_spec[UNIT] = unit
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n={self.n}, m={self.m}, history={self.history}, "
            f"causal={self.causal}, anchor={self.anchor!r})"
        )
