"""WorldAgen: one Transformer, an agent head and a world-model head, over trajectory units.

Read top to bottom: the inputs are checked (:meth:`WorldAgen.read`), every
unit becomes ``G, S_i, A_i, O_i, O_p, A_p`` tokens (:meth:`WorldAgen.embed`),
the backbone runs under the mixed unidirectional mask
(:mod:`worldagen_rl.models.mask`), and the A_p / O_p outputs go to the heads.

Inputs (``[*B, N]`` units, as ``worldagen_rl.keys`` lays them out)::

    unit/observation/<camera>   uint8 [*B, N, n, 3, H, W]
    unit/observation/state      float [*B, N, n, S]
    unit/action                 float [*B, N, m, A]   (zeros where acting)
    unit/executed_action        float [*B, N, m, A]   optional: what the A slots read instead of
                                unit/action (training on demos whose labels are not what was executed)
    unit/instruction_embedding  float [*B, N, E]
    unit/action_is_pad          bool  [*B, N, m]      optional
    unit/is_first               bool  [*B, N]         optional: no reading across an episode start
    unit/is_pad                 bool  [*B, N]         optional: empty history slots
    unit/features/<camera>      float [*B, N, n, P_e, D_e]  optional, frozen encoder only: the
                                patch encoder's tokens, read instead of the pixels (a feature cache)

Outputs::

    unit/pred/action            float [*B, N, m, A]   arm tanh; gripper 2*sigmoid(logit)-1
    unit/pred/gripper_logit     float [*B, N, m]
    unit/pred/<camera>          float [*B, N, n, P, p*p*3]   (world_model=True)
    unit/pred/vector            float [*B, N, n, D]   (vector_dim > 0)
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from worldagen_rl.errors import CheckpointError
from worldagen_rl.io import describe_mismatch, load_model_state
from worldagen_rl.keys import UNIT, unit_key
from worldagen_rl.models.backbone import Backbone, KVRecorder
from worldagen_rl.models.config import WorldAgenConfig
from worldagen_rl.models.encoders import ArmGripperEncoder, ImageEncoder
from worldagen_rl.models.heads import ActionHead, WorldHead
from worldagen_rl.models.mask import Token, UnitLayout, batch_mask

__all__ = ["WorldAgen", "unit_positions"]

OBS = "observation"
PRED = "pred"
FEATURES = "features"
_OPTIONAL = ("action_is_pad", "is_first", "is_pad", "executed_action")


def unit_positions(is_pad: torch.Tensor | None, is_first: torch.Tensor | None, batch: int, units: int, device=None):
    """Index of every unit among the real (not padded) units of its episode segment, ``[B, N]``.

    A token's position is ``unit_position * tokens_per_unit + its offset in the
    unit``, so padded history slots and a window's start do not shift it, and
    the acting cache and the full forward give every token the same position.

    Examples:
        >>> unit_positions(torch.tensor([[True, False, False]]), None, 1, 3).tolist()
        [[0, 0, 1]]
        >>> unit_positions(None, torch.tensor([[False, True, False]]), 1, 3).tolist()
        [[0, 0, 1]]
    """
    real = torch.ones(batch, units, dtype=torch.long, device=device)
    if is_pad is not None:
        real = (~is_pad.reshape(batch, units)).long()
    before = torch.cumsum(real, dim=1) - real
    if is_first is not None:
        first = is_first.reshape(batch, units)
        # real units before the latest episode start at or before each unit
        start = torch.where(first, before, torch.zeros_like(before))
        start = torch.cummax(start, dim=1).values
        before = before - start
    return before


class WorldAgen(TensorDictModuleBase):
    """The WorldAgen model as a TensorDict module.

    Args:
        config: the sizes and switches (:class:`~worldagen_rl.models.config.WorldAgenConfig`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from worldagen_rl.models.config import tiny
        >>> model = WorldAgen(tiny(depth=1))
        >>> td = model.dummy_input(batch=2)
        >>> out = model(td)
        >>> out["unit", "pred", "action"].shape
        torch.Size([2, 3, 5, 7])
        >>> out["unit", "pred", "image"].shape
        torch.Size([2, 3, 1, 16, 768])
    """

    def __init__(self, config: WorldAgenConfig):
        super().__init__()
        if not isinstance(config, WorldAgenConfig):
            raise TypeError(f"config must be a WorldAgenConfig, got {type(config).__name__}")
        self.config = config
        self.layout = UnitLayout.from_config(config)
        c, w = config, config.width
        self.image_encoder = ImageEncoder(c) if c.cameras else None
        self.state_encoder = ArmGripperEncoder(c.state_dim, w, c.gripper)
        self.action_encoder = ArmGripperEncoder(c.action_dim, w, c.gripper)
        self.instruction_proj = nn.Linear(c.instruction_dim, w)
        self.type_embedding = nn.Parameter(torch.randn(len(Token), w) * 0.02)
        self.frame_embedding = nn.Parameter(torch.randn(c.n, w) * 0.02)
        self.action_embedding = nn.Parameter(torch.randn(c.m, w) * 0.02)
        self.obs_embedding = nn.Parameter(torch.randn(max(c.obs_tokens, 1), w) * 0.02)
        # placeholders: learned queries initialised at zero + a position embedding per query
        self.action_query = nn.Parameter(torch.zeros(c.m, w))
        self.action_query_pos = nn.Parameter(torch.randn(c.m, w) * 0.02)
        if c.world_model:
            self.obs_query = nn.Parameter(torch.zeros(c.n * c.obs_tokens, w))
            self.obs_query_pos = nn.Parameter(torch.randn(c.n * c.obs_tokens, w) * 0.02)
        self.backbone = Backbone(c, max_positions=c.units * self.layout.size)
        self.action_head = ActionHead(w, c.arm_dim, c.gripper)
        self.world_head = WorldHead(c) if c.world_model else None
        if c.vector_dim:
            self.vector_head = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, w), nn.GELU(), nn.Linear(w, c.vector_dim))
        self.in_keys = self.input_keys(optional=False)
        self.out_keys = self.output_keys()

    # -- keys ----------------------------------------------------------------
    def input_keys(self, optional: bool = True) -> list:
        """The keys the model reads (with the optional pad / start flags when ``optional``)."""
        keys = [unit_key(OBS, cam) for cam in self.config.cameras]
        keys += [unit_key(OBS, "state"), unit_key("action"), unit_key("instruction_embedding")]
        if optional:
            keys += [unit_key("action_is_pad"), unit_key("is_first"), unit_key("is_pad"), unit_key("executed_action")]
        return keys

    def output_keys(self) -> list:
        """The keys the model writes."""
        keys = [unit_key(PRED, "action")]
        if self.config.gripper:
            keys.append(unit_key(PRED, "gripper_logit"))
        if self.config.world_model:
            keys += [unit_key(PRED, cam) for cam in self.config.cameras]
        if self.config.vector_dim:
            keys.append(unit_key(PRED, "vector"))
        return keys

    def _expected(self) -> dict:
        c = self.config
        # the action comes first: its leading dims [*B, N] are what the others are checked against
        spec = {unit_key("action"): ((c.m, c.action_dim), "float")}
        spec[unit_key("executed_action")] = ((c.m, c.action_dim), "float")
        spec[unit_key(OBS, "state")] = ((c.n, c.state_dim), "float")
        spec.update({unit_key(OBS, cam): ((c.n, 3, c.image_size, c.image_size), "uint8") for cam in c.cameras})
        spec[unit_key("instruction_embedding")] = ((c.instruction_dim,), "float")
        spec[unit_key("action_is_pad")] = ((c.m,), "bool")
        spec[unit_key("is_first")] = ((), "bool")
        spec[unit_key("is_pad")] = ((), "bool")
        if c.cameras:
            grid = (c.image_size // c.encoder_patch_size) ** 2
            for cam in c.cameras:
                spec[unit_key(FEATURES, cam)] = ((c.n, grid, c.encoder_width), "float")
        return spec

    def uses_features(self, tensordict: TensorDictBase) -> bool:
        """Whether the batch carries precomputed patch-encoder features for every camera."""
        cams = self.config.cameras
        found = [tensordict.get(unit_key(FEATURES, cam), None) is not None for cam in cams]
        if not any(found):
            return False
        if not self.config.freeze_encoder:
            raise ValueError(
                f"WorldAgen input {unit_key(FEATURES, cams[0])}: precomputed features need a frozen "
                "image encoder (freeze_encoder=True); a trainable encoder must see the pixels"
            )
        if not all(found):
            missing = [unit_key(FEATURES, c) for c, f in zip(cams, found) if not f]
            raise KeyError(f"WorldAgen: features for some cameras but not {missing}")
        return True

    # -- reading -------------------------------------------------------------
    def read(self, tensordict: TensorDictBase) -> dict:
        """Check and gather the inputs, ``*B`` flattened to one batch dim.

        Returns:
            a dict with ``images`` ({camera: [B, N, n, 3, H, W]}), ``state``,
            ``action`` (what the A slots read: ``unit/executed_action`` where
            the batch has it, else ``unit/action``), ``instruction``, the optional ``action_is_pad``,
            ``is_first``, ``is_pad`` (or ``None``), and ``lead`` (the ``*B`` shape).

        Raises:
            KeyError: a required key is missing (the key is named).
            ValueError: a wrong shape or dtype (the key, expected and actual
                shape and dtype are named).
        """
        if not isinstance(tensordict, TensorDictBase):
            raise TypeError(f"WorldAgen: expected a TensorDict of {UNIT!r} inputs, got a {type(tensordict).__name__}")
        spec = self._expected()
        features = bool(self.config.cameras) and self.uses_features(tensordict)
        lead = None
        values = {}
        for key, (suffix, kind) in spec.items():
            is_image = key in {unit_key(OBS, cam) for cam in self.config.cameras}
            optional = key[-1] in _OPTIONAL or key[1] == FEATURES or (features and is_image)
            value = tensordict.get(key, None)
            if value is None:
                if optional:
                    values[key] = None
                    continue
                raise KeyError(f"WorldAgen: missing input {key}; it reads {self.input_keys(optional=False)}")
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"WorldAgen input {key}: expected a tensor, got {type(value).__name__}")
            ok_dtype = {
                "uint8": value.dtype == torch.uint8,
                "float": value.dtype.is_floating_point,
                "bool": value.dtype == torch.bool,
            }[kind]
            nd = len(suffix)
            shape = tuple(value.shape)
            this_lead = shape[: len(shape) - nd] if nd else shape
            ok_shape = len(shape) >= nd + 2 and shape[len(shape) - nd :] == suffix
            if ok_shape and lead is not None:
                ok_shape = this_lead == lead
            if not (ok_dtype and ok_shape):
                expect_lead = "*B, N" if lead is None else ", ".join(map(str, lead))
                expected = f"[{expect_lead}{', ' if suffix else ''}{', '.join(map(str, suffix))}]"
                raise ValueError(
                    f"WorldAgen input {key}: expected shape {expected} ({kind}), "
                    f"got {list(shape)} ({str(value.dtype).replace('torch.', '')})"
                )
            lead = this_lead if lead is None else lead
            values[key] = value
        *batch, units = lead
        if 0 in lead:
            raise ValueError(f"WorldAgen: an empty batch (leading shape {list(lead)}): expected at least one window of one unit")
        if units > self.config.units:
            raise ValueError(
                f"WorldAgen: {units} units in the input, the config allows at most units={self.config.units}"
            )
        b = 1
        for d in batch:
            b *= d

        def flat(v):
            return None if v is None else v.reshape(b, units, *v.shape[len(lead) :])

        c = self.config
        return dict(
            lead=tuple(batch),
            images=None if features else {cam: flat(values[unit_key(OBS, cam)]) for cam in c.cameras},
            features={cam: flat(values[unit_key(FEATURES, cam)]).float() for cam in c.cameras} if features else None,
            state=flat(values[unit_key(OBS, "state")]).float(),
            action=flat(values[unit_key("executed_action")] if values[unit_key("executed_action")] is not None
                        else values[unit_key("action")]).float(),
            instruction=flat(values[unit_key("instruction_embedding")]).float(),
            action_is_pad=flat(values[unit_key("action_is_pad")]),
            is_first=flat(values[unit_key("is_first")]),
            is_pad=flat(values[unit_key("is_pad")]),
        )

    # -- tokens --------------------------------------------------------------
    def embed_instruction(self, instruction: torch.Tensor) -> torch.Tensor:
        """``[B, N, E]`` -> G tokens ``[B, N, 1, w]``."""
        return (self.instruction_proj(instruction) + self.type_embedding[Token.G]).unsqueeze(2)

    def embed_state(self, state: torch.Tensor) -> torch.Tensor:
        """``[B, N, n, S]`` -> S tokens ``[B, N, n, w]``."""
        return self.state_encoder(state) + self.frame_embedding + self.type_embedding[Token.S]

    def embed_action(self, action: torch.Tensor) -> torch.Tensor:
        """``[B, N, m, A]`` -> A tokens ``[B, N, m, w]``."""
        return self.action_encoder(action) + self.action_embedding + self.type_embedding[Token.A]

    def embed_observation(self, images: dict | None, features: dict | None = None) -> torch.Tensor:
        """``{camera: uint8 [B, N, n, 3, H, W]}`` (or precomputed ``features``) -> O tokens
        ``[B, N, n*C*R, w]`` (frame-major)."""
        source = features if features is not None else images
        first = source[self.config.cameras[0]]
        b, units, n = first.shape[:3]
        stacked = torch.stack([source[cam] for cam in self.config.cameras], dim=3).flatten(0, 2)
        if features is None:
            stacked = self.image_encoder.patch_tokens(stacked)
        tokens = self.image_encoder.encode_patches(stacked).reshape(b, units, n, self.config.obs_tokens, -1)
        tokens = tokens + self.obs_embedding + self.frame_embedding[:, None] + self.type_embedding[Token.O]
        return tokens.reshape(b, units, n * self.config.obs_tokens, -1)

    @torch.no_grad()
    def image_features(self, images: dict) -> dict:
        """The frozen patch encoder on ``{camera: uint8 [..., 3, H, W]}`` -> ``{camera: [..., P_e, D_e]}``.

        Store these beside the trajectories (``unit/features/<camera>`` in a
        batch) and training reads tokens, not pixels.
        """
        cams = self.config.cameras
        lead = images[cams[0]].shape[:-3]
        x = torch.stack([images[cam].reshape(-1, *images[cam].shape[-3:]) for cam in cams], dim=1)
        tokens = self.image_encoder.patch_tokens(x)
        return {cam: tokens[:, i].reshape(*lead, *tokens.shape[2:]) for i, cam in enumerate(cams)}

    def obs_queries(self, b: int, units: int) -> torch.Tensor:
        """O_p tokens ``[B, N, n*C*R, w]``."""
        q = self.obs_query + self.obs_query_pos + self.type_embedding[Token.OP]
        return q.expand(b, units, -1, -1)

    def action_queries(self, b: int, units: int) -> torch.Tensor:
        """A_p tokens ``[B, N, m, w]``."""
        q = self.action_query + self.action_query_pos + self.type_embedding[Token.AP]
        return q.expand(b, units, -1, -1)

    def embed(self, x: dict, parts: tuple[Token, ...] | None = None) -> torch.Tensor:
        """Tokens of every unit in layout order, ``[B, N, T, w]``.

        Args:
            x: the output of :meth:`read` (or the same fields).
            parts: the token types to build (layout order kept); all by default.
        """
        b, units = x["state"].shape[:2]
        parts = tuple(t for t, _ in self.layout.counts()) if parts is None else parts
        build = {
            Token.G: lambda: self.embed_instruction(x["instruction"]),
            Token.S: lambda: self.embed_state(x["state"]),
            Token.A: lambda: self.embed_action(x["action"]),
            Token.O: lambda: self.embed_observation(x["images"], x.get("features")),
            Token.OP: lambda: self.obs_queries(b, units),
            Token.AP: lambda: self.action_queries(b, units),
        }
        return torch.cat([build[t]() for t, _ in self.layout.counts() if t in parts], dim=2)

    def positions(self, x: dict) -> torch.Tensor:
        """Position of every token, ``[B, N * T]``."""
        b, units = x["state"].shape[:2]
        unit_pos = unit_positions(x["is_pad"], x["is_first"], b, units, x["state"].device)
        offsets = torch.arange(self.layout.size, device=unit_pos.device)
        return (unit_pos[:, :, None] * self.layout.size + offsets).reshape(b, -1)

    # -- heads ---------------------------------------------------------------
    def decode_actions(self, tokens: torch.Tensor) -> dict:
        """A_p outputs ``[..., m, w]`` -> ``action`` ``[..., m, A]`` and ``gripper_logit``."""
        arm, logit = self.action_head(tokens)
        if logit is None:
            return {"action": arm}
        return {"action": torch.cat([arm, torch.tanh(logit / 2).unsqueeze(-1)], -1), "gripper_logit": logit}

    def decode_observations(self, tokens: torch.Tensor) -> dict:
        """O_p outputs ``[B, N, n*C*R, w]`` -> ``{camera: [B, N, n, P, p*p*3]}``."""
        c = self.config
        b, units = tokens.shape[:2]
        x = tokens.reshape(b * units * c.n, len(c.cameras), c.resampler_tokens, -1)
        patches = self.world_head(x).reshape(b, units, c.n, len(c.cameras), c.patches, c.patch_dim)
        return {cam: patches[:, :, :, i] for i, cam in enumerate(c.cameras)}

    # -- forward -------------------------------------------------------------
    def token_index(self, units: int, world: bool = True) -> torch.Tensor:
        """Full-layout indices of the tokens a forward builds (without O_p when ``world=False``)."""
        types = list(self.layout.types()) * units  # built on the host: no tensor is read back
        return torch.tensor([i for i, t in enumerate(types) if world or t != Token.OP], dtype=torch.long)

    def run(self, x: dict, cache: KVRecorder | None = None, world: bool = True) -> dict:
        """The full (uncached) forward on gathered inputs; returns prediction tensors ``[B, N, ...]``.

        With ``world=False`` the O_p queries are left out of the sequence and
        the world head does not run (no other token reads O_p, so the action
        predictions are the same): the agent step alone, as acting uses it.
        """
        b, units = x["state"].shape[:2]
        world = world and self.config.world_model
        parts = tuple(t for t, _ in self.layout.counts() if world or t != Token.OP)
        tokens = self.embed(x, parts=parts).reshape(b, -1, self.config.width)
        mask = batch_mask(
            self.layout, units, mode=self.config.mask, is_pad=x["is_pad"],
            action_is_pad=x["action_is_pad"], is_first=x["is_first"],
        )
        if mask.shape[0] != b:
            mask = mask.expand(b, -1, -1, -1)
        positions = self.positions(x)
        if self.config.world_model and not world:
            keep = self.token_index(units, world=False).to(mask.device, non_blocking=True)
            mask = mask[:, :, keep][:, :, :, keep]
            positions = positions[:, keep]
        hidden = self.backbone(tokens, mask, positions, cache=cache)
        hidden = hidden.reshape(b, units, -1, self.config.width)
        out = self.decode_actions(hidden[:, :, -self.config.m :])  # A_p closes every unit
        if world:
            obs_queries = hidden[:, :, self.layout.slice(Token.OP)]
            out.update(self.decode_observations(obs_queries))
            if self.config.vector_dim:
                frames = obs_queries.reshape(b, units, self.config.n, self.config.obs_tokens, -1).mean(3)
                out["vector"] = self.vector_head(frames)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = self.read(tensordict)
        out = self.run(x)
        units = x["state"].shape[1]
        for name, value in out.items():
            tensordict.set(unit_key(PRED, name), value.reshape(*x["lead"], units, *value.shape[2:]))
        return tensordict

    # -- helpers -------------------------------------------------------------
    def dummy_input(self, batch: int = 2, units: int | None = None, seed: int = 0) -> TensorDictBase:
        """Random inputs of the right keys, shapes and dtypes (tests, benchmarks, doctests)."""
        from tensordict import TensorDict

        c = self.config
        units = c.units if units is None else units
        g = torch.Generator().manual_seed(seed)
        data = {
            OBS: {
                cam: torch.randint(0, 256, (batch, units, c.n, 3, c.image_size, c.image_size), generator=g, dtype=torch.uint8)
                for cam in c.cameras
            },
            "action": torch.rand(batch, units, c.m, c.action_dim, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(batch, units, c.m, dtype=torch.bool),
            "instruction_embedding": torch.randn(batch, units, c.instruction_dim, generator=g),
            "is_first": torch.zeros(batch, units, dtype=torch.bool),
            "target": {
                cam: torch.randint(0, 256, (batch, units, c.n, 3, c.image_size, c.image_size), generator=g, dtype=torch.uint8)
                for cam in c.cameras
            },
            "target_is_pad": torch.zeros(batch, units, dtype=torch.bool),
        }
        if c.vector_dim:
            data["target"]["vector"] = torch.randn(batch, units, c.n, c.vector_dim, generator=g)
        data[OBS]["state"] = torch.randn(batch, units, c.n, c.state_dim, generator=g)
        return TensorDict({"unit": TensorDict(data, batch_size=[batch, units])}, batch_size=[batch])

    def actor(self, **kwargs):
        """The acting policy: a :class:`~worldagen_rl.models.actor.WorldAgenActor` over this model.

        Keyword arguments go to :class:`~worldagen_rl.models.actor.WorldAgenActor`.
        """
        from worldagen_rl.models.actor import WorldAgenActor

        return WorldAgenActor(self, **kwargs)

    def num_parameters(self, trainable: bool = False) -> int:
        """Parameter count (all, or only those with ``requires_grad``)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable)

    # -- checkpoints ---------------------------------------------------------
    def save(self, folder: str | Path) -> Path:
        """Write ``model.safetensors`` and ``config.json`` into ``folder``."""
        from safetensors.torch import save_model

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.config.save(folder / "config.json")
        save_model(self, str(folder / "model.safetensors"))
        return folder

    @classmethod
    def load(cls, folder: str | Path, map_location: str = "cpu") -> "WorldAgen":
        """Rebuild a model written by :meth:`save` (weights loaded strictly).

        Raises:
            CheckpointError: a missing, truncated or unreadable file, or weights
                that do not match the config (the file and the tensors are named).
        """
        from safetensors import SafetensorError
        from safetensors.torch import load_model


        folder = Path(folder)
        config_file, file = folder / "config.json", folder / "model.safetensors"
        try:
            config = WorldAgenConfig.load(config_file)
        except (OSError, ValueError, TypeError) as err:  # JSONDecodeError is a ValueError
            raise CheckpointError(f"{config_file}: unreadable model config ({err})") from None
        model = cls(config)
        if not file.is_file():
            raise CheckpointError(f"{file}: no such checkpoint file")
        try:
            # safetensors' own loader: it knows the tensors save_model left out as shared
            load_model(model, str(file), strict=True, device=map_location)
        except (SafetensorError, OSError) as err:
            raise CheckpointError(f"{file}: unreadable safetensors file, truncated or corrupt ({err})") from None
        except RuntimeError as err:
            what = describe_mismatch(model, load_model_state(file)) or " ".join(str(err).split())
            raise CheckpointError(f"{file}: does not match the model: {what}") from None
        return model
