"""Fine-tunes at once (``[train] workers``, ``craft run --jobs``) against one after another:
the machine's samples per second, measured in one run.

    python benchmarks/train_workers.py [--steps 60] [--workers 2] [--policy flow]
        [--encoder frozen|train] [--json]

Ways of spending the machine on fine-tunes (the encoder of ``recipes/pretrained_cpu.toml``,
frozen on its cached features or, ``--encoder train``, learning on the images as FACTR's;
a synthetic dataset of the tests' generator, batch 32), N = ``--workers``:

- ``alone_1_thread``: one training on one thread;
- ``alone_n_threads``: one on N threads (what a recipe without ``workers`` does);
- ``at_once``: N at once, each in a process of its own on one thread (``[train] workers``);
- ``at_once_n_threads``: N at once on N threads each, the cores shared (``craft run --jobs N``
  over a recipe without ``workers``), under OpenMP's default wait policy (a waiting thread
  spins a while), and ``at_once_n_threads_passive`` the same with ``OMP_WAIT_POLICY=PASSIVE``
  (it sleeps), what ``craft run --jobs`` gives its processes
  (``craft_cli.cache.workers.passive_waits``).

Each training's ms per step comes from the train stage's own timers, the first steps dropped
as warm-up; the machine's samples/s is the sum over the trainings running at once. The
processes at once are spawned with the environment of their row. ``--json``: the rows by
name, ``speedup_at_once_vs_n_threads`` and ``speedup_passive_vs_default``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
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
    """One fine-tune; -> its mean ms per step after the warm-up."""
    prepared, policy, steps, warmup, threads, out, encoder = job
    from stages.train import TrainConfig, run

    config = TrainConfig(policy=policy, variant="craft", steps=steps, batch_size=32,
                         checkpoints=1, reliance_windows=2, encoder=encoder, **ENCODER)
    names = ("dataset", "base", "features") if encoder == "frozen" else ("dataset", "base")
    inputs = {k: Path(prepared[k]) for k in names}
    run(config, inputs, Path(out), threads=threads, device="cpu",
        embeddings=prepared["embeddings"])
    records = [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]
    timed = records[warmup:]
    return 1e3 * sum(r["data_s"] + r["compute_s"] for r in timed) / len(timed)


@contextmanager
def _wait_policy(value: str | None) -> Iterator[None]:
    """Within the block, ``OMP_WAIT_POLICY`` is ``value`` (None: unset) for the processes
    started."""
    saved = os.environ.pop("OMP_WAIT_POLICY", None)
    if value is not None:
        os.environ["OMP_WAIT_POLICY"] = value
    try:
        yield
    finally:
        os.environ.pop("OMP_WAIT_POLICY", None)
        if saved is not None:
            os.environ["OMP_WAIT_POLICY"] = saved


def _at_once(jobs: list[tuple], policy: str | None) -> list[float]:
    """``jobs`` each in a spawned process of its own, all at once, ``OMP_WAIT_POLICY`` =
    ``policy`` in their environment."""
    ctx = multiprocessing.get_context("spawn")
    with _wait_policy(policy), ctx.Pool(len(jobs)) as pool:  # mp.Pool starts them here
        return pool.map(_train, jobs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", default="flow")
    parser.add_argument("--encoder", choices=("frozen", "train"), default="frozen",
                        help="frozen: on cached features (the protocol's flow and diffusion "
                        "runs); train: the encoders learn on the images (FACTR's)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    n, batch = args.workers, 32
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        prepared = _prepare(tmp, args.policy)

        def job(threads: int, name: str) -> tuple:
            return (prepared, args.policy, args.steps, args.warmup, threads, str(tmp / name),
                    args.encoder)

        one = _train(job(1, "alone-1"))
        threaded = _train(job(n, f"alone-{n}"))
        at_once = _at_once([job(1, f"at-once-{i}") for i in range(n)], None)
        shared = _at_once([job(n, f"shared-{i}") for i in range(n)], None)
        passive = _at_once([job(n, f"passive-{i}") for i in range(n)], "PASSIVE")

    def row(trainings: int, threads: int, ms: list[float]) -> dict:
        return {"trainings": trainings, "threads": threads, "ms_per_step": ms,
                "samples_per_s": sum(batch * 1e3 / x for x in ms)}
    rows = {"alone_1_thread": row(1, 1, [one]), f"alone_{n}_threads": row(1, n, [threaded]),
            "at_once": row(n, 1, at_once), f"at_once_{n}_threads": row(n, n, shared),
            f"at_once_{n}_threads_passive": row(n, n, passive)}
    speedup = rows["at_once"]["samples_per_s"] / rows[f"alone_{n}_threads"]["samples_per_s"]
    passive_gain = (rows[f"at_once_{n}_threads_passive"]["samples_per_s"]
                    / rows[f"at_once_{n}_threads"]["samples_per_s"])
    if args.json:
        print(json.dumps({**{k: {**v, "ms_per_step": [round(x, 2) for x in v["ms_per_step"]],
                                 "samples_per_s": round(v["samples_per_s"], 1)}
                             for k, v in rows.items()},
                          "speedup_at_once_vs_n_threads": round(speedup, 2),
                          "speedup_passive_vs_default": round(passive_gain, 2)}))
        return
    print(f"{args.policy}, {args.encoder} encoder (width 64, stride 8), batch {batch}, "
          f"{args.steps - args.warmup} timed steps per training")
    print(f"{'how':<26} {'ms/step (each)':>18} {'machine samples/s':>18}")
    for name, r in rows.items():
        each = ", ".join(f"{x:.1f}" for x in r["ms_per_step"])
        print(f"{name:<26} {each:>18} {r['samples_per_s']:>18.1f}")
    print(f"{n} at once vs one on {n} threads: {speedup:.2f}x the samples per second")
    print(f"{n} at once on {n} threads each, OMP_WAIT_POLICY=PASSIVE vs the default: "
          f"{passive_gain:.2f}x")


if __name__ == "__main__":
    main()
