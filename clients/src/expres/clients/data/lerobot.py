"""LeRobotDataset v3 on disk, read and written with pyarrow and PyAV (LeRobot itself is not needed).

The layout (LeRobot's `codebase_version` "v3.0"):

    meta/info.json                              fps, features {name: {dtype, shape, names}}, paths
    meta/tasks.parquet                          task strings (the pandas index) and their `task_index`
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, tasks, where its rows and
                                                video segments are (`dataset_from_index`, `data/...`,
                                                `videos/<key>/from_timestamp`, ...)
    meta/stats.json                             per-feature mean, std, min, max, count (training uses it)
    data/chunk-XXX/file-YYY.parquet             one row per frame: every non-video feature, `timestamp`,
                                                `frame_index`, `episode_index`, `index`, `task_index`
    videos/<key>/chunk-XXX/file-YYY.mp4         the frames of one camera, episodes one after another

A file may hold several episodes; an episode's video segment is [from_timestamp, to_timestamp) of its
file, and its frame i shows at from_timestamp + timestamp_i. Images can instead live in the parquet
rows (dtype `image`: PNG bytes in a `{bytes, path}` struct).

Every check on the way in raises `DatasetError` naming the file, the episode or the feature.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATS_PATH = "meta/stats.json"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNK_SIZE = 1000  # files per chunk folder, as LeRobot
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
ImageStorage = Literal["video", "image"]


class DatasetError(ValueError):
    """The dataset on disk is not a LeRobotDataset v3 this code can read, or not the one it claims."""


@dataclass(frozen=True)
class Feature:
    name: str
    dtype: str  # "video", "image", "float32", "int64", "bool", "string", ...
    shape: tuple[int, ...]
    names: Any = None

    @property
    def is_camera(self) -> bool:
        return self.dtype in ("video", "image")


@dataclass(frozen=True)
class VideoSegment:
    path: Path
    from_timestamp: float
    to_timestamp: float


@dataclass(frozen=True)
class EpisodeMeta:
    index: int
    length: int
    tasks: tuple[str, ...]
    data_path: Path
    from_index: int  # the episode's first row in the dataset's global `index`
    videos: dict[str, VideoSegment] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)  # columns other readers wrote (success, ...)


@dataclass
class Episode:
    """One episode's frames (per camera, (T, H, W, 3) uint8) and per-frame columns ((T, ...) arrays)."""

    meta: EpisodeMeta
    frames: dict[str, np.ndarray]
    columns: dict[str, np.ndarray]
    tasks: list[str]  # the task string of every frame

    @property
    def length(self) -> int:
        return self.meta.length


