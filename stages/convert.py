"""Stage ``convert``: raw multi-rate episodes -> one dataset.hdf5 on the policy clock.

For each raw episode (``episodes/episode_*.h5``, format in docs/ARCHITECTURE.md):

- the policy clock is the episode's command stream: ``t_k = k / rate_hz``, the instants the
  leader's joints were sent to the follower (the action contract, :mod:`stages.command`), up to
  the follower stream's last sample;
- ``actions[k]`` = the command a_k sent at t_k (leader joints (7), finger command (1)), exactly
  as the follower executed it, so replaying them reproduces the demonstration;
- joint signals (follower q, dq, tau, tau_ext, gripper_qpos, eef_pos, the privileged object
  pose) are read at ``t_k`` (sampled there; linear interpolation between samples otherwise);
  camera frames take the last frame at or before ``t_k`` (never a future frame); frames are
  area-resized to ``image_size``; timestamps are ``t_k`` (seconds since episode start);
- failed episodes are dropped unless ``successful_only=False``; demos are split into train and
  valid by a seeded permutation.

The result is written with :class:`stages.data.schema.DatasetWriter` and checked by
:func:`stages.data.validate.validate_dataset` before the stage returns.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stages.data import schema, sync
from stages.data.images import resize_images
from stages.data.raw import RAW_SCHEMA
from stages.data.validate import validate_dataset
from stages.errors import BadInput
from stages.progress import ProgressFn, no_progress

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
SYNC_METHOD = {
    "clock": "t_k = k/rate_hz: the command stream's instants, up to the follower's last sample",
    "actions": "a_k = the command sent to the follower at t_k (leader joints, finger command); "
    "reached at t_{k+1} along the cubic Hermite reference (stages.command)",
    "joint signals": "read at t_k (linear interpolation between samples; follower q, dq, tau, "
    "tau_ext, gripper_qpos, eef_pos, privileged_object_pose)",
    "images": "last frame at or before t_k (zero-order hold), area-averaged resize to image_size",
}


@dataclass(frozen=True)
class ConvertConfig:
    """Configuration of ``convert``.

    rate_hz: policy rate [Hz]; None = the demos' command rate, which is the only rate the
    action contract allows (another one is refused, naming the demos' rate). image_size: side of the square dataset images [px].
    successful_only: drop episodes whose operator failed. valid_fraction: share of the kept demos
    in the valid mask, in [0, 1). seed: seed of the train/valid permutation.
    """

    rate_hz: float | None = None
    image_size: int = 96
    successful_only: bool = True
    valid_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rate_hz is not None and (
            isinstance(self.rate_hz, bool)
            or not isinstance(self.rate_hz, (int, float))
            or not math.isfinite(self.rate_hz)
            or not 0 < self.rate_hz <= 500
        ):
            raise BadInput(f"convert.rate_hz must be a number in (0, 500] Hz, got {self.rate_hz!r}")
        if not _is_int(self.image_size) or not 8 <= self.image_size <= 1024:
            raise BadInput(
                f"convert.image_size must be an integer in [8, 1024] px, got {self.image_size!r}"
            )
        if not isinstance(self.successful_only, bool):
            raise BadInput(
                f"convert.successful_only must be true or false, got {self.successful_only!r}"
            )
        if (
            isinstance(self.valid_fraction, bool)
            or not isinstance(self.valid_fraction, (int, float))
            or not 0 <= self.valid_fraction < 1
        ):
            raise BadInput(
                f"convert.valid_fraction must be a number in [0, 1), got {self.valid_fraction!r}"
            )
        if not _is_int(self.seed) or self.seed < 0:
            raise BadInput(f"convert.seed must be a non-negative integer, got {self.seed!r}")
        # one canonical form, so that `--rate 20` and `rate_hz = 20.0` give one cache key
        if self.rate_hz is not None:
            object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "valid_fraction", float(self.valid_fraction))
        object.__setattr__(self, "image_size", int(self.image_size))
        object.__setattr__(self, "seed", int(self.seed))


def _is_int(x: object) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


@dataclass(frozen=True)
class _Episode:
    path: Path
    attrs: dict[str, Any]
    env_args: dict[str, Any]


def run(
    config: ConvertConfig,
    inputs: dict[str, Path],
    out_dir: Path,
    progress: ProgressFn | None = None,
) -> Path:
    """Convert ``inputs["raw"]`` (a collect artifact) into ``out_dir/dataset.hdf5``.

    Returns the path of the dataset. Writes ``out_dir/summary.json``. Raises ``BadInput`` when
    the raw dir has no episodes, an episode file is truncated or malformed (naming it), or no
    episode is left after dropping the failed ones.
    """
    progress = progress or no_progress
    if "raw" not in inputs:
        raise BadInput(f"convert needs an input 'raw', got {sorted(inputs)}")
    raw_dir = Path(inputs["raw"])
    files = sorted((raw_dir / "episodes").glob("episode_*.h5"), key=_episode_sort_key)
    if not files:
        raise BadInput(f"{raw_dir}: no raw episodes (expected episodes/episode_*.h5)")

    episodes = [_read_header(p) for p in files]
    _check_consistent(episodes)
    kept = [e for e in episodes if e.attrs["success"] or not config.successful_only]
    dropped_failed = len(episodes) - len(kept)
    if not kept:
        raise BadInput(
            f"{raw_dir}: none of the {len(episodes)} episodes succeeded; "
            "nothing to convert (set successful_only = false to keep failed demos)"
        )
    valid_idx = _valid_indices(len(kept), config.valid_fraction, config.seed)
    rate_hz = _command_rate(episodes, config.rate_hz)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_path = out_dir / "dataset.hdf5"
    for stale in out_dir.glob(f"{dataset_path.name}.tmp-*"):  # left by a killed earlier run
        stale.unlink()
    first = episodes[0]
    instructions = sorted({str(e.attrs["instruction"]) for e in kept})
    env_args = {
        "task": str(first.attrs["task"]),
        "variant": str(first.attrs["variant"]),
        "rate_hz": rate_hz,
        "image_size": int(config.image_size),
        "action_contract": "a_k: the command sent at t_k = k/rate_hz, reached at t_{k+1} "
                           "(stages.command)",
        "camera_size": first.env_args.get("camera_size"),
        "cameras": list(CAMERA_OBS_KEYS),
        "camera_obs_keys": dict(CAMERA_OBS_KEYS),
        "robot": first.env_args.get("robot"),
        "instruction": instructions[0],
        "instructions": instructions,
        "raw_rates": first.env_args.get("rates"),
        "sync": SYNC_METHOD,
    }
    samples = 0
    progress(0, len(kept), "convert")
    with schema.DatasetWriter(dataset_path) as writer:
        writer.set_env_args(env_args)
        for i, ep in enumerate(kept):
            obs, actions, times = _sync_episode(ep.path, rate_hz, config.image_size)
            attrs = {
                "task": str(ep.attrs["task"]),
                "instruction": str(ep.attrs["instruction"]),
                "seed": int(ep.attrs["seed"]),
                "success": bool(ep.attrs["success"]),
                "operator": str(ep.attrs["operator"]),
            }
            split = schema.VALID if i in valid_idx else schema.TRAIN
            writer.add_demo(schema.demo_name(i), obs, actions, times, attrs, split=split)
            samples += len(times)
            progress(i + 1, len(kept), f"convert {ep.path.name}")
    info = validate_dataset(dataset_path)

    summary = {
        "dataset": dataset_path.name,  # relative to the artifact directory
        "task": env_args["task"],
        "variant": env_args["variant"],
        "demos": len(episodes),
        "kept": len(kept),
        "dropped_failed": dropped_failed,
        "train": len(info.train_demos),
        "valid": len(info.valid_demos),
        "samples": samples,
        "rate_hz": rate_hz,
        "image_size": int(config.image_size),
        "sync": SYNC_METHOD,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return dataset_path


def _episode_sort_key(p: Path) -> tuple[int, str]:
    suffix = p.stem.rsplit("_", 1)[-1]
    return (int(suffix), p.name) if suffix.isdigit() else (1 << 62, p.name)


def _read_header(path: Path) -> _Episode:
    """The root attrs of a raw episode; BadInput naming the file if it cannot be read."""
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: _py(v) for k, v in f.attrs.items()}
    except OSError as e:
        raise BadInput(f"{path}: not an HDF5 file or truncated ({_one_line(e)})") from None
    if attrs.get("schema") != RAW_SCHEMA:
        raise BadInput(f"{path}: raw schema {attrs.get('schema')!r}, expected {RAW_SCHEMA!r}")
    for key in ("task", "variant", "instruction", "seed", "success", "operator"):
        if key not in attrs:
            raise BadInput(f"{path}: missing attr '{key}'")
    try:
        env_args = json.loads(attrs.get("env_args", "{}"))
    except ValueError:
        raise BadInput(f"{path}: attr env_args is not JSON") from None
    return _Episode(path=path, attrs=attrs, env_args=env_args if isinstance(env_args, dict) else {})


def _check_consistent(episodes: list[_Episode]) -> None:
    for key in ("task", "variant"):
        values = sorted({str(e.attrs[key]) for e in episodes})
        if len(values) > 1:
            raise BadInput(f"raw episodes mix {key}s {values}; convert one {key} at a time")


def _command_rate(episodes: list[_Episode], asked: float | None) -> float:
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


def _valid_indices(n: int, valid_fraction: float, seed: int) -> set[int]:
    """Indices of the valid demos: a seeded permutation; at least one train demo, and at least
    one valid demo when there are two or more and ``valid_fraction > 0``."""
    if n < 2 or valid_fraction <= 0:
        return set()
    n_valid = min(n - 1, max(1, math.floor(valid_fraction * n + 0.5)))
    perm = np.random.default_rng(seed).permutation(n)
    return {int(i) for i in perm[:n_valid]}


def _sync_episode(
    path: Path, rate_hz: float, image_size: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Read one raw episode and resample it on the policy clock: (obs, actions [T, 8], t [T])."""
    try:
        with h5py.File(path, "r") as f:
            return _sync_open_episode(f, rate_hz, image_size)
    except OSError as e:
        raise BadInput(f"{path}: unreadable, truncated or corrupt ({_one_line(e)})") from None
    except (KeyError, ValueError) as e:
        raise BadInput(f"{path}: {_one_line(e)}") from None


def _sync_open_episode(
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


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())
