"""The physics figures the README quotes, measured: model agreement, tracking, observer error.

    python benchmarks/physics.py
"""

from __future__ import annotations

import numpy as np


def main() -> None:
    import mujoco
    import pinocchio as pin

    from stages import robot, world
    from stages.contact import contact_joint_torque
    from stages.kinematics import GRIPPER_DOWN, Kinematics
    from stages.sim import Follower
    from stages.tasks import get_task

    task = get_task("shaft_in_hole")
    model = world.build_model(task.payload)
    f = Follower(model, task.payload)
    pdata = f.pin_model.createData()
    rng = np.random.default_rng(0)
    dM = dg = 0.0
    for _ in range(20):
        q = np.r_[robot.HOME_Q + rng.uniform(-0.4, 0.4, 7), rng.uniform(0, 0.04, 2)]
        f.data.qpos[f.qpos_idx] = q
        mujoco.mj_forward(model, f.data)
        M = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, f.data, M)
        Mp = pin.crba(f.pin_model, pdata, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        dM = max(dM, np.abs(M[np.ix_(f.dof_idx, f.dof_idx)] - Mp).max())
        g = pin.computeGeneralizedGravity(f.pin_model, pdata, q)
        dg = max(dg, np.abs(f.data.qfrc_bias[f.dof_idx] - g).max())
    print(f"Pinocchio vs MuJoCo (with the shaft payload), 20 random q: "
          f"max |dM| {dM:.1e} kg m^2, max |dg| {dg:.1e} N m")

    f = Follower(world.build_model(None), None)
    w, amp, dt = 2 * np.pi * 0.5, 0.3, f.model.opt.timestep
    f.reset(robot.HOME_Q, 0.02)
    f.data.qvel[f.dof_idx[:7]] = amp * w
    err = 0.0
    for k in range(4000):
        t = k * dt
        f.step(robot.HOME_Q + amp * np.sin(w * t), amp * w * np.cos(w * t) * np.ones(7),
               -amp * w * w * np.sin(w * t) * np.ones(7), 0.02)
        err = max(err, np.abs(f.q[:7] - (robot.HOME_Q + amp * np.sin(w * (t + dt)))).max())
    print(f"tracking a 0.3 rad 0.5 Hz sine on all joints for 4 s: max error {err * 1e3:.3f} mrad")

    kin = Kinematics(f.pin_model)
    q0 = np.r_[robot.HOME_Q, 0.02, 0.02]
    q_up = kin.solve(q0, np.array([0.5, 0.0, 0.03]), GRIPPER_DOWN, iters=200)[:7]
    q_dn = kin.solve(q0, np.array([0.5, 0.0, -0.01]), GRIPPER_DOWN, iters=200)[:7]
    f.reset(q_up, 0.02)
    for k in range(2500):
        s = min(1.0, k / 1000)
        f.step((1 - s) * q_up + s * q_dn, np.zeros(7), np.zeros(7), 0.02)
    truth = contact_joint_torque(f.model, f.data, f.dof_idx[:7])
    J = kin.jacobian(f.q)
    F_est = np.linalg.lstsq(J.T, f.tau_ext, rcond=None)[0][:3]
    F_true = np.linalg.lstsq(J.T, truth, rcond=None)[0][:3]
    rel = np.linalg.norm(f.tau_ext - truth) / np.linalg.norm(truth)
    print(f"press on the table: MuJoCo contact force {np.linalg.norm(F_true):.1f} N, "
          f"observer {np.linalg.norm(F_est):.1f} N; joint-torque error {rel * 100:.2f}%")


if __name__ == "__main__":
    main()
