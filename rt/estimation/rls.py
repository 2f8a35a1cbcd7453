"""Recursive least squares with exponential forgetting, the dissertation's baseline.

Reference: Kolansky 2014, [80]-[85]; docs/METHOD.md: lambda = 0.999.

For ``y = Phi theta + noise`` with ``Phi`` (m x n) stacking one regressor row per
output, one update is::

    K     = P Phi^T (lambda I + Phi P Phi^T)^-1          [82]
    theta = theta + K (y - Phi theta)                     [83]
    P     = (P - K Phi P) / lambda                        [81]

:class:`HfltmRls` re-parameterises the HFLTM so that it is linear in its
parameters (11 products: four corner masses, three axle-mass x roll-height
products, four side-mass x pitch-height products) and maps the estimates back to
the nine HFLTM parameters.  Pure numpy; the update allocates nothing.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

from .models import G_MPS2, Hfltm

__all__ = ["Rls", "HfltmRls"]


class Rls:
    """RLS with forgetting factor ``lam`` over ``n`` parameters and ``m`` outputs per step."""

    def __init__(self, n: int, m: int, lam: float = 0.999, theta0: np.ndarray | None = None,
                 p0: float | np.ndarray = 1e4) -> None:
        if not 0.0 < lam <= 1.0:
            raise ValueError(f"forgetting factor must be in (0, 1], got {lam}")
        self.n, self.m, self.lam = n, m, float(lam)
        self._theta0 = np.zeros(n) if theta0 is None else np.array(theta0, dtype=float)
        self._p0 = np.diag(np.broadcast_to(np.asarray(p0, dtype=float), (n,))).copy()
        self.theta = np.zeros(n)
        self.P = np.zeros((n, n))
        self._PPhiT = np.zeros((n, m))
        self._S = np.zeros((m, m))                 # symmetric: its .T is the F-order view LAPACK wants
        self._ST = self._S.T
        self._B = np.zeros((m, n), order="F")      # S K^T = (P Phi^T)^T  -> K^T
        self._K = self._B.T
        self._e = np.zeros(m)
        self._dth = np.zeros(n)
        self._KPhiP = np.zeros((n, n))
        self._PhiP = np.zeros((m, n))
        self._lamI = np.eye(m) * self.lam
        self.updates = 0
        self.skipped = 0
        self.reset()

    def reset(self) -> None:
        np.copyto(self.theta, self._theta0)
        np.copyto(self.P, self._p0)

    def update(self, phi: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One update with regressors ``phi`` (m x n) and outputs ``y`` (m); returns theta."""
        if not math.isfinite(float(np.sum(phi)) + float(np.sum(y))):
            self.skipped += 1
            return self.theta
        dot = np.dot
        dot(self.P, phi.T, out=self._PPhiT)
        dot(phi, self._PPhiT, out=self._S)
        np.add(self._S, self._lamI, out=self._S)                    # lambda I + Phi P Phi^T
        np.copyto(self._B, self._PPhiT.T)
        _, _, info = lapack.dposv(self._ST, self._B, lower=1, overwrite_a=1, overwrite_b=1)
        if info != 0:
            self.reset()
            return self.theta
        dot(phi, self.theta, out=self._e)
        np.subtract(y, self._e, out=self._e)
        dot(self._K, self._e, out=self._dth)
        np.add(self.theta, self._dth, out=self.theta)               # [83]
        dot(phi, self.P, out=self._PhiP)
        dot(self._K, self._PhiP, out=self._KPhiP)
        np.subtract(self.P, self._KPhiP, out=self.P)
        np.multiply(self.P, 1.0 / self.lam, out=self.P)             # [81]
        self.updates += 1
        return self.theta


class HfltmRls:
    """The HFLTM as a linear regression, estimated by :class:`Rls`.

    theta = [m_fl, m_fr, m_rl, m_rr,
             Mf h_rfl, Mf h_rfr, Mr h_rr,                (axle mass x roll height)
             Ml h_pf, Mr' h_pf, Ml h_pr, Mr' h_pr]       (side mass x pitch height)

    with ``Mf = m_fl + m_fr``, ``Mr = m_rl + m_rr``, ``Ml = m_fl + m_rl``,
    ``Mr' = m_fr + m_rr``.  Heights are recovered by dividing by the estimated
    masses (averaging the two pitch products of each axle).
    """

    params = Hfltm.params

    def __init__(self, model: Hfltm | None = None, lam: float = 0.999,
                 theta0: np.ndarray | None = None, p0: float | np.ndarray | None = None) -> None:
        self.model = model or Hfltm()
        if theta0 is None:
            theta0 = np.array([400.0] * 4 + [800.0] * 3 + [800.0] * 4)
        if p0 is None:
            p0 = np.array([100.0 ** 2] * 4 + [500.0 ** 2] * 7)
        self.rls = Rls(11, 4, lam=lam, theta0=theta0, p0=p0)
        self._phi = np.zeros((4, 11))
        self.mean = np.zeros(9)
        self.predicted = np.zeros(4)        # Phi theta before this step's update (a-priori forces)

    def step(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Update with inputs ``u`` = [az_fl..az_rr, ax, ay] and forces ``z``; returns the 9 HFLTM parameters."""
        az = u[0:4]
        zdd = 0.25 * (u[0] + u[1] + u[2] + u[3])
        cy = zdd * u[5] / (G_MPS2 * self.model.track_m)
        cx = zdd * u[4] / (G_MPS2 * self.model.wheelbase_m)
        phi = self._phi
        phi[0, 0], phi[1, 1], phi[2, 2], phi[3, 3] = az[0], az[1], az[2], az[3]
        phi[0, 4], phi[1, 5], phi[2, 6], phi[3, 6] = -cy, cy, -cy, cy
        phi[0, 7], phi[1, 8], phi[2, 9], phi[3, 10] = -cx, -cx, cx, cx
        th = self.rls.update(phi, z)
        np.subtract(z, self.rls._e, out=self.predicted)       # e = z - Phi theta_prior
        m = th[0:4]
        mf, mr, ml, mrr = m[0] + m[1], m[2] + m[3], m[0] + m[2], m[1] + m[3]
        out = self.mean
        out[0:4] = m
        out[4], out[5], out[6] = th[4] / mf, th[5] / mf, th[6] / mr
        out[7] = 0.5 * (th[7] / ml + th[8] / mrr)
        out[8] = 0.5 * (th[9] / ml + th[10] / mrr)
        return out
