"""The train stage: dataset.hdf5 -> a policy checkpoint, with the CRAFT VIB curriculum.

    L = L_task + λ(t) · KL,   λ(t) = λ_init · exp(−t / T_decay)    (λ = 0 without a VIB)

One loop for every backbone and variant: the backbone (``policy``: flow | diffusion | act) is
the network's action head with its own loss and sampler (``stages.policy.heads``); a variant
changes the proprioception key, whether the bottleneck is a VIB and whether the images are
blurred by FACTR's curriculum (``stages.policy.variants``). The artifact directory holds

    model.safetensors, config.json   the policy (``stages.policy.checkpoint.load_policy(out_dir)``);
                                     the EMA weights when ``ema`` > 0
    metrics.jsonl                    one JSON object per step: step, loss, task_loss, kl,
                                     lambda, lr, blur_sigma, data_s, compute_s, wall_s
                                     (+ valid_task_loss at checkpoints)
    reliance.jsonl                   the modality-reliance diagnostic at every checkpoint
                                     (``stages.policy.reliance``): step, proprio, images, ...
    summary.json                     final losses, steps, wall time, throughput, data share,
                                     final reliance, parameter count
    snapshots/step_<n>/              with ``snapshots``: the policy at each periodic
                                     checkpoint (EMA weights), for a learning curve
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
from typing import ClassVar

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
from stages.common.settings import MAX_SEED, check, setting
from stages.policy.variants import (
    ACTION_MODES,
    ACTION_NORMS,
    check_policy,
    check_streams,
    get_variant,
)
from stages.train_io import (  # noqa: F401  (re-exported: the stage's inputs and logs)
    CKPT_DIR,
    DATASET_FILE,
    FROM_BASE,
    LOGGERS,
    SNAPSHOT_DIR,
    base_settings,
    check_logger,
    dataset_path,
    dataset_paths,
    first_demos,
    live_logs,
    write_checkpoint,
)

LR_SCHEDULES = ("cosine", "constant")
ENCODERS = ("train", "frozen")
KEYPOINT_STRIDES = (8, 16)  # stages.policy.encoders.ConvEncoder's total stride



@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines the trained weights (all of it is in the cache key)."""

    STAGE: ClassVar[str] = "train"  # what messages call it
    policy: str = setting(
        "flow", "Backbone: flow (pi0-style flow matching, Euler sampling) | diffusion (RDT-style "
        "diffusion transformer, DDPM/DDIM) | act (ACT-style chunking decoder, L1).",
        choices=check_policy)
    variant: str = setting(
        "craft", "craft (VIB + torque: the paper's) | craft-q (VIB + torque + joint positions, "
        "for absolute actions) | base (joint positions) | vib (VIB + positions) | force "
        "(torque, no VIB) | factr (torque token, images blurred by a decaying Gaussian "
        "curriculum) | privileged (base + the object's true pose: an upper bound) | "
        "privileged-force (privileged + torque: the upper bound with force).",
        choices=get_variant)
    steps: int = setting(2000, "Optimizer steps.", low=1, high=10_000_000)
    batch_size: int = setting(32, low=1)
    lr: float = setting(3e-4, "AdamW peak learning rate, after a linear warm-up.", above=0)
    warmup_steps: int = setting(50, low=0)
    lr_schedule: str = setting("cosine", "After the warm-up: cosine (decay to lr_min_ratio * "
                               "lr) | constant.", choices=LR_SCHEDULES)
    lr_min_ratio: float = setting(0.1, "The cosine decay's final lr / peak lr.", low=0, high=1)
    weight_decay: float = setting(1e-4, low=0)
    grad_clip: float = setting(1.0, "Max global gradient norm.", above=0)
    seed: int = setting(0, "Training seed.", low=0, high=MAX_SEED)
    chunk: int = setting(16, "H, actions predicted per observation.", low=1)
    action_mode: str = setting(
        "ee", "What a chunk is written in (stages.policy.actions): relative: joint "
        "targets minus the last command sent before the observation | measured: minus the "
        "joints measured at it | absolute: as recorded | ee: the tool poses the commands "
        "place the tcp at, in the measured tool frame, turned into joint targets by IK at "
        "execution.", choices=ACTION_MODES)
    action_norm: str = setting(
        "per_offset", "Action normalisation: pooled (one mean/std per action dimension over the "
        "chunk) | per_offset (one per chunk step and dimension: the executed first steps get "
        "the resolution their small moves need).", choices=ACTION_NORMS)
    proprio: str = setting(
        "", "The proprioception token's obs keys joined by '+', in place of the variant's "
        "(e.g. robot0_joint_pos+robot0_joint_vel; robot0_joint_torque is CRAFT's; "
        "robot0_command_offset, derived: the last command minus the measured joints, how far "
        "the impedance spring is stretched); '': the variant's own.")
    lambda_init: float = setting(0.1, "λ(0), the initial KL weight (VIB variants only).", low=0)
    lambda_calibrate: float = setting(
        0.0, "> 0: λ(0) is instead calibrated on the first batch so that λ(0)·KL = "
        "lambda_calibrate · L_task there (the KL term matters from step 0 whatever the "
        "bottleneck's width); the value used goes to calibration.json and the summary.", low=0)
    t_decay: float | None = setting(None, "T_decay [steps]; None: t_decay_fraction · steps.",
                                    above=0)
    t_decay_fraction: float = setting(0.2, above=0)
    vib_init_sigma: float = setting(
        0.1, "σ of the fresh VIB's posterior, input-independent (log σ² weights 0): small = the "
        "bottleneck starts open, F_c ≈ μ carries the (pretrained) feature; 0: torch's default "
        "initialisation (σ ≈ 1, F_c noise from step 0).", low=0)
    bottleneck_dim: int = setting(64, "Width of F_c.", low=1)
    d_model: int = setting(
        128, "Width of the action head's tokens (a multiple of its 4 attention heads); the "
        "head's arithmetic, most of a cached-feature step's, grows with its square.", low=4,
        high=4096)
    cnn_width: int = setting(32, "Channels of the camera encoders' second stage (W/2, W, 2W, "
                             "2W); a multiple of 16 (group norms of 8).", low=16)
    keypoint_stride: int = setting(8, "The camera encoders' total stride: 8 (a 12x12 keypoint "
                                   "map at 96 px, 8x8 at 64) | 16 (6x6: coarser, about half "
                                   "the arithmetic).", choices=KEYPOINT_STRIDES)
    image_feat_dim: int = setting(128, "Features per camera after the spatial-softmax "
                                  "keypoints.", low=1)
    obs_steps: int = setting(
        1, "Observations per prediction (Diffusion Policy's n_obs_steps): the last n frames' "
        "camera features and proprioception at the policy rate, oldest first (a demo's first "
        "frame repeated before its start, as a rollout's first observation is).", low=1,
        high=16)
    image_shift: int = setting(4, "Random-shift augmentation; 0 turns it off.", low=0,
                               unit="px")
    checkpoints: int = setting(10, "Periodic checkpoints over the run (every "
                               "steps/checkpoints).", low=1)
    snapshots: bool = setting(
        False, "Keep the policy of every periodic checkpoint (the weights the artifact holds: "
        "the EMA when on) in snapshots/step_<n>/, each loadable by craft eval: the points of "
        "a learning curve (success against epochs) from one run.")
    ema: float = setting(0.999, "EMA decay of the weights; 0 = off. On: the artifact's "
                         "weights are the EMA.", low=0, below=1)
    blur_sigma: float = setting(5.0, "FACTR blur σ at the start [px at the dataset's image "
                                "size] (factr).", low=0)
    blur_schedule: str = setting("linear", "σ → 0: constant | linear | cosine | exponential | "
                                 "step.", choices=BLUR_SCHEDULES)
    blur_hold: float = setting(0.0, "Share of the run held at blur_sigma before the decay "
                               "starts.", low=0, high=1)
    diffusion_steps: int = setting(100, "DDPM noise levels K (diffusion backbone).", low=1)
    beta_schedule: str = setting("cosine", "DDPM β schedule (diffusion backbone).",
                                 choices=BETA_SCHEDULES)
    sample_steps: int = setting(10, "Euler (flow) / DDIM (diffusion) steps at inference.",
                                low=1)
    act_kl_weight: float = setting(10.0, "ACT's CVAE: weight of KL(q(z|chunk) ‖ N(0, I)); "
                                   "0: no CVAE.", low=0)
    act_latent_dim: int = setting(32, "ACT's CVAE: width of the latent z.", low=1)
    reliance_windows: int = setting(64, "Windows the modality-reliance diagnostic averages "
                                    "over.", low=2)
    max_demos: int = setting(
        0, "Train on the first n training demos of each dataset only (in index order, so a "
        "smaller n is a subset of a larger; the validation demos unchanged): a curve of "
        "success against the number of demos from one dataset. 0: all.", low=0)
    encoder: str = setting(
        "train", "train: the image encoders learn with the rest, on images | frozen: the base's "
        "encoders stay as pretrained; their features of the dataset are computed once and "
        "cached (the features stage), and training reads them (needs a base).",
        choices=ENCODERS)

    def __post_init__(self) -> None:
        check(self, self.STAGE)
        if self.proprio:
            from stages.policy.variants import proprio_keys

            try:
                proprio_keys(self.proprio)
            except BadInput as exc:
                raise BadInput(f"{self.STAGE}.proprio: {exc}") from None
        if self.d_model % 4:
            raise BadInput(f"{self.STAGE}.d_model: expected a multiple of 4 (the head's "
                           f"attention heads), got {self.d_model}")
        if self.cnn_width % 16:
            raise BadInput(f"train.cnn_width: expected a multiple of 16 (group norms of 8), "
                           f"got {self.cnn_width}")
        if self.encoder == "frozen" and get_variant(self.variant).blur:
            raise BadInput(f"train.encoder: {self.variant} blurs the images its encoder learns "
                           "from; it needs encoder = 'train'")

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


