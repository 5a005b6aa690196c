"""The training loop's helpers: torch settings, data parallelism, the run's state, one step.

Kept out of ``stages/train.py`` so that the loop there reads in one screen. Network
construction is in ``stages.policy.build``, the weights' EMA in ``stages.policy.ema``, the periodic checkpoints (save / resume) in
``stages.policy.checkpoint``, the validation loss, reliance and the logs in
``stages.policy.monitor``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stages.common.errors import BadInput
from stages.common.files import write_json_atomic
from stages.data import schema
from stages.policy.build import AUX_KEY, build_net, init_from_base, policy_meta
from stages.policy.checkpoint import training_settings
from stages.policy.config import PolicyTrainingConfig, aux_weight, t_decay_steps
from stages.policy.dataset import (
    Demos,
    concat_demos,
    demo_stats,
    load_demos,
    window_batch,
    with_tool_poses,
)
from stages.policy.ema import EMAPairs
from stages.policy.encoders import encoder_digest, features_file
from stages.policy.model import PolicyNet
from stages.policy.variants import DERIVED_KEYS, Variant, check_streams, proprio_keys


def resolve_device(device: str | None) -> torch.device:
    """"auto" (or None): CUDA when present, else the CPU; otherwise ``torch.device(device)``."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise BadInput(f"device {device!r}: expected auto, cpu, cuda or cuda:N ({e})") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BadInput(f"device {device!r}: CUDA is not available on this machine")
    return dev


@dataclass(frozen=True)
class Dist:
    """This process's place in a data-parallel run (torchrun sets RANK and WORLD_SIZE)."""

    rank: int = 0
    world: int = 1
    owns_group: bool = False  # this run initialised the process group (and destroys it)

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the torchrun process group if there is one (gloo on the CPU, NCCL on CUDA)."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    owns = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owns = True
    return Dist(dist.get_rank(), dist.get_world_size(), owns)


def all_mean(values: list[float], d: Dist) -> list[float]:
    """The mean over ranks of each value (identity on one process)."""
    if d.world == 1:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t)
    return (t / d.world).tolist()


def barrier(d: Dist) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class TorchSettings:
    """Within the block: ``threads`` torch threads (default one per core) and deterministic
    algorithms; both restored after."""

    def __init__(self, threads: int | None = None):
        self.threads = threads or cores()

    def __enter__(self):
        self._saved = (
            torch.get_num_threads(),
            torch.are_deterministic_algorithms_enabled(),
            torch.is_deterministic_algorithms_warn_only_enabled(),
        )
        torch.set_num_threads(self.threads)
        torch.use_deterministic_algorithms(True, warn_only=True)
        return self

    def __exit__(self, *exc) -> None:
        threads, det, warn_only = self._saved
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det, warn_only=warn_only)


@dataclass
class Setup:
    """Everything one training run holds in memory."""

    train: Demos
    valid: Demos | None
    language: torch.Tensor  # (N_instructions, 384) frozen MiniLM embeddings, on the CPU
    net: PolicyNet  # on ``device``
    optimizer: torch.optim.Optimizer
    generator: torch.Generator  # every random draw of the loop: windows, shifts, ε, noise, t
    ckpt_config: dict  # config.json of every checkpoint
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    dist: Dist = dataclasses.field(default_factory=Dist)
    model: torch.nn.Module | None = None  # what the loss is called through (net, or DDP(net))
    ema: dict[str, torch.Tensor] | None = None  # EMA of net.state_dict() when config.ema > 0
    ema_pairs: EMAPairs | None = None  # ema's tensors beside the net's, paired once
    precision: str = "fp32"  # the training forward's arithmetic (forward_precision)


