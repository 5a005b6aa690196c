"""The train stage: dataset.hdf5 -> a policy checkpoint, with the CRAFT VIB curriculum.

    L = L_task + λ(t) · KL,   λ(t) = λ_init · exp(−t / T_decay)    (λ = 0 without a VIB)

One loop for every variant; a variant only changes the network's proprioception key and
whether the bottleneck is a VIB (``stages.policy.variants``). The artifact directory holds

    model.safetensors, config.json   the policy (``stages.policy.load_policy(out_dir)``)
    metrics.jsonl                    one JSON object per step: step, loss, task_loss, kl,
                                     lambda, lr, wall_s (+ valid_task_loss at checkpoints)
    summary.json                     final losses, steps, wall time, parameter count
While training, ``checkpoints/step_<n>/`` (weights, optimizer, sampler RNG) lets
``resume=True`` continue from the last one; it is removed when the run completes.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from stages.errors import BadInput
from stages.policy.variants import check_policy, get_variant
from stages.progress import ProgressFn, no_progress
from stages.schedules import vib_weight, warmup_lr

DATASET_FILE = "dataset.hdf5"
CKPT_DIR = "checkpoints"


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines the trained weights (all of it is in the cache key)."""

    policy: str = "flow"  # backbone: see stages.policy.POLICIES
    variant: str = "craft"  # see stages.policy.VARIANTS
    steps: int = 2000  # optimizer steps
    batch_size: int = 32
    lr: float = 3e-4  # AdamW peak learning rate, after a linear warm-up
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max global gradient norm
    seed: int = 0
    chunk: int = 16  # H, actions predicted per observation
    lambda_init: float = 0.1  # λ(0), the initial KL weight (VIB variants only)
    t_decay: float | None = None  # T_decay [steps]; None: steps / 5
    bottleneck_dim: int = 64  # width of F_c
    image_shift: int = 4  # random-shift augmentation [px]; 0 turns it off
    checkpoints: int = 10  # periodic checkpoints over the run (every steps/checkpoints)

    def __post_init__(self) -> None:
        check_policy(self.policy)
        get_variant(self.variant)
        ints = {
            "steps": 1,
            "batch_size": 1,
            "warmup_steps": 0,
            "seed": 0,
            "chunk": 1,
            "bottleneck_dim": 1,
            "image_shift": 0,
            "checkpoints": 1,
        }
        for name, low in ints.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise BadInput(f"train.{name}: expected an integer >= {low}, got {value!r}")
        floats = {"lr": False, "weight_decay": True, "grad_clip": False, "lambda_init": True}
        for name, zero_ok in floats.items():
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
                bound = ">= 0" if zero_ok else "> 0"
                raise BadInput(f"train.{name}: expected a number {bound}, got {value!r}")
        if self.t_decay is not None and (
            not isinstance(self.t_decay, (int, float))
            or isinstance(self.t_decay, bool)
            or not math.isfinite(self.t_decay)
            or self.t_decay <= 0
        ):
            raise BadInput(f"train.t_decay: expected a number of steps > 0, got {self.t_decay!r}")

    @property
    def t_decay_steps(self) -> float:
        return float(self.t_decay) if self.t_decay is not None else self.steps / 5

    @property
    def checkpoint_every(self) -> int:
        return max(1, math.ceil(self.steps / self.checkpoints))


def dataset_path(inputs: dict) -> Path:
    """The dataset file of ``inputs["dataset"]`` (a convert artifact dir, or the file itself)."""
    if "dataset" not in inputs:
        raise BadInput(f"train needs input 'dataset'; got {sorted(inputs)}")
    p = Path(inputs["dataset"])
    return p / DATASET_FILE if p.is_dir() else p


def run(
    config: TrainConfig,
    inputs: dict,
    out_dir: Path,
    progress: ProgressFn | None = None,
    resume: bool = False,
    threads: int | None = None,
) -> Path:
    """Train ``config`` on ``inputs["dataset"]`` into ``out_dir``; returns ``out_dir``.

    Runtime switches (not in the cache key): ``resume`` continues from the newest checkpoint in
    ``out_dir``; ``threads`` sets torch's intra-op threads (default: one per core; on a CPU
    shared with other busy processes, 1 can be many times faster).
    """
    from stages.data.schema import validate_dataset

    info = validate_dataset(dataset_path(inputs))
    from stages.policy.trainer import TorchSettings  # torch: imported only when training

    with TorchSettings(threads):
        return _train(config, info, Path(out_dir), progress or no_progress, resume)


def _train(config: TrainConfig, info, out_dir: Path, progress: ProgressFn, resume: bool) -> Path:
    import torch

    from stages.policy import trainer
    from stages.policy.checkpoint import save_model
    from stages.policy.dataset import window_batch

    variant = get_variant(config.variant)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = trainer.setup(config, variant, info)  # data in memory, network, optimizer, generator
    start, wall_before = 0, 0.0
    if resume:
        start, wall_before = trainer.restore_latest(out_dir / CKPT_DIR, s)
    t0 = time.perf_counter() - wall_before
    s.net.train()
    with trainer.MetricsLog(out_dir / "metrics.jsonl", keep_below=start) as metrics:
        for step in range(start, config.steps):
            lam = vib_weight(step, config.lambda_init, config.t_decay_steps) if variant.vib else 0.0
            lr = warmup_lr(step, config.lr, config.warmup_steps)
            index = torch.randint(len(s.train), (config.batch_size,), generator=s.generator)
            batch = window_batch(
                s.train, index, config.chunk, s.language, config.image_shift, s.generator
            )
            losses = trainer.optimizer_step(s, batch, lam, lr, config.grad_clip)
            record = {"step": step, **losses, "lambda": lam, "lr": lr}
            record["wall_s"] = time.perf_counter() - t0
            done = step + 1
            if done % config.checkpoint_every == 0 or done == config.steps:
                if s.valid is not None:
                    record["valid_task_loss"] = trainer.valid_loss(s, config)
                metrics.append(record, flush=True)
                trainer.save_checkpoint(out_dir / CKPT_DIR, done, s, record["wall_s"])
            else:
                metrics.append(record)
            progress(
                done, config.steps, f"loss {losses['loss']:.3f} kl {losses['kl']:.3f} λ {lam:.2e}"
            )

    save_model(out_dir, s.net, s.language, s.ckpt_config)
    summary = trainer.summarize(out_dir / "metrics.jsonl", config, s.net, len(s.train))
    trainer.write_json(out_dir / "summary.json", summary)
    shutil.rmtree(out_dir / CKPT_DIR, ignore_errors=True)
    return out_dir
