"""The rigid-body terms of one joint state, from Pinocchio, shared by controller and observer.

One 1 kHz step needs the mass matrix ``M(q)`` and the nonlinear effects
``n(q, qd) = C(q, qd) qd + g(q)`` (the recursive Newton-Euler algorithm at zero acceleration)
twice: the observer at the state the step reached, and the controller of the next step at that
same state. :class:`RigidBodyTerms` computes them once per state (``crba``,
``nonLinearEffects``) and hands them to both; the arithmetic on them runs in small compiled
kernels (numba) next to each law, so a step costs two Pinocchio calls and two kernel calls
rather than a few dozen numpy operations.

``M`` is read from its upper triangle only (what ``crba`` guarantees).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def store_if_changed(q: np.ndarray, qd: np.ndarray, at: np.ndarray) -> bool:
    """Copy ``q, qd`` into the rows of ``at`` (2, n); say whether they differed (exactly)."""
    changed = False
    for i in range(q.shape[0]):
        if q[i] != at[0, i] or qd[i] != at[1, i]:
            changed = True
        at[0, i] = q[i]
        at[1, i] = qd[i]
    return changed


class RigidBodyTerms:
    """``M`` (upper triangle valid) and ``n = C qd + g`` of the Pinocchio ``model`` at one state.

    :meth:`at` recomputes only when the state differs from the last one it was given, so the
    observer after a step and the controller before the next share one computation.
    """

    def __init__(self, model):
        import pinocchio as pin

        self._pin = pin
        self.model, self.data = model, model.createData()
        assert model.nq == model.nv  # revolute and prismatic joints only (the Panda)
        self.state = np.full((2, model.nv), np.nan)  # the state (q, qd) these terms are of
        self.mass = np.zeros((model.nv, model.nv))  # [kg m^2] M(q), upper triangle
        self.nonlinear = np.zeros(model.nv)  # [N m] C(q, qd) qd + g(q)

    def at(self, q: np.ndarray, qd: np.ndarray) -> RigidBodyTerms:
        """These terms at the state ``q, qd`` (9,), computed unless they already are."""
        if store_if_changed(q, qd, self.state):
            self.compute(q, qd)
        return self

    def compute(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Compute the terms at ``q, qd`` without recording the state (the caller does)."""
        pin, model, data = self._pin, self.model, self.data
        self.mass = pin.crba(model, data, q)
        self.nonlinear = pin.nonLinearEffects(model, data, q, qd)

    def invalidate(self) -> None:
        """Forget the state (after the joints were set by hand)."""
        self.state[:] = np.nan
