"""Fine-tunes at once (``[train] workers``) against one after another: the machine's samples
per second on cached features, measured in one run.

    python benchmarks/train_workers.py [--steps 60] [--workers 2] [--policy flow] [--json]

Three ways of spending the machine on frozen-encoder fine-tunes (the encoder of
``recipes/pretrained_cpu.toml``, a synthetic dataset of the tests' generator, batch 32):
one training on one thread; one training on ``--workers`` threads (what a recipe without
``workers`` does); ``--workers`` trainings at once, each in a process of its own on one thread
(what ``[train] workers`` does). Each training's ms per step comes from the train stage's own
timers, the first steps dropped as warm-up; the machine's samples/s is the sum over the
trainings running at once. ``--json``: ``{"alone_1_thread": {...}, "alone_n_threads": {...},
"at_once": {...}, "speedup_at_once_vs_n_threads": x}``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ENCODER: dict[str, Any] = {"cnn_width": 64, "keypoint_stride": 8}  # recipes/pretrained_cpu.toml's


def _prepare(tmp: Path, policy: str) -> dict:
    """A synthetic dataset, a briefly pretrained base and its cached features."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from policy_data import make_dataset  # the tests' synthetic dataset

    from stages import features
    from stages.data.validate import validate_dataset
    from stages.policy.dataset import load_demos
    from stages.pretrain import PretrainConfig
    from stages.pretrain import run as pretrain

    dataset = make_dataset(tmp / "dataset.hdf5", demos=4, steps=100, size=96)
    info = validate_dataset(dataset)
    n_text = len(load_demos(info.path, info.train_demos, "robot0_joint_pos").instructions)
    embeddings = np.random.default_rng(0).normal(size=(n_text, 384)).astype(np.float32)
    base = pretrain(PretrainConfig(policy=policy, steps=2, batch_size=4, warmup_steps=1,
                                   checkpoints=1, reliance_windows=2, **ENCODER),
                    {"datasets": [dataset]}, tmp / "base", embeddings=embeddings)
    feats = features.run(features.FeaturesConfig(), {"dataset": dataset, "base": base},
                         tmp / "features")
    return {"dataset": str(dataset), "base": str(base), "features": str(feats),
            "embeddings": embeddings}


def _train(job: tuple) -> float:
    """One frozen fine-tune; -> its mean ms per step after the warm-up."""
    prepared, policy, steps, warmup, threads, out = job
    from stages.train import TrainConfig, run

    config = TrainConfig(policy=policy, variant="craft", steps=steps, batch_size=32,
                         checkpoints=1, reliance_windows=2, encoder="frozen", **ENCODER)
    inputs = {k: Path(prepared[k]) for k in ("dataset", "base", "features")}
    run(config, inputs, Path(out), threads=threads, device="cpu",
        embeddings=prepared["embeddings"])
    records = [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]
    timed = records[warmup:]
    return 1e3 * sum(r["data_s"] + r["compute_s"] for r in timed) / len(timed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", default="flow")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    n, batch = args.workers, 32
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        prepared = _prepare(tmp, args.policy)

        def job(threads: int, name: str) -> tuple:
            return (prepared, args.policy, args.steps, args.warmup, threads, str(tmp / name))

        one = _train(job(1, "alone-1"))
        threaded = _train(job(n, f"alone-{n}"))
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(n) as pool:
            at_once = pool.map(_train, [job(1, f"at-once-{i}") for i in range(n)])
    rows = {
        "alone_1_thread": {"trainings": 1, "threads": 1, "ms_per_step": [one],
                           "samples_per_s": batch * 1e3 / one},
        f"alone_{n}_threads": {"trainings": 1, "threads": n, "ms_per_step": [threaded],
                               "samples_per_s": batch * 1e3 / threaded},
        "at_once": {"trainings": n, "threads": 1, "ms_per_step": at_once,
                    "samples_per_s": sum(batch * 1e3 / ms for ms in at_once)},
    }
    speedup = rows["at_once"]["samples_per_s"] / rows[f"alone_{n}_threads"]["samples_per_s"]
    if args.json:
        print(json.dumps({**{k: {**v, "ms_per_step": [round(x, 2) for x in v["ms_per_step"]],
                                 "samples_per_s": round(v["samples_per_s"], 1)}
                             for k, v in rows.items()},
                          "speedup_at_once_vs_n_threads": round(speedup, 2)}))
        return
    print(f"{args.policy}, frozen encoder (width 64, stride 8), batch {batch}, "
          f"{args.steps - args.warmup} timed steps per training")
    print(f"{'how':<26} {'ms/step (each)':>18} {'machine samples/s':>18}")
    for name, r in rows.items():
        each = ", ".join(f"{x:.1f}" for x in r["ms_per_step"])
        print(f"{name:<26} {each:>18} {r['samples_per_s']:>18.1f}")
    print(f"{n} at once vs one on {n} threads: {speedup:.2f}x the samples per second")


if __name__ == "__main__":
    main()
