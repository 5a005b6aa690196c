"""Joint impedance control of the follower, dynamics from Pinocchio.

    tau = M(q) qdd_des + C(q, qd) qd + g(q) + K (q_des - q) + D (qd_des - qd)

The first three terms are the recursive Newton-Euler inverse dynamics ``rnea(q, qd, qdd_des)``;
here they are assembled as ``M qdd_des + n`` from the state's ``M`` and ``n = C qd + g``
(:mod:`stages.sim.dynamics`), which the observer needs anyway. Damping is critical per joint: ``D_i = 2 zeta sqrt(K_i M_ii(q))``.
Gains measured to track a 0.3 rad, 0.5 Hz sine within 0.15 mrad (the README's physics table).
"""

from __future__ import annotations

import numba
import numpy as np

from stages.sim.dynamics import RigidBodyTerms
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
    gains [N m/rad] and [N m s/rad]. Pure; no clipping. The reference form of what
    :func:`impedance_kernel` computes.
    """
    return inverse_dynamics + stiffness * (q_des - q) + damping * (qd_des - qd)


def critical_damping(stiffness: np.ndarray, inertia_diag: np.ndarray, zeta: float) -> np.ndarray:
    """``D = 2 zeta sqrt(K M_ii)`` [N m s/rad], shape (7,)."""
    return 2.0 * zeta * np.sqrt(stiffness * inertia_diag)


@numba.njit(cache=True)
def impedance_kernel(mass, nonlinear, q, q_des, qd_des, qdd_des, qd,
                     gains, tau_out):  # pragma: no cover - compiled
    """The law for the first ``len(q_des)`` joints into ``tau_out``.

    ``gains`` (3, n): the stiffness K, the damping factor ``2 zeta sqrt(K)`` (so that
    ``D = factor sqrt(M_ii)``) and the torque limit. ``mass`` is read from its upper triangle;
    the joints past the arm get no acceleration.
    """
    n = q_des.shape[0]
    for i in range(n):
        acc = nonlinear[i]
        for j in range(n):
            acc += (mass[i, j] if i <= j else mass[j, i]) * qdd_des[j]
        damping = gains[1, i] * np.sqrt(mass[i, i])
        acc += gains[0, i] * (q_des[i] - q[i]) + damping * (qd_des[i] - qd[i])
        limit = gains[2, i]
        tau_out[i] = min(max(acc, -limit), limit)


class ImpedanceController:
    """The follower's joint impedance controller.

    Takes the full Pinocchio configuration (9: arm + fingers); commands the 7 arm joints.
    Torques are clipped at the URDF effort limits, as the real drives do.
    """

    def __init__(self, model, stiffness: np.ndarray = STIFFNESS, zeta: float = DAMPING_RATIO):
        self.model = model
        self.terms = RigidBodyTerms(model)
        self.stiffness = np.asarray(stiffness, dtype=float)
        self.zeta = float(zeta)
        self.tau_limit = effort_limits()
        # K, 2 zeta sqrt(K) and the limit, one array for the kernel
        self.gains = np.stack([self.stiffness, 2.0 * self.zeta * np.sqrt(self.stiffness),
                                self.tau_limit])
        self._tau = np.zeros(NQ_ARM)

    def __call__(
        self, q: np.ndarray, qd: np.ndarray,
        q_des: np.ndarray, qd_des: np.ndarray, qdd_des: np.ndarray,
        terms: RigidBodyTerms | None = None, out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Torque command [N m], shape (7,); ``q, qd`` shape (9,), the targets shape (7,).

        ``terms``: the rigid-body terms already at ``q, qd`` when the caller has them (the
        follower shares one computation with its observer); otherwise the controller computes
        its own. ``out``: where to write the torque (e.g. a view of the motors' controls);
        otherwise an array that the next call reuses.
        """
        if terms is None:
            terms = self.terms.at(q, qd)
        out = self._tau if out is None else out
        impedance_kernel(terms.mass, terms.nonlinear, q, as_array(q_des), as_array(qd_des),
                         as_array(qdd_des), qd, self.gains, out)
        return out


def as_array(x) -> np.ndarray:
    """``x`` as an ndarray for a compiled kernel (any float dtype; lists and scalars converted)."""
    return x if type(x) is np.ndarray else np.asarray(x, dtype=float)
