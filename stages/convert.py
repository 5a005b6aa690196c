"""Stage ``convert``: raw multi-rate episodes -> one dataset.hdf5 on the policy clock.

For each raw episode (``episodes/episode_*.h5``, format in docs/ARCHITECTURE.md):

- the policy clock is the episode's command stream: ``t_k = k / rate_hz``, the instants the
  leader's joints were sent to the follower (the action contract, :mod:`stages.sim.command`), up to
  the follower stream's last sample;
- ``actions[k]`` = the command a_k sent at t_k (leader joints (7), finger command (1)), exactly
  as the follower executed it, so replaying them reproduces the demonstration;
- joint signals (follower q, dq, tau, tau_ext, gripper_qpos, eef_pos, the privileged object
  pose) are read at ``t_k`` (sampled there; linear interpolation between samples otherwise);
  camera frames take the last frame at or before ``t_k`` (never a future frame); frames are
  area-resized to ``image_size``; timestamps are ``t_k`` (seconds since episode start);
- failed episodes are dropped unless ``successful_only=False``; demos are split into train and
  valid by a seeded permutation.

The result is written with :class:`stages.data.writer.DatasetWriter` and checked by
:func:`stages.data.validate.validate_dataset` before the stage returns.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.errors import BadInput
from stages.common.progress import ProgressFn, no_progress
from stages.data import raw, schema
from stages.data.validate import validate_dataset
from stages.data.writer import DatasetWriter

SYNC_METHOD = {
    "clock": "t_k = k/rate_hz: the command stream's instants, up to the follower's last sample",
    "actions": "a_k = the command sent to the follower at t_k (leader joints, finger command); "
    "reached at t_{k+1} along the cubic Hermite reference (stages.sim.command)",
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

    episodes = [raw.read_header(p) for p in files]
    raw.check_consistent(episodes)
    kept = [e for e in episodes if e.attrs["success"] or not config.successful_only]
    dropped_failed = len(episodes) - len(kept)
    if not kept:
        raise BadInput(
            f"{raw_dir}: none of the {len(episodes)} episodes succeeded; "
            "nothing to convert (set successful_only = false to keep failed demos)"
        )
    valid_idx = _valid_indices(len(kept), config.valid_fraction, config.seed)
    rate_hz = raw.command_rate(episodes, config.rate_hz)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_path = out_dir / schema.DATASET_FILE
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
                           "(stages.sim.command)",
        "camera_size": first.env_args.get("camera_size"),
        "cameras": list(raw.CAMERA_OBS_KEYS),
        "camera_obs_keys": dict(raw.CAMERA_OBS_KEYS),
        "robot": first.env_args.get("robot"),
        "instruction": instructions[0],
        "instructions": instructions,
        "raw_rates": first.env_args.get("rates"),
        "sync": SYNC_METHOD,
    }
    samples = 0
    progress(0, len(kept), "convert")
    with DatasetWriter(dataset_path) as writer:
        writer.set_env_args(env_args)
        for i, ep in enumerate(kept):
            obs, actions, times = raw.read_synced(ep.path, rate_hz, config.image_size)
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


def _valid_indices(n: int, valid_fraction: float, seed: int) -> set[int]:
    """Indices of the valid demos: a seeded permutation; at least one train demo, and at least
    one valid demo when there are two or more and ``valid_fraction > 0``."""
    if n < 2 or valid_fraction <= 0:
        return set()
    n_valid = min(n - 1, max(1, math.floor(valid_fraction * n + 0.5)))
    perm = np.random.default_rng(seed).permutation(n)
    return {int(i) for i in perm[:n_valid]}
