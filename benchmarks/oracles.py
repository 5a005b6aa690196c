"""Oracle success rates and torque replay per task and action mode, on fresh demonstrations.

    python benchmarks/oracles.py [--task T ...] [--mode M ...] [--episodes 20] [--seed 100]
        [--workers 2] [--json]

For every task: collect ``--episodes`` scripted demos (train seeds ``seed .. seed+N-1``, 32 px
cameras), convert them, then run every oracle of :mod:`stages.evaluate.oracles` on every demo's scene in
every action mode, through the executor ``craft eval`` uses. Prints a table, or with ``--json``
one object ``{"tasks": {T: {MODE: {"replay": rate, "chunk": rate, "chunk_ensemble": rate,
"state": rate, "torque_rms_nm": [7], "failed": {oracle: [seeds]}}}}, "seeds": [...], ...}``;
``torque_rms_nm`` is the replay's executed minus recorded ``robot0_joint_torque`` [N·m], rms per
joint over every tick of every demo. The default seeds (from 100) are not those the oracles were
debugged on (0-5).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

_ENVS: dict = {}


def _job(job: tuple) -> tuple[bool, list[float], int]:
    """One oracle rollout (in a worker): (success, per-joint squared torque error sum, ticks)."""
    import numpy as np

    from stages.evaluate import oracles
    from stages.sim.env import Env
    from stages.tasks import get_task

    task, dataset, index, oracle, mode = job
    if task not in _ENVS:
        _ENVS.clear()
        _ENVS[task] = Env(get_task(task), render=False)
    _, demos = oracles.read_demos(Path(dataset))
    demo = demos[index]
    result = oracles.run_oracle(_ENVS[task], demo, oracle, mode)
    if oracle != "replay":
        return result.success, [0.0] * 7, 0
    rms, n = oracles.torque_rms(result, demo)
    return result.success, list(np.asarray(rms) ** 2 * n), n


def run_task(task: str, episodes: int, seed: int, workers: int, tmp: Path,
             modes: tuple[str, ...]) -> dict:
    import numpy as np

    from stages import collect, convert
    from stages.common.backends import Runtime, map_jobs
    from stages.evaluate import oracles
    raw = tmp / task / "raw"
    collect.run(collect.CollectConfig(task=task, episodes=episodes, seed=seed, camera_size=32),
                {}, raw, workers=workers)
    dataset = convert.run(convert.ConvertConfig(image_size=16, valid_fraction=0.0),
                          {"raw": raw}, tmp / task / "convert")
    _, demos = oracles.read_demos(dataset)
    jobs = [(task, str(dataset), i, oracle, mode) for mode in modes
            for oracle in oracles.ORACLES for i in range(len(demos))]
    results = list(map_jobs(_job, jobs, Runtime(workers=workers)))
    out: dict = {}
    for mode in modes:
        rec: dict = {"failed": {}}
        for oracle in oracles.ORACLES:
            rows = [(j, r) for j, r in zip(jobs, results, strict=True)
                    if j[3] == oracle and j[4] == mode]
            rec[oracle] = float(np.mean([r[0] for _, r in rows]))
            rec["failed"][oracle] = [demos[j[2]].seed for j, r in rows if not r[0]]
            if oracle == "replay":
                sq = np.sum([r[1] for _, r in rows], axis=0)
                ticks = sum(r[2] for _, r in rows)
                rec["torque_rms_nm"] = [round(float(x), 6) for x in np.sqrt(sq / max(ticks, 1))]
        out[mode] = rec
    out["demos"] = len(demos)
    out["operator_failed_seeds"] = sorted(set(range(seed, seed + episodes))
                                          - {d.seed for d in demos})
    return out


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from stages.policy.variants import ACTION_MODES
    from stages.tasks import TASKS

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", action="append", choices=list(TASKS),
                        help="a task (repeat for several; default: every task)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100, help="first train seed of the demos")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--mode", action="append", choices=list(ACTION_MODES),
                        help="an action mode (repeat for several; default: every mode)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    modes = tuple(args.mode or ACTION_MODES)
    tasks = args.task or list(TASKS)
    report: dict = {"tasks": {}, "seeds": [args.seed, args.seed + args.episodes - 1],
                    "workers": args.workers}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            t0 = time.perf_counter()
            report["tasks"][task] = run_task(task, args.episodes, args.seed, args.workers,
                                             Path(tmp), modes)
            report["tasks"][task]["wall_s"] = round(time.perf_counter() - t0, 1)
            if not args.json:
                _print_task(task, report["tasks"][task])
    report["wall_s"] = round(time.perf_counter() - start, 1)
    if args.json:
        json.dump(report, sys.stdout)
        print()


def _print_task(task: str, rec: dict) -> None:
    from stages.evaluate.oracles import ORACLES

    for mode in (m for m in rec if isinstance(rec[m], dict) and "replay" in rec[m]):
        rates = "  ".join(f"{o} {rec[mode][o]:4.0%}" for o in ORACLES)
        rms = max(rec[mode]["torque_rms_nm"])
        print(f"{task:16} {mode:9} {rates}  torque rms max {rms:.4f} N·m  "
              f"({rec['demos']} demos, {rec['wall_s']:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
