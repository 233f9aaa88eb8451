"""Instruction transforms: the TTT "no lang" relabel and text-to-embedding encoding with a cache."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from worldagen_rl.keys import INSTRUCTION_EMBEDDING_KEY, INSTRUCTION_KEY, NO_LANGUAGE

__all__ = ["EncodeInstruction", "RelabelInstruction"]


def _strings(value) -> tuple[list[str], torch.Size]:
    """The strings of a NonTensor entry, flat, and its batch shape."""
    if isinstance(value, NonTensorStack):
        shape = value.batch_size
        flat = np.asarray(value.tolist(), dtype=object).reshape(-1).tolist() if shape.numel() else []
        return flat, shape
    if isinstance(value, NonTensorData):
        return [value.data] * value.batch_size.numel(), value.batch_size
    if isinstance(value, str):
        return [value], torch.Size([])
    return list(value), torch.Size([len(value)])


def _parent_and_leaf(tensordict: TensorDictBase, key: NestedKey):
    key = unravel_key(key)
    if isinstance(key, str):
        return tensordict, key
    parent = tensordict.get(key[:-1], None)
    return parent, key[-1]


class RelabelInstruction(Transform):
    """Replaces the language instruction with a fixed text: the "no lang" relabel of test-time training.

    Exploration data carries no task; every instruction is relabelled with
    :data:`~worldagen_rl.keys.NO_LANGUAGE` before it is cut into units (the
    paper's TTT stage 1). Place it before :class:`EncodeInstruction` so the
    embedding follows. Works in an env (steps and resets), on a replay buffer
    sample and on a plain TensorDict; the stored data is never changed by
    ``ReplayBuffer.extend`` (the inverse is the identity).

    Args:
        text (str, optional): the new instruction. Defaults to ``"no lang"``.
        in_keys (sequence of NestedKey, optional): instruction keys to relabel.
            Defaults to ``["language_instruction"]``; add
            ``("unit", "language_instruction")`` to relabel units too (missing
            keys are skipped).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict, NonTensorStack
        >>> td = TensorDict(batch_size=[2])
        >>> td["language_instruction"] = NonTensorStack("open the drawer", "lift the cube")
        >>> RelabelInstruction()(td).get("language_instruction").tolist()
        ['no lang', 'no lang']
    """

    def __init__(self, text: str = NO_LANGUAGE, in_keys: Sequence[NestedKey] | None = None) -> None:
        if not isinstance(text, str):
            raise TypeError(f"RelabelInstruction: text must be a str, got {type(text).__name__}.")
        if in_keys is None:
            in_keys = [INSTRUCTION_KEY]
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.text = text

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            parent, leaf = _parent_and_leaf(next_tensordict, key)
            if parent is None or leaf not in parent.keys():
                continue
            parent.set_non_tensor(leaf, self.text)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(text={self.text!r}, in_keys={self.in_keys})"


class EncodeInstruction(Transform):
    """Encodes instruction text into an embedding, caching one embedding per distinct string.

    Args:
        encoder (callable): maps ``list[str]`` to a tensor ``[len, E]`` (e.g.
            a frozen text encoder from :mod:`worldagen_rl.models.text`). It is
            called only for strings not seen before, without gradients.
        in_key (NestedKey, optional): the instruction. Defaults to
            ``"language_instruction"``.
        out_key (NestedKey, optional): where the embedding goes. Defaults to
            ``"instruction_embedding"``.

    Keyword Args:
        embed_dim (int, optional): E. Defaults to ``None``: found by encoding
            :data:`~worldagen_rl.keys.NO_LANGUAGE` once when the spec is needed.

    Works in an env (steps and resets; the spec gains ``out_key``), on replay
    buffer samples (windows ``[B, L]`` give ``[B, L, E]``), on units
    (``in_key=("unit", "language_instruction")``,
    ``out_key=("unit", "instruction_embedding")``) and on a plain TensorDict.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict, NonTensorStack
        >>> calls = []
        >>> def encoder(texts):
        ...     calls.append(list(texts))
        ...     return torch.stack([torch.tensor([float(len(t)), 1.0]) for t in texts])
        >>> encode = EncodeInstruction(encoder)
        >>> td = TensorDict(batch_size=[3])
        >>> td["language_instruction"] = NonTensorStack("lift", "stack it", "lift")
        >>> encode(td)["instruction_embedding"]
        tensor([[4., 1.],
                [8., 1.],
                [4., 1.]])
        >>> _ = encode(td)
        >>> calls  # each distinct string encoded once
        [['lift', 'stack it']]
    """

    def __init__(
        self,
        encoder: Callable[[list[str]], torch.Tensor],
        in_key: NestedKey = INSTRUCTION_KEY,
        out_key: NestedKey = INSTRUCTION_EMBEDDING_KEY,
        *,
        embed_dim: int | None = None,
    ) -> None:
        if not callable(encoder):
            raise TypeError(f"EncodeInstruction: encoder must be callable list[str] -> Tensor, got {encoder!r}.")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.encoder = encoder
        self.embed_dim = embed_dim
        self._cache: dict[str, torch.Tensor] = {}

    @property
    def cache(self) -> dict[str, torch.Tensor]:
        """The embeddings computed so far, by string."""
        return self._cache

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        """Embeddings ``[len(texts), E]``, encoding only the strings not in the cache."""
        missing = list(dict.fromkeys(t for t in texts if t not in self._cache))
        if missing:
            for t in missing:
                if not isinstance(t, str):
                    raise TypeError(f"EncodeInstruction: instruction {t!r} is not a str.")
            with torch.no_grad():
                out = self.encoder(missing)
            out = torch.as_tensor(out)
            if out.ndim != 2 or out.shape[0] != len(missing):
                raise ValueError(
                    f"EncodeInstruction: the encoder returned shape {tuple(out.shape)} for "
                    f"{len(missing)} strings; expected [{len(missing)}, E]."
                )
            if self.embed_dim is not None and out.shape[1] != self.embed_dim:
                raise ValueError(
                    f"EncodeInstruction: the encoder returned E={out.shape[1]}, embed_dim={self.embed_dim}."
                )
            self.embed_dim = int(out.shape[1])
            for t, e in zip(missing, out.detach().float()):
                self._cache[t] = e
        if not texts:
            return torch.zeros(0, self.embed_dim or 0)
        return torch.stack([self._cache[t] for t in texts])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        value = next_tensordict.get(self.in_keys[0], None)
        if value is None:
            if self.missing_tolerance:
                return next_tensordict
            raise KeyError(f"EncodeInstruction: key {self.in_keys[0]} not found in {list(next_tensordict.keys(True))}.")
        texts, shape = _strings(value)
        emb = self.encode(texts)
        device = next_tensordict.device
        if device is not None:
            emb = emb.to(device)
        next_tensordict.set(self.out_keys[0], emb.reshape(*shape, emb.shape[-1]))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_key = self.in_keys[0]
        if in_key not in observation_spec.keys(True, True):
            raise KeyError(
                f"EncodeInstruction: key {in_key} is not in the observation spec "
                f"{list(observation_spec.keys(True, True))}."
            )
        if self.embed_dim is None:
            self.encode([NO_LANGUAGE])
        spec = observation_spec[in_key]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*spec.shape, self.embed_dim), dtype=torch.float32, device=spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(in_key={self.in_keys[0]}, out_key={self.out_keys[0]}, "
            f"embed_dim={self.embed_dim}, cached={len(self._cache)})"
        )
