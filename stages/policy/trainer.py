"""The training loop's helpers: torch settings, network construction, checkpoints, metrics.

Kept out of ``stages/train.py`` so that the loop there reads in one screen.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stages.data import schema
from stages.errors import BadInput
from stages.policy import checkpoint as ckpt
from stages.policy.dataset import Demos, load_demos, window_batch
from stages.policy.model import ModelConfig, PolicyNet
from stages.policy.variants import Variant

write_json = ckpt.write_json_atomic
VALID_WINDOWS = 256  # fixed validation windows scored at each checkpoint
EMA_FILE = "ema.safetensors"  # periodic checkpoints: the EMA weights (model.safetensors: raw)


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


def setup(
    config,
    variant: Variant,
    info,
    device: torch.device | None = None,
    d: Dist | None = None,
    embeddings: np.ndarray | None = None,
    base: Path | None = None,
) -> Setup:
    """Read the dataset(s), embed the instructions once, build the network for ``config``.

    info: a ``DatasetInfo``, or a list of them (pretraining over every task's dataset: the
    demos are concatenated and the normalisation statistics computed over all of them).
    embeddings: the train split's instruction embeddings (N, 384), in sorted-text order, if
    already computed (skips loading the language model, ~10 s per process).
    base: a pretrain checkpoint to start from (:func:`init_from_base`); None: from scratch.
    """
    from stages.policy.dataset import concat_demos, demo_stats

    device = device or torch.device("cpu")
    d = d or Dist()
    infos = list(info) if isinstance(info, (list, tuple)) else [info]
    info = infos[0]
    train = concat_demos([load_demos(i.path, i.train_demos, variant.proprio) for i in infos])
    valids = [i for i in infos if i.valid_demos]
    valid = None
    if valids:
        valid = concat_demos([
            load_demos(i.path, i.valid_demos, variant.proprio, train.instructions) for i in valids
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
    with torch.random.fork_rng(devices=[]):  # seed the initialisation, leave the global RNG be
        torch.manual_seed(config.seed)
        net = build_net(config, variant, stats)
    base_key = None
    if base is not None:
        base_key = init_from_base(net, Path(base))
    net = net.to(device)
    model: torch.nn.Module = net
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        model = DistributedDataParallel(net, device_ids=ids)
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    ema = None
    if config.ema > 0:
        ema = {k: v.detach().clone() for k, v in net.state_dict().items()}
    ckpt_config = {
        "train": {**dataclasses.asdict(config), "t_decay": config.t_decay_steps},
        "variant": dataclasses.asdict(variant),
        "env_args": info.env_args,
        "instructions": list(train.instructions),
        "meta": policy_meta(config, info, train.default_instruction),
        "base": base_key,  # the pretrain checkpoint fine-tuning started from (None: scratch)
    }
    if len(infos) > 1:
        ckpt_config["meta"]["tasks"] = [i.env_args.get("task") for i in infos]
    generator = torch.Generator().manual_seed(config.seed)  # same on every rank: one global draw
    return Setup(train, valid, language, net, optimizer, generator, ckpt_config, device, d,
                 model, ema)


def _to(x, device: torch.device):
    if isinstance(x, dict):
        return {k: _to(v, device) for k, v in x.items()}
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
    local = _to(rank_slice(batch, s.dist), s.device)
    model = s.model if s.model is not None else s.net
    err_sum, _, kl = model(local)
    w = s.dist.world
    task_loss = err_sum.sum() * (w / valid_steps)  # mean over ranks = global masked mean
    kl_mean = kl.sum() * (w / b)
    loss = task_loss + lam * kl_mean
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(s.net.parameters(), grad_clip)
    s.optimizer.step()
    if s.ema is not None:
        update_ema(s.ema, s.net, ema_decay)
    values = all_mean([loss.item(), task_loss.item(), kl_mean.item()], s.dist)
    return dict(zip(("loss", "task_loss", "kl"), values))


@torch.no_grad()
def update_ema(ema: dict[str, torch.Tensor], net: torch.nn.Module, decay: float) -> None:
    """ema ← decay · ema + (1 − decay) · weights, for every float tensor of the state dict."""
    for k, v in net.state_dict().items():
        if v.dtype.is_floating_point:
            ema[k].lerp_(v, 1.0 - decay)
        else:
            ema[k].copy_(v)


def ema_decay(step: int, decay: float) -> float:
    """The EMA decay at optimizer step ``step`` (from 0): min(decay, (1 + t) / (10 + t)), so the
    average does not remember the random initialisation for long (as timm / diffusers)."""
    return min(decay, (1.0 + step) / (10.0 + step))


class swapped_in:
    """Within the block, ``net`` holds ``state`` (e.g. the EMA weights); restored after."""

    def __init__(self, net: torch.nn.Module, state: dict[str, torch.Tensor] | None):
        self.net, self.state = net, state

    def __enter__(self):
        if self.state is not None:
            self._saved = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
            self.net.load_state_dict(self.state)
        return self.net

    def __exit__(self, *exc) -> None:
        if self.state is not None:
            self.net.load_state_dict(self._saved)


def init_from_base(net: PolicyNet, base_dir: Path) -> str:
    """Copy a pretrained network's weights into ``net`` (fine-tuning from a pretrain artifact).

    Copied: every tensor whose name and shape agree, except the normalisation statistics (the
    fine-tuning dataset's own), the proprioception token when the base saw another
    proprioception key (joint positions vs torque), and the bottleneck when its kind differs;
    a VIB on a base without one starts with μ = the base's projection (so F_c starts as the
    pretrained feature) and a fresh log σ². -> the base's ``config.json`` "train" digest.
    """
    import hashlib

    base, _, base_config = ckpt.load_model(base_dir)
    mismatch = [f for f in ("head", "horizon", "d_model", "cameras", "bottleneck_dim")
                if getattr(base.cfg, f) != getattr(net.cfg, f)]
    if mismatch:
        raise BadInput(f"{base_dir}: pretrained with other {', '.join(mismatch)} "
                       f"({', '.join(f'{f}={getattr(base.cfg, f)!r}' for f in mismatch)})")
    src, dst = base.state_dict(), net.state_dict()
    skip = ("action_mean", "action_std", "proprio_mean", "proprio_std")
    same_proprio = base.cfg.proprio_key == net.cfg.proprio_key
    same_bottleneck = base.cfg.vib == net.cfg.vib
    with torch.no_grad():
        for k, v in dst.items():
            if k in skip or (k.startswith("proprio_token.") and not same_proprio):
                continue
            if k.startswith("bottleneck.") and not same_bottleneck:
                continue
            if k in src and src[k].shape == v.shape:
                v.copy_(src[k])
        if net.cfg.vib and not base.cfg.vib:  # VIB μ from the base's linear projection
            dst["bottleneck.mu.weight"].copy_(src["bottleneck.proj.weight"])
            dst["bottleneck.mu.bias"].copy_(src["bottleneck.proj.bias"])
    text = json.dumps(base_config.get("train", {}), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def build_net(config, variant: Variant, stats: dict) -> PolicyNet:
    """A freshly initialised network for ``config`` (drawn from torch's global RNG)."""
    cfg = ModelConfig(
        cameras=schema.OBS_IMAGE_KEYS,
        proprio_key=variant.proprio,
        proprio_dim=schema.OBS_LOWDIM_KEYS[variant.proprio],
        vib=variant.vib,
        action_dim=schema.ACTION_DIM,
        horizon=config.chunk,
        bottleneck_dim=config.bottleneck_dim,
        head=config.policy,
        flow_steps=config.sample_steps,
        ddim_steps=config.sample_steps,
        diffusion_steps=config.diffusion_steps,
        beta_schedule=config.beta_schedule,
    )
    net = PolicyNet(cfg)
    a, p = stats[schema.ACTIONS], stats[f"{schema.OBS}/{variant.proprio}"]
    net.set_normalization(a["mean"], a["std"], p["mean"], p["std"])
    return net


def policy_meta(config, info, instruction: str) -> dict:
    """What evaluation needs to run the policy (``Policy.meta``)."""
    env = info.env_args
    return {
        "rate_hz": env.get("rate_hz"),
        "image_size": info.image_size,
        "camera_size": env.get("camera_size"),
        "task": env.get("task"),
        "variant": config.variant,
        "policy": config.policy,
        "chunk": config.chunk,
        "instruction": instruction,
    }


class MetricsLog:
    """``metrics.jsonl``: keeps the records with step < keep_below (0 = start afresh), appends."""

    def __init__(self, path: Path, keep_below: int = 0):
        kept: list[str] = []
        if keep_below > 0 and path.exists():
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line)["step"] < keep_below:
                        kept.append(line)
                except (ValueError, KeyError, TypeError):  # a line cut by a kill
                    break
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(line + "\n" for line in kept))
        os.replace(tmp, path)
        self._file = path.open("a")

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def append(self, record: dict, flush: bool = False) -> None:
        self._file.write(json.dumps(record) + "\n")
        if flush:
            self._file.flush()

    def close(self) -> None:
        self._file.close()


