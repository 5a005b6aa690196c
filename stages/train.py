"""The train stage: dataset.hdf5 -> a policy checkpoint, with the CRAFT VIB curriculum.

    L = L_task + λ(t) · KL,   λ(t) = λ_init · exp(−t / T_decay)    (λ = 0 without a VIB)

One loop for every backbone and variant: the backbone (``policy``: flow | diffusion | act) is
the network's action head with its own loss and sampler (``stages.policy.heads``); a variant
changes the proprioception key, whether the bottleneck is a VIB and whether the images are
blurred by FACTR's curriculum (``stages.policy.variants``). The artifact directory holds

    model.safetensors, config.json   the policy (``stages.policy.load_policy(out_dir)``);
                                     the EMA weights when ``ema`` > 0
    metrics.jsonl                    one JSON object per step: step, loss, task_loss, kl,
                                     lambda, lr, blur_sigma, data_s, compute_s, wall_s
                                     (+ valid_task_loss at checkpoints)
    reliance.jsonl                   the modality-reliance diagnostic at every checkpoint
                                     (``stages.policy.reliance``): step, proprio, images, ...
    summary.json                     final losses, steps, wall time, throughput, data share,
                                     final reliance, parameter count
While training, ``checkpoints/step_<n>/`` (weights, optimizer, sampler RNG) lets
``resume=True`` continue from the last one; it is removed when the run completes.

Under ``torchrun`` (WORLD_SIZE > 1) the run is data-parallel (DDP; gloo on the CPU): every
rank draws the same global batch and noise and trains on its slice; rank 0 writes the files.
``python -m stages.train`` is the entry point for that (see :func:`main`).
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from stages.common.errors import BadInput, StageFailed
from stages.common.progress import ProgressFn, no_progress
from stages.common.schedules import (
    BETA_SCHEDULES,
    BLUR_SCHEDULES,
    blur_sigma,
    vib_weight,
    warmup_cosine_lr,
    warmup_lr,
)
from stages.policy.variants import ACTION_MODES, check_policy, get_variant

LR_SCHEDULES = ("cosine", "constant")
MAX_STEPS = 10_000_000
ENCODERS = ("train", "frozen")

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
    lr_schedule: str = "cosine"  # after the warm-up: cosine (decay to lr_min_ratio·lr) | constant
    lr_min_ratio: float = 0.1  # the cosine decay's final lr / peak lr
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # max global gradient norm
    seed: int = 0
    chunk: int = 16  # H, actions predicted per observation
    # relative: the chunk's joint targets are predicted relative to the last command sent
    # before the observation (stages.sim.command, stages.policy.dataset); absolute: as recorded
    action_mode: str = "relative"
    lambda_init: float = 0.1  # λ(0), the initial KL weight (VIB variants only)
    # > 0: λ(0) is instead calibrated on the first batch so that λ(0)·KL = lambda_calibrate ·
    # L_task there (the KL term matters from step 0 whatever the bottleneck's width); the
    # value used is written to calibration.json and the summary
    lambda_calibrate: float = 0.0
    t_decay: float | None = None  # T_decay [steps]; None: t_decay_fraction · steps
    t_decay_fraction: float = 0.2
    # σ of the fresh VIB's posterior, input-independent (log σ² weights 0): small = the
    # bottleneck starts open, F_c ≈ μ carries the (pretrained) feature; 0: torch's default
    # initialisation (σ ≈ 1, F_c noise from step 0)
    vib_init_sigma: float = 0.1
    bottleneck_dim: int = 64  # width of F_c
    cnn_width: int = 32  # channels of the camera encoders' second stage (W/2, W, 2W, 2W)
    image_feat_dim: int = 128  # features per camera after the spatial-softmax keypoints
    image_shift: int = 4  # random-shift augmentation [px]; 0 turns it off
    checkpoints: int = 10  # periodic checkpoints over the run (every steps/checkpoints)
    ema: float = 0.999  # EMA decay of the weights; 0 = off. On: the artifact's weights
    blur_sigma: float = 5.0  # FACTR blur σ at the start [px at the dataset's image size] (factr)
    blur_schedule: str = "linear"  # σ → 0: constant | linear | cosine | exponential | step
    blur_hold: float = 0.0  # fraction of the run held at blur_sigma before the decay starts
    diffusion_steps: int = 100  # DDPM noise levels K (diffusion backbone)
    beta_schedule: str = "cosine"  # DDPM β schedule: cosine | linear (diffusion backbone)
    sample_steps: int = 10  # Euler (flow) / DDIM (diffusion) steps at inference
    act_kl_weight: float = 10.0  # ACT's CVAE: weight of KL(q(z|chunk) ‖ N(0, I)); 0: no CVAE
    act_latent_dim: int = 32  # ACT's CVAE: width of the latent z
    reliance_windows: int = 64  # windows the modality-reliance diagnostic averages over
    # train: the image encoders learn with the rest (end to end, on images); frozen: the base's
    # encoders stay as pretrained and training reads their cached features (stages.features:
    # inputs "base" and "features"), many times faster on a CPU
    encoder: str = "train"

    def __post_init__(self) -> None:
        check_policy(self.policy)
        get_variant(self.variant)
        for name, allowed in (
            ("lr_schedule", LR_SCHEDULES),
            ("blur_schedule", BLUR_SCHEDULES),
            ("beta_schedule", BETA_SCHEDULES),
            ("action_mode", ACTION_MODES),
            ("encoder", ENCODERS),
        ):
            if getattr(self, name) not in allowed:
                raise BadInput(f"train.{name}: expected one of {', '.join(allowed)}, "
                               f"got {getattr(self, name)!r}")
        ints = {
            "steps": 1,
            "batch_size": 1,
            "warmup_steps": 0,
            "seed": 0,
            "chunk": 1,
            "bottleneck_dim": 1,
            "cnn_width": 16,
            "image_feat_dim": 1,
            "image_shift": 0,
            "checkpoints": 1,
            "diffusion_steps": 1,
            "sample_steps": 1,
            "reliance_windows": 2,
            "act_latent_dim": 1,
        }
        for name, low in ints.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise BadInput(f"train.{name}: expected an integer >= {low}, got {value!r}")
        if self.steps > MAX_STEPS:
            raise BadInput(f"train.steps: expected at most {MAX_STEPS}, got {self.steps}")
        from stages.common.seeds import check_seed

        check_seed("train.seed", self.seed)
        floats = {"lr": False, "weight_decay": True, "grad_clip": False, "lambda_init": True,
                  "blur_sigma": True, "act_kl_weight": True, "lambda_calibrate": True,
                  "t_decay_fraction": False, "vib_init_sigma": True}
        for name, zero_ok in floats.items():
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
                bound = ">= 0" if zero_ok else "> 0"
                raise BadInput(f"train.{name}: expected a number {bound}, got {value!r}")
        for name, top_open in (("lr_min_ratio", False), ("blur_hold", False), ("ema", True)):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not 0 <= value <= 1 or (top_open and value == 1):
                bound = "in [0, 1)" if top_open else "in [0, 1]"
                raise BadInput(f"train.{name}: expected a number {bound}, got {value!r}")
        if self.cnn_width % 16:
            raise BadInput(f"train.cnn_width: expected a multiple of 16 (group norms of 8), "
                           f"got {self.cnn_width}")
        if self.encoder == "frozen" and get_variant(self.variant).blur:
            raise BadInput(f"train.encoder: {self.variant} blurs the images its encoder learns "
                           "from; it needs encoder = 'train'")
        if self.t_decay is not None and (
            not isinstance(self.t_decay, (int, float))
            or isinstance(self.t_decay, bool)
            or not math.isfinite(self.t_decay)
            or self.t_decay <= 0
        ):
            raise BadInput(f"train.t_decay: expected a number of steps > 0, got {self.t_decay!r}")

    @property
    def t_decay_steps(self) -> float:
        if self.t_decay is not None:
            return float(self.t_decay)
        return self.t_decay_fraction * self.steps

    @property
    def checkpoint_every(self) -> int:
        return max(1, math.ceil(self.steps / self.checkpoints))

    def lr_at(self, step: int) -> float:
        if self.lr_schedule == "constant":
            return warmup_lr(step, self.lr, self.warmup_steps)
        return warmup_cosine_lr(step, self.lr, self.warmup_steps, self.steps, self.lr_min_ratio)

    def blur_at(self, step: int) -> float:
        """FACTR's blur σ [px] at ``step`` (0 unless the variant blurs)."""
        if not get_variant(self.variant).blur:
            return 0.0
        return blur_sigma(step, self.steps, self.blur_sigma, self.blur_schedule, self.blur_hold)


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


