"""Convert LIBERO, LeRobotDataset v3.0 and CALVIN data into our trajectory store, and back out.

``worldagen convert SRC --format libero|lerobot|calvin DEST [--camera-map ...]
[--state-map ...] [--action-key ...]`` calls :func:`convert` with the reader
options :func:`reader_options` makes of those flags: each source episode (read by
:class:`~worldagen_rl.data.libero.LiberoDemoReader`,
:class:`~worldagen_rl.data.lerobot.LeRobotReader` or
:class:`~worldagen_rl.data.calvin.CalvinReader`) is appended atomically to a
:class:`~worldagen_rl.data.store.TrajectoryStore`, whose ``meta.json`` keeps
the statistics (state and action min / max / mean / std) as episodes land.

Resuming: the store records, at creation, the ordered list of the source's
episode ids (``extra["source"]["episode_ids"]``) and the reader's mapping
(``extra["source"]["mapping"]``: cameras, state map, action key, ...).
Episodes are always added in that order and each one atomically, so a store
with ``k`` episodes holds exactly the first ``k``; a second run skips them and
goes on. A source whose ids no longer start with the stored ones is refused
(it is another dataset), and so is a run whose mapping differs (one store, one
mapping).

Bad input: an episode with a non-finite value, or one the store cannot take,
is refused in one line naming it before it is stored; episodes stored before
it stay, whole, for a rerun to go on from, and a store this run created that
holds no episode yet is removed.

:func:`export_lerobot` writes a store as a LeRobotDataset v3.0 folder, so
that LeRobot's tools (and :class:`~worldagen_rl.data.lerobot.LeRobotReader`)
read our data.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from worldagen_rl.data._canonical import DataFormatError, EpisodeReader
from worldagen_rl.data.store import TrajectoryStore
from worldagen_rl.errors import StoreMismatchError
from worldagen_rl.keys import CAMERA_KEYS

__all__ = ["FORMATS", "StateMap", "StoreMismatchError", "convert", "export_lerobot", "make_reader", "parse_camera_map",
           "reader_options", "resize_images"]

FORMATS = ("libero", "lerobot", "calvin")
#: the ``worldagen convert`` flag behind each reader option of a recorded mapping
_OPTION_FLAGS = {"camera_map": "--camera-map", "camera": "--camera-map", "wrist_camera": "--camera-map",
                 "state_map": "--state-map", "action_key": "--action-key"}
#: named state maps: a LIBERO port's 8-d state (eef position 3, axis-angle 3, the two finger joints)
STATE_MAP_PRESETS = {"libero": "0:6,fingers(6,7)"}
_TARGETS = ("image", "wrist_image")


class StateMap:
    """A state map written as text, for readers that take ``state_map`` (``worldagen convert --state-map``).

    Comma-separated pieces, in the order they make our state: ``i`` (column
    ``i``), ``a:b`` (columns ``a`` to ``b - 1``), ``fingers(i,j)`` (the gripper
    value from two finger joints, :func:`~worldagen_rl.data.libero.gripper_from_fingers`:
    +1 closed, -1 open), or a preset name (``libero``: ``0:6,fingers(6,7)``).

    Attributes:
        columns: the source columns the map reads (the others are left out).
        canonical: the map in one spelling (runs of columns as ``a:b``, presets
            expanded): two specs that map alike have the same one.

    Examples:
        >>> m = StateMap("libero")
        >>> m(np.array([[1, 2, 3, 4, 5, 6, 0.04, -0.04]])).tolist(), sorted(m.columns)
        ([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -1.0]], [0, 1, 2, 3, 4, 5, 6, 7])
        >>> m.canonical == StateMap("0:3, 3,4:6, fingers(6,7)").canonical
        True
        >>> StateMap("0:3,x")
        Traceback (most recent call last):
        ...
        ValueError: --state-map: piece 'x' of '0:3,x': expected i, a:b, fingers(i,j) or one of ['libero']
    """

    def __init__(self, spec: str) -> None:
        self.spec = spec
        text = STATE_MAP_PRESETS.get(spec.strip(), spec)
        self._pieces: list[tuple[str, tuple[int, ...]]] = []
        for piece in _split_pieces(text):
            try:
                if piece.startswith("fingers(") and piece.endswith(")"):
                    i, j = (int(v) for v in piece[len("fingers("):-1].split(","))
                    self._pieces.append(("fingers", (i, j)))
                elif ":" in piece:
                    a, b = (int(v) for v in piece.split(":"))
                    if not 0 <= a < b:
                        raise ValueError
                    self._pieces.append(("columns", tuple(range(a, b))))
                else:
                    self._pieces.append(("columns", (int(piece),)))
            except ValueError:
                raise ValueError(f"--state-map: piece {piece!r} of {spec!r}: expected i, a:b, fingers(i,j) "
                                 f"or one of {sorted(STATE_MAP_PRESETS)}") from None
        if not self._pieces:
            raise ValueError(f"--state-map: {spec!r} names no column")
        self.columns = {c for _, cols in self._pieces for c in cols}
        self.canonical = _canonical_pieces(self._pieces)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        from worldagen_rl.data.libero import gripper_from_fingers

        width = state.shape[-1]
        if max(self.columns) >= width:
            raise DataFormatError(f"--state-map {self.spec!r} reads column {max(self.columns)}, the state has {width}")
        parts = [gripper_from_fingers(state[..., list(cols)]) if kind == "fingers" else state[..., list(cols)]
                 for kind, cols in self._pieces]
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def __repr__(self) -> str:
        return f"StateMap({self.spec!r})"


def _canonical_pieces(pieces: list[tuple[str, tuple[int, ...]]]) -> str:
    """``[("columns", (0, 1, 2)), ("columns", (3,)), ("fingers", (6, 7))]`` -> ``"0:4,fingers(6,7)"``."""
    out, run = [], []
    for kind, cols in pieces + [("end", ())]:
        if kind == "columns":
            for c in cols:
                if run and c != run[-1] + 1:
                    out.append(f"{run[0]}:{run[-1] + 1}" if len(run) > 1 else str(run[0]))
                    run = []
                run.append(c)
            continue
        if run:
            out.append(f"{run[0]}:{run[-1] + 1}" if len(run) > 1 else str(run[0]))
            run = []
        if kind == "fingers":
            out.append(f"fingers({cols[0]},{cols[1]})")
    return ",".join(out)


def _split_pieces(text: str) -> list[str]:
    """Split at commas outside parentheses."""
    pieces, depth, current = [], 0, ""
    for ch in text:
        depth += ch == "("
        depth -= ch == ")"
        if ch == "," and depth == 0:
            pieces.append(current.strip())
            current = ""
        else:
            current += ch
    pieces.append(current.strip())
    return [p for p in pieces if p]


def parse_camera_map(text: str) -> dict[str, str]:
    """``"SRC=image,SRC2=wrist_image"`` as the ``{source camera: our camera}`` a reader takes.

    Examples:
        >>> parse_camera_map("image=image,image2=wrist_image")
        {'image': 'image', 'image2': 'wrist_image'}
    """
    out = {}
    for piece in _split_pieces(text):
        source, sep, target = (t.strip() for t in piece.partition("="))
        if not sep or not source or target not in _TARGETS:
            raise ValueError(f"--camera-map: {piece!r}: expected SOURCE=image or SOURCE=wrist_image, "
                             "pairs separated by commas")
        if target in out.values():
            raise ValueError(f"--camera-map: {text!r} maps two cameras to {target!r}")
        out[source] = target
    if "image" not in out.values():
        raise ValueError(f"--camera-map: {text!r} maps no camera to 'image' (the primary camera)")
    return out


def reader_options(fmt: str, *, camera_map: str | None = None, state_map: str | None = None,
                   action_key: str | None = None) -> dict:
    """The reader keyword arguments of ``worldagen convert``'s ``--camera-map``, ``--state-map``, ``--action-key``.

    LeRobot takes all three; LIBERO takes a camera map over its ``obs`` entries
    (e.g. ``agentview_rgb=image,eye_in_hand_rgb=wrist_image``); CALVIN takes the
    action key (``rel_actions`` or ``actions``). An option a format cannot use
    is a ``ValueError`` naming it.

    Examples:
        >>> reader_options("lerobot", camera_map="image=image,image2=wrist_image", state_map="libero")
        {'camera_map': {'image': 'image', 'image2': 'wrist_image'}, 'state_map': StateMap('libero')}
        >>> reader_options("libero", camera_map="agentview_rgb=image")
        {'camera': 'agentview_rgb', 'wrist_camera': None}
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    out: dict = {}
    if camera_map is not None:
        cameras = parse_camera_map(camera_map)
        if fmt == "calvin":
            raise ValueError("--camera-map: the calvin reader's cameras are fixed (rgb_static -> image, "
                             "rgb_gripper -> wrist_image)")
        if fmt == "lerobot":
            out["camera_map"] = cameras
        else:
            by_target = {t: s for s, t in cameras.items()}
            out.update(camera=by_target["image"], wrist_camera=by_target.get("wrist_image"))
    if state_map is not None:
        if fmt != "lerobot":
            raise ValueError(f"--state-map: the {fmt} reader builds our state itself; only lerobot takes a state map")
        out["state_map"] = StateMap(state_map)
    if action_key is not None:
        if fmt == "libero":
            raise ValueError("--action-key: LIBERO files have one action field ('actions')")
        if fmt == "calvin" and action_key not in ("rel_actions", "actions"):
            raise ValueError(f"--action-key: CALVIN's actions are 'rel_actions' or 'actions', got {action_key!r}")
        out["action_key"] = action_key
    return out


