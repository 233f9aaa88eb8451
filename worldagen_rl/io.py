"""Files that are whole or absent, the digests that say which file is which, and strict weight loading.

A leaf module (of the package it imports only :mod:`~worldagen_rl.errors`):
every layer that writes a result, a checkpoint or a cache writes it through
:func:`write_atomic`; every layer that reads an artifact back checks it
against a digest made by :func:`sha256_file` or :func:`json_digest`; and
every layer that loads weights (the model, the policy, checkpoints) loads
them through :func:`load_model_state` and :func:`load_state_strict`, whose
errors name the file and the tensors.

Examples:
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "figures.json"
    >>> write_atomic(path, '{"success": 1}')
    >>> sha256_file(path)[:12]
    '89427b81c7dc'
    >>> json_digest({"b": 1, "a": 2}) == json_digest({"a": 2, "b": 1})
    True
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import signal
import socket
import threading
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from worldagen_rl.errors import CheckpointError

__all__ = [
    "describe_mismatch", "ignore_file_size_signal", "json_digest", "load_model_state", "load_state_strict",
    "sha256_file", "tensor_digest", "write_atomic",
]


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` through a temporary file renamed into place.

    A process killed at any moment leaves the old file or the new one, never
    a torn one. Each writer has a temporary file of its own
    (``.<name>.tmp-<host>-<pid>-<hex>``), so processes writing the same path
    at once each replace it whole, the last rename winning; one left by a
    writer that was killed is removed by the next write of the path on the
    same machine. The file's mode is the one ``open(path, "w")`` gives
    (``0o666`` less the umask), and the rename is flushed to the folder.

    Raises:
        OSError: the write failed (a full disk, a file-size limit): ``path`` is left
            as it was, the temporary file removed, and the error's filename is ``path``.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "figures.json"
        >>> write_atomic(path, "{}")
        >>> write_atomic(path, b"[]")
        >>> path.read_text(), [p.name for p in path.parent.iterdir()]
        ('[]', ['figures.json'])
    """
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = _temporary(path)
    try:
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(payload)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(path)) from None
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
    _remove_stale(path)


def _temporary_prefix(path: Path) -> str:
    """The start of the names of this machine's temporary files of ``path`` (the writer's pid follows)."""
    return f".{path.name}.tmp-{socket.gethostname()}-"


