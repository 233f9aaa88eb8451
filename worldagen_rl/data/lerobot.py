"""LeRobotDataset v3.0: read it as canonical episodes, and write ours in it.

The layout (huggingface/lerobot, ``src/lerobot/datasets/utils.py`` and
``dataset_metadata.py``, ``CODEBASE_VERSION = "v3.0"``)::

    meta/info.json                               codebase_version, fps, features, data_path, video_path, ...
    meta/tasks.parquet                           index "task" (the string) -> column task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks, length,
                                                 data/chunk_index, data/file_index,
                                                 dataset_from_index, dataset_to_index,
                                                 videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}
    data/chunk-000/file-000.parquet              one row per frame: the non-video features plus
                                                 timestamp, frame_index, episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4          several episodes back to back per file

Why a reader of our own: TorchRL 0.14.1's ``LeRobotExperienceReplay`` reads
this format only from a Hugging Face hub snapshot (``snapshot_download``, the
``datasets`` package, torchcodec for frames), none of which serves a local
folder offline; the ``lerobot`` package pins its own torch. This one needs
only pyarrow and the ffmpeg binary shipped by ``imageio-ffmpeg``.

Checked against LeRobot itself: lerobot 0.4.4's ``LeRobotDataset`` (the
last release for Python 3.11, ``CODEBASE_VERSION = "v3.0"``) loads a folder
written by :func:`write_lerobot`, and every frame (decoded with PyAV), state,
action, episode index, frame index and task it returns equals the store's.

Column mapping to :mod:`worldagen_rl.keys`: ``observation.state`` -> state,
``action`` -> action, ``task_index`` (through ``tasks.parquet``) ->
``language_instruction``, ``next.reward`` / ``next.done`` / ``next.success``
(and our ``next.terminated`` / ``next.truncated``) -> the flags,
``frame_index`` -> ``step_count``, and the cameras
(``observation.images.<name>``) -> ``("observation", "image")`` and
``("observation", "wrist_image")`` (by default the camera whose name contains
"wrist" is the wrist camera, the first other one the primary camera).
"""

from __future__ import annotations

import io
import json
import math
import shutil
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.data._canonical import DataFormatError, EpisodeReader, check_array, make_episode
from worldagen_rl.errors import SetupError
from worldagen_rl.keys import (
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    WRIST_IMAGE_KEY,
)

__all__ = ["CODEBASE_VERSION", "LeRobotReader", "SetupError", "write_lerobot"]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PREFIX = "observation.images."
#: our camera name -> the LeRobot feature we write it under
CAMERA_FEATURES = {"image": IMAGE_PREFIX + "image", "wrist_image": IMAGE_PREFIX + "wrist_image"}
_CAMERA_KEYS = {"image": IMAGE_KEY, "wrist_image": WRIST_IMAGE_KEY}
_FLAG_COLUMNS = {"next.done": "done", "next.success": "success", "next.truncated": "truncated"}


#: what a plain ``pip install -e .`` lacks for LeRobot data, and the extra that brings it
INSTALL_HINT = 'pip install -e ".[lerobot]"'


def _arrow():
    """pyarrow, imported on first use so that this module imports without it.

    Raises:
        SetupError: pyarrow does not import (it comes with the ``lerobot`` and
            ``test`` extras, not with the package itself).
    """
    try:
        import pyarrow
        import pyarrow.compute
        import pyarrow.parquet
    except ImportError as err:
        raise SetupError(
            f"LeRobotDataset files are parquet, and pyarrow does not import ({err}): {INSTALL_HINT} "
            "(pyarrow>=15,<26, as this toolkit's numpy<2 needs)"
        ) from None
    return pyarrow, pyarrow.compute, pyarrow.parquet


def _read_parquet(path: Path):
    """``pq.read_table(path)``; a torn or foreign file is a :class:`DataFormatError` naming it."""
    pa, _, pq = _arrow()
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise DataFormatError(f"{path}: not a readable parquet file ({_first_line(err)})") from None


