"""The rigid-body terms of one joint state, from Pinocchio, shared by controller and observer.

One 1 kHz step needs ``M(q)``, ``C(q, qd)`` and ``g(q)`` twice: the observer at the state the
step reached, and the controller of the next step at that same state. :class:`RigidBodyTerms`
computes them once per state (``crba``, ``computeCoriolisMatrix``,
``computeGeneralizedGravity``) and hands them to both; the arithmetic on them runs in small
compiled kernels (numba) next to each law, so a step costs three Pinocchio calls and two
kernel calls rather than a few dozen numpy operations.

``M`` is read from its upper triangle only (what ``crba`` guarantees).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def store_if_changed(q: np.ndarray, qd: np.ndarray, q_at: np.ndarray, qd_at: np.ndarray) -> bool:
    """Copy ``q, qd`` into ``q_at, qd_at`` and say whether they differed (exact comparison)."""
    changed = False
    for i in range(q.shape[0]):
        if q[i] != q_at[i] or qd[i] != qd_at[i]:
            changed = True
        q_at[i] = q[i]
        qd_at[i] = qd[i]
    return changed


class RigidBodyTerms:
    """``M`` (upper triangle valid), ``C`` and ``g`` of the Pinocchio ``model`` at one state.

    :meth:`at` recomputes only when the state differs from the last one it was given, so the
    observer after a step and the controller before the next share one computation.
    """

    def __init__(self, model):
        import pinocchio as pin

        self._pin = pin
        self.model, self.data = model, model.createData()
        self.q_at = np.full(model.nq, np.nan)  # the state these terms are of
        self.qd_at = np.full(model.nv, np.nan)
        self.mass = np.zeros((model.nv, model.nv))  # [kg m^2] M(q), upper triangle
        self.coriolis = np.zeros((model.nv, model.nv))  # [N m s/rad] C(q, qd)
        self.gravity = np.zeros(model.nv)  # [N m] g(q)

    def at(self, q: np.ndarray, qd: np.ndarray) -> RigidBodyTerms:
        """These terms at the state ``q, qd`` (9,), computed unless they already are."""
        if store_if_changed(q, qd, self.q_at, self.qd_at):
            self.compute(q, qd)
        return self

    def compute(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Compute the terms at ``q, qd`` without recording the state (the caller does)."""
        pin, model, data = self._pin, self.model, self.data
        self.mass = pin.crba(model, data, q)
        self.coriolis = pin.computeCoriolisMatrix(model, data, q, qd)
        self.gravity = pin.computeGeneralizedGravity(model, data, q)

    def invalidate(self) -> None:
        """Forget the state (after the joints were set by hand)."""
        self.q_at[:] = np.nan
