"""Time to collect demonstrations per task on this machine, and the operator's success rate.

    python benchmarks/collect_tasks.py [--episodes 50] [--workers 2] [--tasks a,b]

Runs the real collect stage (teleop, rendering both cameras at 96 px, raw files) in a temporary
directory for every task of the registry, and prints one row per task.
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
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--camera-size", type=int, default=96)
    parser.add_argument("--tasks", default=",".join(TASKS))
    args = parser.parse_args()

    print(f"{'task':18}{'episodes':>9}{'success':>9}{'sim s':>8}{'wall s':>8}{'wall/ep s':>10}"
          f"   ({args.workers} workers, {os.cpu_count()} cores)")
    for name in args.tasks.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            config = collect.CollectConfig(task=name, episodes=args.episodes,
                                           camera_size=args.camera_size)
            start = time.perf_counter()
            collect.run(config, {}, Path(tmp), workers=args.workers)
            wall = time.perf_counter() - start
            summary = json.loads((Path(tmp) / "summary.json").read_text())
        print(f"{name:18}{summary['episodes']:9d}{summary['success_rate']:9.0%}"
              f"{summary['sim_s']:8.0f}{wall:8.0f}{wall / summary['episodes']:10.1f}")


if __name__ == "__main__":
    main()
