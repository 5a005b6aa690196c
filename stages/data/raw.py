"""The raw episode file that collect writes and convert reads (docs/ARCHITECTURE.md): the
writer, the header reader, and :func:`read_synced` (one episode on the policy clock).

One HDF5 file per episode, each stream at its own rate with its own timestamps:
``/follower`` (500 Hz), ``/leader`` (250 Hz), ``/command`` (the policy rate: the commands a_k
the follower executed, :mod:`stages.sim.command`), ``/camera/<name>`` (30 Hz). Every sample is
stamped with the instant it was read at, before that physics step ran. Built in memory and written
by :func:`stages.common.files.write_bytes_atomic`, so a file that exists is whole and a full disk
is one clean ``OSError``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stages.common.errors import BadInput
from stages.common.files import write_bytes_atomic
from stages.data import schema, sync
from stages.data.files import memory_name, one_line
from stages.data.images import resize_images

RAW_SCHEMA = "craft-raw/2"  # 2: the command stream; samples read before each step
CAMERA_OBS_KEYS = {  # raw camera name -> dataset obs key
    "agentview": "agentview_image",
    "robot0_eye_in_hand": "robot0_eye_in_hand_image",
}
FOLLOWER_OBS_KEYS = {  # raw /follower dataset -> dataset obs key (all interpolated)
    "q": "robot0_joint_pos",
    "dq": "robot0_joint_vel",
    "tau": "robot0_joint_torque",
    "tau_ext": "robot0_tau_ext",
    "gripper_qpos": "robot0_gripper_qpos",
    "eef_pos": "robot0_eef_pos",
    "object_pose": "privileged_object_pose",
}


def episode_path(episodes_dir: Path, seed: int) -> Path:
    return episodes_dir / f"episode_{seed:06d}.h5"


def write_episode(path: Path, streams: dict[str, dict[str, np.ndarray]], attrs: dict[str, Any]) -> None:
    """Write ``streams`` (``{"follower": {...}, "leader": {...}, "command": {...},
    "camera/<name>": {...}}``).

    Images (``rgb``) are stored one frame per chunk, gzip-compressed; everything is
    fletcher32-checksummed. ``attrs`` go on the root; dicts are stored as JSON.
    """
    with h5py.File(memory_name(path), "w", driver="core", backing_store=False) as f:  # in memory only
        f.attrs["schema"] = RAW_SCHEMA
        for key, value in attrs.items():
            f.attrs[key] = json.dumps(value) if isinstance(value, dict) else value
        for group, fields in streams.items():
            g = f.require_group(group)
            for name, array in fields.items():
                if name == "rgb":
                    g.create_dataset(name, data=array, chunks=(1, *array.shape[1:]),
                                     compression="gzip", compression_opts=1, fletcher32=True)
                else:
                    dtype = np.float64 if name == "t" else np.float32
                    g.create_dataset(name, data=np.asarray(array, dtype=dtype), fletcher32=True)
        f.flush()
        image = f.id.get_file_image()
    write_bytes_atomic(path, image)


def read_attrs(path: Path) -> dict[str, Any] | None:
    """The root attributes of a finished episode file, or None if it is unreadable."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("schema") != RAW_SCHEMA:
                return None
            return {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
    except OSError:
        return None


@dataclass(frozen=True)
class RawEpisode:
    """A raw episode's file, root attributes and ``env_args``."""

    path: Path
    attrs: dict[str, Any]
    env_args: dict[str, Any]


def read_header(path: Path) -> RawEpisode:
    """The root attrs of a raw episode; BadInput naming the file if it cannot be read."""
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: _py(v) for k, v in f.attrs.items()}
    except OSError as e:
        raise BadInput(f"{path}: not an HDF5 file or truncated ({one_line(e)})") from None
    if attrs.get("schema") != RAW_SCHEMA:
        raise BadInput(f"{path}: raw schema {attrs.get('schema')!r}, expected {RAW_SCHEMA!r}")
    for key in ("task", "variant", "instruction", "seed", "success", "operator"):
        if key not in attrs:
            raise BadInput(f"{path}: missing attr '{key}'")
    try:
        env_args = json.loads(attrs.get("env_args", "{}"))
    except ValueError:
        raise BadInput(f"{path}: attr env_args is not JSON") from None
    return RawEpisode(path=path, attrs=attrs, env_args=env_args if isinstance(env_args, dict) else {})


