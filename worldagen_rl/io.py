"""Files that are whole or absent, and the digests that say which file is which.

A leaf module (it imports nothing of the package): every layer that writes a
result, a checkpoint or a cache writes it through :func:`write_atomic`, and
every layer that reads an artifact back checks it against a digest made by
:func:`sha256_file` or :func:`json_digest`.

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
import signal
import threading
from pathlib import Path
from typing import Any

import torch

__all__ = ["ignore_file_size_signal", "json_digest", "sha256_file", "tensor_digest", "write_atomic"]


def write_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file renamed into place.

    A process killed at any moment leaves the old file or the new one, never
    a torn one (the temporary ``.<name>.tmp`` may be left beside it).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "figures.json"
        >>> write_atomic(path, "{}")
        >>> path.read_text()
        '{}'
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