# --- reading -------------------------------------------------------------------------------------------
class LeRobotDataset:
    """A LeRobotDataset v3 folder: its metadata read and checked on opening, episodes on demand."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise DatasetError(f"{self.root}: no {INFO_PATH}; not a LeRobotDataset folder")
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{info_path}: not readable JSON ({exc})") from exc
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetError(
                f"{info_path}: codebase_version {version or '(none)'!r}; this reader takes v3 datasets "
                "(LeRobot converts older ones: `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`)"
            )
        try:
            self.fps = float(self.info["fps"])
            self.features = {
                name: Feature(
                    name, str(spec["dtype"]), tuple(int(n) for n in spec["shape"]), spec.get("names")
                )
                for name, spec in self.info["features"].items()
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{info_path}: fps and features {{dtype, shape}} expected ({exc!r})") from exc
        if not self.fps > 0:
            raise DatasetError(f"{info_path}: fps must be > 0, got {self.fps}")
        self.data_path = str(self.info.get("data_path") or DATA_PATH)
        self.video_path = str(self.info.get("video_path") or VIDEO_PATH)
        self.task_names = self._read_tasks()
        self.episodes = self._read_episodes()

    @property
    def camera_keys(self) -> list[str]:
        return [name for name, feature in self.features.items() if feature.is_camera]

    def _read_tasks(self) -> dict[int, str]:
        import pyarrow.parquet as pq

        path = self.root / TASKS_PATH
        if not path.is_file():
            raise DatasetError(f"{self.root}: no {TASKS_PATH}")
        table = _read_table(pq, path)
        columns = table.column_names
        # pandas writes the task strings as the index: a column named "task" or "__index_level_0__".
        text_column = next((c for c in ("task", "__index_level_0__") if c in columns), None)
        if text_column is None or "task_index" not in columns:
            raise DatasetError(f"{path}: expected columns task_index and task, found {columns}")
        return {
            int(i): str(t)
            for i, t in zip(
                table.column("task_index").to_pylist(), table.column(text_column).to_pylist(), strict=True
            )
        }

    def _read_episodes(self) -> dict[int, EpisodeMeta]:
        import pyarrow.parquet as pq

        folder = self.root / "meta" / "episodes"
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        episodes: dict[int, EpisodeMeta] = {}
        for path in files:
            table = _read_table(pq, path)
            rows = table.to_pylist()
            for row in rows:
                meta = self._episode_meta(row, path)
                episodes[meta.index] = meta
        if len(episodes) != int(self.info.get("total_episodes", len(episodes))):
            raise DatasetError(
                f"{self.root / INFO_PATH}: total_episodes {self.info.get('total_episodes')} but "
                f"meta/episodes lists {len(episodes)}"
            )
        return dict(sorted(episodes.items()))

    def _episode_meta(self, row: dict[str, Any], path: Path) -> EpisodeMeta:
        try:
            index = int(row["episode_index"])
            data_path = self.root / self.data_path.format(
                chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
            )
            videos = {
                key: VideoSegment(
                    self.root
                    / self.video_path.format(
                        video_key=key,
                        chunk_index=int(row[f"videos/{key}/chunk_index"]),
                        file_index=int(row[f"videos/{key}/file_index"]),
                    ),
                    float(row[f"videos/{key}/from_timestamp"]),
                    float(row[f"videos/{key}/to_timestamp"]),
                )
                for key, feature in self.features.items()
                if feature.dtype == "video"
            }
            known = {"episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index"}
            extra = {
                k: v
                for k, v in row.items()
                if k not in known and not k.startswith(("stats/", "data/", "videos/", "meta/"))
            }
            return EpisodeMeta(
                index=index,
                length=int(row["length"]),
                tasks=tuple(str(t) for t in (row.get("tasks") or ())),
                data_path=data_path,
                from_index=int(row["dataset_from_index"]),
                videos=videos,
                extra=extra,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(
                f"{path}: an episode row lacks {exc} (episode {row.get('episode_index')})"
            ) from exc

    def columns_of(self, index: int, names: Sequence[str]) -> dict[str, np.ndarray]:
        """The episode's rows, checked: exactly `length` of them, frame_index 0..T-1 in order."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        meta = self.meta(index)
        if not meta.data_path.is_file():
            raise DatasetError(f"episode {index}: its data file {meta.data_path} is missing")
        wanted = sorted({*names, "episode_index", "frame_index", "timestamp", "task_index"})
        try:
            present = pq.read_schema(meta.data_path).names
        except Exception as exc:  # pyarrow's own types for a truncated or foreign file
            raise DatasetError(f"{meta.data_path}: not a readable parquet file ({exc})") from exc
        missing = [n for n in wanted if n not in present]
        if missing:
            raise DatasetError(f"{meta.data_path}: no column {missing[0]!r} (columns: {present})")
        # One file holds many episodes (LeRobot fills files up to 100 MB): read this episode's row
        # groups and columns only.
        try:
            table = pq.read_table(meta.data_path, columns=wanted, filters=[("episode_index", "=", index)])
        except Exception as exc:
            raise DatasetError(f"{meta.data_path}: not a readable parquet file ({exc})") from exc
        rows = table.filter(pc.equal(table.column("episode_index"), index))
        if rows.num_rows != meta.length:
            raise DatasetError(
                f"episode {index}: {meta.data_path.name} has {rows.num_rows} rows, its metadata says "
                f"{meta.length} frames (rows missing or extra)"
            )
        columns = {name: _column_array(rows.column(name), self.features.get(name)) for name in wanted}
        if not np.array_equal(columns["frame_index"].reshape(-1), np.arange(meta.length)):
            raise DatasetError(f"episode {index}: frame_index is not 0..{meta.length - 1} in order")
        return columns

    def meta(self, index: int) -> EpisodeMeta:
        if index not in self.episodes:
            raise DatasetError(f"no episode {index}; the dataset has {_ranges(list(self.episodes))}")
        return self.episodes[index]

    def read_episode(self, index: int, cameras: Sequence[str], columns: Sequence[str]) -> Episode:
        table = self.columns_of(index, [*columns, *(c for c in cameras if self.features[c].dtype == "image")])
        meta = self.meta(index)
        timestamps = table["timestamp"].reshape(-1).astype(np.float64)
        frames = {}
        for camera in cameras:
            feature = self.features[camera]
            if feature.dtype == "video":
                frames[camera] = decode_segment(meta.videos[camera], timestamps, self.fps, index, camera)
            else:
                frames[camera] = np.stack([_decode_png(item, index, camera) for item in table[camera]])
            expected = feature.shape
            if (
                frames[camera].shape[1:] != expected
                and frames[camera].shape[1:] != expected[1:] + expected[:1]
            ):
                raise DatasetError(
                    f"episode {index}: {camera} frames are {frames[camera].shape[1:]}, info.json says {expected}"
                )
        task_indices = table["task_index"].reshape(-1)
        unknown = sorted({int(t) for t in task_indices} - set(self.task_names))
        if unknown:
            raise DatasetError(f"episode {index}: task_index {unknown[0]} is not in {TASKS_PATH}")
        return Episode(meta, frames, table, [self.task_names[int(t)] for t in task_indices])


