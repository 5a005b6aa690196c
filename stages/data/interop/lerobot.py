"""A craft dataset as a LeRobotDataset v3.0 directory (:func:`export_lerobot`); any v3.0
directory is read back into numpy by :mod:`stages.data.interop.lerobot_read`.

The layout written is LeRobot's ``codebase_version`` v3.0, file for file::

    meta/info.json                       fps, totals, splits, path templates, every feature
    meta/stats.json                      per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet                   the task strings (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet
                                         one row per episode: tasks, length, where its rows and
                                         frames are, its own stats (``stats/<feature>/<stat>``)
    data/chunk-000/file-000.parquet      one row per frame
    videos/<video key>/chunk-000/file-000.mp4
                                         the episodes of a camera one after another

Mapping (craft key -> LeRobot feature; ``stages.data.interop.lerobot_format.FEATURES`` is the one list;
the file writers and statistics are in :mod:`stages.data.interop.lerobot_files`):

    obs/robot0_joint_pos          observation.state[0:7]     float32 (9)  panda_joint1..7 [rad]
    obs/robot0_gripper_qpos       observation.state[7:9]                  finger joints [m]
    obs/robot0_joint_vel          observation.velocity       float32 (7)  [rad/s]
    obs/robot0_joint_torque       observation.effort         float32 (7)  applied torque [N·m]
    obs/robot0_tau_ext            observation.tau_ext        float32 (7)  [N·m]
    obs/robot0_eef_pos            observation.eef_pos        float32 (3)  [m], world frame
    obs/privileged_object_pose    observation.privileged_object_pose  float32 (9)
    actions                       action                     float32 (8)  joint targets + finger
    rewards, dones                next.reward, next.done
    obs/agentview_image           observation.images.agentview    video (H, W, 3)
    obs/robot0_eye_in_hand_image  observation.images.eye_in_hand  video (H, W, 3)
    the demo's instruction        the episode's task (meta/tasks.parquet, task_index)

The streams a dataset lacks (its ``missing_streams``: an imported one's) are left out, not
filled in: no feature in info.json, no column, no stats, no video; ``meta/craft.json`` names
them. ``craft convert --from lerobot`` (:mod:`stages.data.interop.lerobot_import`) reads an export, or
anyone's v3.0 directory, back into a craft dataset.

Episode order: the train demos first, then the valid ones (each in demo index order), so that
``info.json``'s ``splits`` are LeRobot's episode ranges (``{"train": "0:45", "valid": "45:50"}``);
every episode row names its source demo (``craft/demo``) and split (``craft/split``).
``stats.json`` is over every episode, as LeRobot computes it (craft's ``/stats`` are over the
train demos only). Videos are yuv420p mp4 at the dataset's rate, a keyframe every 2 frames (as
LeRobot encodes), h264 (libx264, High profile) or AV1 (libsvtav1), near-lossless by default.

pyarrow and av (PyAV, with its own ffmpeg) are imported inside the functions: the extra
``craft[lerobot]``.
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stages.common.errors import BadInput, StageFailed
from stages.common.files import stale_temps, temp_name
from stages.common.progress import ProgressFn, no_progress
from stages.data import schema
from stages.data.files import attr_text
from stages.data.interop.lerobot_files import (
    DataFiles,
    VideoFiles,
    data_schema,
    data_table,
    histogram,
    image_stats,
    info_features,
    made,
    vector_stats,
    video_info,
    write_json,
    write_tasks,
)
from stages.data.interop.lerobot_format import (
    ACTION,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    CODECS,
    CRAFT_PATH,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    DEFAULT_CRF,
    DONE,
    EPISODES_PATH,
    INFO_PATH,
    REWARD,
    STATS_PATH,
    TOLERANCE_S,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    deps,
    layout,
    present,
)

# ============================================================================================
# export


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_lerobot` wrote."""

    out: Path
    dataset: Path
    episodes: int
    frames: int
    tasks: tuple[str, ...]
    fps: int
    codec: str
    crf: int
    splits: dict[str, str]

    def as_dict(self) -> dict[str, Any]:
        return {"codebase_version": CODEBASE_VERSION, "dataset": str(self.dataset),
                "episodes": self.episodes, "frames": self.frames, "tasks": list(self.tasks),
                "fps": self.fps, "codec": self.codec, "crf": self.crf, "splits": self.splits,
                "out": str(self.out)}