def run(
    config: TrainConfig,
    inputs: dict,
    out_dir: Path,
    progress: ProgressFn | None = None,
    resume: bool = False,
    threads: int | None = None,
    device: str = "auto",
    embeddings=None,
) -> Path:
    """Train ``config`` on ``inputs["dataset"]`` into ``out_dir``; returns ``out_dir``.

    Runtime switches (not in the cache key): ``resume`` continues from the newest checkpoint in
    ``out_dir``; ``threads`` sets torch's intra-op threads (default: one per core; on a CPU
    shared with other busy processes, 1 can be many times faster); ``device``: auto (CUDA when
    present, else the CPU), cpu, cuda or cuda:N; ``embeddings``: the train split's instruction
    embeddings (N, 384) in sorted-text order, if already computed (skips the language model).
    inputs: "dataset" (a convert artifact) or "datasets" (a list of them, for pretraining);
    optionally "base", a pretrain artifact the network starts from (else from scratch).
    """
    from stages.data.validate import validate_dataset

    infos = [validate_dataset(p) for p in dataset_paths(inputs)]
    info = infos[0] if len(infos) == 1 else infos
    base = inputs.get("base")
    features = inputs.get("features")
    if config.encoder == "frozen" and (base is None or features is None or len(infos) > 1):
        raise BadInput("train.encoder = 'frozen' fine-tunes one dataset from a base's encoder: "
                       "it needs inputs 'base' (a pretrain artifact) and 'features' (its "
                       "features of the dataset, stages.features)")
    if features is not None and config.encoder != "frozen":
        raise BadInput("input 'features' is for train.encoder = 'frozen'")
    from stages.policy import trainer  # torch: imported only when training

    dev = trainer.resolve_device(device)
    with trainer.TorchSettings(threads):
        d = trainer.init_distributed(dev)
        if d.world > 1 and dev.type == "cuda":
            import torch

            dev = torch.device("cuda", d.rank % torch.cuda.device_count())
            torch.cuda.set_device(dev)
        try:
            return _train(config, info, Path(out_dir), progress or no_progress, resume, dev, d,
                          embeddings, base, features)
        finally:
            if d.owns_group:
                import torch.distributed as dist

                dist.destroy_process_group()


