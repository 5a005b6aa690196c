"""Any LeRobotDataset v3.0 directory read back into numpy: :func:`read_lerobot_meta`,
:func:`read_lerobot`, :func:`iter_lerobot_episodes` (parquet with pyarrow, video frames decoded
with PyAV; episodes spread over any number of data and video files, located through the
episodes parquet). The layout and the feature names are :mod:`stages.data.interop.lerobot`'s.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stages.common.errors import BadInput
from stages.data.files import one_line
from stages.data.interop.lerobot_format import (
    EPISODES_DIR,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    TOLERANCE_S,
    deps,
)


@dataclass
class LeRobotEpisode:
    """One episode of a LeRobot dataset, in numpy.

    ``data``: every non-visual column of the data parquet, in frame order — (T,) for a
    shape-(1,) feature, (T, D) for a vector (``timestamp``, ``frame_index``, ``index``,
    ``task_index``, ``observation.state``, ``action`` ...). ``frames``: every video or image
    feature, uint8 (T, H, W, 3). ``meta``: the episode's row of the episodes parquet without
    its stats (``tasks``, ``length``, ``data/...``, ``videos/...``, and any extra column).
    """

    index: int
    tasks: list[str]
    length: int
    data: dict[str, np.ndarray]
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class LeRobotMeta:
    """A v3.0 directory's metadata: info.json, the tasks (by task_index), the episode rows
    (by episode_index, without stats) and stats.json (None without one)."""

    root: Path
    info: dict[str, Any]
    tasks: list[str]
    episodes: list[dict[str, Any]]
    stats: dict[str, dict[str, np.ndarray]] | None

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, Any]:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") == "video"]


@dataclass
class LeRobotData:
    """:func:`read_lerobot`'s result: the metadata and every episode read."""

    meta: LeRobotMeta
    episodes: list[LeRobotEpisode]

    @property
    def fps(self) -> int:
        return self.meta.fps

    @property
    def tasks(self) -> list[str]:
        return self.meta.tasks


def read_lerobot_meta(root: str | os.PathLike[str]) -> LeRobotMeta:
    """The metadata of the LeRobotDataset v3.0 directory ``root`` (BadInput naming what is
    missing or of another version)."""
    _, pq, _ = deps()
    root = Path(root)
    info_path = root / INFO_PATH
    if not info_path.is_file():
        raise BadInput(f"{root}: not a LeRobot dataset (no {INFO_PATH})")
    try:
        info = json.loads(info_path.read_text())
    except ValueError as e:
        raise BadInput(f"{info_path}: not JSON ({e})") from None
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3."):
        raise BadInput(f"{root}: LeRobot dataset version {version}; this reads v3.x")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise BadInput(f"{info_path}: missing key {key!r}")
    tasks = _read_tasks(root, pq)
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise BadInput(f"{root}: no episodes ({EPISODES_DIR}/chunk-*/file-*.parquet)")
    rows: list[dict[str, Any]] = []
    for path in files:
        names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
        rows += pq.read_table(path, columns=names).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    stats = None
    if (root / STATS_PATH).is_file():
        stats = {k: {s: np.asarray(v) for s, v in d.items()}
                 for k, d in json.loads((root / STATS_PATH).read_text()).items()}
    return LeRobotMeta(root=root, info=info, tasks=tasks, episodes=rows, stats=stats)


def _read_tasks(root: Path, pq: Any) -> list[str]:
    """The task strings by task_index: the column ``task``, else the pandas index column
    (``__index_level_0__`` where pandas wrote an unnamed index)."""
    path = root / TASKS_PATH
    if not path.is_file():
        raise BadInput(f"{root}: no {TASKS_PATH}")
    table = pq.read_table(path)
    names = table.column_names
    column = "task" if "task" in names else None
    if column is None:
        meta = (table.schema.metadata or {}).get(b"pandas")
        index = json.loads(meta).get("index_columns", []) if meta else []
        column = next((c for c in index if isinstance(c, str) and c in names), None)
    if column is None or "task_index" not in names:
        raise BadInput(f"{path}: expected columns task_index and task (or the pandas index)")
    by_index = dict(zip(table.column("task_index").to_pylist(), table.column(column).to_pylist(),
                        strict=True))
    return [str(by_index[i]) for i in sorted(by_index)]