def export_lerobot(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    codec: str = "h264",
    crf: int = DEFAULT_CRF,
    force: bool = False,
    robot_type: str = "panda",
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
    video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB,
    progress: ProgressFn | None = None,
) -> ExportSummary:
    """Write the craft dataset file ``dataset`` as a LeRobotDataset v3.0 directory ``out``.

    ``out`` must not exist, or be an empty directory (``force``: any directory, replaced). The
    export is built in a temp directory beside ``out`` and renamed into place at the end: a
    crash leaves no half-written ``out``. BadInput, before anything is written, for a dataset
    that fails :func:`stages.data.validate.validate_dataset`, a rate that is not a whole number
    of Hz, timestamps off that clock, odd image sizes (yuv420p), an unknown codec or an
    encoder this PyAV lacks, or an unusable ``out``; StageFailed when writing fails (a full
    disk), nothing left behind.
    """
    from stages.data.validate import validate_dataset

    pa, pq, av = deps()
    if codec not in CODECS:
        raise BadInput(f"unknown codec {codec!r}; known: {', '.join(CODECS)}")
    if not 0 <= crf <= 51:
        raise BadInput(f"crf {crf}: expected 0..51")
    encoder = CODECS[codec][0]
    if encoder not in av.codecs_available:
        raise BadInput(f"--codec {codec} needs the {encoder} encoder, which this PyAV "
                       f"({av.__version__}) lacks; pip install -U av, or --codec h264")
    src = schema.dataset_file(dataset)
    info = validate_dataset(src)
    out = Path(os.path.abspath(out))
    _check_out(out, src, force)
    fps = _fps(info.env_args, src)
    if info.image_size % 2:
        raise BadInput(f"{src}: images are {info.image_size} px; yuv420p video needs an even size")
    train = [d for d in info.demos if d in set(info.train_demos)]
    valid = [d for d in info.demos if d in set(info.valid_demos) and d not in train]
    order = train + valid + [d for d in info.demos if d not in train and d not in valid]
    splits = {"train": f"0:{len(train)}"}
    if valid:
        splits["valid"] = f"{len(train)}:{len(train) + len(valid)}"
    _check_clock(src, order, fps)

    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in stale_temps(out):  # left by a killed earlier export
        shutil.rmtree(stale, ignore_errors=True)
    tmp = temp_name(out)
    tmp.mkdir()
    try:
        summary = _write(tmp, src, info, order, splits, fps, codec, crf, robot_type,
                         data_files_size_in_mb, video_files_size_in_mb,
                         progress or no_progress, pa, pq, av)
        _publish(tmp, out)
    except OSError as e:
        raise StageFailed(f"writing {out}: {e}") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return ExportSummary(out=out.absolute(), dataset=src.absolute(), **summary)


