"""Training throughput per backbone on images (the encoders learn) and on a frozen encoder's
cached features (``encoder = "frozen"``, ``stages.features``), as a ratio measured in the same
run, with the share of each step spent assembling the batch (windows, random shift, FACTR blur)
versus computing (noise draws, host→device copy, forward, backward, AdamW), from the train
stage's own per-step timers.

    python benchmarks/train_throughput.py [--steps 30] [--batch-size 32] [--image-size 96]
        [--dataset PATH/dataset.hdf5] [--device auto] [--threads 1] [--variant craft]
        [--cnn-width 64] [--keypoint-stride 8] [--d-model 128] [--precision fp32|bf16]
        [--repeats 1] [--json]

The encoder defaults to the one ``recipes/pretrained_cpu.toml`` pretrains and fine-tunes
(width 64, a 12 x 12 keypoint map); ``--cnn-width 32`` measures the train stage's default
width (stride 8 both). One thread by default: samples per core-second, the figure that says how
many fine-tunes a machine trains at once; a frozen fine-tune's small matrix products gain
little from a second thread while the convolutions do, so ``--threads 2`` shows a lower ratio.

Without --dataset it writes a synthetic one (the tests' generator) of --demos demos at
--image-size px. The frozen runs start from a base pretrained for a few steps on that dataset
(its weights do not change the cost). The first steps of each run are dropped as warm-up.
A variant that blurs the images its encoder learns from (``--variant factr``) has only the
image row: it cannot run on frozen features.
``--json``: ``{"backbones": {policy: {"image_samples_per_s": x, "feature_samples_per_s": y,
"ratio": y / x}}, ...}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5, help="steps left out of the figures")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--chunk", type=int, default=16)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--demos", type=int, default=4)
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per run (default 1: per core)")
    parser.add_argument("--variant", default="craft")
    parser.add_argument("--policies", default="flow,diffusion,act")
    parser.add_argument("--cnn-width", type=int, default=64,
                        help="the camera encoders' width (default: recipes/pretrained_cpu.toml's)")
    parser.add_argument("--keypoint-stride", type=int, default=8,
                        help="the camera encoders' total stride, 8 or 16 (default: "
                        "recipes/pretrained_cpu.toml's)")
    parser.add_argument("--d-model", type=int, default=None,
                        help="the action head's width (default: the train stage's); most of a "
                        "cached-feature step's arithmetic")
    parser.add_argument("--precision", default=None,
                        help="the training forward's arithmetic, fp32 or bf16 (default: the "
                        "train stage's), for both encoders")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs of each mode, interleaved (train, frozen, train, ...); the "
                        "figures are the medians, the spread is printed (this machine's "
                        "step times vary by ±20%% from run to run)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    from stages.policy.trainer import resolve_device
    from stages.policy.variants import get_variant
    from stages.train import TrainConfig, run

    # a variant that blurs the images its encoder learns from (factr) has no frozen row
    modes = ("train",) if get_variant(args.variant).blur else ("train", "frozen")

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from policy_data import make_dataset  # the tests' synthetic dataset

            dataset = make_dataset(Path(tmp) / "dataset.hdf5", demos=args.demos, steps=100,
                                   size=args.image_size)
        from stages.data.validate import validate_dataset
        from stages.policy.dataset import load_demos

        info = validate_dataset(dataset)
        n_text = len(load_demos(info.path, info.train_demos, "robot0_joint_pos").instructions)
        embeddings = np.random.default_rng(0).normal(size=(n_text, 384)).astype(np.float32)
        device = resolve_device(args.device)
        arch = {"cnn_width": args.cnn_width, "keypoint_stride": args.keypoint_stride}
        if args.d_model is not None:  # the head's width: the base's and the fine-tune's
            arch["d_model"] = args.d_model
        speed = {"precision": args.precision} if args.precision else {}
        base, features = (_frozen_inputs(dataset, Path(tmp), embeddings, args, arch)
                          if "frozen" in modes else ({}, {}))
        rows = []
        for policy in args.policies.split(","):
            runs: dict[str, list[dict]] = {mode: [] for mode in modes}
            for repeat in range(args.repeats):
                for mode in modes:
                    config = TrainConfig(policy=policy, variant=args.variant, steps=args.steps,
                                         batch_size=args.batch_size, chunk=args.chunk,
                                         checkpoints=1, reliance_windows=2, encoder=mode,
                                         **arch, **speed)
                    inputs = {"dataset": dataset}
                    if mode == "frozen":
                        inputs.update(base=base[policy], features=features[policy])
                    out = Path(tmp) / f"{policy}-{mode}-{repeat}"
                    run(config, inputs, out, threads=args.threads, device=str(device),
                        embeddings=embeddings)
                    lines = (out / "metrics.jsonl").read_text().splitlines()
                    timed = [json.loads(x) for x in lines][args.warmup:]
                    data_s = sum(r["data_s"] for r in timed)
                    compute_s = sum(r["compute_s"] for r in timed)
                    summary = json.loads((out / "summary.json").read_text())
                    runs[mode].append({"params": summary["params"],
                                       "data_share": data_s / (data_s + compute_s),
                                       "ms_per_step": 1e3 * (data_s + compute_s) / len(timed)})
            row = {"policy": policy}
            for mode, measured in runs.items():
                ms = [m["ms_per_step"] for m in measured]
                median = float(np.median(ms))
                row[mode] = {"params": measured[0]["params"],
                             "samples_per_s": 1e3 * args.batch_size / median,
                             "data_share": float(np.median([m["data_share"] for m in measured])),
                             "ms_per_step": median, "ms_range": (min(ms), max(ms))}
            rows.append(row)

    if args.json:
        print(json.dumps({
            "device": str(device), "variant": args.variant, "batch_size": args.batch_size,
            "image_size": info.image_size, "timed_steps": len(timed),
            "cnn_width": config.cnn_width, "keypoint_stride": config.keypoint_stride,
            "d_model": config.d_model, "precision": config.precision,
            "backbones": {r["policy"]: _json_row(r) for r in rows}}))
        return
    print(f"device {device}, variant {args.variant}, batch {args.batch_size}, chunk "
          f"{args.chunk}, {info.image_size} px images, encoders of width {config.cnn_width} "
          f"and stride {config.keypoint_stride}, head width {config.d_model}, {config.precision}, "
          f"{len(timed)} "
          f"timed steps per run, "
          f"{args.repeats} run(s) of each (medians; ms/step range)")
    print(f"{'backbone':<10} {'encoder':<8} {'params':>9} {'samples/s':>10} {'data %':>7} "
          f"{'ms/step':>8} {'range':>13} {'ratio':>6}")
    for r in rows:
        for encoder in modes:
            x = r[encoder]
            ratio = x["samples_per_s"] / r["train"]["samples_per_s"]
            spread = f"{x['ms_range'][0]:.1f}–{x['ms_range'][1]:.1f}"
            print(f"{r['policy']:<10} {encoder:<8} {x['params']:>9,} {x['samples_per_s']:>10.1f} "
                  f"{100 * x['data_share']:>7.1f} {x['ms_per_step']:>8.1f} {spread:>13} "
                  f"{ratio:>6.1f}")


def _json_row(r: dict) -> dict:
    out = {"image_samples_per_s": round(r["train"]["samples_per_s"], 2),
           "image_ms_per_step": [round(x, 1) for x in r["train"]["ms_range"]],
           "image_data_share": round(r["train"]["data_share"], 3)}
    if "frozen" in r:
        out.update(feature_samples_per_s=round(r["frozen"]["samples_per_s"], 2),
                   ratio=round(r["frozen"]["samples_per_s"] / r["train"]["samples_per_s"], 2),
                   feature_ms_per_step=[round(x, 1) for x in r["frozen"]["ms_range"]],
                   feature_data_share=round(r["frozen"]["data_share"], 3))
    return out


def _frozen_inputs(dataset: Path, tmp: Path, embeddings, args,
                   arch: dict) -> tuple[dict, dict]:
    """Per backbone: a briefly pretrained base and its cached features of ``dataset``."""
    from stages import features
    from stages.pretrain import PretrainConfig
    from stages.pretrain import run as pretrain

    bases, feats = {}, {}
    for policy in args.policies.split(","):
        config = PretrainConfig(policy=policy, steps=2, batch_size=4, chunk=args.chunk,
                                warmup_steps=1, checkpoints=1, reliance_windows=2, **arch)
        bases[policy] = pretrain(config, {"datasets": [dataset]}, tmp / f"base-{policy}",
                                 threads=args.threads, embeddings=embeddings)
        feats[policy] = features.run(features.FeaturesConfig(), {"dataset": dataset,
                                     "base": bases[policy]}, tmp / f"features-{policy}",
                                     threads=args.threads)
    return bases, feats


if __name__ == "__main__":
    main()