def read_lerobot(root: str | os.PathLike[str], *, episodes: list[int] | None = None,
                 decode_video: bool = True, tolerance_s: float = TOLERANCE_S) -> LeRobotData:
    """Read a LeRobotDataset v3.0 directory into numpy: metadata and every episode (or those
    in ``episodes``), its parquet columns and decoded frames. For a large dataset iterate with
    :func:`iter_lerobot_episodes` instead (one episode in memory at a time)."""
    meta = read_lerobot_meta(root)
    return LeRobotData(meta=meta, episodes=list(iter_lerobot_episodes(
        meta, episodes=episodes, decode_video=decode_video, tolerance_s=tolerance_s)))


def iter_lerobot_episodes(
    root: str | os.PathLike[str] | LeRobotMeta, *, episodes: list[int] | None = None,
    decode_video: bool = True, tolerance_s: float = TOLERANCE_S,
    video_keys: list[str] | tuple[str, ...] | None = None,
) -> Iterator[LeRobotEpisode]:
    """:func:`_iter_episodes`, a file that cannot be decoded (an empty, truncated or garbled
    mp4 or parquet) a BadInput naming it, not the decoder's own error."""
    pa, _, av = deps()
    where = root.root if isinstance(root, LeRobotMeta) else Path(root)
    unreadable = (OSError, ValueError, EOFError, av.error.FFmpegError, pa.lib.ArrowException)
    episodes_ = _iter_episodes(root, episodes=episodes, decode_video=decode_video,
                               tolerance_s=tolerance_s, video_keys=video_keys)
    while True:
        try:
            episode = next(episodes_)
        except StopIteration:
            return
        except BadInput:
            raise
        except unreadable as e:
            raise BadInput(f"{where}: a data or video file is unreadable, truncated or corrupt "
                           f"({type(e).__name__}: {one_line(e)})") from None
        yield episode


def _iter_episodes(
    root: str | os.PathLike[str] | LeRobotMeta, *, episodes: list[int] | None = None,
    decode_video: bool = True, tolerance_s: float = TOLERANCE_S,
    video_keys: list[str] | tuple[str, ...] | None = None,
) -> Iterator[LeRobotEpisode]:
    """The episodes of a v3.0 directory one at a time, in episode_index order (or the order of
    ``episodes``): each one's rows from the data file its episode row names, and
    (``decode_video``) its frames from each video file (only those of ``video_keys`` when
    given), the frame of data timestamp ``ts`` being the one at ``from_timestamp + ts``
    (within ``tolerance_s``, as LeRobot decodes). Episodes may be spread over any number of
    files. BadInput naming the episode for a missing file, row or frame."""
    _, pq, av = deps()
    import pyarrow.compute as pc

    meta = root if isinstance(root, LeRobotMeta) else read_lerobot_meta(root)
    fps = meta.fps
    features = meta.features
    visual = {k for k, ft in features.items() if ft.get("dtype") in ("video", "image")}
    by_index = {int(r["episode_index"]): r for r in meta.episodes}
    wanted = sorted(by_index) if episodes is None else list(episodes)
    tables: dict[Path, Any] = {}
    readers: dict[str, _VideoReader] = {}
    try:
        for ep in wanted:
            if ep not in by_index:
                raise BadInput(f"{meta.root}: no episode {ep} (episodes: {len(by_index)})")
            row = by_index[ep]
            path = member(meta.root, meta.info["data_path"].format(
                chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])),
                "info.json's data_path")
            if path not in tables:
                if not path.is_file():
                    raise BadInput(f"{meta.root}: episode {ep}: no data file {path}")
                tables.clear()  # one data file in memory at a time
                tables[path] = pq.read_table(path)
            table = tables[path]
            rows = table.filter(pc.equal(table.column("episode_index"), ep))
            if "frame_index" in rows.column_names:
                rows = rows.sort_by("frame_index")
            length = int(row.get("length") or rows.num_rows)
            if rows.num_rows != length:
                raise BadInput(f"{path}: episode {ep} has {rows.num_rows} rows, its episode "
                               f"row says {length}")
            data = {name: _column(rows.column(name)) for name in rows.column_names
                    if features.get(name, {}).get("dtype") != "image"}
            frames: dict[str, np.ndarray] = {}
            for name in rows.column_names:
                if features.get(name, {}).get("dtype") == "image":
                    frames[name] = _images(rows.column(name), meta.root, av)
            if decode_video:
                ts = (data["timestamp"].astype(np.float64) if "timestamp" in data
                      else np.arange(length) / fps)
                for key in (k for k in features if k in visual and k not in frames
                            and (video_keys is None or k in video_keys)):
                    vpath = member(meta.root, meta.info["video_path"].format(
                        video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                        file_index=int(row[f"videos/{key}/file_index"])),
                        "info.json's video_path")
                    if key not in readers or readers[key].path != vpath:
                        if key in readers:
                            readers.pop(key).close()
                        if not vpath.is_file():
                            raise BadInput(f"{meta.root}: episode {ep}: no video file {vpath}")
                        readers[key] = _VideoReader(vpath, av)
                    start = float(row[f"videos/{key}/from_timestamp"])
                    frames[key] = readers[key].frames(start + ts, tolerance_s, f"episode {ep}")
            tasks = row.get("tasks")
            if not tasks and "task_index" in data:
                tasks = sorted({meta.tasks[int(i)] for i in data["task_index"]})
            yield LeRobotEpisode(index=ep, tasks=list(tasks or []), length=length, data=data,
                                 frames=frames, meta=dict(row))
    finally:
        for reader in readers.values():
            reader.close()


