"""A LeRobotDataset v3.0 directory (a craft export, or anyone's) read for
``craft convert --from lerobot DIR``.

What each part of the craft dataset is taken from::

    obs/<craft key>   the feature of stages.data.interop.lerobot's FEATURES / CAMERAS
                      (observation.state -> robot0_joint_pos, observation.effort ->
                      robot0_joint_torque, observation.images.agentview -> agentview_image, ...),
                      else a feature of the craft key's own name, or the one
                      ``--map KEY=FEATURE`` names; frames decoded and resized
    actions           action (8 wide: 7 joint position targets + the gripper)
    rewards, dones    next.reward, next.done, where the dataset has them
    timestamps        the timestamp column from the episode's first, put exactly on the clock
                      k / fps where every one lies within LeRobot's tolerance of it (float32
                      cannot hold k / fps); k / fps without the column
    rate_hz           info.json's fps
    instruction       the episode's task (one per episode), unless --instruction
    masks             the episodes' craft/split column (a craft export), else info.json's
                      splits (episode ranges) when they hold a valid split besides train, else
                      convert's seeded split of the train episodes; an episode in neither train
                      nor valid is left out
    demo names        the craft/demo column (a craft export), else demo_<episode_index>
    task, seed, success, operator
                      the craft/task, craft/seed, craft/success, craft/operator columns where
                      present (a craft export), else convert's defaults

The optional streams (:mod:`stages.data.schema`) whose feature the dataset lacks are named, not
invented. :func:`inspect` reads the metadata and the data files' index and timestamp columns
(so that the command refuses bad input before any work); :func:`read_demo` turns one episode
of :func:`stages.data.interop.lerobot_read.iter_lerobot_episodes` into a demo as craft stores it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stages.common.errors import BadInput
from stages.data import schema
from stages.data.files import demo_sort_key, one_line
from stages.data.images import resize_images
from stages.data.interop import lerobot_format, lerobot_read
from stages.data.interop.lerobot_features import (
    names_of_features,
    resolve,
    shape_of,
    width_of,
)
from stages.data.interop.robomimic import Demo

FORMAT = "lerobot"
MIN_RATE_HZ, MAX_RATE_HZ = schema.MIN_RATE_HZ, schema.MAX_RATE_HZ
NEEDS = "craft convert --from lerobot needs pyarrow and av: pip install 'craft[lerobot]'"
VALID_SPLITS = ("valid", "validation", "val")  # the names of a valid split in info.json
CRAFT_COLUMNS = {"craft/task": ("task", str), "craft/seed": ("seed", int),
                 "craft/success": ("success", bool), "craft/operator": ("operator", str)}


@dataclass(frozen=True)
class Episode:
    """One episode as :func:`inspect` found it."""

    index: int  # episode_index
    demo: str  # the demo it becomes
    length: int
    task: str | None  # its one task (None: several or none, and --instruction is given)
    attrs: dict[str, Any] = field(default_factory=dict)  # craft/... columns: task, seed, ...


@dataclass(frozen=True)
class Source:
    """What :func:`inspect` learned about a LeRobot directory."""

    root: Path
    meta: lerobot_read.LeRobotMeta
    keys: dict[str, str]  # craft obs key -> feature, for every stream the dataset has
    offsets: dict[str, int]  # a low-dim key -> where its values start in its feature's
    missing: tuple[str, ...]  # the optional streams it lacks (schema order)
    episodes: tuple[Episode, ...]  # every episode, in demo order
    splits: dict[str, str]  # demo -> "train" | "valid" ({}: the seeded split decides)
    left_out: tuple[str, ...]  # demos in neither the train nor the valid split
    masks: str  # where the splits come from: "craft/split", "info.json" or "seeded"
    rate_hz: float  # the dataset's fps
    camera_size: int | None  # the side of its square frames [px] (None: not square, or differ)
    has_timestamps: bool
    has_rewards: bool
    has_dones: bool

    @property
    def info(self) -> dict[str, Any]:
        return self.meta.info



def inspect(root: str | Path, obs_map: dict[str, str], rate_hz: float | None = None,
            instruction: str | None = None) -> Source:
    """Check a LeRobot directory against what craft needs; BadInput (one line) naming the
    directory, the episode and the feature otherwise. Reads the metadata, the data files'
    schemas and their episode_index, task_index and timestamp columns; no frame."""
    lerobot_format.deps(NEEDS)
    root = Path(root)
    if not root.is_dir():
        raise BadInput(f"{root}: no such directory (a LeRobotDataset v3.0 directory)")
    try:
        meta = lerobot_read.read_lerobot_meta(root)
        return _inspect(root, meta, obs_map, rate_hz, instruction)
    except (OSError, ValueError) as e:  # pyarrow's ArrowInvalid is a ValueError
        raise BadInput(f"{root}: unreadable, truncated or corrupt ({one_line(e)})") from None
    except (KeyError, TypeError, AttributeError) as e:  # a value of the wrong type
        raise BadInput(f"{root}: malformed LeRobot metadata ({type(e).__name__}: "
                       f"{one_line(e)})") from None


def _inspect(root: Path, meta: lerobot_read.LeRobotMeta, obs_map: dict[str, str],
             rate_hz: float | None, instruction: str | None) -> Source:
    def fail(msg: str) -> BadInput:
        return BadInput(f"{root}: {msg}")

    features = meta.features
    if not isinstance(features, dict):
        raise fail(f"{lerobot_format.INFO_PATH}: 'features' is not an object")
    keys, offsets, missing, camera_size = resolve(features, obs_map, fail)
    action = features.get(lerobot_format.ACTION)
    if action is None:
        raise fail(f"no feature '{lerobot_format.ACTION}' (features: {names_of_features(features)})")
    width = shape_of(action)
    if len(width) != 1 or width[0] != schema.ACTION_DIM:
        raise fail(f"actions are {width_of(width)} wide ('{lerobot_format.ACTION}' has shape "
                   f"{list(width)}); craft's policies take {schema.ACTION_DIM} (7 joint "
                   "position targets [rad] + the gripper command)")
    fps = meta.info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) \
            or not MIN_RATE_HZ <= fps <= MAX_RATE_HZ:
        raise fail(f"{lerobot_format.INFO_PATH}: fps {fps!r} is not a rate in [{MIN_RATE_HZ}, "
                   f"{MAX_RATE_HZ}] Hz")
    if rate_hz is not None and abs(float(rate_hz) - float(fps)) > 1e-9:
        raise fail(f"--rate {rate_hz:g}: the dataset's fps is {fps:g}, the clock of its "
                   "timestamps and videos; leave --rate out")

    rows = meta.episodes
    videos = [f for k, f in keys.items() if features[f].get("dtype") == "video"]
    if videos and "video_path" not in meta.info:
        raise fail(f"{lerobot_format.INFO_PATH}: missing key 'video_path' (features {videos} are "
                   "videos)")
    for row in rows:
        need = ["data/chunk_index", "data/file_index",
                *(f"videos/{v}/{c}" for v in videos
                  for c in ("chunk_index", "file_index", "from_timestamp"))]
        lacks = [c for c in need if row.get(c) is None]
        if lacks:
            raise fail(f"episode {row.get('episode_index')}: its episode row lacks {lacks[:3]}")
        for v in videos:  # inside the directory, before any work
            lerobot_read.member(root, meta.info["video_path"].format(
                video_key=v, chunk_index=int(row[f"videos/{v}/chunk_index"]),
                file_index=int(row[f"videos/{v}/file_index"])), "info.json's video_path")
    columns = _check_data(root, meta, rows, keys, features, float(fps), fail)
    episodes = _episodes(rows, columns, meta.tasks, instruction, fail)
    splits, left_out, masks = _splits(meta.info, rows, episodes, fail)
    return Source(root=root, meta=meta, keys=keys, offsets=offsets, missing=missing,
                  episodes=tuple(sorted(episodes.values(), key=lambda e: demo_sort_key(e.demo))),
                  splits=splits, left_out=left_out, masks=masks, rate_hz=float(fps),
                  camera_size=camera_size, has_timestamps="timestamp" in columns["names"],
                  has_rewards=lerobot_format.REWARD in features and lerobot_format.REWARD in columns["names"],
                  has_dones=lerobot_format.DONE in features and lerobot_format.DONE in columns["names"])


def _check_data(root: Path, meta: lerobot_read.LeRobotMeta, rows: list[dict[str, Any]],
                keys: dict[str, str], features: dict[str, Any], fps: float, fail: Any
                ) -> dict[str, Any]:
    """Every data file an episode row names is there with the mapped columns, each episode's
    row count is its length and its timestamps strictly increase, one frame every 1 / fps
    (LeRobot's tolerance): a rate the timestamps do not keep is refused, naming both.
    Returns {"names": the columns of the data files, "tasks": {episode: its task indices}}."""
    _, pq, _ = lerobot_format.deps(NEEDS)
    import pyarrow.compute as pc

    by_file: dict[Path, list[dict[str, Any]]] = {}
    for row in rows:
        path = lerobot_read.member(root, meta.info["data_path"].format(
            chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])),
            "info.json's data_path")
        by_file.setdefault(path, []).append(row)
    needed = [lerobot_format.ACTION, "episode_index",
              *(f for f in keys.values() if features[f].get("dtype") != "video")]
    names: set[str] = set()
    tasks: dict[int, set[int]] = {}
    for path, file_rows in by_file.items():
        ep0 = file_rows[0]["episode_index"]
        if not path.is_file():
            raise fail(f"episode {ep0}: no data file {path.relative_to(root)}")
        have = pq.read_schema(path).names
        lacks = [c for c in needed if c not in have]
        if lacks:
            raise fail(f"{path.relative_to(root)}: no column {lacks[0]!r} (columns: "
                       f"{', '.join(have)})")
        names |= set(have)
        table = pq.read_table(path, columns=[c for c in ("episode_index", "frame_index",
                                                         "timestamp", "task_index")
                                             if c in have])
        for row in file_rows:
            ep = int(row["episode_index"])
            rows_ep = table.filter(pc.equal(table.column("episode_index"), ep))
            if "frame_index" in rows_ep.column_names:
                rows_ep = rows_ep.sort_by("frame_index")
            n = int(row.get("length") or 0)
            if n < 1 or rows_ep.num_rows != n:
                raise fail(f"episode {ep}: {rows_ep.num_rows} rows in "
                           f"{path.relative_to(root)}, its episode row says length {n}")
            if "timestamp" in rows_ep.column_names:
                t = np.asarray(rows_ep.column("timestamp").to_numpy(), np.float64)
                if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
                    raise fail(f"episode {ep}: timestamps are not {n} strictly increasing "
                               "times")
                steps = np.diff(t)
                off = np.abs(steps - 1.0 / fps) if n > 1 else np.zeros(0)
                if off.size and off.max() > lerobot_format.TOLERANCE_S:
                    raise fail(f"episode {ep}: info.json's fps is {fps:g}, but its timestamps "
                               f"advance at {1.0 / float(np.median(steps)):.6g} Hz (a step of "
                               f"{float(steps[int(off.argmax())]):.6g} s); the fps must be the "
                               "timestamps' rate")
            if "task_index" in rows_ep.column_names:
                tasks[ep] = {int(i) for i in rows_ep.column("task_index").to_pylist()}
    return {"names": names, "tasks": tasks}


def _episodes(rows: list[dict[str, Any]], columns: dict[str, Any], task_names: list[str],
              instruction: str | None, fail: Any) -> dict[int, Episode]:
    """episode_index -> Episode: its demo name, task and craft attrs."""
    ours = bool(rows) and all(isinstance(r.get("craft/demo"), str) and r["craft/demo"]
                              for r in rows)
    demos = [str(r["craft/demo"]) if ours else schema.demo_name(int(r["episode_index"]))
             for r in rows]
    bad = [d for d in demos if "/" in d or d in (".", "..")]
    twice = sorted({d for d in demos if demos.count(d) > 1})
    if bad or twice:
        what = "holds unusable" if bad else "repeats"
        raise fail(f"the episodes' craft/demo column {what} demo names: {(bad or twice)[:5]}")
    out: dict[int, Episode] = {}
    for row, demo in zip(rows, demos, strict=True):
        ep = int(row["episode_index"])
        tasks = [str(t) for t in (row.get("tasks") or [])]
        if not tasks and ep in columns["tasks"]:
            tasks = sorted({task_names[i] for i in columns["tasks"][ep] if i < len(task_names)})
        if instruction is None and len(tasks) != 1:
            what = "no task" if not tasks else f"{len(tasks)} tasks ({'; '.join(tasks[:3])})"
            raise fail(f"episode {ep} has {what}; craft takes one instruction per demo: pass "
                       "--instruction TEXT")
        attrs = {}
        for column, (attr, kind) in CRAFT_COLUMNS.items():
            value = row.get(column)
            if value is not None and value != "":
                attrs[attr] = kind(value)
        out[ep] = Episode(index=ep, demo=demo, length=int(row["length"]),
                          task=tasks[0] if len(tasks) == 1 else None, attrs=attrs)
    return out


def _ranges(text: Any, split: str, known: set[int], fail: Any) -> set[int]:
    """The episodes of a split of info.json (``"0:45"``, or ranges joined by commas)."""
    out: set[int] = set()
    for part in str(text).split(","):
        a, sep, b = part.strip().partition(":")
        if not sep or not a.strip().isdigit() or not b.strip().isdigit():
            raise fail(f"{lerobot_format.INFO_PATH}: splits {split!r} = {text!r}: expected episode "
                       "ranges START:END")
        out |= set(range(int(a), int(b)))
    if out - known:
        raise fail(f"{lerobot_format.INFO_PATH}: splits {split!r} = {text!r} names episodes that "
                   f"do not exist (episodes: {len(known)})")
    return out


def _splits(info: dict[str, Any], rows: list[dict[str, Any]], episodes: dict[int, Episode],
            fail: Any) -> tuple[dict[str, str], tuple[str, ...], str]:
    """(demo -> split, the demos left out, where the splits come from)."""
    if rows and all(isinstance(r.get("craft/split"), str) for r in rows):
        splits = {episodes[int(r["episode_index"])].demo: str(r["craft/split"]) for r in rows}
        kept = {d: s for d, s in splits.items() if s in (schema.TRAIN, schema.VALID)}
        if schema.TRAIN not in kept.values():
            raise fail("no episode's craft/split is train (training needs at least one demo)")
        return kept, tuple(d for d in splits if d not in kept), "craft/split"
    given = info.get("splits")
    if not isinstance(given, dict) or schema.TRAIN not in given:
        return {}, (), "seeded"
    known = set(episodes)
    train = _ranges(given[schema.TRAIN], schema.TRAIN, known, fail)
    valid_name = next((v for v in VALID_SPLITS if v in given), None)
    valid = _ranges(given[valid_name], valid_name, known, fail) if valid_name else set()
    both = sorted(train & valid)
    if both:
        raise fail(f"{lerobot_format.INFO_PATH}: splits train and {valid_name} both hold episodes "
                   f"{both[:5]}")
    if not train:
        raise fail(f"{lerobot_format.INFO_PATH}: splits train is empty (training needs at least one "
                   "demo)")
    left_out = tuple(episodes[e].demo for e in sorted(known - train - valid))
    if not valid:  # train alone: convert's seeded split of the train episodes
        return {}, left_out, "seeded"
    splits = {episodes[e].demo: schema.TRAIN for e in train}
    splits.update({episodes[e].demo: schema.VALID for e in valid})
    return splits, left_out, "info.json"


def times_of(t: np.ndarray | None, n: int, fps: float) -> np.ndarray:
    """Timestamps [s] since the episode's first: the column in float64 from its first value,
    exactly k / fps where every one lies within LeRobot's tolerance of that clock (a float32
    column holds k / fps only to ~1e-8), else as the column says; k / fps without a column."""
    if t is None:
        return np.arange(n, dtype=np.float64) / fps
    t = np.asarray(t, np.float64).reshape(-1)
    t = t - t[0]
    k = np.rint(t * fps)
    if np.all(np.abs(t - k / fps) <= lerobot_format.TOLERANCE_S) and np.all(np.diff(k) > 0):
        return k / fps
    return t


def read_demo(episode: lerobot_read.LeRobotEpisode, source: Source, image_size: int) -> Demo:
    """One episode (frames decoded) as a demo: the mapped features under craft's names,
    low-dim values exactly (as float32), frames area-resized to ``image_size`` (as convert
    resizes), the timestamps of :func:`times_of`."""
    data, n = episode.data, episode.length
    actions = np.asarray(data[lerobot_format.ACTION], np.float32).reshape(n, schema.ACTION_DIM)
    obs: dict[str, np.ndarray] = {}
    for craft_key, feature in source.keys.items():
        if craft_key in schema.OBS_IMAGE_KEYS:
            frames = episode.frames[feature]
            declared = shape_of(source.info["features"][feature])
            if frames.ndim != 4 or frames.shape[3] != 3 or frames.shape[1:3] not in (
                    declared[:2], declared[1:]):
                raise BadInput(f"{source.root}: episode {episode.index}: the frames of "
                               f"'{feature}' are {'x'.join(map(str, frames.shape[1:]))}, "
                               f"info.json's features say {'x'.join(map(str, declared))}")
            obs[craft_key] = resize_images(frames, image_size)
        else:
            start, dim = source.offsets[craft_key], schema.OBS_LOWDIM_KEYS[craft_key]
            values = np.asarray(data[feature], np.float32).reshape(n, -1)
            obs[craft_key] = values[:, start:start + dim]
    times = times_of(data.get("timestamp") if source.has_timestamps else None, n,
                     source.rate_hz)
    rewards = (np.asarray(data[lerobot_format.REWARD], np.float32).reshape(-1)
               if source.has_rewards else None)
    dones = (np.asarray(data[lerobot_format.DONE]).reshape(-1).astype(bool).astype(np.uint8)
             if source.has_dones else None)
    return Demo(obs, actions, times, rewards, dones, {})
