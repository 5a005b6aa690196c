"""The experimental grid as data: backbones (``POLICIES``), variants (``VARIANTS``) and the
action modes a chunk can be predicted in (``ACTION_MODES``, :mod:`stages.policy.dataset`).

Torch-free, so the CLI can list the names without importing torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from stages.common.errors import BadInput, UnknownName

# what a chunk is written in (stages.policy.actions): absolute joint targets as recorded;
# relative: minus the last command sent before the observation; measured: minus the joints
# measured at it; ee: the tool poses the commands place the tcp at, in the measured tool frame
ACTION_MODES = ("absolute", "relative", "measured", "ee")
ACTION_NORMS = ("pooled", "per_offset")  # one mean/std per action dimension, or per (offset, dim)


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
POLICIES = ("flow", "diffusion", "act")


def get_variant(name: str) -> Variant:
    """The variant called ``name``; UnknownName listing the variants otherwise."""
    if name not in VARIANTS:
        raise UnknownName("variant", name, VARIANTS)
    return VARIANTS[name]


def check_streams(variant: Variant, missing: Sequence[str], dataset: str,
                  extra: Sequence[str] = ()) -> None:
    """BadInput naming the first obs key ``variant`` needs (its proprioception, and ``extra``:
    e.g. an auxiliary target) that the dataset lacks (``missing``: its missing streams,
    ``stages.data.schema``), before any training step."""
    if not missing:
        return
    from stages.data.schema import proprio_keys  # h5py, numpy: not when the CLI lists names

    for key in (*proprio_keys(variant.proprio), *extra):
        if key in missing:
            raise BadInput(f"variant {variant.name} needs obs '{key}', which {dataset} lacks "
                           f"(missing streams: {', '.join(missing)})")


def check_policy(name: str) -> str:
    if name not in POLICIES:
        raise UnknownName("policy", name, POLICIES)
    return name
