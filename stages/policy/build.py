"""Network construction: a fresh :class:`PolicyNet` for a training config, the warm start
from a pretrain checkpoint, and the meta evaluation needs to run the policy."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from stages.common.errors import BadInput
from stages.data import schema
from stages.policy import checkpoint as ckpt
from stages.policy.actions import action_dim
from stages.policy.config import PolicyTrainingConfig, aux_weight
from stages.policy.model import ModelConfig, PolicyNet
from stages.policy.variants import Variant, proprio_dim, proprio_keys
from stages.policy.vib import VIB

AUX_KEY = "privileged_object_pose"  # pretraining's auxiliary target (aux_pose_weight > 0)


def init_from_base(net: PolicyNet, base_dir: Path, action_mode: str | None = None) -> str:
    """Copy a pretrained network's weights into ``net`` (fine-tuning from a pretrain artifact).

    Copied: every tensor whose name and shape agree, except the normalisation statistics (the
    fine-tuning dataset's own), the proprioception token when the base saw another
    proprioception key (joint positions vs torque), and the bottleneck when its kind differs;
    a VIB on a base without one starts with μ = the base's projection (so F_c starts as the
    pretrained feature) and a fresh log σ². A net with an observation history (``obs_steps``
    > 1) from a base without one: the fusion MLP's and the proprioception token's first
    layers take the base's weights on the current frame's inputs and zeros on the earlier
    frames', so the fine-tune starts as the base. action_mode: the fine-tuning's, which must
    be the base's (its head learned that kind of target). -> the base's ``config.json``
    "train" digest.
    """
    import hashlib

    base, _, base_config = ckpt.load_model(base_dir)
    base_mode = base_config.get("meta", {}).get("action_mode", "absolute")
    if action_mode is not None and action_mode != base_mode:
        raise BadInput(f"{base_dir}: pretrained on {base_mode} actions; this training uses "
                       f"{action_mode} (set action_mode = {base_mode!r} or pretrain again)")
    mismatch = [f for f in ("head", "horizon", "d_model", "cameras", "bottleneck_dim",
                            "action_dim", "cnn_width", "keypoint_stride", "image_feat_dim",
                            "diffusion_prediction")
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
        if net.cfg.obs_steps > 1 and base.cfg.obs_steps == 1:
            vision = len(net.cfg.cameras) * net.cfg.image_feat_dim  # one frame's features
            _expand_to_history(dst["fuse.0.weight"], src["fuse.0.weight"], vision, tail=True)
            if same_proprio:
                _expand_to_history(dst["proprio_token.0.weight"],
                                   src["proprio_token.0.weight"], net.cfg.proprio_dim)
        if net.cfg.vib and not base.cfg.vib:  # VIB μ from the base's linear projection
            dst["bottleneck.mu.weight"].copy_(src["bottleneck.proj.weight"])
            dst["bottleneck.mu.bias"].copy_(src["bottleneck.proj.bias"])
    text = json.dumps(base_config.get("train", {}), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _expand_to_history(dst: torch.Tensor, src: torch.Tensor, frame: int,
                       tail: bool = False) -> None:
    """A one-frame first layer ``src`` (out, frame [+ rest]) into ``dst`` (out, n·frame
    [+ rest]): the current (last) frame's columns and the rest (``tail``: the language's,
    after the frames) are the base's, the earlier frames' columns zero."""
    rest = src.shape[1] - frame if tail else 0
    start = dst.shape[1] - rest - frame  # the current frame's first column
    dst.zero_()
    dst[:, start:start + frame].copy_(src[:, :frame])
    if rest:
        dst[:, -rest:].copy_(src[:, frame:])


def build_net(config: PolicyTrainingConfig, variant: Variant, stats: dict,
              cameras: tuple[str, ...] = schema.OBS_IMAGE_KEYS) -> PolicyNet:
    """A freshly initialised network for ``config`` (drawn from torch's global RNG), with one
    image encoder per camera of ``cameras`` (the dataset's: an imported one may have one)."""
    cfg = model_config(config, variant, cameras)
    net = PolicyNet(cfg)
    if isinstance(net.bottleneck, VIB) and config.vib_init_sigma > 0:  # the VIB variants
        net.bottleneck.open(config.vib_init_sigma)
    a, p = stats[schema.ACTIONS], proprio_stats(stats, variant.proprio)
    aux: dict = {}
    if cfg.aux_dim:  # the targets' statistics, from the demos (setup) or the file's
        aux = stats["aux"] if "aux" in stats else proprio_stats(stats, AUX_KEY)
    net.set_normalization(a["mean"], a["std"], p["mean"], p["std"], aux.get("mean"),
                          aux.get("std"))
    return net


def model_config(config: PolicyTrainingConfig, variant: Variant,
                 cameras: tuple[str, ...]) -> ModelConfig:
    """The network ``config`` trains: every field the two configs share by name (the widths
    of :class:`ArchConfig`, the bottleneck's, the heads'), the four the network names for what
    it is (horizon = chunk, head = policy, flow_steps = ddim_steps = sample_steps), and what
    the variant and the dataset decide."""
    shared = ({f.name for f in dataclasses.fields(ModelConfig)}
              & {f.name for f in dataclasses.fields(config)})
    weight = aux_weight(config)
    return ModelConfig(
        **{name: getattr(config, name) for name in sorted(shared)},
        cameras=tuple(cameras),
        proprio_key=variant.proprio,
        proprio_dim=proprio_dim(variant.proprio),
        vib=variant.vib,
        action_dim=action_dim(config.action_mode),
        horizon=config.chunk,
        head=config.policy,
        flow_steps=config.sample_steps,
        ddim_steps=config.sample_steps,
        aux_dim=schema.OBS_LOWDIM_KEYS[AUX_KEY] if weight > 0 else 0,
        aux_weight=weight,
    )


def proprio_stats(stats: dict, spec: str) -> dict:
    """Mean and std of the proprioception ``spec`` (one key or several joined by "+"): the
    per-key statistics of ``stats`` (``schema.read_stats`` layout) concatenated in order."""
    if f"{schema.OBS}/{spec}" in stats:
        return stats[f"{schema.OBS}/{spec}"]
    parts = [stats[f"{schema.OBS}/{k}"] for k in proprio_keys(spec)]
    return {name: np.concatenate([np.asarray(p[name]) for p in parts]) for name in ("mean", "std")}


def policy_meta(config: PolicyTrainingConfig, info, instruction: str) -> dict:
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
        "action_mode": config.action_mode,
        "instruction": instruction,
        # the training demos' scene seeds, in mask order: what `craft eval --split train`
        # rolls out (validation demos excluded)
        "train_seeds": demo_seeds(info.path, info.train_demos),
    }


def demo_seeds(path: Path, names: tuple[str, ...]) -> list[int]:
    """The ``seed`` attribute of each demo ``names`` of the dataset file ``path``."""
    import h5py

    with h5py.File(path, "r") as f:
        return [int(f[f"{schema.DATA}/{n}"].attrs["seed"]) for n in names]
