r"""Trajectory units: Algorithm 1 of the paper, as index arithmetic and a TorchRL transform.

Units are defined over a whole episode. With observation chunk length ``n``
and action chunk length ``m`` (``1 <= n <= m``), unit ``j`` of an episode
starts at step ``s_j`` and lasts ``len_j`` steps::

    s_0 = 0,                 len_0 = n
    s_j = n + (j - 1) m,     len_j = m        (j >= 1)

    step   0 .. n-1 | n .. n+m-1 | n+m .. n+2m-1 | ...
    unit       0    |     1      |       2       | ...

* ``O_j`` and ``S_j`` (Algorithm 1, the default): the ``n`` steps
  ``s_j + floor(k len_j / n)``, ``k = 0..n-1`` (``UniformSubsample``; unit 0
  takes ``0..n-1``).
* ``O_j`` and ``S_j`` under ``causal=True`` (DESIGN.md "Decisions"): the ``n``
  steps spaced uniformly over the ``m`` steps that end at the chunk's first
  step, ``s_j - floor((n-1-k) m / n)``, clamped at 0 (unit 0: ``o_0``
  repeated). No frame is after ``s_j``, so the unit can be built when its
  chunk is planned. For ``n = 1`` both rules give ``o_{s_j}``.
* ``A_j``: ``a_{s_j} .. a_{s_j + len_j - 1}``, padded to ``m`` (unit 0 has
  ``n`` real actions) with ``action_is_pad`` True on the padding.
* the world-model target of unit ``j``: the observation chunk of unit
  ``j + 1`` under the same rule.
* the instruction of unit ``j``: the one at step ``s_j`` (instructions may
  change inside an episode, e.g. chained tasks).

The index functions below are shared by the offline transform
(:class:`TrajectoryUnits`, on stored windows) and the online one
(:class:`~worldagen_rl.transforms.history.UnitHistory`, inside a rollout), so
both build units with the same code.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform

from worldagen_rl.keys import (
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    CAMERA_KEYS,
    EPISODE_KEY,
    EXECUTED_ACTION_KEY,
    INSTRUCTION_EMBEDDING_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_COUNT_KEY,
    UNIT,
    VECTOR_KEY,
)

__all__ = [
    "TrajectoryUnits",
    "action_indices",
    "check_unit_sizes",
    "first_unit_at_or_after",
    "gather_units",
    "observation_indices",
    "target_indices",
    "unit_containing",
    "unit_length",
    "unit_start",
    "window_length",
]


# --------------------------------------------------------------------------
# index arithmetic (episode steps), shared by the offline and online sides
# --------------------------------------------------------------------------


def check_unit_sizes(n: int, m: int, num_units: int | None = None) -> None:
    """Raises a ``ValueError`` naming the numbers unless ``1 <= n <= m`` and ``num_units >= 1``.

    Examples:
        >>> check_unit_sizes(1, 5, 3)
        >>> check_unit_sizes(6, 5)
        Traceback (most recent call last):
        ...
        ValueError: observation chunk length n=6 must not exceed the action chunk length m=5.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"observation chunk length n={n} must be an integer >= 1.")
    if int(m) != m or m < 1:
        raise ValueError(f"action chunk length m={m} must be an integer >= 1.")
    if n > m:
        raise ValueError(
            f"observation chunk length n={n} must not exceed the action chunk length m={m}."
        )
    if num_units is not None and (int(num_units) != num_units or num_units < 1):
        raise ValueError(f"number of units N={num_units} must be an integer >= 1.")


def unit_start(j: torch.Tensor, n: int, m: int) -> torch.Tensor:
    """The episode step at which unit ``j`` starts: 0 for unit 0, ``n + (j-1) m`` after.

    Examples:
        >>> unit_start(torch.arange(4), n=2, m=3)
        tensor([0, 2, 5, 8])
    """
    return torch.where(j == 0, torch.zeros_like(j), n + (j - 1) * m)


