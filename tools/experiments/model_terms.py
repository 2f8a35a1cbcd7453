#!/usr/bin/env python3
"""Study (issue 17, not a product path): which missing model terms explain the simulator's strut forces?

HFLTM assumes independent corner masses (a dynamic index of 1) and sees no strut friction.
This runs the numpy gPC-EKF (sqrt mode) over a drive log with HFLTM extended by

* ``--terms inertia``: body-inertia terms from the rotational accelerations the corner
  accelerometers give, ``F_c += q_roll,axle (az_c - az_partner)/2 + q_pitch (az_c - az_side)/2``
  (a rigid body with roll inertia ``k Σ m y²`` needs ``q = -(1 - k) m_c``);
* ``--terms friction``: per-corner Coulomb friction the load cell cannot see,
  ``F_c -= f_c tanh(v_c / v0)`` with ``v_c`` the mapping's strut compression velocity;
* ``--terms both``, or ``none`` (plain HFLTM); ``--fixed-q`` holds the inertia terms at given
  values (the prior, no random walk) instead of estimating them; ``--warp-std`` gives the strut
  forces' warp mode its variance in R (the product's ``[estimator] warp_std_N``),

and prints the errors against the log's truth (RMS over the run after the first 30 s, and
the worst), the NIS gated fraction, and the extra parameters' estimates. Results measured
with it are in the closing notes of issue 17.

    python tools/experiments/model_terms.py drive.csv.gz --terms inertia
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from rt.config import ControllerConfig, vehicle_from_sidecar
from rt.estimation import Hfltm, RegressionGpcEkf, derived_geometry, hfltm_config
from rt.logio import read_log
from rt.stability.mapping import PARTNER, NormalForceMapping

C = ("fl", "fr", "rl", "rr")
SIDE = (2, 3, 0, 1)                       # the other corner on the same side
TERMS = {"none": 0, "friction": 1, "inertia": 2, "both": 3, "inertia-rls": 4}


class HfltmTerms:
    """HFLTM plus the chosen terms; inputs: HFLTM's six, then tanh(v_c / v0) per corner."""

    inputs = Hfltm.inputs + ("s_fl", "s_fr", "s_rl", "s_rr")
    outputs = Hfltm.outputs
    roll_params, pitch_params = Hfltm.roll_params, Hfltm.pitch_params

    def __init__(self, wheelbase_m: float, track_m: float, terms: int) -> None:
        self.base = Hfltm(wheelbase_m=wheelbase_m, track_m=track_m)
        self.wheelbase_m, self.track_m = wheelbase_m, track_m
        names = Hfltm.params
        self.fi = self.qi = None
        if terms & 1:
            self.fi = len(names)
            names += ("f_fl", "f_fr", "f_rl", "f_rr")
        if terms & 2:
            self.qi = len(names)
            names += ("q_roll_f", "q_roll_r", "q_pitch")
        self.params = names

    def _extra(self, P, u, out) -> None:
        if self.fi is not None:
            np.subtract(out, P[:, self.fi:self.fi + 4] * u[6:10], out=out)
        if self.qi is not None:
            az = u[0:4]
            roll = 0.5 * (az - az[list(PARTNER)])
            pitch = 0.5 * (az - az[list(SIDE)])
            q = self.qi
            out += np.column_stack([P[:, q], P[:, q], P[:, q + 1], P[:, q + 1]]) * roll + P[:, q + 2:q + 3] * pitch

    def predict(self, P, u):
        P = np.atleast_2d(P)
        out = self.base.predict(P[:, :9], u[:6])
        self._extra(P, u, out)
        return out

    def bind(self, P, u, out):
        run9 = self.base.bind(P[:, :9], u[:6], out)

        def run() -> None:
            run9()
            self._extra(P, u, out)
        return run


def config(terms: int, dt: float, fixed_q=None, warp_std_N: float = 0.0):
    base = hfltm_config("sqrt", warp_std_N=warp_std_N)
    if not terms:
        return base.replace(dt_s=dt)
    keys = ("prior_mean", "prior_std", "rw_rate", "lower", "upper", "excite_rms_min", "excite_inv_vif_min",
            "conv_drift", "conv_std", "c_add", "excite_in_vif")
    cfg = {k: list(getattr(base, k)) for k in keys}

    def add(k, vals):
        for key, v in zip(keys, vals):
            cfg[key] += [v] * k
    if terms & 1:
        add(4, (100.0, 100.0, 1.0, 0.0, 2000.0, 0.2, 0.0, 10.0, 40.0, 0.0, 1.0))  # N
    if terms & 2 and fixed_q is None:
        add(3, (0.0, 100.0, 1.0, -1000.0, 1000.0, 0.05, 0.0, 10.0, 40.0, 0.0, 1.0))    # kg
    elif terms & 2:                      # configured: the prior held (no random walk, tiny spread)
        add(3, (0.0, 1e-3, 0.0, -1000.0, 1000.0, 0.05, 0.0, 10.0, 40.0, 0.0, 1.0))
        n0 = len(cfg["prior_mean"]) - 3
        cfg["prior_mean"][n0:] = list(fixed_q)
    # Q = 3: Hammersley points with Q = 2 are ill-conditioned beyond 9 parameters
    return dataclasses.replace(base, dt_s=dt, q=3, **{k: tuple(v) for k, v in cfg.items()})


def friction_truth(log) -> dict:
    """rt analyze's truth (:func:`tools.analysis.analyze.friction_truth`), keyed ``f_<corner>``."""
    from rt.tools.analysis.analyze import friction_truth as truth
    return {f"f_{c}": round(v, 1) for c, v in truth(log).items()}


