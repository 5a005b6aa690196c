"""The LeRobot export's file writers and statistics: data parquet files (one row group per
episode) and one camera's mp4 files, each started anew past LeRobot's size limits, the
per-feature statistics of ``meta/stats.json`` (vectors, and images from 8-bit histograms), the
data parquet's schema, info.json's features and meta/tasks.parquet."""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from stages.data.interop.lerobot_format import (
    ACTION,
    ACTION_NAMES,
    CHUNKS_SIZE,
    CODECS,
    DATA_PATH,
    DONE,
    INDEX_FEATURES,
    QUANTILES,
    REWARD,
    TASKS_PATH,
    VIDEO_PATH,
    layout,
    names_of,
)


def made(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, value: Any) -> None:
    made(path).write_text(json.dumps(value, indent=4, ensure_ascii=False) + "\n")


def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of a feature over frames: per dimension (a scalar: shape (1,))."""
    v = np.asarray(x, np.float64).reshape(len(x), -1)
    stats = {"min": v.min(axis=0), "max": v.max(axis=0), "mean": v.mean(axis=0),
             "std": v.std(axis=0), "count": np.array([len(v)], np.int64)}
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0)
    return stats


def histogram(frames: np.ndarray) -> np.ndarray:
    """Per-channel counts of each 8-bit value, (3, 256), of uint8 frames [T, H, W, 3]."""
    return np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(3)])


def image_stats(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """LeRobot's image statistics: per channel, of values in [0, 1], shape (3, 1, 1); exact,
    from the 8-bit histogram; ``count`` is the number of frames."""
    values = np.arange(256) / 255.0
    n = hist.sum(axis=1)
    mean = hist @ values / n
    std = np.sqrt(np.maximum(hist @ values**2 / n - mean**2, 0.0))
    cdf = np.cumsum(hist, axis=1)
    stats = {
        "min": values[np.argmax(hist > 0, axis=1)],
        "max": values[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean, "std": std,
    }
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = values[np.argmax(cdf >= q * n[:, None], axis=1)]
    out = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([frames], np.int64)
    return {k: out[k] for k in ("min", "max", "mean", "std", "count", *list(stats)[4:])}


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


class DataFiles:
    """The data parquet files: one row group per episode; a new file once the current one
    would pass the size limit (uncompressed bytes, as LeRobot measures)."""

    def __init__(self, root: Path, pq: Any, data_schema: Any, limit: int):
        self.root, self.pq, self.schema, self.limit = root, pq, data_schema, limit
        self.chunk = self.file = 0
        self.writer: Any = None
        self.bytes = 0

    def add(self, table: Any) -> tuple[int, int]:
        if self.writer is not None and self.bytes + table.nbytes >= self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        if self.writer is None:
            path = made(self.root / DATA_PATH.format(chunk_index=self.chunk,
                                                      file_index=self.file))
            self.writer = self.pq.ParquetWriter(path, self.schema, compression="snappy")
            self.bytes = 0
        self.writer.write_table(table)
        self.bytes += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class VideoFiles:
    """One camera's mp4 files: episodes appended in order, frame k of a file at pts k/fps; a
    new file once the current one would pass the size limit (an episode is never split)."""

    def __init__(self, root: Path, key: str, fps: int, codec: str, crf: int, size: int,
                 limit: int, av: Any):
        self.root, self.key, self.fps, self.size, self.limit, self.av = root, key, fps, size, limit, av
        encoder, options = CODECS[codec]
        self.encoder, self.options = encoder, {**options, "crf": str(crf)}
        if encoder == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")  # errors only: SVT-AV1 prints its config
        self.chunk = self.file = 0
        self.container: Any = None
        self.stream: Any = None
        self.frames = 0  # in the current file
        self.bytes = 0  # of the packets muxed into it so far (the encoder lags a few frames)

    def add(self, frames: np.ndarray) -> dict[str, Any]:
        if (self.container is not None and self.frames
                and self.bytes + self.bytes / self.frames * len(frames) >= self.limit):
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        if self.container is None:
            self._open()
        start = self.frames
        for img in frames:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            frame.time_base = Fraction(1, self.fps)
            self._mux(self.stream.encode(frame))
            self.frames += 1
        return {"chunk_index": self.chunk, "file_index": self.file,
                "from_timestamp": start / self.fps, "to_timestamp": self.frames / self.fps}

    def _mux(self, packets: Any) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.container.mux(packet)

    def _open(self) -> None:
        path = made(self.root / VIDEO_PATH.format(
            video_key=self.key, chunk_index=self.chunk, file_index=self.file))
        self.container = self.av.open(str(path), "w", format="mp4")
        self.stream = self.container.add_stream(self.encoder, rate=self.fps,
                                                options=dict(self.options))
        self.stream.width = self.stream.height = self.size
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = Fraction(1, self.fps)
        self.frames = self.bytes = 0

    def close(self) -> None:
        if self.container is None:
            return
        try:
            if self.stream is not None:
                self._mux(self.stream.encode())
        finally:
            self.container.close()
            self.container = self.stream = None


def video_info(path: Path, codec: str, av: Any) -> dict[str, Any]:
    """A feature's ``info`` as LeRobot's get_video_info reads it off the file (``codec``, the
    --codec name, where PyAV < 13 has no canonical codec name)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": getattr(stream.codec_context.codec, "canonical_name", codec),
            "video.pix_fmt": stream.codec_context.pix_fmt or "yuv420p",
            "video.is_depth_map": False,
            "video.fps": int(stream.base_rate or stream.average_rate),
            "video.channels": 3,
            "has_audio": False,
        }