def _read_table(pq: Any, path: Path) -> Any:
    try:
        return pq.read_table(path)
    except Exception as exc:  # pyarrow raises its own types for a truncated or foreign file
        raise DatasetError(f"{path}: not a readable parquet file ({exc})") from exc


def _column_array(column: Any, feature: Feature | None) -> np.ndarray:
    values = column.to_pylist()
    if feature is not None and feature.dtype == "image":
        array = np.empty(len(values), dtype=object)
        array[:] = values
        return array
    return np.asarray(values)


def _decode_png(item: Any, episode: int, camera: str) -> np.ndarray:
    from PIL import Image

    data = item.get("bytes") if isinstance(item, dict) else item
    if not data:
        raise DatasetError(f"episode {episode}: a {camera} image has no bytes (a path-only image column)")
    try:
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except Exception as exc:
        raise DatasetError(f"episode {episode}: a {camera} image does not decode ({exc})") from exc


def decode_segment(
    segment: VideoSegment, timestamps: np.ndarray, fps: float, episode: int, camera: str
) -> np.ndarray:
    """The frames shown at from_timestamp + timestamps[i], decoded with PyAV: (T, H, W, 3) uint8. Each
    must be matched by a decoded frame within half a frame period, else the video is truncated."""
    import av

    if not segment.path.is_file():
        raise DatasetError(f"episode {episode}: its {camera} video {segment.path} is missing")
    wanted = segment.from_timestamp + timestamps
    tolerance = 0.5 / fps
    frames: list[np.ndarray | None] = [None] * len(wanted)
    try:
        with av.open(str(segment.path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if segment.from_timestamp > 0 and stream.time_base is not None:
                start = max(0.0, segment.from_timestamp - 1.0)
                container.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None or frame.time_base is None:
                    continue
                shown = float(frame.pts * frame.time_base)
                if shown > wanted[-1] + tolerance:
                    break
                position = int(np.searchsorted(wanted, shown))
                for candidate in (position - 1, position):
                    if 0 <= candidate < len(wanted) and abs(wanted[candidate] - shown) <= tolerance:
                        if frames[candidate] is None:
                            frames[candidate] = frame.to_ndarray(format="rgb24")
                        break
    except av.error.FFmpegError as exc:
        raise DatasetError(
            f"episode {episode}: {segment.path} does not decode, truncated or damaged? ({exc})"
        ) from exc
    found = sum(f is not None for f in frames)
    if found != len(frames):
        first_missing = next(i for i, f in enumerate(frames) if f is None)
        raise DatasetError(
            f"episode {episode}: {segment.path.name} ({camera}) gives {found} of the episode's {len(frames)} "
            f"frames; none at {wanted[first_missing]:.3f} s (frame {first_missing}): truncated video?"
        )
    return np.stack(frames)  # type: ignore[arg-type]


def _ranges(indices: list[int]) -> str:
    if not indices:
        return "no episodes"
    return f"{len(indices)} episodes, {indices[0]}..{indices[-1]}"


# --- writing -------------------------------------------------------------------------------------------
@dataclass
class _Written:
    index: int
    length: int
    task: str
    columns: dict[str, Any]  # episode-level extras: success, domain, ...


class LeRobotWriter:
    """Writes episodes as a LeRobotDataset v3, one data file (and one video file per camera) per episode,
    so that a kept episode never needs rewriting; `finish()` writes the metadata that makes the folder
    loadable. `add_episode` after `finish` reopens it: appending to an existing dataset works."""

    def __init__(
        self,
        root: str | Path,
        fps: int,
        cameras: dict[str, tuple[int, int]],  # key -> (height, width)
        state_names: Sequence[str] | None,
        action_names: Sequence[str],
        images: ImageStorage = "video",
        robot_type: str | None = None,
        codec: str = "libsvtav1",
        episode_columns: dict[str, str] | None = None,  # name -> pyarrow type name ("bool", "string")
    ) -> None:
        self.root = Path(root)
        self.fps, self.cameras, self.images, self.codec = fps, dict(cameras), images, codec
        self.state_names = list(state_names) if state_names is not None else None
        self.action_names = list(action_names)
        self.robot_type = robot_type
        self.episode_columns = dict(episode_columns or {})
        self._episodes: list[_Written] = []
        self._stats = _RunningStats()
        self._tasks: dict[str, int] = {}
        self._resume()

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        features: dict[str, dict[str, Any]] = {}
        for key, (height, width) in self.cameras.items():
            spec: dict[str, Any] = {
                "dtype": self.images,
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
            }
            if self.images == "video":
                spec["info"] = {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": "av1" if "av1" in self.codec else self.codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": False,
                }
            features[key] = spec
        if self.state_names is not None:
            features["observation.state"] = {
                "dtype": "float32",
                "shape": [len(self.state_names)],
                "names": self.state_names,
            }
        features["action"] = {
            "dtype": "float32",
            "shape": [len(self.action_names)],
            "names": self.action_names,
        }
        features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
        for name in FRAME_COLUMNS:
            features[name] = {
                "dtype": "float32" if name == "timestamp" else "int64",
                "shape": [1],
                "names": None,
            }
        return features

    def __len__(self) -> int:
        return len(self._episodes)

    def has_episode(self, column: str, value: Any) -> bool:
        """Whether an episode written (by this writer or an earlier one) has `column` == `value`."""
        return any(episode.columns.get(column) == value for episode in self._episodes)

    def add_episode(
        self,
        frames: dict[str, np.ndarray],
        actions: np.ndarray,
        task: str,
        states: np.ndarray | None = None,
        success: bool | None = None,
        **episode_columns: Any,
    ) -> int:
        """Writes one episode (T frames per camera, T actions, T states) and returns its index."""
        actions = np.asarray(actions, dtype=np.float32)
        length = len(actions)
        if length < 1 or actions.shape[1:] != (len(self.action_names),):
            raise ValueError(f"actions: expected (T, {len(self.action_names)}), got {actions.shape}")
        if set(frames) != set(self.cameras):
            raise ValueError(f"frames: expected cameras {sorted(self.cameras)}, got {sorted(frames)}")
        for key, pixels in frames.items():
            height, width = self.cameras[key]
            if pixels.shape != (length, height, width, 3) or pixels.dtype != np.uint8:
                raise ValueError(
                    f"frames[{key}]: expected ({length}, {height}, {width}, 3) uint8, got {pixels.shape}"
                )
        if self.state_names is not None and (
            states is None or np.asarray(states).shape != (length, len(self.state_names))
        ):
            raise ValueError(
                f"states: expected ({length}, {len(self.state_names)}), got {None if states is None else np.asarray(states).shape}"
            )
        unknown = set(episode_columns) - set(self.episode_columns)
        if unknown:
            raise ValueError(
                f"unknown episode columns {sorted(unknown)}; declared: {sorted(self.episode_columns)}"
            )
        index = len(self._episodes)
        first_row = sum(e.length for e in self._episodes)
        task_index = self._tasks.setdefault(task, len(self._tasks))
        chunk, file = divmod(index, CHUNK_SIZE)
        columns: dict[str, Any] = {}
        for key, pixels in frames.items():
            if self.images == "video":
                path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                encode_video(pixels, path, self.fps, self.codec)
            else:
                columns[key] = [{"bytes": _png(p), "path": None} for p in pixels]
        columns["action"] = actions
        if states is not None and self.state_names is not None:
            columns["observation.state"] = np.asarray(states, dtype=np.float32)
        done = np.zeros(length, dtype=bool)
        done[-1] = True
        columns["next.done"] = done
        columns["next.success"] = done & bool(success)
        columns["timestamp"] = (np.arange(length) / self.fps).astype(np.float32)
        columns["frame_index"] = np.arange(length, dtype=np.int64)
        columns["episode_index"] = np.full(length, index, dtype=np.int64)
        columns["index"] = np.arange(first_row, first_row + length, dtype=np.int64)
        columns["task_index"] = np.full(length, task_index, dtype=np.int64)
        _write_frames(
            self.root / DATA_PATH.format(chunk_index=chunk, file_index=file), columns, self.features
        )
        self._stats.add(columns, frames, self.features)
        written = _Written(index, length, task, {"success": success, **episode_columns})
        self._episodes.append(written)
        self._write_sidecar(written)
        return index

    def finish(self) -> Path:
        """Writes meta/ (info, tasks, episodes, stats): the folder is a loadable dataset from here on."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        ordered = sorted(self._tasks.items(), key=lambda item: item[1])
        tasks = pa.table(
            {
                "task_index": pa.array([i for _, i in ordered], pa.int64()),
                "__index_level_0__": pa.array([t for t, _ in ordered], pa.large_string()),
            }
        )
        # The pandas metadata makes `pd.read_parquet` (LeRobot's reader) index the table by task string.
        tasks = tasks.replace_schema_metadata({b"pandas": json.dumps(PANDAS_TASKS_METADATA).encode()})
        pq.write_table(tasks, self.root / TASKS_PATH)
        rows: list[dict[str, Any]] = []
        first_row = 0
        for episode in self._episodes:
            chunk, file = divmod(episode.index, CHUNK_SIZE)
            row: dict[str, Any] = {
                "episode_index": episode.index,
                "tasks": [episode.task],
                "length": episode.length,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": first_row,
                "dataset_to_index": first_row + episode.length,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for key in self.cameras if self.images == "video" else ():
                row[f"videos/{key}/chunk_index"] = chunk
                row[f"videos/{key}/file_index"] = file
                row[f"videos/{key}/from_timestamp"] = 0.0
                row[f"videos/{key}/to_timestamp"] = episode.length / self.fps
            for name in self.episode_columns:
                row[name] = episode.columns.get(name)
            row["success"] = episode.columns.get("success")
            rows.append(row)
            first_row += episode.length
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": first_row,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.images == "video" else None,
            "features": self.features,
        }
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
        (self.root / STATS_PATH).write_text(json.dumps(self._stats.summary(), indent=4) + "\n")
        return self.root

    # The writer's own record of each written episode, so that a later writer appends after them.
    def _sidecar(self) -> Path:
        return self.root / "meta" / "expres_episodes.jsonl"

    def _write_sidecar(self, written: _Written) -> None:
        path = self._sidecar()
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as out:
            out.write(
                json.dumps(
                    {
                        "index": written.index,
                        "length": written.length,
                        "task": written.task,
                        "columns": written.columns,
                    }
                )
                + "\n"
            )

    def _resume(self) -> None:
        path = self._sidecar()
        if not path.is_file():
            return
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            item = json.loads(line)
            self._episodes.append(_Written(item["index"], item["length"], item["task"], item["columns"]))
            self._tasks.setdefault(item["task"], len(self._tasks))
        self._stats.reload(self)


PANDAS_TASKS_METADATA: dict[str, Any] = {
    "index_columns": ["__index_level_0__"],
    "column_indexes": [
        {
            "name": None,
            "field_name": None,
            "pandas_type": "unicode",
            "numpy_type": "str",
            "metadata": {"encoding": "UTF-8"},
        }
    ],
    "columns": [
        {
            "name": "task_index",
            "field_name": "task_index",
            "pandas_type": "int64",
            "numpy_type": "int64",
            "metadata": None,
        },
        {
            "name": None,
            "field_name": "__index_level_0__",
            "pandas_type": "object",
            "numpy_type": "str",
            "metadata": None,
        },
    ],
    "attributes": {},
    "creator": {"library": "expres"},
    "pandas_version": "2.2.0",
}


def _png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def _write_frames(path: Path, columns: dict[str, Any], features: dict[str, dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays: dict[str, Any] = {}
    for name, values in columns.items():
        spec = features[name]
        if spec["dtype"] == "image":
            arrays[name] = pa.array(values, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        elif spec["shape"] == [1]:
            arrays[name] = pa.array(np.asarray(values).reshape(-1))
        else:
            flat = np.asarray(values, dtype=np.float32)
            arrays[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".parquet.partial")
    pq.write_table(pa.table(arrays), temporary)
    temporary.replace(path)  # a crash mid-write leaves no half file under the dataset's name


def encode_video(frames: np.ndarray, path: Path, fps: int, codec: str = "libsvtav1") -> None:
    """(T, H, W, 3) uint8 frames to an mp4 with PyAV: frame i shows at i / fps."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".partial.mp4")
    height, width = frames.shape[1:3]
    with av.open(str(temporary), mode="w") as container:
        options = {"g": "2", "crf": "30"} if codec == "libsvtav1" else {}
        stream = container.add_stream(codec, rate=fps, options=options)
        assert isinstance(stream, av.VideoStream)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for pixels in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(pixels, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    temporary.replace(path)


class _RunningStats:
    """meta/stats.json: per feature min, max, mean, std, count and the 1/10/50/90/99th percentiles over
    every frame written, in the shapes LeRobot's normalisation reads (images per channel, (3, 1, 1), in
    [0, 1]; their percentiles from a fixed sample of each episode's pixels)."""

    QUANTILES = (1, 10, 50, 90, 99)
    PIXELS_PER_EPISODE = 4096

    def __init__(self) -> None:
        self.values: dict[str, list[np.ndarray]] = {}
        self.images: set[str] = set()

    def add(self, columns: dict[str, Any], frames: dict[str, np.ndarray], features: dict[str, Any]) -> None:
        for name, values in columns.items():
            if features[name]["dtype"] in ("float32", "int64", "bool"):
                array = np.asarray(values, dtype=np.float64)
                self.values.setdefault(name, []).append(array.reshape(len(array), -1))
        rng = np.random.default_rng(len(self.values.get("index", [])))
        for key, pixels in frames.items():
            flat = pixels.reshape(-1, 3)
            chosen = rng.choice(len(flat), size=min(len(flat), self.PIXELS_PER_EPISODE), replace=False)
            self.values.setdefault(key, []).append(flat[chosen].astype(np.float64) / 255.0)
            self.images.add(key)

    def reload(self, writer: LeRobotWriter) -> None:
        """After a resume, the statistics of the numeric columns already written, from their files
        (the image statistics cover the episodes of this writer only)."""
        import pyarrow.parquet as pq

        for episode in writer._episodes:
            chunk, file = divmod(episode.index, CHUNK_SIZE)
            table = pq.read_table(writer.root / DATA_PATH.format(chunk_index=chunk, file_index=file))
            for name in table.column_names:
                if writer.features.get(name, {}).get("dtype") in ("float32", "int64", "bool"):
                    array = np.asarray(table.column(name).to_pylist(), dtype=np.float64)
                    self.values.setdefault(name, []).append(array.reshape(len(array), -1))

    def summary(self) -> dict[str, dict[str, list[Any]]]:
        stats: dict[str, dict[str, list[Any]]] = {}
        for name, parts in self.values.items():
            values = np.concatenate(parts)
            image = name in self.images

            def shaped(array: np.ndarray, image: bool = image) -> list[Any]:
                return (
                    np.asarray(array).reshape(3, 1, 1).tolist()
                    if image
                    else np.asarray(array).reshape(-1).tolist()
                )

            entry: dict[str, list[Any]] = {
                "min": shaped(values.min(axis=0)),
                "max": shaped(values.max(axis=0)),
                "mean": shaped(values.mean(axis=0)),
                "std": shaped(values.std(axis=0)),
                "count": [int(len(values))],
            }
            for q in self.QUANTILES:
                entry[f"q{q:02d}"] = shaped(np.percentile(values, q, axis=0))
            stats[name] = entry
        return stats


def iter_episode_indices(dataset: LeRobotDataset, selection: str | None) -> Iterator[int]:
    """`--episodes` (for example "0-9,12"): the selected indices in order; every one must exist."""
    if not selection:
        yield from dataset.episodes
        return
    chosen: list[int] = []
    for part in selection.split(","):
        part = part.strip()
        if not part:
            continue
        low, _, high = part.partition("-")
        try:
            start, stop = int(low), int(high or low)
        except ValueError as exc:
            raise DatasetError(f"--episodes: {part!r} is not N or N-M") from exc
        if stop < start:
            raise DatasetError(f"--episodes: {part!r} runs backwards")
        chosen.extend(range(start, stop + 1))
    for index in chosen:
        dataset.meta(index)  # raises naming the missing index
    yield from dict.fromkeys(chosen)
