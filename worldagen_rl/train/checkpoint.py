"""Checkpoints that never need pickle: safetensors for tensors, JSON for the rest.

A run folder holds one folder per checkpoint and a ``last`` pointer::

    run/
      checkpoints/
        step-000250/
          model.safetensors        the model's state dict
          config.json, stats.json, vocabulary.json, recipe.yaml, README.md
                                   pretraining's: the folder is a policy folder
                                   (:class:`~worldagen_rl.policy.WorldAgenPolicy`)
          training_state/
            tensors.safetensors    optimiser moments, RNG states
            state.json             everything else (step, scheduler, python/numpy RNG)
        last                       text file: the name of the newest complete checkpoint
        best                       text file: the checkpoint with the best evaluation
                                   (``train.eval_every``; its ``eval.json`` holds the figures)

A checkpoint is written under a temporary name and renamed when complete,
and ``last`` (and ``best``) are replaced atomically after that, so a run
killed at any moment leaves the previous checkpoint and pointers intact.
The pointers are read by :mod:`worldagen_rl.acting.run_folder` (``latest_checkpoint``,
``best_checkpoint``, ``resolve_checkpoint``), where acting finds the policy it acts with.

Examples:
    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 2)
    >>> opt = torch.optim.AdamW(model.parameters())
    >>> model(torch.ones(1, 2)).sum().backward(); opt.step()
    >>> with tempfile.TemporaryDirectory() as run:
    ...     _ = save_checkpoint(run, step=1, model=model, optimizer=opt)
    ...     ckpt = latest_checkpoint(run)
    ...     state = load_checkpoint(ckpt, model=model, optimizer=opt)
    >>> state["step"]
    1
"""

from __future__ import annotations

import json
import os
import random
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from worldagen_rl.acting.run_folder import BEST, LAST, latest_checkpoint
from worldagen_rl.errors import CheckpointError, WriteError
from worldagen_rl.io import load_model_state, load_state_strict, write_atomic


