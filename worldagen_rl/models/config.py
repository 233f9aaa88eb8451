"""The WorldAgen model configuration: one dataclass that checks itself.

Two presets: :func:`tiny` (trains on two CPU cores in minutes) and
:func:`paper` (the authors' CALVIN setting). Every other configuration is a
preset with fields replaced (``dataclasses.replace`` or :func:`preset`'s
keyword overrides), checked again in ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

BACKBONES = ("qwen3", "gpt2")
IMAGE_ENCODERS = ("conv", "vit")
TEXT_ENCODERS = ("learned", "minilm", "clip")
OBS_NORMS = ("raw", "patch")
MASK_MODES = ("strict", "reference")
#: how the backbone's attention runs (transformers' ``attn_implementation``)
ATTN_IMPLEMENTATIONS = ("sdpa", "eager", "flex_attention")


@dataclass
class WorldAgenConfig:
    """Sizes and switches of a :class:`~worldagen_rl.models.WorldAgen` model.

    Every field is checked in ``__post_init__``; a bad value raises a
    ``ValueError`` that names the field and the value.

    Args:
        backbone: ``"qwen3"`` or ``"gpt2"``: transformers' decoder blocks built
            from a config (random init). Defaults to ``"qwen3"``.
        backbone_path: a local folder with pretrained transformers weights for
            the backbone (its sizes must match this config), loaded strictly: a
            tensor missing (but the unused vocabulary table), unexpected (but a
            causal LM's ``lm_head``) or of another shape is an error naming it.
            Defaults to ``None``.
        depth: number of backbone blocks. Defaults to ``3``.
        width: backbone hidden size; every token has this width. Defaults to ``128``.
        heads: attention heads. Defaults to ``4``.
        kv_heads: key/value heads (grouped-query attention when < ``heads``;
            GPT-2 needs ``kv_heads == heads``). Defaults to ``4``.
        head_dim: size of one head (Qwen3 allows ``heads * head_dim != width``;
            GPT-2 needs equality). Defaults to ``32``.
        mlp_width: hidden size of the backbone MLP. Defaults to ``384``.
        n: observation chunk length (frames per unit). Defaults to ``1``.
        m: action chunk length. Defaults to ``5``.
        units: N, the most units a context holds (training window and acting
            history + current). Defaults to ``3``.
        causal: the unit layout's causal rule (DESIGN.md "Decisions"): ``True``
            builds each unit's observations from frames before its actions
            only. The model reads units either way; the transforms that cut
            them (:class:`~worldagen_rl.transforms.TrajectoryUnits`,
            :class:`~worldagen_rl.transforms.UnitHistory`) follow it, so it is
            part of the policy. Defaults to ``False``.
        cameras: camera names, as ``worldagen_rl.keys.CAMERA_KEYS`` spells them.
            Defaults to ``("image", "wrist_image")``.
        image_size: square input side in pixels. Defaults to ``64``.
        patch_size: side of the pixel patches the world head predicts.
            Defaults to ``16``.
        image_encoder: ``"conv"`` (a strided convolutional stem per camera) or
            ``"vit"`` (timm ViT blocks over patches, shared by the cameras).
            Defaults to ``"conv"``.
        encoder_width: width of the image encoder's tokens. Defaults to ``128``.
        encoder_depth: ViT blocks (``"vit"``) or convolutions (``"conv"``).
            Defaults to ``3``.
        encoder_heads: ViT heads (``"vit"`` only). Defaults to ``4``.
        encoder_patch_size: patch side of the ViT, or the total stride of the
            conv stem. Defaults to ``8``.
        encoder_kernel: kernel side of each stride-2 convolution of the conv
            stem: ``2`` cuts the image into disjoint patches, ``3`` or ``4``
            (padding 1) let each token see its neighbours' pixels. Defaults
            to ``2``.
        encoder_path: a local timm checkpoint (``.safetensors`` or ``.pth``) for
            the ViT, loaded strictly (a tensor missing, unexpected or of another
            shape is an error naming it); the encoder is then frozen. Defaults to ``None``.
        freeze_encoder: freeze the patch encoder (the resampler still
            trains). Defaults to ``False``; forced ``True`` with ``encoder_path``.
        resampler_tokens: Perceiver-resampler latents per camera and frame
            (tokens each camera contributes to O_i and to O_p). Defaults to ``4``.
        resampler_depth: Perceiver cross-attention layers. Defaults to ``1``.
        decoder_width: width of the world head's ViT decoder. Defaults to ``64``.
        decoder_depth: ViT blocks in the world head (the paper: 2). Defaults to ``2``.
        decoder_heads: heads of the world head's decoder. Defaults to ``4``.
        text_encoder: ``"learned"``, ``"minilm"`` or ``"clip"``: which
            :mod:`worldagen_rl.models.text` encoder produced the instruction
            embeddings. Defaults to ``"learned"``.
        instruction_dim: E, the size of an instruction embedding (minilm 384,
            CLIP ViT-B/32 512, learned: vocabulary size + 2). Defaults to ``16``.
        state_dim: S, the robot state size. Defaults to ``7``.
        vector_dim: D of ``("observation", "vector")`` (object poses); when > 0
            the world model also predicts the next chunk's vector (an MLP on
            each frame's O_p tokens; never an input). Defaults to ``0`` (off).
        action_dim: A, the action size. Defaults to ``7``.
        gripper: the last state and action dimension is a gripper (embedded
            apart, predicted as a logit). Defaults to ``True``.
        arm_weight: weight of ``loss_arm``. Defaults to ``1.0`` (authors' code).
        gripper_weight: weight of ``loss_gripper``. Defaults to ``0.01``.
        obs_weight: weight of ``loss_obs`` (lambda). Defaults to ``0.1``.
        obs_norm: ``"raw"`` pixel patches in [0, 1] (the authors) or
            ``"patch"``: each target patch normalised to zero mean and unit
            variance (MAE / Seer). Defaults to ``"raw"``.
        world_model: ``False`` is the paper's "without world modelling"
            ablation: the O_p tokens and the world head are removed (not just
            weighted by zero), so the backbone sees only the agent's tokens.
            Defaults to ``True``.
        mask: ``"strict"`` (nothing the world model reads ever reads the
            instruction) or ``"reference"`` (the authors' layout: action
            inputs read the instruction). Defaults to ``"strict"``.
        dropout: dropout in the backbone attention. Defaults to ``0.0``.
        attn_implementation: how the backbone's attention runs: ``"sdpa"``
            (``scaled_dot_product_attention`` with the boolean mask),
            ``"eager"`` (matmul + softmax with the mask as an additive float
            mask) or ``"flex_attention"`` (``torch.nn.attention.flex_attention``,
            compiled, with a block mask built from the same boolean mask; no
            dropout; Qwen3 only; torch has no FlexAttention backward on the
            CPU, so there it only acts). All give the same outputs. Defaults
            to ``"sdpa"``.

    Examples:
        >>> cfg = WorldAgenConfig(width=64, heads=2, kv_heads=2, head_dim=32)
        >>> cfg.tokens_per_unit
        28
        >>> WorldAgenConfig(n=6, m=5)
        Traceback (most recent call last):
        ...
        ValueError: WorldAgenConfig.n: must be <= m (5), got 6
    """

    backbone: str = "qwen3"
    backbone_path: str | None = None
    depth: int = 3
    width: int = 128
    heads: int = 4
    kv_heads: int = 4
    head_dim: int = 32
    mlp_width: int = 384
    n: int = 1
    m: int = 5
    units: int = 3
    causal: bool = False
    cameras: tuple[str, ...] = ("image", "wrist_image")
    image_size: int = 64
    patch_size: int = 16
    image_encoder: str = "conv"
    encoder_width: int = 128
    encoder_depth: int = 3
    encoder_heads: int = 4
    encoder_patch_size: int = 8
    encoder_kernel: int = 2
    encoder_path: str | None = None
    freeze_encoder: bool = False
    resampler_tokens: int = 4
    resampler_depth: int = 1
    decoder_width: int = 64
    decoder_depth: int = 2
    decoder_heads: int = 4
    text_encoder: str = "learned"
    instruction_dim: int = 16
    state_dim: int = 7
    vector_dim: int = 0
    action_dim: int = 7
    gripper: bool = True
    arm_weight: float = 1.0
    gripper_weight: float = 0.01
    obs_weight: float = 0.1
    obs_norm: str = "raw"
    world_model: bool = True
    mask: str = "strict"
    dropout: float = 0.0
    attn_implementation: str = "sdpa"

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        choices = {
            "backbone": BACKBONES,
            "image_encoder": IMAGE_ENCODERS,
            "text_encoder": TEXT_ENCODERS,
            "obs_norm": OBS_NORMS,
            "mask": MASK_MODES,
            "attn_implementation": ATTN_IMPLEMENTATIONS,
        }
        for name, allowed in choices.items():
            value = getattr(self, name)
            if value not in allowed:
                self._fail(name, f"must be one of {allowed}, got {value!r}")
        positive = (
            "depth width heads kv_heads head_dim mlp_width n m units image_size "
            "patch_size encoder_width encoder_depth encoder_heads encoder_patch_size "
            "resampler_tokens resampler_depth decoder_width decoder_depth "
            "decoder_heads instruction_dim state_dim action_dim"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                self._fail(name, f"must be a positive int, got {value!r}")
        if isinstance(self.vector_dim, bool) or not isinstance(self.vector_dim, int) or self.vector_dim < 0:
            self._fail("vector_dim", f"must be an int >= 0, got {self.vector_dim!r}")
        for name in ("causal", "world_model", "gripper", "freeze_encoder"):
            if not isinstance(getattr(self, name), bool):
                self._fail(name, f"must be a bool, got {getattr(self, name)!r}")
        if self.vector_dim and not self.world_model:
            self._fail("vector_dim", "the vector is a world-model target: needs world_model=True")
        if self.n > self.m:
            self._fail("n", f"must be <= m ({self.m}), got {self.n}")
        if self.heads % self.kv_heads:
            self._fail("kv_heads", f"must divide heads ({self.heads}), got {self.kv_heads}")
        if self.backbone == "gpt2":
            if self.kv_heads != self.heads:
                self._fail("kv_heads", f"gpt2 has no grouped-query attention: must equal heads ({self.heads}), got {self.kv_heads}")
            if self.heads * self.head_dim != self.width:
                self._fail("head_dim", f"gpt2 needs heads * head_dim == width ({self.width}), got {self.heads} * {self.head_dim}")
        if not self.cameras and self.world_model:
            self._fail("cameras", "the world model predicts camera frames: give at least one camera or set world_model=False")
        if len(set(self.cameras)) != len(self.cameras):
            self._fail("cameras", f"names must be distinct, got {self.cameras}")
        if self.image_size % self.patch_size:
            self._fail("patch_size", f"must divide image_size ({self.image_size}), got {self.patch_size}")
        if self.image_size % self.encoder_patch_size:
            self._fail("encoder_patch_size", f"must divide image_size ({self.image_size}), got {self.encoder_patch_size}")
        if self.image_encoder == "conv":
            stride = self.encoder_patch_size
            if stride & (stride - 1) or stride < 2:
                self._fail("encoder_patch_size", f"the conv stem halves the image per layer: must be a power of two >= 2, got {stride}")
        if self.encoder_kernel not in (2, 3, 4):
            self._fail("encoder_kernel", f"must be 2, 3 or 4 (stride-2 convolutions, padding 1 above 2), got {self.encoder_kernel!r}")
        if self.encoder_width % self.encoder_heads:
            self._fail("encoder_heads", f"must divide encoder_width ({self.encoder_width}), got {self.encoder_heads}")
        if self.decoder_width % self.decoder_heads:
            self._fail("decoder_heads", f"must divide decoder_width ({self.decoder_width}), got {self.decoder_heads}")
        if self.gripper and (self.action_dim < 2 or self.state_dim < 2):
            self._fail("gripper", f"needs action_dim and state_dim >= 2 (arm + gripper), got {self.action_dim}, {self.state_dim}")
        for name in ("arm_weight", "gripper_weight", "obs_weight"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value < 0:
                self._fail(name, f"must be a float >= 0, got {value!r}")
        if not 0.0 <= self.dropout < 1.0:
            self._fail("dropout", f"must be in [0, 1), got {self.dropout!r}")
        if self.attn_implementation == "flex_attention" and self.backbone == "gpt2":
            self._fail("attn_implementation", "transformers' GPT-2 has no 'flex_attention': use 'sdpa' or 'eager', or backbone='qwen3'")
        if self.attn_implementation == "flex_attention" and self.dropout:
            self._fail("attn_implementation", f"'flex_attention' has no attention dropout: needs dropout=0, got {self.dropout!r}")
        if self.encoder_path is not None:
            if self.image_encoder != "vit":
                self._fail("encoder_path", "pretrained weights are for the 'vit' image_encoder")
            self.freeze_encoder = True

    def _fail(self, name: str, why: str) -> None:
        raise ValueError(f"WorldAgenConfig.{name}: {why}")

    # -- derived sizes ------------------------------------------------------
    @property
    def obs_tokens(self) -> int:
        """Tokens one frame contributes (all cameras): ``len(cameras) * resampler_tokens``."""
        return len(self.cameras) * self.resampler_tokens

    @property
    def patches(self) -> int:
        """P, pixel patches per predicted frame."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def patch_dim(self) -> int:
        """Values in one predicted patch: ``patch_size ** 2 * 3``."""
        return self.patch_size**2 * 3

    @property
    def tokens_per_unit(self) -> int:
        """Tokens of one unit: G 1, S n, A m, O n*C*R, O_p n*C*R (if world model), A_p m."""
        from worldagen_rl.models.mask import UnitLayout

        return UnitLayout.from_config(self).size

    @property
    def arm_dim(self) -> int:
        """Action dimensions the tanh head predicts."""
        return self.action_dim - 1 if self.gripper else self.action_dim

    # -- (de)serialisation --------------------------------------------------
    def to_dict(self) -> dict:
        """A JSON-able dict of the fields (``cameras`` as a list)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not f.name.startswith("_")}
        out["cameras"] = list(self.cameras)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "WorldAgenConfig":
        """The inverse of :meth:`to_dict`; an unknown field is a ``ValueError`` naming it."""
        known = {f.name for f in dataclasses.fields(cls) if not f.name.startswith("_")}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"WorldAgenConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**data)

    def save(self, path: str | Path) -> None:
        """Write the config as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True))

    @classmethod
    def load(cls, path: str | Path) -> "WorldAgenConfig":
        """Read a config written by :meth:`save`."""
        return cls.from_dict(json.loads(Path(path).read_text()))