def make_reader(src: str | Path, fmt: str, **kwargs) -> EpisodeReader:
    """The reader of format ``fmt`` over ``src`` (extra keyword arguments go to it).

    Examples:
        >>> make_reader("/nonexistent", "hdf5")
        Traceback (most recent call last):
        ...
        ValueError: format must be one of ('libero', 'lerobot', 'calvin'), got 'hdf5'
    """
    if fmt == "libero":
        from worldagen_rl.data.libero import LiberoDemoReader

        return LiberoDemoReader(src, **kwargs)
    if fmt == "lerobot":
        from worldagen_rl.data.lerobot import LeRobotReader

        return LeRobotReader(src, **kwargs)
    if fmt == "calvin":
        from worldagen_rl.data.calvin import CalvinReader

        return CalvinReader(src, **kwargs)
    raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")


def resize_images(episode: TensorDict, size: int, *, chunk: int = 64) -> TensorDict:
    """Resize every camera of ``episode`` (uint8 ``[T, 3, H, W]``) to ``size x size``, in place.

    Bilinear (antialiased when shrinking), rounded back to uint8; cameras
    already of that size are left untouched.

    Examples:
        >>> ep = TensorDict({("observation", "image"): torch.full((2, 3, 8, 8), 200, dtype=torch.uint8)}, [2])
        >>> out = resize_images(ep, 4)
        >>> out["observation", "image"].shape, int(out["observation", "image"].max())
        (torch.Size([2, 3, 4, 4]), 200)
    """
    for key in CAMERA_KEYS.values():
        if key not in episode.keys(include_nested=True):
            continue
        images = episode.get(key)
        if tuple(images.shape[-2:]) == (size, size):
            continue
        parts = []
        for start in range(0, images.shape[0], chunk):
            x = images[start : start + chunk].float()
            # antialiasing matters only when shrinking, and its kernel is several times slower
            shrink = size < max(images.shape[-2:])
            y = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=shrink, align_corners=False)
            parts.append(y.round_().clamp_(0, 255).to(torch.uint8))
        episode.set(key, torch.cat(parts))
    return episode


