"""The backbone: transformers' Qwen3 or GPT-2 decoder blocks run under a custom mask.

The blocks come from ``Qwen3Model`` / ``GPT2Model`` built from a config
(random init) or loaded from a local folder, so their module names are the
ones peft's LoRA targets (``q_proj`` ... ``down_proj`` for Qwen3). We call
the blocks ourselves rather than the models' ``forward``: the token
embeddings are ours (``inputs_embeds`` only), the 4-d boolean mask
``[B, 1, Lq, Lk]`` (True = attend) goes to the attention implementation
the config names (:func:`attention_inputs`: SDPA reads it as it is, eager
as an additive float mask, FlexAttention as a block mask), and a
:class:`KVRecorder` stands in for transformers' cache so that the acting
cache can keep, drop and regroup the keys/values of single tokens.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Backbone", "KVRecorder", "attention_inputs", "rotate"]


def attention_inputs(mask: torch.Tensor, implementation: str, dtype: torch.dtype = torch.float32):
    """The boolean mask ``[B, 1, Lq, Lk]`` (True = attend) as ``implementation`` reads it.

    ``"sdpa"`` takes it as it is; ``"eager"`` adds the mask to the scores, so
    it becomes 0 where allowed and the dtype's lowest value elsewhere;
    ``"flex_attention"`` gets a ``BlockMask`` whose ``mask_mod`` reads the same
    tensor (blocks that are all False are skipped, the rest are masked
    element-wise), so every implementation applies the same mask.

    Examples:
        >>> mask = torch.tensor([[True, False], [True, True]]).reshape(1, 1, 2, 2)
        >>> attention_inputs(mask, "eager")[0, 0, 0].tolist()
        [0.0, -3.4028234663852886e+38]
        >>> attention_inputs(mask, "sdpa") is mask
        True
    """
    if implementation == "sdpa":
        return mask
    if implementation == "eager":
        return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(~mask, torch.finfo(dtype).min)
    if implementation == "flex_attention":
        from torch.nn.attention.flex_attention import create_block_mask

        dense = mask[:, 0]
        batch, _, lq, lk = mask.shape

        def mask_mod(b, h, q, kv):
            return dense[b, q, kv]

        return create_block_mask(mask_mod, batch, None, lq, lk, device=mask.device)
    raise ValueError(f"attention implementation must be 'sdpa', 'eager' or 'flex_attention', got {implementation!r}")


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """RoPE: ``x`` rotated by the angles whose ``cos``/``sin`` are given (Qwen3's ``rotate_half`` form).

    Examples:
        >>> x = torch.tensor([[1.0, 0.0]])
        >>> rotate(x, torch.zeros(2), torch.ones(2))  # a quarter turn
        tensor([[0., 1.]])
    """
    half = x.shape[-1] // 2
    return x * cos + torch.cat((-x[..., half:], x[..., :half]), -1) * sin


class KVRecorder:
    """A minimal cache for transformers' attention layers.

    Each layer calls ``update(k, v, layer_idx)``: the recorder keeps the new
    keys/values (``new[layer_idx]``) and returns them prefixed by the past
    ones (``past[layer_idx]``), if any. It is duck-typed to what Qwen3's and
    GPT-2's attention use of a ``Cache``.

    Args:
        past: per layer ``(keys, values)`` of shape ``[B, kv_heads, Lp, head_dim]``,
            or ``None`` (nothing cached yet).
        layers: number of layers.

    Examples:
        >>> rec = KVRecorder(None, layers=1)
        >>> k, v = rec.update(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 4), 0)
        >>> k.shape, rec.new[0][0].shape
        (torch.Size([1, 2, 3, 4]), torch.Size([1, 2, 3, 4]))
    """

    is_compileable = False

    def __init__(self, past: list[tuple[torch.Tensor, torch.Tensor]] | None, layers: int):
        self.past = past
        self.new: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * layers

    def update(self, key_states, value_states, layer_idx, *args, **kwargs):
        self.new[layer_idx] = (key_states, value_states)
        if self.past is None:
            return key_states, value_states
        pk, pv = self.past[layer_idx]
        return torch.cat([pk, key_states], dim=-2), torch.cat([pv, value_states], dim=-2)

    def get_seq_length(self, layer_idx: int = 0) -> int:
        return 0 if self.past is None else self.past[layer_idx][0].shape[-2]


class Backbone(nn.Module):
    """Decoder blocks over token embeddings with an explicit mask and positions.

    Args:
        config: a :class:`~worldagen_rl.models.config.WorldAgenConfig`
            (``backbone``, ``depth``, ``width``, ``heads``, ``kv_heads``,
            ``head_dim``, ``mlp_width``, ``backbone_path``, ``dropout``,
            ``attn_implementation``).
        max_positions: the most positions a context uses (GPT-2's learned
            position table size).

    Examples:
        >>> from worldagen_rl.models.config import tiny
        >>> bb = Backbone(tiny(depth=1), max_positions=8)
        >>> h = torch.zeros(2, 8, 128)
        >>> mask = torch.ones(2, 1, 8, 8, dtype=torch.bool)
        >>> pos = torch.arange(8).expand(2, 8)
        >>> bb(h, mask, pos).shape
        torch.Size([2, 8, 128])
    """

    def __init__(self, config, max_positions: int):
        super().__init__()
        self.kind = config.backbone
        self.depth = config.depth
        if self.kind == "qwen3":
            from transformers import Qwen3Config, Qwen3Model

            hf = Qwen3Config(
                vocab_size=1, hidden_size=config.width, intermediate_size=config.mlp_width,
                num_hidden_layers=config.depth, num_attention_heads=config.heads,
                num_key_value_heads=config.kv_heads, head_dim=config.head_dim,
                max_position_embeddings=max(max_positions, 32), attention_dropout=config.dropout,
                use_cache=False, tie_word_embeddings=False,
            )
            cls = Qwen3Model
        else:
            from transformers import GPT2Config, GPT2Model

            hf = GPT2Config(
                vocab_size=1, n_embd=config.width, n_layer=config.depth, n_head=config.heads,
                n_inner=config.mlp_width, n_positions=max_positions, attn_pdrop=config.dropout,
                resid_pdrop=0.0, embd_pdrop=0.0, use_cache=False, bos_token_id=None, eos_token_id=None,
            )
            cls = GPT2Model
        self.attn_implementation = config.attn_implementation
        hf._attn_implementation = self.attn_implementation
        if config.backbone_path is not None:
            from worldagen_rl.models.pretrained import hf_from_pretrained

            # strictly; but the vocabulary table, dropped below, may be absent (a folder this backbone
            # saved), and a causal LM's folder may hold its lm_head, which the backbone has not
            self.model = hf_from_pretrained(
                cls, config.backbone_path, allow_missing=("embed_tokens.", "wte."), allow_unexpected=("lm_head.",),
                attn_implementation=self.attn_implementation,
            )
            self._check_pretrained(config, max_positions)
        else:
            self.model = cls(hf)
        # token embeddings are ours: the vocabulary table is never used
        if self.kind == "qwen3":
            self.model.embed_tokens = None
        else:
            self.model.wte = None

    def _check_pretrained(self, config, max_positions: int) -> None:
        hf = self.model.config
        got = hf.hidden_size if self.kind == "qwen3" else hf.n_embd
        layers = hf.num_hidden_layers if self.kind == "qwen3" else hf.n_layer
        if got != config.width or layers != config.depth:
            raise ValueError(
                f"backbone_path {config.backbone_path}: width {got}, depth {layers} do not match "
                f"the config's width {config.width}, depth {config.depth}"
            )
        if self.kind == "gpt2" and hf.n_positions < max_positions:
            raise ValueError(f"backbone_path: GPT-2 has {hf.n_positions} positions, the context needs {max_positions}")

    @property
    def blocks(self) -> nn.ModuleList:
        """The decoder blocks (``layers`` for Qwen3, ``h`` for GPT-2)."""
        return self.model.layers if self.kind == "qwen3" else self.model.h

    def forward(
        self,
        hidden: torch.Tensor,
        mask: torch.Tensor,
        positions: torch.Tensor,
        cache: KVRecorder | None = None,
    ) -> torch.Tensor:
        """Run every block.

        Args:
            hidden: ``[B, Lq, width]`` token embeddings.
            mask: bool ``[B, 1, Lq, Lp + Lq]`` (True = attend), ``Lp`` the cached length.
            positions: int64 ``[B, Lq]`` position of every query token.
            cache: past keys/values to prepend, and where new ones are recorded.

        Returns:
            ``[B, Lq, width]`` after the final norm.
        """
        if self._lean and not torch.is_grad_enabled():
            return self._qwen3_no_grad(hidden, mask, positions, cache)
        mask = attention_inputs(mask, self.attn_implementation, hidden.dtype)
        if self.kind == "qwen3":
            pos_emb = self.model.rotary_emb(hidden, positions)
            for block in self.model.layers:
                hidden = block(
                    hidden, attention_mask=mask, position_ids=positions, cache=cache,
                    use_cache=cache is not None, position_embeddings=pos_emb,
                )
            return self.model.norm(hidden)
        hidden = hidden + self.model.wpe(positions)
        for block in self.model.h:
            hidden = block(hidden, cache=cache, attention_mask=mask, use_cache=cache is not None)
            if isinstance(hidden, tuple):
                hidden = hidden[0]
        return self.model.ln_f(hidden)

    @property
    def _lean(self) -> bool:
        # the Qwen3 blocks' own forward costs ~0.1 ms of Python per layer and call (norms
        # as 8 ops, kernel-hub and deprecation wrappers, the attention dispatch), which
        # dominates a one-unit acting step; the same modules' math, op for op, skips it
        if self.kind != "qwen3" or self.attn_implementation != "sdpa":
            return False
        attn = self.model.layers[0].self_attn
        return attn.num_key_value_groups == 1 and attn.sliding_window is None

    def _qwen3_no_grad(self, hidden, mask, positions, cache):
        """The Qwen3 blocks under SDPA without their wrappers (inference: no gradients to record).

        Calls the blocks' submodules (so LoRA-wrapped projections still apply)
        with the operations of ``Qwen3DecoderLayer.forward``; the outputs are
        the same (tests/models/test_backbone.py).
        """
        cos, sin = self.model.rotary_emb(hidden, positions)
        cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
        b, length, _ = hidden.shape

        def norm(module, x):
            return F.rms_norm(x, module.weight.shape, module.weight, module.variance_epsilon)

        for i, block in enumerate(self.model.layers):
            attn, mlp = block.self_attn, block.mlp
            x = norm(block.input_layernorm, hidden)
            q = norm(attn.q_norm, attn.q_proj(x).view(b, length, -1, attn.head_dim)).transpose(1, 2)
            k = norm(attn.k_norm, attn.k_proj(x).view(b, length, -1, attn.head_dim)).transpose(1, 2)
            v = attn.v_proj(x).view(b, length, -1, attn.head_dim).transpose(1, 2)
            q, k = rotate(q, cos, sin), rotate(k, cos, sin)
            if cache is not None:
                k, v = cache.update(k, v, i)
            out = F.scaled_dot_product_attention(
                q, k, v, attn_mask=mask, scale=attn.scaling,
                dropout_p=attn.attention_dropout if attn.training else 0.0,
            )
            hidden = hidden + attn.o_proj(out.transpose(1, 2).reshape(b, length, -1))
            x = norm(block.post_attention_layernorm, hidden)
            hidden = hidden + mlp.down_proj(mlp.act_fn(mlp.gate_proj(x)) * mlp.up_proj(x))
        return norm(self.model.norm, hidden)
