"""Output heads: actions from the A_p tokens, pixel patches from the O_p tokens.

* :class:`ActionHead`: an MLP, then a tanh linear layer for the arm and a
  linear layer for the gripper logit (the paper's decoder; the gripper is a
  binary open/close decision).
* :class:`WorldHead`: a small ViT decoder (the paper: 2 blocks) per frame
  and camera: the ``R`` O_p tokens of that camera plus one learned mask
  token per pixel patch, and a linear layer to ``patch_size**2 * 3`` values.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ActionHead", "WorldHead", "patchify", "unpatchify"]


def patchify(images: torch.Tensor, patch: int) -> torch.Tensor:
    """``[..., 3, H, W]`` -> ``[..., (H/p)*(W/p), p*p*3]`` (row-major patches, (p, p, 3) inside).

    Examples:
        >>> patchify(torch.zeros(2, 3, 32, 32), 16).shape
        torch.Size([2, 4, 768])
    """
    *lead, c, h, w = images.shape
    x = images.reshape(*lead, c, h // patch, patch, w // patch, patch)
    x = x.movedim(-5, -1)  # [..., h/p, p, w/p, p, c]
    x = x.transpose(-3, -4)  # [..., h/p, w/p, p, p, c]
    return x.reshape(*lead, (h // patch) * (w // patch), patch * patch * c)


def unpatchify(patches: torch.Tensor, patch: int, size: int) -> torch.Tensor:
    """The inverse of :func:`patchify` for square ``size x size`` images.

    Examples:
        >>> x = torch.rand(2, 3, 32, 32)
        >>> bool((unpatchify(patchify(x, 16), 16, 32) == x).all())
        True
    """
    *lead, n, _ = patches.shape
    g = size // patch
    x = patches.reshape(*lead, g, g, patch, patch, 3)
    x = x.transpose(-3, -4)  # [..., g, p, g, p, c]
    x = x.movedim(-1, -5)
    return x.reshape(*lead, 3, size, size)


class ActionHead(nn.Module):
    """A_p tokens to (arm in [-1, 1], gripper logit).

    Args:
        width: token width.
        arm_dim: arm dimensions (tanh outputs).
        gripper: whether to predict a gripper logit. Defaults to ``True``.

    Examples:
        >>> head = ActionHead(width=32, arm_dim=6)
        >>> arm, logit = head(torch.zeros(2, 5, 32))
        >>> arm.shape, logit.shape
        (torch.Size([2, 5, 6]), torch.Size([2, 5]))
    """

    def __init__(self, width: int, arm_dim: int, gripper: bool = True):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.GELU())
        self.arm = nn.Linear(width, arm_dim)
        self.grip = nn.Linear(width, 1) if gripper else None

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.mlp(tokens)
        arm = torch.tanh(self.arm(h))
        logit = self.grip(h).squeeze(-1) if self.grip is not None else None
        return arm, logit


class WorldHead(nn.Module):
    """A small ViT decoder: O_p tokens of one frame and camera -> P pixel patches.

    Args:
        config: a :class:`~worldagen_rl.models.config.WorldAgenConfig`
            (``width``, ``decoder_width``, ``decoder_depth``, ``decoder_heads``,
            ``resampler_tokens``, ``cameras``, ``patches``, ``patch_dim``).

    Examples:
        >>> from worldagen_rl.models.config import tiny
        >>> cfg = tiny()
        >>> head = WorldHead(cfg)
        >>> head(torch.zeros(3, 2, 4, 128)).shape  # [B, cameras, R, width]
        torch.Size([3, 2, 16, 768])
    """

    def __init__(self, config):
        super().__init__()
        from timm.models.vision_transformer import Block

        dw, r, p = config.decoder_width, config.resampler_tokens, config.patches
        self.r, self.p = r, p
        self.proj = nn.Linear(config.width, dw)
        self.mask_token = nn.Parameter(torch.zeros(dw))
        self.pos = nn.Parameter(torch.randn(r + p, dw) * 0.02)
        self.camera = nn.Parameter(torch.zeros(len(config.cameras), 1, dw))
        self.blocks = nn.Sequential(
            *[Block(dw, config.decoder_heads, mlp_ratio=4.0, qkv_bias=True) for _ in range(config.decoder_depth)]
        )
        self.norm = nn.LayerNorm(dw)
        self.out = nn.Linear(dw, config.patch_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, C, R, width]`` -> ``[B, C, P, patch_dim]``."""
        b, c = tokens.shape[:2]
        x = self.proj(tokens)
        masks = self.mask_token.expand(b, c, self.p, -1)
        x = torch.cat([x, masks], dim=2) + self.pos + self.camera
        x = self.blocks(x.reshape(b * c, self.r + self.p, -1))
        return self.out(self.norm(x[:, self.r :])).reshape(b, c, self.p, -1)
