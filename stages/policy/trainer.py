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
from stages.policy.model import FlowPolicyNet, ModelConfig
from stages.policy.variants import Variant

write_json = ckpt.write_json_atomic
VALID_WINDOWS = 256  # fixed validation windows scored at each checkpoint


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
    language: torch.Tensor  # (N_instructions, 384) frozen MiniLM embeddings
    net: FlowPolicyNet
    optimizer: torch.optim.Optimizer
    generator: torch.Generator  # every random draw of the loop: windows, shifts, ε, noise, t
    ckpt_config: dict  # config.json of every checkpoint


def setup(config, variant: Variant, info) -> Setup:
    """Read the dataset, embed its instructions once, build the network for ``config``."""
    from stages.policy.language import embed_instructions  # sentence_transformers: ~10 s

    train = load_demos(info.path, info.train_demos, variant.proprio)
    valid = None
    if info.valid_demos:
        valid = load_demos(info.path, info.valid_demos, variant.proprio, train.instructions)
    language = torch.from_numpy(embed_instructions(train.instructions))
    with torch.random.fork_rng(devices=[]):  # seed the initialisation, leave the global RNG be
        torch.manual_seed(config.seed)
        net = build_net(config, variant, schema.read_stats(info.path))
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    ckpt_config = {
        "train": {**dataclasses.asdict(config), "t_decay": config.t_decay_steps},
        "variant": dataclasses.asdict(variant),
        "env_args": info.env_args,
        "instructions": list(train.instructions),
        "meta": policy_meta(config, info, train.default_instruction),
    }
    generator = torch.Generator().manual_seed(config.seed)
    return Setup(train, valid, language, net, optimizer, generator, ckpt_config)


def optimizer_step(s: Setup, batch: dict, lam: float, lr: float, grad_clip: float) -> dict:
    """One AdamW step on L = L_task + λ·KL; returns the scalars for metrics.jsonl."""
    for group in s.optimizer.param_groups:
        group["lr"] = lr
    task_loss, kl = s.net.loss(batch, s.generator)
    loss = task_loss + lam * kl
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(s.net.parameters(), grad_clip)
    s.optimizer.step()
    return {"loss": loss.item(), "task_loss": task_loss.item(), "kl": kl.item()}


def build_net(config, variant: Variant, stats: dict) -> FlowPolicyNet:
    """A freshly initialised network for ``config`` (drawn from torch's global RNG)."""
    cfg = ModelConfig(
        cameras=schema.OBS_IMAGE_KEYS,
        proprio_key=variant.proprio,
        proprio_dim=schema.OBS_LOWDIM_KEYS[variant.proprio],
        vib=variant.vib,
        action_dim=schema.ACTION_DIM,
        horizon=config.chunk,
        bottleneck_dim=config.bottleneck_dim,
    )
    net = FlowPolicyNet(cfg)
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
    for d in sorted(root.glob("step_*"), reverse=True):
        if not all((d / f).is_file() for f in files):
            continue
        saved, _, config = ckpt.load_model(d)
        if config["train"] != s.ckpt_config["train"] or saved.cfg != s.net.cfg:
            raise BadInput(f"{d}: checkpoint of another training config; cannot resume from it")
        s.net.load_state_dict(saved.state_dict())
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
        batch = window_batch(valid, chunk, config.chunk, language)
        task, _ = net.loss(batch, generator)
        total += task.item() * len(chunk)
    net.train(was_training)
    return total / n


def summarize(metrics_path: Path, config, net: FlowPolicyNet, num_samples: int) -> dict:
    """summary.json: means over the last min(50, steps) steps, wall time, size of the model."""
    records = [json.loads(line) for line in metrics_path.read_text().splitlines()]
    tail = records[-min(50, len(records)) :]
    wall_s = records[-1]["wall_s"]
    valid = [r["valid_task_loss"] for r in records if "valid_task_loss" in r]

    def mean(key: str) -> float:
        return float(np.mean([r[key] for r in tail]))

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
        "params": sum(p.numel() for p in net.parameters()),
        "train_samples": num_samples,
    }