def info_features(size: int, video_info: dict[str, Any],
              vectors: dict[str, tuple[str, tuple[str, ...]]],
              cameras: dict[str, str]) -> dict[str, Any]:
    """info.json's features: every column's dtype, shape and names (LeRobot's order: the
    recorded features, then the index features)."""
    features: dict[str, Any] = {}
    for key in cameras.values():
        features[key] = {"dtype": "video", "shape": [size, size, 3],
                         "names": ["height", "width", "channels"], "info": dict(video_info)}
    for feature, parts in layout(vectors).items():
        names = names_of(parts)
        features[feature] = {"dtype": "float32", "shape": [len(names)], "names": list(names)}
    features[ACTION] = {"dtype": "float32", "shape": [len(ACTION_NAMES)],
                        "names": list(ACTION_NAMES)}
    features[REWARD] = {"dtype": "float32", "shape": [1], "names": None}
    features[DONE] = {"dtype": "bool", "shape": [1], "names": None}
    for key, dtype in INDEX_FEATURES.items():
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def data_schema(pa: Any, vectors: dict[str, tuple[str, tuple[str, ...]]]) -> Any:
    """The data parquet's schema: a vector is a fixed-size list (HF datasets' Sequence with a
    length), a shape-(1,) feature a plain value."""
    fields = [pa.field(key, pa.float32() if dtype == "float32" else pa.int64())
              for key, dtype in INDEX_FEATURES.items()]
    fields += [pa.field(feature, pa.list_(pa.float32(), len(names_of(parts))))
               for feature, parts in layout(vectors).items()]
    fields += [pa.field(ACTION, pa.list_(pa.float32(), len(ACTION_NAMES))),
               pa.field(REWARD, pa.float32()), pa.field(DONE, pa.bool_())]
    return pa.schema(fields)


def data_table(pa: Any, data_schema: Any, columns: dict[str, np.ndarray]) -> Any:
    arrays = []
    for f in data_schema:
        value = columns[f.name]
        if pa.types.is_fixed_size_list(f.type):
            arrays.append(pa.FixedSizeListArray.from_arrays(
                pa.array(np.ascontiguousarray(value).ravel(), f.type.value_type),
                f.type.list_size))
        else:
            arrays.append(pa.array(value, f.type))
    return pa.Table.from_arrays(arrays, schema=data_schema)


def write_tasks(root: Path, tasks: list[str], pa: Any, pq: Any) -> None:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``
    (LeRobot reads it with pandas: the task strings are the index), the index named ``task``
    so that a reader without pandas finds the column ``task`` too."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, made(root / TASKS_PATH))