def _check_out(out: Path, src: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: is a file, not a directory")
    if src.absolute().is_relative_to(out.absolute()) or src.resolve().is_relative_to(out.resolve()):
        raise BadInput(f"--out {out}: holds the dataset {src}; choose another directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise BadInput(f"--out {out}: exists and is not empty (--force replaces it)")


def _fps(env_args: dict[str, Any], src: Path) -> int:
    rate = env_args.get("rate_hz")
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or rate <= 0:
        raise BadInput(f"{src}: env_args has no rate_hz; LeRobot needs the frame rate")
    fps = round(rate)
    if abs(rate - fps) > 1e-9:
        raise BadInput(f"{src}: rate {rate} Hz is not a whole number; LeRobot's fps is an integer")
    return fps


def _check_clock(src: Path, demos: list[str], fps: int) -> None:
    """BadInput unless every demo's timestamps are k / fps (within LeRobot's tolerance): its
    frame k is looked up at that time in the video."""
    import h5py

    with h5py.File(src, "r") as f:
        for name in demos:
            t = f[f"{schema.DATA}/{name}/{schema.TIMESTAMPS}"][()]
            off = np.abs(t - np.arange(len(t)) / fps)
            if off.max() > TOLERANCE_S:
                i = int(np.argmax(off))
                raise BadInput(f"{src}: {name}: timestamps are not on the {fps} Hz clock "
                               f"(t[{i}] = {t[i]:.6f} s, expected {i / fps:.6f} s)")


def _publish(tmp: Path, out: Path) -> None:
    """``tmp`` becomes ``out``; an existing ``out`` (empty, or replaced under --force) goes."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    os.rename(out, old)
    os.rename(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def _write(root: Path, src: Path, info: Any, order: list[str], splits: dict[str, str], fps: int,
           codec: str, crf: int, robot_type: str, data_mb: float, video_mb: float,
           progress: ProgressFn, pa: Any, pq: Any, av: Any) -> dict[str, Any]:
    import h5py

    size = info.image_size
    features, cameras = present(info.missing_streams)
    parquet_schema = data_schema(pa, features)
    data_files = DataFiles(root, pq, parquet_schema, int(data_mb * 2**20))
    videos = {key: VideoFiles(root, key, fps, codec, crf, size, int(video_mb * 2**20), av)
              for key in cameras.values()}
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    vectors: dict[str, list[np.ndarray]] = {}  # feature -> its per-episode arrays
    histograms = {key: np.zeros((3, 256), np.int64) for key in cameras.values()}
    frames_total = 0
    split_of = {d: "train" for d in info.train_demos}
    split_of.update({d: "valid" for d in info.valid_demos if d not in split_of})
    progress(0, len(order), "")
    try:
        with h5py.File(src, "r") as f:
            for ep, name in enumerate(order):
                g = f[f"{schema.DATA}/{name}"]
                n = int(g.attrs["num_samples"])
                t = g[schema.TIMESTAMPS][()]  # k / fps: _check_clock
                k = np.arange(n)
                task = attr_text(g.attrs["instruction"])
                task_index = tasks.setdefault(task, len(tasks))
                columns: dict[str, np.ndarray] = {
                    "timestamp": t.astype(np.float32),
                    "frame_index": k.astype(np.int64),
                    "episode_index": np.full(n, ep, np.int64),
                    "index": np.arange(frames_total, frames_total + n, dtype=np.int64),
                    "task_index": np.full(n, task_index, np.int64),
                }
                for feature, parts in layout(features).items():  # observation.state: q, fingers
                    columns[feature] = np.concatenate(
                        [g[f"{schema.OBS}/{key}"][()].reshape(n, -1) for key, _ in parts],
                        axis=1).astype(np.float32)
                columns[ACTION] = g[schema.ACTIONS][()].astype(np.float32)
                columns[REWARD] = g[schema.REWARDS][()].astype(np.float32)
                columns[DONE] = g[schema.DONES][()].astype(bool)
                chunk, file = data_files.add(data_table(pa, parquet_schema, columns))

                row: dict[str, Any] = {
                    "episode_index": ep, "tasks": [task], "length": n,
                    "data/chunk_index": chunk, "data/file_index": file,
                    "dataset_from_index": frames_total, "dataset_to_index": frames_total + n,
                }
                ep_stats = {key: vector_stats(value) for key, value in columns.items()}
                for craft_key, key in cameras.items():
                    frames = g[f"{schema.OBS}/{craft_key}"][()]
                    where = videos[key].add(frames)
                    row.update({f"videos/{key}/{k_}": v for k_, v in where.items()})
                    hist = histogram(frames)
                    histograms[key] += hist
                    ep_stats[key] = image_stats(hist, n)
                for key, stats in ep_stats.items():
                    for stat, value in stats.items():
                        row[f"stats/{key}/{stat}"] = value.tolist()
                row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                            "craft/demo": name, "craft/split": split_of.get(name, ""),
                            "craft/task": attr_text(g.attrs["task"]),
                            "craft/seed": int(g.attrs["seed"]),
                            "craft/success": bool(g.attrs["success"]),
                            "craft/operator": attr_text(g.attrs["operator"])})
                rows.append(row)
                for key, value in columns.items():
                    vectors.setdefault(key, []).append(value)
                frames_total += n
                progress(ep + 1, len(order), name)
    finally:
        data_files.close()
        for v in videos.values():
            v.close()

    pq.write_table(pa.Table.from_pylist(rows), made(root / EPISODES_PATH.format(
        chunk_index=0, file_index=0)), compression="snappy")
    write_tasks(root, list(tasks), pa, pq)
    all_stats: dict[str, Any] = {key: vector_stats(np.concatenate(parts))
                                 for key, parts in vectors.items()}
    all_stats.update({key: image_stats(h, frames_total) for key, h in histograms.items()})
    write_json(root / STATS_PATH, {key: {s: v.tolist() for s, v in st.items()}
                                    for key, st in all_stats.items()})
    first = root / VIDEO_PATH.format(video_key=next(iter(cameras.values())), chunk_index=0,
                                     file_index=0)
    first_info = video_info(first, codec, av)
    write_json(root / INFO_PATH, {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(order),
        "total_frames": frames_total,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": data_mb,
        "video_files_size_in_mb": video_mb,
        "fps": fps,
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": info_features(size, first_info, features, cameras),
    })
    write_json(root / CRAFT_PATH, {
        "source": str(src.absolute()), "schema_version": schema.SCHEMA_VERSION,
        "env_args": info.env_args, "episode_order": "train demos, then valid (craft/demo, "
        "craft/split in the episodes parquet)", "stats": "over every episode",
        "video": {"codec": codec, "encoder": CODECS[codec][0], "crf": crf, "pix_fmt": "yuv420p",
                  "g": 2},
        "features": {**{f"obs/{k}": v[0] for k, v in features.items()},
                     schema.ACTIONS: ACTION, schema.REWARDS: REWARD, schema.DONES: DONE,
                     **{f"obs/{k}": v for k, v in cameras.items()}},
        "missing_streams": list(info.missing_streams),
    })
    return {"episodes": len(order), "frames": frames_total, "tasks": tuple(tasks), "fps": fps,
            "codec": codec, "crf": crf, "splits": splits}

