"""The train stage's edges, apart from its config and loop (:mod:`stages.train`, which
re-exports them): the dataset file(s) of its inputs, the settings a fine-tune takes from its
base, the loggers and the live logs it writes, and the checkpoints it keeps along a run. Cheap to
import (torch and the policy only inside the functions that run)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stages.common.errors import BadInput

DATASET_FILE = "dataset.hdf5"
CKPT_DIR = "checkpoints"
SNAPSHOT_DIR = "snapshots"  # snapshots/step_<n>/: policies along the run (config.snapshots)

# the settings a fine-tune shares with its base (the base's head and encoders learned them):
# ``craft train --base`` takes them from the base (stages.policy.build.init_from_base refuses
# a mismatch)
FROM_BASE = ("action_mode", "action_norm", "chunk", "d_model", "cnn_width", "keypoint_stride",
             "image_feat_dim", "bottleneck_dim", "diffusion_prediction")


def base_settings(base: Path, head: bool = False) -> dict:
    """The ``FROM_BASE`` settings a pretrain (or train) artifact was trained with, from its
    config.json (a field an older base lacks is left out; none without the file: the stage
    then says what the base lacks); BadInput if the file holds no training settings. With
    ``head``, its backbone (``policy``) first: ``craft train --base`` takes it too, where a
    recipe plans a base per backbone."""
    from stages.policy.checkpoint import CONFIG_FILE, training_settings  # torch

    path = Path(base) / CONFIG_FILE
    if not path.is_file():
        return {}
    trained = training_settings(base)
    if trained is None:
        raise BadInput(f"{path}: no training settings to fine-tune from")
    names = ("policy", *FROM_BASE) if head else FROM_BASE
    return {k: trained[k] for k in names if k in trained}


def first_demos(info, n: int):
    """``info`` (a ``DatasetInfo``) with only its first ``n`` training demos (0: all of
    them); BadInput if it has fewer."""
    import dataclasses

    if not n:
        return info
    if n > len(info.train_demos):
        raise BadInput(f"train.max_demos = {n}, but {info.path} has {len(info.train_demos)} "
                       f"training demos")
    return dataclasses.replace(info, train_demos=info.train_demos[:n])


def dataset_path(inputs: dict) -> Path:
    """The dataset file of ``inputs["dataset"]`` (a convert artifact dir, or the file itself)."""
    if "dataset" not in inputs:
        raise BadInput(f"train needs input 'dataset'; got {sorted(inputs)}")
    return _dataset_file(inputs["dataset"])


def _dataset_file(p) -> Path:
    p = Path(p)
    return p / DATASET_FILE if p.is_dir() else p


def dataset_paths(inputs: dict) -> list[Path]:
    """``inputs["dataset"]`` (one) or ``inputs["datasets"]`` (a list: pretraining)."""
    if "datasets" in inputs:
        paths = [_dataset_file(p) for p in inputs["datasets"]]
        if not paths:
            raise BadInput("pretrain needs at least one dataset")
        return paths
    return [dataset_path(inputs)]


LOGGERS = ("jsonl", "tensorboard")


def check_logger(logger: str) -> None:
    """BadInput unless ``logger`` is one of ``LOGGERS`` and its package is installed."""
    if logger not in LOGGERS:
        raise BadInput(f"train: unknown logger {logger!r}; known: {', '.join(LOGGERS)}")
    if logger == "tensorboard":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise BadInput("train: --logger tensorboard needs the tensorboard package: "
                           "pip install 'craft[tensorboard]'")


# the logs a person can watch while training runs (flushed per record); the cache names them
# in the work dir when the stage starts
def live_logs(runtime: Mapping[str, Any]) -> tuple[str, ...]:
    tensorboard = ("tensorboard",) if runtime.get("logger") == "tensorboard" else ()
    return ("metrics.jsonl", "reliance.jsonl", *tensorboard)


def write_checkpoint(s, config, logs, record: dict, root: Path, done: int) -> None:
    """At the checkpoint cadence: validation loss and modality reliance (with the weights the
    checkpoint stores: the EMA when on), both logs flushed, the checkpoint written."""
    from stages.policy import monitor
    from stages.policy.ema import swapped_in
    from stages.policy.train_state import save_checkpoint, save_snapshot

    if s.valid is not None:
        with swapped_in(s.net, s.ema):
            record["valid_task_loss"] = monitor.valid_loss(s, config)
    logs[1].append({"step": done, **monitor.reliance(s, config)}, flush=True)
    logs[0].append(record, flush=True)
    save_checkpoint(root, done, s, record["wall_s"])
    if config.snapshots:
        save_snapshot(root.parent / SNAPSHOT_DIR, done, s)
