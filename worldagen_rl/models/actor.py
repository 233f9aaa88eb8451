"""Acting: the WorldAgen policy as a TorchRL VLA wrapper, with a key/value cache.

:class:`WorldAgenActor` reads the ``UnitHistory`` output (``[*B, k+1]``
units, the current one last with its action slot zero) and writes
``("vla_action", "chunk")`` ``[*B, m, A]`` for the current unit: the arm
from the tanh head, the gripper thresholded to +1 (close) / -1 (open). The
episode's first unit executes only its first ``n`` actions; the chunk still
has ``m`` rows and the executor (``UnitChunkExecutor``) runs the first ``n``.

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
hash of each unit's images, state and instruction), so rows filtered by
``MultiStepActorWrapper``, envs that reset on their own and rows at
different unit counts all work: rows are grouped by cached length and each
group runs batched. A row whose history is not cached (the first call
after :meth:`WorldAgenActor.reset`) runs the full forward once and is
cached from there. Once the context holds N units it slides: positions and
every layer's keys change, so each later unit is a full recompute
(DESIGN.md: drop the oldest unit and recompute); nothing approximate is kept.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.modules.vla import VLAWrapperBase

from worldagen_rl.models.backbone import KVRecorder
from worldagen_rl.models.heads import patchify
from worldagen_rl.models.mask import Token, attention_mask
from worldagen_rl.models.worldagen import unit_positions

__all__ = ["WORLD_ERROR_KEY", "WORLD_PRED_KEY", "WorldAgenActor"]

#: root of the world step's predictions, ``(WORLD_PRED_KEY..., camera)``
WORLD_PRED_KEY = ("world", "pred")
#: the last world prediction's error against the observation that came
WORLD_ERROR_KEY = ("world", "error")

_CACHED = (Token.G, Token.S, Token.A, Token.O)


@dataclass
class _Entry:
    """Cached keys/values of one episode: ``units`` units, the last without its A slot."""

    keys: list[torch.Tensor]  # per layer [kv_heads, L, head_dim], layout order
    values: list[torch.Tensor]
    index: torch.Tensor  # [L] position of each token = its index in the full layout
    key_ok: torch.Tensor  # [L] False for padded action inputs
    units: int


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

    def __init__(self, model, *, cache: bool = True, world_step: bool = False, max_entries: int = 4096):
        cfg = model.config
        if world_step and not cfg.world_model:
            raise ValueError("world_step=True needs a model with world_model=True")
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
        self._world: dict[bytes, dict[str, torch.Tensor]] = {}
        #: rows served from the cache / by the full forward since the last reset
        self.stats = {"cached": 0, "uncached": 0}

    # -- hashing -----------------------------------------------------------
    @staticmethod
    def _unit_hash(x: dict, row: int, unit: int) -> bytes:
        h = hashlib.blake2b(digest_size=16)
        frames = x["images"] if x["images"] is not None else x["features"]
        for cam in sorted(frames):
            h.update(frames[cam][row, unit].contiguous().cpu().numpy().tobytes())
        h.update(x["state"][row, unit].contiguous().cpu().numpy().tobytes())
        h.update(x["instruction"][row, unit].contiguous().cpu().numpy().tobytes())
        return h.digest()

    @staticmethod
    def _chain(hashes: list[bytes]) -> bytes:
        return hashlib.blake2b(b"".join(hashes), digest_size=16).digest()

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
        pad = torch.zeros(chunk.shape[:-1], dtype=torch.bool, device=chunk.device)
        pad[first, self._cfg.n :] = True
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
        idx = [torch.arange(self.layout.slice(t).start, self.layout.slice(t).stop) for t in types]
        return torch.cat(idx) + unit * self.layout.size

    def _run_tokens(self, tokens, q_index, past, k_index, key_ok, q_ok):
        """Backbone on query tokens ``[B, t, w]`` over cached keys; returns (hidden, new K/V per layer).

        ``key_ok [B, Lp]`` / ``q_ok [B, t]`` are False for keys nobody may read
        (padded action inputs); every token still reads itself.
        """
        every = torch.cat([k_index, q_index])
        mask = self._full_mask[q_index][:, every].unsqueeze(0)
        mask = mask & torch.cat([key_ok, q_ok], 1)[:, None, :]
        mask = mask | (every[None, :] == q_index[:, None]).unsqueeze(0)
        rec = KVRecorder(past, self._cfg.depth)
        hidden = self.model.backbone(tokens, mask.unsqueeze(1), q_index.expand(len(tokens), -1), cache=rec)
        return hidden, rec.new

    @staticmethod
    def _rows(x: dict, rows: torch.Tensor, units: slice) -> dict:
        out = {}
        for k, v in x.items():
            if k == "lead" or v is None:
                out[k] = v
            elif isinstance(v, dict):
                out[k] = {c: t[rows][:, units] for c, t in v.items()}
            else:
                out[k] = v[rows][:, units]
        return out

    @staticmethod
    def _stack(entries: list[_Entry], depth: int):
        past = [(torch.stack([e.keys[i] for e in entries]), torch.stack([e.values[i] for e in entries]))
                for i in range(depth)]
        return past, entries[0].index, torch.stack([e.key_ok for e in entries])

    def _entries_from(self, past, k_index, key_ok, new, q_index, q_ok, keep: torch.Tensor, units: int):
        """Per-row entries: the past plus the kept new tokens, in layout order."""
        index = torch.cat([k_index, q_index[keep]])
        order = index.argsort()
        out = []
        for j in range(key_ok.shape[0]):
            keys, values = [], []
            for layer, (k, v) in enumerate(new):
                pk, pv = (past[layer][0][j], past[layer][1][j]) if past is not None else (k[j, :, :0], v[j, :, :0])
                keys.append(torch.cat([pk, k[j][:, keep]], 1)[:, order])
                values.append(torch.cat([pv, v[j][:, keep]], 1)[:, order])
            ok = torch.cat([key_ok[j], q_ok[j, keep]])[order]
            out.append(_Entry(keys=keys, values=values, index=index[order], key_ok=ok, units=units))
        return out

    # -- inference ---------------------------------------------------------
    @torch.inference_mode()
    def _act(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        model, cfg = self.model, self._cfg
        x = model.read(tensordict)
        b, units = x["state"].shape[:2]
        visible = self._visible(x)
        is_first = x["is_first"][:, -1] if x["is_first"] is not None else torch.zeros(b, dtype=torch.bool)
        hashes = [[self._unit_hash(x, r, u) for u in range(units) if visible[r, u]] for r in range(b)]
        extras = {WORLD_ERROR_KEY: self._world_errors(x, hashes)} if self._world_step else {}

        # rows with a cache entry, grouped by cached length; the others take the full forward
        groups: dict[int, list[tuple[int, _Entry | None]]] = {}
        misses = []
        for r in range(b):
            if not self.use_cache:
                misses.append(r)
            elif len(hashes[r]) == 1:
                groups.setdefault(0, []).append((r, None))  # nothing to read but the unit itself
            elif (entry := self._entries.get(self._chain(hashes[r][:-1]))) is not None:
                groups.setdefault(entry.index.numel(), []).append((r, entry))
            else:
                misses.append(r)

        chunk = torch.zeros(b, cfg.m, cfg.action_dim, dtype=x["action"].dtype)
        fresh: dict[int, _Entry] = {}
        done: list[tuple[torch.Tensor, list[_Entry]]] = []
        for members in groups.values():
            rows = torch.tensor([r for r, _ in members])
            part, entries = self._cached_step(x, rows, [e for _, e in members])
            chunk[rows] = part
            done.append((rows, entries))
            self.stats["cached"] += len(rows)
        if misses:
            rows = torch.tensor(misses)
            part, entries = self._uncached_step(x, rows, visible[rows])
            chunk[rows] = part
            done.append((rows, entries))
            self.stats["uncached"] += len(rows)
        for rows, entries in done:
            fresh.update((r, e) for r, e in zip(rows.tolist(), entries) if e is not None)

        if self._world_step:
            world = self._world_predictions(x, done, chunk, is_first)
            for r in range(b):
                self._world[hashes[r][-1]] = {cam: world[cam][r] for cam in world}
            while len(self._world) > self.max_entries:
                self._world.pop(next(iter(self._world)))
            for cam, value in world.items():
                extras[(*WORLD_PRED_KEY, cam)] = value.reshape(*x["lead"], *value.shape[1:])
        for r, entry in fresh.items():
            if len(hashes[r]) > 1:
                self._entries.pop(self._chain(hashes[r][:-1]), None)
            if entry.units < cfg.units:  # the next unit still fits; a full context slides
                self._entries[self._chain(hashes[r])] = entry
        while len(self._entries) > self.max_entries:
            self._entries.pop(next(iter(self._entries)))
        return chunk.reshape(*x["lead"], *chunk.shape[1:]), extras

    def _cached_step(self, x: dict, rows: torch.Tensor, entries: list):
        """One pass over the cache: the last unit's executed actions, then this unit's agent step."""
        model, lay, cfg = self.model, self.layout, self._cfg
        n_rows = len(rows)
        cur = self._rows(x, rows, slice(-1, None))
        agent = (Token.G, Token.S, Token.O, Token.AP)
        if entries[0] is None:
            past, k_index, key_ok, unit = None, torch.zeros(0, dtype=torch.long), torch.zeros(n_rows, 0, dtype=torch.bool), 0
            tokens = model.embed(cur, parts=agent).reshape(n_rows, -1, cfg.width)
            q_index = self._unit_index(0, agent)
            q_ok = torch.ones(n_rows, len(q_index), dtype=torch.bool)
        else:
            past, k_index, key_ok = self._stack(entries, cfg.depth)
            unit = entries[0].units
            prev = self._rows(x, rows, slice(-2, -1))
            a_tokens = model.embed_action(prev["action"]).reshape(n_rows, lay.m, -1)
            tokens = torch.cat([a_tokens, model.embed(cur, parts=agent).reshape(n_rows, -1, cfg.width)], 1)
            q_index = torch.cat([self._unit_index(unit - 1, (Token.A,)), self._unit_index(unit, agent)])
            a_ok = ~prev["action_is_pad"][:, 0] if prev["action_is_pad"] is not None else torch.ones(n_rows, lay.m, dtype=torch.bool)
            q_ok = torch.cat([a_ok, torch.ones(n_rows, len(q_index) - lay.m, dtype=torch.bool)], 1)
        hidden, new = self._run_tokens(tokens, q_index, past, k_index, key_ok, q_ok)
        chunk = self._chunk(model.decode_actions(hidden[:, -lay.m :]))
        keep = torch.arange(len(q_index) - lay.m)  # everything but the A_p queries
        return chunk, self._entries_from(past, k_index, key_ok, new, q_index, q_ok, keep, unit + 1)

    def _uncached_step(self, x: dict, rows: torch.Tensor, visible: torch.Tensor):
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
        built = model.token_index(units, world=False)  # full-layout index of every token run
        positions = model.positions(sub)[:, built]
        types = torch.tensor([int(t) for t in lay.types()] * units)[built]
        unit_of = torch.arange(units).repeat_interleave(lay.size)[built]
        cached = torch.isin(types, torch.tensor([int(t) for t in _CACHED]))
        cached &= ~((unit_of == units - 1) & (types == int(Token.A)))
        key_ok = torch.ones(b, units, lay.size, dtype=torch.bool)
        if sub["action_is_pad"] is not None:
            key_ok[:, :, lay.slice(Token.A)] = ~sub["action_is_pad"]
        key_ok = key_ok.reshape(b, -1)[:, built]
        entries = []
        for j in range(b):
            idx = (cached & visible[j][unit_of]).nonzero().squeeze(-1)
            entries.append(
                _Entry(
                    keys=[k[j][:, idx] for k, _ in rec.new], values=[v[j][:, idx] for _, v in rec.new],
                    index=positions[j, idx], key_ok=key_ok[j, idx], units=int(visible[j].sum()),
                )
            )
        return chunk, entries

    def _world_predictions(self, x: dict, done: list, chunk: torch.Tensor, is_first: torch.Tensor) -> dict:
        """The world step: Â_i in the A_i slot and the O_p queries, per group of equal cache length."""
        model, lay, cfg = self.model, self.layout, self._cfg
        b = chunk.shape[0]
        actions, a_pad = self._unit_actions(chunk, is_first)
        world: dict[str, torch.Tensor] = {}

        def put(rows, pred):
            for cam, value in pred.items():
                world.setdefault(cam, torch.zeros(b, *value.shape[1:], dtype=value.dtype))[rows] = value

        if not self.use_cache:
            sub = self._rows(x, torch.arange(b), slice(None))
            sub["action"] = sub["action"].clone()
            sub["action"][:, -1] = actions
            pad = sub["action_is_pad"]
            sub["action_is_pad"] = torch.zeros(b, sub["state"].shape[1], lay.m, dtype=torch.bool) if pad is None else pad.clone()
            sub["action_is_pad"][:, -1] = a_pad
            out = model.run(sub)
            put(torch.arange(b), {cam: out[cam][:, -1] for cam in cfg.cameras})
            return world
        by_len: dict[int, list[tuple[int, _Entry]]] = {}
        for rows, entries in done:
            for r, e in zip(rows.tolist(), entries):
                by_len.setdefault(e.index.numel(), []).append((r, e))
        for members in by_len.values():
            rows = torch.tensor([r for r, _ in members])
            past, k_index, key_ok = self._stack([e for _, e in members], cfg.depth)
            unit = members[0][1].units - 1
            cur = self._rows(x, rows, slice(-1, None))
            cur["action"] = actions[rows].unsqueeze(1)
            tokens = model.embed(cur, parts=(Token.A, Token.OP)).reshape(len(rows), -1, cfg.width)
            q_index = self._unit_index(unit, (Token.A, Token.OP))
            q_ok = torch.cat([~a_pad[rows], torch.ones(len(rows), len(q_index) - lay.m, dtype=torch.bool)], 1)
            hidden, _ = self._run_tokens(tokens, q_index, past, k_index, key_ok, q_ok)
            op = hidden[:, lay.m :].reshape(len(rows), 1, -1, cfg.width)
            put(rows, {cam: v[:, 0] for cam, v in model.decode_observations(op).items()})
        return world

    def _world_errors(self, x: dict, hashes: list[list[bytes]]) -> torch.Tensor:
        """MSE of the last world prediction against the observation that came (NaN where none)."""
        b = x["state"].shape[0]
        err = torch.full((b,), float("nan"))
        for r in range(b):
            if len(hashes[r]) < 2 or hashes[r][-2] not in self._world or x["images"] is None:
                continue
            pred = self._world.pop(hashes[r][-2])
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
