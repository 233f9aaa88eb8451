"""Input encoders: images to a few tokens per camera, state and actions to one token each.

* :class:`ConvStem`: strided 2x2 convolutions (a patchify stem that learns
  faster from 100 demonstrations than a plain ViT), one per camera.
* :class:`ViTPatchEncoder`: timm ViT blocks over 16 px patches (ViT-B in the
  paper preset), optionally frozen from a local checkpoint.
* :class:`PerceiverResampler`: learned latents cross-attend to the patch
  tokens and compress them to ``resampler_tokens`` per camera.
* :class:`ArmGripperEncoder`: an MLP for the arm dimensions and one for the
  gripper, joined (the paper's state and action encoders).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ArmGripperEncoder", "ConvStem", "ImageEncoder", "PerceiverResampler", "ViTPatchEncoder"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class ConvStem(nn.Module):
    """Stride-2 convolutions, each halving the image, to patch tokens; one stem per camera.

    The cameras' stems run as one grouped convolution (``groups = cameras``),
    which is the same as separate stems but one kernel call per layer.

    Args:
        width: output channels (token width).
        stride: total down-sampling, a power of two (64 px, 8 -> an 8x8 grid).
        cameras: number of cameras (independent stems). Defaults to ``1``.
        kernel: kernel side: ``2`` (disjoint patches, a learned patchify) or
            ``3`` / ``4`` with padding 1 (each token also sees the pixels
            round its patch). Defaults to ``2``.

    Examples:
        >>> stem = ConvStem(width=32, stride=8, cameras=2)
        >>> stem(torch.zeros(4, 2, 3, 64, 64)).shape
        torch.Size([4, 2, 64, 32])
        >>> ConvStem(width=32, stride=8, kernel=3)(torch.zeros(1, 1, 3, 64, 64)).shape
        torch.Size([1, 1, 64, 32])
    """

    def __init__(self, width: int, stride: int, cameras: int = 1, kernel: int = 2):
        super().__init__()
        self.cameras = cameras
        layers = int(math.log2(stride))
        widths = [max(width // 2 ** (layers - 1 - i), 16) for i in range(layers)]
        widths[-1] = width
        convs, c_in = [], 3
        for i, c_out in enumerate(widths):
            convs.append(
                nn.Conv2d(c_in * cameras, c_out * cameras, kernel_size=kernel, stride=2, padding=int(kernel > 2), groups=cameras)
            )
            if i < layers - 1:
                convs.append(nn.GroupNorm(cameras, c_out * cameras))  # = one GroupNorm(1) per camera
                convs.append(nn.GELU())
            c_in = c_out
        self.net = nn.Sequential(*convs)
        self.norm = nn.LayerNorm(width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``[B, C, 3, H, W]`` float in [-1, 1] -> ``[B, C, (H/s)*(W/s), width]``."""
        b, c = images.shape[:2]
        x = self.net(images.flatten(1, 2))  # [B, C*width, h, w]
        x = x.view(b, c, -1, x.shape[-2] * x.shape[-1]).transpose(2, 3)
        return self.norm(x)


