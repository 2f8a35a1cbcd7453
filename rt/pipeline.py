"""The one place that wires estimation -> normal-force mapping -> stability, per sample.

The real-time loop and ``rt analyze`` both drive a :class:`Pipeline`: typed sensor
samples in, estimates, normal forces and warnings out.  No I/O and no clock here;
the caller owns both and passes the sample period.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernel as _kn
from .config import ControllerConfig
from .estimation import (WARP, EstimateResult, HfltmAero, HfltmFriction, RegressionGpcEkf, derived_geometry,
                         friction_sign_gains, hfltm_for, warp_mode)
from .layout import REC
from .stability.mapping import ImuLever, NormalForceMapping, bar_rates, body_roll_rad, static_loads
from .stability.warnings import StabilityMonitor, StabilityResult

# run_rows' record row, by name (rt/layout.py; the kernel fills the same row in C)
_R_MEAN, _R_STD, _R_EXC, _R_CONV = (REC.offset[k] for k in ("mean", "std", "excited", "converged"))
_R_NF = REC.slice("nf_std")
_R_NIS, _R_TTL, _R_STEPS, _R_OUTL = (REC.index(k) for k in ("nis", "min_ttl_s", "steps", "outliers"))
_R_SCALARS = ("sprung_mass_kg", "a_m", "l_m", "sigma_m_kg", "sigma_a_m", "sigma_l_m")
_R_STAB = ("ltr", "ltr_front", "ltr_rear", "margin", "threshold_low_g")

__all__ = ["Pipeline", "PipelineResult"]


def vehicle_warp(meas_mode: tuple, lever: ImuLever) -> tuple:
    """R's extra direction for this vehicle: a ``meas_mode`` along :data:`WARP` (what ``[estimator]
    warp_std_N`` gives) turned to the warp of the vehicle's strut spacing
    (:func:`rt.estimation.warp_mode`), with the same length; any other direction as it is.  On a
    vehicle whose struts are as far apart on both axles the two are the same."""
    if not meas_mode or len(meas_mode) != 4:
        return meas_mode
    amp = math.sqrt(sum(v * v for v in meas_mode))
    if amp == 0.0 or any(abs(v / amp - w) > 1e-12 for v, w in zip(meas_mode, WARP)):
        return meas_mode
    return tuple(amp * w for w in warp_mode(lever.track_front_m, lever.track_rear_m))


def _f64_or_none(x):
    return None if x is None else np.ascontiguousarray(x, dtype=float)

REFRESH_EVERY = 100        # steps between refreshes of the mass/CG spread and the force band (10 Hz)
SPREAD_PHASE, BAND_PHASE = 5, 55   # on which step of those each runs (rt/layout.py puts them in C)


@dataclass
class PipelineResult:
    estimate: EstimateResult
    stability: StabilityResult
    normal_force_N: np.ndarray          # mapped, unfiltered
    normal_force_std_N: np.ndarray      # from the gPC samples, refreshed every 100 steps
    static_N: np.ndarray
    sprung_mass_kg: float = math.nan
    a_m: float = math.nan
    l_m: float = math.nan
    sigma_m_kg: float = math.nan
    sigma_a_m: float = math.nan
    sigma_l_m: float = math.nan
    valid: bool = False


class Pipeline:
    """Per-sample processing; ``step`` returns one reused :class:`PipelineResult`.

    Inputs: ``u = [az_body_fl, az_body_fr, az_body_rl, az_body_rr, ax, ay]`` (m/s^2),
    ``z`` strut forces (N), ``az_unsprung`` (m/s^2, 4) and ``disp`` (m, 4) when
    available, the sample period ``dt_s``, whether the inputs are fresh, the yaw rate (rad/s)
    and the vehicle's speed (m/s) when known (``None``: the speed's term is 0).
    """

    def __init__(self, config: ControllerConfig, backend: str | None = None) -> None:
        self.config = config
        veh = config.vehicle
        self.model = hfltm_for(config.estimator.n_params, veh.wheelbase_m, veh.track_m)
        est_cfg = config.estimator
        if isinstance(self.model, HfltmAero):   # the speed's term is the vehicle description's, held
            k = HfltmAero._AERO
            est_cfg = est_cfg.replace(prior_mean=est_cfg.prior_mean[:k] + (veh.aero_pitch_k(),)
                                      + est_cfg.prior_mean[k + 1:])
        lever = ImuLever.of(veh.chassis, veh.track_m)
        est_cfg = est_cfg.replace(meas_mode=vehicle_warp(est_cfg.meas_mode, lever))
        # the anti-roll bars' force on the body, beside the struts: the filter's known unseen force
        self._bar = bar_rates(veh.chassis)
        self.estimator = RegressionGpcEkf(self.model, est_cfg, unseen_force=any(self._bar))
        self._unseen = self.estimator.z_unseen
        self.mapping = NormalForceMapping(config.mapping, veh.wheelbase_m, veh.track_m, veh.unsprung_mass_kg, lever,
                                          float(veh.chassis.get("tyre_rate_Npm")))
        self.monitor = StabilityMonitor(config.stability, veh.track_m, veh.cg_height, config.mapping.scaled)
        self._u = self.estimator.u[:6]          # write straight into the filter's buffers
        # with strut friction, the model's four more inputs: the smooth sign of each strut's
        # compression velocity, written here before each estimator step
        self._fsign = self.estimator.u[6:10] if isinstance(self.model, HfltmFriction) else None
        # its gains in compression and rebound (1, 1 for a symmetric strut)
        self._fgain = friction_sign_gains(veh.strut_friction_asym)
        self._fasym = self._fgain != (1.0, 1.0)
        # with the speed's pitch load transfer, one more: the speed (0 when not known)
        self._speed = self.estimator.u[10:11] if isinstance(self.model, HfltmAero) else None
        self._z = self.estimator.z
        self._u_az = self._u[0:4]
        self._g = np.full(4, 9.80665)
        self._zero4 = np.zeros(4)
        self._static = np.zeros(4)
        self._k = 0
        self._latched = False
        self._resets_seen = 0
        self._L, self._B = veh.wheelbase_m, veh.track_m
        self._P = None
        self._dt = config.estimator.dt_s
        self._std_limit = 2.0 * float(max(config.estimator.conv_std[:4]))
        self.result = PipelineResult(self.estimator.result, self.monitor.result, self.mapping.result.force_N,
                                     self.mapping.result.std_N, self._static)
        self._refresh_spread()
        # the compiled kernel (rt/kernel.py) works in place on the buffers above
        self.backend, self.backend_reason = _kn.resolve(backend, self.model)
        self._kern = None
        if self.backend == "compiled":
            self._kern = _kn.make_kernel(self)
            _kn.sync(self, self._kern.report(1))
            self.estimator.on_reset = self._reset_kernel_estimator

    def _reset_kernel_estimator(self) -> None:
        self._kern.reset_estimator()
        _kn.sync(self, self._kern.report(0))

    def state(self) -> dict:
        """The state each part carries from one step to the next beyond its results, the same
        keys in both backends (the compiled kernel keeps these in C): estimator
        (``steps_since_start``, ``jw``, ``gates_open``, ``gate``, ``bound_flag``), mapping
        (``strut_vel_mps``, ``strut_acc_bias_mps2``, ``yaw_acc``, and ``acc_cg``: the last step's ax, ay at the CG), monitor (``level``, ``since_s``), pipeline
        (``pipeline_steps``, ``latched``)."""
        if self._kern is not None:
            k = self._kern.state()
            k["gate"] = tuple(k["gate"])
            pick = lambda *names: {n: k[n] for n in names}                         # noqa: E731
            return {"estimator": pick("steps_since_start", "jw", "gates_open", "gate", "bound_flag"),
                    "mapping": pick("strut_vel_mps", "strut_acc_bias_mps2", "yaw_acc", "acc_cg"), "monitor": pick("level", "since_s"),
                    "pipeline": {"pipeline_steps": k["pipeline_steps"], "latched": bool(k["latched"])}}
        return {"estimator": self.estimator.state(), "mapping": self.mapping.state(), "monitor": self.monitor.state(),
                "pipeline": {"pipeline_steps": self._k, "latched": self._latched}}

    @property
    def estimates_converged(self) -> bool:
        """The convergence latch alone (``result.valid`` also needs fresh inputs)."""
        return self._latched

    def reset(self) -> None:
        if self._kern is not None:
            self._kern.reset()
            _kn.sync(self, self._kern.report(1))
            return
        self.estimator.reset()
        self.monitor.reset()
        self._k = 0
        self._latched = False
        self._refresh_spread()

    # ---------------------------------------------------------------------------------
    def step(self, u: np.ndarray, z: np.ndarray, az_unsprung: np.ndarray | None = None,
             disp: np.ndarray | None = None, dt_s: float | None = None, inputs_valid: bool = True,
             yaw_rate: float | None = None, speed_mps: float | None = None) -> PipelineResult:
        if self._kern is not None:
            # the kernel copies u and z itself when they are float64 rows of the right length
            # (np.copyto's checks cost as much again as the copy); anything else goes through
            # np.copyto below, which converts or raises as it always has
            try:
                rep = self._kern.step(u, z, az_unsprung, disp, self._dt if dt_s is None else dt_s,
                                      inputs_valid, math.nan if yaw_rate is None else yaw_rate,
                                      self.estimator._frozen, math.nan if speed_mps is None else speed_mps)
            except TypeError:
                pass
            else:
                _kn.sync(self, rep)
                return self.result
        np.copyto(self._u, u)
        np.copyto(self._z, z)
        return self._step(az_unsprung, disp, dt_s, inputs_valid, yaw_rate, speed_mps)

    def step_in_place(self, az_unsprung=None, disp=None, dt_s=None, inputs_valid=True,
                      yaw_rate=None, speed_mps=None) -> PipelineResult:
        """:meth:`step` on inputs already written into ``estimator.u`` and ``estimator.z``."""
        return self._step(az_unsprung, disp, dt_s, inputs_valid, yaw_rate, speed_mps)

    def _step(self, az_unsprung, disp, dt_s, inputs_valid, yaw_rate, speed_mps=None) -> PipelineResult:
        if self._kern is not None:
            dt = self._dt if dt_s is None else dt_s
            yaw = math.nan if yaw_rate is None else yaw_rate
            speed = math.nan if speed_mps is None else speed_mps
            frozen = self.estimator._frozen
            try:
                rep = self._kern.step(None, None, az_unsprung, disp, dt, inputs_valid, yaw, frozen, speed)
            except TypeError:             # lists or other dtypes: as numpy's copyto would take them
                rep = self._kern.step(None, None, _f64_or_none(az_unsprung), _f64_or_none(disp), float(dt),
                                      bool(inputs_valid), float(yaw), frozen, float(speed))
            _kn.sync(self, rep)
            return self.result
        # Scalars are taken out as Python floats once: numpy scalar arithmetic is several
        # times slower, and this stage runs at 1 kHz.
        res = self.result
        dt = dt_s if dt_s is not None else self._dt
        vel = self.mapping.strut_velocity(disp, dt, self._u_az if az_unsprung is not None else None, az_unsprung)
        if self._fsign is not None:
            if vel is None:
                self._fsign.fill(0.0)       # no displacement sensors: no friction regressor (not excited)
            else:
                np.divide(vel, HfltmFriction.SIGN_VEL_MPS, out=self._fsign)       # as the C step
                np.tanh(self._fsign, out=self._fsign)
                if self._fasym:             # compression and rebound friction differ (as the C step)
                    fs, (g_in, g_out) = self._fsign, self._fgain
                    for i in range(4):
                        s = float(fs[i])
                        fs[i] = s * g_in if s > 0.0 else s * g_out
        if self._speed is not None:         # a missing or non-finite speed: no term (as the C step)
            self._speed[0] = speed_mps if speed_mps is not None and math.isfinite(speed_mps) else 0.0
        if self._unseen is not None:        # the bars' force on the body (0 without displacements)
            un, kb = self._unseen, self._bar
            if disp is None:
                un.fill(0.0)
            else:
                d0, d1, d2, d3 = disp.tolist()
                un[0], un[1], un[2], un[3] = kb[0] * (d0 - d1), kb[1] * (d1 - d0), kb[2] * (d2 - d3), kb[3] * (d3 - d2)
        est = self.estimator.step_in_place()
        self._k += 1
        L, B = self._L, self._B
        m0, m1, m2, m3 = est.mean.tolist()[:4]
        ms = m0 + m1 + m2 + m3
        a_m = (m2 + m3) * L / ms if ms > 0 else math.nan                    # [124]
        l_m = (m1 + m3) * B / ms if ms > 0 else math.nan                    # [125]
        res.sprung_mass_kg, res.a_m, res.l_m = ms, a_m, l_m
        # the 10 Hz refreshes run on different steps so that no single step carries both
        # (the loop's compute p99 is set by its heaviest tick)
        # (and off the filter's own periodic steps, k % 10 == 0 and k % 50 in {1, 2})
        phase = self._k % REFRESH_EVERY
        if phase == SPREAD_PHASE:
            self._refresh_spread()
        elif phase == BAND_PHASE:
            self._refresh_band(az_unsprung, disp)
        ax, ay = self._u[4:6].tolist()
        azu = self._g if az_unsprung is None else az_unsprung
        ff = None
        if self._fsign is not None:      # the estimated friction force f_c s_c, for the mapping's share,
            f = est.mean.tolist()[12:16]  # from each corner whose friction has converged (0 before)
            s = self._fsign.tolist()
            cv = est.converged.tolist()[12:16]
            ff = [f[i] * s[i] if cv[i] else 0.0 for i in range(4)]
        force = self.mapping.map(self._z, azu, disp, ax, ay, ms, a_m, l_m, dt, yaw_rate,
                                 self._u_az if az_unsprung is not None else None, self._u_az, vel, ff)
        roll = 0.0
        if disp is not None:
            # body roll from the strut displacements: left side up compresses the right struts
            roll = body_roll_rad(disp.tolist(), *self.mapping.strut_track)
        # Valid once all corner masses have converged, and until the estimator resets,
        # a mass spread grows past twice its convergence bound, or an input goes stale:
        # a latch, so the warning output does not flicker with the converged flags.
        if est.resets != self._resets_seen:
            self._resets_seen = est.resets
            self._latched = False
        c0, c1, c2, c3 = est.converged.tolist()[:4]
        if c0 and c1 and c2 and c3:
            self._latched = True
        elif self._latched and max(est.std.tolist()[:4]) > self._std_limit:
            self._latched = False
        valid = bool(inputs_valid and self._latched)
        res.valid = valid
        self.monitor.step(dt, force, self._static, ay, roll, l_m, B - l_m, res.sigma_l_m, valid)
        return res

    # ---------------------------------------------------------------------------------
    def run_rows(self, U, Z, AZU, D, YR, DT, k0: int, k1: int, first: int, every: int, rec: np.ndarray,
                 pred: np.ndarray, nforce: np.ndarray, level: np.ndarray, traction: np.ndarray,
                 SP=None) -> None:
        """Step log rows ``k0..k1-1`` (``rt analyze``): inputs always valid, never frozen.

        ``U`` (T x 6), ``Z`` (T x 4), ``AZU``/``D`` (T x 4 or None), ``YR`` (T, NaN = no gyro, or
        None), ``DT`` (T) and ``SP`` (T, the speed, NaN = not known, or None) are the rows; per row,
        ``pred``, ``nforce`` (T x 4), ``level`` (T, int8)
        and ``traction`` (T x 4, bool) are written, and every ``every``-th row from ``first`` a
        row of ``rec`` (columns :data:`rt.kernel.REC_FIELDS`).  Both backends fill the same arrays.
        """
        if self._kern is not None:
            changed = self._kern.run_rows(U, Z, AZU, D, YR, DT, k0, k1, first, every, rec, pred, nforce,
                                          level, traction.view(np.uint8), SP)
            _kn.sync(self, self._kern.report(changed))
            return
        step = self._step
        u, z = self._u, self._z
        r, st, nf = self.estimator.result, self.monitor.result, self.mapping.result.force_N
        yr = YR.tolist() if YR is not None else None
        sp = SP.tolist() if SP is not None else None
        dts = DT.tolist()
        n = self.estimator.n              # the record's parameter groups hold up to N_PARAMS_MAX
        r_mean, r_std, r_exc, r_conv = (slice(o, o + n) for o in (_R_MEAN, _R_STD, _R_EXC, _R_CONV))
        for k in range(k0, k1):
            u[:] = U[k]
            z[:] = Z[k]
            y = yr[k] if yr is not None else None
            res = step(AZU[k] if AZU is not None else None, D[k] if D is not None else None, dts[k], True,
                       None if y is None or y != y else y, sp[k] if sp is not None else None)
            pred[k] = r.predicted
            nforce[k] = nf
            traction[k] = st.traction
            level[k] = st.level
            if k >= first and (k - first) % every == 0 and (k - first) // every < rec.shape[0]:
                o = rec[(k - first) // every]
                o[r_mean], o[r_std], o[_R_NIS] = r.mean, r.std, r.nis
                o[r_exc], o[r_conv] = r.excited, r.converged
                for name in _R_SCALARS:
                    o[REC.index(name)] = getattr(res, name)
                o[_R_NF] = res.normal_force_std_N
                for name in _R_STAB:
                    o[REC.index(name)] = getattr(st, name)
                o[_R_TTL] = float(st.ttl_s.min())
                o[_R_STEPS], o[_R_OUTL] = r.steps, r.outliers

    def _refresh_spread(self) -> None:
        """Mass/CG standard deviations and static loads (periodic)."""
        res = self.result
        veh = self.config.vehicle
        g = self.geometry()
        if not math.isfinite(g["a_m"]):
            return
        np.copyto(self._static, static_loads(g["sprung_mass_kg"], g["a_m"], g["l_m"], veh.wheelbase_m,
                                             veh.track_m, veh.unsprung_mass_kg))
        gs, self._P = self._geometry_samples()
        res.sigma_m_kg, res.sigma_a_m, res.sigma_l_m = gs

    def _refresh_band(self, az_unsprung=None, disp=None) -> None:
        """The normal-force band from the gPC samples of mass and CG (periodic)."""
        P = self._P
        if P is None:
            return
        u = self._u
        self.mapping.band(self._z, self._g if az_unsprung is None else az_unsprung, disp, float(u[4]),
                          float(u[5]), P[0], P[1], P[2], self.estimator.basis.A_pinv)

    def _geometry_samples(self):
        est = self.estimator
        P = est.samples()
        veh = self.config.vehicle
        m = P[:, :4].sum(axis=1)
        a = (P[:, 2] + P[:, 3]) * veh.wheelbase_m / m
        l_ = (P[:, 1] + P[:, 3]) * veh.track_m / m
        coef = est.basis.A_pinv @ np.column_stack([m, a, l_])
        std = np.sqrt((coef[1:] ** 2).sum(axis=0))
        return (float(std[0]), float(std[1]), float(std[2])), (m, a, l_)

    # ---------------------------------------------------------------------------------
    def geometry(self, mean: np.ndarray | None = None) -> dict[str, float]:
        """Total sprung mass and CG position [124]-[125] from the corner masses."""
        m = self.estimator.result.mean if mean is None else mean
        veh = self.config.vehicle
        return derived_geometry(m[:4], veh.wheelbase_m, veh.track_m)
