"""LoRA adapters on the backbone, one per scene: add, save, load, switch, merge, remove.

An :class:`AdapterManager` injects peft LoRA layers *in place* into the
backbone of a model (the module object stays the same, so the model's own
``forward`` needs no change), and keeps the bookkeeping peft leaves to its
caller:

* **Removal is exact.** An unmerged LoRA layer computes
  ``base_layer(x) + lora(x)``; disabling or removing it leaves
  ``base_layer(x)``, bit for bit. Removing the last adapter also unwraps
  every LoRA layer, so the backbone's modules and state-dict keys are the
  original ones again.
* **Unmerging is exact.** peft's ``unmerge`` subtracts ``B @ A * scale``
  from the merged weight, which does not give back the original bits in
  floating point. :meth:`AdapterManager.merge` keeps a copy of every
  targeted base weight, and :meth:`AdapterManager.unmerge` copies it back.
* **Files are checked.** :meth:`AdapterManager.save` writes safetensors
  (never pickle) with the LoRA settings and a SHA-256 of the tensors in the
  header; :meth:`AdapterManager.load` refuses a truncated or altered file
  with a one-line :class:`AdapterError` naming it.
* **peft opens them too.** Beside ``<name>.safetensors``, :meth:`AdapterManager.save`
  writes the folder ``<name>/`` in the layout of ``PeftModel.save_pretrained``
  (``adapter_config.json``, ``adapter_model.safetensors``), so
  ``PeftModel.from_pretrained(backbone, "<name>")`` or
  ``peft_model.load_adapter("<name>", adapter_name)`` works on the same backbone
  (:meth:`AdapterManager.save_peft` writes it alone; ``base_model=`` names the base
  policy in its ``base_model_name_or_path``).
* **Each adapter is shared alone.** :func:`adapter_repo` lays out an adapter file's
  repository (the checked file, peft's layout, a card naming the base policy and the
  ``base_policy_sha256`` it is bound to); :func:`push_adapter` uploads it to the Hub.

The targeted projections are the paper's: q/k/v/o and gate/up/down in a
Qwen3-style block, ``c_attn``/``c_proj``/``c_fc`` in a GPT-2 block (their
``Conv1D`` stores weights transposed, which peft handles with
``fan_in_fan_out``).

Examples:
    >>> import torch
    >>> from transformers import GPT2Config, GPT2Model
    >>> gpt = GPT2Model(GPT2Config(n_embd=16, n_layer=1, n_head=2, n_positions=8, vocab_size=8)).eval()
    >>> x = torch.randn(1, 4, 16)
    >>> base = gpt(inputs_embeds=x).last_hidden_state
    >>> adapters = AdapterManager(gpt, rank=4)
    >>> adapters.add("scene0", seed=0)
    >>> _ = torch.nn.init.ones_(adapters.parameters("scene0")[1])  # a lora_B: the adapter now acts
    >>> bool((gpt(inputs_embeds=x).last_hidden_state != base).any())
    True
    >>> adapters.remove("scene0")
    >>> torch.equal(gpt(inputs_embeds=x).last_hidden_state, base)
    True
"""

from __future__ import annotations

import contextlib
import copy
import json
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Sequence

import torch
from peft import LoraConfig, LoraModel
from peft.tuners.lora import LoraLayer
from peft.utils import SAFETENSORS_WEIGHTS_NAME
from safetensors import SafetensorError, safe_open
from safetensors.torch import save, save_file
from torch import nn

from worldagen_rl import hub
from worldagen_rl.errors import AdapterError
from worldagen_rl.io import tensor_digest, write_atomic

__all__ = [
    "AdapterError",
    "AdapterManager",
    "GPT2_TARGETS",
    "QWEN3_TARGETS",
    "adapter_card",
    "adapter_repo",
    "find_backbone",
    "lora_targets",
    "push_adapter",
    "read_adapter",
]

#: the projections of a Qwen3-style block that carry LoRA (the paper's list)
QWEN3_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
#: GPT-2's fused qkv, both output projections (attention and MLP) and the MLP input
GPT2_TARGETS = ("c_attn", "c_proj", "c_fc")

_FORMAT = "worldagen_rl.lora/1"


