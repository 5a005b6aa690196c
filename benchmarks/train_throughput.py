"""Training throughput per backbone, and the share of the step spent assembling the batch
(windows, random shift, FACTR blur) versus computing (noise draws, host→device copy, forward,
backward, AdamW), both measured in the same run by the train stage's own per-step timers.

    python benchmarks/train_throughput.py [--steps 30] [--batch-size 32] [--image-size 96]
        [--dataset PATH/dataset.hdf5] [--device auto] [--threads N] [--variant craft]

Without --dataset it writes a synthetic one (the tests' generator) of --demos demos at
--image-size px. The first steps of each run are dropped as warm-up.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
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
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--variant", default="craft")
    parser.add_argument("--policies", default="flow,diffusion,act")
    args = parser.parse_args()

    from stages.policy.trainer import resolve_device
    from stages.train import TrainConfig, run

    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from policy_data import make_dataset  # the tests' synthetic dataset

            dataset = make_dataset(Path(tmp) / "dataset.hdf5", demos=args.demos, steps=100,
                                   size=args.image_size)
        from stages.data.schema import validate_dataset
        from stages.policy.dataset import load_demos

        info = validate_dataset(dataset)
        n_text = len(load_demos(info.path, info.train_demos, "robot0_joint_pos").instructions)
        embeddings = np.random.default_rng(0).normal(size=(n_text, 384)).astype(np.float32)
        device = resolve_device(args.device)
        rows = []
        for policy in args.policies.split(","):
            config = TrainConfig(policy=policy, variant=args.variant, steps=args.steps,
                                 batch_size=args.batch_size, chunk=args.chunk, checkpoints=1,
                                 reliance_windows=2)
            out = Path(tmp) / policy
            t0 = time.perf_counter()
            run(config, {"dataset": dataset}, out, threads=args.threads, device=str(device),
                embeddings=embeddings)
            total_s = time.perf_counter() - t0
            records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
            timed = records[args.warmup:]
            data_s = sum(r["data_s"] for r in timed)
            compute_s = sum(r["compute_s"] for r in timed)
            summary = json.loads((out / "summary.json").read_text())
            rows.append((policy, summary["params"], len(timed) * args.batch_size
                         / (data_s + compute_s), data_s / (data_s + compute_s),
                         1e3 * (data_s + compute_s) / len(timed), total_s))

    print(f"device {device}, variant {args.variant}, batch {args.batch_size}, chunk "
          f"{args.chunk}, {info.image_size} px images, {len(timed)} timed steps per backbone")
    print(f"{'backbone':<10} {'params':>9} {'samples/s':>10} {'data %':>7} {'compute %':>9} "
          f"{'ms/step':>8} {'run s':>6}")
    for policy, params, sps, share, ms, total_s in rows:
        print(f"{policy:<10} {params:>9,} {sps:>10.1f} {100 * share:>7.1f} "
              f"{100 * (1 - share):>9.1f} {ms:>8.1f} {total_s:>6.1f}")


if __name__ == "__main__":
    main()