def run(path: str, terms: int, v0: float = 0.01, fixed_q=None, rls_tau_s: float = 100.0,
        warp_std_N: float = 0.0) -> dict:
    from rt.tools.analysis.analyze import truth_series

    log = read_log(path)
    veh = vehicle_from_sidecar(log.sidecar)
    c = log.columns
    U = np.column_stack([c[f"az_body_{x}_mps2"] for x in C] + [c["ax_mps2"], c["ay_mps2"]])
    Z = np.column_stack([c[f"strut_force_{x}_N"] for x in C])
    D = np.column_stack([c[f"strut_disp_{x}_m"] for x in C])
    AU = np.column_stack([c[f"az_unsprung_{x}_mps2"] for x in C])
    dt = float(np.median(np.diff(log.t_s)))
    rls = None
    if terms == 4:                       # two stages: the 9-parameter filter on z - Phi q, q by RLS
        from rt.estimation.rls import Rls
        terms = 0
        rls = Rls(3, 4, lam=1.0 - dt / rls_tau_s, p0=(100.0 ** 2) / 900.0)
        base_model = Hfltm(wheelbase_m=veh.wheelbase_m, track_m=veh.track_m)
        phi = np.zeros((4, 3))
        zc = np.zeros(4)
    model = HfltmTerms(veh.wheelbase_m, veh.track_m, terms)
    est = RegressionGpcEkf(model, config(terms, dt, fixed_q, warp_std_N))
    mp = NormalForceMapping(ControllerConfig(vehicle=veh).mapping, veh.wheelbase_m, veh.track_m,
                            veh.unsprung_mass_kg)
    u = np.zeros(len(model.inputs))
    t_rec, geo, extra = [], [], []
    t0 = time.time()
    for k in range(log.n_rows):
        vel = mp.strut_velocity(D[k], dt, U[k, :4], AU[k])
        u[:6] = U[k]
        u[6:10] = np.tanh(vel / v0)
        if rls is None:
            r = est.step(u, Z[k])
        else:
            az = U[k, :4]
            roll = 0.5 * (az - az[list(PARTNER)])
            phi[:, 0] = [roll[0], roll[1], 0.0, 0.0]
            phi[:, 1] = [0.0, 0.0, roll[2], roll[3]]
            phi[:, 2] = 0.5 * (az - az[list(SIDE)])
            np.subtract(Z[k], phi @ rls.theta, out=zc)
            r = est.step(u, zc)
            if k > 5000:                 # once the filter has its masses
                rls.update(phi, Z[k] - base_model.predict(r.mean[:9], U[k])[0])
        if k % 100 == 0:
            g = derived_geometry(r.mean[:4], veh.wheelbase_m, veh.track_m)
            t_rec.append(log.t_s[k])
            geo.append((g["sprung_mass_kg"], g["a_m"], g["l_m"]))
            extra.append(r.mean[9:].copy() if rls is None else rls.theta.copy())
    t_rec, geo, extra = np.array(t_rec), np.array(geo), np.array(extra)
    tr = truth_series(log)
    idx = np.searchsorted(log.t_s, t_rec)
    late = t_rec >= t_rec[0] + min(30.0, 0.5 * (t_rec[-1] - t_rec[0]))
    e_m = 100 * (geo[late, 0] - tr["sprung_mass_kg"][idx][late]) / tr["sprung_mass_kg"][idx][late]
    e_a = 100 * (geo[late, 1] - tr["a_m"][idx][late])
    e_l = 100 * (geo[late, 2] - tr["l_m"][idx][late])
    rms = lambda x: round(float(np.sqrt(np.mean(x ** 2))), 2)        # noqa: E731
    res = est.result
    out = {"log": str(path), "terms": [k for k, v in TERMS.items() if v == (4 if rls is not None else terms)][0], "mass_rms_pct": rms(e_m),
           "a_rms_cm": rms(e_a), "a_max_cm": round(float(np.abs(e_a).max()), 2), "l_rms_cm": rms(e_l),
           "l_max_cm": round(float(np.abs(e_l).max()), 2), "nis_gated_frac": round(res.outliers / res.steps, 3),
           "wall_s": round(time.time() - t0, 1)}
    if rls is not None:
        out["extra"] = dict(zip(("q_roll_f", "q_roll_r", "q_pitch"), (round(float(x), 1) for x in
                                                                       np.median(extra[late], axis=0))))
    elif terms:
        out["extra"] = dict(zip(model.params[9:], (round(float(x), 1) for x in np.median(extra[late], axis=0))))
        out["true"] = friction_truth(log)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", nargs="+")
    ap.add_argument("--terms", choices=tuple(TERMS), action="append", help="repeatable; default: all four")
    ap.add_argument("--v0", type=float, default=0.01, help="tanh scale of the friction sign model (m/s)")
    ap.add_argument("--warp-std", type=float, default=0.0,
                    help="the strut forces' warp mode in R, N ([estimator] warp_std_N; default 0: none)")
    ap.add_argument("--fixed-q", type=lambda x: tuple(float(v) for v in x.split(",")),
                    help="q_roll_f,q_roll_r,q_pitch held at these values (kg) instead of estimated")
    a = ap.parse_args(argv)
    for path in a.log:
        for t in a.terms or tuple(TERMS):
            print(json.dumps(run(path, TERMS[t], a.v0, a.fixed_q, warp_std_N=a.warp_std)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
