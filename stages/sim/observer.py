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

import numpy as np


class MomentumObserver:
    """Discrete momentum observer over all 9 joints; ``tau_ext[:7]`` is the arm's estimate."""

    def __init__(self, model, gain: float = 100.0, dt_s: float = 0.001):
        import pinocchio as pin

        self._pin = pin
        self.model, self.data = model, model.createData()
        self.gain = gain  # [1/s] K_O, the observer bandwidth
        self.dt_s = dt_s  # [s]
        self.viscous = np.asarray(model.damping).copy()  # [N m s/rad]
        self.tau_ext = np.zeros(model.nv)  # [N m] the residual r
        self._integral = np.zeros(model.nv)
        self._p0: np.ndarray | None = None

    def reset(self) -> None:
        self.tau_ext[:] = 0.0
        self._integral[:] = 0.0
        self._p0 = None

    def update(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Advance one step with the state ``q, qd`` (9,) and the applied torque ``tau`` (9,)."""
        pin, model, data = self._pin, self.model, self.data
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        momentum = mass @ qd
        coriolis = pin.computeCoriolisMatrix(model, data, q, qd)
        gravity = pin.computeGeneralizedGravity(model, data, q)
        if self._p0 is None:
            self._p0 = momentum
        beta = coriolis.T @ qd - gravity - self.viscous * qd
        self._integral += (tau + beta + self.tau_ext) * self.dt_s
        self.tau_ext = self.gain * (momentum - self._p0 - self._integral)
        return self.tau_ext
