"""Acting: the WorldAgen policy as a TorchRL VLA wrapper, with a key/value cache.

:class:`WorldAgenActor` reads the ``UnitHistory`` output (``[*B, k+1]``
units, the current one last with its action slot zero) and writes
``("vla_action", "chunk")`` ``[*B, m, A]`` for the current unit: the arm
from the tanh head, the gripper thresholded to +1 (close) / -1 (open). The
episode's first unit executes only its first ``n`` actions; the chunk still
has ``m`` rows and the executor (``UnitChunkExecutor``) runs the first ``n``.

Non-finite inputs are refused: a NaN or inf in the state, the past actions
or the instruction embedding (a broken sensor or simulator) raises a
one-line ``ValueError`` naming the key and the rows, and so does a chunk
that comes out non-finite. Holding the arm still instead would hide the
fault and keep a robot acting on garbage; the evaluation's
``UnstablePhysics`` guard ends such episodes before they reach the actor.

Two-step inference per unit:

1. agent step: the unit's G, S, O tokens and the A_p queries, over the
   history, give the chunk Â_i (its A_i slot is not read, by the mask);
2. world step (``world_step=True``): Â_i fills the A_i slot and the O_p
   queries predict the next observation chunk (``[*B, n, P, p*p*3]``,
   written under ``("world", "pred", <camera>)``); at the next unit its
   error against the observation that came (MSE on patches, NaN where there
   was no prediction) is written under ``("world", "error")`` ``[*B]``.

The cache keeps, per episode, the keys/values of every G, S, A, O token of
its units (placeholders are never read by other tokens, so never cached).
A unit's A_i slot is filled with the actions the history says were
executed, in the same backbone pass as the next unit's agent step: the
queries ``[A_{i-1}, G_i, S_i, O_i, A_p]`` run together over the cache
(within a pass each token reads the others' keys of the same layer, so
this is exact), and a new unit costs one unit of compute and one pass.
Rows are matched to their cache entry by the content of their history (a
digest of each unit's images, state and instruction, and of the executed
actions whose keys the entry holds, computed on the model's device: one
small ``[B, N, 5]`` integer tensor is the only thing that goes to the host
per call, see :meth:`WorldAgenActor._digests`), so rows filtered by
``MultiStepActorWrapper``, envs that reset on their own and rows at
different unit counts all work: rows are grouped by cached length and each
group runs batched. A row whose history is not cached (the first call
after :meth:`WorldAgenActor.reset`) runs the full forward once and is
cached from there. Once the context holds N units it slides: positions and
every layer's keys change, so each later unit is a full recompute
(DESIGN.md: drop the oldest unit and recompute); nothing approximate is kept.
``approximate_slide=True`` (off by default; Qwen3 backbones) keeps the
cache instead: the oldest unit's keys and values are dropped and the
others' positions re-based one unit back (a RoPE rotation of the keys), so
a slid context costs one unit as a growing one does. It is approximate:
the kept keys and values of every layer above the first were computed
while attending to the dropped unit (with one layer it is exact up to
rounding).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.modules.vla import VLAWrapperBase

from worldagen_rl.keys import unit_key
from worldagen_rl.models.backbone import KVRecorder, rotate
from worldagen_rl.models.heads import patchify
from worldagen_rl.models.mask import Token, attention_mask

__all__ = ["WORLD_ERROR_KEY", "WORLD_PRED_KEY", "WorldAgenActor"]

#: root of the world step's predictions, ``(WORLD_PRED_KEY..., camera)``
WORLD_PRED_KEY = ("world", "pred")
#: the last world prediction's error against the observation that came
WORLD_ERROR_KEY = ("world", "error")

_CACHED = (Token.G, Token.S, Token.A, Token.O)


@dataclass
class _Entry:
    """Cached keys/values of one episode: ``units`` units, the last without its A slot.

    Tokens are kept in the order the cached steps append them: per unit
    ``G, S, O`` then ``A`` (the last unit's A comes with the next step), so
    the positions are a function of ``units`` alone (:meth:`WorldAgenActor._cache_index`).
    """

    keys: list[torch.Tensor]  # per layer [kv_heads, L, head_dim]
    values: list[torch.Tensor]
    key_ok: torch.Tensor  # [L] False for padded action inputs
    units: int


class _Recorder(KVRecorder):
    """A :class:`KVRecorder` that also keeps each layer's past + new keys/values (the next entry)."""

    def __init__(self, past, layers: int):
        super().__init__(past, layers)
        self.full: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * layers

    def update(self, key_states, value_states, layer_idx, *args, **kwargs):
        keys, values = super().update(key_states, value_states, layer_idx, *args, **kwargs)
        self.full[layer_idx] = (keys, values)
        return keys, values


class WorldAgenActor(VLAWrapperBase):
    """The WorldAgen acting policy (a :class:`~torchrl.modules.vla.VLAWrapperBase`).

    Args:
        model: a :class:`~worldagen_rl.models.WorldAgen`.

    Keyword Args:
        cache (bool): keep keys/values across units. Defaults to ``True``.
        world_step (bool): also predict the next observation chunk (and log
            the last prediction's error). Defaults to ``False``.
        max_entries (int): cache entries kept (oldest dropped first).
            Defaults to ``4096``.
        approximate_slide (bool): once the context is full, keep the cache
            (the oldest unit dropped, positions re-based) instead of a full
            recompute per unit; approximate, see the module's docstring.
            Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> model = WorldAgen(tiny(depth=1)).eval()
        >>> actor = model.actor()
        >>> td = model.dummy_input(batch=2, units=1)
        >>> td["unit", "is_first"][:] = True
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 5, 7])
    """

    def __init__(self, model, *, cache: bool = True, world_step: bool = False, max_entries: int = 4096,
                 approximate_slide: bool = False):
        cfg = model.config
        if world_step and not cfg.world_model:
            raise ValueError("world_step=True needs a model with world_model=True")
        if approximate_slide and (not cache or cfg.backbone != "qwen3"):
            # GPT-2's learned positions are added to the input: no rotation of the kept keys can move them
            raise ValueError("approximate_slide=True needs cache=True and a qwen3 backbone (rotary positions), "
                             f"got cache={cache}, backbone={cfg.backbone!r}")
        self.approximate_slide = bool(approximate_slide)
        self._world_step = bool(world_step)
        self._cfg = cfg
        super().__init__(
            model=model, action_dim=cfg.action_dim, chunk_size=cfg.m, action_head="continuous",
            use_state=True, inplace=True,
        )
        self.use_cache = bool(cache)
        self.max_entries = int(max_entries)
        self.layout = model.layout
        self._full_mask = attention_mask(self.layout, cfg.units, cfg.mask)
        # index tensors and layout masks depend only on unit counts: built once each
        self._memo: dict[tuple, object] = {}
        self.reset()

    # -- keys --------------------------------------------------------------
    def _update_keys(self) -> None:
        self.in_keys = list(self.model.input_keys(optional=False))
        out = [self._tensor_keys.action_chunk]
        if self._world_step:
            out += [(*WORLD_PRED_KEY, cam) for cam in self._cfg.cameras] + [WORLD_ERROR_KEY]
        self.out_keys = out

    @property
    def world_step(self) -> bool:
        """Whether the world step runs after the agent step."""
        return self._world_step

    def reset(self) -> None:
        """Forget every cached episode."""
        self._entries: dict[bytes, _Entry] = {}
        self._world: dict[bytes, tuple[int, dict[str, torch.Tensor]]] = {}  # unit hash -> (call, prediction)
        self._calls = 0
        #: rows served from the cache / by the full forward since the last reset
        self.stats = {"cached": 0, "uncached": 0}

    # -- hashing -----------------------------------------------------------
    def _weights(self, length: int, device) -> torch.Tensor:
        """``[2, length]`` fixed random weights in ``[1, 2**31)`` (the same for every call and device)."""
        key = ("weights", length, device)
        if key not in self._memo:
            g = torch.Generator().manual_seed(length)
            self._memo[key] = torch.randint(1, 2**31, (2, length), generator=g, dtype=torch.long).to(device)
        return self._memo[key]

    def _digest(self, parts: list[torch.Tensor], b: int, units: int) -> torch.Tensor:
        """``[B, N, 2]`` int64: two weighted sums of the bytes of each unit's ``parts``.

        Each part ``[B, N, ...]`` is read as its bytes (a bit-exact view: two
        units agree only if their bytes do, up to a chance of about 2**-62);
        bytes below 256 times weights below 2**31 summed over up to 2**24
        bytes per unit never overflow int64, so the sums are exact and equal
        on every device.
        """
        flat = torch.cat([p.contiguous().view(torch.uint8).reshape(b, units, -1) for p in parts], -1).long()
        w = self._weights(flat.shape[-1], flat.device)
        return torch.stack([(flat * w[0]).sum(-1), (flat * w[1]).sum(-1)], -1)

    def _digests(self, x: dict) -> torch.Tensor:
        """``[B, N, 5]`` int64 on the model's device: per unit, whether the current unit may read
        it (:meth:`_visible`), the digest of its images (or features), state and instruction,
        and the digest of its executed actions and their pad flags.

        The cache's dictionaries live on the host, so this one tensor goes
        there once per call (``.tolist()``); every other step of a call
        stays on the device.
        """
        b, units = x["state"].shape[:2]
        frames = x["images"] if x["images"] is not None else x["features"]
        content = [frames[cam] for cam in sorted(frames)] + [x["state"], x["instruction"]]
        actions = [x["action"]] + ([x["action_is_pad"]] if x["action_is_pad"] is not None else [])
        return torch.cat([self._visible(x).long().unsqueeze(-1), self._digest(content, b, units),
                          self._digest(actions, b, units)], -1)

    @staticmethod
    def _key(info: list, units: list[int]) -> tuple:
        """The cache key of the history ``units`` of a row (its :meth:`_digests` rows as lists):
        every unit's content and the actions its entry holds (all but the last unit's, which
        the next step embeds)."""
        return tuple(tuple(info[u][1:3]) for u in units), tuple(tuple(info[u][3:5]) for u in units[:-1])

    # -- helpers -----------------------------------------------------------
    def _chunk(self, decoded: dict) -> torch.Tensor:
        """Executable chunk: arm as predicted, gripper thresholded to +-1."""
        action = decoded["action"]
        if self._cfg.gripper:
            grip = torch.where(decoded["gripper_logit"] > 0, 1.0, -1.0).to(action.dtype)
            action = torch.cat([action[..., :-1], grip.unsqueeze(-1)], dim=-1)
        return action

    def _unit_actions(self, chunk: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What fills the A slot: the chunk, cut to n actions (zero padded) in an episode's unit 0."""
        late = torch.arange(chunk.shape[-2], device=chunk.device) >= self._cfg.n
        pad = first.to(chunk.device)[:, None] & late  # no boolean indexing: it would wait for the device
        return chunk.masked_fill(pad.unsqueeze(-1), 0.0), pad

    def _visible(self, x: dict) -> torch.Tensor:
        """``[B, N]``: units the current one may read (real, same episode segment), itself included."""
        b, units = x["state"].shape[:2]
        ok = torch.ones(b, units, dtype=torch.bool, device=x["state"].device)
        if x["is_pad"] is not None:
            ok &= ~x["is_pad"]
        if x["is_first"] is not None:
            seg = torch.cumsum(x["is_first"].long(), dim=1)
            ok &= seg == seg[:, -1:]
        return ok

    def _unit_index(self, unit: int, types) -> torch.Tensor:
        """Positions (= full-layout indices) of the given token types of unit ``unit``."""
        key = ("unit", unit, tuple(types))
        if key not in self._memo:
            idx = [torch.arange(self.layout.slice(t).start, self.layout.slice(t).stop) for t in types]
            self._memo[key] = torch.cat(idx) + unit * self.layout.size
        return self._memo[key]

    def _cache_index(self, units: int) -> torch.Tensor:
        """Positions of the tokens an entry of ``units`` units holds, in its order."""
        key = ("entry", units)
        if key not in self._memo:
            parts = []
            for u in range(units):
                parts.append(self._unit_index(u, (Token.G, Token.S, Token.O)))
                if u < units - 1:
                    parts.append(self._unit_index(u, (Token.A,)))
            self._memo[key] = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.long)
        return self._memo[key]

    def _layout_mask(self, units: int, q_index: torch.Tensor, kind: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(allowed, itself)`` ``[t, Lp + t]``: the layout mask of queries ``q_index`` over an
        entry of ``units`` units and the queries, and where a query meets its own key."""
        key = ("mask", kind, units)
        if key not in self._memo:
            every = torch.cat([self._cache_index(units), q_index])
            itself = every[None, :] == q_index[:, None]
            self._memo[key] = (self._full_mask[q_index][:, every] | itself, itself)
        return self._memo[key]

    def _run_tokens(self, tokens, q_index, past, key_ok, q_ok, units: int, kind: str):
        """Backbone on query tokens ``[B, t, w]`` over an entry of ``units`` units.

        ``key_ok [B, Lp]`` / ``q_ok [B, t]`` are False for keys nobody may read
        (padded action inputs); every token still reads itself. Returns the
        hidden states, the ok flags ``[B, Lp + t]`` and the recorder (whose
        ``full`` holds every layer's past + new keys/values).
        """
        self._layout_mask(units, q_index, kind)  # built once on the CPU, then kept on the device
        allowed, itself = self._on(("mask", kind, units), tokens.device)
        self._memo.setdefault(("q", kind, units), q_index)
        q_index = self._on(("q", kind, units), tokens.device)
        ok = torch.cat([key_ok, q_ok], 1)
        mask = (allowed.unsqueeze(0) & ok[:, None, :]) | itself
        rec = _Recorder(past, self._cfg.depth)
        hidden = self.model.backbone(tokens, mask.unsqueeze(1), q_index.expand(len(tokens), -1), cache=rec)
        return hidden, ok, rec

    @staticmethod
    def _rows(x: dict, rows: torch.Tensor | None, units: slice) -> dict:
        """The fields of ``x`` at ``rows`` (all rows when ``None``) and ``units``."""

        def take(t):
            t = t[:, units]
            return t if rows is None else t[rows]

        out = {}
        for k, v in x.items():
            if k == "lead" or v is None:
                out[k] = v
            elif isinstance(v, dict):
                out[k] = {c: take(t) for c, t in v.items()}
            else:
                out[k] = take(v)
        return out

    @staticmethod
    def _stack(entries: list[_Entry], depth: int):
        if len(entries) == 1:
            e = entries[0]
            past = [(e.keys[i].unsqueeze(0), e.values[i].unsqueeze(0)) for i in range(depth)]
            return past, e.key_ok.unsqueeze(0)
        past = [(torch.stack([e.keys[i] for e in entries]), torch.stack([e.values[i] for e in entries]))
                for i in range(depth)]
        return past, torch.stack([e.key_ok for e in entries])

    # -- inference ---------------------------------------------------------
    @torch.inference_mode()
    def _act(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        model, cfg = self.model, self._cfg
        x = model.read(tensordict)
        bad_inputs = self._non_finite_inputs(tensordict)  # on the device: read back with the chunk's below
        b, units = x["state"].shape[:2]
        dev = x["state"].device
        info = self._digests(x).tolist()  # the one transfer to the host of a call
        shown = [[u for u in range(units) if info[r][u][0]] for r in range(b)]
        is_first = x["is_first"][:, -1] if x["is_first"] is not None else torch.zeros(b, dtype=torch.bool, device=dev)
        hashes = [[tuple(info[r][u][1:3]) for u in shown[r]] for r in range(b)]
        extras = {WORLD_ERROR_KEY: self._world_errors(x, hashes)} if self._world_step else {}

        # rows with a cache entry, grouped by cached length; the others take the full forward
        groups: dict[int, list[tuple[int, _Entry | None]]] = {}
        misses = []
        for r in range(b):
            if not self.use_cache:
                misses.append(r)
            elif len(hashes[r]) == 1:
                groups.setdefault(0, []).append((r, None))  # nothing to read but the unit itself
            elif shown[r][-2] != units - 2:
                misses.append(r)  # a padded slot before the current unit: the last actions are not beside it
            elif (entry := self._entries.get(self._key(info[r], shown[r][:-1]))) is not None:
                groups.setdefault(entry.units, []).append((r, entry))
            else:
                misses.append(r)

        parts: list[tuple[list[int], torch.Tensor, list]] = []
        for members in groups.values():
            rows = [r for r, _ in members]
            part, entries = self._cached_step(x, self._select(rows, b, dev), [e for _, e in members])
            parts.append((rows, part, entries))
            self.stats["cached"] += len(rows)
        if misses:
            part, entries = self._uncached_step(x, self._select(misses, b, dev), [shown[r] for r in misses])
            parts.append((misses, part, entries))
            self.stats["uncached"] += len(misses)
        if len(parts) == 1 and len(parts[0][0]) == b:
            chunk = parts[0][1]  # one group in row order: no scatter
        else:
            chunk = torch.zeros(b, cfg.m, cfg.action_dim, dtype=x["action"].dtype, device=dev)
            for rows, part, _ in parts:
                chunk[self._index(rows, dev)] = part
        # the second (and last) read of a call: whether an input or the chunk is not finite
        bad_chunk = ~torch.isfinite(chunk.reshape(b, -1)).all(-1)
        if any(torch.cat([bad_inputs, bad_chunk.any()[None]]).tolist()):
            self._refuse_non_finite(tensordict)  # names the input (nothing is cached or returned)
            raise ValueError(f"WorldAgenActor: the chunk of rows {bad_chunk.nonzero().squeeze(-1).tolist()} is not "
                             "finite (the model's weights or inputs); refusing to act on it")
        done = [(rows, entries) for rows, _, entries in parts]
        fresh = {r: e for rows, entries in done for r, e in zip(rows, entries) if e is not None}

        if self._world_step:
            world = self._world_predictions(x, done, chunk, is_first)
            self._calls += 1
            for r in range(b):
                self._world[hashes[r][-1]] = (self._calls, {cam: world[cam][r] for cam in world})
            # a prediction is read at its env's next unit, at most m calls later (one call per env
            # step at most); an older one belongs to an episode that ended: without this, every
            # episode's last prediction stayed until max_entries (the soak's 12 kB per episode)
            for key in [k for k, (call, _) in self._world.items() if call < self._calls - self._cfg.m]:
                del self._world[key]
            while len(self._world) > self.max_entries:
                self._world.pop(next(iter(self._world)))
            for cam, value in world.items():
                extras[(*WORLD_PRED_KEY, cam)] = value.reshape(*x["lead"], *value.shape[1:])
        for r, entry in fresh.items():
            if len(hashes[r]) > 1:
                self._entries.pop(self._key(info[r], shown[r][:-1]), None)
            if entry.units < cfg.units:  # the next unit still fits; a full context slides
                self._entries[self._key(info[r], shown[r])] = entry
            elif self.approximate_slide:  # the next call's history is this one's without its oldest unit
                self._entries[self._key(info[r], shown[r][1:])] = self._slide(entry)
        while len(self._entries) > self.max_entries:
            self._entries.pop(next(iter(self._entries)))
        return chunk.reshape(*x["lead"], *chunk.shape[1:]), extras

    def _non_finite_inputs(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per float input, whether it holds a NaN or inf anywhere (a bool tensor on the device, no sync)."""
        flags = [~torch.isfinite(v).all() for key in self.model.input_keys(optional=True)
                 if isinstance(v := tensordict.get(key, None), torch.Tensor) and v.is_floating_point()]
        return torch.stack(flags) if flags else torch.zeros(0, dtype=torch.bool)

    def _refuse_non_finite(self, tensordict: TensorDictBase) -> None:
        """A one-line ``ValueError`` naming the first float input with a NaN or inf, and its rows."""
        rows = tensordict.get(unit_key("action")).shape[:-3].numel()  # [*B, N, m, A]: every input shares *B
        for key in self.model.input_keys(optional=True):
            value = tensordict.get(key, None)
            if not isinstance(value, torch.Tensor) or not value.is_floating_point():
                continue
            bad = ~torch.isfinite(value.reshape(rows, -1)).all(-1)
            if bad.any():
                raise ValueError(f"WorldAgenActor: input {key} is not finite in rows {bad.nonzero().squeeze(-1).tolist()} "
                                 "(a broken sensor or simulator?); refusing to act on it")

    @staticmethod
    def _index(rows: list[int], device) -> torch.Tensor:
        """``rows`` as an index tensor on ``device``, copied without waiting for the device."""
        return torch.tensor(rows).to(device, non_blocking=True)

    def _select(self, rows: list[int], b: int, device) -> torch.Tensor | None:
        """An index tensor for ``rows``, or ``None`` when they are all ``b`` rows in order."""
        return None if rows == list(range(b)) else self._index(rows, device)

    def _on(self, key, device):
        """The memo entry ``key`` (built on the CPU) on ``device``: copied there once."""
        dev_key = ("on", device, key)
        if dev_key not in self._memo:
            value = self._memo[key]
            self._memo[dev_key] = tuple(v.to(device) for v in value) if isinstance(value, tuple) else value.to(device)
        return self._memo[dev_key]

    def _cached_step(self, x: dict, rows: torch.Tensor | None, entries: list):
        """One pass over the cache: the last unit's executed actions, then this unit's agent step."""
        model, lay, cfg = self.model, self.layout, self._cfg
        n_rows = len(entries)
        dev = x["state"].device
        cur = self._rows(x, rows, slice(-1, None))
        agent = (Token.G, Token.S, Token.O, Token.AP)
        if entries[0] is None:
            past, key_ok, unit = None, torch.zeros(n_rows, 0, dtype=torch.bool, device=dev), 0
            tokens = model.embed(cur, parts=agent).reshape(n_rows, -1, cfg.width)
            q_index = self._unit_index(0, agent)
            q_ok = torch.ones(n_rows, len(q_index), dtype=torch.bool, device=dev)
        else:
            past, key_ok = self._stack(entries, cfg.depth)
            unit = entries[0].units
            prev = self._rows(x, rows, slice(-2, -1))
            a_tokens = model.embed_action(prev["action"]).reshape(n_rows, lay.m, -1)
            tokens = torch.cat([a_tokens, model.embed(cur, parts=agent).reshape(n_rows, -1, cfg.width)], 1)
            q_index = self._unit_index(unit - 1, (Token.A,))
            if ("agent_q", unit) not in self._memo:
                self._memo["agent_q", unit] = torch.cat([q_index, self._unit_index(unit, agent)])
            q_index = self._memo["agent_q", unit]
            a_ok = ~prev["action_is_pad"][:, 0] if prev["action_is_pad"] is not None else torch.ones(n_rows, lay.m, dtype=torch.bool, device=dev)
            q_ok = torch.cat([a_ok, torch.ones(n_rows, len(q_index) - lay.m, dtype=torch.bool, device=dev)], 1)
        hidden, ok, rec = self._run_tokens(tokens, q_index, past, key_ok, q_ok, unit, "agent")
        chunk = self._chunk(model.decode_actions(hidden[:, -lay.m :]))
        # the new entry: past + [A_{i-1}, G_i, S_i, O_i], i.e. the recorded keys without the A_p queries
        end = ok.shape[1] - lay.m
        entries = [
            _Entry(keys=[k[j, :, :end] for k, _ in rec.full], values=[v[j, :, :end] for _, v in rec.full],
                   key_ok=ok[j, :end], units=unit + 1)
            for j in range(n_rows)
        ]
        return chunk, entries

    def _slide(self, entry: _Entry) -> _Entry:
        """``entry`` without its oldest unit, the others' keys rotated one unit back (``approximate_slide``)."""
        drop = len(self._cache_index(entry.units)) - len(self._cache_index(entry.units - 1))
        key = entry.keys[0]
        if ("slide", key.device, key.dtype) not in self._memo:
            rope = self.model.backbone.model.rotary_emb
            back = torch.full((1, 1), -self.layout.size, dtype=torch.long, device=key.device)
            cos, sin = rope(key.new_zeros(1, 1, key.shape[-1]), back)  # R(-size): R(p - size) = R(-size) R(p)
            self._memo["slide", key.device, key.dtype] = (cos[0] / rope.attention_scaling, sin[0] / rope.attention_scaling)
        cos, sin = self._memo["slide", key.device, key.dtype]
        return _Entry(keys=[rotate(k[:, drop:], cos, sin) for k in entry.keys], values=[v[:, drop:] for v in entry.values],
                      key_ok=entry.key_ok[drop:], units=entry.units - 1)

    def _entry_order(self, shown: tuple[int, ...]) -> torch.Tensor:
        """Where the tokens of an entry over the units ``shown`` lie in a full agent-step forward."""
        key = ("order", shown)
        if key not in self._memo:
            run_size = self.layout.size - (self.layout.slice(Token.OP).stop - self.layout.slice(Token.OP).start)
            index = self._cache_index(len(shown))  # the k-th shown unit holds position k
            rank, offset = index // self.layout.size, index % self.layout.size  # A, G, S, O lie before O_p
            self._memo[key] = torch.tensor(shown)[rank] * run_size + offset
        return self._memo[key]

    def _uncached_step(self, x: dict, rows: torch.Tensor | None, shown: list[list[int]]):
        """The full forward for rows without a cache entry; builds their entries when caching."""
        model, lay, cfg = self.model, self.layout, self._cfg
        sub = self._rows(x, rows, slice(None))
        sub["action"] = sub["action"].clone()
        sub["action"][:, -1] = 0  # the agent step never reads it; keep the input clean anyway
        b, units = sub["state"].shape[:2]
        rec = KVRecorder(None, cfg.depth) if self.use_cache else None
        out = model.run(sub, cache=rec, world=False)  # the agent step: no O_p queries, no world head
        chunk = self._chunk({k: v[:, -1] for k, v in out.items() if k in ("action", "gripper_logit")})
        if not self.use_cache:
            return chunk, [None] * b
        # keep the G, S, A, O keys of the visible history and G, S, O of the current unit
        dev = sub["state"].device
        key_ok = torch.ones(b, units, lay.size, dtype=torch.bool, device=dev)
        if sub["action_is_pad"] is not None:
            key_ok[:, :, lay.slice(Token.A)] = ~sub["action_is_pad"]
        if ("tokens", units) not in self._memo:
            self._memo["tokens", units] = model.token_index(units, world=False)
        key_ok = key_ok.reshape(b, -1)[:, self._on(("tokens", units), dev)]
        entries = []
        for j in range(b):
            self._entry_order(tuple(shown[j]))
            idx = self._on(("order", tuple(shown[j])), dev)
            entries.append(
                _Entry(keys=[k[j][:, idx] for k, _ in rec.new], values=[v[j][:, idx] for _, v in rec.new],
                       key_ok=key_ok[j, idx], units=len(shown[j]))
            )
        return chunk, entries

    def _world_predictions(self, x: dict, done: list, chunk: torch.Tensor, is_first: torch.Tensor) -> dict:
        """The world step: Â_i in the A_i slot and the O_p queries, per group of equal cache length."""
        model, lay, cfg = self.model, self.layout, self._cfg
        b, dev = chunk.shape[0], chunk.device
        actions, a_pad = self._unit_actions(chunk, is_first)
        world: dict[str, torch.Tensor] = {}

        def put(rows, pred):
            for cam, value in pred.items():
                world.setdefault(cam, torch.zeros(b, *value.shape[1:], dtype=value.dtype, device=dev))[rows] = value

        if not self.use_cache:
            sub = self._rows(x, None, slice(None))
            sub["action"] = sub["action"].clone()
            sub["action"][:, -1] = actions
            pad = sub["action_is_pad"]
            sub["action_is_pad"] = torch.zeros(b, sub["state"].shape[1], lay.m, dtype=torch.bool, device=dev) if pad is None else pad.clone()
            sub["action_is_pad"][:, -1] = a_pad
            out = model.run(sub)
            put(torch.arange(b, device=dev), {cam: out[cam][:, -1] for cam in cfg.cameras})
            return world
        by_len: dict[int, list[tuple[int, _Entry]]] = {}
        for rows, entries in done:
            for r, e in zip(rows, entries):
                by_len.setdefault(e.units, []).append((r, e))
        for units, members in by_len.items():
            rows = self._index([r for r, _ in members], dev)
            past, key_ok = self._stack([e for _, e in members], cfg.depth)
            cur = self._rows(x, rows, slice(-1, None))
            cur["action"] = actions[rows].unsqueeze(1)
            tokens = model.embed(cur, parts=(Token.A, Token.OP)).reshape(len(rows), -1, cfg.width)
            q_index = self._unit_index(units - 1, (Token.A, Token.OP))
            q_ok = torch.cat([~a_pad[rows], torch.ones(len(rows), len(q_index) - lay.m, dtype=torch.bool, device=dev)], 1)
            hidden, _, _ = self._run_tokens(tokens, q_index, past, key_ok, q_ok, units, "world")
            op = hidden[:, lay.m :].reshape(len(rows), 1, -1, cfg.width)
            put(rows, {cam: v[:, 0] for cam, v in model.decode_observations(op).items()})
        return world

    def _world_errors(self, x: dict, hashes: list[list[tuple]]) -> torch.Tensor:
        """MSE of the last world prediction against the observation that came (NaN where none)."""
        b = x["state"].shape[0]
        err = torch.full((b,), float("nan"), device=x["state"].device)
        for r in range(b):
            if len(hashes[r]) < 2 or hashes[r][-2] not in self._world or x["images"] is None:
                continue
            _, pred = self._world.pop(hashes[r][-2])
            per_cam = []
            for cam, value in pred.items():
                target = patchify(x["images"][cam][r, -1].float() / 255.0, self._cfg.patch_size)
                if self._cfg.obs_norm == "patch":
                    var = target.var(-1, keepdim=True, unbiased=False)
                    target = (target - target.mean(-1, keepdim=True)) / (var + 1e-6).sqrt()
                per_cam.append((value - target).square().mean())
            err[r] = torch.stack(per_cam).mean()
        return err.reshape(x["lead"])

    # -- TensorDict API ----------------------------------------------------
    def forward(self, tensordict: TensorDictBase, *, tensordict_out: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        chunk, extras = self._act(tensordict)
        out = TensorDict({}, batch_size=chunk.shape[:-2], device=chunk.device)
        self._set_action(out, chunk=chunk)
        for key, value in extras.items():
            out.set(key, value)
        return self._output_tensordict(tensordict, out, tensordict_out)
