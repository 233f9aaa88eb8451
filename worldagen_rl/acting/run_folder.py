"""Which policy folder a run folder names: its ``checkpoints/last`` and ``best`` pointers, read.

Pretraining writes them (:mod:`worldagen_rl.train.checkpoint`: a checkpoint
under a temporary name, renamed when complete, then the pointer replaced
atomically); evaluation and TTT only read them, to find the policy they act
with::

    run/checkpoints/step-000250/   a policy folder
    run/checkpoints/last           text file: the name of the newest complete checkpoint
    run/checkpoints/best           text file: the checkpoint with the best evaluation

Examples:
    >>> import tempfile
    >>> run = Path(tempfile.mkdtemp())
    >>> (run / "checkpoints" / "step-000003").mkdir(parents=True)
    >>> _ = (run / "checkpoints" / LAST).write_text("step-000003")
    >>> latest_checkpoint(run).name, [resolve_checkpoint(p).name for p in (run, run / "checkpoints" / LAST)]
    ('step-000003', ['step-000003', 'step-000003'])
    >>> best_checkpoint(run) is None
    True
"""

from __future__ import annotations

from pathlib import Path

from worldagen_rl.errors import CheckpointError

#: the pointer files of ``checkpoints/``
LAST, BEST = "last", "best"


def follow_pointer(pointer: Path) -> Path | None:
    """The checkpoint folder a pointer file names, ``None`` without the file; a dangling one is a
    :class:`~worldagen_rl.errors.CheckpointError`."""
    if not pointer.is_file():
        return None
    path = pointer.parent / pointer.read_text().strip()
    if not path.is_dir():
        raise CheckpointError(f"{pointer}: points at {path.name}, which does not exist")
    return path


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint ``last`` points at, or ``None`` if the run has none."""
    return follow_pointer(Path(run_dir) / "checkpoints" / LAST)


def best_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint ``best`` points at (the best evaluation so far), or ``None``."""
    return follow_pointer(Path(run_dir) / "checkpoints" / BEST)


def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint folder that ``path`` names: the folder itself, a ``last`` or ``best`` pointer, or a run folder.

    Raises:
        CheckpointError: a path that does not exist, or a run without a complete checkpoint.
    """
    path = Path(path)
    if path.is_file() and path.name in (LAST, BEST):
        found = follow_pointer(path)
    elif path.is_dir() and not (path / "model.safetensors").exists() and (path / "checkpoints").is_dir():
        found = latest_checkpoint(path)
    elif path.exists():
        return path
    else:
        raise CheckpointError(f"{path}: no such checkpoint")
    if found is None:
        raise CheckpointError(f"{path}: the run has no complete checkpoint")
    return found


__all__ = ["BEST", "LAST", "best_checkpoint", "follow_pointer", "latest_checkpoint", "resolve_checkpoint"]