#: each preset's fields that differ from :class:`WorldAgenConfig`'s defaults (which are the tiny preset)
PRESET_VALUES = {
    "tiny": {},
    "paper": dict(
        depth=24, width=384, heads=12, kv_heads=12, head_dim=128, mlp_width=1536, image_size=224,
        image_encoder="vit", encoder_width=768, encoder_depth=12, encoder_heads=12, encoder_patch_size=16,
        resampler_tokens=6, decoder_width=384, decoder_heads=12, text_encoder="clip", instruction_dim=512,
    ),
}


def tiny(**overrides) -> WorldAgenConfig:
    """The CPU preset (the config's defaults): ~1M parameters, 64 px, conv stem, 3 Qwen3 blocks of width 128.

    Examples:
        >>> tiny().depth, tiny(units=2).units
        (3, 2)
    """
    return WorldAgenConfig(**{**PRESET_VALUES["tiny"], **overrides})


def paper(**overrides) -> WorldAgenConfig:
    """The authors' CALVIN setting: 24 Qwen3 blocks, hidden 384, 12 heads of 128, MLP 1536,
    a ViT-B/16 image encoder at 224 px, 6 resampler tokens per camera, two cameras,
    3 units of n=1, m=5, CLIP text embeddings (512).

    Examples:
        >>> cfg = paper()
        >>> cfg.depth, cfg.width, cfg.heads * cfg.head_dim, cfg.tokens_per_unit
        (24, 384, 1536, 36)
    """
    return WorldAgenConfig(**{**PRESET_VALUES["paper"], **overrides})