def _flatten(obj: Any, tensors: dict[str, torch.Tensor], prefix: str = "t") -> Any:
    """Replace every tensor in a nested container by a reference into ``tensors``."""
    if isinstance(obj, torch.Tensor):
        key = f"{prefix}{len(tensors)}"
        tensors[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        if not all(isinstance(k, (str, int)) for k in obj):
            raise TypeError(f"cannot store dict keys of type {[type(k) for k in obj]}")
        # JSON keys are strings: remember which ones were ints (optimizer param ids)
        return {"__dict__": [[k, _flatten(v, tensors, prefix)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return {"__list__": [_flatten(v, tensors, prefix) for v in obj], "tuple": isinstance(obj, tuple)}
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    raise TypeError(f"cannot store a {type(obj).__name__} in a checkpoint")


def _unflatten(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__dict__" in obj:
            return {k: _unflatten(v, tensors) for k, v in obj["__dict__"]}
        if "__list__" in obj:
            items = [_unflatten(v, tensors) for v in obj["__list__"]]
            return tuple(items) if obj["tuple"] else items
        if "__ndarray__" in obj:
            return np.asarray(obj["__ndarray__"], dtype=obj["dtype"])
    return obj


def _write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path``, flushed; an ``OSError`` from the disk names ``path`` (a failed write() does not)."""
    try:
        with open(path, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as err:
        raise OSError(err.errno, err.strerror, str(path)) from None


def _write_json(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(data, indent=1))


def rng_state() -> dict[str, Any]:
    """The python, numpy and torch RNG states (torch's as a tensor)."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])


def save_checkpoint(
    run_dir: str | Path,
    *,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    recipe: dict | None = None,
    extra: dict | None = None,
    files: dict[str, Any] | None = None,
    model_state: dict[str, torch.Tensor] | None = None,
    optimizer_state: dict | None = None,
) -> Path:
    """Write ``run_dir/checkpoints/step-XXXXXX`` atomically and point ``last`` at it.

    Args:
        recipe: the resolved recipe, written as ``recipe.json``.
        files: more files to write inside the checkpoint, ``{name: data}`` (a ``str`` as
            text, anything else as JSON): pretraining writes the policy folder's. A callable
            ``data(folder)`` is called once every other file is written, and what it returns
            is written (the policy's manifest of the files' digests).
        model_state: the state dict to write instead of ``model.state_dict()``
            (a sharded model's, gathered whole).
        optimizer_state: the same for ``optimizer.state_dict()``.

    Returns:
        the checkpoint folder.
    """
    root = Path(run_dir) / "checkpoints"
    name = f"step-{step:06d}"
    final = root / name
    tmp = root / f".{name}.tmp"
    try:
        root.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "training_state").mkdir(parents=True)
        _write_folder(tmp, model=model, optimizer=optimizer, scheduler=scheduler, recipe=recipe, extra=extra,
                      files=files, model_state=model_state, optimizer_state=optimizer_state, step=step)
    except OSError as err:
        # a disk that is full or a file-size limit: the checkpoints before this one are left as they were
        shutil.rmtree(tmp, ignore_errors=True)
        number = WriteError.no_room(err)
        if number is None:
            raise
        try:
            kept = latest_checkpoint(run_dir)
        except CheckpointError:
            kept = None
        raise WriteError(f"{err.filename or tmp}: cannot be written ({os.strerror(number)}); the checkpoint of step "
                         f"{step} is not kept, {f'the last is {kept.name}' if kept else 'the run has none'}") from None
    if final.exists():  # a checkpoint of the same step from a run that resumed before it
        shutil.rmtree(final)
    os.replace(tmp, final)
    try:
        _point(root / LAST, name)
    except OSError as err:
        if WriteError.no_room(err) is None:
            raise
        raise WriteError(f"{root / LAST}: cannot be written ({err.strerror}); it still points at the checkpoint "
                         f"before {name}") from None
    return final


def _write_folder(tmp: Path, *, model, optimizer, scheduler, recipe, extra, files, model_state, optimizer_state,
                  step: int) -> None:
    """The files of one checkpoint, written into its temporary folder ``tmp``."""
    source = model_state if model_state is not None else model.state_dict()
    state_dict = {k: v.detach().cpu().contiguous() for k, v in source.items()}
    _write_bytes(tmp / "model.safetensors", save(state_dict))
    if recipe is not None:
        _write_json(tmp / "recipe.json", recipe)
    for file_name, data in (files or {}).items():
        if callable(data):
            continue
        if isinstance(data, str):
            _write_bytes(tmp / file_name, data.encode())
        else:
            _write_json(tmp / file_name, data)
    tensors: dict[str, torch.Tensor] = {}
    state = {
        "step": step,
        "optimizer": _flatten(optimizer_state if optimizer_state is not None else optimizer.state_dict(), tensors)
        if optimizer is not None or optimizer_state is not None else None,
        "scheduler": _flatten(scheduler.state_dict(), tensors) if scheduler is not None else None,
        "rng": _flatten(rng_state(), tensors),
        "extra": _flatten(extra or {}, tensors),
    }
    _write_bytes(tmp / "training_state" / "tensors.safetensors", save(tensors))
    _write_json(tmp / "training_state" / "state.json", state)
    for file_name, data in (files or {}).items():
        if callable(data):  # after every other file: a digest of them
            _write_json(tmp / file_name, data(tmp))


def _point(pointer: Path, name: str) -> None:
    write_atomic(pointer, name)


def mark_best(ckpt: str | Path) -> None:
    """Point ``best`` (beside ``last``) at the checkpoint folder ``ckpt``, atomically.

    Examples:
        >>> import tempfile, torch
        >>> from worldagen_rl.acting.run_folder import best_checkpoint
        >>> with tempfile.TemporaryDirectory() as run:
        ...     ckpt = save_checkpoint(run, step=2, model=torch.nn.Linear(1, 1))
        ...     mark_best(ckpt)
        ...     best_checkpoint(run).name
        'step-000002'
    """
    ckpt = Path(ckpt)
    _point(ckpt.parent / BEST, ckpt.name)


@contextmanager
def kept_rng(device: torch.device | str | None = None):
    """Run a block without moving the python, numpy and torch RNGs (CPU, and ``device``'s when CUDA).

    Examples:
        >>> _ = torch.manual_seed(0); before = torch.rand(1)
        >>> _ = torch.manual_seed(0)
        >>> with kept_rng():
        ...     _ = torch.rand(3), np.random.rand(), random.random()
        >>> torch.equal(torch.rand(1), before)
        True
    """
    device = torch.device(device) if device is not None else None
    cuda = [device] if device is not None and device.type == "cuda" else []
    state = rng_state()
    with torch.random.fork_rng(devices=cuda):
        try:
            yield
        finally:
            set_rng_state(state)


def load_checkpoint(
    ckpt: str | Path,
    *,
    model: torch.nn.Module | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    restore_rng: bool = False,
) -> dict[str, Any]:
    """Load a checkpoint into the given objects; returns its training state.

    Raises:
        CheckpointError: naming the file, if anything is missing, truncated or
            does not match the model.
    """
    ckpt = Path(ckpt)
    if model is not None:
        load_state_strict(model, load_model_state(ckpt), ckpt / "model.safetensors")
    state_file = ckpt / "training_state" / "state.json"
    tensor_file = ckpt / "training_state" / "tensors.safetensors"
    try:
        state = json.loads(state_file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{state_file}: unreadable training state ({err})") from None
    try:
        tensors = load_file(str(tensor_file))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{tensor_file}: unreadable safetensors file ({err})") from None
    try:
        state = {k: _unflatten(v, tensors) for k, v in state.items()}
    except KeyError as err:
        raise CheckpointError(f"{tensor_file}: missing tensor {err}") from None
    if optimizer is not None and state.get("optimizer") is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None and state.get("scheduler") is not None:
        scheduler.load_state_dict(state["scheduler"])
    if restore_rng:
        set_rng_state(state["rng"])
    return state
