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
2. fill: Â_i is embedded into the A_i slot, whose keys/values join the
   history; with ``world_step=True`` the O_p queries run in the same pass
   and their prediction of the next observation chunk (``[*B, n, P, p*p*3]``)
   is written under ``("world", "pred", <camera>)``; at the next unit its
   error against the observation that came (MSE on patches, NaN where there
   was no prediction) is written under ``("world", "error")`` ``[*B]``.

The cache keeps, per episode, the keys/values of every G, S, A, O token of
its units (placeholders are never read by other tokens, so never cached),
so a new unit costs one unit of compute. Rows are matched to their cache
entry by the content of their history (a hash of each unit's images, state
and instruction, and an exact check of its actions), so rows filtered by
``MultiStepActorWrapper``, envs that reset on their own and rows at
different unit counts all work: rows are grouped by cached length and each
group runs batched. A row whose history is not cached (the first call
after a reset of the cache, a history whose actions differ from what was
planned) runs the full forward once and is cached from there. Once the
context holds N units it slides: positions and every layer's keys change,
so each later unit is a full recompute (DESIGN.md: drop the oldest unit and
recompute); nothing approximate is kept.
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
    """The cached keys/values of one episode's units (all real, one segment)."""

    keys: list[torch.Tensor]  # per layer [kv_heads, L, head_dim]
    values: list[torch.Tensor]
    index: torch.Tensor  # [L] position of each token = its index in the full layout
    key_ok: torch.Tensor  # [L] False for padded action inputs
    units: int
    actions: torch.Tensor  # [units, m, A] what fills each unit's A slot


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
        for cam in sorted(x["images"]):
            h.update(x["images"][cam][row, unit].contiguous().cpu().numpy().tobytes())
        h.update(x["state"][row, unit].contiguous().cpu().numpy().tobytes())
        h.update(x["instruction"][row, unit].contiguous().cpu().numpy().tobytes())
        return h.digest()

    @staticmethod
    def _chain(hashes: list[bytes]) -> bytes:
        return hashlib.blake2b(b"".join(hashes), digest_size=16).digest()

    # -- inference ---------------------------------------------------------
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

    @torch.no_grad()
    def _act(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        model, cfg = self.model, self._cfg
        x = model.read(tensordict)
        b, units = x["state"].shape[:2]
        visible = self._visible(x)
        first = visible.float().argmax(dim=1)  # the first unit the current one reads
        is_first = x["is_first"][:, -1] if x["is_first"] is not None else torch.zeros(b, dtype=torch.bool)
        hashes = [[self._unit_hash(x, r, u) for u in range(units) if visible[r, u]] for r in range(b)]
        extras = {WORLD_ERROR_KEY: self._world_errors(x, hashes)} if self._world_step else {}

        # rows with a cache entry, grouped by cached length; the others take the full forward
        groups: dict[int, list[tuple[int, _Entry | None]]] = {}
        misses = []
        for r in range(b):
            entry, hit = None, False
            if self.use_cache and len(hashes[r]) == 1:
                hit = True  # nothing to read but the unit itself
            elif self.use_cache:
                entry = self._entries.get(self._chain(hashes[r][:-1]))
                if entry is not None:
                    hist = x["action"][r, int(first[r]) : units - 1]
                    hit = hist.shape == entry.actions.shape and torch.allclose(hist, entry.actions, atol=1e-6, rtol=0)
            if hit:
                groups.setdefault(0 if entry is None else entry.index.numel(), []).append((r, entry))
            else:
                misses.append(r)

        chunk = torch.zeros(b, cfg.m, cfg.action_dim, dtype=x["action"].dtype)
        world: dict[str, torch.Tensor] = {}
        fresh: dict[int, _Entry] = {}

        def place(rows, part, entries, pred):
            chunk[rows] = part
            for r, e in zip(rows.tolist(), entries):
                if e is not None:
                    fresh[r] = e
            for cam, value in pred.items():
                world.setdefault(cam, torch.zeros(b, *value.shape[1:], dtype=value.dtype))[rows] = value

        for members in groups.values():
            rows = torch.tensor([r for r, _ in members])
            place(rows, *self._cached_step(x, rows, [e for _, e in members], is_first[rows]))
            self.stats["cached"] += len(rows)
        if misses:
            rows = torch.tensor(misses)
            self.stats["uncached"] += len(rows)
            place(rows, *self._uncached_step(x, rows, visible[rows], is_first[rows]))

        if self.use_cache:
            for r, entry in fresh.items():
                if len(hashes[r]) > 1:
                    self._entries.pop(self._chain(hashes[r][:-1]), None)
                if entry.units < cfg.units:  # a full context can never be extended: it slides
                    self._entries[self._chain(hashes[r])] = entry
            while len(self._entries) > self.max_entries:
                self._entries.pop(next(iter(self._entries)))
        if self._world_step:
            for r in range(b):
                self._world[hashes[r][-1]] = {cam: world[cam][r] for cam in world}
            while len(self._world) > self.max_entries:
                self._world.pop(next(iter(self._world)))
            for cam, value in world.items():
                extras[(*WORLD_PRED_KEY, cam)] = value.reshape(*x["lead"], *value.shape[1:])
        return chunk.reshape(*x["lead"], *chunk.shape[1:]), extras

    def _world_errors(self, x: dict, hashes: list[list[bytes]]) -> torch.Tensor:
        """MSE of the last world prediction against the observation that came (NaN where none)."""
        b = x["state"].shape[0]
        err = torch.full((b,), float("nan"))
        for r in range(b):
            if len(hashes[r]) < 2 or hashes[r][-2] not in self._world:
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

    # -- the two paths -----------------------------------------------------
    def _unit_index(self, unit: int, types) -> torch.Tensor:
        """Positions (= full-layout indices) of the given token types of unit ``unit``."""
        idx = [torch.arange(self.layout.slice(t).start, self.layout.slice(t).stop) for t in types]
        return torch.cat(idx) + unit * self.layout.size

    def _run_tokens(self, tokens, q_index, past, k_index, key_ok, q_ok=None):
        """Backbone on query tokens ``[B, t, w]`` over cached keys; returns (hidden, new K/V per layer).

        ``key_ok [B, Lp]`` / ``q_ok [B, t]`` are False for keys nobody may read
        (padded action inputs); every token still reads itself.
        """
        every = torch.cat([k_index, q_index])
        if q_ok is None:
            q_ok = torch.ones(len(tokens), len(q_index), dtype=torch.bool)
        mask = self._full_mask[q_index][:, every].unsqueeze(0)
        mask = mask & torch.cat([key_ok, q_ok], 1)[:, None, :]
        mask = mask | (every[None, :] == q_index[:, None]).unsqueeze(0)
        rec = KVRecorder(past, self._cfg.depth)
        hidden = self.model.backbone(tokens, mask.unsqueeze(1), q_index.expand(len(tokens), -1), cache=rec)
        return hidden, rec.new

    @staticmethod
    def _rows(x: dict, rows: torch.Tensor, last_only: bool) -> dict:
        pick = (lambda v: v[rows][:, -1:]) if last_only else (lambda v: v[rows])
        out = {}
        for k, v in x.items():
            if k == "lead" or v is None:
                out[k] = v
            elif isinstance(v, dict):
                out[k] = {c: pick(t) for c, t in v.items()}
            else:
                out[k] = pick(v)
        return out

    def _cached_step(self, x: dict, rows: torch.Tensor, entries: list, is_first: torch.Tensor):
        """Agent step over cached history, then the fill step."""
        model, lay, cfg = self.model, self.layout, self._cfg
        cur = self._rows(x, rows, last_only=True)
        cur["action"] = torch.zeros_like(cur["action"])
        n_rows = len(rows)
        unit = 0 if entries[0] is None else entries[0].units
        if entries[0] is None:
            past, k_index = None, torch.zeros(0, dtype=torch.long)
            key_ok = torch.zeros(n_rows, 0, dtype=torch.bool)
            prev_actions = cur["action"][:, :0]
        else:
            past = [(torch.stack([e.keys[i] for e in entries]), torch.stack([e.values[i] for e in entries]))
                    for i in range(cfg.depth)]
            k_index = entries[0].index
            key_ok = torch.stack([e.key_ok for e in entries])
            prev_actions = torch.stack([e.actions for e in entries])
        types = (Token.G, Token.S, Token.O, Token.AP)
        tokens = model.embed(cur, parts=types).reshape(n_rows, -1, cfg.width)
        q_index = self._unit_index(unit, types)
        hidden, new = self._run_tokens(tokens, q_index, past, k_index, key_ok)
        keep = len(q_index) - lay.m  # G, S, O are kept; the A_p queries are not
        decoded = model.decode_actions(hidden[:, keep:])
        chunk = self._chunk(decoded)
        kept = [(k[:, :, :keep], v[:, :, :keep]) for k, v in new]
        if past is not None:
            kept = [(torch.cat([pk, k], 2), torch.cat([pv, v], 2)) for (pk, pv), (k, v) in zip(past, kept)]
        partial = [
            _Entry(
                keys=[k[j] for k, _ in kept], values=[v[j] for _, v in kept],
                index=torch.cat([k_index, q_index[:keep]]),
                key_ok=torch.cat([key_ok[j], torch.ones(keep, dtype=torch.bool)]),
                units=unit, actions=prev_actions[j],
            )
            for j in range(n_rows)
        ]
        actions, a_pad = self._unit_actions(chunk, is_first)
        entries_out, world = self._fill(cur, partial, actions, a_pad)
        return chunk, entries_out, world

    def _uncached_step(self, x: dict, rows: torch.Tensor, visible: torch.Tensor, is_first: torch.Tensor):
        """The full forward for rows without a cache entry; builds their entries when caching."""
        model, lay, cfg = self.model, self.layout, self._cfg
        sub = self._rows(x, rows, last_only=False)
        b, units = sub["state"].shape[:2]
        rec = KVRecorder(None, cfg.depth) if self.use_cache else None
        out = model.run(sub, cache=rec)
        chunk = self._chunk({k: v[:, -1] for k, v in out.items() if k in ("action", "gripper_logit")})
        actions, a_pad = self._unit_actions(chunk, is_first)
        if not self.use_cache:
            world = {}
            if self._world_step:
                sub["action"] = sub["action"].clone()
                sub["action"][:, -1] = actions
                pad = sub["action_is_pad"]
                sub["action_is_pad"] = (torch.zeros(b, units, lay.m, dtype=torch.bool) if pad is None else pad.clone())
                sub["action_is_pad"][:, -1] = a_pad
                out2 = model.run(sub)
                world = {cam: out2[cam][:, -1] for cam in cfg.cameras}
            return chunk, [None] * b, world
        # keep the G, S, A, O keys of the visible history and G, S, O of the current unit
        positions = model.positions(sub)
        types = torch.tensor([int(t) for t in lay.types()] * units)
        unit_of = torch.arange(units).repeat_interleave(lay.size)
        cached = torch.isin(types, torch.tensor([int(t) for t in _CACHED]))
        cached &= ~((unit_of == units - 1) & (types == int(Token.A)))
        key_ok = torch.ones(b, units, lay.size, dtype=torch.bool)
        if sub["action_is_pad"] is not None:
            key_ok[:, :, lay.slice(Token.A)] = ~sub["action_is_pad"]
        key_ok = key_ok.reshape(b, -1)
        partial = []
        for j in range(b):
            idx = (cached & visible[j].repeat_interleave(lay.size)).nonzero().squeeze(-1)
            first = int(visible[j].float().argmax())
            partial.append(
                _Entry(
                    keys=[k[j][:, idx] for k, _ in rec.new], values=[v[j][:, idx] for _, v in rec.new],
                    index=positions[j, idx], key_ok=key_ok[j, idx],
                    units=int(visible[j].sum()) - 1, actions=sub["action"][j, first : units - 1],
                )
            )
        entries_out: list = [None] * b
        world: dict[str, torch.Tensor] = {}
        by_len: dict[int, list[int]] = {}
        for j, e in enumerate(partial):
            by_len.setdefault(e.index.numel(), []).append(j)
        for members in by_len.values():
            idx = torch.tensor(members)
            cur = self._rows(sub, idx, last_only=True)
            got, pred = self._fill(cur, [partial[j] for j in members], actions[idx], a_pad[idx])
            for j, e in zip(members, got):
                entries_out[j] = e
            for cam, value in pred.items():
                world.setdefault(cam, torch.zeros(b, *value.shape[1:], dtype=value.dtype))[idx] = value
        return chunk, entries_out, world

    def _fill(self, cur: dict, partial: list, actions: torch.Tensor, a_pad: torch.Tensor):
        """Embed Â_i into the A slot over a cache that holds everything else the unit reads.

        ``cur`` holds the rows' current unit (``[B', 1, ...]``); returns the
        finished entries (in layout order) and, with the world step, the
        predicted next observation chunk per camera.
        """
        model, lay, cfg = self.model, self.layout, self._cfg
        n_rows = len(partial)
        past = [(torch.stack([e.keys[i] for e in partial]), torch.stack([e.values[i] for e in partial]))
                for i in range(cfg.depth)]
        k_index = partial[0].index
        key_ok = torch.stack([e.key_ok for e in partial])
        unit = partial[0].units
        cur = dict(cur, action=actions.unsqueeze(1))
        types = (Token.A, Token.OP) if self._world_step else (Token.A,)
        tokens = model.embed(cur, parts=types).reshape(n_rows, -1, cfg.width)
        q_index = self._unit_index(unit, types)
        q_ok = torch.cat([~a_pad, torch.ones(n_rows, len(q_index) - lay.m, dtype=torch.bool)], 1)
        hidden, new = self._run_tokens(tokens, q_index, past, k_index, key_ok, q_ok)
        world = {}
        if self._world_step:
            op = hidden[:, lay.m :].reshape(n_rows, 1, -1, cfg.width)
            world = {cam: v[:, 0] for cam, v in model.decode_observations(op).items()}
        index = torch.cat([k_index, q_index[: lay.m]])
        order = index.argsort()  # layout order, so equal-length entries share one index
        out = []
        for j, e in enumerate(partial):
            keys = [torch.cat([pk[j], k[j, :, : lay.m]], 1)[:, order] for (pk, _), (k, _) in zip(past, new)]
            values = [torch.cat([pv[j], v[j, :, : lay.m]], 1)[:, order] for (_, pv), (_, v) in zip(past, new)]
            out.append(
                _Entry(
                    keys=keys, values=values, index=index[order],
                    key_ok=torch.cat([key_ok[j], ~a_pad[j]])[order],
                    units=unit + 1, actions=torch.cat([e.actions, actions[j : j + 1]]),
                )
            )
        return out, world

    # -- TensorDict API ----------------------------------------------------
    def forward(self, tensordict: TensorDictBase, *, tensordict_out: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        chunk, extras = self._act(tensordict)
        out = TensorDict({}, batch_size=chunk.shape[:-2], device=chunk.device)
        self._set_action(out, chunk=chunk)
        for key, value in extras.items():
            out.set(key, value)
        return self._output_tensordict(tensordict, out, tensordict_out)
