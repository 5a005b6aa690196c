"""Where a roll_plasticine episode's CPU time goes: MuJoCo's own timers and solver iterations.

    python benchmarks/plasticine_physics.py [--seed 0]

Runs one scripted collection episode (both cameras at 96 px, as collect renders them) and
prints the CPU time per simulated second, the share of MuJoCo's step and of its stages
(collision, constraint solve, the rest of forward), the rest being the controller, the
operator, rendering and bookkeeping, and the constraint solver's mean iterations a step.
"""

from __future__ import annotations

import argparse
import os
import time
from unittest import mock


def main() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    import numpy as np

    from stages.common import seeds
    from stages.sim.env import Env
    from stages.sim.teleop import run_episode
    from stages.tasks import get_task

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    task = get_task("roll_plasticine")
    env = Env(task, "nominal", 96)
    env.reset(args.seed, split="train")
    iterations: list[int] = []
    tick = env.tick

    def counted_tick() -> None:
        tick()
        iterations.append(int(env.data.solver_niter[0]))

    operator = task.make_operator(env, seeds.rng("train", args.seed, seeds.OPERATOR))
    with mock.patch.object(env, "tick", counted_tick):
        cpu = time.process_time()
        run_episode(env, operator)
        cpu = time.process_time() - cpu
    timer = {t: env.data.timer[t].duration for t in (
        mujoco.mjtTimer.mjTIMER_STEP, mujoco.mjtTimer.mjTIMER_POSITION,
        mujoco.mjtTimer.mjTIMER_POS_COLLISION, mujoco.mjtTimer.mjTIMER_CONSTRAINT)}
    step = timer[mujoco.mjtTimer.mjTIMER_STEP]
    print(f"seed {args.seed}: {env.time_s:.1f} s simulated, {cpu / env.time_s:.2f} CPU s per "
          f"simulated s (MuJoCo's timers on), success {env.success()}")
    print(f"  mj_step             {step / cpu:6.1%} of the CPU")
    print(f"    constraint solve  {timer[mujoco.mjtTimer.mjTIMER_CONSTRAINT] / cpu:6.1%}")
    print(f"    collision         {timer[mujoco.mjtTimer.mjTIMER_POS_COLLISION] / cpu:6.1%}")
    other = (step - timer[mujoco.mjtTimer.mjTIMER_CONSTRAINT]
             - timer[mujoco.mjtTimer.mjTIMER_POS_COLLISION])
    print(f"    the rest (flex, passive, factorisation, integration) {other / cpu:6.1%}")
    print(f"  outside mj_step     {1 - step / cpu:6.1%} (control, operator, rendering)")
    print(f"  solver iterations a step: mean {np.mean(iterations):.1f}, max {max(iterations)} "
          f"(cap {env.model.opt.iterations})")


if __name__ == "__main__":
    main()
