"""Forward and inverse kinematics of the tcp frame with Pinocchio; rotations; the minimum-jerk
profile every scripted move follows.

IK is damped least squares on the SE(3) log error (Pinocchio's CLIK example), acting on the
7 arm joints only.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin

from stages.sim.robot import NQ_ARM, TCP_FRAME


class Kinematics:
    """FK/IK of ``panda_hand_tcp`` on one Pinocchio model."""

    def __init__(self, model):
        self.model, self.data = model, model.createData()
        self.frame_id = model.getFrameId(TCP_FRAME)

    def tcp(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W_p_tcp [m] (3,), W_R_tcp (3, 3)) at the configuration ``q`` (9,)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        oMf = self.data.oMf[self.frame_id]
        return oMf.translation.copy(), oMf.rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Tcp Jacobian in the world-aligned frame, shape (6, 7): rows (v, w)."""
        J = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id,
                                     pin.LOCAL_WORLD_ALIGNED)
        return J[:, :NQ_ARM]

    def solve(
        self, q0: np.ndarray, W_p_des: np.ndarray, W_R_des: np.ndarray,
        iters: int = 50, tol: float = 1e-7, damping: float = 1e-6,
    ) -> np.ndarray:
        """Joint configuration (9,) placing the tcp at the pose, warm-started from ``q0`` (9,)."""
        oMdes = pin.SE3(W_R_des, W_p_des)
        q = q0.copy()
        for _ in range(iters):
            pin.framesForwardKinematics(self.model, self.data, q)
            iMd = self.data.oMf[self.frame_id].actInv(oMdes)
            err = pin.log6(iMd).vector
            if np.linalg.norm(err) < tol:
                break
            J = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id, pin.LOCAL)
            J = -pin.Jlog6(iMd.inverse()) @ J[:, :NQ_ARM]
            dq = -J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
            q[:NQ_ARM] += dq
            q[:NQ_ARM] = np.clip(q[:NQ_ARM], self.model.lowerPositionLimit[:NQ_ARM],
                                 self.model.upperPositionLimit[:NQ_ARM])
        return q


def felt_force(jacobian: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The wrench at the tcp that explains joint torques ``tau`` (7,): ``pinv(J^T) tau``, (6,)."""
    return np.linalg.lstsq(jacobian.T, tau, rcond=1e-3)[0]


def min_jerk(s: float) -> float:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 at ``s`` clipped to [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation about world z by ``yaw`` [rad]."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation about world y by ``angle`` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def slerp(R0: np.ndarray, R1: np.ndarray, u: float) -> np.ndarray:
    """Rotation a share ``u`` of the way from ``R0`` to ``R1`` (about their relative axis)."""
    rel = R0.T @ R1
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rel.reshape(-1))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    step = np.zeros(4)
    mujoco.mju_axisAngle2Quat(step, vel / max(float(np.linalg.norm(vel)), 1e-12), np.linalg.norm(vel) * u)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, step)
    return R0 @ mat.reshape(3, 3)


def quat_z(yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation about world z by ``yaw`` [rad]."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])  # W_R_tcp with the tool pointing down
