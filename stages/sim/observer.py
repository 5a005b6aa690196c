"""External joint torque from the generalized momentum observer (De Luca & Mattone, 2003).

With ``p = M(q) qd`` the dynamics give ``p' = tau + tau_ext - tau_f + C(q, qd)^T qd - g(q)``
(``M' = C + C^T``), so the residual

    r(t) = K_O [ p(t) - p(0) - integral( tau + C^T qd - g - tau_f + r ) ds ]

converges to ``tau_ext`` with the first-order lag ``1/K_O``. Convention: ``tau_ext`` is the torque
the environment exerts on the joints; at rest ``tau + tau_ext = g(q)``. Inputs are Pinocchio
quantities and the torque actually applied; contact data of the simulator are never read.
``tau_f`` is the URDF's viscous joint damping, which MuJoCo applies too.

Computed without the Coriolis matrix: ``C^T qd - g = M' qd - n`` with ``n = C qd + g`` (one
Newton-Euler pass, shared with the controller) and ``M'`` the change of ``M`` over the step,
``(M_k - M_{k-1}) / dt``. Against MuJoCo's contact torques this is as accurate as forming
``C^T qd`` exactly (free motion, 0.3 rad at 0.5 Hz on all joints: 0.039 against 0.038 N m at
worst) for one Pinocchio call a step fewer.
"""

from __future__ import annotations

import numba
import numpy as np

from stages.sim.control import as_array
from stages.sim.dynamics import RigidBodyTerms


@numba.njit(cache=True)
def observer_kernel(mass, nonlinear, qd, tau, state, mass_prev, gain, dt_s,
                    first):  # pragma: no cover - compiled
    """One explicit-Euler step of the residual, in place.

    ``state`` (4, nv): the viscous damping, p(0), the integral and the residual r (tau_ext);
    ``mass_prev``: M of the last step, replaced by this one's. Both mass matrices are read from
    their upper triangles. On the ``first`` step M' is 0.
    """
    nv = qd.shape[0]
    viscous, p0, integral, residual = state[0], state[1], state[2], state[3]
    if first:
        for i in range(nv):
            for j in range(i, nv):
                mass_prev[i, j] = mass[i, j]
    for i in range(nv):
        momentum = 0.0
        mdot_qd = 0.0
        for j in range(nv):
            a, b = (i, j) if i <= j else (j, i)
            momentum += mass[a, b] * qd[j]
            mdot_qd += (mass[a, b] - mass_prev[a, b]) * qd[j]
        beta = mdot_qd / dt_s - nonlinear[i] - viscous[i] * qd[i]  # C^T qd - g - tau_f
        if first:
            p0[i] = momentum
        integral[i] += (tau[i] + beta + residual[i]) * dt_s
        # residual[i] is read above for joint i only, so updating it in this loop is exact
        residual[i] = gain * (momentum - p0[i] - integral[i])
    for i in range(nv):
        for j in range(i, nv):
            mass_prev[i, j] = mass[i, j]


class MomentumObserver:
    """Discrete momentum observer over all 9 joints; ``tau_ext[:7]`` is the arm's estimate."""

    def __init__(self, model, gain: float = 100.0, dt_s: float = 0.001):
        self.model = model
        self.terms = RigidBodyTerms(model)
        self.gain = float(gain)  # [1/s] K_O, the observer bandwidth
        self.dt_s = float(dt_s)  # [s]
        # rows: viscous damping [N m s/rad] (the URDF's), p(0), the integral, the residual r
        self.state = np.zeros((4, model.nv))
        self.state[0] = np.asarray(model.damping, dtype=float)
        self.viscous, self.tau_ext = self.state[0], self.state[3]  # views; tau_ext [N m]
        self.mass_prev = np.zeros((model.nv, model.nv))  # M of the last step (upper triangle)
        self.started = False

    def reset(self) -> None:
        self.state[1:] = 0.0
        self.started = False

    def update(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
               terms: RigidBodyTerms | None = None) -> np.ndarray:
        """Advance one step with the state ``q, qd`` (9,) and the applied torque ``tau`` (9,).

        ``terms``: the rigid-body terms already at ``q, qd`` when the caller has them;
        otherwise the observer computes its own. Returns :attr:`tau_ext` (updated in place).
        """
        if terms is None:
            terms = self.terms.at(q, qd)
        observer_kernel(terms.mass, terms.nonlinear, as_array(qd), as_array(tau), self.state,
                        self.mass_prev, self.gain, self.dt_s, not self.started)
        self.started = True
        return self.tau_ext