def _step_dir(root: Path, step: int) -> Path:
    return root / f"step_{step:07d}"


def save_checkpoint(root: Path, step: int, s: Setup, wall_s: float) -> Path:
    """Write ``root/step_<n>/`` atomically (temp dir + rename), then drop older ones."""
    root.mkdir(parents=True, exist_ok=True)
    final, tmp = _step_dir(root, step), root / f".tmp-step_{step:07d}"
    shutil.rmtree(tmp, ignore_errors=True)
    ckpt.save_model(tmp, s.net, s.language, s.ckpt_config)
    if s.ema is not None:
        ckpt.save_tensors_atomic(tmp / EMA_FILE, s.ema)
    extra = {"step": step, "wall_s": wall_s}
    ckpt.save_optimizer(tmp / ckpt.OPTIM_FILE, s.optimizer, s.generator, extra)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    for old in root.glob("step_*"):
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def restore_latest(root: Path, s: Setup) -> tuple[int, float]:
    """Load the newest complete checkpoint under ``root`` -> (step, wall_s); (0, 0.0) if none.

    BadInput if it was written by a different training config (a resume never mixes runs).
    """
    files = (ckpt.MODEL_FILE, ckpt.CONFIG_FILE, ckpt.OPTIM_FILE)
    if s.ema is not None:
        files = (*files, EMA_FILE)
    for d in sorted(root.glob("step_*"), reverse=True):
        if not all((d / f).is_file() for f in files):
            continue
        saved, _, config = ckpt.load_model(d)
        if config["train"] != s.ckpt_config["train"] or saved.cfg != s.net.cfg:
            raise BadInput(f"{d}: checkpoint of another training config; cannot resume from it")
        s.net.load_state_dict(saved.state_dict())
        if s.ema is not None:
            from safetensors.torch import load_file

            for k, v in load_file(str(d / EMA_FILE)).items():
                s.ema[k].copy_(v)
        extra = ckpt.load_optimizer(d / ckpt.OPTIM_FILE, s.optimizer, s.generator)
        return int(extra["step"]), float(extra["wall_s"])
    return 0, 0.0


@torch.no_grad()
def valid_loss(s: Setup, config) -> float:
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
        batch = _to(window_batch(valid, chunk, config.chunk, language), s.device)
        task, _ = net.loss(batch, generator)
        total += task.item() * len(chunk)
    net.train(was_training)
    return total / n


def reliance(s: Setup, config) -> dict:
    """The modality-reliance diagnostic (``stages.policy.reliance``) on the validation windows
    (the train split's if there is none), with the weights the checkpoint stores."""
    from stages.policy.reliance import modality_reliance

    demos = s.valid if s.valid is not None else s.train
    with swapped_in(s.net, s.ema) as net:
        r = modality_reliance(net, demos, s.language, config.chunk, config.reliance_windows,
                              seed=config.seed + 2)
    return {**r, "split": "valid" if s.valid is not None else "train"}


def summarize(
    metrics_path: Path, config, net: PolicyNet, num_samples: int, reliance_path: Path
) -> dict:
    """summary.json: means over the last min(50, steps) steps, wall time, size of the model."""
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
    }
