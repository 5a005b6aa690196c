"""Action spaces: what a policy's chunk is expressed in, and how it becomes the commands of the
action contract (:mod:`stages.sim.command`).

Every mode predicts the chunk of commands a_k .. a_{k+H-1} sent at and after the observation
o_k; they differ in the frame the joints' part is written in (the finger opening [m] is always
absolute, the chunk's last entry):

    absolute   q_d (7) [rad] as recorded                                   A = 8
    relative   q_d − a_{k-1}: from the last command sent                   A = 8
    measured   q_d − q_k: from the joints measured at the observation      A = 8
    ee         the tool pose each command places the tcp at, relative to   A = 7
               the measured tool pose at o_k, in the tool's frame:
               (p (3) [m], rotation vector (3) [rad]) of  tcp_k⁻¹ · tcp(q_d)

``ee`` is robomimic's and Diffusion Policy's convention: the policy says where the tool goes in
the frame the wrist camera sees, and the executor turns each pose into joint targets with the
damped least-squares IK the teleoperation leader uses (:meth:`Kinematics.solve`), warm-started
from the last command, so the policy need not learn the arm's inverse kinematics across the
workspace. Forward kinematics of the tcp does not depend on the payload, so one payload-free
Pinocchio model serves every task.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from stages.policy.variants import ACTION_MODES

NQ = 7  # arm joints
IK_ITERS = 20  # the teleoperation leader's (stages.sim.teleop)


def action_dim(mode: str) -> int:
    """Width of one chunk entry in ``mode``: 7 for ``ee`` (pose 6 + finger), 8 otherwise."""
    check_mode(mode)
    return 7 if mode == "ee" else 8


def check_mode(mode: str) -> str:
    if mode not in ACTION_MODES:
        raise ValueError(f"action mode {mode!r}: known {', '.join(ACTION_MODES)}")
    return mode


# --- rotations, batched (..., 3, 3) <-> (..., 3) ---------------------------------------------
def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """The rotation vectors (..., 3) [rad] of rotation matrices ``R`` (..., 3, 3): the log map,
    exact for angles below π (a chunk's relative turns are a few degrees)."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)  # 2 sin(θ) · axis
    sin = np.sin(angle)
    small = sin < 1e-6
    # θ / (2 sin θ), and its series 1/2 + θ²/12 near 0
    scale = np.where(small, 0.5 + angle**2 / 12.0, angle / (2.0 * np.where(small, 1.0, sin)))
    return skew * scale[..., None]


def matrix_from_rotvec(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors ``w`` (..., 3) [rad] (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    angle = np.linalg.norm(w, axis=-1)
    small = angle < 1e-8
    a = np.where(small, 1.0 - angle**2 / 6.0, np.sin(angle) / np.where(small, 1.0, angle))
    b = np.where(small, 0.5 - angle**2 / 24.0,
                 (1.0 - np.cos(angle)) / np.where(small, 1.0, angle) ** 2)
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


# --- the tcp's forward and inverse kinematics -------------------------------------------------
@cache
def kinematics():
    """One payload-free Pinocchio model of the Panda for the tcp's FK and IK (built once)."""
    from stages.sim.kinematics import Kinematics
    from stages.sim.robot import pinocchio_model

    return Kinematics(pinocchio_model())


def _q9(q7: np.ndarray) -> np.ndarray:
    return np.r_[np.asarray(q7, dtype=np.float64)[:NQ], 0.0, 0.0]


def tool_poses(joints: np.ndarray) -> np.ndarray:
    """The tcp poses (N, 4, 4) (world frame, homogeneous) of joint configurations (N, ≥7)."""
    kin = kinematics()
    out = np.zeros((len(joints), 4, 4))
    out[:, 3, 3] = 1.0
    for i, q in enumerate(np.asarray(joints)):
        out[i, :3, 3], out[i, :3, :3] = kin.tcp(_q9(q))
    return out


def ee_labels(tool: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The poses ``targets`` (..., H, 4, 4) in the frame of ``tool`` (..., 4, 4), as the chunk's
    (p (3), rotation vector (3)) entries (..., H, 6), float32."""
    R_t = tool[..., None, :3, :3]
    p = np.einsum("...ji,...j->...i", R_t, targets[..., :3, 3] - tool[..., None, :3, 3])
    R = np.swapaxes(R_t, -1, -2) @ targets[..., :3, :3]
    return np.concatenate([p, rotvec_from_matrix(R)], axis=-1).astype(np.float32)


def ee_to_joints(chunk: np.ndarray, joint_pos: np.ndarray, last_command: np.ndarray
                 ) -> np.ndarray:
    """An ``ee`` chunk (H, 7) as absolute commands (H, 8): each tool pose, relative to the tcp
    at the measured joints ``joint_pos`` (7,), solved for joint targets by IK warm-started from
    the previous entry's solution (the first from ``last_command`` (≥7,)). float32."""
    kin = kinematics()
    chunk = np.asarray(chunk, dtype=np.float64)
    W_p, W_R = kin.tcp(_q9(joint_pos))
    targets_p = W_p[None] + chunk[:, :3] @ W_R.T  # (H, 3)
    targets_R = W_R[None] @ matrix_from_rotvec(chunk[:, 3:6])  # (H, 3, 3)
    q = _q9(last_command)
    out = np.empty((len(chunk), NQ + 1), np.float32)
    for i in range(len(chunk)):
        q = kin.solve(q, targets_p[i], targets_R[i], iters=IK_ITERS)
        out[i, :NQ] = q[:NQ]
    out[:, NQ] = chunk[:, 6]
    return out


def to_commands(chunk: np.ndarray, mode: str, last_command: np.ndarray | None = None,
                joint_pos: np.ndarray | None = None) -> np.ndarray:
    """A predicted chunk (H, A) in ``mode`` as absolute commands (H, 8), float32: the inverse
    of the labels (``stages.policy.dataset.chunk_actions``). ``last_command`` (≥7,): the last
    command sent (relative, ee: the IK's warm start); ``joint_pos`` (7,): the joints measured
    at the observation the chunk was predicted from (measured, ee)."""
    check_mode(mode)
    if mode in ("relative", "ee") and last_command is None:
        raise ValueError(f"a {mode} chunk needs the last command sent")
    if mode in ("measured", "ee") and joint_pos is None:
        raise ValueError(f"a {mode} chunk needs the measured joint positions")
    if mode == "ee":
        assert joint_pos is not None and last_command is not None  # checked above
        return ee_to_joints(chunk, joint_pos, last_command)
    out = np.array(chunk, dtype=np.float32, copy=True)
    if mode == "absolute":
        return out
    anchor = last_command if mode == "relative" else joint_pos
    out[:, :NQ] += np.asarray(anchor, dtype=np.float32)[:NQ][None]
    return out