def run(
    config: TrainConfig,
    inputs: dict,
    out_dir: Path,
    progress: ProgressFn | None = None,
    resume: bool = False,
    threads: int | None = None,
    device: str = "auto",
    embeddings=None,
    logger: str = "jsonl",
) -> Path:
    """Train ``config`` on ``inputs["dataset"]`` into ``out_dir``; returns ``out_dir``.

    Runtime switches (not in the cache key): ``resume`` continues from the newest checkpoint in
    ``out_dir``; ``threads`` sets torch's intra-op threads (default: one per core; on a CPU
    shared with other busy processes, 1 can be many times faster); ``device``: auto (CUDA when
    present, else the CPU), cpu, cuda or cuda:N; ``embeddings``: the train split's instruction
    embeddings (N, 384) in sorted-text order, if already computed (skips the language model);
    ``logger``: jsonl (the logs every run writes) or tensorboard (those, mirrored as TensorBoard
    events in ``out_dir/tensorboard``; needs the ``tensorboard`` extra).
    inputs: "dataset" (a convert artifact, or a dataset file that passes the validator) or
    "datasets" (a list of them, for pretraining);
    optionally "base", a pretrain artifact the network starts from (else from scratch).
    """
    from stages.data.validate import validate_dataset

    check_logger(logger)
    infos = [first_demos(validate_dataset(p), config.max_demos) for p in dataset_paths(inputs)]
    for i in infos:  # before torch: an imported dataset may lack what the variant needs
        check_streams(get_variant(config.variant, config.proprio), i.missing_streams, str(i.path))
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
                          embeddings, base, features, logger)
        finally:
            if d.owns_group:
                import torch.distributed as dist

                dist.destroy_process_group()


