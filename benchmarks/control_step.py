"""Cost of one controlled 1 kHz step (impedance controller + observer + mj_step) against a
bare ``mj_step`` of the same world, measured in the same run.

    python benchmarks/control_step.py [--steps 5000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    import mujoco

    from stages.sim import robot, scene
    from stages.sim.follower import Follower
    from stages.tasks import get_task

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    task = get_task("shaft_in_hole")
    model = scene.build_model(task.payload, lambda spec: task.add_objects(spec, "nominal"))
    follower = Follower(model, task.payload)
    q_des = robot.HOME_Q.copy()
    zero = np.zeros(7)

    def bare() -> None:
        for _ in range(args.steps):
            mujoco.mj_step(model, follower.data)

    def controlled() -> None:
        for _ in range(args.steps):
            follower.step(q_des, zero, zero, 0.01)

    results = {}
    for name, fn in (("bare mj_step", bare), ("controlled step", controlled)):
        best = np.inf
        for _ in range(args.repeats):
            follower.reset(robot.HOME_Q, 0.01)
            start = time.perf_counter()
            fn()
            best = min(best, (time.perf_counter() - start) / args.steps)
        results[name] = best
    base = results["bare mj_step"]
    print(f"{'':18}{'us/step':>10}{'ratio':>8}")
    for name, cost in results.items():
        print(f"{name:18}{cost * 1e6:10.1f}{cost / base:8.2f}")
    print(f"real-time factor of the controlled loop: {1e-3 / results['controlled step']:.1f}x")


if __name__ == "__main__":
    main()
