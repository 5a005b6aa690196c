"""Another recorder's demos -> craft's HDF5 (what stage ``convert`` does with ``--from``).

``craft convert --from robomimic FILE`` (:func:`import_robomimic`, the layout of
:mod:`stages.data.interop.robomimic`) and ``--from lerobot DIR`` (:func:`import_lerobot`, a
LeRobotDataset v3.0: :mod:`stages.data.interop.lerobot_import`) both plan what they write (:class:`_Plan`:
the kept demos, their splits and instructions, the streams the source lacks) and write it the
same way (:func:`_write_import`). What is imported, and how, is described in
:mod:`stages.convert`; :func:`stages.convert.run` calls these when its input is ``robomimic`` or
``lerobot``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from stages.common.errors import BadInput
from stages.common.files import stale_temps
from stages.common.progress import ProgressFn

IMPORTED_OPERATOR = "imported"


class ImportSettings(Protocol):
    """What an import reads of :class:`stages.convert.ConvertConfig`."""

    @property
    def task(self) -> str | None: ...
    @property
    def instruction(self) -> str | None: ...
    @property
    def obs_map(self) -> tuple[str, ...] | None: ...
    @property
    def rate_hz(self) -> float | None: ...
    @property
    def image_size(self) -> int: ...
    @property
    def successful_only(self) -> bool: ...
    @property
    def valid_fraction(self) -> float: ...
    @property
    def seed(self) -> int: ...


@dataclass(frozen=True)
class _Plan:
    """What an import writes, whatever it imports (a robomimic file, a LeRobot directory)."""

    fmt: str  # the --from name
    path: Path  # the file or directory
    where: str  # its key in the summary: "file" | "dir"
    task: str
    rate_hz: float | None
    camera_size: int | None
    missing: tuple[str, ...]
    obs_keys: dict[str, str]  # craft obs key -> the source's name of it
    source: dict  # env_args["source"] (format and obs_keys added)
    demos: tuple[str, ...]  # the kept demos, in the order they are written
    splits: dict[str, str]  # demo -> train | valid
    instructions: dict[str, str]  # demo -> its instruction
    masks: str  # where the splits come from
    found: int  # demos (episodes) the source holds
    dropped_failed: int
    left_out: int  # in neither of the source's train and valid splits
    contract: str  # env_args["action_contract"]
    unused: tuple[str, ...] = ()  # the source's obs keys no craft key reads (not imported)


def _plan_splits(kept: list[str], given: dict[str, str], config: ImportSettings,
                 path: Path, what: str) -> dict[str, str]:
    """The source's own splits of the kept demos, else convert's seeded split."""
    from stages.data import schema

    if given:
        splits = {d: given[d] for d in kept}
    else:
        valid_idx = schema.valid_indices(len(kept), config.valid_fraction, config.seed)
        splits = {d: schema.VALID if i in valid_idx else schema.TRAIN
                  for i, d in enumerate(kept)}
    if schema.TRAIN not in splits.values():
        raise BadInput(f"{path}: no demo of {what} is left to train on")
    return splits


def import_robomimic(config: ImportSettings, path: Path, out_dir: Path,
                     progress: ProgressFn) -> Path:
    """``path`` (robomimic's layout) -> ``out_dir/dataset.hdf5``; see the module docstring."""
    import h5py

    from stages.data import schema
    from stages.data.interop import robomimic

    obs_map = robomimic.parse_map(config.obs_map)
    source = robomimic.inspect(path, obs_map, config.rate_hz, config.instruction)
    candidates = [d for d in source.demos if d not in source.left_out]
    task = config.task or str(source.env_args.get("task") or source.env_args.get("env_name")
                              or path.stem)
    with h5py.File(path, "r") as f:
        headers = {name: robomimic.read_attrs(f, name) for name in candidates}
        camera_size = robomimic.camera_size(f, source)
    kept = [d for d in candidates if headers[d].get("success", True) or not config.successful_only]
    if not kept:
        raise BadInput(f"{path}: none of the {len(candidates)} demos succeeded (attr "
                       "success); nothing to convert (set successful_only = false)")
    plan = _Plan(
        fmt=robomimic.FORMAT, path=path, where="file", task=task, rate_hz=source.rate_hz,
        camera_size=camera_size, missing=source.missing, obs_keys=dict(source.keys),
        unused=source.unused,
        source={"file": path.name, "env_args": source.env_args,
                "timestamps": "file" if source.has_timestamps else "k / rate_hz"},
        demos=tuple(kept),
        splits=_plan_splits(kept, source.splits, config, path, f"/{schema.MASK}/{schema.TRAIN}"),
        instructions={d: config.instruction or str(headers[d]["instruction"]) for d in kept},
        masks="file" if source.splits else "seeded", found=len(source.demos),
        dropped_failed=len(candidates) - len(kept), left_out=len(source.left_out),
        contract="imported: a_k as the file records it (7 joint targets + gripper), taken as "
                 "the command sent at t_k")

    def demos():
        with h5py.File(path, "r") as f:
            for name in kept:
                demo = robomimic.read_demo(f, source, name, config.image_size)
                yield name, demo, demo.attrs

    return _write_import(config, plan, demos(), out_dir, progress)


def import_lerobot(config: ImportSettings, root: Path, out_dir: Path,
                    progress: ProgressFn) -> Path:
    """``root`` (a LeRobotDataset v3.0 directory) -> ``out_dir/dataset.hdf5``; see
    :mod:`stages.data.interop.lerobot_import`."""
    from stages.data import schema
    from stages.data.interop import lerobot_import, lerobot_read, robomimic

    obs_map = robomimic.parse_map(config.obs_map, "FEATURE", "the dataset's feature")
    source = lerobot_import.inspect(root, obs_map, config.rate_hz, config.instruction)
    candidates = [e for e in source.episodes if e.demo not in source.left_out]
    kept = [e for e in candidates if e.attrs.get("success", True) or not config.successful_only]
    if not kept:
        raise BadInput(f"{root}: none of the {len(candidates)} episodes succeeded (craft/success)"
                       "; nothing to convert (set successful_only = false)")
    names = [e.demo for e in kept]
    task = config.task or str(kept[0].attrs.get("task") or root.name)
    info = source.info
    plan = _Plan(
        fmt=lerobot_import.FORMAT, path=root, where="dir", task=task, rate_hz=source.rate_hz,
        camera_size=source.camera_size, missing=source.missing, obs_keys=dict(source.keys),
        source={"dir": root.name, "codebase_version": info.get("codebase_version"),
                "robot_type": info.get("robot_type"), "fps": info.get("fps"),
                "episodes": [e.index for e in kept],
                "timestamps": "timestamp column" if source.has_timestamps else "k / fps"},
        demos=tuple(names),
        splits=_plan_splits(names, source.splits, config, root, "the train split"),
        instructions={e.demo: config.instruction or str(e.task) for e in kept},
        masks=source.masks, found=len(source.episodes),
        dropped_failed=len(candidates) - len(kept), left_out=len(source.left_out),
        contract="imported: a_k as the dataset's action records it (7 joint targets + "
                 "gripper), taken as the command sent at t_k")
    cameras = [source.keys[k] for k in schema.cameras(source.missing)]

    def demos():
        by_index = {e.index: e for e in kept}
        for episode in lerobot_read.iter_lerobot_episodes(
                source.meta, episodes=[e.index for e in kept], video_keys=cameras):
            header = by_index[episode.index]
            yield header.demo, lerobot_import.read_demo(episode, source, config.image_size), \
                header.attrs

    return _write_import(config, plan, demos(), out_dir, progress)


def _write_import(config: ImportSettings, plan: _Plan, demos, out_dir: Path,
                  progress: ProgressFn) -> Path:
    """Write the demos of an import (``demos``: (name, Demo, its own attrs) in ``plan.demos``
    order), validate the file, write summary.json."""
    from stages.data import schema
    from stages.data.validate import validate_dataset
    from stages.data.writer import DatasetWriter

    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_path = out_dir / schema.DATASET_FILE
    for stale in stale_temps(dataset_path):  # left by a killed earlier run
        stale.unlink()
    instructions = sorted(set(plan.instructions.values()))
    env_args = {
        "task": plan.task,
        "rate_hz": plan.rate_hz,
        "image_size": int(config.image_size),
        "camera_size": plan.camera_size,
        "cameras": list(schema.cameras(plan.missing)),
        "instruction": instructions[0],
        "instructions": instructions,
        "action_contract": plan.contract,
        "missing_streams": list(plan.missing),
        "source": {"format": plan.fmt, "obs_keys": dict(plan.obs_keys), **plan.source},
    }
    samples = 0
    progress(0, len(plan.demos), "convert")
    with DatasetWriter(dataset_path, plan.missing) as writer:
        writer.set_env_args(env_args)
        for i, (name, demo, own) in enumerate(demos):
            attrs = {
                "task": plan.task,
                "instruction": plan.instructions[name],
                "seed": own.get("seed", i),
                "success": own.get("success", True),
                "operator": own.get("operator", IMPORTED_OPERATOR),
            }
            writer.add_demo(name, demo.obs, demo.actions, demo.times, attrs,
                            split=plan.splits[name], rewards=demo.rewards, dones=demo.dones)
            samples += len(demo.times)
            progress(i + 1, len(plan.demos), f"convert {name}")
    info = validate_dataset(dataset_path)
    summary = {
        "dataset": dataset_path.name,
        "source": plan.fmt,
        plan.where: str(plan.path),
        "task": plan.task,
        "demos": plan.found,
        "kept": len(plan.demos),
        "dropped_failed": plan.dropped_failed,
        "left_out": plan.left_out,  # in neither of the source's train and valid splits
        "train": len(info.train_demos),
        "valid": len(info.valid_demos),
        "masks": plan.masks,
        "samples": samples,
        "rate_hz": plan.rate_hz,
        "image_size": int(config.image_size),
        "obs_keys": dict(plan.obs_keys),
        "missing_streams": list(info.missing_streams),
        # the source's observations that no craft key reads: not imported (--map names them)
        "obs_left_out": list(plan.unused),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return dataset_path
