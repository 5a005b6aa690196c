"""Training state: what a periodic checkpoint adds to a policy checkpoint, for ``resume``.

``checkpoints/step_<n>/`` holds the policy (:func:`stages.policy.checkpoint.save_model`),
``optimizer.safetensors`` (Adam moments; param groups, the sampling generator's state and the
step in the metadata) and, with EMA on, ``ema.safetensors`` (the averaged weights; the model
file holds the raw ones). One is kept; each is written to a temporary directory and renamed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file

from stages.common.errors import BadInput
from stages.common.files import atomic_dir, stale_temps
from stages.policy.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    load_model,
    save_model,
    save_tensors_atomic,
)
from stages.policy.trainer import Setup

OPTIM_FILE = "optimizer.safetensors"
EMA_FILE = "ema.safetensors"


def save_optimizer(
    path: Path, optimizer: torch.optim.Optimizer, generator: torch.Generator, extra: dict
) -> None:
    """Adam(W) state as flat tensors; param groups, generator state and ``extra`` as metadata."""
    sd = optimizer.state_dict()
    tensors = {
        f"state.{i}.{name}": torch.as_tensor(v).cpu()
        for i, st in sd["state"].items()
        for name, v in st.items()
    }
    tensors["generator"] = generator.get_state()
    meta = {"param_groups": json.dumps(sd["param_groups"]), "extra": json.dumps(extra)}
    save_tensors_atomic(path, tensors, meta)


def load_optimizer(
    path: Path, optimizer: torch.optim.Optimizer, generator: torch.Generator
) -> dict:
    """Restore what :func:`save_optimizer` wrote; returns its ``extra``."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not iterable)
    generator.set_state(tensors.pop("generator"))
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        _, i, name = key.split(".", 2)
        state.setdefault(int(i), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return json.loads(meta["extra"])


# --- periodic training checkpoints: checkpoints/step_<n>/ (one kept), to resume from ---------------
def _step_dir(root: Path, step: int) -> Path:
    return root / f"step_{step:07d}"


def save_checkpoint(root: Path, step: int, s: Setup, wall_s: float) -> Path:
    """Write ``root/step_<n>/`` atomically (temp dir + rename), then drop older ones."""
    root.mkdir(parents=True, exist_ok=True)
    final = _step_dir(root, step)
    _clear(final)
    with atomic_dir(final) as tmp:
        save_model(tmp, s.net, s.language, s.ckpt_config)
        if s.ema is not None:
            save_tensors_atomic(tmp / EMA_FILE, s.ema)
        extra = {"step": step, "wall_s": wall_s}
        save_optimizer(tmp / OPTIM_FILE, s.optimizer, s.generator, extra)
        shutil.rmtree(final, ignore_errors=True)
    for old in root.glob("step_*"):
        if old != final:
            shutil.rmtree(old, ignore_errors=True)
    return final


def save_snapshot(root: Path, step: int, s: Setup) -> Path:
    """The policy as the artifact would hold it now (the EMA weights when on) in
    ``root/step_<n>/`` (temp dir + rename), kept: one point of a learning curve."""
    root.mkdir(parents=True, exist_ok=True)
    final = _step_dir(root, step)
    _clear(final)
    with atomic_dir(final) as tmp:
        save_model(tmp, s.net, s.language, s.ckpt_config, state=s.ema)
        shutil.rmtree(final, ignore_errors=True)
    return final


def _clear(final: Path) -> None:
    """Remove what a killed earlier writer of ``final`` left (the run's one writer: the cache
    holds its key's lock)."""
    for stale in stale_temps(final):
        shutil.rmtree(stale, ignore_errors=True)


def restore_latest(root: Path, s: Setup) -> tuple[int, float]:
    """Load the newest complete checkpoint under ``root`` -> (step, wall_s); (0, 0.0) if none.

    BadInput if it was written by a different training config (a resume never mixes runs).
    """
    files: tuple[str, ...] = (MODEL_FILE, CONFIG_FILE, OPTIM_FILE)
    if s.ema is not None:
        files = (*files, EMA_FILE)
    for d in sorted(root.glob("step_*"), reverse=True):
        if not all((d / f).is_file() for f in files):
            continue
        saved, _, config = load_model(d)
        if config["train"] != s.ckpt_config["train"] or saved.cfg != s.net.cfg:
            raise BadInput(f"{d}: checkpoint of another training config; cannot resume from it")
        s.net.load_state_dict(saved.state_dict())
        if s.ema is not None:
            for k, v in load_file(str(d / EMA_FILE)).items():
                s.ema[k].copy_(v)
        extra = load_optimizer(d / OPTIM_FILE, s.optimizer, s.generator)
        return int(extra["step"]), float(extra["wall_s"])
    return 0, 0.0
