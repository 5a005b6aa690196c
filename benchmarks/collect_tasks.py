"""Time to collect demonstrations per task on this machine, and the operator's success rate.

    python benchmarks/collect_tasks.py [--episodes 50] [--seed 0] [--workers 2] [--tasks a,b]
                                       [--camera-size 96] [--json]

Runs the real collect stage (teleop, rendering both cameras, raw files) in a temporary directory
for every task of the registry and prints one row per task: episodes, the operator's success,
simulated seconds, wall seconds and the real-time factor per worker
(simulated seconds / (wall seconds x workers); 1.0 = each worker keeps up with real time).
``--seed`` picks the first episode seed (seeds ``seed .. seed + episodes - 1`` of the
collection stream): report success on seeds that played no part in tuning the operators.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from stages import collect
    from stages.tasks import TASKS

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--camera-size", type=int, default=96)
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--json", action="store_true", help="print one JSON object at the end")
    args = parser.parse_args()

    rows = {}
    if not args.json:
        print(f"{'task':18}{'episodes':>9}{'success':>9}{'sim s':>8}{'wall s':>8}"
              f"{'RTF/worker':>11}   (seeds {args.seed}..{args.seed + args.episodes - 1}, "
              f"{args.workers} workers, {os.cpu_count()} cores)", flush=True)
    for name in args.tasks.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            config = collect.CollectConfig(task=name, episodes=args.episodes, seed=args.seed,
                                           camera_size=args.camera_size)
            start = time.perf_counter()
            collect.run(config, {}, Path(tmp), workers=args.workers)
            wall = time.perf_counter() - start
            summary = json.loads((Path(tmp) / "summary.json").read_text())
        rtf = summary["sim_s"] / (wall * args.workers)
        rows[name] = {"episodes": summary["episodes"], "success_rate": summary["success_rate"],
                      "seeds": [args.seed, args.seed + args.episodes - 1],
                      "sim_s": round(summary["sim_s"], 1), "wall_s": round(wall, 1),
                      "workers": args.workers, "rtf_per_worker": round(rtf, 3)}
        if not args.json:
            print(f"{name:18}{summary['episodes']:9d}{summary['success_rate']:9.0%}"
                  f"{summary['sim_s']:8.0f}{wall:8.0f}{rtf:11.2f}", flush=True)
    if args.json:
        print(json.dumps({"tasks": rows, "cores": os.cpu_count()}))


if __name__ == "__main__":
    main()