def forward_precision(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The training forward's arithmetic: nothing for fp32; for bf16 torch.autocast (matrix
    products and convolutions in bfloat16, reductions and the losses in float32, the weights
    and their gradients float32) and, on a CPU, attention by its plain math kernel: the fused
    CPU attention's bfloat16 backward is ~10x slower than its float32 one at the head's 19
    tokens (benchmarks/train_throughput.py --precision bf16 profiles it)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    stack.enter_context(torch.autocast(device.type, dtype=torch.bfloat16))
    if device.type == "cpu":
        from torch.nn.attention import SDPBackend, sdpa_kernel

        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
    return stack


def step_bytes(config: PolicyTrainingConfig, image_size: int, cameras: int) -> int:
    """A rough upper estimate of one training step's activations [bytes]: what autograd keeps
    for the backward pass (each conv's, norm's and activation's output per camera image, the
    head's tokens through its layers), float32. Used to refuse settings that cannot fit before
    any data is read (``check_memory``); within ~2x of what torch allocates at the defaults."""
    b = config.batch_size * max(1, config.obs_steps)
    floats = 0
    if config.encoder != "frozen":
        w, side = config.cnn_width, image_size
        per_image = 3 * side * side  # the input, as float
        for c, stride in zip((w // 2, w, 2 * w, 2 * w), (2, 2, 2, config.keypoint_stride // 8),
                             strict=True):
            side = -(-side // stride)
            per_image += 3 * c * side * side  # conv, group norm, GELU outputs
        floats += per_image * cameras * b
    tokens = config.chunk + 2 * config.obs_steps + 4  # actions, context, time
    floats += config.batch_size * tokens * config.d_model * 24 * 4  # ~24 d-wide per layer, ≤ 4
    return 4 * floats


def check_memory(config: PolicyTrainingConfig, image_size: int, cameras: int,
                 stage: str = "train") -> None:
    """BadInput naming the estimate when a step cannot fit in this machine's memory."""
    need = step_bytes(config, image_size, cameras)
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.8 * have:
        raise BadInput(
            f"{stage}: one step at batch_size {config.batch_size} (cnn_width {config.cnn_width}, "
            f"d_model {config.d_model}, chunk {config.chunk}, {cameras} camera(s) at "
            f"{image_size} px) needs about {need / 2**30:.1f} GiB of activations, more than this "
            f"machine's {have / 2**30:.1f} GiB allow; lower batch_size or the widths")


def setup(
    config: PolicyTrainingConfig,
    variant: Variant,
    info,
    device: torch.device | None = None,
    d: Dist | None = None,
    embeddings: np.ndarray | None = None,
    base: Path | None = None,
    features: Path | None = None,
) -> Setup:
    """Read the dataset(s), embed the instructions once, build the network for ``config``.

    info: a ``DatasetInfo``, or a list of them (pretraining over every task's dataset: the
    demos are concatenated and the normalisation statistics computed over all of them).
    embeddings: the train split's instruction embeddings (N, 384), in sorted-text order, if
    already computed (skips loading the language model, ~10 s per process).
    base: a pretrain checkpoint to start from (:func:`init_from_base`); None: from scratch.
    features: with ``config.encoder == "frozen"``, the base's cached features of the dataset
    (a ``stages.features`` artifact), read instead of the images; the encoders stay frozen.
    """
    device = device or torch.device("cpu")
    d = d or Dist()
    infos = list(info) if isinstance(info, (list, tuple)) else [info]
    info = infos[0]
    check_memory(config, info.image_size, len(info.cameras), config.STAGE)
    cached = features_file(features) if features is not None else None
    aux = AUX_KEY if aux_weight(config) > 0 else None
    for i in infos:  # a stream the variant needs that an imported dataset lacks: refused here
        check_streams(variant, i.missing_streams, str(i.path), (aux,) if aux else ())
    train = concat_demos([load_demos(i.path, i.train_demos, variant.proprio, features=cached,
                                     aux_key=aux) for i in infos])
    valids = [i for i in infos if i.valid_demos]
    valid = None
    if valids:
        valid = concat_demos([
            load_demos(i.path, i.valid_demos, variant.proprio, train.instructions, cached, aux)
            for i in valids
        ])
    if embeddings is None:
        from stages.policy.language import embed_instructions  # sentence_transformers: ~10 s

        embeddings = embed_instructions(train.instructions)
    if len(embeddings) != len(train.instructions):
        raise BadInput(f"embeddings: {len(embeddings)} rows for {len(train.instructions)} "
                       "instructions")
    language = torch.as_tensor(np.asarray(embeddings, np.float32))
    if len(infos) == 1:
        stats = schema.read_stats(info.path)
    else:
        both = demo_stats(train)
        stats = {schema.ACTIONS: both["actions"], f"{schema.OBS}/{variant.proprio}": both["proprio"]}
    if any(k in DERIVED_KEYS for k in proprio_keys(variant.proprio)):
        # a derived key has no statistics in the file: the training demos' own
        stats = {**stats, f"{schema.OBS}/{variant.proprio}": demo_stats(train)["proprio"]}
    if train.aux is not None:
        stats = {**stats, "aux": {"mean": train.aux.mean(0), "std": train.aux.std(0)}}
    if config.action_mode == "ee":  # the labels' frames: the tcp poses (forward kinematics)
        train = with_tool_poses(train)
        valid = with_tool_poses(valid) if valid is not None else None
    if config.action_mode != "absolute" or config.action_norm != "pooled":
        # the file's statistics are of the absolute targets, pooled over the chunk
        stats = {**stats, schema.ACTIONS: demo_stats(train, config.chunk, config.action_mode,
                                                     config.action_norm)["actions"]}
    with torch.random.fork_rng(devices=[]):  # seed the initialisation, leave the global RNG be
        torch.manual_seed(config.seed)
        net = build_net(config, variant, stats, info.cameras)
    base_key = base_train = None
    if base is not None:
        base_key = init_from_base(net, Path(base), config.action_mode)
        base_train = training_settings(Path(base))
    if cached is not None:  # frozen: the base's encoders, exactly those the cache is of
        import h5py

        with h5py.File(cached, "r") as f:
            digest = str(f.attrs["encoder_digest"])
        if digest != encoder_digest(net):
            raise BadInput(f"{cached}: features of another encoder than the base's; compute "
                           "them from this base (stages.features)")
        net.image_encoders.requires_grad_(False)
    net = net.to(device)
    model: torch.nn.Module = net
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        model = DistributedDataParallel(net, device_ids=ids)
    # fused: one kernel for the whole update (CPU and CUDA; half the step time of foreach on a
    # frozen fine-tune's small tensors, benchmarks/train_throughput.py)
    optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad],
                                  lr=config.lr, weight_decay=config.weight_decay, fused=True)
    ema = None
    if config.ema > 0:
        ema = {k: v.detach().clone() for k, v in net.state_dict().items()}
    ckpt_config = {
        "train": {**dataclasses.asdict(config), "t_decay": t_decay_steps(config, config.steps)},
        "variant": dataclasses.asdict(variant),
        "env_args": info.env_args,
        "instructions": list(train.instructions),
        "meta": policy_meta(config, info, train.default_instruction),
        "base": base_key,  # the pretrain checkpoint fine-tuning started from (None: scratch)
        "base_train": base_train,  # its training settings: the report tells bases apart
    }
    ckpt_config["meta"]["train_samples"] = len(train)  # an epoch, for learning curves
    if len(infos) > 1:
        ckpt_config["meta"]["tasks"] = [i.env_args.get("task") for i in infos]
    generator = torch.Generator().manual_seed(config.seed)  # same on every rank: one global draw
    return Setup(train, valid, language, net, optimizer, generator, ckpt_config, device, d,
                 model, ema, precision=config.precision)


