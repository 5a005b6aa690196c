"""External joint torque from the generalized momentum observer (De Luca & Mattone, 2003).

With ``p = M(q) qd`` the dynamics give ``p' = tau + tau_ext - tau_f + C(q, qd)^T qd - g(q)``
(``M' = C + C^T``), so the residual

    r(t) = K_O [ p(t) - p(0) - integral( tau + C^T qd - g - tau_f + r ) ds ]

converges to ``tau_ext`` with the first-order lag ``1/K_O``. Convention: ``tau_ext`` is the torque
the environment exerts on the joints; at rest ``tau + tau_ext = g(q)``. Inputs are Pinocchio
quantities and the torque actually applied; contact data of the simulator are never read.
``tau_f`` is the URDF's viscous joint damping, which MuJoCo applies too.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.control import as_array
from stages.dynamics import RigidBodyTerms


@numba.njit(cache=True)
def observer_kernel(mass, coriolis, gravity, qd, tau, viscous, gain, dt_s, first,
                     p0, integral, residual):  # pragma: no cover - compiled
    """One explicit-Euler step of the residual, in place; ``mass`` read from its upper triangle."""
    nv = qd.shape[0]
    for i in range(nv):
        momentum = 0.0
        beta = -gravity[i] - viscous[i] * qd[i]
        for j in range(nv):
            momentum += (mass[i, j] if i <= j else mass[j, i]) * qd[j]
            beta += coriolis[j, i] * qd[j]
        if first:
            p0[i] = momentum
        integral[i] += (tau[i] + beta + residual[i]) * dt_s
        # residual[i] is read above for joint i only, so updating it in this loop is exact
        residual[i] = gain * (momentum - p0[i] - integral[i])


class MomentumObserver:
    """Discrete momentum observer over all 9 joints; ``tau_ext[:7]`` is the arm's estimate."""

    def __init__(self, model, gain: float = 100.0, dt_s: float = 0.001):
        self.model = model
        self.terms = RigidBodyTerms(model)
        self.gain = float(gain)  # [1/s] K_O, the observer bandwidth
        self.dt_s = float(dt_s)  # [s]
        self.viscous = np.asarray(model.damping, dtype=float).copy()  # [N m s/rad]
        self.tau_ext = np.zeros(model.nv)  # [N m] the residual r, updated in place
        self.integral = np.zeros(model.nv)
        self.p0 = np.zeros(model.nv)
        self.started = False

    def reset(self) -> None:
        self.tau_ext[:] = 0.0
        self.integral[:] = 0.0
        self.started = False

    def update(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
               terms: RigidBodyTerms | None = None) -> np.ndarray:
        """Advance one step with the state ``q, qd`` (9,) and the applied torque ``tau`` (9,).

        ``terms``: the rigid-body terms already at ``q, qd`` when the caller has them;
        otherwise the observer computes its own. Returns :attr:`tau_ext` (updated in place).
        """
        if terms is None:
            terms = self.terms.at(q, qd)
        observer_kernel(terms.mass, terms.coriolis, terms.gravity,
                         as_array(qd), as_array(tau),
                         self.viscous, self.gain, self.dt_s, not self.started,
                         self.p0, self.integral, self.tau_ext)
        self.started = True
        return self.tau_ext