def _remove_stale(path: Path) -> None:
    """Remove the temporary files of ``path`` whose writer, a process of this machine, has ended (killed while it
    wrote); another machine's (a shared folder) are its own to remove."""
    prefix = _temporary_prefix(path)
    with os.scandir(path.parent) as entries:
        stale = [e.name for e in entries if e.name.startswith(prefix)]
    for name in stale:
        pid = name[len(prefix):].partition("-")[0]
        if pid.isdigit() and not _running(int(pid)):
            (path.parent / name).unlink(missing_ok=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _temporary(path: Path) -> tuple[int, Path]:
    """A new file beside ``path`` that only this call holds, open for writing: ``(fd, its path)``.

    Created as ``open()`` creates a file (``O_CREAT`` with mode ``0o666``, the kernel applying the
    umask and the folder's default ACL), where ``tempfile.mkstemp`` would make it ``0o600``; ``O_EXCL``
    makes the name this writer's own.
    """
    while True:
        tmp = path.with_name(f"{_temporary_prefix(path)}{os.getpid()}-{secrets.token_hex(4)}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), tmp
        except FileExistsError:
            continue


def ignore_file_size_signal() -> None:
    """Let a file-size limit (``ulimit -f``, RLIMIT_FSIZE) fail a write with EFBIG instead of killing the process.

    The kernel sends SIGXFSZ to a process that writes past the limit, and its
    default action ends the process with no word; ignored, the write raises
    ``OSError(EFBIG)``, which a command reports in one line. CPython ignores it
    at start already; a program embedding the package may not have. Only the
    main thread may set it (elsewhere this does nothing).

    Examples:
        >>> ignore_file_size_signal()
        >>> signal.getsignal(signal.SIGXFSZ) == signal.SIG_IGN
        True
    """
    if hasattr(signal, "SIGXFSZ") and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def sha256_file(path: str | Path, *, chunk: int = 1 << 20) -> str:
    """The hex sha256 of a file's bytes, read in chunks (weights can be large).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "w.bin"
        >>> _ = path.write_bytes(b"")
        >>> sha256_file(path)
        'e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855'
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def json_digest(data: Any) -> str:
    """The hex sha256 of ``data`` as canonical JSON (sorted keys, no spaces).

    The same figures give the same digest whatever the order they were written
    in, so a cell or a cached result can carry the digest of its own figures.

    Examples:
        >>> json_digest([1, 2]) == json_digest([1, 2]), json_digest([1, 2]) == json_digest([2, 1])
        (True, False)
    """
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """The hex sha256 of a ``{name: tensor}`` dict: names, dtypes, shapes and bytes, in sorted order.

    The digest of weights held in memory (a file's is :func:`sha256_file`).

    Examples:
        >>> tensor_digest({"w": torch.zeros(2)}) == tensor_digest({"w": torch.zeros(2)})
        True
        >>> tensor_digest({"w": torch.zeros(2)}) == tensor_digest({"w": torch.zeros(2, dtype=torch.float64)})
        False
    """
    digest = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        digest.update(key.encode())
        digest.update(str(t.dtype).encode())
        digest.update(str(tuple(t.shape)).encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def load_model_state(ckpt: str | Path) -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint folder (or a ``.safetensors`` file)."""
    ckpt = Path(ckpt)
    file = ckpt if ckpt.suffix == ".safetensors" else ckpt / "model.safetensors"
    if not file.is_file():
        raise CheckpointError(f"{file}: no such checkpoint file")
    try:
        return load_file(str(file))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{file}: unreadable safetensors file ({err})") from None


def describe_mismatch(model: torch.nn.Module, state_dict: dict[str, torch.Tensor], shown: int = 3) -> str:
    """What differs between a state dict and a model's: the missing, unexpected and wrong-shape tensors.

    Each kind gives its count and its first ``shown`` names; empty when the names and shapes agree.

    Examples:
        >>> model = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1))
        >>> state = {"0.weight": torch.zeros(4, 2), "0.bias": torch.zeros(3), "2.weight": torch.zeros(1)}
        >>> print(describe_mismatch(model, state))
        2 missing (1.weight, 1.bias); 1 unexpected (2.weight); 1 of another shape, file vs model (0.weight [4, 2] vs [3, 2])
    """
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    shapes = [
        f"{k} {list(state_dict[k].shape)} vs {list(v.shape)}"
        for k, v in own.items()
        if k in state_dict and hasattr(v, "shape") and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    parts = []
    for label, names in (("missing", missing), ("unexpected", unexpected), ("of another shape, file vs model", shapes)):
        if names:
            more = f", ... {len(names) - shown} more" if len(names) > shown else ""
            parts.append(f"{len(names)} {label} ({', '.join(names[:shown])}{more})")
    return "; ".join(parts)


def load_state_strict(model: torch.nn.Module, state_dict: dict[str, torch.Tensor], file: str | Path) -> None:
    """``model.load_state_dict(state_dict, strict=True)``, or a :class:`CheckpointError` naming ``file`` and the tensors.

    Examples:
        >>> try:
        ...     load_state_strict(torch.nn.Linear(2, 2), {"weight": torch.zeros(2, 2)}, "model.safetensors")
        ... except CheckpointError as err:
        ...     print(err)
        model.safetensors: does not match the model: 1 missing (bias)
    """
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as err:
        what = describe_mismatch(model, state_dict) or " ".join(str(err).split())
        raise CheckpointError(f"{file}: does not match the model: {what}") from None