def _column(col: Any) -> np.ndarray:
    """A parquet column as numpy: a fixed-size list of numbers (T, D), a scalar (T,), anything
    else through Python lists."""
    import pyarrow as pa

    arr = col.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type) and (pa.types.is_integer(arr.type.value_type)
                                                  or pa.types.is_floating(arr.type.value_type)
                                                  or pa.types.is_boolean(arr.type.value_type)):
        values = arr.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(arr), arr.type.list_size)
    if pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) \
            or pa.types.is_boolean(arr.type):
        return arr.to_numpy(zero_copy_only=False)
    return np.array(arr.to_pylist())


def member(root: Path, rel: str, what: str) -> Path:
    """``root / rel`` for a path the dataset's metadata names (a data or video file, an image),
    BadInput where it leads outside the directory (absolute, or through ``..``): what is read
    must be what the directory's content key covers."""
    text = str(rel)
    path = Path(os.path.normpath(root / text))
    if os.path.isabs(text) or not path.is_relative_to(Path(os.path.normpath(root))):
        raise BadInput(f"{root}: {what} {text!r} leads outside the directory; a LeRobot "
                       "dataset's files lie inside it")
    return path


def _images(col: Any, root: Path, av: Any) -> np.ndarray:
    """An ``image`` feature (HF datasets' Image: {bytes, path}) decoded to uint8 (T, H, W, 3)."""
    out = []
    for item in col.to_pylist():
        raw = item.get("bytes") if isinstance(item, dict) else None
        source: Any = io.BytesIO(raw) if raw else str(member(root, item["path"], "an image"))
        with av.open(source) as container:
            out.append(next(container.decode(video=0)).to_ndarray(format="rgb24"))
    return np.stack(out)


class _VideoReader:
    """Frames of one mp4 by timestamp, decoding forward from where the last call stopped and
    seeking (to the keyframe before) only to go back or far ahead."""

    SEEK_AHEAD_S = 1.0

    def __init__(self, path: Path, av: Any):
        self.path = path
        self.container = av.open(str(path))
        self.stream = self.container.streams.video[0]
        self._decoded: Iterator[Any] | None = None
        self._time = -np.inf  # of the last frame read

    def close(self) -> None:
        self.container.close()

    def _seek(self, t: float) -> None:
        offset = max(0, int(t / self.stream.time_base)) if self.stream.time_base else 0
        self.container.seek(offset, stream=self.stream, backward=True, any_frame=False)
        self._decoded = iter(self.container.decode(self.stream))
        self._time = -np.inf

    def frames(self, times: np.ndarray, tolerance: float, what: str) -> np.ndarray:
        first = float(times[0])
        if (self._decoded is None or first < self._time - tolerance
                or first > self._time + self.SEEK_AHEAD_S):
            self._seek(first)
        assert self._decoded is not None
        out: list[np.ndarray] = []
        j = 0
        while j < len(times):
            frame = next(self._decoded, None)
            if frame is None:
                raise BadInput(f"{self.path}: {what}: no frame at {times[j]:.4f} s "
                               f"(the video ends at {self._time:.4f} s)")
            t = float(frame.time) if frame.time is not None else float(frame.pts * frame.time_base)
            self._time = t
            if t < times[j] - tolerance:
                continue
            if abs(t - times[j]) > tolerance:
                raise BadInput(f"{self.path}: {what}: no frame within {tolerance} s of "
                               f"{times[j]:.4f} s (next frame at {t:.4f} s)")
            out.append(frame.to_ndarray(format="rgb24"))
            j += 1
        return np.stack(out)
