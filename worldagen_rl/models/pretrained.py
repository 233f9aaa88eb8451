"""Pretrained weights from local files, loaded strictly.

A pretrained part (the frozen ViT of ``model.encoder_path``, the backbone of
``model.backbone_path``, a text encoder's folder) must get every one of its
tensors from the file, or the run would go on with random weights where the
file had none. Both loaders here check the names and shapes first and raise
one :class:`~worldagen_rl.errors.CheckpointError` naming the file and the
first few missing, unexpected and wrong-shape tensors:

* :func:`load_timm_weights`: a timm checkpoint (``.safetensors`` or ``.pth``,
  read by timm's own reader, weights only) into a timm module.
* :func:`hf_from_pretrained`: a transformers ``from_pretrained`` folder into a
  model class, with the library's loading report checked.

Examples:
    >>> import tempfile, torch
    >>> from safetensors.torch import save_file
    >>> file = tempfile.mkdtemp() + "/linear.safetensors"
    >>> save_file({"weight": torch.zeros(2, 2)}, file)
    >>> try:
    ...     load_timm_weights(torch.nn.Linear(2, 2), file)
    ... except CheckpointError as err:
    ...     print(str(err).replace(file, "FILE"))
    FILE: does not match the model: 1 missing (bias)
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Sequence

import torch

from worldagen_rl.errors import CheckpointError
from worldagen_rl.io import load_state_strict

__all__ = ["hf_from_pretrained", "load_timm_weights"]


def _names(keys, shown: int = 3) -> str:
    keys = sorted(keys)
    more = f", ... {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def load_timm_weights(module: torch.nn.Module, path: str | Path) -> torch.nn.Module:
    """Load a timm checkpoint into ``module``; every tensor must match by name and shape.

    The file is read by timm's reader (``.safetensors``, or a ``.pth`` whose
    tensors sit at the top level or under ``state_dict`` / ``model``, with
    ``module.`` / ``_orig_mod.`` prefixes stripped; ``torch.load`` with
    ``weights_only=True``, so nothing is unpickled but tensors).

    Args:
        module: the module to fill (e.g. a ``timm`` ``VisionTransformer``).
        path: the checkpoint file.

    Returns:
        ``module``, loaded.

    Raises:
        CheckpointError: no such file, an unreadable one, or tensors missing from
            the file, unexpected in it or of another shape (the first few named).

    Examples:
        >>> import tempfile, torch
        >>> from safetensors.torch import save_file
        >>> file = tempfile.mkdtemp() + "/linear.safetensors"
        >>> save_file({"weight": torch.ones(1, 2), "bias": torch.zeros(1)}, file)
        >>> load_timm_weights(torch.nn.Linear(2, 1), file).weight.tolist()
        [[1.0, 1.0]]
    """
    from safetensors import SafetensorError
    from timm.models import load_state_dict


    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = load_state_dict(str(path), use_ema=False)
    except (SafetensorError, OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError) as err:
        text = " ".join(str(err).split()) or type(err).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint ({text[:200]})") from None
    load_state_strict(module, state, path)
    return module


def hf_from_pretrained(
    cls, path: str | Path, *, allow_missing: Sequence[str] = (), allow_unexpected: Sequence[str] = (), **kwargs
):
    """``cls.from_pretrained(path, local_files_only=True, **kwargs)``, refused unless every tensor loads.

    transformers initialises missing tensors at random and skips unexpected
    ones with a warning; here either (or a tensor of another shape) is a
    :class:`~worldagen_rl.errors.CheckpointError` naming the folder and the
    first few tensors of each kind.

    Args:
        cls: a transformers model class (``Qwen3Model``, ``GPT2Model``, ``AutoModel``...).
        path: the ``save_pretrained`` folder.

    Keyword Args:
        allow_missing: name prefixes of tensors the folder may lack because the
            caller drops them at once (the backbone's vocabulary table, whose
            tokens are ours). Defaults to ``()``.
        allow_unexpected: name prefixes of tensors the folder may hold beyond
            ``cls``'s (the parts of a larger model that ``cls`` is a piece of,
            e.g. a causal LM's ``lm_head.``). Defaults to ``()``.
        **kwargs: more ``from_pretrained`` arguments (``attn_implementation``...).

    Returns:
        the loaded model.

    Raises:
        CheckpointError: the folder's tensors do not match ``cls``'s.

    Examples:
        >>> import tempfile
        >>> from transformers import GPT2Config, GPT2Model
        >>> folder = tempfile.mkdtemp()
        >>> GPT2Model(GPT2Config(vocab_size=4, n_embd=8, n_layer=1, n_head=2, n_positions=8)).save_pretrained(folder)
        >>> hf_from_pretrained(GPT2Model, folder).config.n_embd
        8
    """
    path = Path(path)
    # mismatched shapes go to the report (to be named below) instead of a many-line RuntimeError
    model, info = cls.from_pretrained(
        path, local_files_only=True, output_loading_info=True, ignore_mismatched_sizes=True, **kwargs
    )
    missing = {k for k in info.get("missing_keys") or () if not str(k).startswith(tuple(allow_missing))}
    unexpected = {k for k in info.get("unexpected_keys") or () if not str(k).startswith(tuple(allow_unexpected))}
    shapes = {f"{k} {list(a)} vs {list(b)}" for k, a, b in info.get("mismatched_keys") or ()}
    parts = [f"{len(keys)} {label} ({_names(keys)})"
             for label, keys in (("missing", missing), ("unexpected", unexpected),
                                 ("of another shape, file vs model", shapes)) if keys]
    errors = [" ".join(str(e).split()) for e in info.get("error_msgs") or ()]
    if errors:
        parts.append(f"loading errors ({errors[0][:200]})")
    if parts:
        raise CheckpointError(f"{path}: does not match {cls.__name__}: {'; '.join(parts)}")
    return model
