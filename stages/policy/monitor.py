"""What the training loop measures and records: ``metrics.jsonl`` / ``reliance.jsonl``
(:class:`MetricsLog`, mirrored to TensorBoard by :class:`TensorBoardLog` when asked), the
validation loss and the modality reliance at each checkpoint, and
``summary.json`` (:func:`summarize`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from stages.common.files import write_text_atomic
from stages.data.validate import validate_dataset
from stages.policy.checkpoint import load_model
from stages.policy.config import PolicyTrainingConfig
from stages.policy.dataset import Demos, load_demos, to_absolute, window_batch
from stages.policy.ema import swapped_in
from stages.policy.model import PolicyNet
from stages.policy.reliance import modality_reliance
from stages.policy.trainer import Setup, to_device

VALID_WINDOWS = 256  # fixed validation windows scored at each checkpoint


class MetricsLog:
    """``metrics.jsonl``: keeps the records with step < keep_below (0 = start afresh), appends;
    each record is on disk (flushed) as soon as it is logged, so the file can be watched."""

    def __init__(self, path: Path, keep_below: int = 0, mirror=None):
        self._mirror = mirror  # called with each record (TensorBoardLog.scalars), or None
        kept: list[str] = []
        if keep_below > 0 and path.exists():
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line)["step"] < keep_below:
                        kept.append(line)
                except (ValueError, KeyError, TypeError):  # a line cut by a kill
                    break
        write_text_atomic(path, "".join(line + "\n" for line in kept))
        self._file = path.open("a", buffering=1)  # line-buffered: a watcher sees each record

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def append(self, record: dict, flush: bool = False) -> None:
        self._file.write(json.dumps(record) + "\n")
        if flush:
            self._file.flush()
        if self._mirror is not None:
            self._mirror(record, flush)

    def close(self) -> None:
        self._file.close()


TENSORBOARD_DIR = "tensorboard"  # in the train artifact, with --logger tensorboard


class TensorBoardLog:
    """The same scalars as the jsonl logs, as TensorBoard events under ``log_dir`` (one tag per
    numeric key at the record's ``step``; ``prefix`` for the reliance log). ``purge_step``: a
    resumed run drops the events at or after the step it restarts from, as the jsonl logs do."""

    def __init__(self, log_dir: Path, purge_step: int = 0):
        from torch.utils.tensorboard import SummaryWriter  # needs the tensorboard package

        self._writer = SummaryWriter(str(log_dir), purge_step=purge_step or None)

    def scalars(self, prefix: str = "", step_offset: int = 0):
        """A :class:`MetricsLog` mirror writing each record's numbers under ``prefix``, at the
        record's step + ``step_offset``."""
        def write(record: dict, flush: bool) -> None:
            step = int(record["step"]) + step_offset
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)) and not isinstance(
                        value, bool):
                    self._writer.add_scalar(prefix + key, value, step)
            if flush:
                self._writer.flush()
        return write

    def close(self) -> None:
        self._writer.close()


@torch.no_grad()
def valid_loss(s: Setup, config: PolicyTrainingConfig) -> float:
    """Task loss on fixed validation windows, fixed noise (comparable across checkpoints)."""
    net, valid, language = s.net, s.valid, s.language
    assert valid is not None
    generator = torch.Generator().manual_seed(config.seed + 1)
    n = min(VALID_WINDOWS, len(valid))
    index = torch.from_numpy(np.linspace(0, len(valid) - 1, n).round().astype(np.int64))
    was_training = net.training
    net.eval()
    total = 0.0
    for chunk in index.split(64):
        batch = to_device(window_batch(valid, chunk, config.chunk, language,
                                       action_mode=config.action_mode,
                                       obs_steps=config.obs_steps), s.device)
        task, _ = net.loss(batch, generator)
        total += task.item() * len(chunk)
    net.train(was_training)
    return total / n


def reliance(s: Setup, config: PolicyTrainingConfig) -> dict:
    """The modality-reliance diagnostic (``stages.policy.reliance``) on the validation windows
    (the train split's if there is none), with the weights the checkpoint stores."""

    demos = s.valid if s.valid is not None else s.train
    with swapped_in(s.net, s.ema) as net:
        r = modality_reliance(net, demos, s.language, config.chunk, config.reliance_windows,
                              seed=config.seed + 2)
    return {**r, "split": "valid" if s.valid is not None else "train"}


OPEN_LOOP_STEPS = 8  # chunk steps scored open loop: evaluation executes 8 per prediction


def open_loop(s: Setup, config: PolicyTrainingConfig, windows: int = 64) -> dict:
    """:func:`open_loop_scores` of the trained network (the weights the artifact stores) on
    the validation demos (the train split's if there is none)."""
    demos = s.valid if s.valid is not None else s.train
    with swapped_in(s.net, s.ema) as net:
        scores = open_loop_scores(net, demos, s.language, config.chunk, config.action_mode,
                                  config.seed + 3, windows)
    return {**scores, "open_loop_split": "valid" if s.valid is not None else "train"}