PRESETS = {"tiny": tiny, "paper": paper}


def field_help() -> dict[str, str]:
    """``{field: help}`` from the ``Args:`` section of :class:`WorldAgenConfig`'s docstring (its first sentence).

    Examples:
        >>> field_help()["units"]
        'N, the most units a context holds (training window and acting history + current).'
    """
    import re

    doc = WorldAgenConfig.__doc__.split("Args:", 1)[1].split("Examples:", 1)[0]
    out, name, text = {}, None, []
    for line in doc.splitlines():
        match = re.match(r"^ {8}(\w+): (.*)", line)
        if match:
            if name:
                out[name] = " ".join(text)
            name, text = match.group(1), [match.group(2).strip()]
        elif name and line.strip():
            text.append(line.strip())
    if name:
        out[name] = " ".join(text)
    # the first sentence, without the "Defaults to" clause
    return {k: re.split(r"(?<=[.)])\s+Defaults to", v)[0].split(" Defaults to ")[0].strip() for k, v in out.items()}


def preset(name: str, **overrides) -> WorldAgenConfig:
    """A named preset with fields replaced.

    Examples:
        >>> preset("tiny", m=3).m
        3
        >>> preset("huge")
        Traceback (most recent call last):
        ...
        ValueError: unknown preset 'huge'; choose from ['paper', 'tiny']
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name](**overrides)
