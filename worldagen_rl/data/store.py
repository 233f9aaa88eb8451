"""An on-disk trajectory store of memory-mapped TensorDicts.

Layout (one folder per store)::

    STORE/
      meta.json              what the store holds; rewritten atomically (io.write_atomic)
      .lock                  flock'ed by the one process that may write
      .verified              the key of the last full checksum pass (``verify="once"``)
      episodes/
        ep_000000/           one finished episode: a ``TensorDict.memmap`` folder
          episode.json       its length and, per file, shape, dtype, bytes and crc32
          action.memmap
          observation/image.memmap
          ...
        .tmp-ep_000001-1234/ an episode being written (removed if the writer dies)

A finished episode is written under a temporary name, flushed to disk and
renamed in one step, and only then listed in ``meta.json`` (itself replaced
atomically); a folder that ``meta.json`` does not list is not part of the
store and is deleted by the next writer. So an episode, once in the store, is
never rewritten, and an interrupted one leaves no trace.

Episodes are stored flat at step level with the keys of :mod:`worldagen_rl.keys`:
row ``t`` holds the observation ``o_t``, the action ``a_t`` taken there and
the outcome of that step (``reward``, ``done``, ``terminated``, ``truncated``,
``success``: TorchRL's ``("next", ...)`` values), see :func:`flatten_rollout`.
Instructions are stored as one integer per step (``instruction_id``) plus the
list of strings in ``meta.json``, and are read back as the NonTensor
``"language_instruction"``.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from worldagen_rl.data.store import TrajectoryStore
    >>> root = tempfile.mkdtemp()
    >>> store = TrajectoryStore.create(root + "/demos", env="toy/Reach", cameras=["image"], image_size=8)
    >>> T = 5
    >>> episode = TensorDict({
    ...     ("observation", "image"): torch.zeros(T, 3, 8, 8, dtype=torch.uint8),
    ...     ("observation", "state"): torch.randn(T, 7),
    ...     "action": torch.rand(T, 7) * 2 - 1,
    ... }, batch_size=[T])
    >>> _ = episode.set_non_tensor("language_instruction", "reach the goal")
    >>> store.add_episode(episode, seed=0, success=True)
    0
    >>> store.num_episodes, store.num_steps
    (1, 5)
    >>> ep = store.episode(0)
    >>> ep["language_instruction"][0], ep["step_count"][-1].item(), bool(ep["done"][-1])
    ('reach the goal', 4, True)
    >>> rb = store.window_buffer(slice_len=3, batch_size=2)
    >>> rb.sample()["observation", "image"].shape
    torch.Size([2, 3, 3, 8, 8])
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import shutil
import zlib
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import MemoryMappedTensor, NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.errors import StoreError, WriteError
from worldagen_rl.io import json_digest, write_atomic
from worldagen_rl.keys import (
    ACTION_KEY,
    CAMERA_KEYS,
    EPISODE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_COUNT_KEY,
    SUBTASKS_DONE_KEY,
    SUCCESS_KEY,
    VECTOR_KEY,
)

__all__ = [
    "EpisodeStorage",
    "INSTRUCTION_ID_KEY",
    "StoreError",
    "TrajectoryStore",
    "WindowSliceSampler",
    "WriteError",
    "flatten_rollout",
]

FORMAT = "worldagen_rl.trajectory_store"
VERSION = 1
#: per-step integer that indexes ``meta.json``'s list of instructions.
INSTRUCTION_ID_KEY = "instruction_id"
#: keys whose per-dimension min / max / mean / std the store keeps (for normalisers).
STATS_KEYS = (STATE_KEY, ACTION_KEY, VECTOR_KEY)
#: outcome keys that :func:`flatten_rollout` takes from ``"next"``.
OUTCOME_KEYS = ("reward", "done", "terminated", "truncated", SUCCESS_KEY, SUBTASKS_DONE_KEY)
# never stored: bookkeeping of replay buffers / collectors, or recomputed on read.
_NOT_STORED = {"next", "index", "is_init", "collector", "_reset", EPISODE_KEY, "expert"}
#: episodes whose files stay memory-mapped at once (least recently read ones are closed).
MAX_OPEN_EPISODES = 1024
_META = "meta.json"
_EPISODE_META = "episode.json"
_VERIFIED = ".verified"


# --------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------


def _evict(cache: OrderedDict) -> None:
    # each open episode holds one mmap per file; Linux allows ~65k mmaps per
    # process (vm.max_map_count), so only the most recently read episodes stay open.
    while len(cache) > MAX_OPEN_EPISODES:
        cache.popitem(last=False)


def _key_str(key: NestedKey) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _key_tuple(name: str) -> NestedKey:
    parts = tuple(name.split("/"))
    return parts[0] if len(parts) == 1 else parts


def _dtype_str(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _dtype(name: str, where: Path) -> torch.dtype:
    dtype = getattr(torch, name, None)
    if not isinstance(dtype, torch.dtype):
        raise StoreError(f"{where}: unknown dtype {name!r}")
    return dtype


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_atomic(path: Path, payload: dict) -> None:
    """Write ``payload`` to ``path`` so that a reader sees the old or the new file, never half.

    A disk that refuses the write (full, a file-size limit) leaves the old file
    and no temporary one, and raises a :class:`~worldagen_rl.errors.WriteError` naming ``path``.
    """
    try:
        write_atomic(path, json.dumps(payload, indent=1))
    except OSError as err:
        if WriteError.no_room(err):
            raise WriteError(f"{path}: cannot be written ({err.strerror}); it is left as it was") from None
        raise


def _read_json(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise StoreError(f"{path}: missing") from None
    try:
        payload = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StoreError(f"{path}: not valid JSON ({err.msg if hasattr(err, 'msg') else err})") from None
    if not isinstance(payload, dict):
        raise StoreError(f"{path}: expected a JSON object, got {type(payload).__name__}")
    return payload


def _crc32_file(path: Path, chunk: int = 1 << 22) -> int:
    crc = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            crc = zlib.crc32(block, crc)
    return crc


def _instructions_of(td: TensorDictBase) -> list[str] | None:
    """The per-step instruction strings of an episode, or ``None`` if it has none."""
    if INSTRUCTION_KEY not in td.keys():
        return None
    value = td.get(INSTRUCTION_KEY)
    T = td.shape[0]
    if isinstance(value, NonTensorData):
        data = value.data
        strings = [data] * T if isinstance(data, str) else list(data)
    elif isinstance(value, NonTensorStack):
        strings = value.tolist()
    else:
        raise ValueError(
            f"{INSTRUCTION_KEY!r}: expected a NonTensor string per step, got {type(value).__name__}"
        )
    strings = [s for s in np.asarray(strings, dtype=object).reshape(-1)]
    if len(strings) != T or not all(isinstance(s, str) for s in strings):
        raise ValueError(f"{INSTRUCTION_KEY!r}: expected {T} strings, got {strings[:3]!r}...")
    return strings


def flatten_rollout(rollout: TensorDictBase) -> TensorDict:
    """Turn a TorchRL rollout ``[T]`` (with ``"next"``) into the store's flat step layout.

    Row ``t`` keeps the root entries of the rollout (``o_t``, ``a_t``, the
    instruction) and takes the outcome of that step (``reward``, ``done``,
    ``terminated``, ``truncated``, ``success``, ``subtasks_done``) from
    ``("next", ...)``; the last observation ``o_T`` is dropped.

    Args:
        rollout: a ``[T]`` TensorDict as returned by ``env.rollout(...)``.

    Returns:
        A new ``[T]`` TensorDict without ``"next"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.zeros(3, 2),
        ...     "next": {"done": torch.tensor([[False], [False], [True]]), "reward": torch.ones(3, 1)}}, [3])
        >>> flat = flatten_rollout(td)
        >>> sorted(flat.keys()), flat["done"].squeeze(-1).tolist()
        (['action', 'done', 'reward'], [False, False, True])
    """
    if rollout.batch_dims != 1:
        raise ValueError(f"flatten_rollout expects a [T] rollout, got batch size {tuple(rollout.batch_size)}")
    flat = rollout.exclude("next").clone(False)
    if "next" in rollout.keys():
        nxt = rollout.get("next")
        for key in OUTCOME_KEYS:
            if key in nxt.keys():
                flat.set(key, nxt.get(key))
    return flat


# --------------------------------------------------------------------------
# the store
# --------------------------------------------------------------------------


def check_size(file: Path, expected: int, episode) -> None:
    """A StoreError naming ``file`` unless it exists with ``expected`` bytes."""
    try:
        size = file.stat().st_size
    except FileNotFoundError:
        raise StoreError(f"{file}: missing (episode {episode})") from None
    if size != expected:
        raise StoreError(f"{file}: {size} bytes, expected {expected} (truncated or altered)")


def exclusive_lock(path: Path, what: str, *, error: type[Exception] = StoreError) -> int:
    """Takes ``path/.lock`` for this process (a file descriptor to close), or an ``error`` naming ``what``.

    An ``flock``: the OS releases it when the holder exits, killed or not. The
    holder writes its pid into the file, so the refusal can name it.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> fd = exclusive_lock(folder, "the folder")
        >>> try:
        ...     exclusive_lock(folder, "the folder")
        ... except StoreError as err:
        ...     print(str(err).replace(str(folder), "F").replace(str(os.getpid()), "PID"))
        F/.lock: the folder is being written by another process (pid PID)
        >>> os.close(fd)
    """
    fd = os.open(path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
        os.close(fd)
        pid = f" (pid {holder})" if holder.isdigit() else ""
        raise error(f"{path / '.lock'}: {what} is being written by another process{pid}") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


class TrajectoryStore:
    """Episodes of expert (or any) demonstrations on disk, memory-mapped.

    Build one with :meth:`create` (a new store, writable), open one with
    :meth:`open` (read-only unless ``writable=True``). Only one process may
    write to a store at a time (an ``flock`` on ``STORE/.lock``); any number
    may read.

    Episodes are read back as ``[T]`` TensorDicts whose tensors are
    memory-mapped from the files (nothing is loaded until indexed), plus
    ``"episode"`` (the episode index), ``"step_count"`` and
    ``"language_instruction"``. :meth:`window_buffer` gives a TorchRL replay
    buffer of windows of consecutive steps inside one episode.

    Attributes:
        path: the store's folder.
        writable: whether :meth:`add_episode` is allowed.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> root = tempfile.mkdtemp()
        >>> store = TrajectoryStore.create(root + "/s", env="toy/Reach")
        >>> for T in (4, 6):
        ...     ep = TensorDict({("observation", "state"): torch.randn(T, 3), "action": torch.randn(T, 2)}, [T])
        ...     _ = store.add_episode(ep, seed=T, success=T > 4)
        >>> reader = TrajectoryStore.open(root + "/s")
        >>> reader.episode_lengths, reader.seeds, reader.successes
        ([4, 6], [4, 6], [False, True])
        >>> reader.metadata.action_dim, reader.stats["action"]["mean"].shape
        (2, torch.Size([2]))
    """

    def __init__(self, path: Path, meta: dict, *, writable: bool, lock_fd: int | None = None) -> None:
        # use create() / open(); this only wires the pieces.
        self.path = Path(path)
        self._meta = meta
        self.writable = writable
        self._lock_fd = lock_fd
        self._episode_meta: list[dict] = []
        self._cache: OrderedDict[int, TensorDict] = OrderedDict()

    # -- construction -------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        env: str,
        task: str | None = None,
        cameras: Sequence[str] = (),
        image_size: int | Sequence[int] | None = None,
        instruction: str | None = None,
        control_frequency_hz: float | None = None,
        embodiment_id: str | None = None,
        action_space: str = "eef_delta",
        gripper_mode: str = "continuous",
        action_names: Sequence[str] | None = None,
        extra: dict | None = None,
    ) -> TrajectoryStore:
        """Create an empty store at ``path`` (which must not exist or be an empty folder).

        Args:
            path: folder of the new store.

        Keyword Args:
            env: registry name of the env the episodes come from (e.g. ``"robosuite/Lift"``).
            task: the task's name. Defaults to the part of ``env`` after the last ``/``.
            cameras: camera names (keys of :data:`~worldagen_rl.keys.CAMERA_KEYS`) the
                episodes carry. Defaults to ``()``.
            image_size: ``H`` (square) or ``(H, W)`` of the images. Defaults to ``None``.
            instruction: the task's instruction, listed first in the store's
                instructions. Defaults to ``None``.
            control_frequency_hz: control rate of the env. Defaults to ``None``.
            embodiment_id: robot name (e.g. ``"panda"``). Defaults to ``None``.
            action_space: :class:`~torchrl.data.vla.RobotDatasetMetadata`'s action
                convention. Defaults to ``"eef_delta"``.
            gripper_mode: ``"continuous"``, ``"binary"``, ``"none"`` or ``"unknown"``.
                Defaults to ``"continuous"``.
            action_names: per-dimension action names. Defaults to ``None``.
            extra: any JSON-serialisable facts to keep beside the episodes (e.g.
                the collection settings). Defaults to ``None``.

        Returns:
            The new store, open for writing.
        """
        path = Path(path)
        if path.exists() and not cls._is_blank(path):
            raise StoreError(f"{path}: already exists and is not an empty folder; open it instead")
        for camera in cameras:
            if camera not in CAMERA_KEYS:
                raise ValueError(f"cameras: unknown camera {camera!r}; known cameras: {sorted(CAMERA_KEYS)}")
        if isinstance(image_size, int):
            image_size = [image_size, image_size]
        # validates action_space / gripper_mode with TorchRL's own checks.
        RobotDatasetMetadata(env, action_space=action_space, gripper_mode=gripper_mode)
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "env": env,
            "task": task if task is not None else env.rsplit("/", 1)[-1],
            "cameras": list(cameras),
            "image_size": list(image_size) if image_size is not None else None,
            "instructions": [instruction] if instruction is not None else [],
            "robot": {
                "embodiment_id": embodiment_id,
                "action_space": action_space,
                "gripper_mode": gripper_mode,
                "control_frequency_hz": control_frequency_hz,
                "action_names": list(action_names) if action_names is not None else None,
            },
            "schema": None,
            "episodes": [],
            "attempts": [],
            "stats": {},
            "extra": dict(extra or {}),
        }
        try:
            (path / "episodes").mkdir(parents=True, exist_ok=True)
        except OSError as err:  # a symlink loop, a dangling link, a file on the way: the OS says which
            raise StoreError(f"{path}: cannot create the store ({err.strerror or err})") from None
        lock_fd = cls._lock(path)
        _write_json_atomic(path / _META, meta)
        return cls(path, meta, writable=True, lock_fd=lock_fd)

    @classmethod
    def open(
        cls, path: str | os.PathLike, *, writable: bool = False, verify: str = "size"
    ) -> TrajectoryStore:
        """Open an existing store.

        Args:
            path: the store's folder.

        Keyword Args:
            writable: take the writer's lock, delete what an interrupted writer
                left behind, and allow :meth:`add_episode`. Defaults to ``False``.
            verify: ``"size"`` checks every file's presence and byte size
                against the episode's record (cheap, catches truncation),
                ``"checksum"`` also compares the crc32 of every file (reads
                the whole store), ``"once"`` does so only if the store changed
                since its last full pass (see :meth:`verify`), ``"none"`` trusts
                the files. Defaults to ``"size"``.

        Raises:
            StoreError: the store is missing, truncated or altered; the message
                names the file.
        """
        if verify not in ("size", "checksum", "once", "none"):
            raise ValueError(f"verify: expected 'size', 'checksum', 'once' or 'none', got {verify!r}")
        path = Path(path)
        if not (path / _META).is_file():
            raise StoreError(f"{path / _META}: missing; {path} is not a trajectory store")
        lock_fd = cls._lock(path) if writable else None
        store = None
        try:
            meta = _read_json(path / _META)
            cls._check_meta(meta, path / _META)
            store = cls(path, meta, writable=writable, lock_fd=lock_fd)
            store._load_episode_records("size" if verify == "once" else verify)
            if verify == "once":
                store.verify(force=False)
            if writable:  # only once the store is known good: a damaged one is left as it is
                store._remove_leftovers()
        except BaseException:
            if store is not None:
                store.close()
            elif lock_fd is not None:
                os.close(lock_fd)
            raise
        return store

    @staticmethod
    def _is_blank(path: Path) -> bool:
        """Empty, or only what a create() killed before its first meta.json left."""
        if not path.is_dir():
            return False
        for child in path.iterdir():
            if child.name == ".lock" or child.name.startswith(f".{_META}.tmp-"):
                continue
            if child.name == "episodes" and child.is_dir() and not any(child.iterdir()):
                continue
            return False
        return True

    @staticmethod
    def _lock(path: Path) -> int:
        return exclusive_lock(path, "the store")

    def close(self) -> None:
        """Release the writer's lock (a no-op for a reader)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        self.writable = False

    def __enter__(self) -> TrajectoryStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_lock_fd", None) is not None:
            os.close(self._lock_fd)

    @staticmethod
    def _check_meta(meta: dict, where: Path) -> None:
        if meta.get("format") != FORMAT:
            raise StoreError(f"{where}: not a trajectory store (format {meta.get('format')!r})")
        if meta.get("version") != VERSION:
            raise StoreError(f"{where}: store version {meta.get('version')!r}, this code reads version {VERSION}")
        expected = {
            "env": str, "episodes": list, "attempts": list, "instructions": list,
            "stats": dict, "cameras": list, "robot": dict,
        }
        for field, kind in expected.items():
            if not isinstance(meta.get(field), kind):
                raise StoreError(f"{where}: field {field!r} missing or not a {kind.__name__}")
        for i, record in enumerate(meta["episodes"]):
            if not (isinstance(record, dict) and isinstance(record.get("dir"), str)
                    and isinstance(record.get("length"), int) and isinstance(record.get("crc32"), int)):
                raise StoreError(f"{where}: episodes[{i}] is malformed: {record!r}")
        if meta["episodes"] and not isinstance(meta.get("schema"), dict):
            raise StoreError(f"{where}: field 'schema' missing although the store has episodes")
        for name, spec in (meta.get("schema") or {}).items():
            if not (isinstance(spec, dict) and isinstance(spec.get("shape"), list)
                    and all(isinstance(n, int) and n >= 0 for n in spec["shape"])
                    and isinstance(spec.get("dtype"), str)):
                raise StoreError(f"{where}: schema entry {name!r} is malformed: {spec!r}")
            _dtype(spec["dtype"], where)

    def _remove_leftovers(self) -> None:
        """Delete what a killed writer left: temporary folders and unlisted episodes."""
        listed = {record["dir"] for record in self._meta["episodes"]}
        episodes = self.path / "episodes"
        episodes.mkdir(exist_ok=True)
        for child in episodes.iterdir():
            if child.name not in listed:
                shutil.rmtree(child, ignore_errors=True) if child.is_dir() else child.unlink()
        for child in self.path.iterdir():
            if child.name.startswith((f".{_META}.tmp-", f".{_VERIFIED}.tmp-")):
                child.unlink()

    def _load_episode_records(self, verify: str) -> None:
        schema = self._meta.get("schema") or {}
        records = []
        for i, entry in enumerate(self._meta["episodes"]):
            folder = self.path / "episodes" / entry["dir"]
            meta_path = folder / _EPISODE_META
            try:
                raw = meta_path.read_bytes()
            except FileNotFoundError:
                raise StoreError(f"{meta_path}: missing (episode {i} of {self.path})") from None
            if zlib.crc32(raw) != entry["crc32"]:
                raise StoreError(f"{meta_path}: altered (its crc32 differs from {self.path / _META})")
            try:
                record = json.loads(raw)
                self._check_record(record, meta_path)
            except json.JSONDecodeError as err:
                raise StoreError(f"{meta_path}: not valid JSON ({err.msg})") from None
            if record.get("length") != entry["length"]:
                raise StoreError(f"{meta_path}: length {record.get('length')} but {_META} says {entry['length']}")
            files = record.get("files", {})
            if not isinstance(files, dict) or set(files) != set(schema):
                raise StoreError(
                    f"{meta_path}: its files {sorted(files)} differ from the store's keys {sorted(schema)}"
                )
            for name, spec in files.items():
                file = folder / spec["path"]
                want_shape = [entry["length"], *schema[name]["shape"]] if name in schema else spec["shape"]
                if spec["shape"] != want_shape:
                    raise StoreError(f"{file}: shape {spec['shape']} but the store's schema needs {want_shape}")
                if verify == "none":
                    continue
                check_size(file, spec["bytes"], i)
                if verify == "checksum" and _crc32_file(file) != spec["crc32"]:
                    raise StoreError(f"{file}: altered (crc32 mismatch; episode {i} of {self.path})")
            records.append(record)
        self._episode_meta = records

    @staticmethod
    def _check_record(record: Any, where: Path) -> None:
        if not isinstance(record, dict) or not isinstance(record.get("files"), dict):
            raise StoreError(f"{where}: not an episode record")
        for name, spec in record["files"].items():
            ok = (isinstance(spec, dict) and isinstance(spec.get("path"), str) and isinstance(spec.get("shape"), list)
                  and isinstance(spec.get("dtype"), str) and isinstance(spec.get("bytes"), int)
                  and isinstance(spec.get("crc32"), int) and not Path(spec["path"]).is_absolute()
                  and ".." not in Path(spec["path"]).parts)
            if not ok:
                raise StoreError(f"{where}: file entry {name!r} is malformed: {spec!r}")
            _dtype(spec["dtype"], where)

    # -- what is in it -------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        """Number of episodes in the store."""
        return len(self._meta["episodes"])

    def __len__(self) -> int:
        return self.num_episodes

    @property
    def num_steps(self) -> int:
        """Total number of steps over all episodes."""
        return sum(self.episode_lengths)

    @property
    def episode_lengths(self) -> list[int]:
        """Length of each episode, in order."""
        return [e["length"] for e in self._meta["episodes"]]

    @property
    def seeds(self) -> list[int | None]:
        """The seed each stored episode was collected with."""
        return [e.get("seed") for e in self._meta["episodes"]]

    @property
    def successes(self) -> list[bool | None]:
        """Whether each stored episode solved its task."""
        return [e.get("success") for e in self._meta["episodes"]]

    @property
    def attempts(self) -> list[dict]:
        """Every recorded attempt (kept or not): ``seed``, ``success``, ``length``, ``kept``, ``reason``."""
        return [dict(a) for a in self._meta["attempts"]]

    @property
    def instructions(self) -> list[str]:
        """The distinct instructions of the store (``instruction_id`` indexes this list)."""
        return list(self._meta["instructions"])

    @property
    def info(self) -> dict:
        """What :class:`~torchrl.data.vla.RobotDatasetMetadata` lacks: env, task, cameras, image size, extra."""
        keys = ("env", "task", "cameras", "image_size", "instructions", "extra")
        return {k: self._meta.get(k) for k in keys}

    @property
    def schema(self) -> dict[str, dict]:
        """Per-step ``shape`` and ``dtype`` of every stored key (``"observation/image"`` form)."""
        return {k: dict(v) for k, v in (self._meta.get("schema") or {}).items()}

    @property
    def stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """Per-dimension ``min``, ``max``, ``mean``, ``std`` (and ``count``) of state, action, vector.

        Keys are ``"observation/state"``, ``"action"``, ``"observation/vector"``
        (those the store has). Updated as episodes are added.
        """
        out = {}
        for name, acc in self._meta["stats"].items():
            count = acc["count"]
            s = np.asarray(acc["sum"])
            ss = np.asarray(acc["sumsq"])
            mean = s / count
            var = np.maximum(ss / count - mean**2, 0.0)
            out[name] = {
                "min": torch.tensor(acc["min"], dtype=torch.float32),
                "max": torch.tensor(acc["max"], dtype=torch.float32),
                "mean": torch.tensor(mean, dtype=torch.float32),
                "std": torch.tensor(np.sqrt(var), dtype=torch.float32),
                "count": count,
            }
        return out

    def robot_metadata(self, normalization: str = "minmax") -> RobotDatasetMetadata:
        """The store as TorchRL's :class:`~torchrl.data.vla.RobotDatasetMetadata`.

        ``ActionScaling.from_metadata`` prefers mean/std over low/high when both
        are set, so the statistics carried are chosen here.

        Args:
            normalization: ``"minmax"`` sets ``action_low``/``action_high`` to the
                store's action min/max (the toolkit's choice, see DESIGN.md
                "Action and gripper"); ``"meanstd"`` sets ``action_mean``/``action_std``;
                ``"both"`` sets all four. Defaults to ``"minmax"``.
        """
        if normalization not in ("minmax", "meanstd", "both"):
            raise ValueError(f"normalization: expected 'minmax', 'meanstd' or 'both', got {normalization!r}")
        schema = self._meta.get("schema") or {}
        robot = self._meta["robot"]
        action = self.stats.get(_key_str(ACTION_KEY))
        kwargs: dict[str, Any] = {}
        if action is not None and normalization in ("minmax", "both"):
            kwargs.update(action_low=action["min"], action_high=action["max"])
        if action is not None and normalization in ("meanstd", "both"):
            kwargs.update(action_mean=action["mean"], action_std=action["std"])
        action_schema = schema.get(_key_str(ACTION_KEY))
        names = robot.get("action_names")
        return RobotDatasetMetadata(
            self._meta["env"],
            embodiment_id=robot.get("embodiment_id"),
            action_dim=int(action_schema["shape"][-1]) if action_schema else None,
            action_names=tuple(names) if names else None,
            action_space=robot.get("action_space", "unknown"),
            gripper_mode=robot.get("gripper_mode", "unknown"),
            control_frequency_hz=robot.get("control_frequency_hz"),
            camera_keys=tuple(CAMERA_KEYS[c] for c in self._meta["cameras"]),
            state_key=STATE_KEY if _key_str(STATE_KEY) in schema or not schema else None,
            instruction_key=INSTRUCTION_KEY,
            action_key=ACTION_KEY,
            **kwargs,
        )

    @property
    def metadata(self) -> RobotDatasetMetadata:
        """:meth:`robot_metadata` with the action's min/max (what ``ActionScaling.from_metadata`` reads)."""
        return self.robot_metadata("minmax")

    # -- writing -------------------------------------------------------------
    def add_episode(
        self,
        episode: TensorDictBase,
        *,
        seed: int | None = None,
        success: bool | None = None,
        info: dict | None = None,
    ) -> int:
        """Append one episode atomically; return its index.

        Args:
            episode: a ``[T]`` TensorDict in the flat step layout (a rollout
                with ``"next"`` is flattened with :func:`flatten_rollout`).
                ``"step_count"`` is (re)written as ``0..T-1`` and ``"done"``
                set on the last row if absent.

        Keyword Args:
            seed: the seed the episode was collected with. Defaults to ``None``.
            success: whether it solved the task. Defaults to ``success[-1]``
                where the episode has ``"success"``, else ``None``.
            info: JSON-serialisable facts kept in the episode's record. Defaults to ``None``.

        Raises:
            ValueError: the episode has non-finite values, lacks ``"action"``, or
                its keys, shapes or dtypes differ from the store's (the message
                names the key, expected and actual).
        """
        if not self.writable:
            raise StoreError(f"{self.path}: opened read-only; use TrajectoryStore.open(path, writable=True)")
        episode = self._prepare(episode)
        T = episode.shape[0]
        before = json.loads(json.dumps(self._meta))  # what the store is if this episode cannot be written
        instructions = _instructions_of(episode)
        tensors = episode.exclude(INSTRUCTION_KEY, *_NOT_STORED)
        if instructions is not None:
            table = self._meta["instructions"]
            ids = []
            for s in instructions:
                if s not in table:
                    table.append(s)
                ids.append(table.index(s))
            tensors.set(INSTRUCTION_ID_KEY, torch.tensor(ids, dtype=torch.int64))
        schema = {
            _key_str(k): {"shape": list(v.shape[1:]), "dtype": _dtype_str(v.dtype)}
            for k, v in tensors.items(True, True)
        }
        try:
            self._check_schema(schema)
        except ValueError:
            self._meta = before
            raise
        if success is None and SUCCESS_KEY in tensors.keys():
            success = bool(tensors.get(SUCCESS_KEY)[-1].any())

        index = self.num_episodes
        name = f"ep_{index:06d}"
        final = self.path / "episodes" / name
        tmp = self.path / "episodes" / f".tmp-{name}-{os.getpid()}"
        if final.exists():  # an unlisted leftover of a killed writer
            shutil.rmtree(final)
        shutil.rmtree(tmp, ignore_errors=True)
        # an episode read from a store is memory-mapped already: memmap() would refuse to move its files
        tensors = tensors.apply(lambda t: t.clone() if isinstance(t, MemoryMappedTensor) else t).contiguous()
        try:
            record, raw = self._write_episode(tensors, tmp, seed=seed, success=success, info=info)
            os.rename(tmp, final)
            _fsync_dir(final.parent)
            # commit: the episode exists once meta.json lists it.
            meta = self._meta
            if meta["schema"] is None:
                meta["schema"] = schema
            meta["episodes"].append({"dir": name, "length": T, "seed": seed, "success": success,
                                     "crc32": zlib.crc32(raw)})
            meta["attempts"].append({"seed": seed, "success": success, "length": T, "kept": True, "reason": None})
            self._update_stats(tensors)
            _write_json_atomic(self.path / _META, meta)
        except (OSError, RuntimeError) as err:
            number = WriteError.no_room(err)
            if number is None and not isinstance(err, WriteError):
                raise
            # a write refused before meta.json was replaced: not committed, the store is as it was
            self._meta = before
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.rmtree(final, ignore_errors=True)
            if isinstance(err, WriteError):  # meta.json's, named already
                raise
            where = getattr(err, "filename", None) or tmp
            raise WriteError(f"{where}: cannot be written ({os.strerror(number)}); episode {index} was not added, "
                             f"{self.path} keeps its {index} episodes") from None
        self._episode_meta.append(record)
        return index

    @staticmethod
    def _write_episode(tensors: TensorDictBase, tmp: Path, **facts) -> tuple[dict, bytes]:
        """Write an episode's files and its ``episode.json`` into ``tmp``, flushed; ``(record, its bytes)``."""
        tensors.memmap(tmp, num_threads=0)
        files = {}
        for key, value in tensors.items(True, True):
            rel = Path(*key[:-1], f"{key[-1]}.memmap") if isinstance(key, tuple) else Path(f"{key}.memmap")
            file = tmp / rel
            if not file.is_file():
                raise StoreError(f"{file}: TensorDict.memmap did not write the expected file")
            with open(file, "rb+") as f:
                os.fsync(f.fileno())
            array = value.contiguous().view(torch.uint8).numpy() if value.numel() else np.zeros(0, np.uint8)
            files[_key_str(key)] = {
                "path": rel.as_posix(),
                "shape": list(value.shape),
                "dtype": _dtype_str(value.dtype),
                "bytes": file.stat().st_size,
                "crc32": zlib.crc32(memoryview(np.ascontiguousarray(array)).cast("B")),
            }
        record = {"length": tensors.shape[0], "seed": facts["seed"], "success": facts["success"], "files": files,
                  "info": dict(facts["info"] or {})}
        raw = json.dumps(record, indent=1).encode()
        with open(tmp / _EPISODE_META, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        for sub in [p for p in tmp.rglob("*") if p.is_dir()] + [tmp]:
            _fsync_dir(sub)
        return record, raw

    def record_attempt(
        self, *, seed: int | None, success: bool, length: int, reason: str | None = None
    ) -> None:
        """Record an episode that was rolled out but not kept (so a resumed run skips its seed).

        Keyword Args:
            seed: its seed.
            success: whether it solved the task.
            length: its number of steps.
            reason: why it was not kept (``"failed"``, ``"non-finite state"``, ...).
                Defaults to ``None``.
        """
        if not self.writable:
            raise StoreError(f"{self.path}: opened read-only; use TrajectoryStore.open(path, writable=True)")
        self._meta["attempts"].append(
            {"seed": seed, "success": bool(success), "length": int(length), "kept": False, "reason": reason}
        )
        try:
            _write_json_atomic(self.path / _META, self._meta)
        except WriteError:
            self._meta["attempts"].pop()  # as it is on disk
            raise

    def update_extra(self, **facts: Any) -> None:
        """Merge JSON-serialisable ``facts`` into the store's ``extra`` record."""
        if not self.writable:
            raise StoreError(f"{self.path}: opened read-only; use TrajectoryStore.open(path, writable=True)")
        self._meta["extra"].update(facts)
        _write_json_atomic(self.path / _META, self._meta)

    def _prepare(self, episode: TensorDictBase) -> TensorDict:
        if not isinstance(episode, TensorDictBase):
            raise TypeError(f"add_episode expects a TensorDict, got {type(episode).__name__}")
        if episode.batch_dims != 1 or episode.shape[0] < 1:
            raise ValueError(f"add_episode expects a [T] TensorDict with T >= 1, got batch size {tuple(episode.batch_size)}")
        if "next" in episode.keys():
            episode = flatten_rollout(episode)
        else:
            episode = episode.clone(False)
        if ACTION_KEY not in episode.keys(True):
            raise ValueError(f"episode lacks the key {ACTION_KEY!r}")
        T = episode.shape[0]
        for key, value in episode.items(True, True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                bad = ~torch.isfinite(value.reshape(T, -1)).all(-1)
                if bad.any():
                    step = int(bad.nonzero()[0])
                    raise ValueError(f"episode key {key!r} is not finite at step {step}; nothing was written")
        episode.set(STEP_COUNT_KEY, torch.arange(T, dtype=torch.int64).unsqueeze(-1))
        if "done" not in episode.keys():
            done = torch.zeros(T, 1, dtype=torch.bool)
            done[-1] = True
            episode.set("done", done)
        for camera in self._meta["cameras"]:
            key = CAMERA_KEYS[camera]
            if key not in episode.keys(True):
                raise ValueError(f"episode lacks the camera key {key!r} (store cameras: {self._meta['cameras']})")
            image = episode.get(key)
            if image.dtype != torch.uint8 or image.ndim != 4 or image.shape[1] != 3:
                raise ValueError(
                    f"episode key {key!r}: expected uint8 [T, 3, H, W], got {image.dtype} {list(image.shape)}"
                )
            size = self._meta["image_size"]
            if size is not None and list(image.shape[-2:]) != list(size):
                raise ValueError(f"episode key {key!r}: expected images of size {size}, got {list(image.shape[-2:])}")
        return episode

    def _check_schema(self, schema: dict) -> None:
        want = self._meta.get("schema")
        if want is None:
            return
        # the instruction id is part of the schema only if the first episode had instructions.
        missing = set(want) - set(schema)
        extra = set(schema) - set(want)
        if missing or extra:
            raise ValueError(
                f"episode keys differ from the store's: missing {sorted(missing)}, unexpected {sorted(extra)}"
            )
        for name, spec in schema.items():
            if spec != want[name]:
                raise ValueError(
                    f"episode key {name!r}: expected per-step shape {want[name]['shape']} dtype {want[name]['dtype']}, "
                    f"got shape {spec['shape']} dtype {spec['dtype']}"
                )

    def _update_stats(self, tensors: TensorDictBase) -> None:
        for key in STATS_KEYS:
            if key not in tensors.keys(True):
                continue
            x = tensors.get(key).reshape(tensors.shape[0], -1).double().numpy()
            name = _key_str(key)
            acc = self._meta["stats"].get(name)
            if acc is None:
                acc = {"count": 0, "sum": [0.0] * x.shape[1], "sumsq": [0.0] * x.shape[1],
                       "min": [math.inf] * x.shape[1], "max": [-math.inf] * x.shape[1]}
            acc = {
                "count": acc["count"] + x.shape[0],
                "sum": (np.asarray(acc["sum"]) + x.sum(0)).tolist(),
                "sumsq": (np.asarray(acc["sumsq"]) + (x**2).sum(0)).tolist(),
                "min": np.minimum(np.asarray(acc["min"]), x.min(0)).tolist(),
                "max": np.maximum(np.asarray(acc["max"]), x.max(0)).tolist(),
            }
            self._meta["stats"][name] = acc

    # -- reading -------------------------------------------------------------
    def _tensors(self, index: int) -> TensorDict:
        """The memory-mapped tensors of episode ``index`` (cached)."""
        td = self._cache.get(index)
        if td is not None:
            self._cache.move_to_end(index)
            return td
        entry = self._meta["episodes"][index]
        record = self._episode_meta[index]
        folder = self.path / "episodes" / entry["dir"]
        td = TensorDict(batch_size=[entry["length"]])
        for name, spec in record["files"].items():
            file = folder / spec["path"]
            try:
                tensor = MemoryMappedTensor.from_filename(
                    file, dtype=_dtype(spec["dtype"], file), shape=torch.Size(spec["shape"])
                )
            except (RuntimeError, ValueError, OSError) as err:
                raise StoreError(f"{file}: cannot be memory-mapped ({str(err).splitlines()[0]})") from None
            td.set(_key_tuple(name), tensor)
        self._cache[index] = td
        _evict(self._cache)
        return td

    def episode(self, index: int) -> TensorDict:
        """Episode ``index`` as a ``[T]`` TensorDict of memory-mapped tensors.

        It carries the stored step keys, ``"episode"`` (int64 ``[T]``) and, where the
        episode has instructions, ``"language_instruction"`` (a NonTensorStack of
        ``T`` strings). The tensors read from the files; do not write to them.
        """
        if not -self.num_episodes <= index < self.num_episodes:
            raise IndexError(f"episode index {index} out of range for a store of {self.num_episodes} episodes")
        index = index % self.num_episodes
        tensors = self._tensors(index)
        T = tensors.shape[0]
        out = tensors.exclude(INSTRUCTION_ID_KEY)
        out.set(EPISODE_KEY, torch.full((T,), index, dtype=torch.int64))
        if INSTRUCTION_ID_KEY in tensors.keys():
            table = self._meta["instructions"]
            out.set(INSTRUCTION_KEY, NonTensorStack.from_list([table[i] for i in tensors.get(INSTRUCTION_ID_KEY).tolist()]))
        return out

    def episodes(self) -> Iterator[TensorDict]:
        """Iterate over the episodes in order (see :meth:`episode`)."""
        for i in range(self.num_episodes):
            yield self.episode(i)

    def verify(self, *, force: bool = True) -> int:
        """Compare every file's crc32 with its record; return the number of files checked.

        A pass is remembered in ``STORE/.verified``, keyed on ``meta.json`` and
        every episode file's size and modification time, so any later write
        (a new episode, a rewritten file) makes the next check read everything
        again. A store that cannot be written to is checked each time.

        Keyword Args:
            force: check even if the store passed before unchanged. With
                ``False``, returns ``0`` for such a store. Defaults to ``True``.

        Raises:
            StoreError: naming the first altered file and its episode.

        Examples:
            >>> import tempfile, torch
            >>> from tensordict import TensorDict
            >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy")
            >>> _ = store.add_episode(TensorDict({"action": torch.zeros(3, 2)}, [3]))
            >>> store.verify(), store.verify(force=False)  # action, done, step_count; then remembered
            (3, 0)
        """
        key = self._content_key()
        marker = self.path / _VERIFIED
        if not force:
            try:
                if json.loads(marker.read_text()).get("key") == key:
                    return 0
            except (OSError, ValueError, AttributeError):
                pass
        self._load_episode_records("checksum")
        checked = sum(len(record["files"]) for record in self._episode_meta)
        try:
            _write_json_atomic(marker, {"key": key, "files": checked})
        except OSError:  # a read-only store: checked again next time
            pass
        return checked

    def content_record(self) -> dict:
        """What a training run reads of the store, kept by the run to check its resume against (:meth:`changes_since`).

        The episodes (folder, length and the crc32 of each ``episode.json``, which
        holds every file's crc32) and a digest of the statistics the normalisers
        come from. Cheap: read from ``meta.json`` alone.
        """
        return {
            "path": str(self.path),
            "episodes": [[e["dir"], e["length"], e["crc32"]] for e in self._meta["episodes"]],
            "stats": json_digest(self._meta["stats"]),
        }

    def changes_since(self, record: dict) -> str | None:
        """What differs from an earlier :meth:`content_record`, in one line naming the store; ``None``: nothing.

        Examples:
            >>> import tempfile, torch
            >>> from tensordict import TensorDict
            >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy")
            >>> _ = store.add_episode(TensorDict({"action": torch.zeros(3, 2)}, [3]))
            >>> then = store.content_record()
            >>> store.changes_since(then) is None
            True
            >>> _ = store.add_episode(TensorDict({"action": torch.ones(3, 2)}, [3]))
            >>> print(store.changes_since(then).replace(str(store.path), "STORE"))
            STORE: 1 episode added since (1 then, 2 now), which moves the normalisation statistics
        """
        now = self.content_record()
        then = [tuple(e) for e in record.get("episodes") or []]
        episodes = [tuple(e) for e in now["episodes"]]
        counts = f"({len(then)} then, {len(episodes)} now)"
        if episodes != then:
            if len(episodes) > len(then) and episodes[: len(then)] == then:
                added = len(episodes) - len(then)
                return (f"{self.path}: {added} episode{'s' * (added > 1)} added since {counts}, which moves the "
                        "normalisation statistics")
            if len(episodes) < len(then) and then[: len(episodes)] == episodes:
                removed = len(then) - len(episodes)
                return f"{self.path}: {removed} episode{'s' * (removed > 1)} removed since {counts}"
            i = next(i for i, (a, b) in enumerate(zip(episodes, then)) if a != b)
            return f"{self.path}: episode {i} ({then[i][0]}) is another than the one read then (its record differs)"
        if now["stats"] != record.get("stats"):
            return f"{self.path / _META}: its statistics differ from those read then"
        return None

    def _content_key(self) -> str:
        """A digest of ``meta.json`` and each episode file's size and mtime: changes with any write."""
        digest = hashlib.sha256((self.path / _META).read_bytes())
        for entry in self._meta["episodes"]:
            folder = self.path / "episodes" / entry["dir"]
            for file in sorted(folder.rglob("*")):
                st = file.stat()
                digest.update(f"{file.relative_to(folder)}:{st.st_size}:{st.st_mtime_ns}:{st.st_ino}\n".encode())
        return digest.hexdigest()

    def window_buffer(
        self,
        slice_len: int,
        batch_size: int,
        *,
        transform=None,
        keys: Sequence[NestedKey] | None = None,
        prefetch: int | None = None,
        generator: torch.Generator | None = None,
    ) -> TensorDictReplayBuffer:
        """A replay buffer of windows of ``slice_len`` consecutive steps inside one episode.

        Sampling uses TorchRL's :class:`~torchrl.data.SliceSampler` (strict
        length: episodes shorter than ``slice_len`` are never sampled), given the
        episode boundaries from the store's records (``ends``: what
        ``traj_key="episode"`` would find, without reading the key from disk), on an
        :class:`EpisodeStorage` that reads the memory-mapped files, so a store
        larger than memory still trains. A sample is a ``[batch_size, slice_len]``
        TensorDict with the step keys, ``"episode"`` ``[B, L]``, ``"step_count"``
        ``[B, L, 1]``, ``"language_instruction"`` (NonTensorStack ``[B, L]``) and
        TorchRL's ``"index"``.

        Args:
            slice_len: steps per window (``L``).
            batch_size: windows per sample (``B``).

        Keyword Args:
            transform: a TorchRL transform applied to each ``[B, L]`` sample (e.g.
                ``TrajectoryUnits``). Defaults to ``None``.
            keys: the step keys to read (``"episode"``, ``"step_count"`` and the
                instruction always come). Defaults to every stored key.
            prefetch: batches prepared ahead in background threads. Defaults to ``None``.
            generator: seeds the sampler. Defaults to ``None``.
        """
        if slice_len < 1 or batch_size < 1:
            raise ValueError(f"slice_len and batch_size must be >= 1, got {slice_len} and {batch_size}")
        if self.num_episodes == 0:
            raise StoreError(f"{self.path}: the store has no episodes to sample from")
        longest = max(self.episode_lengths)
        if longest < slice_len:
            raise ValueError(f"slice_len={slice_len} exceeds the longest episode ({longest} steps) of {self.path}")
        storage = EpisodeStorage(self, keys=keys)
        sampler = WindowSliceSampler(
            slice_len=slice_len, ends=storage.ends, cache_values=True, strict_length=True,
            truncated_key=None, init_key=None,
        )
        rb = TensorDictReplayBuffer(
            storage=storage,
            sampler=sampler,
            writer=ImmutableDatasetWriter(),
            batch_size=batch_size * slice_len,
            collate_fn=_identity,
            transform=transform,
            prefetch=prefetch,
        )
        if generator is not None:
            rb.set_rng(generator)
        return rb

    def __repr__(self) -> str:
        return (
            f"TrajectoryStore(path={str(self.path)!r}, env={self._meta['env']!r}, "
            f"episodes={self.num_episodes}, steps={self.num_steps}, writable={self.writable})"
        )


# --------------------------------------------------------------------------
# replay-buffer pieces
# --------------------------------------------------------------------------


def _identity(data):
    # EpisodeStorage.get already returns the batch as one TensorDict.
    return data


class WindowSliceSampler(SliceSampler):
    """A :class:`~torchrl.data.SliceSampler` whose indices come shaped ``[num_slices, slice_len]``.

    The storage then returns ``[B, L]`` windows directly, and TorchRL's
    ``"index"`` fits them; everything else is ``SliceSampler``'s.

    Examples:
        >>> import torch
        >>> from torchrl.data import LazyTensorStorage
        >>> from tensordict import TensorDict
        >>> storage = LazyTensorStorage(10)
        >>> storage.set(torch.arange(10), TensorDict({"x": torch.arange(10)}, [10]))
        >>> ends = torch.zeros(10, dtype=torch.bool); ends[[3, 9]] = True
        >>> s = WindowSliceSampler(slice_len=4, ends=ends, cache_values=True, truncated_key=None, init_key=None)
        >>> index, _ = s.sample(storage, 8)
        >>> index[0].shape
        torch.Size([2, 4])
    """

    def sample(self, storage, batch_size):
        index, info = super().sample(storage, batch_size)
        seq_length, num_slices = self._adjusted_batch_size(batch_size)
        if isinstance(index, tuple):
            index = tuple(i.reshape(num_slices, seq_length) for i in index)
        else:
            index = index.reshape(num_slices, seq_length)
        return index, info

    def _finalize_index(self, *, index, num_slices, seq_length, target_seq_length, mask_flat, storage):
        # SliceSampler reads storage[index] here to OR in stored is_init / done
        # flags even when it writes none; with neither key asked for, that read
        # (a whole batch of pixels from disk) would be thrown away.
        if self.truncated_key is None and self.init_key is None:
            info = {} if mask_flat is None else {("collector", "mask"): mask_flat}
            return index.to(torch.long).unbind(-1), info
        return super()._finalize_index(
            index=index, num_slices=num_slices, seq_length=seq_length,
            target_seq_length=target_seq_length, mask_flat=mask_flat, storage=storage,
        )


class EpisodeStorage(Storage):
    """A read-only TorchRL :class:`~torchrl.data.replay_buffers.Storage` over a store's episodes.

    Step ``i`` of the flat concatenation of all episodes is read from the
    memory-mapped file of the episode that holds it; nothing is copied at
    construction. Runs of consecutive indices inside one episode (windows)
    are read as slices.

    Args:
        store: the :class:`TrajectoryStore` to read.

    Keyword Args:
        keys: the stored step keys to read. Defaults to all of them.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> store = TrajectoryStore.create(tempfile.mkdtemp() + "/s", env="toy")
        >>> for T in (3, 2):
        ...     _ = store.add_episode(TensorDict({"action": torch.arange(T).float().unsqueeze(-1)}, [T]))
        >>> storage = EpisodeStorage(store)
        >>> len(storage), storage.get(torch.tensor([2, 3]))["episode"].tolist()
        (5, [0, 1])
    """

    def __init__(self, store: TrajectoryStore, *, keys: Sequence[NestedKey] | None = None) -> None:
        lengths = torch.tensor(store.episode_lengths, dtype=torch.int64)
        super().__init__(max_size=int(lengths.sum()))
        self.store = store
        schema = store.schema
        if keys is None:
            names = [n for n in schema if n != INSTRUCTION_ID_KEY]
        else:
            names = []
            for key in keys:
                name = _key_str(key)
                if name in (_key_str(EPISODE_KEY), _key_str(INSTRUCTION_KEY)):
                    continue
                if name not in schema:
                    raise KeyError(f"keys: {key!r} is not in the store (stored keys: {sorted(schema)})")
                names.append(name)
        if _key_str(STEP_COUNT_KEY) not in names:
            names.append(_key_str(STEP_COUNT_KEY))
        self._names = names
        self._keys = [_key_tuple(n) for n in names]
        self._has_instruction = INSTRUCTION_ID_KEY in schema
        # what a sample is checked for: a stored float that is not finite (a file changed after it was verified)
        self._floating = [name in schema and _dtype(schema[name]["dtype"], store.path).is_floating_point
                          for name in names]
        self.offsets = torch.cat([torch.zeros(1, dtype=torch.int64), lengths.cumsum(0)])
        self.episode_ids = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        self.ends = torch.zeros(self.max_size, dtype=torch.bool)
        self.ends[self.offsets[1:] - 1] = True
        self._instruction_ids = None
        self._instruction_strings: list[NonTensorData] = []
        self._row_cache: dict[tuple[int, int], NonTensorData] = {}
        self._view_cache: OrderedDict[int, list[torch.Tensor]] = OrderedDict()

    def __len__(self) -> int:
        return self.max_size

    def _instruction_table(self) -> torch.Tensor:
        if self._instruction_ids is None:
            # a few bytes per step: kept in memory for fast decoding.
            self._instruction_ids = torch.cat(
                [self.store._tensors(i).get(INSTRUCTION_ID_KEY).clone() for i in range(self.store.num_episodes)]
            )
        return self._instruction_ids

    def get(self, index) -> TensorDict:
        if isinstance(index, tuple):
            if len(index) != 1:
                raise IndexError(f"EpisodeStorage is 1-dimensional, got an index of {len(index)} dims")
            index = index[0]
        if isinstance(index, int):
            return self.get(torch.tensor([index]))[0]
        if isinstance(index, slice):
            index = torch.arange(self.max_size)[index]
        index = torch.as_tensor(index, dtype=torch.int64)
        shape = index.shape
        flat = index.reshape(-1)
        if flat.numel() and (flat.min() < 0 or flat.max() >= self.max_size):
            raise IndexError(f"index out of range for a storage of {self.max_size} steps")
        episodes = self.episode_ids[flat]
        # a new run starts where the index does not step by one inside one episode.
        starts = torch.ones(flat.numel(), dtype=torch.bool)
        if flat.numel() > 1:
            starts[1:] = (flat[1:] != flat[:-1] + 1) | (episodes[1:] != episodes[:-1])
        run_starts = starts.nonzero().squeeze(-1).tolist()
        run_ends = run_starts[1:] + [flat.numel()]
        runs = []
        for a, b in zip(run_starts, run_ends):
            ep = int(episodes[a])
            local = int(flat[a] - self.offsets[ep])
            runs.append((self._views(ep), local, local + (b - a)))
        out = TensorDict(batch_size=[flat.numel()])
        for j, key in enumerate(self._keys):
            pieces = [views[j][lo:hi] for views, lo, hi in runs]
            value = torch.cat(pieces) if len(pieces) > 1 else pieces[0].clone()
            if self._floating[j]:
                self._check_finite(value, j, flat, episodes)
            out.set(key, value)
        out.set(EPISODE_KEY, episodes)
        out = out.reshape(shape)
        if self._has_instruction:
            out.set(INSTRUCTION_KEY, self._instructions(self._instruction_table()[flat].reshape(shape)))
        return out

    def _check_finite(self, value: torch.Tensor, j: int, flat: torch.Tensor, episodes: torch.Tensor) -> None:
        """A :class:`StoreError` naming the file, step and episode of the first non-finite row of ``value``."""
        finite = torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)
        if bool(finite.all()):
            return
        row = int((~finite).nonzero()[0])
        episode = int(episodes[row])
        step = int(flat[row] - self.offsets[episode])
        name = self._names[j]
        entry = self.store._meta["episodes"][episode]
        file = self.store.path / "episodes" / entry["dir"] / self.store._episode_meta[episode]["files"][name]["path"]
        raise StoreError(f"{file}: a non-finite {name} at step {step} (episode {episode} of {self.store.path}); "
                         "refused, not trained on")

    def _instructions(self, ids: torch.Tensor):
        """The NonTensor instructions of ``ids`` (any shape), built from few objects.

        A row of ``[B, L]`` windows with one instruction (the usual case) is one
        ``NonTensorData`` of batch ``[L]``; stacking 32 of those costs ~30x less than
        stacking 512 per-step strings.
        """
        table = self.store._meta["instructions"]
        if ids.ndim == 0:
            return NonTensorData(table[int(ids)])
        if ids.ndim == 1:
            if bool((ids == ids[0]).all()):
                return self._constant_row(int(ids[0]), ids.shape[0])
            strings = self._instruction_data()
            return NonTensorStack(*[strings[i] for i in ids.tolist()])
        if ids.ndim == 2 and ids.shape[1] > 0:
            uniform = (ids == ids[:, :1]).all(1).tolist()
            first = ids[:, 0].tolist()
            length = ids.shape[1]
            return NonTensorStack(*[
                self._constant_row(i, length) if same else self._instructions(row)
                for i, same, row in zip(first, uniform, ids.unbind(0))
            ])
        return NonTensorStack(*[self._instructions(row) for row in ids.unbind(0)])

    def _constant_row(self, instruction: int, length: int) -> NonTensorData:
        # shared between samples: a NonTensorData holds an immutable str.
        row = self._row_cache.get((instruction, length))
        if row is None:
            row = NonTensorData(self.store._meta["instructions"][instruction], batch_size=[length])
            self._row_cache[(instruction, length)] = row
        return row

    def _views(self, episode: int) -> list[torch.Tensor]:
        # plain tensors on the memory-mapped storage: slicing a MemoryMappedTensor
        # costs ~50 us of bookkeeping per slice, a plain view ~2 us.
        views = self._view_cache.get(episode)
        if views is not None:
            self._view_cache.move_to_end(episode)
        else:
            td = self.store._tensors(episode)
            views = [td.get(key).as_subclass(torch.Tensor) for key in self._keys]
            self._view_cache[episode] = views
            _evict(self._view_cache)
        return views

    def _instruction_data(self) -> list[NonTensorData]:
        # one NonTensorData per distinct instruction, shared by every step that has it:
        # stacking them is ~10x faster than NonTensorStack.from_list.
        table = self.store._meta["instructions"]
        if len(self._instruction_strings) != len(table):
            self._instruction_strings = [NonTensorData(s) for s in table]
        return self._instruction_strings

    def set(self, cursor, data, *, set_cursor: bool = True):
        raise RuntimeError(f"EpisodeStorage is read-only; add episodes with TrajectoryStore.add_episode ({self.store.path})")

    def state_dict(self) -> dict[str, Any]:
        return {"path": str(self.store.path), "num_steps": self.max_size}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("num_steps") != self.max_size:
            raise StoreError(
                f"{self.store.path}: the saved buffer state is for {state_dict.get('num_steps')} steps, the store has {self.max_size}"
            )

    def _empty(self):
        raise RuntimeError("EpisodeStorage is read-only and cannot be emptied")

    def contains(self, item) -> bool:
        item = torch.as_tensor(item)
        return bool(((item >= 0) & (item < self.max_size)).all())

    def __getstate__(self):
        state = super().__getstate__()
        state["_instruction_ids"] = None
        state["_instruction_strings"] = []
        state["_row_cache"] = {}
        state["_view_cache"] = OrderedDict()
        return state

    def __repr__(self) -> str:
        return f"EpisodeStorage(store={str(self.store.path)!r}, steps={self.max_size}, keys={self._names})"