class ViTPatchEncoder(nn.Module):
    """A timm ViT over image patches (no class head), its patch tokens out.

    Args:
        image_size: input side.
        patch_size: patch side.
        width: embedding size (768 for ViT-B).
        depth: blocks (12 for ViT-B).
        heads: attention heads.
        path: a local timm checkpoint (e.g. MAE ViT-B/16 as ``.safetensors``)
            to load, strictly: a tensor missing from it, unexpected in it or of
            another shape is a :class:`~worldagen_rl.errors.CheckpointError`
            naming the file and the tensors; ``None`` keeps the random init.
            Defaults to ``None``.

    Examples:
        >>> enc = ViTPatchEncoder(image_size=32, patch_size=16, width=32, depth=1, heads=2)
        >>> enc(torch.zeros(2, 3, 32, 32)).shape
        torch.Size([2, 4, 32])
    """

    def __init__(self, image_size: int, patch_size: int, width: int, depth: int, heads: int, path=None):
        super().__init__()
        from timm.models.vision_transformer import VisionTransformer

        self.vit = VisionTransformer(
            img_size=image_size, patch_size=patch_size, embed_dim=width, depth=depth,
            num_heads=heads, num_classes=0, global_pool="", class_token=True,
        )
        if path is not None:
            from worldagen_rl.models.pretrained import load_timm_weights

            load_timm_weights(self.vit, path)  # every tensor from the file, or a CheckpointError naming them

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` ImageNet-normalised -> ``[B, P, width]`` (class token dropped)."""
        tokens = self.vit.forward_features(images)
        return tokens[:, self.vit.num_prefix_tokens :]


class _CrossAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width, bias=False)
        self.kv = nn.Linear(width, 2 * width, bias=False)
        self.out = nn.Linear(width, width)

    def forward(self, latents: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, r, w = latents.shape
        q = self.q(latents).view(b, r, self.heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.out(out.transpose(1, 2).reshape(b, r, w))


class PerceiverResampler(nn.Module):
    """Learned latents that cross-attend to (tokens + latents), then an MLP, per layer.

    One set of weights for every camera, with a set of latents per camera.

    Args:
        width: token width.
        tokens: latents out per camera (the resampler tokens).
        depth: layers. Defaults to ``1``.
        heads: attention heads. Defaults to ``4``.
        mlp_ratio: MLP hidden size / width. Defaults to ``2``.
        cameras: latent sets. Defaults to ``1``.

    Examples:
        >>> res = PerceiverResampler(width=32, tokens=3, cameras=2)
        >>> res(torch.zeros(5, 2, 64, 32)).shape
        torch.Size([5, 2, 3, 32])
    """

    def __init__(self, width: int, tokens: int, depth: int = 1, heads: int = 4, mlp_ratio: float = 2, cameras: int = 1):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(cameras, tokens, width) * 0.02)
        self.layers = nn.ModuleList()
        for _ in range(depth):
            self.layers.append(
                nn.ModuleDict(
                    dict(
                        norm_x=nn.LayerNorm(width),
                        norm_l=nn.LayerNorm(width),
                        attn=_CrossAttention(width, heads),
                        norm_mlp=nn.LayerNorm(width),
                        mlp=nn.Sequential(
                            nn.Linear(width, int(width * mlp_ratio)), nn.GELU(), nn.Linear(int(width * mlp_ratio), width)
                        ),
                    )
                )
            )
        self.norm = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, P, width]`` -> ``[B, C, tokens, width]``."""
        b, c, p, w = x.shape
        lat = self.latents.expand(b, -1, -1, -1).reshape(b * c, -1, w)
        x = x.reshape(b * c, p, w)
        for layer in self.layers:
            ln = layer["norm_l"](lat)
            lat = lat + layer["attn"](ln, torch.cat([layer["norm_x"](x), ln], dim=1))
            lat = lat + layer["mlp"](layer["norm_mlp"](lat))
        return self.norm(lat).view(b, c, -1, w)


class ImageEncoder(nn.Module):
    """All cameras of a frame to ``len(cameras) * resampler_tokens`` backbone tokens.

    A conv stem per camera (``image_encoder="conv"``) or one ViT shared by
    the cameras (``"vit"``, frozen when ``freeze_encoder``), then the
    Perceiver resampler (its latents per camera) and a projection to the
    backbone width.

    Args:
        config: a :class:`~worldagen_rl.models.config.WorldAgenConfig`.

    Examples:
        >>> from worldagen_rl.models.config import tiny
        >>> enc = ImageEncoder(tiny(cameras=("image",)))
        >>> enc({"image": torch.zeros(2, 3, 64, 64, dtype=torch.uint8)}).shape
        torch.Size([2, 4, 128])
    """

    def __init__(self, config):
        super().__init__()
        self.cameras = tuple(config.cameras)
        self.kind = config.image_encoder
        ew, c = config.encoder_width, len(self.cameras)
        if self.kind == "conv":
            self.stem = ConvStem(ew, config.encoder_patch_size, cameras=c, kernel=config.encoder_kernel)
            grid = (config.image_size // config.encoder_patch_size) ** 2
            self.pos = nn.Parameter(torch.randn(c, grid, ew) * 0.02)
        else:
            self.vit = ViTPatchEncoder(
                config.image_size, config.encoder_patch_size, ew, config.encoder_depth,
                config.encoder_heads, path=config.encoder_path,
            )
            self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
            if config.freeze_encoder:
                self.vit.requires_grad_(False)
        self.frozen = self.kind == "vit" and config.freeze_encoder
        self.resampler = PerceiverResampler(ew, config.resampler_tokens, config.resampler_depth, config.encoder_heads, cameras=c)
        self.proj = nn.Linear(ew, config.width)

    def patch_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """The patch encoder alone: uint8 ``[B, C, 3, H, W]`` -> ``[B, C, P, encoder_width]``.

        With a frozen encoder this is what a feature cache would store.
        """
        x = images.float() / 255.0
        if self.kind == "conv":
            return self.stem(x * 2.0 - 1.0) + self.pos
        b, c = x.shape[:2]
        x = (x.flatten(0, 1) - self.mean) / self.std
        if self.frozen:
            with torch.no_grad():
                tokens = self.vit(x)
        else:
            tokens = self.vit(x)
        return tokens.view(b, c, *tokens.shape[1:])

    def encode_patches(self, tokens: torch.Tensor) -> torch.Tensor:
        """Patch tokens ``[B, C, P, encoder_width]`` -> backbone tokens ``[B, C * R, width]``."""
        return self.proj(self.resampler(tokens)).flatten(1, 2)

    def forward(self, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """``{camera: uint8 [B, 3, H, W]}`` -> ``[B, len(cameras) * R, width]`` (camera-major)."""
        x = torch.stack([images[cam] for cam in self.cameras], dim=1)
        return self.encode_patches(self.patch_tokens(x))

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.vit.eval()
        return self


class ArmGripperEncoder(nn.Module):
    """Embed a vector whose last entry is a gripper: arm and gripper apart, then joined.

    Args:
        dim: input size (arm dims + 1 gripper, or all arm when ``gripper=False``).
        width: output width.
        gripper: whether the last entry is a gripper. Defaults to ``True``.

    Examples:
        >>> enc = ArmGripperEncoder(dim=7, width=32)
        >>> enc(torch.zeros(4, 5, 7)).shape
        torch.Size([4, 5, 32])
    """

    def __init__(self, dim: int, width: int, gripper: bool = True):
        super().__init__()
        self.gripper = gripper
        half = width // 2 if gripper else width
        arm_dim = dim - 1 if gripper else dim
        self.arm = nn.Sequential(nn.Linear(arm_dim, half), nn.GELU(), nn.Linear(half, half))
        if gripper:
            self.grip = nn.Sequential(nn.Linear(1, width - half), nn.GELU(), nn.Linear(width - half, width - half))
        self.join = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.gripper:
            h = torch.cat([self.arm(x[..., :-1]), self.grip(x[..., -1:])], dim=-1)
        else:
            h = self.arm(x)
        return self.join(h)
