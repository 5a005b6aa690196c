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

from stages.common.errors import BadInput, StageFailed
from stages.common.progress import ProgressFn, no_progress
from stages.common.schedules import vib_weight
from stages.common.stage import Stage
from stages.policy.config import (
    PolicyTrainingConfig,
    blur_at,
    checkpoint_every,
    learning_rate,
    t_decay_steps,
)
from stages.policy.variants import check_streams, get_variant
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


@dataclass(frozen=True)
class TrainConfig(PolicyTrainingConfig):
    """The train stage's settings: the policy's training configuration, one typed config per
    concern (:mod:`stages.policy.config`), every field a recipe key and a CLI option."""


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


STAGE = Stage("train", TrainConfig, run, inputs=("dataset",), resumes=True, checkpoints=CKPT_DIR,
              live_logs=live_logs, makes_policy=True)


def _train(config: TrainConfig, info, out_dir: Path, progress: ProgressFn, resume: bool,
           device, d, embeddings, base=None, features=None, logger: str = "jsonl") -> Path:
    import torch

    from stages.common.files import write_json_atomic
    from stages.policy import ema, monitor, trainer
    from stages.policy.checkpoint import save_model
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
    t_decay, every = t_decay_steps(config, config.steps), checkpoint_every(config, config.steps)
    s.net.train()
    board = (monitor.TensorBoardLog(out_dir / monitor.TENSORBOARD_DIR, purge_step=start)
             if logger == "tensorboard" and d.main else None)
    logs = (  # rank 0 writes every file
        monitor.MetricsLog(out_dir / "metrics.jsonl", keep_below=start,
                           mirror=board.scalars() if board else None),
        monitor.MetricsLog(out_dir / "reliance.jsonl", keep_below=start + 1 if start else 0,
                           mirror=board.scalars("reliance/", -1) if board else None),
    ) if d.main else None
    try:
        for step in range(start, config.steps):
            lam = vib_weight(step, lambda_init, t_decay) if variant.vib else 0.0
            lr = learning_rate(config, step)
            sigma = blur_at(config, step, config.steps, variant.blur)
            t_data = time.perf_counter()
            index = torch.randint(len(s.train), (config.batch_size,), generator=s.generator)
            batch = window_batch(
                s.train, index, config.chunk, s.language, config.image_shift, s.generator,
                config.action_mode, config.obs_steps,
            )
            if sigma > 0:
                batch["images"] = {k: gaussian_blur(v, sigma) for k, v in batch["images"].items()}
            t_compute = time.perf_counter()
            ema_decay = ema.ema_decay(step, config.ema)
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
            at_checkpoint = done % every == 0 or done == config.steps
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
