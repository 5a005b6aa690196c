"""Physics checks that return what they measure: the tests assert on it, benchmarks/physics.py
prints it. No stage imports this module."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from stages.sim import robot, scene
from stages.sim.contact import contact_joint_torque
from stages.sim.follower import Follower
from stages.sim.kinematics import GRIPPER_DOWN, Kinematics


def model_agreement(payload: robot.Payload | None, poses: int,
                    seed: int = 0) -> tuple[np.ndarray, ...]:
    """MuJoCo vs Pinocchio (CRBA, gravity) at ``poses`` random q: ``M_mujoco, M_pinocchio``
    [poses, 9, 9] and ``g_mujoco`` (``qfrc_bias`` at rest), ``g_pinocchio`` [poses, 9]."""
    model = scene.build_model(payload)
    follower = Follower(model, payload)
    pdata = follower.pin_model.createData()
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(poses):
        q = np.r_[robot.HOME_Q + rng.uniform(-0.4, 0.4, 7), rng.uniform(0, 0.04, 2)]
        follower.data.qpos[follower.qpos_idx] = q
        mujoco.mj_forward(model, follower.data)
        M_mj = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, follower.data, M_mj)
        M_pin = pin.crba(follower.pin_model, pdata, q)
        rows.append((M_mj[np.ix_(follower.dof_idx, follower.dof_idx)],
                     np.triu(M_pin) + np.triu(M_pin, 1).T,
                     follower.data.qfrc_bias[follower.dof_idx].copy(),
                     pin.computeGeneralizedGravity(follower.pin_model, pdata, q).copy()))
    return tuple(map(np.array, zip(*rows, strict=True)))


@dataclass(frozen=True)
class TablePress:
    """The observer's ``tau_ext`` and MuJoCo's contact torque (7,), and the tcp Jacobian (6, 7)."""

    tau_ext: np.ndarray
    truth: np.ndarray
    jacobian: np.ndarray

    @property
    def rel_error(self) -> float:
        return float(np.linalg.norm(self.tau_ext - self.truth) / np.linalg.norm(self.truth))

    def force(self, tau: np.ndarray) -> np.ndarray:
        """The force at the tcp [N] (3,) that explains the joint torques ``tau``."""
        return np.linalg.lstsq(self.jacobian.T, tau, rcond=None)[0][:3]


def press_on_the_table() -> TablePress:
    """The bare arm, gripper down, ramps its set point from 3 cm above the table to 1 cm into it
    over 1 s and holds it for 1.5 s."""
    follower = Follower(scene.build_model(None), None)
    kin = Kinematics(follower.pin_model)
    q0 = np.r_[robot.HOME_Q, 0.02, 0.02]
    q_up = kin.solve(q0, np.array([0.5, 0.0, 0.03]), GRIPPER_DOWN, iters=200)[:7]
    q_down = kin.solve(q0, np.array([0.5, 0.0, -0.01]), GRIPPER_DOWN, iters=200)[:7]
    follower.reset(q_up, 0.02)
    for k in range(2500):
        s = min(1.0, k / 1000)
        follower.step((1 - s) * q_up + s * q_down, np.zeros(7), np.zeros(7), 0.02)
    truth = contact_joint_torque(follower.model, follower.data, follower.dof_idx[:7])
    return TablePress(follower.tau_ext.copy(), truth, kin.jacobian(follower.q))


def sine_tracking(duration_s: float, amp_rad: float = 0.3, freq_hz: float = 0.5) -> float:
    """Track ``amp·sin(2πft)`` about the home pose on every joint, bare arm, under the impedance
    law; the command of time t is compared with q at t + dt. -> max |error| [rad]."""
    follower = Follower(scene.build_model(None), None)
    w, dt = 2 * np.pi * freq_hz, follower.model.opt.timestep
    follower.reset(robot.HOME_Q, 0.02)
    follower.data.qvel[follower.dof_idx[:7]] = amp_rad * w  # start on the trajectory
    err = 0.0
    for k in range(round(duration_s / dt)):
        t = k * dt
        follower.step(robot.HOME_Q + amp_rad * np.sin(w * t),
                      amp_rad * w * np.cos(w * t) * np.ones(7),
                      -amp_rad * w * w * np.sin(w * t) * np.ones(7), 0.02)
        if not np.all(np.isfinite(follower.q)):
            return float("inf")
        err = max(err, float(np.abs(follower.q[:7]
                                    - (robot.HOME_Q + amp_rad * np.sin(w * (t + dt)))).max()))
    return err