def unit_length(j: torch.Tensor, n: int, m: int) -> torch.Tensor:
    """The number of steps (and real actions) of unit ``j``: ``n`` for unit 0, ``m`` after.

    Examples:
        >>> unit_length(torch.arange(3), n=2, m=3)
        tensor([2, 3, 3])
    """
    return torch.where(j == 0, torch.full_like(j, n), torch.full_like(j, m))


def unit_containing(t: torch.Tensor, n: int, m: int) -> torch.Tensor:
    """The unit that episode step ``t`` belongs to.

    Examples:
        >>> unit_containing(torch.arange(9), n=2, m=3)
        tensor([0, 0, 1, 1, 1, 2, 2, 2, 3])
    """
    return torch.where(t < n, torch.zeros_like(t), 1 + torch.div(t - n, m, rounding_mode="floor"))


def first_unit_at_or_after(t: torch.Tensor, n: int, m: int) -> torch.Tensor:
    """The first unit that starts at episode step ``t`` or later.

    Examples:
        >>> first_unit_at_or_after(torch.arange(7), n=2, m=3)
        tensor([0, 1, 1, 2, 2, 2, 3])
    """
    later = 1 + torch.div((t - n).clamp_min(0) + m - 1, m, rounding_mode="floor")
    return torch.where(t <= 0, torch.zeros_like(t), later)


def _causal_lookback(n: int, m: int) -> int:
    # how far before its chunk's first step a causal observation chunk reaches
    return ((n - 1) * m) // n


def observation_indices(
    j: torch.Tensor, n: int, m: int, causal: bool = False
) -> torch.Tensor:
    """Episode steps of the observation (and state) chunk ``O_j``, shape ``[*j.shape, n]``.

    Args:
        j (torch.Tensor): integer unit indices (any shape).
        n (int): observation chunk length.
        m (int): action chunk length.
        causal (bool, optional): the causal rule (frames up to the chunk's
            first step) instead of Algorithm 1. Defaults to ``False``.

    Examples:
        >>> observation_indices(torch.arange(3), n=2, m=4)
        tensor([[0, 1],
                [2, 4],
                [6, 8]])
        >>> observation_indices(torch.arange(3), n=2, m=4, causal=True)
        tensor([[0, 0],
                [0, 2],
                [4, 6]])
    """
    k = torch.arange(n, device=j.device)
    start = unit_start(j, n, m).unsqueeze(-1)
    if causal:
        back = torch.div((n - 1 - k) * m, n, rounding_mode="floor")
        return (start - back).clamp_min(0)
    length = unit_length(j, n, m).unsqueeze(-1)
    return start + torch.div(k * length, n, rounding_mode="floor")


def target_indices(j: torch.Tensor, n: int, m: int, causal: bool = False) -> torch.Tensor:
    """Episode steps of the world-model target of unit ``j``: the observation chunk of unit ``j + 1``.

    Examples:
        >>> target_indices(torch.arange(3), n=1, m=5)
        tensor([[ 1],
                [ 6],
                [11]])
    """
    return observation_indices(j + 1, n, m, causal)


