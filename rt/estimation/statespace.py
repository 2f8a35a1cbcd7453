"""gPC-EKF, state-space form, with the dissertation's three improvements.

Reference: Kolansky 2014, [33]-[42], improvements [49]-[52], convergence test
[3.5]; demonstrated on the spring-mass [55] and spring-mass-damper [63] systems.
This form is for the demonstration models (offline, allocating); the vehicle
estimator is the regression form in :mod:`rt.estimation.gpc_ekf`.

The augmented vector ``[x; p]`` is expanded in gPC over a germ with one
dimension per parameter.  One step of length ``dt``:

1. samples ``X = A coef``; parameters get improvement 2, ``+ c_d s_d mu_d^k``
   [51], [58]; on the first step the states get improvement 3, white noise of
   ``init_noise_std`` [52];
2. every sample is integrated over ``dt`` (RK4, input held) with its own
   parameters (the collocation form of the forecast, [57]);
3. ``coef = A# X``;
4. ``C = sum_{i>=2} coef^i coef^i^T + diag(c_cov)`` [20], [49].  The printed
   [49] adds ``c I`` over the whole augmented vector, and the text of Table 3.2
   confirms that the addition reaches the parameter covariance, so ``c_cov``
   takes one value per state and parameter (use 0 for the parameters to keep it
   on the tracked states only, as docs/METHOD.md suggests);
5. ``K = C H^T (H C H^T + R)^-1`` [38]; parameter rows are gated by
   excitation (as in the regression form, with the sensitivity of the measured
   states to the parameters taken from the gPC coefficients by least squares);
6. ``coef^1 += K (z - H coef^1)``, ``coef^i -= K H coef^i`` for i >= 2 [37].

Convergence [3.5]: a Savitzky-Golay derivative (2nd order, 41 points) of a
tracked state is compared with the filter's estimate of its derivative state,
which depends on the parameters; ``sg_residual`` is their EMA-smoothed
difference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import savgol_coeffs

from .gpc import GpcBasis

__all__ = ["StateSpaceConfig", "StateSpaceGpcEkf", "StateSpaceResult"]


@dataclass(frozen=True)
class StateSpaceConfig:
    x0: tuple[float, ...]                  # initial state means
    prior_mean: tuple[float, ...]          # parameter first coefficients
    prior_std: tuple[float, ...]           # parameter linear coefficients (= std)
    meas_var: tuple[float, ...]            # R per measured state
    dt_s: float = 0.01
    po: int = 3
    q: int = 6
    points: str = "hammersley"
    seed: int = 0
    c_cov: tuple[float, ...] = ()          # improvement 1, per state then parameter [49]
    c_add: tuple[float, ...] = ()          # improvement 2, per parameter [51]
    add_scale: tuple[float, ...] = ()      # s_d in improvement 2 (default: prior_std, or 1 where 0)
    init_noise_std: tuple[float, ...] = ()  # improvement 3, per state [52]
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()
    excite_window_s: float = 10.0
    excite_inv_vif_min: float = 0.1       # measured: white noise 0.2-0.6, pure sine 0.01-0.02
    sg_pairs: tuple[tuple[int, int], ...] = ()   # (tracked state, its derivative state)
    sg_window: int = 41
    sg_smooth_s: float = 2.0
    sg_tol: float = math.inf               # converged when the smoothed SG residual is below this

    def __post_init__(self) -> None:
        nx, npar = len(self.x0), len(self.prior_mean)
        set_ = object.__setattr__

        def vec(name: str, n: int, dflt: float) -> None:
            v = getattr(self, name)
            t = tuple(float(x) for x in v) if len(v) else (dflt,) * n
            if len(t) != n:
                raise ValueError(f"{name}: expected {n} values, got {len(t)}")
            set_(self, name, t)

        vec("prior_std", npar, 0.0)
        vec("c_cov", nx + npar, 0.0)
        vec("c_add", npar, 0.0)
        vec("add_scale", npar, 0.0)
        vec("init_noise_std", nx, 0.0)
        vec("lower", npar, -math.inf)
        vec("upper", npar, math.inf)
        if not all(r > 0 for r in self.meas_var):
            raise ValueError(f"meas_var must be > 0, got {self.meas_var}")
        if self.dt_s <= 0:
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if self.sg_window % 2 != 1 or self.sg_window < 5:
            raise ValueError(f"sg_window must be odd and >= 5, got {self.sg_window}")


@dataclass
class StateSpaceResult:
    state: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    innovation: np.ndarray
    excited: np.ndarray
    converged: np.ndarray
    nis: float = math.nan
    sg_residual: float = math.nan
    steps: int = 0
    skipped: int = 0


class StateSpaceGpcEkf:
    """State-space gPC-EKF over a model with ``derivative(X, P, u)`` and ``measured``."""

    def __init__(self, model: Any, config: StateSpaceConfig) -> None:
        cfg = config
        self.model, self.config = model, cfg
        self.nx, self.np_ = len(model.states), len(model.params)
        if len(cfg.x0) != self.nx or len(cfg.prior_mean) != self.np_:
            raise ValueError("x0 / prior_mean do not match the model's states / parameters")
        self.meas = np.array(model.measured, dtype=int)
        if len(cfg.meas_var) != self.meas.size:
            raise ValueError(f"meas_var needs {self.meas.size} values")
        self.basis = GpcBasis(self.np_, cfg.po, cfg.q, points=cfg.points, seed=cfg.seed)
        S = self.basis.n_terms
        self._rng = np.random.default_rng(cfg.seed)
        scale = np.array([s if s > 0 else (p if p > 0 else 1.0)
                          for s, p in zip(cfg.prior_std, cfg.add_scale)])
        scale = np.where(np.asarray(cfg.add_scale) > 0, cfg.add_scale, scale)
        self._add = self.basis.points * (np.asarray(cfg.c_add) * scale)
        self._ccov = np.diag(cfg.c_cov)
        self._R = np.diag(cfg.meas_var)
        self._lower = np.asarray(cfg.lower)
        self._upper = np.asarray(cfg.upper)
        self._prior = np.zeros((S, self.nx + self.np_))
        self._prior[0, :self.nx] = cfg.x0
        self._prior[0, self.nx:] = cfg.prior_mean
        if cfg.po >= 1:
            for d in range(self.np_):
                self._prior[1 + d, self.nx + d] = cfg.prior_std[d]
        self._lam_x = math.exp(-cfg.dt_s / cfg.excite_window_s)
        self._sg = savgol_coeffs(cfg.sg_window, 2, deriv=1, delta=cfg.dt_s, use="dot")
        self._lam_sg = math.exp(-cfg.dt_s / cfg.sg_smooth_s)
        self.result = StateSpaceResult(
            state=np.zeros(self.nx), mean=np.zeros(self.np_), std=np.zeros(self.np_),
            innovation=np.zeros(self.meas.size), excited=np.zeros(self.np_, dtype=bool),
            converged=np.zeros(len(cfg.sg_pairs), dtype=bool),
        )
        self.reset()

    def reset(self) -> None:
        self.coef = self._prior.copy()
        self._first = True
        self._J = np.zeros((self.np_, self.np_))
        self._hist = np.full((len(self.config.sg_pairs), 2, self.config.sg_window), np.nan)
        self._sg_ema = np.full(len(self.config.sg_pairs), np.nan)
        self._report(np.zeros(self.meas.size), math.nan)

    def _rk4(self, X: np.ndarray, P: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        f = self.model.derivative
        k1 = f(X, P, u)
        k2 = f(X + 0.5 * dt * k1, P, u)
        k3 = f(X + 0.5 * dt * k2, P, u)
        k4 = f(X + dt * k3, P, u)
        return X + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def step(self, u: np.ndarray, z: np.ndarray) -> StateSpaceResult:
        cfg, nx = self.config, self.nx
        u = np.asarray(u, dtype=float)
        z = np.asarray(z, dtype=float)
        r = self.result
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(z))):
            r.skipped += 1
            return r
        A, Ap = self.basis.A, self.basis.A_pinv
        X = A @ self.coef                                    # [50]
        X[:, nx:] += self._add                               # improvement 2 [51]
        if self._first:                                      # improvement 3 [52]
            X[:, :nx] += self._rng.normal(0.0, 1.0, (X.shape[0], nx)) * np.asarray(cfg.init_noise_std)
            self._first = False
        X[:, :nx] = self._rk4(X[:, :nx], X[:, nx:], u, cfg.dt_s)
        coef = Ap @ X
        hi = coef[1:]
        C = hi.T @ hi + self._ccov                           # [20] + [49]
        m = self.meas
        Cyy = C[np.ix_(m, m)] + self._R
        Cxy = C[:, m]
        K = np.linalg.solve(Cyy, Cxy.T).T                    # [38]
        nu = z - coef[0, m]
        # gate parameter rows on excitation (sensitivity of measured states to parameters)
        sens, *_ = np.linalg.lstsq(hi[:, nx:], hi[:, m], rcond=None)   # (np x m) = dy/dp^T
        self._J = self._lam_x * self._J + sens @ sens.T
        excited = self._excited()
        K[nx:] *= excited[:, None]
        coef[0] += K @ nu                                    # [37], i = 1
        coef[1:] -= (hi[:, m]) @ K.T                         # [37], i >= 2
        coef[0, nx:] = np.clip(coef[0, nx:], self._lower, self._upper)
        if not np.all(np.isfinite(coef)):
            self.reset()
            return r
        self.coef = coef
        r.excited[:] = excited
        self._report(nu, float(nu @ np.linalg.solve(Cyy, nu)))
        r.steps += 1
        return r

    def _excited(self) -> np.ndarray:
        J = self._J
        d = np.sqrt(np.diag(J)) + 1e-300
        Jn = J / np.outer(d, d) + 1e-6 * np.eye(J.shape[0])
        try:
            inv_vif = 1.0 / np.diag(np.linalg.inv(Jn))
        except np.linalg.LinAlgError:
            return np.zeros(J.shape[0], dtype=bool)
        return inv_vif >= self.config.excite_inv_vif_min

    def _report(self, nu: np.ndarray, nis: float) -> None:
        r, nx = self.result, self.nx
        r.state[:] = self.coef[0, :nx]
        r.mean[:] = self.coef[0, nx:]
        r.std[:] = np.sqrt(np.sum(self.coef[1:, nx:] ** 2, axis=0))
        r.innovation[:] = nu
        r.nis = nis
        # Savitzky-Golay convergence test [3.5]
        for i, (xi, vi) in enumerate(self.config.sg_pairs):
            h = self._hist[i]
            h[:, :-1] = h[:, 1:]
            h[0, -1], h[1, -1] = self.coef[0, xi], self.coef[0, vi]
            if np.isfinite(h[0, 0]):
                # derivative of the tracked state at the window centre vs the filter's own
                # derivative-state estimate at that time [68]-[69]
                w = self.config.sg_window
                res = abs(float(self._sg @ h[0]) - float(h[1, w // 2]))
                e = self._sg_ema[i]
                self._sg_ema[i] = res if not math.isfinite(e) else self._lam_sg * e + (1 - self._lam_sg) * res
            r.converged[i] = bool(self._sg_ema[i] <= self.config.sg_tol)
        r.sg_residual = float(self._sg_ema[0]) if self._sg_ema.size else math.nan