def to_device(x, device: torch.device):
    """``x`` (a tensor or a nested dict of them) on ``device``."""
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    return x.to(device, non_blocking=True)


def rank_slice(batch: dict, d: Dist) -> dict:
    """This rank's contiguous share of a global batch (every tensor's first dimension)."""
    if d.world == 1:
        return batch
    b = batch["actions"].shape[0]
    lo, hi = b * d.rank // d.world, b * (d.rank + 1) // d.world

    def cut(x):
        return {k: cut(v) for k, v in x.items()} if isinstance(x, dict) else x[lo:hi]

    return cut(batch)


def optimizer_step(
    s: Setup, batch: dict, lam: float, lr: float, grad_clip: float, ema_decay: float = 0.0
) -> dict:
    """One AdamW step on L = L_task + λ·KL over the global ``batch``; returns the scalars for
    metrics.jsonl (means over the global batch on every rank).

    The loss's noise is drawn for the whole global batch here, then each rank takes its slice;
    the task error is normalised by the *global* count of valid steps, so the gradient DDP
    averages equals the single-process gradient of the same global batch.
    """
    for group in s.optimizer.param_groups:
        group["lr"] = lr
    b = batch["actions"].shape[0]
    batch = {**batch, "noise": s.net.draw_noise(b, s.generator)}
    valid_steps = float(batch["mask"].sum().clamp_min(1))
    local = to_device(rank_slice(batch, s.dist), s.device)
    model = s.model if s.model is not None else s.net
    with forward_precision(s.precision, s.device):
        err_sum, _, kl = model(local)
    w = s.dist.world
    task_loss = err_sum.sum() * (w / valid_steps)  # mean over ranks = global masked mean
    kl_mean = kl.sum() * (w / b)
    loss = task_loss + lam * kl_mean
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    trained = [p for group in s.optimizer.param_groups for p in group["params"]]
    torch.nn.utils.clip_grad_norm_(trained, grad_clip, foreach=True)
    s.optimizer.step()
    if s.ema is not None:
        if s.ema_pairs is None:
            s.ema_pairs = EMAPairs.of(s.ema, s.net)
        s.ema_pairs.update(ema_decay)
    names, scalars = ["loss", "task_loss", "kl"], [loss.item(), task_loss.item(), kl_mean.item()]
    act_kl = getattr(s.net.expert, "last_kl", None)  # ACT's CVAE: inside task_loss, logged apart
    if act_kl is not None:
        names.append("act_kl")
        scalars.append(float(act_kl.sum()) * (w / b))
    if s.net.last_aux is not None:  # pretraining's auxiliary pose error, inside task_loss too
        names.append("aux_pose")
        scalars.append(float(s.net.last_aux.sum()) * (w / b))
    return dict(zip(names, all_mean(scalars, s.dist)))