def find_backbone(model: nn.Module) -> nn.Module:
    """The module that carries LoRA: ``model.backbone`` where it exists, else ``model``.

    Looks one level deeper as well (``model.backbone.model`` is not needed:
    peft matches module names by suffix anywhere below the module returned).

    Examples:
        >>> net = torch.nn.Module(); net.backbone = torch.nn.Linear(2, 2)
        >>> find_backbone(net) is net.backbone
        True
    """
    backbone = getattr(model, "backbone", None)
    if isinstance(backbone, nn.Module):
        return backbone
    module = getattr(model, "module", None)  # a TensorDictModule wrapping the network
    if isinstance(module, nn.Module) and module is not model:
        return find_backbone(module)
    return model


def lora_targets(backbone: nn.Module) -> tuple[str, ...]:
    """The LoRA target names this backbone has (Qwen3-style or GPT-2 projections).

    Raises:
        AdapterError: if it has neither family's projections.

    Examples:
        >>> from transformers import Qwen3Config, Qwen3Model
        >>> cfg = Qwen3Config(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
        ...                   num_attention_heads=2, num_key_value_heads=1, head_dim=8, vocab_size=8)
        >>> lora_targets(Qwen3Model(cfg))
        ('q_proj', 'k_proj', 'v_proj', 'o_proj', 'gate_proj', 'up_proj', 'down_proj')
    """
    leaves = {name.rsplit(".", 1)[-1] for name, _ in backbone.named_modules()}
    for family in (QWEN3_TARGETS, GPT2_TARGETS):
        present = tuple(t for t in family if t in leaves)
        if present:
            return present
    raise AdapterError(
        f"{type(backbone).__name__}: no LoRA target module found; expected some of "
        f"{list(QWEN3_TARGETS)} (Qwen3) or {list(GPT2_TARGETS)} (GPT-2)"
    )


#: the adapter file's header key holding its base policy's weights digest
BASE_DIGEST = "base_policy_sha256"


