"""The simulated follower arm: MuJoCo is the hardware, Pinocchio the controller's dynamics.

:class:`Follower` owns the ``MjData``; one :meth:`Follower.step` is one 1 kHz control tick:
read the joint state, compute the impedance torque, apply it, ``mj_step``, update the
external-torque observer with the torque the motors actually applied.
"""

from __future__ import annotations

import numpy as np

from stages.sim import robot, scene
from stages.sim.control import ImpedanceController
from stages.sim.observer import MomentumObserver


class Follower:
    """The torque-controlled Panda in a compiled world ``model``."""

    def __init__(self, model, payload: robot.Payload | None):
        import mujoco

        self._mj = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        self.pin_model = robot.pinocchio_model(payload)
        self.controller = ImpedanceController(self.pin_model)
        self.observer = MomentumObserver(self.pin_model, dt_s=model.opt.timestep)
        names = [scene.ROBOT_PREFIX + j for j in (*robot.ARM_JOINTS, *robot.FINGER_JOINTS)]
        joint_ids = [model.joint(n).id for n in names]
        self.qpos_idx = np.array([model.jnt_qposadr[j] for j in joint_ids])  # (9,)
        self.dof_idx = np.array([model.jnt_dofadr[j] for j in joint_ids])  # (9,)
        self.motor_idx = np.array([model.actuator(f"{scene.ROBOT_PREFIX}motor_{i}").id
                                   for i in range(1, 8)])
        self.gripper_idx = model.actuator(f"{scene.ROBOT_PREFIX}gripper").id
        self.tcp_site = model.site(f"{scene.ROBOT_PREFIX}tcp").id
        self.tau = np.zeros(robot.NQ_ARM)  # [N m] torque applied in the last step
        self.tau_ext = np.zeros(robot.NQ_ARM)  # [N m] observer estimate after the last step

    # state ---------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """Joint positions [rad, m], shape (9,): arm then fingers."""
        return self.data.qpos[self.qpos_idx]

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities, shape (9,)."""
        return self.data.qvel[self.dof_idx]

    @property
    def tcp_pos(self) -> np.ndarray:
        """W_p_tcp [m], shape (3,)."""
        return self.data.site_xpos[self.tcp_site].copy()

    @property
    def tcp_rot(self) -> np.ndarray:
        """W_R_tcp, shape (3, 3)."""
        return self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def reset(self, q_arm: np.ndarray, finger_m: float) -> None:
        """Place the arm at ``q_arm`` (7,) at rest with both fingers at ``finger_m``."""
        self.data.qpos[self.qpos_idx] = np.r_[q_arm, finger_m, finger_m]
        self.data.qvel[self.dof_idx] = 0.0
        self.data.ctrl[self.gripper_idx] = finger_m
        self._mj.mj_forward(self.model, self.data)
        self.observer.reset()
        self.tau[:] = 0.0
        self.tau_ext[:] = 0.0

    # control -------------------------------------------------------------------------------
    def step(
        self, q_des: np.ndarray, qd_des: np.ndarray, qdd_des: np.ndarray, finger_des_m: float,
    ) -> None:
        """One control tick of ``model.opt.timestep`` (1 ms) toward the joint targets (7,)."""
        data = self.data
        data.ctrl[self.motor_idx] = self.controller(self.q, self.qd, q_des, qd_des, qdd_des)
        data.ctrl[self.gripper_idx] = finger_des_m
        self._mj.mj_step(self.model, data)
        applied = data.qfrc_actuator[self.dof_idx]  # after ctrlrange clamping
        self.tau[:] = applied[: robot.NQ_ARM]
        self.tau_ext[:] = self.observer.update(self.q, self.qd, applied)[: robot.NQ_ARM]