@torch.no_grad()
def open_loop_scores(net: PolicyNet, demos: Demos, language: torch.Tensor, chunk: int,
                     action_mode: str, seed: int = 0, windows: int = 64) -> dict:
    """The policy's joint targets against the demonstrator's, open loop, on ``windows`` fixed
    windows of ``demos``. Error of a window: the mean over the first ``OPEN_LOOP_STEPS`` chunk
    steps of the largest joint error [rad]; ``hold_error_rad`` scores holding the last command
    a_{k-1} (sending it again), the baseline a policy must beat to be moving the arm the right
    way."""
    n = min(windows, len(demos))
    index = torch.from_numpy(np.linspace(0, len(demos) - 1, n).round().astype(np.int64))
    batch = window_batch(demos, index, chunk, language,  # absolute targets
                         obs_steps=net.cfg.obs_steps)
    k = min(OPEN_LOOP_STEPS, chunk)
    truth, mask = batch["actions"][:, :k, :7].numpy(), batch["mask"][:, :k].numpy()
    q = demos.anchor[index.numpy()][:, None, :]  # (n, 1, 7) a_{k-1}
    was_training = net.training
    net.eval()
    dev = net.device
    pred = net.sample({c: v.to(dev) for c, v in batch["images"].items()},
                      batch["language"].to(dev), batch["proprio"].to(dev),
                      torch.Generator().manual_seed(seed))[:, :k].cpu().numpy()
    net.train(was_training)
    if action_mode != "absolute":  # as the executor turns them into joint targets
        joints = demos.joint_pos[index.numpy()]
        pred = np.stack([to_absolute(p, action_mode, a, j)[:, :7]
                         for p, a, j in zip(pred, q[:, 0], joints)])
    pred = pred[..., :7]

    def score(guess: np.ndarray) -> float:
        per_step = np.abs(guess - truth).max(axis=2)  # (n, k) largest joint error
        return float((per_step * mask).sum() / max(mask.sum(), 1))

    return {"open_loop_error_rad": score(pred),
            "hold_error_rad": score(np.broadcast_to(q, pred.shape)), "open_loop_windows": n}


def rescore(checkpoint: Path, dataset: Path, windows: int = 64) -> dict:
    """:func:`open_loop_scores` of a saved policy on a dataset's validation demos (the train
    split's if it has none), e.g. for checkpoints trained before the summary carried them."""

    net, embeddings, config = load_model(checkpoint)
    path = Path(dataset)
    info = validate_dataset(path / "dataset.hdf5" if path.is_dir() else path)
    names = info.valid_demos or info.train_demos
    demos = load_demos(info.path, names, net.cfg.proprio_key, tuple(config["instructions"]))
    train = config.get("train", {})
    mode = config.get("meta", {}).get("action_mode", "absolute")
    scores = open_loop_scores(net, demos, embeddings, int(train.get("chunk", net.cfg.horizon)),
                              mode, int(train.get("seed", 0)) + 3, windows)
    return {**scores, "open_loop_split": "valid" if info.valid_demos else "train"}


def summarize(
    metrics_path: Path, config: PolicyTrainingConfig, net: PolicyNet, num_samples: int, reliance_path: Path,
    open_loop_scores: dict | None = None,
) -> dict:
    """summary.json: means over the last min(50, steps) steps, wall time, size of the model,
    and the open-loop scores (:func:`open_loop`) when given."""
    records = [json.loads(line) for line in metrics_path.read_text().splitlines()]
    tail = records[-min(50, len(records)) :]
    wall_s = records[-1]["wall_s"]
    valid = [r["valid_task_loss"] for r in records if "valid_task_loss" in r]

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in tail]))

    data_s = float(sum(r.get("data_s", 0.0) for r in records))
    compute_s = float(sum(r.get("compute_s", 0.0) for r in records))
    rel = [json.loads(line) for line in reliance_path.read_text().splitlines()]

    return {
        "policy": config.policy,
        "variant": config.variant,
        "steps": config.steps,
        "final_window": len(tail),
        "final_loss": mean("loss"),
        "final_task_loss": mean("task_loss"),
        "final_kl": mean("kl"),
        "final_lambda": records[-1]["lambda"],
        "valid_task_loss": valid[-1] if valid else None,
        "wall_s": wall_s,
        "samples_per_s": config.steps * config.batch_size / max(wall_s, 1e-9),
        "data_s": data_s,  # batch assembly: windows, random shift, FACTR blur
        "compute_s": compute_s,  # noise draws, host->device, forward, backward, AdamW (+ EMA)
        "data_share": data_s / max(data_s + compute_s, 1e-12),
        "reliance_proprio": rel[-1]["proprio"] if rel else None,
        "reliance_images": rel[-1]["images"] if rel else None,
        "reliance_file": "reliance.jsonl",
        "ema": config.ema,
        "params": sum(p.numel() for p in net.parameters()),
        "train_samples": num_samples,
        **(open_loop_scores or {}),
    }


if __name__ == "__main__":  # python -m stages.policy.monitor CHECKPOINT DATASET
    import sys

    print(json.dumps(rescore(Path(sys.argv[1]), Path(sys.argv[2]))))
