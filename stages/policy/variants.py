"""The experimental grid as data: backbones (``POLICIES``), variants (``VARIANTS``) and the
action modes a chunk can be predicted in (``ACTION_MODES``, :mod:`stages.policy.dataset`).

Torch-free, so the CLI can list the names without importing torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from stages.common.errors import BadInput, UnknownName

# what a chunk is written in (stages.policy.actions): absolute joint targets as recorded;
# relative: minus the last command sent before the observation; measured: minus the joints
# measured at it; ee: the tool poses the commands place the tcp at, in the measured tool frame
ACTION_MODES = ("absolute", "relative", "measured", "ee")
ACTION_NORMS = ("pooled", "per_offset")  # one mean/std per action dimension, or per (offset, dim)

# proprioception the policy derives from the recorded streams instead of reading a stored one:
# the last command sent before the observation minus the joints measured at it (7) [rad], the
# impedance spring's stretch (times its stiffness, the torque the controller pushes with);
# a_{k-1} − q_k in training (stages.policy.dataset), last command − q at every rollout step
COMMAND_OFFSET_KEY = "robot0_command_offset"
DERIVED_KEYS = {COMMAND_OFFSET_KEY: 7}


@dataclass(frozen=True)
class Variant:
    """One row of the experimental grid: which proprioception, and whether the VIB is on.

    A new variant is a new row (e.g. ``vib``: vib=True, proprio q; ``force``: vib=False,
    proprio τ); a new *kind* of change (FACTR's image blur) is a new field here, read by
    the training loop.
    """

    name: str
    vib: bool  # bottleneck (with the λ(t) KL curriculum) on the fused vision-language features
    proprio: str  # HDF5 obs key fed as the proprioception token (several joined by "+")
    blur: bool = False  # FACTR's curriculum: training images blurred, σ decaying to 0


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        # the paper's CRAFT: joint torque replaces the joint positions as proprioception
        Variant("craft", vib=True, proprio="robot0_joint_torque"),
        # CRAFT that also knows where the arm is: for absolute action targets, which a
        # torque-only policy would have to regress from the images
        Variant("craft-q", vib=True, proprio="robot0_joint_torque+robot0_joint_pos"),
        Variant("base", vib=False, proprio="robot0_joint_pos"),
        Variant("vib", vib=True, proprio="robot0_joint_pos"),  # ablation: + VIB
        Variant("force", vib=False, proprio="robot0_joint_torque"),  # ablation: + force only
        # FACTR baseline: torque as a token, no VIB, vision blurred by a decaying curriculum
        Variant("factr", vib=False, proprio="robot0_joint_torque", blur=True),
        # upper bound: base + the object's true pose in the tool frame (simulation state, no
        # sensor gives it): how much of a failure is perception
        Variant("privileged", vib=False, proprio="robot0_joint_pos+privileged_object_pose"),
        # the same upper bound with torque beside it: what force adds once perception is solved
        Variant("privileged-force", vib=False,
                proprio="robot0_joint_torque+robot0_joint_pos+privileged_object_pose"),
    )
}

# backbones (action heads, stages.policy.heads): π0-style flow matching, RDT-style diffusion
# transformer, ACT-style chunking decoder (the FACTR baseline's backbone)
# the backbones (action heads); stages.policy.heads.register_head adds one
POLICIES: list[str] = ["flow", "diffusion", "act"]


def get_variant(name: str, proprio: str = "") -> Variant:
    """The variant called ``name``, its proprioception replaced by ``proprio`` if given (a
    training's ``proprio`` setting), or extended by it where it starts with the join ("+a+b":
    the variant's keys, then a and b); UnknownName listing the variants otherwise."""
    if name not in VARIANTS:
        raise UnknownName("variant", name, VARIANTS)
    variant = VARIANTS[name]
    if not proprio:
        return variant
    return dataclasses.replace(variant, proprio=with_proprio(variant.proprio, proprio))


def with_proprio(own: str, proprio: str) -> str:
    """A variant's proprioception spec ``own`` under a ``proprio`` setting: replaced by it, or
    with its keys appended where it starts with the join ("+robot0_joint_vel"); a key the
    variant has already is not added twice."""
    from stages.data.schema import PROPRIO_JOIN

    if not proprio.startswith(PROPRIO_JOIN):
        return proprio
    keys = list(own.split(PROPRIO_JOIN))
    keys += [k for k in proprio[len(PROPRIO_JOIN):].split(PROPRIO_JOIN) if k not in keys]
    return PROPRIO_JOIN.join(keys)


def proprio_keys(spec: str) -> tuple[str, ...]:
    """The keys of a proprioception spec ("robot0_joint_pos+robot0_command_offset"): stored obs
    keys (``stages.data.schema.OBS_LOWDIM_KEYS``) and derived ones (``DERIVED_KEYS``);
    BadInput naming the known ones otherwise."""
    from stages.data.schema import OBS_LOWDIM_KEYS, PROPRIO_JOIN

    keys = tuple(spec.split(PROPRIO_JOIN))
    known = {**OBS_LOWDIM_KEYS, **DERIVED_KEYS}
    unknown = [k for k in keys if k not in known]
    if unknown:
        raise BadInput(f"proprioception {spec!r}: unknown obs keys {unknown}; "
                       f"known {', '.join(known)}")
    return keys


def proprio_dim(spec: str) -> int:
    """Width of the proprioception vector: the keys' widths, concatenated in order."""
    from stages.data.schema import OBS_LOWDIM_KEYS

    return sum({**OBS_LOWDIM_KEYS, **DERIVED_KEYS}[k] for k in proprio_keys(spec))


def check_streams(variant: Variant, missing: Sequence[str], dataset: str,
                  extra: Sequence[str] = ()) -> None:
    """BadInput naming the first obs key ``variant`` needs (its proprioception, and ``extra``:
    e.g. an auxiliary target) that the dataset lacks (``missing``: its missing streams,
    ``stages.data.schema``), before any training step."""
    if not missing:
        return
    for key in (*proprio_keys(variant.proprio), *extra):
        if key in missing:
            fix = ("; it is pretraining's auxiliary target: aux_pose_weight = 0 "
                   "(--aux-pose-weight 0) pretrains without it" if key in extra else "")
            raise BadInput(f"variant {variant.name} needs obs '{key}', which {dataset} lacks "
                           f"(missing streams: {', '.join(missing)}){fix}")


def check_policy(name: str) -> str:
    if name not in POLICIES:
        raise UnknownName("policy", name, POLICIES)
    return name
