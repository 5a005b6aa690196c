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

Or, with the input ``robomimic`` (a file of robomimic's layout, another recorder's demos:
:mod:`stages.data.interop.robomimic`; ``craft convert --from robomimic FILE``): its demos are imported
as they are — actions and low-dim obs exactly, under craft's key names (``obs_map``), images
resized to ``image_size``, timestamps the file's or ``k / rate_hz``, the file's train/valid
masks if it has them (else the seeded split), the streams it lacks named in
``missing_streams``. The artifact is a convert artifact like any other.

Or, with the input ``lerobot`` (a LeRobotDataset v3.0 directory: a craft export or anyone's,
:mod:`stages.data.interop.lerobot_import`; ``craft convert --from lerobot DIR``): its episodes are
imported the same way — features mapped to craft's keys (the exporter's mapping, or
``obs_map``), actions and low-dim values exactly, frames decoded and resized, each episode's
task its instruction, the rate its ``fps``, the timestamps its ``timestamp`` column, the
splits of its ``craft/split`` column or ``info.json`` (else the seeded split), a craft
export's demo names and attrs restored.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from stages.common.errors import BadInput
from stages.common.files import stale_temps
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import check, setting
from stages.common.stage import Stage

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
    """What determines the dataset (all of it is in the cache key)."""

    rate_hz: float | None = setting(
        None, "Policy rate: the demos' command rate (the default), the only rate the action "
        "contract allows (another one is refused, naming the demos' rate).", low=0.1, high=500,
        # = stages.data.schema's MIN_RATE_HZ, MAX_RATE_HZ (a test holds them equal; schema
        # is imported when the stage runs)
        unit="Hz", name="rate")
    image_size: int = setting(96, "Side of the square dataset images.", low=8, high=1024,
                              unit="px")
    successful_only: bool = setting(True, "Drop the episodes whose operator failed.")
    valid_fraction: float = setting(0.1, "Share of the kept demos in the valid mask.", low=0,
                                    below=1)
    seed: int = setting(0, "Seed of the train/valid permutation.", low=0)
    # an import's (input "robomimic" or "lerobot"), refused for a collect artifact
    obs_map: tuple[str, ...] | None = setting(
        None, "Import: KEY=OBSKEY pairs, the file's obs key (a LeRobot directory's feature) of "
        "a craft obs key (a key without a pair keeps its own name; of a LeRobot directory, "
        "the exporter's feature).")
    instruction: str | None = setting(
        None, "Import: every demo's instruction (default: each demo's own 'instruction' attr, "
        "a LeRobot episode's task; needed when the demos carry none).")
    task: str | None = setting(
        None, "Import: the task name recorded (default: the file's env_args task or "
        "env_name; a craft export's craft/task, else the directory's name).")

    def __post_init__(self) -> None:
        check(self, "convert")
        if self.obs_map is not None:  # one canonical form: sorted, identities dropped
            pairs: dict[str, str] = {}
            for item in self.obs_map:
                key, sep, value = item.partition("=")
                if not sep or not key.strip() or not value.strip():
                    raise BadInput(f"convert.obs_map: {item!r} is not KEY=OBSKEY")
                key, value = key.strip(), value.strip()
                if pairs.get(key, value) != value:
                    raise BadInput(f"convert.obs_map maps {key} twice ({pairs[key]!r}, "
                                   f"{value!r})")
                pairs[key] = value
            canon = tuple(f"{k}={v}" for k, v in sorted(pairs.items()) if k != v)
            object.__setattr__(self, "obs_map", canon or None)

    @property
    def imports(self) -> bool:
        """Whether a field only an imported file takes is set."""
        return any(v is not None for v in (self.obs_map, self.instruction, self.task))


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
    from stages.data import raw, schema  # h5py, numpy: imported when the stage runs
    from stages.data.validate import validate_dataset
    from stages.data.writer import DatasetWriter

    progress = progress or no_progress
    if IMPORT_INPUT in inputs:
        from stages.data.interop.importing import import_robomimic

        return import_robomimic(config, Path(inputs[IMPORT_INPUT]), Path(out_dir), progress)
    if LEROBOT_INPUT in inputs:
        from stages.data.interop.importing import import_lerobot

        return import_lerobot(config, Path(inputs[LEROBOT_INPUT]), Path(out_dir), progress)
    if "raw" not in inputs:
        raise BadInput(f"convert needs an input 'raw' (or '{IMPORT_INPUT}', '{LEROBOT_INPUT}'), "
                       f"got {sorted(inputs)}")
    if config.imports:
        raise BadInput("convert.obs_map, instruction and task are for an import (craft convert "
                       "--from robomimic FILE, --from lerobot DIR), not a collect artifact")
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
    valid_idx = schema.valid_indices(len(kept), config.valid_fraction, config.seed)
    rate_hz = raw.command_rate(episodes, config.rate_hz)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_path = out_dir / schema.DATASET_FILE
    for stale in stale_temps(dataset_path):  # left by a killed earlier run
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
        # robomimic's EnvUtils reads these three (type gym): the env the demos came from, as
        # gymnasium.make(env_name, **env_kwargs) builds it (stages.gym_env)
        "type": schema.GYM_ENV_TYPE,
        "env_name": schema.env_id(str(first.attrs["task"])),
        "env_kwargs": {"variant": str(first.attrs["variant"]),
                       "camera_size": first.env_args.get("camera_size"), "rate_hz": rate_hz},
    }
    samples = 0
    progress(0, len(kept), "episodes")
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
            progress(i + 1, len(kept), ep.path.name)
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


STAGE = Stage("convert", ConvertConfig, run, inputs=("raw",))

IMPORT_INPUT = "robomimic"  # the input name of an imported file (stages.data.interop.robomimic)
LEROBOT_INPUT = "lerobot"  # of an imported LeRobot directory (stages.data.interop.lerobot_import)


def _episode_sort_key(p: Path) -> tuple[int, str]:
    suffix = p.stem.rsplit("_", 1)[-1]
    return (int(suffix), p.name) if suffix.isdigit() else (1 << 62, p.name)
