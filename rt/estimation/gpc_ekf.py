"""gPC-EKF parameter estimation, regression form: the production estimator.

Reference: Kolansky 2014, [33]-[42] (gPC-EKF), [49]-[52] (improvements),
[3.6]-[3.7] (regression form), [8.2] (gating); docs/METHOD.md restates it.

The filter holds gPC coefficients of the parameters, ``coef`` (S x n, row 0 the
means, rows 1.. the higher coefficients).  One step for inputs ``u`` and
measurement ``z`` (n_out):

1. samples ``P = A coef`` (+ improvement 2 in ``seed`` mode: ``c_d s_d mu_d^k``
   [51], [78], with ``s_d`` the prior spread);
2. predicted outputs at every sample ``Y = G(u; P)``;
3. ``Ycoef = A# Y``, ``coef = A# P`` [15]-[16];
4. ``C_yy``, ``C_py`` from the higher coefficients [20];
   ``K = C_py (C_yy + R)^-1`` [38]; the state gain is zero [70];
5. gate: rows of ``K`` are zero for parameters that the recent data cannot
   separate (see *Excitation*), which includes the dissertation's rule that a
   roll-centre height does not update while ``|ay|`` is small [8.2];
6. update ``coef[0] += K (z - Ycoef[0])`` (with ``unseen_force``, ``z + z_unseen``: a known
   force on the body that the sensor does not see, such as an anti-roll bar's beside the
   strut whose load cell gives ``z``) and then, by mode,

   * ``seed`` (the dissertation's, faithful): ``coef[1:] -= Ycoef[1:] K^T``
     [37].  This is ``P' = (I - KH) P (I - KH)^T``: it shrinks the covariance by
     an extra ``K R K^T`` each step compared with Bayes, which is the collapse
     ("paradox", [39]-[42]) that improvement 2 props up;
   * ``sqrt`` (ours): the Joseph form ``P' = (I - KH) P (I - KH)^T + K R K^T``,
     exact for the optimal gain and a valid covariance for any gain (so gating
     stays consistent), plus an exact random walk ``+ diag(q_d) dt`` with
     physical rates ``q_d`` (kg^2/s, m^2/s); then the higher coefficients are
     re-factored by Cholesky, ``coef[1:] = chol(P')^T``.  Requires PO = 1 (the
     higher coefficients are then a square n x n factor).

Excitation.  Magnitude is not excitation: in steady cornering a corner mass and
a roll-centre height enter the forces as two constants the data cannot tell
apart.  The filter accumulates, with exponential forgetting over
``excite_window_s``, the information matrix ``J = sum Jac^T Jac`` of the
model's sensitivities ``Jac = dY/dp`` at the mean (exact forward differences:
the vehicle models are affine in each parameter separately, evaluated in the
same vectorised call as the samples).  Parameter d is *excited* when

* its RMS sensitivity ``sqrt(J_dd / window)`` reaches ``excite_rms_min[d]``
  (output units per parameter unit: for a roll-centre height, the N per m
  that an ``|ay|`` of about 0.05 g produces), and
* it is not confounded with the others: ``1/VIF_d = 1 / (Jn^-1)_dd >=
  excite_inv_vif_min``, with ``Jn`` the correlation-normalised ``J`` (VIF is
  the regression variance-inflation factor).

Guards.  A non-finite ``u`` or ``z`` skips the step (counted).  A non-finite or
non-positive-definite internal state resets the coefficients to the prior,
raises a flag and is counted.  Nothing raises out of :meth:`step`.

The hot path allocates no arrays: every buffer and view is made in
``__init__`` and LAPACK is called in place.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy.linalg import lapack

from .gpc import GpcBasis
from .models import WARP, Hfltm

__all__ = ["EstimatorFlag", "GpcEkfConfig", "EstimateResult", "RegressionGpcEkf", "hfltm_config"]


class EstimatorFlag(enum.IntFlag):
    """Why a step was not a plain update; one bit per reason."""

    NONE = 0
    SKIPPED_NONFINITE_INPUT = 1   # u or z had a NaN/inf: step skipped
    RESET_NONFINITE = 2           # internal state went non-finite: reset to prior
    RESET_NOT_PD = 4              # covariance lost positive definiteness: reset to prior
    GATED = 8                     # at least one parameter row of K was gated off
    BOUND_HIT = 16                # a mean was clipped to its bounds
    FROZEN = 32                   # caller froze updates (e.g. a stale input)
    OUTLIER = 64                  # NIS above nis_gate: gain scaled down (robust update)


def _tup(x: Any, n: int, name: str) -> tuple[float, ...]:
    if np.isscalar(x):
        return (float(x),) * n
    t = tuple(float(v) for v in x)
    if len(t) != n:
        raise ValueError(f"{name}: expected {n} values, got {len(t)}")
    return t


@dataclass(frozen=True)
class GpcEkfConfig:
    """Tuning of the regression gPC-EKF.  Vectors are per parameter or per output.

    Defaults and their sources are given by :func:`hfltm_config`.
    """

    prior_mean: tuple[float, ...]          # initial first coefficients [142]
    prior_std: tuple[float, ...]           # initial linear coefficients (orthonormal basis: = std)
    meas_var: tuple[float, ...]            # R, per output (output units^2) [38]
    mode: str = "seed"                     # "seed" (dissertation) or "sqrt" (exact square root)
    po: int = 1                            # polynomial order
    q: int = 2                             # collocation points per term (Q*S points)
    points: str = "hammersley"
    seed: int = 0                          # for points="random"
    dt_s: float = 0.001                    # nominal step, for rates and windows
    c_add: tuple[float, ...] = ()          # seed mode: improvement-2 rate per parameter [51]
    rw_rate: tuple[float, ...] = ()        # sqrt mode: random-walk variance rate (unit^2/s)
    lower: tuple[float, ...] = ()          # bounds on the means
    upper: tuple[float, ...] = ()
    excite_rms_min: tuple[float, ...] = ()  # min RMS sensitivity (output unit / param unit)
    excite_inv_vif_min: tuple[float, ...] = ()  # min 1/VIF per parameter (0: no confounding test)
    excite_in_vif: tuple[float, ...] = ()  # 1: the parameter takes part in the confounding test, 0: it is
    #                                        left out of it (neither tested nor a confounder of the others)
    excite_window_s: float = 1.0
    excite_decim: int = 10                 # steps between sensitivity samples (100 Hz at 1 kHz)
    excite_every: int = 50                 # steps between excitation/convergence/bound checks
    conv_window_s: float = 1.0             # window of the convergence test (whole tests, at least one)
    conv_drift: tuple[float, ...] = ()     # max |mean - mean t| over the window's t to call a parameter converged
    conv_std: tuple[float, ...] = ()       # max std to call a parameter converged
    cond_max: float = 1e3
    nis_gate: float = math.inf             # NIS above this scales K by nis_gate / NIS (Huber-like)
    meas_mode: tuple[float, ...] = ()      # v, per output: R = diag(meas_var) + v v^T (empty: none);
    #                                        one output direction the model cannot predict (HFLTM: the warp)
    accel_noise_mps2: float = 0.0          # the corner accelerometers' noise (1 sigma per sample): through
    #                                        the model's az_gain G it adds s^2 G G^T to R (0: none)

    def __post_init__(self) -> None:
        n = len(self.prior_mean)
        if n == 0:
            raise ValueError("prior_mean is empty")
        set_ = object.__setattr__
        set_(self, "prior_mean", _tup(self.prior_mean, n, "prior_mean"))
        set_(self, "prior_std", _tup(self.prior_std, n, "prior_std"))
        set_(self, "meas_var", tuple(float(v) for v in self.meas_var))
        set_(self, "meas_mode", tuple(float(v) for v in self.meas_mode))
        defaults = {
            "c_add": 0.0, "rw_rate": 0.0, "lower": -math.inf, "upper": math.inf,
            "excite_rms_min": 0.0, "excite_inv_vif_min": 0.0, "excite_in_vif": 1.0,
            "conv_drift": math.inf, "conv_std": math.inf,
        }
        for name, dflt in defaults.items():
            val = getattr(self, name)
            set_(self, name, _tup(dflt if (not np.isscalar(val) and len(val) == 0) else val, n, name))
        if self.mode not in ("seed", "sqrt"):
            raise ValueError(f"mode must be 'seed' or 'sqrt', got {self.mode!r}")
        if self.mode == "sqrt" and self.po != 1:
            raise ValueError(f"mode 'sqrt' needs po = 1 (square coefficient factor), got po = {self.po}")
        checks = [
            ("prior_std", all(s >= 0 for s in self.prior_std), ">= 0"),
            ("meas_var", len(self.meas_var) > 0 and all(r > 0 for r in self.meas_var), "> 0"),
            ("meas_mode", len(self.meas_mode) in (0, len(self.meas_var)) and all(map(math.isfinite, self.meas_mode)),
             "empty or one finite value per output (as meas_var)"),
            ("dt_s", self.dt_s > 0, "> 0"),
            ("c_add", all(c >= 0 for c in self.c_add), ">= 0"),
            ("rw_rate", all(c >= 0 for c in self.rw_rate), ">= 0"),
            ("lower/upper", all(lo < hi for lo, hi in zip(self.lower, self.upper)), "lower < upper"),
            ("prior_mean", all(lo <= m <= hi for lo, m, hi in zip(self.lower, self.prior_mean, self.upper)),
             "within [lower, upper]"),
            ("excite_inv_vif_min", all(0.0 <= v <= 1.0 for v in self.excite_inv_vif_min), "in [0, 1]"),
            ("excite_in_vif", all(v in (0.0, 1.0) for v in self.excite_in_vif), "0 or 1 per parameter"),
            ("excite_window_s", self.excite_window_s > 0, "> 0"),
            ("excite_decim", self.excite_decim >= 1, ">= 1"),
            ("excite_every", self.excite_every >= self.excite_decim and self.excite_every % self.excite_decim == 0,
             "a multiple of excite_decim"),
            ("conv_window_s", self.conv_window_s > 0, "> 0"),
            ("accel_noise_mps2", self.accel_noise_mps2 >= 0 and math.isfinite(self.accel_noise_mps2), ">= 0"),
            ("po", self.po >= 0, ">= 0"),
        ]
        for name, ok, rule in checks:
            if not ok:
                raise ValueError(f"{name} = {getattr(self, name.split('/')[0])!r}: must be {rule}")
        if self.mode == "sqrt" and not all(s > 0 for s in self.prior_std):
            raise ValueError("mode 'sqrt' needs prior_std > 0 for every parameter")

    @property
    def n_params(self) -> int:
        return len(self.prior_mean)

    def replace(self, **changes: Any) -> "GpcEkfConfig":
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        kw.update(changes)
        return GpcEkfConfig(**kw)


def hfltm_config(mode: str = "seed", body_inertia: bool = False, strut_friction: bool = False,
                 warp_std_N: float = 0.0, aero_pitch: bool = False, **overrides: Any) -> GpcEkfConfig:
    """Default HFLTM tuning; ``body_inertia`` gives the 12 parameters of
    :class:`~rt.estimation.models.HfltmInertia`, and with ``strut_friction`` the 16 of
    :class:`~rt.estimation.models.HfltmFriction` (the model follows from the count; friction
    needs the inertia terms).  A per-parameter override of nine values is HFLTM's nine (of 12,
    HfltmInertia's twelve), the added terms keeping their defaults.  ``warp_std_N`` gives the
    strut forces' warp mode (:data:`~rt.estimation.models.WARP`) that standard deviation in R.

    ``seed``: Table 8.1 of the dissertation: PO 1, c = 1e-8 for the masses and
    1e-6 for the centre heights, R = 10 N^2 per strut; initial coefficients
    [142]: masses 400 +- 100 kg, heights 1 +- 0.5 m.  Table 8.1 says Q 1, which is
    singular here (see :mod:`rt.estimation.gpc`), so Q = 2 (20 points).

    ``sqrt``: the same prior and points; R = 30^2 N^2 (strut transducer noise:
    with an exact covariance, R must be the real residual variance, not a gain
    knob); random-walk rates 0.05 kg^2/s for masses (a 1-sigma drift of about
    7 kg per 1000 s) and 1e-2 m^2/s for the heights, which must move fast to
    absorb linkage and body-angle effects [145]; an NIS gate at 18.5 (chi^2(4)
    at 99.9 %) scales the gain down on outliers (potholes, kerbs).  Chosen on
    the simulator's soft dynamic-handling lap (seed 1) and checked on another
    seed, the hard setting, rural and urban drives: heights at 1e-3 gave 84 N
    front-left strut-force RMS on the lap, 1e-2 gives 77 N; the NIS gate took
    the rural sprung-mass error from +0.7 % to -0.1 %.

    Gating thresholds (both modes): roll heights need an RMS sensitivity of
    300 N/m (|ay| about 0.05 g on a 1 t axle), pitch heights 150 N/m (|ax| about
    0.05 g), masses 1 N/kg.  The confounding test (1/VIF >= 0.05) applies to the
    masses only: when a mass and a centre height cannot be told apart, the slow
    parameter (the mass) holds and the fast one (the height) takes the residual,
    which is the division of labour the dissertation's rates intend [145].
    """
    seed = mode == "seed"
    base = dict(
        prior_mean=(400.0,) * 4 + (1.0,) * 5,
        prior_std=(100.0,) * 4 + (0.5,) * 5,
        meas_var=(10.0,) * 4 if seed else (900.0,) * 4,
        mode=mode,
        po=1,
        q=2,
        dt_s=0.001,
        c_add=(1e-8,) * 4 + (1e-6,) * 5,
        rw_rate=(0.05,) * 4 + (1e-2,) * 5,
        lower=(1.0,) * 4 + (-2.0,) * 5,
        upper=(5000.0,) * 4 + (4.0,) * 5,
        excite_rms_min=(1.0,) * 4 + (300.0,) * 3 + (150.0,) * 2,
        excite_inv_vif_min=(0.05,) * 4 + (0.0,) * 5,
        excite_in_vif=(1.0,) * 9,
        nis_gate=math.inf if seed else 18.5,
        accel_noise_mps2=0.0 if seed else 0.05,
        conv_drift=(2.0,) * 4 + (0.05,) * 5,
        conv_std=(25.0,) * 4 + (0.25,) * 5,
    )
    terms = []
    if strut_friction and not body_inertia:
        raise ValueError("strut_friction needs body_inertia (the 16-parameter model has both)")
    if body_inertia:
        # q_roll_f q_roll_r q_pitch (kg): prior 0 +- 100 kg, bounds +-1000 kg, a random walk of
        # 1 kg^2/s (they take up more than inertia and move with the drive), excited by 0.05 N/kg
        # (a rotational acceleration of about 0.1 m/s^2 between corners); Hammersley points
        # with Q = 2 are singular beyond 9 parameters, seeded random ones are not (cond 3.1)
        terms.append((3, dict(prior_mean=0.0, prior_std=100.0, c_add=1e-8, rw_rate=1.0, lower=-1000.0,
                              upper=1000.0, excite_rms_min=0.05, excite_inv_vif_min=0.0, excite_in_vif=1.0,
                              conv_drift=10.0, conv_std=40.0)))
        base.update(points="random", seed=1)
    if strut_friction:
        # f_fl..f_rr (N): prior 100 +- 100 N, bounds 0..2000 N, a random walk of 0.1 N^2/s (a
        # 1-sigma drift of 10 N per 1000 s: friction changes with wear and temperature, slowly;
        # 1 N^2/s gave -13 % on rural seed 1 and -42..-57 % on urban seed 11 where 0.1 gives -5 and
        # -36..-43 %), excited while the strut moves (RMS of the smooth sign 0.2: the sensitivity
        # is -s_c, 0 at rest)
        terms.append((4, dict(prior_mean=100.0, prior_std=100.0, c_add=1e-8, rw_rate=0.1, lower=0.0,
                              upper=2000.0, excite_rms_min=0.2, excite_inv_vif_min=0.0, excite_in_vif=1.0,
                              conv_drift=10.0, conv_std=40.0)))
    if aero_pitch and not strut_friction:
        raise ValueError("aero_pitch needs strut_friction (the 17-parameter model has both)")
    if aero_pitch:
        # k_aero (N s^2/m^2): given, not estimated.  The pipeline puts the vehicle description's value
        # in prior_mean, in place of any given here (VehicleConfig.aero_pitch_k: 0 when it has none);
        # prior 0.01 (2.9 N on a corner at 24 m/s, under the strut noise), no random walk, never
        # excited (an infinite threshold), so it holds.  Estimated (excited from 11.3 m/s, prior
        # 0.5) it took the simulated Defender's rural a error from
        # 1.4-1.6 to 0.5-0.6 cm but put the van's at 6.7 cm: there it went to 2.9 where the physics
        # gives 0.29, with the aerodynamics removed from the simulation as well, taking what else
        # changes with the speed (README "Speed").  It stays out of the masses' confounding test
        # (excite_in_vif 0): at a steady speed its term is a front-to-rear load shift that the corner
        # masses give as well, so within a 1 s window the two always look confounded and the test
        # would hold the masses for good (a user who sets it estimated needs this)
        terms.append((1, dict(prior_mean=0.0, prior_std=0.01, c_add=1e-8, rw_rate=0.0, lower=-100.0,
                              upper=100.0, excite_rms_min=math.inf, excite_inv_vif_min=0.0, excite_in_vif=0.0,
                              conv_drift=0.02, conv_std=0.1)))
    n_base = len(Hfltm.params)
    for count, extra in terms:
        for k, v in extra.items():
            base[k] = tuple(base[k]) + (v,) * count
            # a vector of the model before these terms (a configuration written then) keeps their defaults
            if k in overrides and not np.isscalar(overrides[k]) and len(overrides[k]) == n_base:
                overrides = {**overrides, k: tuple(overrides[k]) + (v,) * count}
        n_base += count
    if not (warp_std_N >= 0.0 and math.isfinite(warp_std_N)):
        raise ValueError(f"warp_std_N = {warp_std_N!r}: must be a finite value >= 0")
    if warp_std_N > 0.0:
        base["meas_mode"] = tuple(warp_std_N * w for w in WARP)
    base.update(overrides)
    return GpcEkfConfig(**base)


@dataclass
class EstimateResult:
    """What one step reports.  The filter overwrites this one object in place."""

    mean: np.ndarray                 # parameter means (n)
    std: np.ndarray                  # parameter standard deviations (n)
    predicted: np.ndarray            # predicted outputs at the mean coefficients, Ycoef[0] (n_out)
    innovation: np.ndarray           # z - predicted (n_out); predicted = Ycoef[0] - z_unseen
    converged: np.ndarray            # bool (n)
    excited: np.ndarray              # bool (n)
    nis: float = math.nan            # innovation' S^-1 innovation, ~ chi^2(n_out) when consistent
    flags: int = 0                   # EstimatorFlag bits (plain int: enum ops cost ~1 us)
    steps: int = 0                   # updates done
    skipped: int = 0                 # steps skipped for non-finite input
    resets: int = 0                  # resets to the prior
    outliers: int = 0                # steps whose gain was scaled down by the NIS gate

    @property
    def flag_set(self) -> EstimatorFlag:
        return EstimatorFlag(self.flags)

    def snapshot(self) -> dict[str, Any]:
        """A copy safe to keep (the arrays here are reused next step)."""
        return {
            "mean": self.mean.copy(), "std": self.std.copy(), "predicted": self.predicted.copy(),
            "innovation": self.innovation.copy(), "converged": self.converged.copy(),
            "excited": self.excited.copy(), "nis": self.nis, "flags": int(self.flags),
            "steps": self.steps, "skipped": self.skipped, "resets": self.resets, "outliers": self.outliers,
        }


_SKIPPED = int(EstimatorFlag.SKIPPED_NONFINITE_INPUT)
_RESET_NONFINITE = int(EstimatorFlag.RESET_NONFINITE)
_RESET_NOT_PD = int(EstimatorFlag.RESET_NOT_PD)
_GATED = int(EstimatorFlag.GATED)
_BOUND_HIT = int(EstimatorFlag.BOUND_HIT)
# on which step of each excite_every the excitation and the convergence checks run (the C step too)
EXCITATION_PHASE, CONVERGENCE_PHASE = 1, 2
_FROZEN = int(EstimatorFlag.FROZEN)
_OUTLIER = int(EstimatorFlag.OUTLIER)


class RegressionGpcEkf:
    """Regression-form gPC-EKF over a vectorised model (see module docstring).

    Surface: ``step(u, z) -> EstimateResult``, ``reset()``, ``freeze(on)``,
    ``samples()`` (the current gPC parameter samples, for uncertainty propagation).
    The result's arrays are the filter's own buffers, overwritten every step: copy
    them (``result.snapshot()``) to keep them.
    """

    def __init__(self, model: Any, config: GpcEkfConfig, unseen_force: bool = False) -> None:
        cfg = config
        n = len(model.params)
        m = len(model.outputs)
        if cfg.n_params != n:
            raise ValueError(f"config has {cfg.n_params} parameters, model {type(model).__name__} has {n}")
        if len(cfg.meas_var) != m:
            raise ValueError(f"meas_var has {len(cfg.meas_var)} values, model has {m} outputs")
        self.model, self.config = model, cfg
        self.n, self.m = n, m
        self.basis = GpcBasis(n, cfg.po, cfg.q, points=cfg.points, seed=cfg.seed, cond_max=cfg.cond_max)
        S, N = self.basis.n_terms, self.basis.n_points
        self.S, self.N = S, N
        self._sqrt = cfg.mode == "sqrt"
        std = np.asarray(cfg.prior_std, dtype=float)
        scale = np.where(std > 0, std, 1.0)

        # --- state: gPC coefficients (S x n), row 0 = means, rows 1.. = higher terms ----
        self.coef = np.zeros((S, n))
        self._mean = self.coef[0]
        self._hi = self.coef[1:]
        self._hiT = self._hi.T
        self._prior = np.zeros((S, n))
        self._prior[0] = cfg.prior_mean
        if cfg.po >= 1:
            self._prior[1:1 + n] = np.diag(cfg.prior_std)   # linear terms: psi_{1+d} <-> germ d
        # --- inputs ------------------------------------------------------------------------
        self.u = self._u = np.zeros(len(model.inputs))    # input buffer (see step_in_place)
        self.z = self._z = np.zeros(m)                      # measurement buffer
        # unseen_force: a known force on the body beside each measured one, which the sensor does
        # not see (the anti-roll bars beside the struts), written into z_unseen before each step;
        # the measurement predicted is then the model's output less it
        self.z_unseen = np.zeros(m) if unseen_force else None
        self._pred = np.zeros(m)
        # --- samples: N collocation rows, the mean, then mean + delta_d e_d ------------------
        self._P_all = np.zeros((N + 1 + n, n))
        self._P_smp = self._P_all[:N]
        self._P_mean = self._P_all[N]
        self._P_fd = self._P_all[N + 1:]
        self._Y_all = np.zeros((N + 1 + n, m))
        self._Y_smp = self._Y_all[:N]
        self._Y_mean = self._Y_all[N:N + 1]
        self._Y_fd = self._Y_all[N + 1:]
        self._Y_tail = self._Y_all[N:]
        self._eval = model.bind(self._P_all, self._u, self._Y_all)
        self._A = np.ascontiguousarray(self.basis.A)
        self._A_pinv = np.ascontiguousarray(self.basis.A_pinv)
        # Improvement 2 [51]: c_d s_d mu_d^k added to the samples.  Projecting back,
        # A# (A coef + add) = coef + A# add, since A# A = I: the coefficient update
        # is a constant matrix, added once per step instead of a second projection.
        # Of the addition we keep its projection on the higher terms only: the part on
        # Psi_1 (nonzero because the points' mean is not exactly 0) would walk the means
        # by c s mean(mu) every step, and at PO 0 there is no spread to prop up at all.
        add_coef = self._A_pinv @ (self.basis.points * (np.asarray(cfg.c_add) * scale))
        add_coef[0] = 0.0
        self._add_coef = add_coef
        self._add = np.ascontiguousarray(self._A @ add_coef)
        self._add_on = (not self._sqrt) and S > 1 and bool(np.any(np.asarray(cfg.c_add) > 0))
        self._fd_diag = np.diag(scale)
        self._jac_op = np.hstack([-(1.0 / scale)[:, None], np.diag(1.0 / scale)])   # acts on [Y_mean; Y_fd]
        # --- Kalman algebra -----------------------------------------------------------------
        self._Yc = np.zeros((S, m))
        self._Yc0 = self._Yc[0]
        self._Yh = self._Yc[1:]
        self._YhT = self._Yh.T
        self._Cyy = np.zeros((m, m))
        self._R = np.diag(cfg.meas_var)
        # R's extra direction, R = diag(meas_var) + v v^T: added to C_yy + R, and in sqrt mode
        # one more row v^T K^T of the Joseph product (the C step does the same)
        self._mode = np.asarray(cfg.meas_mode, dtype=float) if any(cfg.meas_mode) else None
        if self._mode is not None:
            self._R += np.outer(self._mode, self._mode)
        # errors in the inputs: the corner accelerometers' noise reaches the predicted strut forces
        # through the corner masses and inertia terms, G = model.az_gain (m x 4) at the current mean,
        # so R_eff = R + s^2 G G^T; in sqrt mode four more rows (s G)^T K^T of the Joseph product
        self._eiv = cfg.accel_noise_mps2 > 0.0
        self._accel_sigma = float(cfg.accel_noise_mps2)
        if self._eiv and not hasattr(model, "az_gain"):
            raise ValueError(f"accel_noise_mps2 needs a model with az_gain (the HFLTM family), not "
                             f"{type(model).__name__}")
        self._sG = np.zeros((m, 4))
        self._sGT = self._sG.T
        self._GG = np.zeros((m, m))
        self._Sf = np.zeros((m, m), order="F")      # C_yy + R, then its Cholesky factor
        # dposv solves S [K^T | w] = [C_py^T | nu] in one call: K^T and S^-1 nu
        self._B = np.zeros((m, n + 1), order="F")
        self._KT = self._B[:, :n]                   # (m x n), F-contiguous
        self._K = self._KT.T                        # (n x m), C-contiguous: np.dot can write it
        self._w = self._B[:, n]
        self._nu = np.zeros(m)
        self._dmean = np.zeros(n)
        self._dhi = np.zeros((S - 1, n))
        self._gate = np.ones((n, 1))
        self._gate0 = self._gate[:, 0]
        self._gate_full = np.zeros((n, m))          # same shape as K: no broadcasting per step
        self._gates_open = False
        self._lower = np.asarray(cfg.lower, dtype=float)
        self._upper = np.asarray(cfg.upper, dtype=float)
        self._bound_flag = 0
        self._var = np.zeros(n)
        self._sq = np.zeros((S - 1, n))
        self._ones_h = np.ones(S - 1)
        if self._sqrt:
            # Joseph form as one product: P' = Z^T Z, Z = [(I-KH) factor ; sqrt(R) K^T]
            e = 0 if self._mode is None else 1
            g = 4 if self._eiv else 0
            self._Z = np.zeros((S - 1 + m + e + g + n, n))
            self._Ztop = self._Z[:S - 1]
            self._Zmid = self._Z[S - 1:S - 1 + m]
            self._Zmode = self._Z[S - 1 + m] if e else None
            self._Zeiv = self._Z[S - 1 + m + e:S - 1 + m + e + g] if g else None
            self._Z[S - 1 + m + e + g:] = np.diag(np.sqrt(np.asarray(cfg.rw_rate) * cfg.dt_s))
            self._ZT = self._Z.T
            self._DsqrtR = np.diag(np.sqrt(np.asarray(cfg.meas_var)))
            self._Pc = np.zeros((n, n))
            self._PcT = self._Pc.T
            self._Pc_diag = np.diagonal(self._Pc)
        # --- excitation (sampled every excite_decim steps) -------------------------------
        self._lam_x = math.exp(-cfg.dt_s * cfg.excite_decim / cfg.excite_window_s)
        self._jacT = np.zeros((n, m))
        self._jacTT = self._jacT.T
        self._J = np.zeros((n, n))
        self._J_diag = np.diagonal(self._J)
        self._Jstep = np.zeros((n, n))
        self._Jn = np.zeros((n, n))                 # symmetric: LAPACK gets it as is
        self._Jn_diag = np.diagonal(self._Jn)
        self._JnT = self._Jn.T                      # F-contiguous view for LAPACK, in place
        self._Jtmp = np.zeros((n, n))
        self._Dn = np.zeros((n, n))
        self._Dn_diag = self._Dn.reshape(n * n)[::n + 1]
        self._jd = np.zeros(n)
        self._ridge = np.eye(n) * 1e-6
        # the confounding test's pairs: 0 between a parameter left out of it and any other
        inv = np.asarray(cfg.excite_in_vif, dtype=float)
        self._vif_pairs = np.outer(inv, inv)
        np.fill_diagonal(self._vif_pairs, 1.0)
        self._jw = 0.0
        self._rms_min2 = np.asarray(cfg.excite_rms_min, dtype=float) ** 2      # the C step gets these
        # a parameter whose threshold is infinite is held: never excited (here the product with the
        # window's weight uses 0 in its place, so that it stays a number, and the flag is cleared)
        self._excitable = np.isfinite(self._rms_min2)
        self._held = None if self._excitable.all() else ~self._excitable
        self._rms_min2_f = np.where(self._excitable, self._rms_min2, 0.0)
        self._ivif_min = np.asarray(cfg.excite_inv_vif_min, dtype=float)
        self._vif_on = bool(np.any(self._ivif_min > 0.0))
        self._decim = cfg.excite_decim
        self._nis_gate = cfg.nis_gate
        self._every = cfg.excite_every
        # --- convergence: the mean over the last conv_window_s, one row per convergence test --
        # (every excite_every steps, in a ring: row (k // every) % rows; NaN = not yet seen)
        rows = max(1, round(cfg.conv_window_s / (cfg.dt_s * cfg.excite_every))) + 1
        self._hist = np.full((rows, n), np.nan)
        self._hdiff = np.zeros((rows, n))
        self._hok = np.zeros((rows, n), dtype=bool)
        self._conv_drift = np.asarray(cfg.conv_drift, dtype=float)
        self._conv_std = np.asarray(cfg.conv_std, dtype=float)
        self._tmp_n = np.zeros(n)
        self._btmp_n = np.zeros(n, dtype=bool)
        self.result = EstimateResult(
            mean=self._mean, std=np.zeros(n), predicted=self._Yc0 if self.z_unseen is None else self._pred,
            innovation=self._nu,
            converged=np.zeros(n, dtype=bool), excited=np.zeros(n, dtype=bool),
        )
        self._frozen = False
        self._k = 0
        self.reset()

    # ------------------------------------------------------------------ public surface
    def state(self) -> dict:
        """What the filter carries between steps beyond its coefficients (the numpy path's;
        :meth:`rt.pipeline.Pipeline.state` gives the same keys in both backends)."""
        return {"steps_since_start": self._k, "jw": float(self._jw), "gates_open": bool(self._gates_open),
                "gate": tuple(float(g) for g in self._gate0), "bound_flag": int(self._bound_flag)}

    #: called at the end of :meth:`reset` (the compiled Pipeline resets the kernel's own state)
    on_reset = None

    def reset(self) -> None:
        """Back to the prior; counters are kept."""
        np.copyto(self.coef, self._prior)
        np.copyto(self._P_all, self._mean)          # valid rows before the first sensitivity sample
        np.add(self._P_fd, self._fd_diag, out=self._P_fd)
        self._J.fill(0.0)
        self._jw = 0.0
        self._hist.fill(np.nan)                     # the window starts again
        self._gate.fill(0.0)
        self._gate_full.fill(0.0)
        self._gates_open = False
        r = self.result
        r.excited.fill(False)
        r.converged.fill(False)
        np.multiply(self._hi, self._hi, out=self._sq)
        np.dot(self._ones_h, self._sq, out=self._var)
        np.sqrt(self._var, out=r.std)
        if self.on_reset is not None:
            self.on_reset()

    def freeze(self, on: bool) -> None:
        """Hold the parameters (e.g. while a strut input is stale); steps still predict."""
        self._frozen = bool(on)

    def samples(self) -> np.ndarray:
        """The current collocation samples of the parameters (N x n), a fresh copy."""
        return self._A @ self.coef

    def step(self, u: np.ndarray, z: np.ndarray) -> EstimateResult:
        """One update with inputs ``u`` and measurement ``z``; never raises."""
        try:
            np.copyto(self.u, u)
            np.copyto(self.z, z)
            return self._step()
        except Exception:  # noqa: BLE001 - the loop must never see an exception
            self._reset_for(_RESET_NONFINITE)
            return self.result

    def step_in_place(self) -> EstimateResult:
        """:meth:`step` on the inputs already written into ``self.u`` and ``self.z``."""
        try:
            return self._step()
        except Exception:  # noqa: BLE001
            self._reset_for(_RESET_NONFINITE)
            return self.result

    # ------------------------------------------------------------------ internals
    def _reset_for(self, flag: int) -> None:
        self.reset()
        r = self.result
        r.resets += 1
        r.flags = flag

    def _bad_step(self, info: int) -> EstimateResult:
        """Classify a failed step (rare path): bad state -> reset, bad input -> skip."""
        r = self.result
        # element by element: a sum of large finite values can overflow one way in numpy's
        # pairwise order and another in the C step's, and the two must decide alike
        if not np.isfinite(self.coef).all():
            self._reset_for(_RESET_NONFINITE)
        elif not np.isfinite(self._nu).all() or not np.isfinite(self._Yc).all():
            # a NaN/inf (or overflow) in u or z that reaches the outputs: skip the step
            r.skipped += 1
            r.flags = _SKIPPED
        else:
            # finite state and inputs, and still no gain: C_yy + R overflowed, or it is not
            # positive definite.  Decided on the matrix, not on the solver's return code: LAPACK
            # and the C step's own Cholesky disagree on the borderline matrices
            self._reset_for(_RESET_NOT_PD if np.isfinite(self._Cyy).all() else _RESET_NONFINITE)
        return r

    def _step(self) -> EstimateResult:
        r = self.result
        dot, mul, sub, add = np.dot, np.multiply, np.subtract, np.add
        self._k += 1
        sample = self._k % self._decim == 0
        # 1. samples P = A coef (+ improvement 2), the mean row, finite-difference rows
        dot(self._A, self.coef, out=self._P_smp)
        if self._add_on:
            add(self._P_smp, self._add, out=self._P_smp)
        if sample:
            np.copyto(self._P_mean, self._mean)
            np.copyto(self._P_fd, self._mean)
            add(self._P_fd, self._fd_diag, out=self._P_fd)
        # 2. outputs at every sample, Y = G(u; P)
        self._eval()
        # 3. projections Ycoef = A# Y; coef = A# P = coef + A# add
        dot(self._A_pinv, self._Y_smp, out=self._Yc)
        if self.z_unseen is None:
            sub(self._z, self._Yc0, out=self._nu)
        else:                               # as the C step: predicted = Y - unseen, nu = z - predicted
            sub(self._Yc0, self.z_unseen, out=self._pred)
            sub(self._z, self._pred, out=self._nu)
        if self._add_on:                    # the projected improvement-2 addition [51]
            add(self.coef, self._add_coef, out=self.coef)
        # 4. gain K = C_py (C_yy + R)^-1   [38], and w = (C_yy + R)^-1 nu for the NIS
        dot(self._YhT, self._Yh, out=self._Cyy)
        add(self._Cyy, self._R, out=self._Sf)
        if self._eiv:                       # + s^2 G G^T at the mean before this update (as the C step)
            self.model.az_gain(self._mean, self._u, self._sG)
            mul(self._sG, self._accel_sigma, out=self._sG)
            dot(self._sG, self._sGT, out=self._GG)
            add(self._Sf, self._GG, out=self._Sf)
        dot(self._hiT, self._Yh, out=self._K)
        np.copyto(self._w, self._nu)
        # decided on the matrix, as the C step does: LAPACK factors a matrix of infinities
        # without complaint (w = 0, NIS = 0) where the C step's Cholesky fails
        if not np.isfinite(self._Sf).all():
            return self._bad_step(-1)
        _, _, info = lapack.dposv(self._Sf, self._B, lower=1, overwrite_a=1, overwrite_b=1)
        nis = float(dot(self._nu, self._w))
        if info != 0 or not math.isfinite(nis):
            return self._bad_step(info)
        r.nis = nis
        K = self._K
        flags = self._bound_flag
        if sample:
            self._sample_sensitivities()
        if nis > self._nis_gate:
            # an outlier (pothole, kerb strike, a glitch): shrink the gain as if R were
            # inflated by NIS / gate; the Joseph form stays a valid covariance for any gain
            mul(K, self._nis_gate / nis, out=K)
            flags |= _OUTLIER
            r.outliers += 1
        # 5. gating [8.2] and excitation
        if self._frozen:
            flags |= _FROZEN
            K.fill(0.0)
        elif not self._gates_open:
            mul(K, self._gate_full, out=K)
            flags |= _GATED
        # 6. update
        dot(K, self._nu, out=self._dmean)
        add(self._mean, self._dmean, out=self._mean)                     # coef[0] += K (z - Ycoef[0])
        dot(self._Yh, self._KT, out=self._dhi)
        if self._sqrt:
            sub(self._hi, self._dhi, out=self._Ztop)                     # (I - KH) factor
            dot(self._DsqrtR, self._KT, out=self._Zmid)                  # sqrt(R) K^T
            if self._Zmode is not None:
                dot(self._mode, self._KT, out=self._Zmode)               # v^T K^T
            if self._Zeiv is not None:
                dot(self._sGT, self._KT, out=self._Zeiv)                 # (s G)^T K^T
            # Z = [(I-KH) factor; sqrt(R) K^T; sqrt(Q dt)]:  Z^T Z = (I-KH)P(I-KH)^T + K R K^T + Q dt
            dot(self._ZT, self._Z, out=self._Pc)
            np.sqrt(self._Pc_diag, out=r.std)
            _, info = lapack.dpotrf(self._PcT, lower=1, overwrite_a=1, clean=1)
            if info != 0:
                self._reset_for(_RESET_NOT_PD)
                return r
            np.copyto(self._hi, self._Pc)                                # coef[1:] = chol(P')^T
        else:
            sub(self._hi, self._dhi, out=self._hi)                       # coef[1:] -= Ycoef[1:] K^T  [37]
            mul(self._hi, self._hi, out=self._sq)
            dot(self._ones_h, self._sq, out=self._var)
            np.sqrt(self._var, out=r.std)
        np.maximum(self._mean, self._lower, out=self._mean)             # bounds (np.clip costs 4 us)
        np.minimum(self._mean, self._upper, out=self._mean)
        if not math.isfinite(float(dot(r.std, self._mean))):
            self._reset_for(_RESET_NONFINITE)
            return r
        # The periodic work is spread over distinct steps so that no single step
        # carries all of it (it would set the p99): sensitivities on k % decim == 0,
        # excitation on k % every == 1, convergence and bounds on k % every == 2.
        phase = self._k % self._every
        if phase == EXCITATION_PHASE:
            self._refresh_excitation()
        elif phase == CONVERGENCE_PHASE:
            self._refresh_convergence()
        r.flags = flags
        r.steps += 1
        return r

    def _sample_sensitivities(self) -> None:
        """J = lam J + Jac^T Jac from the finite-difference rows."""
        # dY/dp_d = (Y(mean + delta_d e_d) - Y(mean)) / delta_d, one row per parameter
        np.dot(self._jac_op, self._Y_tail, out=self._jacT)
        np.dot(self._jacT, self._jacTT, out=self._Jstep)
        np.multiply(self._J, self._lam_x, out=self._J)
        np.add(self._J, self._Jstep, out=self._J)
        self._jw = self._jw * self._lam_x + 1.0

    def _refresh_excitation(self) -> None:
        """Excited flags and gates, every excite_every steps."""
        r = self.result
        J = self._J
        # magnitude: mean-square sensitivity over the window
        np.copyto(self._jd, self._J_diag)
        np.multiply(self._rms_min2_f, self._jw, out=self._tmp_n)
        np.greater_equal(self._jd, self._tmp_n, out=r.excited)
        if self._held is not None:          # an infinite threshold: never excited (the C step's inf
            np.logical_and(r.excited, self._excitable, out=r.excited)   # product is NaN, never >=)
        if self._vif_on:
            # confounding: 1/VIF_d = 1 / (Jn^-1)_dd, Jn = D^-1/2 J D^-1/2 (+ ridge)
            np.sqrt(self._jd, out=self._tmp_n)
            np.add(self._tmp_n, 1e-300, out=self._tmp_n)
            np.reciprocal(self._tmp_n, out=self._tmp_n)
            np.copyto(self._Dn_diag, self._tmp_n)
            np.dot(self._Dn, J, out=self._Jtmp)
            np.dot(self._Jtmp, self._Dn, out=self._Jn)
            np.multiply(self._Jn, self._vif_pairs, out=self._Jn)
            np.add(self._Jn, self._ridge, out=self._Jn)
            _, info = lapack.dpotrf(self._JnT, lower=1, overwrite_a=1, clean=1)
            if info == 0:
                _, info = lapack.dpotri(self._JnT, lower=1, overwrite_c=1)
            if info == 0:
                np.copyto(self._tmp_n, self._Jn_diag)
                np.reciprocal(self._tmp_n, out=self._tmp_n)
                np.greater_equal(self._tmp_n, self._ivif_min, out=self._btmp_n)
                np.logical_and(r.excited, self._btmp_n, out=r.excited)
            else:
                r.excited.fill(False)
        np.copyto(self._gate0, r.excited)
        np.copyto(self._gate_full, self._gate)
        self._gates_open = bool(r.excited.all())

    def _refresh_convergence(self) -> None:
        """Converged and at-bound flags, every excite_every steps."""
        r = self.result
        # converged: the mean has stayed within conv_drift of its value now over the whole
        # window (a window, not an EMA: an EMA remembers the first update's jump from the
        # prior, e^(-t / window), for seconds after the mean has settled), and the spread is small
        H = self._hist
        np.copyto(H[(self._k // self._every) % H.shape[0]], self._mean)
        np.subtract(H, self._mean, out=self._hdiff)
        np.abs(self._hdiff, out=self._hdiff)
        np.less_equal(self._hdiff, self._conv_drift, out=self._hok)       # NaN (not yet seen): False
        np.all(self._hok, axis=0, out=r.converged)
        np.less_equal(r.std, self._conv_std, out=self._btmp_n)
        np.logical_and(r.converged, self._btmp_n, out=r.converged)
        # a mean sitting on a bound
        np.less_equal(self._mean, self._lower, out=self._btmp_n)
        hit = bool(self._btmp_n.any())
        np.greater_equal(self._mean, self._upper, out=self._btmp_n)
        self._bound_flag = _BOUND_HIT if (hit or self._btmp_n.any()) else 0
