"""Cost of one controlled 1 kHz step (impedance controller + observer + mj_step) against a
bare ``mj_step`` of the same world, measured in the same run, with its breakdown.

    python benchmarks/control_step.py [--chunk 100] [--repeats 300] [--json]

The arm tracks a sine on every joint (so the state changes each step, as in use). Each part is
timed alone over the same states; "bookkeeping" is what the whole step costs beyond its parts
(reading the state, checking that the terms are current, writing the controls, the Python
between the calls). Times are the thread's CPU
time (``time.thread_time``), not wall time, so other processes on a busy machine do not count;
the parts are timed in short chunks, interleaved, many times, and the best chunk of each kept.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    import mujoco

    from stages.sim import robot, scene
    from stages.sim.control import impedance_kernel
    from stages.sim.follower import Follower
    from stages.sim.observer import observer_kernel
    from stages.tasks import get_task

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000, help="length of the trajectory")
    parser.add_argument("--chunk", type=int, default=100, help="steps timed at once")
    parser.add_argument("--repeats", type=int, default=300, help="chunks timed per part")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    task = get_task("shaft_in_hole")
    model = scene.build_model(task.payload, lambda spec: task.add_objects(spec, "nominal"))
    follower = Follower(model, task.payload)
    dt = model.opt.timestep
    t = np.arange(args.steps) * dt
    w = 2 * np.pi * 0.5  # [rad/s]
    amp = 0.1  # [rad]
    q_des = robot.HOME_Q + amp * np.sin(w * t)[:, None]
    qd_des = amp * w * np.cos(w * t)[:, None] * np.ones(7)
    qdd_des = -amp * w * w * np.sin(w * t)[:, None] * np.ones(7)

    # the states a controlled run visits, for timing the parts alone
    follower.reset(robot.HOME_Q, 0.01)
    states = []
    for k in range(args.steps):
        follower.step(q_des[k], qd_des[k], qdd_des[k], 0.01)
        states.append((follower.q.copy(), follower.qd.copy(), follower.data.qfrc_actuator[:9].copy()))
    terms, controller, observer = follower.terms, follower.controller, follower.observer

    # Timed in short chunks, many times, interleaved: the best chunk of each measures the step
    # itself, whatever else the machine did meanwhile. The bare chunk starts from a copy of the
    # controlled run's state and controls, so both step the same world in the same state.
    bare_data = mujoco.MjData(model)
    m, n = terms.mass, terms.nonlinear
    gains, tau_out = controller.gains, np.zeros(7)
    obs_state, mass_prev = observer.state.copy(), observer.mass_prev.copy()
    chunk = args.chunk

    def bare(k0: int) -> None:
        for _ in range(chunk):
            mujoco.mj_step(model, bare_data)

    def controlled(k0: int) -> None:
        for k in range(k0, k0 + chunk):
            follower.step(q_des[k], qd_des[k], qdd_des[k], 0.01)

    def dynamics(k0: int) -> None:
        for q, qd, _ in states[k0: k0 + chunk]:
            terms.compute(q, qd)

    def control_law(k0: int) -> None:  # the compiled law alone
        q, qd, _ = states[k0]
        for k in range(k0, k0 + chunk):
            impedance_kernel(m, n, q, q_des[k], qd_des[k], qdd_des[k], qd, gains, tau_out)

    def observer_law(k0: int) -> None:
        _, qd, tau = states[k0]
        for _ in range(chunk):
            observer_kernel(m, n, qd, tau, obs_state, mass_prev, observer.gain, observer.dt_s,
                            False)

    parts = {"bare mj_step": bare, "controlled step": controlled,
             "  rigid-body terms (pinocchio)": dynamics, "  controller law": control_law,
             "  observer law": observer_law}
    best = dict.fromkeys(parts, np.inf)
    follower.reset(robot.HOME_Q, 0.01)
    for r in range(args.repeats):
        k0 = (r * chunk) % (args.steps - chunk)
        if k0 == 0:
            follower.reset(robot.HOME_Q, 0.01)
        mujoco.mj_copyData(bare_data, model, follower.data)
        for name, fn in parts.items():
            start = time.thread_time()
            fn(k0)
            best[name] = min(best[name], (time.thread_time() - start) / chunk)
    base, whole = best["bare mj_step"], best["controlled step"]
    best["  bookkeeping"] = whole - sum(best[n] for n in parts if n.startswith("  ")) - base
    if args.json:
        print(json.dumps({"us_per_step": {n.strip(): round(c * 1e6, 2) for n, c in best.items()},
                          "ratio": round(whole / base, 3)}))
        return
    print(f"{'':32}{'us/step':>10}{'x mj_step':>10}")
    order = ["bare mj_step", "controlled step", "  rigid-body terms (pinocchio)",
             "  controller law", "  observer law", "  bookkeeping"]
    for name in order:
        print(f"{name:32}{best[name] * 1e6:10.1f}{best[name] / base:10.2f}")
    print(f"ratio controlled / bare: {whole / base:.2f}; "
          f"real-time factor of the controlled loop: {1e-3 / whole:.1f}x")


if __name__ == "__main__":
    main()