def _cameras(episode: TensorDict) -> list[str]:
    return [name for name, key in CAMERA_KEYS.items() if key in episode.keys(include_nested=True)]


def _default_env(src: Path, fmt: str) -> str:
    name = src.resolve().name
    if fmt == "calvin" and name in ("training", "validation"):
        name = src.resolve().parent.name
    if src.is_file():
        name = src.stem
    return f"{fmt}/{name}"


def _resume_point(store: TrajectoryStore, dest: Path, fmt: str, ids: list[str], image_size: int | None,
                  mapping: dict) -> tuple[int, int | None]:
    """How many episodes a store to resume into holds, and its image size; a store of another source,
    mapping or image size is a :class:`~worldagen_rl.errors.StoreMismatchError` (exit 2) in one line."""
    recorded = (store.info.get("extra") or {}).get("source")
    if not recorded or recorded.get("format") != fmt:
        raise StoreMismatchError(f"{dest}: not a store converted from {fmt} data; cannot resume into it")
    done = recorded["episode_ids"][: store.num_episodes]
    if ids[: len(done)] != done:
        first = next(i for i, (a, b) in enumerate(zip(ids, done)) if a != b) if len(ids) >= len(done) else len(ids)
        raise StoreMismatchError(
            f"{dest}: holds {len(done)} episodes of another source ({recorded['path']}); "
            f"episode {first} differs (stored {done[first] if first < len(done) else None!r}, "
            f"source {ids[first] if first < len(ids) else None!r})"
        )
    if "mapping" not in recorded:
        warnings.warn(f"{dest}: records no reader mapping (converted before mappings were recorded); resuming "
                      f"with {mapping} unchecked", stacklevel=3)
    elif recorded["mapping"] != mapping:
        keys = sorted(k for k in set(mapping) | set(recorded["mapping"]) if mapping.get(k) != recorded["mapping"].get(k))
        said = "; ".join(f"{_OPTION_FLAGS.get(k, k)}: stored {recorded['mapping'].get(k)!r}, asked {mapping.get(k)!r}"
                         for k in keys)
        raise StoreMismatchError(f"{dest}: holds {store.num_episodes} episodes converted with another mapping ({said}); "
                         "resume with the stored options, or convert into another folder")
    stored_size = store.info.get("image_size")
    if image_size is not None and stored_size and list(stored_size) != [image_size, image_size]:
        raise StoreMismatchError(f"{dest}: holds images of size {stored_size}, not the image_size={image_size} asked for")
    return store.num_episodes, stored_size[0] if stored_size else image_size


