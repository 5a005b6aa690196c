"""The simulated follower arm: MuJoCo is the hardware, Pinocchio the controller's dynamics.

:class:`Follower` owns the ``MjData``; one :meth:`Follower.step` is one 1 kHz control tick:
read the joint state, compute the impedance torque, apply it, ``mj_step``, update the
external-torque observer with the torque the motors actually applied. The rigid-body terms of
the state a step reaches serve both the observer after it and the controller before the next
(:class:`stages.sim.dynamics.RigidBodyTerms`). The arm's state is read through views of ``MjData``
where its entries are contiguous, else gathered into preallocated arrays by a compiled kernel.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.sim import robot, scene
from stages.sim.control import ImpedanceController, as_array, impedance_kernel
from stages.sim.dynamics import RigidBodyTerms, store_if_changed
from stages.sim.observer import MomentumObserver, observer_kernel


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
        self.terms = RigidBodyTerms(self.pin_model)  # shared by controller and observer
        names = [scene.ROBOT_PREFIX + j for j in (*robot.ARM_JOINTS, *robot.FINGER_JOINTS)]
        joint_ids = [model.joint(n).id for n in names]
        self.qpos_idx = np.array([model.jnt_qposadr[j] for j in joint_ids])  # (9,)
        self.dof_idx = np.array([model.jnt_dofadr[j] for j in joint_ids])  # (9,)
        self.motor_idx = np.array([model.actuator(f"{scene.ROBOT_PREFIX}motor_{i}").id
                                   for i in range(1, 8)])
        # the arm's state as views of MjData (never reallocated) when the robot's entries are
        # contiguous; else (a tool's joints between the arm's and the fingers') gathered copies
        q_span, dof_span = _span(self.qpos_idx), _span(self.dof_idx)
        self._gather = q_span is None or dof_span is None
        if self._gather:
            self._q, self._qd, self._applied = np.zeros(9), np.zeros(9), np.zeros(9)
        else:
            self._q, self._qd = self.data.qpos[q_span], self.data.qvel[dof_span]
            self._applied = self.data.qfrc_actuator[dof_span]
        motor_span = _span(self.motor_idx)
        if motor_span is None:
            raise ValueError(f"the arm's motors {self.motor_idx.tolist()} are not the world's "
                             "first, contiguous actuators")
        self._ctrl = self.data.ctrl[motor_span]
        self.tau = self._applied[: robot.NQ_ARM]  # [N m] torque applied in the last step
        self.gripper_idx = model.actuator(f"{scene.ROBOT_PREFIX}gripper").id
        self._finger_cmd = float(self.data.ctrl[self.gripper_idx])  # what ctrl holds
        self.tcp_site = model.site(f"{scene.ROBOT_PREFIX}tcp").id
        self.tau_ext = self.observer.tau_ext[: robot.NQ_ARM]  # [N m] the estimate after the last step (a view)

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
        self.data.ctrl[self.gripper_idx] = self._finger_cmd = finger_m
        self._ctrl[:] = 0.0  # no torque applied yet: self.tau reads 0 until the first step
        self._mj.mj_forward(self.model, self.data)
        self._read()
        self.terms.invalidate()
        self.observer.reset()

    # control -------------------------------------------------------------------------------
    def step(
        self, q_des: np.ndarray, qd_des: np.ndarray, qdd_des: np.ndarray, finger_des_m: float,
    ) -> None:
        """One control tick of ``model.opt.timestep`` (1 ms) toward the joint targets (7,)."""
        # The same laws as ImpedanceController.__call__ and MomentumObserver.update, called as
        # two compiled functions around mj_step (this loop runs 1000 times a simulated second).
        q, qd, terms, obs = self._q, self._qd, self.terms, self.observer
        if self._gather:
            self._read()
        q_des, qd_des, qdd_des = as_array(q_des), as_array(qd_des), as_array(qdd_des)
        # the terms are those the observer computed after the last step unless the state moved
        if not _control_if_current(q, qd, terms.state, terms.mass, terms.nonlinear,
                                   q_des, qd_des, qdd_des, self.controller.gains, self._ctrl):
            self.controller(q, qd, q_des, qd_des, qdd_des, terms.at(q, qd), out=self._ctrl)
        if finger_des_m != self._finger_cmd:
            self.data.ctrl[self.gripper_idx] = self._finger_cmd = finger_des_m
        self._mj.mj_step(self.model, self.data)
        if self._gather:
            self._read()
        terms.compute(q, qd)
        # self._applied (self.tau): the torque the motors applied, after ctrlrange clamping
        _observe_and_record(q, qd, terms.state, terms.mass, terms.nonlinear, self._applied,
                            obs.state, obs.mass_prev, obs.gain, obs.dt_s, not obs.started)
        obs.started = True

    def _read(self) -> None:
        if self._gather:
            data = self.data
            _gather_state(data.qpos, data.qvel, data.qfrc_actuator, self.qpos_idx, self.dof_idx,
                          self._q, self._qd, self._applied)


def _span(index: np.ndarray) -> slice | None:
    """``index`` as a slice if it is a contiguous range, else None."""
    start = int(index[0])
    if np.array_equal(index, np.arange(start, start + len(index))):
        return slice(start, start + len(index))
    return None


@numba.njit(cache=True)
def _control_if_current(q, qd, terms_at, mass, nonlinear, q_des, qd_des, qdd_des,
                        gains, tau_out):  # pragma: no cover - compiled
    """The impedance torque into ``tau_out`` if the terms are of ``q, qd``; else False."""
    for i in range(q.shape[0]):
        if q[i] != terms_at[0, i] or qd[i] != terms_at[1, i]:
            return False
    impedance_kernel(mass, nonlinear, q, q_des, qd_des, qdd_des, qd, gains, tau_out)
    return True


@numba.njit(cache=True)
def _observe_and_record(q, qd, terms_at, mass, nonlinear, tau, observer_state, mass_prev, gain,
                        dt_s, first):  # pragma: no cover - compiled
    """Record the state the terms are of, then one observer step."""
    store_if_changed(q, qd, terms_at)
    observer_kernel(mass, nonlinear, qd, tau, observer_state, mass_prev, gain, dt_s, first)


@numba.njit(cache=True)
def _gather_state(qpos, qvel, qfrc, qpos_idx, dof_idx, q, qd, applied):  # pragma: no cover
    """Gather the arm's joint positions, velocities and applied torque from ``MjData``."""
    for i in range(q.shape[0]):
        q[i] = qpos[qpos_idx[i]]
        qd[i] = qvel[dof_idx[i]]
        applied[i] = qfrc[dof_idx[i]]