def action_indices(j: torch.Tensor, n: int, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode steps of the action chunk ``A_j`` padded to ``m``, and its padding mask.

    Returns:
        ``(steps, is_pad)``, both of shape ``[*j.shape, m]``; ``is_pad`` is
        True on the padding of unit 0 (whose chunk has ``n`` actions).

    Examples:
        >>> steps, is_pad = action_indices(torch.arange(2), n=2, m=3)
        >>> steps
        tensor([[0, 1, 2],
                [2, 3, 4]])
        >>> is_pad
        tensor([[False, False,  True],
                [False, False, False]])
    """
    r = torch.arange(m, device=j.device)
    steps = unit_start(j, n, m).unsqueeze(-1) + r
    is_pad = r >= unit_length(j, n, m).unsqueeze(-1)
    return steps, is_pad


def window_length(
    n: int, m: int, num_units: int, causal: bool = False, aligned: bool = True
) -> int:
    """The window length (sampler slice length) from which ``num_units`` units can always be cut.

    Args:
        n (int): observation chunk length.
        m (int): action chunk length.
        num_units (int): N, the number of units per window.
        causal (bool, optional): the causal rule. Defaults to ``False``.
        aligned (bool, optional): if ``True`` the window may start at any
            episode step and the units start at the first unit boundary at or
            after it (windows carrying ``"step_count"``); if ``False`` the
            window starts at the episode's step 0 (Algorithm 1's ``T = n + N m``).
            Defaults to ``True``.

    Examples:
        >>> window_length(1, 5, 3, aligned=False)
        16
        >>> window_length(1, 5, 3)
        20
    """
    check_unit_sizes(n, m, num_units)
    if not aligned:
        return n + num_units * m
    # the first usable boundary is at most m - 1 steps after the window start
    # (plus the causal look-back), and the last target ends at most
    # floor((n - 1) m / n) steps after the start of unit j + N
    return (num_units + 1) * m + _causal_lookback(n, m)


# --------------------------------------------------------------------------
# gathering
# --------------------------------------------------------------------------


def _flat_gather(value: torch.Tensor, flat: torch.Tensor, out_shape: Sequence[int]) -> torch.Tensor:
    # value: [B, L, *F]; flat: integer positions into B * L; one row per step
    feat = value.shape[2:]
    rows = value.reshape(value.shape[0] * value.shape[1], -1)
    return rows.index_select(0, flat.reshape(-1)).reshape(*out_shape, *feat)


def gather_units(
    steps: TensorDictBase,
    unit_ids: torch.Tensor,
    to_position: Callable[[torch.Tensor], torch.Tensor],
    *,
    n: int,
    m: int,
    causal: bool = False,
    cameras: Sequence[str] | None = None,
    targets: bool = True,
) -> tuple[TensorDict, torch.Tensor]:
    """Cuts units out of step-level data ``[B, L]`` with gather indices (no loop over units).

    Args:
        steps (TensorDictBase): step-level data of batch size ``[B, L]``: a
            window (offline) or a ring buffer (online).
        unit_ids (torch.Tensor): ``[B, N]`` episode unit indices to build.
        to_position (callable): maps episode steps ``[B, N, k]`` to positions
            along ``steps``' second dimension.

    Keyword Args:
        n (int): observation chunk length.
        m (int): action chunk length.
        causal (bool, optional): the causal rule. Defaults to ``False``.
        cameras (sequence of str, optional): camera names (keys of
            :data:`~worldagen_rl.keys.CAMERA_KEYS`). Defaults to every camera
            present in ``steps``.
        targets (bool, optional): also gather the world-model targets.
            Defaults to ``True``.

    Returns:
        ``(units, first_positions)``: the content of ``"unit"`` (batch
        ``[B, N]``: observations, state, vector, action (and
        ``executed_action`` where the steps have it), ``action_is_pad``,
        ``is_first``, targets, instruction embedding; the instruction string is
        left to the caller) and the ``[B, N]`` positions of each unit's first
        step in ``steps``.

    Examples:
        >>> steps = TensorDict(
        ...     {("observation", "state"): torch.arange(8.).view(1, 8, 1),
        ...      "action": torch.arange(8.).view(1, 8, 1)},
        ...     batch_size=[1, 8],
        ... )
        >>> units, _ = gather_units(steps, torch.tensor([[0, 1]]), lambda t: t, n=1, m=3)
        >>> units["observation", "state"].flatten().tolist()
        [0.0, 1.0]
        >>> units["action"].squeeze(-1).tolist()
        [[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]]
    """
    B, N = unit_ids.shape
    L = steps.shape[1]
    row = (torch.arange(B, device=unit_ids.device) * L).view(B, 1, 1)
    obs_pos = to_position(observation_indices(unit_ids, n, m, causal))
    act_steps, act_pad = action_indices(unit_ids, n, m)
    act_pos = to_position(act_steps)
    first_pos = to_position(unit_start(unit_ids, n, m).unsqueeze(-1))
    obs_flat, act_flat, first_flat = row + obs_pos, row + act_pos, row + first_pos

    out = TensorDict(batch_size=[B, N], device=steps.device)
    if cameras is None:
        cameras = [c for c, k in CAMERA_KEYS.items() if k in steps.keys(True, True)]
    obs_keys = {c: CAMERA_KEYS[c] for c in cameras}
    obs_keys["state"] = STATE_KEY
    if VECTOR_KEY in steps.keys(True, True):
        obs_keys["vector"] = VECTOR_KEY
    for name, key in obs_keys.items():
        value = steps.get(key, None)
        if value is None:
            raise KeyError(f"gather_units: step-level key {key} is missing from {list(steps.keys(True, True))}.")
        out.set(("observation", name), _flat_gather(value, obs_flat, (B, N, n)))

    # the executed actions, where the steps have them, are cut like the labels (what the A slots read)
    for key in [ACTION_KEY] + ([EXECUTED_ACTION_KEY] if EXECUTED_ACTION_KEY in steps.keys() else []):
        out.set(key, _flat_gather(steps.get(key), act_flat, (B, N, m)).masked_fill(act_pad.unsqueeze(-1), 0))
    out.set(ACTION_IS_PAD_KEY, act_pad)
    out.set("is_first", unit_ids == 0)
    out.set("is_pad", torch.zeros(B, N, dtype=torch.bool, device=unit_ids.device))

    if targets:
        tgt_flat = row + to_position(target_indices(unit_ids, n, m, causal))
        for name, key in obs_keys.items():
            if name == "state":
                continue
            out.set(("target", name), _flat_gather(steps.get(key), tgt_flat, (B, N, n)))
        out.set("target_is_pad", torch.zeros(B, N, dtype=torch.bool, device=unit_ids.device))

    embedding = steps.get(INSTRUCTION_EMBEDDING_KEY, None)
    if embedding is not None:
        out.set(INSTRUCTION_EMBEDDING_KEY, _flat_gather(embedding, first_flat, (B, N, 1)).squeeze(2))
    return out, first_pos.squeeze(-1)


def _direct(row) -> bool:
    # a row of a [B, L] stack: one string for the row, or a flat stack of strings
    if isinstance(row, NonTensorData):
        return True
    return (
        isinstance(row, NonTensorStack)
        and row.stack_dim == 0
        and isinstance(row.tensordicts[0], NonTensorData)
        and row.tensordicts[0].batch_size == ()
    )


def _gather_strings(strings, positions: torch.Tensor):
    """Picks strings ``[B, L]`` (NonTensorData or NonTensorStack) at ``positions`` ``[B, N]``."""
    B, N = positions.shape
    if isinstance(strings, NonTensorData) or not isinstance(strings, NonTensorStack):
        data = strings.data if isinstance(strings, NonTensorData) else strings
        return NonTensorData(data=data, batch_size=[B, N])
    rows = strings.tensordicts
    if strings.stack_dim == 0 and len(rows) == B and all(_direct(r) for r in rows):
        # reading the leaves directly costs ~1 us per unit; tolist() of the whole
        # [B, L] stack costs ~10 us per step
        picked = [
            [row.data if isinstance(row, NonTensorData) else row.tensordicts[p].data for p in pr]
            for row, pr in zip(rows, positions.tolist())
        ]
    else:
        table = np.asarray(strings.tolist(), dtype=object)
        picked = table[np.arange(B)[:, None], positions.cpu().numpy()].tolist()
    first = picked[0][0]
    if all(x == first for row in picked for x in row):
        return NonTensorData(data=first, batch_size=[B, N])
    return NonTensorStack.from_list(picked)


# --------------------------------------------------------------------------
# the offline transform
# --------------------------------------------------------------------------


class TrajectoryUnits(Transform):
    """Turns windows of steps ``[B, L]`` into ``N`` trajectory units ``[B, N]`` under ``"unit"``.

    Algorithm 1 of the paper (see the module docstring for the exact index
    sets). Without a ``"step_count"`` entry the window's first step is the
    episode's step 0 and the window must hold ``T = n + N m`` steps. With
    ``"step_count"`` (windows sampled at random starts, e.g. by a
    :class:`~torchrl.data.replay_buffers.SliceSampler`), units follow the
    episode's own unit grid: each row takes the ``N`` consecutive units that
    start at the first unit boundary at or after its first step, so a window
    of :func:`window_length` steps always suffices (rows of a batch may start
    at different units). With uniformly random window starts, a window
    begins at episode unit 0 from one start (step 0), at unit 1 from ``n``
    starts and at any later unit from ``m``: the first units of an episode are
    drawn less often than the others.

    With ``random_start=True`` (windows with ``"step_count"`` only), each row
    takes its episode to begin at a random step ``p`` in ``[0, m)``, drawn
    from torch's global generator: the unit grid shifts by ``p`` and the
    steps before ``p`` are not read, so every step of an episode can start a
    unit instead of one in ``m``. It is the offline side of acting on a
    sliding unit clock (``UnitHistory(anchor="current")``, which re-anchors
    the grid so the current step starts a unit).
    The window length :func:`window_length` gives still suffices.

    Steps whose ``"step_count"`` (or ``"episode"``) does not continue the
    window's first step (a window spanning two episodes) pad what they touch:
    ``action_is_pad`` for actions, ``target_is_pad`` for targets, ``is_pad``
    for the unit's observations.

    The output is a new TensorDict with the window's batch ``[B]`` (the time
    dimension dropped) holding ``"unit"`` of batch ``[B, N]`` (the layout of
    :mod:`worldagen_rl.keys`, plus ``("unit", "step_count")``, the episode step
    of each unit's first step, when the window has ``"step_count"``) and the
    window's ``"episode"`` ``[B]``. Keeping the root at ``[B]`` lets a
    :class:`~torchrl.data.TensorDictReplayBuffer` write its sample info
    (``"index"`` ``[B, L]``) after the transform. Works as a replay-buffer
    transform (the store's ``window_buffer`` samples ``[B, L]`` windows; with a
    plain ``SliceSampler``, which returns flat ``[B * L]`` batches, set
    ``slice_len`` and use a :class:`~torchrl.data.ReplayBuffer`), inside
    :class:`~torchrl.envs.transforms.Compose`, and on a plain TensorDict.

    Args:
        n (int): observation chunk length (``1 <= n <= m``).
        m (int): action chunk length.
        num_units (int): N, the number of units cut from each window.
        causal (bool, optional): build ``O_i`` from frames up to the chunk's
            first step (DESIGN.md "Decisions"). Defaults to ``False``
            (Algorithm 1 exactly).

    Keyword Args:
        cameras (sequence of str, optional): the cameras to cut (names of
            :data:`~worldagen_rl.keys.CAMERA_KEYS`). Defaults to those present.
        slice_len (int, optional): when the input is flat (one batch
            dimension), reshape it to ``[-1, slice_len]`` first. Defaults to
            ``None`` (a flat input is one window).
        random_start (bool, optional): shift each row's unit grid by a random
            start in ``[0, m)`` (see above). Defaults to ``False`` (the
            episode's own grid, Algorithm 1).

    Raises:
        ValueError: ``n > m``, ``N < 1``, or a window too short for the units.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> L = 16
        >>> t = torch.arange(L, dtype=torch.float32)
        >>> window = TensorDict(
        ...     {("observation", "image"): t.to(torch.uint8).view(1, L, 1, 1, 1).expand(1, L, 3, 4, 4),
        ...      ("observation", "state"): t.view(1, L, 1),
        ...      "action": t.view(1, L, 1)},
        ...     batch_size=[1, L],
        ... )
        >>> units = TrajectoryUnits(n=1, m=5, num_units=3)(window)
        >>> units.batch_size, units["unit"].batch_size
        (torch.Size([1]), torch.Size([1, 3]))
        >>> units["unit", "observation", "state"].flatten().tolist()
        [0.0, 1.0, 6.0]
        >>> units["unit", "target", "image"][0, :, 0, 0, 0, 0].tolist()
        [1, 6, 11]
        >>> units["unit", "action_is_pad"][0, 0].tolist()
        [False, True, True, True, True]
    """

    def __init__(
        self,
        n: int,
        m: int,
        num_units: int,
        causal: bool = False,
        *,
        cameras: Sequence[str] | None = None,
        slice_len: int | None = None,
        random_start: bool = False,
    ) -> None:
        check_unit_sizes(n, m, num_units)
        super().__init__(in_keys=[], out_keys=[UNIT])
        self.n, self.m, self.num_units, self.causal = int(n), int(m), int(num_units), bool(causal)
        if cameras is not None:
            unknown = [c for c in cameras if c not in CAMERA_KEYS]
            if unknown:
                raise ValueError(f"TrajectoryUnits: unknown cameras {unknown}; known: {list(CAMERA_KEYS)}.")
        self.cameras = None if cameras is None else list(cameras)
        if slice_len is not None and slice_len < self.min_length:
            raise ValueError(
                f"TrajectoryUnits: slice_len={slice_len} is shorter than T = n + N*m = "
                f"{self.min_length} (n={n}, m={m}, N={num_units})."
            )
        self.slice_len = slice_len
        self.random_start = bool(random_start)

    def fixed_grid(self, num_units: int | None = None) -> TrajectoryUnits:
        """The same unit layout (``n``, ``m``, the causal rule) on each episode's own grid, never a random start.

        Over ``num_units`` units (default this one's): what held-out figures and online TTT's latest windows cut
        with, whatever the grid pretraining sampled (the policy builds the first grid:
        :meth:`~worldagen_rl.policy.WorldAgenPolicy.unit_grid`).

        Examples:
            >>> grid = TrajectoryUnits(1, 5, 3, causal=True, random_start=True).fixed_grid(2)
            >>> grid.n, grid.m, grid.num_units, grid.causal, grid.random_start
            (1, 5, 2, True, False)
        """
        return TrajectoryUnits(self.n, self.m, self.num_units if num_units is None else num_units, causal=self.causal)

    @property
    def min_length(self) -> int:
        """``T = n + N m``: the window length of Algorithm 1 (a window starting at step 0)."""
        return window_length(self.n, self.m, self.num_units, self.causal, aligned=False)

    @property
    def sampler_slice_len(self) -> int:
        """The slice length a sampler with random starts should use (:func:`window_length`)."""
        return window_length(self.n, self.m, self.num_units, self.causal, aligned=True)

    def _first_units(self, t0: torch.Tensor) -> torch.Tensor:
        if self.causal:
            later = first_unit_at_or_after(t0 + _causal_lookback(self.n, self.m), self.n, self.m)
            return torch.where(t0 <= 0, torch.zeros_like(t0), later)
        return first_unit_at_or_after(t0, self.n, self.m)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 1:
            if self.slice_len is not None:
                if tensordict.numel() % self.slice_len:
                    raise ValueError(
                        f"TrajectoryUnits: a flat batch of {tensordict.numel()} steps is not a "
                        f"multiple of slice_len={self.slice_len}."
                    )
                return self.forward(tensordict.reshape(-1, self.slice_len))
            return self.forward(tensordict.unsqueeze(0)).squeeze(0)
        if tensordict.ndim == 0:
            raise ValueError("TrajectoryUnits needs a window with a time dimension, got batch size [].")
        if tensordict.ndim > 2:
            lead = tensordict.shape[:-1]
            out = self.forward(tensordict.reshape(-1, tensordict.shape[-1]))
            return out.reshape(*lead)
        return self._units(tensordict)

    def _units(self, window: TensorDictBase) -> TensorDict:
        n, m, N = self.n, self.m, self.num_units
        B, L = window.shape
        device = window.device
        step_count = window.get(STEP_COUNT_KEY, None)
        if step_count is None:
            if L < self.min_length:
                raise ValueError(
                    f"TrajectoryUnits: a window of L={L} steps is shorter than T = n + N*m = "
                    f"{self.min_length} (n={n}, m={m}, N={N})."
                )
            t0 = torch.zeros(B, dtype=torch.long, device=device)
        else:
            step_count = step_count.reshape(B, L).long()
            t0 = step_count[:, 0]
            if self.random_start:
                # the episode "begins" at step p: grid steps are episode steps - p
                t0 = t0 - torch.randint(0, m, (B,), device=device)
        if self.random_start and step_count is None:
            raise ValueError("TrajectoryUnits: random_start=True needs windows with a \"step_count\" entry.")
        unit_ids = self._first_units(t0).unsqueeze(-1) + torch.arange(N, device=t0.device)

        def to_position(episode_steps: torch.Tensor) -> torch.Tensor:
            return episode_steps - t0.view(B, *([1] * (episode_steps.ndim - 1)))

        # the furthest step any unit reads is its target's last frame
        last = to_position(target_indices(unit_ids[:, -1:], n, m, self.causal)).amax()
        first = to_position(observation_indices(unit_ids[:, :1], n, m, self.causal)).amin()
        if int(last) >= L or int(first) < 0:
            worst = int(t0[to_position(target_indices(unit_ids[:, -1], n, m, self.causal)).amax(-1).argmax()])
            raise ValueError(
                f"TrajectoryUnits: a window of L={L} steps starting at episode step {worst} "
                f"needs {int(last) + 1} steps for N={N} units (n={n}, m={m}); windows with "
                f"random starts need {self.sampler_slice_len} steps (see sampler_slice_len)."
            )

        content, first_pos = gather_units(
            window, unit_ids, to_position, n=n, m=m, causal=self.causal, cameras=self.cameras
        )
        units = TensorDict({UNIT: content}, batch_size=[B], device=device)
        row = torch.arange(B, device=device).view(B, 1, 1) * L

        # a window that runs past its episode: pad whatever reads the other episode
        continues = None
        if step_count is not None:
            continues = step_count == step_count[:, :1] + torch.arange(L, device=device)
        episode = window.get(EPISODE_KEY, None)
        if episode is not None:
            episode = episode.reshape(B, L)
            same = episode == episode[:, :1]
            continues = same if continues is None else continues & same
        if continues is not None and not bool(continues.all()):
            ok = continues.reshape(-1)

            def broken(episode_steps):
                pos = (row + to_position(episode_steps)).reshape(B, N, -1)
                return ~ok[pos]

            act_steps, _ = action_indices(unit_ids, n, m)
            units[UNIT, ACTION_IS_PAD_KEY] |= broken(act_steps)
            for key in (ACTION_KEY, EXECUTED_ACTION_KEY):
                if (UNIT, key) in units.keys(True):
                    units[UNIT, key] = units[UNIT, key].masked_fill(units[UNIT, ACTION_IS_PAD_KEY].unsqueeze(-1), 0)
            units[UNIT, "target_is_pad"] = broken(target_indices(unit_ids, n, m, self.causal)).any(-1)
            units[UNIT, "is_pad"] = broken(observation_indices(unit_ids, n, m, self.causal)).any(-1)

        instruction = window.get(INSTRUCTION_KEY, None)
        if instruction is not None:
            units.set((UNIT, INSTRUCTION_KEY), _gather_strings(instruction, first_pos))
        if episode is not None:
            units.set(EPISODE_KEY, episode[:, 0])
        if step_count is not None:
            first_flat = (row.view(B, 1) + first_pos).reshape(-1)
            units.set((UNIT, STEP_COUNT_KEY), step_count.reshape(-1)[first_flat].view(B, N, 1))
        return units

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "TrajectoryUnits cuts stored windows (replay buffer or plain TensorDict); "
            "inside an environment use worldagen_rl.transforms.UnitHistory."
        )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # ReplayBuffer.extend applies the inverse: windows are stored as steps, untouched
        return tensordict

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n={self.n}, m={self.m}, num_units={self.num_units}, "
            f"causal={self.causal}, random_start={self.random_start})"
        )