def _train(config: TrainConfig, info, out_dir: Path, progress: ProgressFn, resume: bool,
           device, d, embeddings, base=None, features=None) -> Path:
    import torch

    from stages.policy import monitor, trainer
    from stages.policy.checkpoint import restore_latest, save_model, write_json_atomic
    from stages.policy.dataset import gaussian_blur, window_batch

    variant = get_variant(config.variant)
    out_dir.mkdir(parents=True, exist_ok=True)
    # data in memory, network (on device, DDP-wrapped under torchrun), optimizer, generator
    s = trainer.setup(config, variant, info, device, d, embeddings, base, features)
    start, wall_before = 0, 0.0
    if resume:
        start, wall_before = restore_latest(out_dir / CKPT_DIR, s)
    lambda_init = trainer.lambda_init(s, config, variant, out_dir, start, write=d.main)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    t0 = time.perf_counter() - wall_before
    s.net.train()
    logs = (  # rank 0 writes every file
        monitor.MetricsLog(out_dir / "metrics.jsonl", keep_below=start),
        monitor.MetricsLog(out_dir / "reliance.jsonl", keep_below=start + 1 if start else 0),
    ) if d.main else None
    try:
        for step in range(start, config.steps):
            lam = vib_weight(step, lambda_init, config.t_decay_steps) if variant.vib else 0.0
            lr, sigma = config.lr_at(step), config.blur_at(step)
            t_data = time.perf_counter()
            index = torch.randint(len(s.train), (config.batch_size,), generator=s.generator)
            batch = window_batch(
                s.train, index, config.chunk, s.language, config.image_shift, s.generator,
                config.action_mode,
            )
            if sigma > 0:
                batch["images"] = {k: gaussian_blur(v, sigma) for k, v in batch["images"].items()}
            t_compute = time.perf_counter()
            ema_decay = trainer.ema_decay(step, config.ema)
            losses = trainer.optimizer_step(s, batch, lam, lr, config.grad_clip, ema_decay)
            if not all(math.isfinite(v) for v in losses.values()):  # never publish a NaN model
                raise StageFailed(f"train: the loss became non-finite at step {step} (loss "
                                  f"{losses['loss']}); nothing is published")
            sync()
            t_end = time.perf_counter()
            record = {"step": step, **losses, "lambda": lam, "lr": lr, "blur_sigma": sigma,
                      "data_s": t_compute - t_data, "compute_s": t_end - t_compute}
            record["wall_s"] = t_end - t0
            done = step + 1
            at_checkpoint = done % config.checkpoint_every == 0 or done == config.steps
            if logs is not None and at_checkpoint:
                _checkpoint(s, config, logs, record, out_dir / CKPT_DIR, done)
            elif logs is not None:
                logs[0].append(record)
            if at_checkpoint:
                trainer.barrier(d)
            text = f"loss {losses['loss']:.3f} kl {losses['kl']:.3f} λ {lam:.2e}"
            progress(done, config.steps, text + (f" σ {sigma:.1f}px" if variant.blur else ""))
    finally:
        for log in logs or ():
            log.close()

    if d.main:
        save_model(out_dir, s.net, s.language, s.ckpt_config, state=s.ema)
        summary = monitor.summarize(out_dir / "metrics.jsonl", config, s.net, len(s.train),
                                    out_dir / "reliance.jsonl", monitor.open_loop(s, config))
        if variant.vib:
            summary["lambda_init"] = lambda_init
        write_json_atomic(out_dir / "summary.json", summary)
        shutil.rmtree(out_dir / CKPT_DIR, ignore_errors=True)
    trainer.barrier(d)
    return out_dir