CALIBRATION_FILE = "calibration.json"


def lambda_init(s: Setup, config: PolicyTrainingConfig, variant: Variant, out_dir: Path, start: int,
                write: bool = True) -> float:
    """λ(0): ``config.lambda_init``, or with ``lambda_calibrate`` > 0 the value that makes
    λ(0)·KL = lambda_calibrate · L_task on a fixed first batch of the initial network
    (its own generator: the run's draws are not disturbed). Kept in calibration.json, which a
    resumed run reads back (its network is no longer the initial one)."""
    if not variant.vib or config.lambda_calibrate <= 0:
        return config.lambda_init
    path = out_dir / CALIBRATION_FILE
    if start > 0 and path.is_file():
        return float(json.loads(path.read_text())["lambda_init"])
    generator = torch.Generator().manual_seed(config.seed + 4)
    index = torch.randint(len(s.train), (config.batch_size,), generator=generator)
    batch = window_batch(s.train, index, config.chunk, s.language, 0, None, config.action_mode,
                         config.obs_steps)
    with torch.no_grad():
        task, kl = s.net.loss(to_device(batch, s.device), generator)
    value = config.lambda_calibrate * float(task) / max(float(kl), 1e-8)
    if write:  # every rank computes the same value; rank 0 keeps it
        write_json_atomic(path, {"lambda_init": value, "task_loss": float(task),
                                 "kl": float(kl), "lambda_calibrate": config.lambda_calibrate})
    return value
