r"""The mixed unidirectional attention mask, as a pure function of the token layout.

One unit ``i`` is laid out as (``n`` frames, ``m`` actions, ``R`` tokens per
frame over all cameras)::

    | G_i | S_i (n) | A_i (m) | O_i (n*R) | O_p (n*R) | A_p (m) |
      instr  state    action in  obs        obs query    action query

and a context is units ``0 .. N-1`` one after the other. ``mask[q, k]`` is
True where query token ``q`` may attend to key token ``k``. With ``j < i`` an
earlier unit, the rows read (``x``: may attend, ``.``: never; ``self``: only
the token itself)::

    query \ key   | G_j G_i | S_j O_j A_j | S_i O_i | A_i | O_p  A_p
    --------------+---------+-------------+---------+-----+-----------
    G_i           |  x   x  |  .   .   .  |  .   .  |  .  |  .    .
    S_i, O_i      |  .   .  |  x   x   x  |  x   x  |  .  |  .    .
    A_i (strict)  |  .   .  |  x   x   x  |  x   x  |  x  |  .    .
    A_i (ref.)    |  x   x  |  x   x   x  |  x   x  |  x  |  .    .
    O_p           |  .   .  |  x   x   x  |  x   x  |  x  | self   .
    A_p           |  x   x  |  x   x   x  |  x   x  |  .  |  .   self

and nothing reads a later unit. The rules behind it:

* causal across units: no token reads a later unit;
* no token reads a placeholder (O_p, A_p) other than itself;
* local: G_i, S_i, O_i and A_p never read A_i (the agent step runs with A_i
  zero, and its inputs must not depend on what fills that slot);
* global (strict): O_p never reads G, directly or through another token, so
  no token that O_p reads (S, O, A) reads G either; only G and A_p do;
* observations (and state) and the instruction do not read each other.

Teacher forcing then matches two-step inference: A_p sees G, S, O of its unit
and the whole history (earlier actions included); O_p sees S, O, A_i of its
unit and the history, never G. The ``"reference"`` mode is the authors'
layout, where A_i also reads G: from the second layer on the instruction
reaches O_p through A_i (the leak the tests show).

Padding (``is_pad`` history slots, ``action_is_pad`` actions) and episode
starts (``is_first``) only remove keys: :func:`batch_mask` combines the
layout mask with them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property, lru_cache

import torch

__all__ = ["Token", "UnitLayout", "attention_mask", "batch_mask"]


class Token(IntEnum):
    """Token types of a unit, in layout order."""

    G = 0  #: instruction
    S = 1  #: robot state, one per frame
    A = 2  #: action input, one per action (zeros during the agent step)
    O = 3  #: observation tokens, R per frame
    OP = 4  #: observation placeholder (world-model queries)
    AP = 5  #: action placeholder (agent queries)


@dataclass(frozen=True)
class UnitLayout:
    """How many tokens of each type one unit holds.

    Args:
        n: frames per unit.
        m: actions per unit.
        obs_tokens: tokens per frame, all cameras together.
        world_model: whether O_p tokens exist. Defaults to ``True``.

    Examples:
        >>> layout = UnitLayout(n=1, m=2, obs_tokens=2)
        >>> layout.size, [t.name for t in layout.types()]
        (10, ['G', 'S', 'A', 'A', 'O', 'O', 'OP', 'OP', 'AP', 'AP'])
        >>> layout.slice(Token.O)
        slice(4, 6, None)
    """

    n: int
    m: int
    obs_tokens: int
    world_model: bool = True

    @classmethod
    def from_config(cls, config) -> "UnitLayout":
        """The layout a :class:`~worldagen_rl.models.config.WorldAgenConfig` implies."""
        return cls(config.n, config.m, config.obs_tokens, config.world_model)

    def counts(self) -> tuple[tuple[Token, int], ...]:
        """``(type, count)`` in layout order (types with no token are left out)."""
        return self._counts

    @cached_property
    def _counts(self) -> tuple[tuple[Token, int], ...]:
        counts = (
            (Token.G, 1),
            (Token.S, self.n),
            (Token.A, self.m),
            (Token.O, self.n * self.obs_tokens),
            (Token.OP, self.n * self.obs_tokens if self.world_model else 0),
            (Token.AP, self.m),
        )
        return tuple((t, c) for t, c in counts if c > 0)

    @cached_property
    def size(self) -> int:
        """Tokens per unit."""
        return sum(c for _, c in self.counts())

    def types(self) -> list[Token]:
        """The type of every token of one unit, in order."""
        return [t for t, c in self.counts() for _ in range(c)]

    @cached_property
    def _slices(self) -> dict:
        out, start = {}, 0
        for t, c in self.counts():
            out[t] = slice(start, start + c)
            start += c
        return out

    def slice(self, token: Token) -> slice:
        """Where the tokens of one type lie inside a unit."""
        return self._slices.get(token, slice(self.size, self.size))


def attention_mask(layout: UnitLayout, units: int, mode: str = "strict") -> torch.Tensor:
    """The boolean mask ``[L, L]`` (``L = units * layout.size``; True = may attend).

    Args:
        layout: the per-unit token counts.
        units: N, the units in the context.
        mode: ``"strict"`` or ``"reference"`` (see the module docstring).
            Defaults to ``"strict"``.

    Returns:
        A new bool tensor (callers may modify it).

    Examples:
        >>> layout = UnitLayout(n=1, m=1, obs_tokens=1)
        >>> mask = attention_mask(layout, units=2)
        >>> mask.shape
        torch.Size([12, 12])
        >>> g, s, a, o, op, ap = range(6)
        >>> bool(mask[ap, g]), bool(mask[ap, a]), bool(mask[op, a]), bool(mask[op, g])
        (True, False, True, False)
        >>> bool(mask[6 + s, a]), bool(mask[s, 6 + s])  # history action; no future
        (True, False)
        >>> bool(attention_mask(layout, 2, "reference")[a, g])
        True
    """
    return _attention_mask(layout, int(units), mode).clone()


@lru_cache(maxsize=64)
def _attention_mask(layout: UnitLayout, units: int, mode: str) -> torch.Tensor:
    if mode not in ("strict", "reference"):
        raise ValueError(f"mask mode must be 'strict' or 'reference', got {mode!r}")
    if units < 1:
        raise ValueError(f"units must be >= 1, got {units}")
    types = torch.tensor([int(t) for t in layout.types()] * units)
    unit = torch.arange(units).repeat_interleave(layout.size)
    tq, tk = types[:, None], types[None, :]
    uq, uk = unit[:, None], unit[None, :]
    same, earlier = uq == uk, uk < uq

    def isin(t: torch.Tensor, *kinds: Token) -> torch.Tensor:
        return torch.stack([t == int(k) for k in kinds]).any(0)

    observed = isin(tk, Token.S, Token.O)  # state and observation keys
    # who may read which key type, for a key in the same unit / an earlier unit
    reads_g = isin(tq, Token.G, Token.AP)
    if mode == "reference":
        reads_g = reads_g | (tq == int(Token.A))
    reads_observed = ~isin(tq, Token.G)
    reads_own_action = isin(tq, Token.A, Token.OP)
    reads_past_action = ~isin(tq, Token.G)

    allowed = torch.zeros(len(types), len(types), dtype=torch.bool)
    allowed |= (tk == int(Token.G)) & reads_g & (same | earlier)
    allowed |= observed & reads_observed & (same | earlier)
    allowed |= (tk == int(Token.A)) & ((same & reads_own_action) | (earlier & reads_past_action))
    # placeholders: read by nobody but themselves
    allowed &= ~isin(tk, Token.OP, Token.AP)
    allowed |= torch.eye(len(types), dtype=torch.bool)
    return allowed


@lru_cache(maxsize=64)
def _attention_mask_on(layout: UnitLayout, units: int, mode: str, device) -> torch.Tensor:
    """:func:`_attention_mask` copied to ``device`` once (a copy from the host each step waits for it)."""
    return _attention_mask(layout, units, mode).to(device)


def batch_mask(
    layout: UnitLayout,
    units: int,
    *,
    mode: str = "strict",
    is_pad: torch.Tensor | None = None,
    action_is_pad: torch.Tensor | None = None,
    is_first: torch.Tensor | None = None,
) -> torch.Tensor:
    """The layout mask combined with padding and episode starts, ``[B, 1, L, L]``.

    Keys of padded units (``is_pad [B, N]``), padded action inputs
    (``action_is_pad [B, N, m]``) and units before the latest episode start at
    or before the query's unit (``is_first [B, N]``) are removed; every token
    still reads itself, so no row is empty.

    Examples:
        >>> layout = UnitLayout(n=1, m=1, obs_tokens=1)
        >>> pad = torch.tensor([[True, False]])
        >>> mask = batch_mask(layout, 2, is_pad=pad)
        >>> mask.shape, bool(mask[0, 0, 6 + 1, 1])  # S_1 no longer reads S_0
        (torch.Size([1, 1, 12, 12]), False)
    """
    size = layout.size
    batch = next((t.shape[0] for t in (is_pad, action_is_pad, is_first) if t is not None), 1)
    device = next((t.device for t in (is_pad, action_is_pad, is_first) if t is not None), None)
    key_ok = torch.ones(batch, units, size, dtype=torch.bool, device=device)
    if is_pad is not None:
        key_ok &= ~is_pad.reshape(batch, units, 1)
    if action_is_pad is not None:
        key_ok[:, :, layout.slice(Token.A)] &= ~action_is_pad.reshape(batch, units, layout.m)
    mask = _attention_mask_on(layout, int(units), mode, device).unsqueeze(0) & key_ok.reshape(batch, 1, -1)
    if is_first is not None:
        segment = torch.cumsum(is_first.reshape(batch, units).long(), dim=1)
        segment = segment.repeat_interleave(size, dim=1)
        mask = mask & (segment[:, :, None] == segment[:, None, :])
    eye = torch.eye(units * size, dtype=torch.bool, device=device)
    return (mask | eye).unsqueeze(1)