def _checkpoint(s, config: TrainConfig, logs, record: dict, root: Path, done: int) -> None:
    """At the checkpoint cadence: validation loss and modality reliance (with the weights the
    checkpoint stores: the EMA when on), both logs flushed, the checkpoint written."""
    from stages.policy import monitor, trainer
    from stages.policy.checkpoint import save_checkpoint

    if s.valid is not None:
        with trainer.swapped_in(s.net, s.ema):
            record["valid_task_loss"] = monitor.valid_loss(s, config)
    logs[1].append({"step": done, **monitor.reliance(s, config)}, flush=True)
    logs[0].append(record, flush=True)
    save_checkpoint(root, done, s, record["wall_s"])


def main(argv: list[str] | None = None) -> int:
    """``[torchrun ...] python -m stages.train DATASET OUT_DIR [--config JSON] [--resume]``.

    Runs the stage outside the cache (for data-parallel training under torchrun, benchmarks
    and tests). --config: a JSON object of TrainConfig fields; --embeddings: an .npy file of
    the instruction embeddings (skips the language model in every process).
    """
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m stages.train")
    p.add_argument("dataset", type=Path)
    p.add_argument("out_dir", type=Path)
    p.add_argument("--config", default="{}", help="JSON object of TrainConfig fields")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="auto")
    p.add_argument("--embeddings", type=Path, default=None, help=".npy (N, 384)")
    a = p.parse_args(argv)
    config = TrainConfig(**json.loads(a.config))
    embeddings = None
    if a.embeddings is not None:
        import numpy as np

        embeddings = np.load(a.embeddings)
    run(config, {"dataset": a.dataset}, a.out_dir, resume=a.resume, threads=a.threads,
        device=a.device, embeddings=embeddings)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