def _check_finite(episode: TensorDict, where: str) -> None:
    """Refuse an episode with a NaN or an infinity in a float key, naming the key and the step."""
    for key, value in episode.items(True, True):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            bad = ~torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)
            if bad.any():
                step = int(bad.nonzero()[0])
                row = value[step].flatten()
                column = int((~torch.isfinite(row)).nonzero()[0])
                name = "/".join(key) if isinstance(key, tuple) else key
                raise DataFormatError(f"{where}: {name} is not finite at step {step} (column {column}: "
                                      f"{float(row[column])}); refused before it was stored")


def _children(folder: Path) -> set[str] | None:
    """The names in ``folder`` (``None``: there is no such folder)."""
    return {p.name for p in folder.iterdir()} if folder.is_dir() else None


def _remove_new(folder: Path, before: set[str] | None) -> None:
    """Remove ``folder`` if it did not exist before (``before is None``), else only the entries it did not hold."""
    if before is None:
        shutil.rmtree(folder, ignore_errors=True)
        return
    for child in folder.iterdir():
        if child.name not in before:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()


def convert(
    src: str | Path,
    fmt: str,
    dest: str | Path,
    *,
    progress: bool = True,
    resume: bool = True,
    image_size: int | None = None,
    env: str | None = None,
    **reader_kwargs,
) -> TrajectoryStore:
    """Convert a LIBERO / LeRobotDataset v3.0 / CALVIN dataset into a trajectory store.

    Args:
        src: the source (LIBERO: a ``*_demo.hdf5`` file or a folder of them;
            LeRobot: the dataset folder; CALVIN: a split folder such as
            ``task_ABC_D/training``).
        fmt: ``"libero"``, ``"lerobot"`` or ``"calvin"``.
        dest: the store's folder.

    Keyword Args:
        progress (bool): show a tqdm bar over episodes. Defaults to ``True``.
        resume (bool): if ``dest`` is a store made from the same source, skip
            the episodes it holds and add the rest. With ``False`` an existing
            ``dest`` is an error. Defaults to ``True``.
        image_size (int, optional): resize every camera to this square side.
            ``None`` takes the first episode's size where all its cameras
            share one square size, and otherwise the primary camera's height
            (CALVIN: 200); every later episode is resized to it (the model
            takes one square size). A resumed store keeps its size.
        env (str, optional): the store's ``env`` name. Defaults to
            ``"<fmt>/<source folder name>"``.
        **reader_kwargs: passed to the reader (e.g. ``action_key="actions"``
            for CALVIN, ``camera_map=...`` for LeRobot).

    Returns:
        the store, opened read-only.

    Examples:
        >>> import tempfile, os, h5py, numpy as np
        >>> root = tempfile.mkdtemp()
        >>> with h5py.File(os.path.join(root, "close_the_drawer_demo.hdf5"), "w") as f:
        ...     for k, T in enumerate((5, 4)):
        ...         f[f"data/demo_{k}/actions"] = np.zeros((T, 7))
        ...         f[f"data/demo_{k}/obs/agentview_rgb"] = np.zeros((T, 8, 8, 3), np.uint8)
        ...         f[f"data/demo_{k}/obs/eye_in_hand_rgb"] = np.zeros((T, 8, 8, 3), np.uint8)
        ...         f[f"data/demo_{k}/obs/ee_states"] = np.zeros((T, 6))
        ...         f[f"data/demo_{k}/obs/gripper_states"] = np.zeros((T, 2))
        >>> store = convert(root, "libero", os.path.join(root, "store"), progress=False)
        >>> store.num_episodes, store.num_steps, store.instructions
        (2, 9, ['close the drawer'])
    """
    src, dest = Path(src), Path(dest)
    reader = make_reader(src, fmt, **reader_kwargs)
    ids = reader.episode_ids()
    if not ids:
        raise DataFormatError(f"{src}: the {fmt} source holds no episode")
    # JSON's own form (tuples as lists), so that it compares equal to what a store read back records
    mapping = json.loads(json.dumps(reader.mapping()))
    source = {"format": fmt, "path": str(src.resolve()), "episode_ids": ids, "mapping": mapping}
    store = None
    if (dest / "meta.json").is_file():
        if not resume:
            raise StoreMismatchError(f"{dest}: already a store; pass resume=True to add the missing episodes")
        store = TrajectoryStore.open(dest, writable=True)
        try:
            skip, size = _resume_point(store, dest, fmt, ids, image_size, mapping)
        except BaseException:
            store.close()
            raise
        recorded = store.info["extra"]["source"]
        if recorded["episode_ids"] != ids:
            # an older store's unrecorded mapping stays unrecorded: its first episodes' mapping is not known
            store.update_extra(source={k: v for k, v in source.items() if k != "mapping" or k in recorded})
        fresh, before = False, None
    else:
        skip, size = 0, image_size
        fresh, before = True, _children(dest)
    bar = tqdm(total=len(ids), initial=skip, desc=f"convert {fmt}", unit="ep", disable=not progress)
    try:
        for episode_id in ids[skip:]:
            episode = reader.read(episode_id)
            _check_finite(episode, f"{src}: episode {episode_id!r}")
            cameras = _cameras(episode)
            if size is None:
                # the first episode fixes the size: its own where its cameras agree on a square one
                sizes = {tuple(episode.get(CAMERA_KEYS[c]).shape[-2:]) for c in cameras}
                first = int(episode.get(CAMERA_KEYS[cameras[0]]).shape[-2])
                size = first if len(sizes) > 1 or any(h != w for h, w in sizes) else sizes.pop()[0]
            resize_images(episode, size)
            if store is None:
                meta = reader.metadata()
                store = TrajectoryStore.create(
                    dest,
                    env=env or _default_env(src, fmt),
                    cameras=cameras,
                    image_size=size,
                    control_frequency_hz=meta.control_frequency_hz,
                    embodiment_id=meta.embodiment_id,
                    action_space=meta.action_space,
                    gripper_mode=meta.gripper_mode,
                    action_names=meta.action_names,
                    extra={"source": source},
                )
            try:
                store.add_episode(episode, info={"source_id": episode_id})
            except ValueError as err:  # keys, shapes or dtypes the store cannot take: nothing of it was written
                raise DataFormatError(f"{src}: episode {episode_id!r}: {err}") from None
            bar.update(1)
    except BaseException:
        if fresh and store is not None and store.num_episodes == 0:
            store.close()
            _remove_new(dest, before)  # a store this run made and filled with nothing: not left behind
        raise
    finally:
        bar.close()
        if store is not None:
            store.close()
    return TrajectoryStore.open(dest)