def check_consistent(episodes: list[RawEpisode]) -> None:
    for key in ("task", "variant"):
        values = sorted({str(e.attrs[key]) for e in episodes})
        if len(values) > 1:
            raise BadInput(f"raw episodes mix {key}s {values}; convert one {key} at a time")


def command_rate(episodes: list[RawEpisode], asked: float | None) -> float:
    """The demos' command rate [Hz] (= the policy rate); BadInput if the episodes disagree or
    ``asked`` is another rate."""
    rates = sorted({float((e.env_args.get("rates") or {}).get("command", 0.0)) for e in episodes})
    if len(rates) > 1 or not rates[0] > 0:
        raise BadInput(f"raw episodes have command rates {rates} Hz; need one positive rate")
    rate = rates[0]
    if asked is not None and abs(asked - rate) > 1e-9:
        raise BadInput(
            f"convert.rate_hz = {asked:g} Hz, but the demos were commanded at {rate:g} Hz: an "
            f"action is the command sent once a period, so the policy runs at the command rate "
            f"(convert at {rate:g} Hz, or collect again with rate_hz = {asked:g})"
        )
    return rate


def read_synced(
    path: Path, rate_hz: float, image_size: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Read one raw episode and resample it on the policy clock: (obs, actions [T, 8], t [T])."""
    try:
        with h5py.File(path, "r") as f:
            return _read_synced(f, rate_hz, image_size)
    except OSError as e:
        raise BadInput(f"{path}: unreadable, truncated or corrupt ({one_line(e)})") from None
    except (KeyError, ValueError) as e:
        raise BadInput(f"{path}: {one_line(e)}") from None


def _read_synced(
    f: h5py.File, rate_hz: float, image_size: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    def get(key: str) -> np.ndarray:
        if key not in f:
            raise ValueError(f"missing key '/{key}'")
        return f[key][()]

    t_follower = get("follower/t")
    t_command = get("command/t")
    t_cameras = {name: get(f"camera/{name}/t") for name in CAMERA_OBS_KEYS}
    t_start, t_end = sync.common_window([t_follower], [t_command, *t_cameras.values()])
    times = t_command[(t_command >= t_start - 1e-9) & (t_command <= t_end + 1e-9)]
    if len(times) < 2:
        raise ValueError(f"streams overlap only on [{t_start:.3f}, {t_end:.3f}] s")
    expected = times[0] + np.arange(len(times)) / rate_hz
    if np.abs(times - expected).max() > 1e-6:
        raise ValueError(f"the command stream is not a {rate_hz:g} Hz clock")

    obs: dict[str, np.ndarray] = {}
    for raw_key, obs_key in FOLLOWER_OBS_KEYS.items():
        x = get(f"follower/{raw_key}")
        _check_width(f"follower/{raw_key}", x, schema.OBS_LOWDIM_KEYS[obs_key])
        obs[obs_key] = sync.interp_signal(t_follower, x, times).astype(np.float32)
    q_command = get("command/q")
    _check_width("command/q", q_command, schema.ACTION_DIM - 1)
    idx = sync.last_before(t_command, times)
    gripper = get("command/gripper").reshape(len(t_command), -1)[:, :1]  # (M, 1)
    actions = np.concatenate([q_command[idx], gripper[idx]], axis=1).astype(np.float32)
    for name, obs_key in CAMERA_OBS_KEYS.items():
        if f"camera/{name}/rgb" not in f:
            raise ValueError(f"missing key '/camera/{name}/rgb'")
        frame_idx = sync.last_before(t_cameras[name], times)
        frames = _read_frames(f[f"camera/{name}/rgb"], len(t_cameras[name]), frame_idx)
        obs[obs_key] = resize_images(frames, image_size)
    return obs, actions, times


def _read_frames(rgb: h5py.Dataset, n_times: int, idx: np.ndarray) -> np.ndarray:
    """The frames ``rgb[idx]`` (uint8 [T, H, W, 3]); one episode's frames fit in memory."""
    if rgb.shape[0] != n_times:
        raise ValueError(f"'{rgb.name}' has {rgb.shape[0]} frames but {n_times} timestamps")
    return np.asarray(rgb[()])[idx]


def _check_width(key: str, x: np.ndarray, dim: int) -> None:
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"'/{key}' has shape {x.shape}, expected (N, {dim})")


def _py(v: Any) -> Any:
    """An HDF5 attr value as a plain Python value."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v
