"""The package's error types: one base class, one line of message each.

Every error the package raises on purpose derives from :class:`WorldAgenError`;
its message is complete in one line (it names the file, key or step at fault),
so the ``worldagen`` command prints ``worldagen: ...`` and exits with the
class's :attr:`~WorldAgenError.exit_code`: 2 for a recipe or an input the user
can fix before running again, 1 for a fault met while running. Each type is
also the built-in exception it refines (``ValueError`` for bad values,
``RuntimeError`` for faults), so code that catches those still catches it.

This module imports nothing of the package; each type is re-exported where it
is raised (``worldagen_rl.recipe.RecipeError``, ``worldagen_rl.data.store.StoreError``, ...).

Examples:
    >>> try:
    ...     raise RecipeError("lift.yaml: model.n: expected n <= m, got n=5, m=3")
    ... except WorldAgenError as err:
    ...     print(err.exit_code, err)
    2 lift.yaml: model.n: expected n <= m, got n=5, m=3
    >>> NonFiniteLossError.exit_code, isinstance(StoreError("x"), RuntimeError)
    (1, True)
"""

from __future__ import annotations

import errno
import re

__all__ = [
    "AdapterError",
    "CheckpointError",
    "DataFormatError",
    "NonFiniteLossError",
    "PolicyFolderError",
    "RecipeError",
    "SetupError",
    "ShiftError",
    "StoreError",
    "StoreMismatchError",
    "UnmatchedEpisodesError",
    "WorldAgenError",
    "WriteError",
]


class WorldAgenError(Exception):
    """The base of the package's errors; the message is one line.

    Attributes:
        exit_code: the ``worldagen`` command's exit status for this error:
            2 for a recipe or input error, 1 for a fault met while running.
        named: whether the command prints the class name before the message
            (a recipe error's message starts with its file, which says enough).
    """

    exit_code: int = 1
    named: bool = True


class RecipeError(WorldAgenError, ValueError):
    """A recipe that cannot be run; the message is one line naming the file and the key."""

    exit_code = 2
    named = False


class SetupError(WorldAgenError, RuntimeError):
    """This machine cannot run the command as it is set up: an optional package is missing, or an
    environment variable holds a value its reader refuses. The message says what to install or set.

    Examples:
        >>> SetupError.exit_code, isinstance(SetupError("x"), RuntimeError)
        (2, True)
    """

    exit_code = 2
    named = False


class ShiftError(WorldAgenError, ValueError):
    """A distribution shift that the scene cannot take (a table colour where there is no table); the
    message names the shift and the scene.

    Examples:
        >>> ShiftError.exit_code, isinstance(ShiftError("x"), ValueError)
        (2, True)
    """

    exit_code = 2
    named = False


class DataFormatError(WorldAgenError, ValueError):
    """A source file lacks a field, or holds it with the wrong shape or dtype.

    The message names the file and the field, so a broken download or a file of
    another layout is found at once.

    Examples:
        >>> raise DataFormatError("demo.hdf5: data/demo_0/actions has shape (3,), expected (T, 7)")
        Traceback (most recent call last):
        ...
        worldagen_rl.errors.DataFormatError: demo.hdf5: data/demo_0/actions has shape (3,), expected (T, 7)
    """

    exit_code = 2


class StoreError(WorldAgenError, RuntimeError):
    """A store on disk is missing, truncated, altered or of another kind.

    The message is one line and names the file at fault.

    Examples:
        >>> import tempfile
        >>> from worldagen_rl.data.store import TrajectoryStore
        >>> folder = tempfile.mkdtemp()
        >>> try:
        ...     TrajectoryStore.open(folder)
        ... except StoreError as err:
        ...     print(str(err).replace(folder, "FOLDER"))
        FOLDER/meta.json: missing; FOLDER is not a trajectory store
    """


class StoreMismatchError(StoreError):
    """A store that holds other episodes than a command asks to add to it (another source, another reader
    mapping, another image size): the user's input to change, so exit 2.

    Examples:
        >>> StoreMismatchError.exit_code, issubclass(StoreMismatchError, StoreError)
        (2, True)
    """

    exit_code = 2


class CheckpointError(WorldAgenError, RuntimeError):
    """A checkpoint that is missing, truncated or altered; the message names the file."""


class PolicyFolderError(CheckpointError):
    """A policy folder whose files do not check: one altered or from another folder (against its
    ``manifest.json``), or statistics that are not finite or not the model's sizes.

    The folder was given by the user, who can fix it or give another: exit code 2.
    The message is one line naming the file (and the key).
    """

    exit_code = 2


class AdapterError(WorldAgenError, ValueError):
    """A bad adapter name, file or state; the message is one line."""


class UnmatchedEpisodesError(WorldAgenError, ValueError):
    """Two arms compared episode by episode whose episodes are not the same ones; the message names them.

    Examples:
        >>> UnmatchedEpisodesError.exit_code, isinstance(UnmatchedEpisodesError("x"), ValueError)
        (2, True)
    """

    exit_code = 2


class NonFiniteLossError(WorldAgenError, RuntimeError):
    """Raised after ``train.max_bad_steps`` steps with a non-finite loss."""


class WriteError(WorldAgenError, OSError):
    """A file the disk refused to take (full, a file-size limit, a quota); the message names the file.

    Raised instead of the bare error where a command writes its results, once
    it has removed its half-written file: what was written before is left
    whole, and the user can make room and run the command again.

    Examples:
        >>> import errno
        >>> WriteError.no_room(OSError(errno.EFBIG, "File too large")), WriteError.exit_code
        (27, 2)
        >>> WriteError.no_room(OSError(errno.ENOENT, "No such file or directory")) is None
        True
    """

    exit_code = 2
    named = False  # the message starts with the file
    #: the errno values of a write refused for want of room
    NO_ROOM = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})

    @classmethod
    def no_room(cls, err: BaseException) -> int | None:
        """The errno of a write refused for want of room, else ``None``.

        Read from an ``OSError``, or from the text of a library's own error:
        ``TensorDict.memmap`` raises ``RuntimeError('unable to resize file <f> ...: File too large (27)')``
        and safetensors ``SafetensorError('... File too large (os error 27)')``.

        Examples:
            >>> WriteError.no_room(RuntimeError("unable to resize file <x> to the right size: File too large (27)"))
            27
            >>> WriteError.no_room(ValueError("bad value (3)")) is None
            True
        """
        if isinstance(err, WorldAgenError):
            return None
        if isinstance(err, OSError):
            return err.errno if err.errno in cls.NO_ROOM else None
        found = re.search(r"\((\d+)\)\s*$|os error (\d+)", str(err))
        number = int(found.group(1) or found.group(2)) if found else None
        return number if number in cls.NO_ROOM else None