class AdapterManager:
    """Named LoRA adapters on a model's backbone.

    Args:
        model: the network (a ``WorldAgen``, or any module whose
            :func:`find_backbone` holds Qwen3 or GPT-2 blocks).
        backbone: the module to adapt. Defaults to ``find_backbone(model)``.

    Keyword Args:
        rank: LoRA rank of new adapters. Defaults to ``64`` (DESIGN.md's
            LIBERO-like default; the paper's CALVIN runs use 128).
        alpha: LoRA alpha (the update is scaled by ``alpha / rank``).
            Defaults to ``32``.
        dropout: dropout on the LoRA input. Defaults to ``0.0``.
        target_modules: module-name suffixes to adapt. Defaults to
            :func:`lora_targets` of the backbone.

    Adapters are trainable parameters of the backbone while they exist
    (:meth:`parameters` lists one adapter's); every other parameter keeps
    the ``requires_grad`` it had.

    Examples:
        >>> import tempfile, torch
        >>> from transformers import Qwen3Config, Qwen3Model
        >>> cfg = Qwen3Config(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
        ...                   num_attention_heads=2, num_key_value_heads=1, head_dim=8, vocab_size=8)
        >>> net = Qwen3Model(cfg)
        >>> weights = {k: v.clone() for k, v in net.state_dict().items()}
        >>> adapters = AdapterManager(net, rank=2)
        >>> adapters.add("a", seed=0); adapters.add("b", seed=1)
        >>> adapters.names, adapters.active
        (['a', 'b'], 'b')
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = adapters.save("b", f"{d}/b.safetensors")
        ...     adapters.remove("b")
        ...     adapters.load(f"{d}/b.safetensors", name="b2")
        'b2'
        >>> adapters.activate("a"); adapters.merge(); adapters.unmerge()
        >>> adapters.remove_all()
        >>> all(torch.equal(weights[k], v) for k, v in net.state_dict().items())
        True
    """

    def __init__(
        self,
        model: nn.Module,
        backbone: nn.Module | None = None,
        *,
        rank: int = 64,
        alpha: float = 32,
        dropout: float = 0.0,
        target_modules: Sequence[str] | None = None,
    ) -> None:
        self.model = model
        self.backbone = backbone if backbone is not None else find_backbone(model)
        self.target_modules = tuple(target_modules) if target_modules else lora_targets(self.backbone)
        self.rank, self.alpha, self.dropout = self._check(rank, alpha, dropout)
        # GPT-2's Conv1D stores its weight as (in, out): peft must be told
        self._fan_in_fan_out = any(
            type(m).__name__ == "Conv1D" and name.rsplit(".", 1)[-1] in self.target_modules
            for name, m in self.backbone.named_modules()
        )
        self._tuner: LoraModel | None = None
        self._active: str | None = None
        self._merged: str | None = None
        self._base_copy: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}

    @staticmethod
    def _check(rank, alpha, dropout) -> tuple[int, float, float]:
        if int(rank) != rank or rank < 1:
            raise AdapterError(f"rank: expected a positive integer, got {rank!r}")
        if alpha <= 0:
            raise AdapterError(f"alpha: expected a positive number, got {alpha!r}")
        if not 0.0 <= dropout < 1.0:
            raise AdapterError(f"dropout: expected a number in [0, 1), got {dropout!r}")
        return int(rank), float(alpha), float(dropout)

    # ----------------------------------------------------------------- state
    @property
    def names(self) -> list[str]:
        """The adapters that exist, in the order they were added."""
        return list(self._tuner.peft_config) if self._tuner is not None else []

    @property
    def active(self) -> str | None:
        """The adapter the backbone applies, or ``None`` (base model)."""
        return self._active

    @property
    def merged(self) -> str | None:
        """The adapter merged into the base weights, or ``None``."""
        return self._merged

    def config(self, name: str) -> dict:
        """Rank, alpha, dropout and target modules of one adapter."""
        cfg = self._config(name)
        return {
            "rank": int(cfg.r),
            "alpha": float(cfg.lora_alpha),
            "dropout": float(cfg.lora_dropout),
            "target_modules": sorted(cfg.target_modules),
        }

    def _config(self, name: str) -> LoraConfig:
        if name not in self.names:
            raise AdapterError(f"no adapter named {name!r}; adapters: {self.names}")
        return self._tuner.peft_config[name]

    def _lora_layers(self) -> Iterator[tuple[str, LoraLayer]]:
        for path, module in self.backbone.named_modules():
            if isinstance(module, LoraLayer):
                yield path, module

    def parameters(self, name: str | None = None) -> list[nn.Parameter]:
        """The LoRA parameters of one adapter (default: the active one), A before B per layer."""
        name = name if name is not None else self._active
        self._config(name)
        params = []
        for _, layer in self._lora_layers():
            if name in layer.lora_A:
                params += [layer.lora_A[name].weight, layer.lora_B[name].weight]
        return params

    def state_dict(self, name: str | None = None) -> dict[str, torch.Tensor]:
        """One adapter's tensors, keyed ``<module path>.lora_A`` / ``.lora_B`` (name-free)."""
        name = name if name is not None else self._active
        self._config(name)
        out = {}
        for path, layer in self._lora_layers():
            if name in layer.lora_A:
                out[f"{path}.lora_A"] = layer.lora_A[name].weight.detach()
                out[f"{path}.lora_B"] = layer.lora_B[name].weight.detach()
        return out

    # ------------------------------------------------------------ lifecycle
    def add(
        self,
        name: str,
        *,
        rank: int | None = None,
        alpha: float | None = None,
        dropout: float | None = None,
        seed: int | None = None,
        activate: bool = True,
    ) -> None:
        """Add a fresh adapter (``B = 0``: the model's outputs do not change yet).

        Args:
            name: a new adapter name (a scene's name).
            rank, alpha, dropout: override the manager's defaults.
            seed: seeds the random init of ``A`` (the global RNG is left as it was).
                Defaults to ``None`` (the global torch RNG).
            activate: make it the active adapter. Defaults to ``True``.
        """
        if not isinstance(name, str) or not name or "." in name:
            raise AdapterError(f"adapter name: expected a non-empty string without '.', got {name!r}")
        if name in self.names:
            raise AdapterError(f"an adapter named {name!r} exists already; remove it first")
        rank, alpha, dropout = self._check(
            self.rank if rank is None else rank,
            self.alpha if alpha is None else alpha,
            self.dropout if dropout is None else dropout,
        )
        cfg = LoraConfig(
            r=rank,
            lora_alpha=alpha,
            lora_dropout=dropout,
            target_modules=list(self.target_modules),
            fan_in_fan_out=self._fan_in_fan_out,
            bias="none",
        )
        if self._merged is not None:
            self.unmerge()
        requires_grad = {p: p.requires_grad for p in self.backbone.parameters()}
        training = self.backbone.training
        with torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext():
            if seed is not None:
                torch.manual_seed(seed)
            if self._tuner is None:
                self._tuner = LoraModel(self.backbone, cfg, name)
            else:
                self._tuner.peft_config[name] = cfg
                self._tuner.inject_adapter(self.backbone, name)
        # peft freezes every non-LoRA weight of the backbone: give them back their flags
        for p, flag in requires_grad.items():
            p.requires_grad_(flag)
        self.backbone.train(training)
        if activate or self._active is None:
            self.activate(name)
        else:
            self._tuner.set_adapter(self._active)

    def activate(self, name: str | None) -> None:
        """Switch the backbone to adapter ``name`` (``None``: the base model, adapters kept)."""
        if name is not None:
            self._config(name)
        if self._merged is not None and self._merged != name:
            self.unmerge()
        if self._tuner is not None:
            if name is None:
                self._tuner.disable_adapter_layers()
            else:
                self._tuner.enable_adapter_layers()
                self._tuner.set_adapter(name)
                for p in self.parameters(name):
                    p.requires_grad_(True)
        self._active = name

    @contextlib.contextmanager
    def disabled(self):
        """Run the base model inside this block (exactly: the adapters are skipped, not undone).

        Examples:
            >>> import torch
            >>> net = torch.nn.Module(); net.up_proj = torch.nn.Linear(2, 2)
            >>> adapters = AdapterManager(net, rank=1); adapters.add("s")
            >>> with adapters.disabled():
            ...     adapters.active is None
            True
            >>> adapters.active
            's'
        """
        previous = self._active
        self.activate(None)
        try:
            yield self
        finally:
            if previous is not None and previous in self.names:
                self.activate(previous)

    def remove(self, name: str) -> None:
        """Delete an adapter; with none left, the backbone's original modules are put back."""
        self._config(name)
        if self._merged == name:
            self.unmerge()
        if self._active == name:
            self.activate(None)
        if len(self.names) == 1:
            self._tuner.unload()  # replaces every LoRA layer by its (untouched) base layer
            self._tuner = None
        else:
            # point peft at a surviving adapter first, or it warns and picks one itself
            self._tuner.set_adapter(self._active or next(n for n in self.names if n != name))
            self._tuner.delete_adapter(name)
            if self._active is None:
                self._tuner.disable_adapter_layers()

    def remove_all(self) -> None:
        """Delete every adapter (the backbone is then exactly the base model)."""
        for name in self.names:
            self.remove(name)

    # ----------------------------------------------------------------- merge
    def merge(self, name: str | None = None) -> None:
        """Fold adapter ``name`` (default: the active one) into the base weights.

        The targeted base weights are copied first, so :meth:`unmerge`
        restores them bit for bit.
        """
        name = name if name is not None else self._active
        if name is None:
            raise AdapterError("merge: no adapter is active and none was named")
        self._config(name)
        if self._merged == name:
            return
        if self._merged is not None:
            self.unmerge()
        self.activate(name)
        self._base_copy = {}
        for path, layer in self._lora_layers():
            base = layer.get_base_layer()
            bias = base.bias.detach().clone() if getattr(base, "bias", None) is not None else None
            self._base_copy[path] = (base.weight.detach().clone(), bias)
        self._tuner.merge_adapter([name])
        self._merged = name

    def unmerge(self) -> None:
        """Undo :meth:`merge` by copying the saved base weights back (not by subtraction)."""
        if self._merged is None:
            return
        layers = dict(self._lora_layers())
        with torch.no_grad():
            for path, (weight, bias) in self._base_copy.items():
                base = layers[path].get_base_layer()
                base.weight.copy_(weight)
                if bias is not None:
                    base.bias.copy_(bias)
                layers[path].merged_adapters.clear()
        self._base_copy = {}
        self._merged = None

    # ------------------------------------------------------------------ files
    def save(self, name: str, path: str | Path, *, peft: bool = True, base_digest: str | None = None,
             base_model: str | None = None) -> Path:
        """Write one adapter to a safetensors file (settings and a SHA-256 in the header).

        Args:
            name: the adapter.
            path: the checked file (``<folder>/<name>.safetensors``), the one :meth:`load` reads.
            peft: also write peft's layout into the folder ``path`` without its suffix
                (:meth:`save_peft`). Defaults to ``True``.
            base_digest: the base policy's :attr:`~worldagen_rl.policy.WorldAgenPolicy.weights_digest`,
                written as ``base_policy_sha256`` so that :meth:`load` can refuse the adapter on
                another policy. Defaults to ``None`` (an adapter bound to no policy).
            base_model: the peft copy's ``base_model_name_or_path`` (:meth:`save_peft`).

        Returns:
            ``path``.
        """
        tensors = {k: v.cpu().contiguous() for k, v in self.state_dict(name).items()}
        meta = {
            "format": _FORMAT,
            "name": name,
            "config": json.dumps(self.config(name)),
            "sha256": tensor_digest(tensors),
        }
        if base_digest is not None:
            meta[BASE_DIGEST] = base_digest
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, save(tensors, metadata=meta))
        if peft:
            self.save_peft(name, path.with_suffix(""), base_model=base_model)
        return path

    def save_peft(self, name: str, folder: str | Path, *, base_model: str | None = None) -> Path:
        """Write one adapter as ``PeftModel.save_pretrained`` does: ``adapter_config.json`` and
        ``adapter_model.safetensors`` in ``folder`` (replaced whole, through a temporary folder).

        ``base_model`` is written as ``base_model_name_or_path``: the base policy's Hub id
        or folder (peft's field for the model the adapter goes on). Defaults to ``None``.

        The tensor keys are peft's (``base_model.model.<module path>.lora_A.weight``,
        the adapter's name left out), relative to the manager's backbone: load the
        folder with peft on a backbone of the same architecture.

        Examples:
            >>> import tempfile, torch
            >>> from peft import PeftModel
            >>> net = torch.nn.Module(); net.up_proj = torch.nn.Linear(2, 2)
            >>> adapters = AdapterManager(net, rank=1); adapters.add("s")
            >>> fresh = torch.nn.Module(); fresh.up_proj = torch.nn.Linear(2, 2)
            >>> with tempfile.TemporaryDirectory() as d:
            ...     folder = adapters.save_peft("s", f"{d}/s")
            ...     type(PeftModel.from_pretrained(fresh, folder)).__name__
            'PeftModel'
        """
        cfg = copy.deepcopy(self._config(name))
        return _write_peft(cfg, self.state_dict(name), folder, base_model)

    def load(self, path: str | Path, name: str | None = None, *, activate: bool = True,
             base_digest: str | None = None) -> str:
        """Add the adapter stored in ``path`` under ``name`` (default: its saved name).

        Args:
            base_digest: the weights digest of the policy it goes on: an adapter bound to
                another policy is refused; one bound to none (saved before bindings) loads
                with a one-line warning. Defaults to ``None`` (no check).

        Returns:
            the adapter's name.

        Raises:
            AdapterError: one line naming the file, if it is missing, truncated,
                altered, made for another backbone, or bound to another policy.
        """
        path = Path(path)
        meta, tensors, cfg = read_adapter(path)
        rank, alpha, dropout = cfg["rank"], cfg["alpha"], cfg["dropout"]
        bound = meta.get(BASE_DIGEST)
        if base_digest is not None and bound is not None and bound != base_digest:
            raise AdapterError(f"{path}: made on the policy with weights sha256 {bound[:12]}, not this one "
                               f"({base_digest[:12]}); an adapter only fits the policy it was trained on")
        if base_digest is not None and bound is None:
            warnings.warn(f"{path}: an adapter from before bindings (no {BASE_DIGEST} in its header): not checked "
                          "against the policy it goes on", stacklevel=2)
        if sorted(cfg.get("target_modules", [])) != sorted(self.target_modules):
            raise AdapterError(
                f"{path}: adapter targets {cfg.get('target_modules')}, this backbone {sorted(self.target_modules)}"
            )
        name = name if name is not None else meta.get("name", path.stem)
        self.add(name, rank=rank, alpha=alpha, dropout=dropout, activate=activate)
        try:
            own = self.state_dict(name)
            missing = sorted(set(own) - set(tensors))
            extra = sorted(set(tensors) - set(own))
            if missing or extra:
                what = f"missing {missing[0]}" if missing else f"unexpected {extra[0]}"
                raise AdapterError(f"{path}: does not fit this backbone ({what})")
            for key, value in own.items():
                if value.shape != tensors[key].shape:
                    raise AdapterError(
                        f"{path}: {key} has shape {tuple(tensors[key].shape)}, the backbone expects {tuple(value.shape)}"
                    )
            with torch.no_grad():
                for key, value in own.items():
                    value.copy_(tensors[key])
        except AdapterError:
            self.remove(name)
            raise
        return name

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(backbone={type(self.backbone).__name__}, targets={list(self.target_modules)}, "
            f"adapters={self.names}, active={self._active!r}, merged={self._merged!r})"
        )