run.live_logs = live_logs  # type: ignore[attr-defined]


def _train(config: TrainConfig, info, out_dir: Path, progress: ProgressFn, resume: bool,
           device, d, embeddings, base=None, features=None, logger: str = "jsonl") -> Path:
    import torch

    from stages.policy import monitor, trainer
    from stages.policy.checkpoint import save_model, write_json_atomic
    from stages.policy.dataset import gaussian_blur, window_batch
    from stages.policy.train_state import restore_latest

    variant = get_variant(config.variant, config.proprio)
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
    board = (monitor.TensorBoardLog(out_dir / monitor.TENSORBOARD_DIR, purge_step=start)
             if logger == "tensorboard" and d.main else None)
    logs = (  # rank 0 writes every file
        monitor.MetricsLog(out_dir / "metrics.jsonl", keep_below=start,
                           mirror=board.scalars() if board else None),
        monitor.MetricsLog(out_dir / "reliance.jsonl", keep_below=start + 1 if start else 0,
                           mirror=board.scalars("reliance/") if board else None),
    ) if d.main else None
    try:
        for step in range(start, config.steps):
            lam = vib_weight(step, lambda_init, config.t_decay_steps) if variant.vib else 0.0
            lr, sigma = config.lr_at(step), config.blur_at(step)
            t_data = time.perf_counter()
            index = torch.randint(len(s.train), (config.batch_size,), generator=s.generator)
            batch = window_batch(
                s.train, index, config.chunk, s.language, config.image_shift, s.generator,
                config.action_mode, config.obs_steps,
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
                write_checkpoint(s, config, logs, record, out_dir / CKPT_DIR, done)
            elif logs is not None:
                logs[0].append(record)
            if at_checkpoint:
                trainer.barrier(d)
            text = f"loss {losses['loss']:.3f} kl {losses['kl']:.3f} λ {lam:.2e}"
            progress(done, config.steps, text + (f" σ {sigma:.1f}px" if variant.blur else ""))
    finally:
        for log in (*(logs or ()), *((board,) if board else ())):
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
