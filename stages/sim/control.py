"""Joint impedance control of the follower, dynamics from Pinocchio.

    tau = M(q) qdd_des + C(q, qd) qd + g(q) + K (q_des - q) + D (qd_des - qd)

The first three terms are one call of the recursive Newton-Euler algorithm,
``rnea(q, qd, qdd_des)``. Damping is critical per joint: ``D_i = 2 zeta sqrt(K_i M_ii(q))``.
Gains measured to track a 0.3 rad, 0.5 Hz sine within 0.15 mrad (DESIGN.md).
"""

from __future__ import annotations

import numpy as np

from stages.sim.robot import NQ_ARM, effort_limits

STIFFNESS = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])  # [N m/rad]
DAMPING_RATIO = 1.0  # [-] zeta


def impedance_torque(
    inverse_dynamics: np.ndarray,
    q: np.ndarray, qd: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
    stiffness: np.ndarray, damping: np.ndarray,
) -> np.ndarray:
    """The impedance law: ``rnea(q, qd, qdd_des) + K (q_des - q) + D (qd_des - qd)``.

    All arguments are arrays of shape (7,): torques [N m], angles [rad], rates [rad/s],
    gains [N m/rad] and [N m s/rad]. Pure; no clipping.
    """
    return inverse_dynamics + stiffness * (q_des - q) + damping * (qd_des - qd)


def critical_damping(stiffness: np.ndarray, inertia_diag: np.ndarray, zeta: float) -> np.ndarray:
    """``D = 2 zeta sqrt(K M_ii)`` [N m s/rad], shape (7,)."""
    return 2.0 * zeta * np.sqrt(stiffness * inertia_diag)


class ImpedanceController:
    """The follower's joint impedance controller.

    Takes the full Pinocchio configuration (9: arm + fingers); commands the 7 arm joints.
    Torques are clipped at the URDF effort limits, as the real drives do.
    """

    def __init__(self, model, stiffness: np.ndarray = STIFFNESS, zeta: float = DAMPING_RATIO):
        import pinocchio as pin

        self._pin = pin
        self.model, self.data = model, model.createData()
        self.stiffness = np.asarray(stiffness, dtype=float)
        self.zeta = zeta
        self.tau_limit = effort_limits()
        self._qdd = np.zeros(model.nv)

    def __call__(
        self, q: np.ndarray, qd: np.ndarray,
        q_des: np.ndarray, qd_des: np.ndarray, qdd_des: np.ndarray,
    ) -> np.ndarray:
        """Torque command [N m], shape (7,); ``q, qd`` shape (9,), the targets shape (7,)."""
        pin = self._pin
        self._qdd[:NQ_ARM] = qdd_des
        rnea = pin.rnea(self.model, self.data, q, qd, self._qdd)[:NQ_ARM]
        inertia = pin.crba(self.model, self.data, q).diagonal()[:NQ_ARM]
        damping = critical_damping(self.stiffness, inertia, self.zeta)
        tau = impedance_torque(rnea, q[:NQ_ARM], qd[:NQ_ARM], q_des, qd_des, self.stiffness, damping)
        return np.clip(tau, -self.tau_limit, self.tau_limit)
