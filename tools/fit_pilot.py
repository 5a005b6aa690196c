"""A validation pilot outside the cache: settings a recipe cannot vary yet (the features stage's
augmentation copies, a base pretrained with another setting), run through the stages' own
Python API on cached inputs, rolled out on the validation scenes only (never the eval seeds).

    python tools/fit_pilot.py OUT --dataset .craft/convert/<key> --base .craft/pretrain/<key>
        [--corpus .craft/convert/<key> --pretrain-shift 0] [--copies 4] [--steps 9600]
        [--variant base] [--obs-steps 1] [--proprio robot0_joint_pos+robot0_command_offset]
        [--precision bf16] [--action-steps 4]

With --corpus a new base is pretrained first (recipes/fit.toml's pretraining, its image
shift set by --pretrain-shift) in place of --base. The fine-tune is recipes/fit.toml's (frozen
encoder, ee actions, per-offset normalisation, snapshots at 6 checkpoints), its architecture
the base's (``stages.train.base_settings``, as ``craft train --base``), with the variant, the
observation history and the proprioception given. Prints the validation successes at each of
the 6 checkpoints (the learning curve), then the training scenes' of the final policy.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--base", type=Path, default=None)
    parser.add_argument("--corpus", type=Path, default=None)
    parser.add_argument("--pretrain-shift", type=int, default=4)
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--steps", type=int, default=9600)
    parser.add_argument("--variant", default="base")
    parser.add_argument("--obs-steps", type=int, default=1)
    parser.add_argument("--proprio", default="", help="in place of the variant's (TrainConfig)")
    parser.add_argument("--precision", default="fp32", help="the fine-tune's (TrainConfig)")
    parser.add_argument("--action-steps", type=int, default=8, help="executed of each chunk")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from stages import evaluate, features
    from stages.pretrain import PretrainConfig
    from stages.pretrain import run as pretrain
    from stages.train import TrainConfig, base_settings
    from stages.train import run as train

    def stage(name: str) -> Path:
        path = args.out / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    ee: dict[str, Any] = {"action_mode": "ee", "action_norm": "per_offset"}
    base = args.base
    if args.corpus is not None:
        base = stage("base")
        if not (base / "model.safetensors").is_file():
            pretrain(PretrainConfig(steps=8000, aux_pose_weight=1.0, image_shift=args.pretrain_shift,
                                    **ee), {"datasets": [args.corpus]}, base, threads=1)
    if base is None:
        parser.error("give --base or --corpus")
    feats = stage("features")
    if not (feats / "summary.json").is_file():
        features.run(features.FeaturesConfig(copies=args.copies),
                     {"dataset": args.dataset, "base": base}, feats, threads=1)
    policy = stage("train")
    if not (policy / "model.safetensors").is_file():
        config = TrainConfig(**{**ee, **base_settings(base, head=True)}, variant=args.variant,
                             steps=args.steps, encoder="frozen", snapshots=True, checkpoints=6,
                             obs_steps=args.obs_steps, proprio=args.proprio,
                             precision=args.precision)
        train(config, {"dataset": args.dataset, "base": base, "features": feats}, policy,
              threads=1)
    every = args.steps // 6
    for split, snapshot in (*(("valid", k * every) for k in range(1, 6)), ("valid", 0),
                            ("train", 0)):
        out = stage(f"eval_{split}_{snapshot or args.steps}")
        evaluate.run(evaluate.EvalConfig(split=split, trials=20, videos=0, snapshot=snapshot,
                                                action_steps=args.action_steps),
                     {"checkpoint": policy}, out)
        result = json.loads((out / "results.json").read_text())
        print(f"{split} scenes, step {snapshot or args.steps}: "
              f"{result['successes']}/{result['trials']}", flush=True)


if __name__ == "__main__":
    main()
