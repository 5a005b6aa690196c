"""Ground truth from MuJoCo's contact solver, for tests and trial metrics only.

The controller, the observer and the policy never read these: the robot knows contact only
through its joint torques.
"""

from __future__ import annotations

import numpy as np


def contact_joint_torque(model, data, dof_idx: np.ndarray) -> np.ndarray:
    """``sum_c J_c^T f_c`` over all contacts, on the dofs ``dof_idx`` [N m]."""
    import mujoco

    tau = np.zeros(model.nv)
    wrench = np.zeros(6)
    jacp = np.zeros((3, model.nv))
    for i in range(data.ncon):
        contact = data.contact[i]
        mujoco.mj_contactForce(model, data, i, wrench)
        f_world = contact.frame.reshape(3, 3).T @ wrench[:3]  # on geom2, from geom1
        for geom, sign in ((contact.geom1, -1.0), (contact.geom2, 1.0)):
            body = model.geom_bodyid[geom]
            if body == 0:
                continue
            mujoco.mj_jac(model, data, jacp, None, contact.pos, body)
            tau += sign * jacp.T @ f_world
    return tau[dof_idx]


def geom_contact_force(model, data, geom_id: int) -> np.ndarray:
    """Total contact force on one geom, world frame [N], shape (3,)."""
    import mujoco

    total = np.zeros(3)
    wrench = np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        if geom_id in (contact.geom1, contact.geom2):
            mujoco.mj_contactForce(model, data, i, wrench)
            f = contact.frame.reshape(3, 3).T @ wrench[:3]
            total += f if geom_id == contact.geom2 else -f
    return total