def _write_peft(cfg: LoraConfig, tensors: dict[str, torch.Tensor], folder: str | Path, base_model: str | None) -> Path:
    """peft's layout of one adapter (``tensors`` keyed as :meth:`AdapterManager.state_dict` keys them) in ``folder``."""
    cfg.inference_mode = True  # as save_pretrained writes it
    cfg.base_model_name_or_path = base_model
    tensors = {f"base_model.model.{k}.weight": v.cpu().contiguous() for k, v in tensors.items()}
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(tensors, str(tmp / SAFETENSORS_WEIGHTS_NAME), metadata={"format": "pt"})
    cfg.save_pretrained(str(tmp))  # adapter_config.json
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    return folder


def read_adapter(path: str | Path) -> tuple[dict, dict[str, torch.Tensor], dict]:
    """An adapter file checked: ``(header, tensors, settings)``, the tensors matching the header's SHA-256.

    Raises:
        AdapterError: one line naming the file, if it is missing, truncated, altered, not
            an adapter file, or its settings are unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise AdapterError(f"{path}: no such adapter file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise AdapterError(f"{path}: unreadable adapter file ({first})") from None
    if meta.get("format") != _FORMAT:
        raise AdapterError(f"{path}: not a worldagen_rl adapter file (format {meta.get('format')!r})")
    if tensor_digest(tensors) != meta.get("sha256"):
        raise AdapterError(f"{path}: adapter tensors do not match their SHA-256 (altered or corrupt file)")
    try:
        cfg = json.loads(meta["config"])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise AdapterError(f"{path}: bad adapter settings in the header ({err})") from None
    lacking = [k for k in ("rank", "alpha", "dropout") if not isinstance(cfg, dict) or k not in cfg]
    if lacking:
        raise AdapterError(f"{path}: bad adapter settings in the header (no {lacking[0]!r})")
    return meta, tensors, cfg


def adapter_card(name: str, settings: dict, *, base: str, base_digest: str | None, base_revision: str | None = None,
                 license: str | None = None) -> str:
    """An adapter's card (``README.md``): front matter and a body naming its base policy and the digest it is bound to.

    ``base`` is the base policy's Hub id (then also the front matter's ``base_model``) or folder.

    Examples:
        >>> from huggingface_hub import ModelCard
        >>> card = ModelCard(adapter_card("lift_mass2--0123456789ab", {"rank": 8, "alpha": 32, "dropout": 0.0,
        ...                  "target_modules": ["q_proj"]}, base="user/lift", base_digest="ab" * 32))
        >>> card.data.base_model, card.data.base_policy_sha256[:6], card.data.library_name
        ('user/lift', 'ababab', 'peft')
    """
    meta = {"library_name": "peft", "license": license or hub.DEFAULT_LICENSE, "pipeline_tag": "robotics",
            "tags": ["lora", "robotics", "world-model", "worldagen", "test-time-training"]}
    if hub.is_repo_id(base):
        meta["base_model"] = base
    if base_digest is not None:
        meta[BASE_DIGEST] = base_digest
    at = f" at commit {base_revision}" if base_revision else ""
    load = (f'policy = WorldAgenPolicy.from_pretrained("{base}"{f", revision={base_revision!r}" if base_revision else ""})'
            if hub.is_repo_id(base) else f'policy = WorldAgenPolicy.from_pretrained("{base}")')
    body = "\n".join([
        f"# WorldAgen LoRA adapter: {name}", "",
        f"- base policy: {base}{at}; its weights' sha256 {base_digest or 'not recorded (an adapter from before bindings)'}",
        f"- LoRA: rank {settings['rank']}, alpha {settings['alpha']:g}, dropout {settings['dropout']:g}, on "
        f"{', '.join(settings.get('target_modules', []))}",
        "- made by test-time training (world-model loss only) in one scene; it only fits the base policy above", "",
        "```python", "from huggingface_hub import hf_hub_download", "from worldagen_rl.policy import WorldAgenPolicy", "",
        load, f'policy.load_adapter(hf_hub_download("REPO", "{name}.safetensors"))  # REPO: this repository', "```", "",
        "`adapter_config.json` and `adapter_model.safetensors` are the same adapter in peft's layout, for "
        "`PeftModel.from_pretrained(backbone, REPO)` on the base policy's backbone.", ""])
    return hub.front_matter(meta, body)


def adapter_repo(file: str | Path, folder: str | Path, *, base: str, base_digest: str | None = None,
                 base_revision: str | None = None, license: str | None = None) -> Path:
    """Lay out in ``folder`` what :func:`push_adapter` uploads for the adapter ``file``, and return it.

    The repository holds the checked file as it is (``<name>.safetensors``, what
    :meth:`~worldagen_rl.policy.WorldAgenPolicy.load_adapter` reads), peft's layout at its
    root (``adapter_config.json`` with ``base_model_name_or_path`` = ``base``,
    ``adapter_model.safetensors``), written from the checked file, and its card
    (:func:`adapter_card`).

    Args:
        base: the base policy's Hub id or folder.
        base_digest: the base policy's weights digest: the file must be bound to it
            (``None``: not checked, the card gives the file's own binding).

    Raises:
        AdapterError: the file does not check, or is bound to another policy.

    Examples:
        >>> net = torch.nn.Module(); net.up_proj = torch.nn.Linear(2, 2)
        >>> adapters = AdapterManager(net, rank=1); adapters.add("s--0123456789ab", seed=0)
        >>> d = Path(tempfile.mkdtemp())
        >>> file = adapters.save("s--0123456789ab", d / "adapters" / "s--0123456789ab.safetensors", base_digest="ab" * 32)
        >>> repo = adapter_repo(file, d / "repo", base="user/lift", base_digest="ab" * 32)
        >>> sorted(p.name for p in repo.iterdir())
        ['README.md', 'adapter_config.json', 'adapter_model.safetensors', 's--0123456789ab.safetensors']
        >>> json.loads((repo / "adapter_config.json").read_text())["base_model_name_or_path"]
        'user/lift'
    """
    file, folder = Path(file), Path(folder)
    meta, tensors, settings = read_adapter(file)
    bound = meta.get(BASE_DIGEST)
    if base_digest is not None and bound is not None and bound != base_digest:
        raise AdapterError(f"{file}: made on the policy with weights sha256 {bound[:12]}, not {base} "
                           f"({base_digest[:12]}); an adapter is shared with the policy it was trained on")
    targets = settings.get("target_modules") or []
    # GPT-2's Conv1D stores its weight as (in, out), as AdapterManager tells peft
    cfg = LoraConfig(r=int(settings["rank"]), lora_alpha=float(settings["alpha"]), lora_dropout=float(settings["dropout"]),
                     target_modules=list(targets), fan_in_fan_out=bool(targets) and set(targets) <= set(GPT2_TARGETS),
                     bias="none")
    peft_dir = _write_peft(cfg, {k.removesuffix(".weight"): v for k, v in tensors.items()}, folder / ".peft", base)
    hub.stage({file.name: file, **{p.name: p for p in peft_dir.iterdir()}}, folder)
    shutil.rmtree(peft_dir)
    (folder / "README.md").write_text(adapter_card(file.stem, settings, base=base, base_digest=bound or base_digest,
                                                   base_revision=base_revision, license=license))
    return folder


def push_adapter(file: str | Path, repo_id: str, *, base: str, base_digest: str | None = None,
                 base_revision: str | None = None, license: str | None = None, branch: str | None = None,
                 commit_message: str | None = None, private: bool | None = None, token: str | None = None,
                 create_pr: bool = False):
    """Upload one adapter file alone to the Hub repository ``repo_id``: :func:`adapter_repo`'s folder, one commit.

    Returns:
        ``huggingface_hub``'s ``CommitInfo`` (``.oid``: the commit's sha).
    """
    with tempfile.TemporaryDirectory() as tmp:
        folder = adapter_repo(file, Path(tmp) / "adapter", base=base, base_digest=base_digest,
                              base_revision=base_revision, license=license)
        return hub.upload(folder, repo_id, branch=branch, commit_message=commit_message, private=private, token=token,
                          create_pr=create_pr)