def export_lerobot(
    store: TrajectoryStore | str | Path,
    dest: str | Path,
    *,
    fps: float | None = None,
    codec: str = "libx264rgb",
    overwrite: bool = False,
) -> Path:
    """Write a trajectory store as a LeRobotDataset v3.0 folder.

    Args:
        store: the store (or its folder).
        dest: the LeRobot dataset folder to create.

    Keyword Args:
        fps (float, optional): the frame rate. Defaults to the store's
            ``control_frequency_hz``; required when the store has none.
        codec (str): ``"libx264rgb"`` (lossless, default) or a lossy codec
            such as ``"libsvtav1"`` (see :func:`~worldagen_rl.data.lerobot.write_lerobot`).
        overwrite (bool): replace ``dest`` if it exists. Defaults to ``False``.

    Returns:
        the dataset folder.

    Examples:
        >>> import pytest, tempfile
        >>> _ = pytest.importorskip("pyarrow")  # parquet
        >>> from worldagen_rl.data.lerobot import LeRobotReader
        >>> root = tempfile.mkdtemp()
        >>> store = TrajectoryStore.create(root + "/s", env="toy", cameras=["image"], image_size=8,
        ...                                control_frequency_hz=20.0)
        >>> ep = TensorDict({("observation", "image"): torch.zeros(3, 3, 8, 8, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.zeros(3, 7), "action": torch.zeros(3, 7)}, [3])
        >>> _ = ep.set_non_tensor("language_instruction", "wave")
        >>> _ = store.add_episode(ep)
        >>> len(LeRobotReader(export_lerobot(store, root + "/lerobot")))
        1
    """
    from worldagen_rl.data.lerobot import write_lerobot

    if not isinstance(store, TrajectoryStore):
        store = TrajectoryStore.open(store)
    meta = store.metadata
    fps = fps if fps is not None else meta.control_frequency_hz
    if fps is None:
        raise ValueError(f"{store.path}: the store records no control_frequency_hz; pass fps=")
    return write_lerobot(
        store.episodes(), dest, fps=float(fps), robot_type=meta.embodiment_id, codec=codec, overwrite=overwrite
    )