def _read_info(path: Path) -> dict:
    """``meta/info.json``, checked for what the reader reads of it; each fault names the file and the field."""
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataFormatError(f"{path}: not readable JSON ({err})") from None
    if not isinstance(info, dict):
        raise DataFormatError(f"{path}: expected a JSON object, got {type(info).__name__}")
    for field in ("codebase_version", "fps", "features", "data_path"):
        if field not in info:
            raise DataFormatError(f"{path}: missing field {field!r}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise DataFormatError(f"{path}: field 'fps' must be a positive number, got {fps!r}")
    features = info["features"]
    if not isinstance(features, dict) or not all(isinstance(v, dict) for v in features.values()):
        raise DataFormatError(f"{path}: field 'features' must map each feature to its description")
    for field in ("data_path", "video_path"):
        if info.get(field) is not None and not isinstance(info[field], str):
            raise DataFormatError(f"{path}: field {field!r} must be a path template, got {info[field]!r}")
    return info


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _ffmpeg():
    import imageio_ffmpeg

    return imageio_ffmpeg


class _VideoStream:
    """Frames of one mp4, decoded by one ffmpeg process for as long as they are read in order.

    Episodes lie back to back in a v3.0 video file, so a conversion that
    reads them in order asks for frame ``k`` right after frame ``k - 1``: the
    open decoder just goes on. Any other start seeks with a new process.
    """

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        if not path.is_file():
            raise DataFormatError(f"missing video file {str(path)!r}")
        self.path, self.fps, self.size = path, fps, tuple(size)
        self._reader = None
        self._next = -1

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def _open(self, frame: int) -> None:
        self.close()
        # ffmpeg's accurate input seek drops frames before -ss; half a frame early keeps the first one
        seek = max(0.0, frame / self.fps - 0.5 / self.fps)
        reader = _ffmpeg().read_frames(str(self.path), input_params=["-ss", f"{seek:.6f}"], pix_fmt="rgb24")
        try:
            width, height = next(reader)["size"]
        except (OSError, RuntimeError, StopIteration, KeyError) as err:  # ffmpeg could not read its header
            reader.close()
            raise DataFormatError(f"{self.path}: not a readable video ({_first_line(err)})") from None
        if (height, width) != self.size:
            reader.close()
            raise DataFormatError(
                f"{self.path}: frames are {height}x{width}, but meta/info.json declares {self.size[0]}x{self.size[1]}"
            )
        self._reader, self._next = reader, frame

    def read(self, start_s: float, count: int) -> np.ndarray:
        """``count`` frames from time ``start_s``, as ``[count, H, W, 3]`` uint8."""
        frame = int(round(start_s * self.fps))
        if self._reader is None or frame != self._next:
            self._open(frame)
        height, width = self.size
        frames = []
        try:
            for raw in self._reader:
                frames.append(np.frombuffer(raw, np.uint8).reshape(height, width, 3))
                if len(frames) == count:
                    break
        except (OSError, RuntimeError, ValueError) as err:  # ffmpeg stopped inside the file: a torn video
            self.close()
            raise DataFormatError(f"{self.path}: not a readable video from {start_s:.3f}s ({_first_line(err)})") from None
        self._next += len(frames)
        if len(frames) != count:
            self.close()
            raise DataFormatError(
                f"{self.path}: {len(frames)} frames from {start_s:.3f}s, expected {count} (the episode's length)"
            )
        return np.stack(frames)


def _encode_video(path: Path, frames: np.ndarray, fps: float, codec: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames.shape[1:3]
    if codec == "libx264rgb":
        # lossless RGB: what is read back is what was written, bit for bit
        params = dict(pix_fmt_out="rgb24", output_params=["-qp", "0"])
    else:
        params = dict(pix_fmt_out="yuv420p", output_params=["-g", "2"])
    writer = _ffmpeg().write_frames(
        str(path), (width, height), fps=fps, codec=codec, pix_fmt_in="rgb24",
        macro_block_size=1, quality=None, **params,
    )
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


def _list_column(table: pa.Table, name: str, where: str, width: int) -> np.ndarray:
    pa, _, _ = _arrow()
    column = table.column(name).combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False)
        if flat.size != len(column) * width:
            raise DataFormatError(
                f"{where}: column {name!r} holds {flat.size} values for {len(column)} frames, "
                f"expected {width} per frame (meta/info.json)"
            )
        return flat.reshape(len(column), width)
    values = column.to_numpy(zero_copy_only=False)
    if width != 1:
        raise DataFormatError(f"{where}: column {name!r} is a scalar column, expected {width} values per frame")
    return values.reshape(len(column), 1)


class LeRobotReader(EpisodeReader):
    """Read a local LeRobotDataset v3.0 folder as canonical episodes.

    Args:
        root: the dataset folder (the one holding ``meta/info.json``).

    Keyword Args:
        camera_map (dict, optional): LeRobot camera feature -> ``"image"`` or
            ``"wrist_image"``. Defaults to the camera whose name contains
            "wrist" as the wrist camera and the first other one as the image.
        state_key (str): the state column. Defaults to ``"observation.state"``.
        action_key (str): the action column. Defaults to ``"action"``.
        ends_in_success (bool): for datasets without a ``next.success``
            column, whether each episode ends solved (true of demonstration
            sets). Defaults to ``True``.
        state_map (callable, optional): maps the dataset's ``[T, D]`` state
            to ours (``[T, 7]``: position, orientation, gripper), e.g. for a
            LIBERO port whose state is eef position (3), axis-angle (3) and
            the two finger joints (2):
            ``lambda s: libero_state(s[:, :6], s[:, 6:8])`` with
            :func:`~worldagen_rl.data.libero.libero_state`. Defaults to
            ``None`` (the state is kept as stored).

    Examples:
        >>> import pytest, tempfile
        >>> _ = pytest.importorskip("pyarrow")  # parquet
        >>> from worldagen_rl.data._canonical import make_episode
        >>> ep = make_episode(image=np.zeros((3, 8, 8, 3), np.uint8), state=np.zeros((3, 7)),
        ...                   action=np.ones((3, 7)), instruction="stack the blocks")
        >>> root = write_lerobot([ep], tempfile.mkdtemp() + "/ds", fps=10)
        >>> back = next(iter(LeRobotReader(root)))
        >>> back["observation", "image"].shape, back["language_instruction"][0]
        (torch.Size([3, 3, 8, 8]), 'stack the blocks')
    """

    format = "lerobot"

    def __init__(
        self,
        root: str | Path,
        *,
        camera_map: Mapping[str, str] | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
        ends_in_success: bool = True,
        state_map: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        _arrow()  # the first thing a reader needs: a plain `pip install -e .` lacks it
        self.root = Path(root)
        self.state_map = state_map
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise DataFormatError(f"{self.root}: missing 'meta/info.json' (not a LeRobotDataset folder)")
        self.info = _read_info(info_path)
        version = str(self.info["codebase_version"])
        if not version.startswith("v3"):
            raise DataFormatError(
                f"{info_path}: codebase_version {version!r}; this reader reads LeRobotDataset v3.x "
                "(convert older ones with lerobot's convert_dataset_v21_to_v30)"
            )
        self.fps = float(self.info["fps"])
        self.features: dict = self.info["features"]
        for key in (state_key, action_key):
            if key not in self.features:
                raise DataFormatError(f"{info_path}: features lack {key!r}")
            shape = self.features[key].get("shape")
            if not isinstance(shape, list) or not all(isinstance(d, int) and d > 0 for d in shape):
                raise DataFormatError(f"{info_path}: features[{key!r}]['shape'] must be a list of sizes, got {shape!r}")
        self.state_key, self.action_key = state_key, action_key
        self.ends_in_success = ends_in_success
        cameras = [k for k, v in self.features.items() if v.get("dtype") in ("video", "image")]
        if camera_map is not None:  # "image2" stands for "observation.images.image2"
            camera_map = {(IMAGE_PREFIX + s if s not in cameras and IMAGE_PREFIX + s in cameras else s): t
                          for s, t in camera_map.items()}
        if camera_map is None:
            wrist = [c for c in cameras if "wrist" in c]
            other = [c for c in cameras if "wrist" not in c]
            camera_map = {}
            if other:
                camera_map[other[0]] = "image"
            if wrist:
                camera_map[wrist[0]] = "wrist_image"
        for source, target in camera_map.items():
            if source not in cameras:
                raise DataFormatError(f"{info_path}: no camera feature {source!r} (cameras: {cameras})")
            if target not in _CAMERA_KEYS:
                raise ValueError(f"camera_map values must be 'image' or 'wrist_image', got {target!r}")
        if "image" not in camera_map.values():
            raise DataFormatError(f"{info_path}: no camera to use as the primary image (cameras: {cameras})")
        self.camera_map = dict(camera_map)
        left = [c for c in cameras if c not in self.camera_map]
        if left:
            warnings.warn(f"{self.root}: camera(s) {left} left out (camera_map {self.camera_map}); keep one with "
                          "camera_map= / --camera-map SRC=wrist_image", stacklevel=2)
        used = getattr(state_map, "columns", None)  # a StateMap says which columns it reads
        width = int(math.prod(self.features[state_key]["shape"]))
        if used and max(used) >= width:  # before any episode is read, so before a store exists
            raise DataFormatError(f"{info_path}: --state-map {getattr(state_map, 'spec', state_map)!r} reads column "
                                  f"{max(used)}, but {state_key!r} has {width} (columns 0..{width - 1})")
        if used is not None and set(range(width)) - set(used):
            warnings.warn(f"{self.root}: state dimension(s) {sorted(set(range(width)) - set(used))} of "
                          f"{state_key!r} ({width}) left out by the state map {state_map!r}", stacklevel=2)
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes()
        self._rows = {int(row["episode_index"]): row for row in self.episodes}
        self._table_cache: tuple[Path, pa.Table] | None = None
        self._streams: dict[str, _VideoStream] = {}

    def close(self) -> None:
        """Stop the video decoders this reader keeps open (also done when it is garbage-collected)."""
        streams = getattr(self, "_streams", {})
        for stream in streams.values():
            stream.close()
        streams.clear()

    def __del__(self) -> None:
        self.close()

    def _load_tasks(self) -> dict[int, str]:
        path = self.root / "meta" / "tasks.parquet"
        if not path.is_file():
            raise DataFormatError(f"{self.root}: missing 'meta/tasks.parquet'")
        table = _read_parquet(path)
        # pandas writes the "task" index as a column of that name (or __index_level_0__)
        text_column = "task" if "task" in table.column_names else "__index_level_0__"
        if "task_index" not in table.column_names or text_column not in table.column_names:
            raise DataFormatError(f"{path}: expected columns 'task_index' and 'task', got {table.column_names}")
        return dict(zip(table.column("task_index").to_pylist(), table.column(text_column).to_pylist()))

    def _load_episodes(self) -> list[dict]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DataFormatError(f"{self.root}: no 'meta/episodes/chunk-*/file-*.parquet'")
        rows = []
        for file in files:
            table = _read_parquet(file)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            rows.extend(table.select(keep).to_pylist())
        required = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for source, _ in self.camera_map.items():
            if self.features[source]["dtype"] == "video":
                required += [f"videos/{source}/{f}" for f in ("chunk_index", "file_index", "from_timestamp")]
        for row in rows[:1]:
            for field in required:
                if field not in row:
                    raise DataFormatError(f"{files[0]}: missing column {field!r}")
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def episode_ids(self) -> list[str]:
        return [f"{int(row['episode_index']):06d}" for row in self.episodes]

    def mapping(self) -> dict:
        """The cameras, the state and action columns, the state map and the success rule the episodes are read with.

        A :class:`~worldagen_rl.data.convert.StateMap` is recorded by its
        canonical text (``"libero"`` and ``"0:6,fingers(6,7)"`` are one map);
        any other callable by its qualified name.
        """
        state_map = self.state_map
        if state_map is not None:
            state_map = getattr(state_map, "canonical", None) or (
                f"{getattr(state_map, '__module__', '?')}.{getattr(state_map, '__qualname__', type(state_map).__name__)}")
        return {"camera_map": dict(self.camera_map), "state_key": self.state_key, "action_key": self.action_key,
                "state_map": state_map, "ends_in_success": self.ends_in_success}

    def _table(self, path: Path) -> pa.Table:
        if self._table_cache is None or self._table_cache[0] != path:
            if not path.is_file():
                raise DataFormatError(f"missing data file {str(path)!r}")
            self._table_cache = (path, _read_parquet(path))
        return self._table_cache[1]

    def _camera(self, row: dict, source: str, frames: pa.Table, where: str) -> np.ndarray:
        feature = self.features[source]
        shape = tuple(feature["shape"])
        names = feature.get("names") or ["height", "width", "channels"]
        size = (shape[0], shape[1]) if names[-1] in ("channel", "channels") else (shape[1], shape[2])
        if feature["dtype"] == "video":
            path = self.root / self.info["video_path"].format(
                video_key=source,
                chunk_index=int(row[f"videos/{source}/chunk_index"]),
                file_index=int(row[f"videos/{source}/file_index"]),
            )
            start = float(row[f"videos/{source}/from_timestamp"]) + float(frames.column("timestamp")[0].as_py())
            stream = self._streams.get(source)
            if stream is None or stream.path != path:
                if stream is not None:
                    stream.close()
                stream = self._streams[source] = _VideoStream(path, self.fps, size)
            return stream.read(start, frames.num_rows)
        from PIL import Image

        if source not in frames.column_names:
            raise DataFormatError(f"{where}: missing column {source!r}")
        images = []
        for cell in frames.column(source).to_pylist():
            data = cell["bytes"] if isinstance(cell, dict) else cell
            images.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        return check_array(np.stack(images), where=where, field=source, tail=(*size, 3))

    def read(self, episode_id: str) -> TensorDict:
        pa, pc, _ = _arrow()
        index = int(episode_id)
        row = self._rows.get(index)
        if row is None:
            raise KeyError(f"{self.root}: no episode {index}")
        path = self.root / self.info["data_path"].format(
            chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
        )
        where = str(path)
        table = self._table(path)
        for column in ("episode_index", "frame_index", "timestamp", "task_index", self.state_key, self.action_key):
            if column not in table.column_names:
                raise DataFormatError(f"{where}: missing column {column!r}")
        frames = table.filter(pc.equal(table.column("episode_index"), index))
        order = np.argsort(frames.column("frame_index").to_numpy(), kind="stable")
        frames = frames.take(pa.array(order))
        if frames.num_rows != int(row["length"]):
            raise DataFormatError(
                f"{where}: episode {index} has {frames.num_rows} frames, meta/episodes says {row['length']}"
            )
        width = {k: int(math.prod(self.features[k]["shape"])) for k in (self.state_key, self.action_key)}
        state = _list_column(frames, self.state_key, where, width[self.state_key])
        action = _list_column(frames, self.action_key, where, width[self.action_key])
        if self.state_map is not None:
            state = check_array(
                self.state_map(state), where=where, field=f"state_map({self.state_key})", tail=(None,),
                length=frames.num_rows,
            )
        flags = {}
        for column, name in _FLAG_COLUMNS.items():
            if column in frames.column_names:
                flags[name] = _list_column(frames, column, where, 1).astype(bool)
        reward = _list_column(frames, "next.reward", where, 1) if "next.reward" in frames.column_names else None
        try:
            instructions = [self.tasks[int(t)] for t in frames.column("task_index").to_pylist()]
        except KeyError as err:
            raise DataFormatError(f"{where}: task_index {err.args[0]} is not in meta/tasks.parquet") from None
        cameras = {target: self._camera(row, source, frames, where) for source, target in self.camera_map.items()}
        episode = make_episode(
            image=cameras["image"],
            wrist_image=cameras.get("wrist_image"),
            state=state,
            action=action,
            instruction=instructions,
            reward=reward,
            ends_in_success=self.ends_in_success,
            **flags,
        )
        episode.set("step_count", torch.tensor(frames.column("frame_index").to_numpy()).reshape(-1, 1).long())
        return episode

    def metadata(self) -> RobotDatasetMetadata:
        """What ``meta/info.json`` says: robot type, fps, action size and names, cameras."""
        names = self.features[self.action_key].get("names")
        if isinstance(names, dict):  # some ports nest names as {"motors": [...]}
            names = next(iter(names.values()), None)
        return RobotDatasetMetadata(
            str(self.info.get("dataset_id", self.root.name)),
            embodiment_id=self.info.get("robot_type"),
            action_dim=int(math.prod(self.features[self.action_key]["shape"])),
            action_names=tuple(names) if names else None,
            control_frequency_hz=self.fps,
            camera_keys=tuple(_CAMERA_KEYS[t] for t in self.camera_map.values()),
        )


def _feature(array: torch.Tensor, names=None) -> dict:
    dtype = {torch.float32: "float32", torch.bool: "bool", torch.int64: "int64"}[array.dtype]
    return {"dtype": dtype, "shape": list(array.shape[1:]) or [1], "names": names}


def _stats(values: np.ndarray) -> dict:
    return {
        "min": values.min(0).tolist(), "max": values.max(0).tolist(),
        "mean": values.mean(0).tolist(), "std": values.std(0).tolist(), "count": [len(values)],
    }


def write_lerobot(
    episodes: Iterable[TensorDict],
    dest: str | Path,
    *,
    fps: float,
    robot_type: str | None = None,
    codec: str = "libx264rgb",
    overwrite: bool = False,
) -> Path:
    """Write canonical episodes as a LeRobotDataset v3.0 folder (one data file, one video per camera).

    Args:
        episodes: canonical episodes (see :mod:`worldagen_rl.data._canonical`).
        dest: the dataset folder to create.

    Keyword Args:
        fps (float): the control rate, written as ``info.json``'s ``fps`` and
            the videos' frame rate.
        robot_type (str, optional): ``info.json``'s ``robot_type``.
        codec (str): ``"libx264rgb"`` (default: lossless, so reading back gives
            the same frames bit for bit) or a lossy codec ffmpeg knows (e.g.
            ``"libsvtav1"``, LeRobot's own default, smaller files).
        overwrite (bool): replace ``dest`` if it exists. Defaults to ``False``.

    Returns:
        the dataset folder.

    Examples:
        >>> import pytest, tempfile
        >>> _ = pytest.importorskip("pyarrow")  # parquet
        >>> from worldagen_rl.data._canonical import make_episode
        >>> ep = make_episode(image=np.zeros((2, 8, 8, 3), np.uint8), state=np.zeros((2, 7)),
        ...                   action=np.zeros((2, 7)), instruction="noop")
        >>> root = write_lerobot([ep], tempfile.mkdtemp() + "/ds", fps=20)
        >>> json.loads((root / "meta" / "info.json").read_text())["codebase_version"]
        'v3.0'
    """
    pa, _, pq = _arrow()
    dest = Path(dest)
    if dest.exists():
        if not overwrite:
            raise FileExistsError(f"{str(dest)!r} exists; pass overwrite=True to replace it")
        shutil.rmtree(dest)
    tmp = dest.with_name(dest.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    columns: dict[str, list] = {}
    episode_rows: list[dict] = []
    videos: dict[str, list[np.ndarray]] = {}
    tasks: dict[str, int] = {}
    features: dict = {}
    total = 0
    for episode_index, episode in enumerate(episodes):
        length = episode.batch_size[0]
        instructions = [str(s) for s in episode.get(INSTRUCTION_KEY).tolist()] if INSTRUCTION_KEY in episode.keys() else [""] * length
        for text in instructions:
            tasks.setdefault(text, len(tasks))
        row = {
            "episode_index": episode_index,
            "tasks": sorted(set(instructions), key=instructions.index),
            "length": length,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": total, "dataset_to_index": total + length,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        }
        per_frame = {
            "observation.state": episode.get(STATE_KEY).float(),
            "action": episode.get(ACTION_KEY).float(),
        }
        for key, column in (("reward", "next.reward"), ("done", "next.done"), (SUCCESS_KEY, "next.success"),
                            ("terminated", "next.terminated"), ("truncated", "next.truncated")):
            if key in episode.keys():
                value = episode.get(key).reshape(length, 1)
                per_frame[column] = value.float() if key == "reward" else value.bool()
        for name, feature in CAMERA_FEATURES.items():
            if _CAMERA_KEYS[name] not in episode.keys(include_nested=True):
                continue
            frames = episode.get(_CAMERA_KEYS[name]).permute(0, 2, 3, 1).contiguous().numpy()
            done_before = sum(len(f) for f in videos.get(feature, []))
            videos.setdefault(feature, []).append(frames)
            row.update({
                f"videos/{feature}/chunk_index": 0, f"videos/{feature}/file_index": 0,
                f"videos/{feature}/from_timestamp": done_before / fps,
                f"videos/{feature}/to_timestamp": (done_before + length) / fps,
            })
            features.setdefault(feature, {
                "dtype": "video", "shape": list(frames.shape[1:]), "names": ["height", "width", "channels"],
                "info": {"video.fps": fps, "video.codec": codec, "video.height": frames.shape[1],
                         "video.width": frames.shape[2], "video.channels": 3},
            })
        step = episode.get("step_count").reshape(-1) if "step_count" in episode.keys() else torch.arange(length)
        per_frame["timestamp"] = (torch.arange(length, dtype=torch.float32) / fps)
        per_frame["frame_index"] = step.long()
        per_frame["episode_index"] = torch.full((length,), episode_index, dtype=torch.int64)
        per_frame["index"] = torch.arange(total, total + length, dtype=torch.int64)
        per_frame["task_index"] = torch.tensor([tasks[t] for t in instructions], dtype=torch.int64)
        for name, value in per_frame.items():
            if name not in features:
                if name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                    features[name] = {"dtype": str(value.dtype).removeprefix("torch."), "shape": [1], "names": None}
                else:
                    features[name] = _feature(value)
            columns.setdefault(name, []).append(value.numpy())
        episode_rows.append(row)
        total += length
    if not episode_rows:
        raise ValueError("write_lerobot needs at least one episode")
    state_dim = features["observation.state"]["shape"][0]
    if state_dim == 7:
        features["observation.state"]["names"] = ["x", "y", "z", "rx", "ry", "rz", "gripper"]
    table = {}
    for name, parts in columns.items():
        values = np.concatenate(parts)
        if values.ndim == 2 and features[name]["shape"] != [1]:
            table[name] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
        else:
            table[name] = pa.array(values.reshape(-1))
    data_path = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(table), data_path)
    for feature, parts in videos.items():
        _encode_video(tmp / VIDEO_PATH.format(video_key=feature, chunk_index=0, file_index=0),
                      np.concatenate(parts), fps, codec)
    episodes_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_path)
    task_names = sorted(tasks, key=tasks.get)
    # as lerobot's write_tasks does: a pandas frame indexed by the task string
    import pandas as pd

    pd.DataFrame({"task_index": [tasks[t] for t in task_names]}, index=pd.Index(task_names, name="task")).to_parquet(
        tmp / "meta" / "tasks.parquet"
    )
    stats = {name: _stats(np.concatenate(columns[name]).reshape(total, -1).astype(np.float64))
             for name in ("observation.state", "action")}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episode_rows),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(episode_rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": features,
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    tmp.rename(dest)
    return dest
