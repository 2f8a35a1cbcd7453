"""``rt calibrate TRAIN_LOG ... --validate LOG ... -o vehicle.toml``: fit the normal-force mapping.

Runs the real-time pipeline over logs that have wheel-force-transducer truth
(``true_tire_fz_{c}_N``), builds the mapping features of :mod:`rt.stability.mapping`
from the live sensors and the estimator's mass and CG at every ``--every``-th row, and
fits the coefficients of each wheel by least squares pulled toward the vehicle
description's physical coefficients (:func:`fit`); features the drives do not excite
stay at the description.  Reports training and validation RMS and peak error per wheel,
in N and as a share of the static load (the form of Tables 9.2-9.9), the excitation of
each feature, and writes the calibration, with the vehicle and the final estimates as
the estimator's starting point, into a controller TOML -- or refuses (:func:`run`).
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rt.config import ConfigError, ControllerConfig, load_config, vehicle_from_sidecar
from rt.logio import CORNERS, LogError, read_log
from rt.pipeline import Pipeline
from rt.estimation.models import G_MPS2
from rt.stability.mapping import (CAL_BLEND_SPAN, FEATURES, N_FEATURES, VALIDATION_MAX_ERROR_PCT, MappingConfig,
                                  calibration_weight, features, tyre_roll_rad)

WARMUP_S = 10.0


def collect(log, config: ControllerConfig, every: int = 5):
    """Features (k, 4, F), truth (k, 4), static loads (k, 4), time (k,) after the warm-up."""
    from rt.tools.analysis.analyze import _held, config_for_log

    config = config_for_log(log, config)
    names = ([f"strut_force_{c}_N" for c in CORNERS] + [f"az_body_{c}_mps2" for c in CORNERS]
             + ["ax_mps2", "ay_mps2"] + [f"az_unsprung_{c}_mps2" for c in CORNERS]
             + [f"strut_disp_{c}_m" for c in CORNERS] + ["yaw_rate_radps"])
    missing = [n for n in names[10:] + [f"true_tire_fz_{c}_N" for c in CORNERS] if n not in log.columns]
    has_speed = log.has("speed_mps")                # the estimator's speed term, as rt analyze runs it
    names += ["speed_mps"] if has_speed else []
    if missing:
        raise LogError(f"{log.path}: calibration needs column(s) {', '.join(missing)}")
    arr, first = _held(log, names)
    truth = np.column_stack([log.columns[f"true_tire_fz_{c}_N"] for c in CORNERS])
    # the features read the mapping's strut-velocity and yaw-acceleration state: Pipeline.state()
    # gives it in either backend
    pipe = Pipeline(config)
    t = log.t_s
    X, Y, S, tt = [], [], [], []
    phi = np.zeros((4, N_FEATURES))
    h_s = config.mapping.h_s_m
    veh = config.vehicle
    tyre_rate = float(veh.chassis.get("tyre_rate_Npm"))
    for k in range(first, arr.shape[0]):
        row = arr[k]
        res = pipe.step(row[4:10], row[0:4], row[10:14], row[14:18], config.estimator.dt_s, yaw_rate=float(row[18]),
                        speed_mps=float(row[19]) if has_speed else None)
        if (k - first) % every or t[k] - t[first] < WARMUP_S or not np.isfinite(truth[k]).all():
            continue
        ms = pipe.state()["mapping"]
        ax, ay = ms["acc_cg"]           # the IMU's ax, ay at the CG, as the step mapped them
        # the tyres' roll from the wheel-force truth (the step takes it from its own mapped forces)
        phi_t = tyre_roll_rad(truth[k], res.sprung_mass_kg, res.a_m, res.l_m, veh.wheelbase_m, veh.track_m,
                              veh.unsprung_mass_kg, tyre_rate)
        features(row[0:4], row[10:14], row[14:18], ax, ay,
                 res.sprung_mass_kg, res.a_m, res.l_m, veh.wheelbase_m,
                 veh.track_m, h_s, phi, np.asarray(ms["strut_vel_mps"]), ms["yaw_acc"], veh.unsprung_mass_kg,
                 pipe.mapping.strut_track, phi_t)
        X.append(phi.copy())
        Y.append(truth[k])
        S.append(res.static_N.copy())
        tt.append(t[k])
    if not X:
        raise LogError(f"{log.path}: no rows after the {WARMUP_S:.0f} s warm-up to calibrate on")
    return np.array(X), np.array(Y), np.array(S), np.array(tt), pipe


#: How far a calibration may move each coefficient from the vehicle description, as
#: (relative to the described value, absolute floor): the prior's standard deviation.
#: ``const`` has none: a free constant would carry the static load and break with payload.
PRIOR_STD = {"sf_own": (0.0, 0.05), "sf_partner": (0.0, 0.05), "az_unsprung": (0.3, 10.0),
             "az_unsprung_partner": (0.3, 10.0), "roll": (0.0, 0.15), "pitch": (0.0, 0.15),
             "eta_height": (0.0, 0.3), "eta_roll": (0.0, 0.3), "friction": (0.5, 60.0), "yaw_acc": (0.0, 0.0),
             "body_roll": (0.0, 0.15), "arb": (0.3, 0.0), "unsprung_lat": (0.0, 0.15), "const": (0.0, 0.0)}
# ``arb`` has no floor: an axle without a bar (rate 0, given or defaulted) keeps none.  With a
# 4000 N/m floor a lap's fit gave the Defender's barless axles 2600-6600 N/m (VIF 300-2700 against
# the roll terms: on a lap the struts' displacement difference follows ay), which then missed the
# loaded ramp to lift by 2.9 % of static (1.7 % without it; README, Stability).
#: Features never fitted (prior std 0 above), and why: they stay at the vehicle description.
NOT_FITTED = {
    "const": "a free constant would carry the static load and break with payload",
    # Fitted on a dynamic lap, yaw_acc came out at half its described value (Defender 440 -> 171 N s^2,
    # van 508 -> 242) while the van's transient drives fit it at 475-511: on the lap it absorbs a
    # speed-dependent term the model lacks (the residual follows speed x yaw acceleration). Held at the
    # description, the worst held-out wheel went 3.2 -> 2.5 % (Defender), 2.3 -> 2.1 % (van), 1.5 -> 1.4 %
    # (saloon) on seeds the choice was not made on (README, Stability).
    "yaw_acc": "h_rc I_z / (L B) from the description; a fit on a lap absorbs a speed-dependent term into it",
}
#: What drive excites each feature: said when the training drives leave one at its prior.
EXCITE_HINT = {"sf_own": "load moving through the struts (cornering both ways, braking)",
               "sf_partner": "cornering both ways", "az_unsprung": "road input (a rough road, speed bumps)",
               "az_unsprung_partner": "road input on one side (a rough road)",
               "roll": "cornering in both directions (a sine sweep, lane changes)",
               "pitch": "braking and accelerating (stops, a brake test)", "eta_height": "hard cornering",
               "eta_roll": "hard cornering", "friction": "strut motion (a rough road)",
               "yaw_acc": "quick steering reversals (a slalom, lane changes)",
               "body_roll": "cornering in both directions", "arb": "cornering in both directions",
               "unsprung_lat": "cornering in both directions", "const": ""}
#: Without these identified on every wheel a calibration is refused: the rest may stay at the prior.
REQUIRED = ("sf_own", "roll", "pitch")
NOISE_N = 30.0           # strut-force sensor noise the residual is weighed with
CORR_SAMPLES = 20        # neighbouring samples (at --every 5, 0.1 s) that carry one sample's information
EXCITED_BELOW = 0.5      # a feature is identified when the data shrink its prior std below this share


def prior_std(c0: np.ndarray) -> np.ndarray:
    rel = np.array([PRIOR_STD[f][0] for f in FEATURES])
    floor = np.array([PRIOR_STD[f][1] for f in FEATURES])
    return np.maximum(rel * np.abs(c0), floor)


@dataclass
class Fit:
    coef: np.ndarray                 # (4, F)
    excited: np.ndarray              # (4, F) bool: identified by the data (else held at the prior)
    shrink: np.ndarray               # (4, F) posterior std / prior std
    vif: np.ndarray                  # (4, F) variance inflation of each feature among the others
    cond: np.ndarray                 # (4,) condition number of the scaled design


def fit(X: np.ndarray, Y: np.ndarray, prior: np.ndarray | None = None) -> Fit:
    """Regularised least squares toward the physical ``prior`` (Bayesian, Gaussian prior).

    Per wheel: ``(X'X / s^2 + T^-1) d = X' (y - X c0) / s^2`` for ``d = c - c0``, with
    ``s^2 = NOISE_N^2 CORR_SAMPLES`` (the samples are correlated) and ``T`` the prior's
    variances; a feature the data do not shrink below ``EXCITED_BELOW`` of its prior
    std stays at the prior.  Without a prior: plain least squares (all features free).
    """
    n, _, F = X.shape
    if prior is None:
        coef = np.zeros((4, F))
        for i in range(4):
            coef[i], *_ = np.linalg.lstsq(X[:, i, :], Y[:, i], rcond=None)
        return Fit(coef, np.ones((4, F), bool), np.zeros((4, F)), np.ones((4, F)), np.ones(4))
    s2 = NOISE_N ** 2 * CORR_SAMPLES
    coef = prior.copy()
    excited = np.zeros((4, F), bool)
    shrink = np.ones((4, F))
    vif = np.full((4, F), np.inf)
    cond = np.full(4, np.inf)
    for i in range(4):
        tau = prior_std(prior[i])
        free = tau > 0
        A = X[:, i, free]
        r = Y[:, i] - X[:, i, :] @ prior[i]
        # excitation: the posterior std of each free coefficient against its prior std
        H = A.T @ A / s2 + np.diag(1.0 / tau[free] ** 2)
        post = np.sqrt(np.diag(np.linalg.inv(H)))
        shrink[i, free] = post / tau[free]
        # collinearity, reported: VIF from the correlation of the centred columns, and the condition
        # number of the design scaled by the prior std (the units the fit moves in)
        Ac = A - A.mean(axis=0)
        sd = Ac.std(axis=0)
        live = sd > 0
        if live.sum() >= 2:
            R = np.corrcoef(Ac[:, live], rowvar=False)
            v = np.full(live.size, np.inf)
            v[live] = np.diag(np.linalg.pinv(R))
            vif[i, np.flatnonzero(free)] = v
        else:
            vif[i, np.flatnonzero(free)[live]] = 1.0
        cond[i] = np.linalg.cond(A * tau[free])
        ex = np.zeros(F, bool)
        ex[np.flatnonzero(free)] = shrink[i, free] < EXCITED_BELOW
        excited[i] = ex
        if ex.any():
            B = X[:, i, ex]
            Hx = B.T @ B / s2 + np.diag(1.0 / tau[ex] ** 2)
            coef[i, ex] = prior[i, ex] + np.linalg.solve(Hx, B.T @ r / s2)
    return Fit(coef, excited, shrink, vif, cond)


#: the share of the training samples whose |ay| sets a calibration's lateral range (percentile)
RANGE_PERCENTILE = 99.0


def lateral_acceleration(X: np.ndarray, S: np.ndarray, track_m: float, unsprung_mass_kg) -> np.ndarray:
    """Each sample's ay at the CG (m/s^2) from its features, as the step had it: the front-left
    and rear-left roll features (shares b and a) sum to ``-m ay / B``, the static loads to
    ``g (m + m_u)`` (refreshed at 10 Hz: the mass, and so this ay, within a few tenths of a
    percent of the step's)."""
    ir = FEATURES.index("roll")
    m = S.sum(axis=1) / G_MPS2 - float(sum(unsprung_mass_kg))
    return -track_m * (X[:, 0, ir] + X[:, 2, ir]) / m


def lateral_range(X: np.ndarray, S: np.ndarray, track_m: float, unsprung_mass_kg) -> float:
    """A calibration's lateral range: the RANGE_PERCENTILE of the training samples' |ay|."""
    return float(np.percentile(np.abs(lateral_acceleration(X, S, track_m, unsprung_mass_kg)), RANGE_PERCENTILE))


def predict(X: np.ndarray, coef: np.ndarray, prior: np.ndarray | None = None, ay: np.ndarray | None = None,
            ay_range_mps2: float = 0.0) -> np.ndarray:
    """The mapped forces (k, 4) as the step maps them: beyond ``ay_range_mps2`` the coefficients
    go toward ``prior`` (calibration_weight)."""
    pred = np.einsum("kif,if->ki", X, coef)
    if prior is not None and ay is not None and ay_range_mps2 > 0:
        w = calibration_weight(ay, ay_range_mps2)[:, None]
        pred = w * pred + (1.0 - w) * np.einsum("kif,if->ki", X, prior)
    return pred


def errors(X: np.ndarray, Y: np.ndarray, S: np.ndarray, coef: np.ndarray, prior: np.ndarray | None = None,
           ay: np.ndarray | None = None, ay_range_mps2: float = 0.0) -> dict:
    pred = predict(X, coef, prior, ay, ay_range_mps2)
    e = pred - Y
    rms = np.sqrt(np.mean(e ** 2, axis=0))
    static = np.median(S, axis=0)
    return {"rms_N": rms, "peak_N": np.max(np.abs(e), axis=0), "rms_pct_static": 100 * rms / static}


def validate(log, config: ControllerConfig, coef: np.ndarray, prior: np.ndarray,
             max_error_pct: float = VALIDATION_MAX_ERROR_PCT,
             train_err: dict | None = None, every: int = 5,
             ay_range_mps2: float = 0.0) -> tuple[dict, dict, list[str]]:
    """A calibration's validation on one drive: its errors (as the step maps them, toward the
    description beyond ``ay_range_mps2``), the description's (``prior``) errors, and the reasons
    ``rt calibrate`` would refuse it for (empty: it holds).  The rules: a wheel above
    ``max_error_pct`` % of static; more than 3x its training error (when ``train_err`` is known)
    and above 1 %; worse than the uncalibrated description."""
    X, Y, S, _, _ = collect(log, config, every)
    veh = config.vehicle
    ay = lateral_acceleration(X, S, veh.track_m, veh.unsprung_mass_kg)
    ev, e0 = errors(X, Y, S, coef, prior, ay, ay_range_mps2), errors(X, Y, S, prior)
    reasons = []
    for i, c in enumerate(CORNERS):
        pv, p0 = ev["rms_pct_static"][i], e0["rms_pct_static"][i]
        pt = None if train_err is None else train_err["rms_pct_static"][i]
        if pv > max_error_pct:
            reasons.append(f"{log.path.name}: {c} validation RMS {pv:.2f} % of static > {max_error_pct:g} %")
        elif pt is not None and pv > 3.0 * pt and pv > 1.0:
            reasons.append(f"{log.path.name}: {c} validation RMS {pv:.2f} % is {pv / pt:.1f}x training "
                           f"({pt:.2f} %): the fit does not carry over")
        if pv > p0 * 1.05 and pv > 1.0:
            reasons.append(f"{log.path.name}: {c} validation RMS {pv:.2f} % is worse than the uncalibrated "
                           f"description's {p0:.2f} %")
    return ev, e0, reasons


def excitation_table(f: Fit) -> str:
    lines = ["excitation (posterior/prior std, * = not excited: held at the vehicle description; VIF)",
             f"  {'feature':20s} " + " ".join(f"{c:>13s}" for c in CORNERS)]
    for j, name in enumerate(FEATURES):
        if name in NOT_FITTED:
            lines.append(f"  {name:20s} not fitted: {NOT_FITTED[name]}")
            continue
        cells = []
        for i in range(4):
            vif = f.vif[i, j]
            v = "inf" if not np.isfinite(vif) else (f"{vif:.0f}" if vif < 1e4 else f"{vif:.0e}")
            cells.append(f"{f.shrink[i, j]:.2f}{' ' if f.excited[i, j] else '*'} {v:>6s}")
        lines.append(f"  {name:20s} " + " ".join(f"{c:>13s}" for c in cells))
    lines.append("  condition number (prior-scaled): " + ", ".join(f"{c} {v:.0f}" for c, v in zip(CORNERS, f.cond)))
    return "\n".join(lines)


def _held_reason(name: str, f: Fit, prior: np.ndarray) -> str:
    """Why a feature stayed at the description: the drive that would excite it, or, on wheels
    whose prior has no spread (a barless axle's ``arb``), that the description has none."""
    j = FEATURES.index(name)
    fixed = [c for i, c in enumerate(CORNERS) if not f.excited[i, j] and prior_std(prior)[i, j] == 0.0]
    unexcited = [c for i, c in enumerate(CORNERS) if not f.excited[i, j] and c not in fixed]
    parts = [f"needs {EXCITE_HINT[name]}"] if unexcited else []
    if fixed:
        parts.append(f"none described on {' '.join(fixed)}: kept at {prior[CORNERS.index(fixed[0]), j]:g}")
    return f"{name} ({'; '.join(parts)})"


def not_excited(f: Fit, names=FEATURES) -> list[str]:
    return [n for j, n in enumerate(FEATURES) if n in names and n not in NOT_FITTED and not f.excited[:, j].all()]


def _table(name: str, err: dict) -> str:
    lines = [f"{name}"]
    lines.append(f"  {'wheel':6s} {'RMS (N)':>9s} {'peak (N)':>9s} {'RMS % static':>13s}")
    for i, c in enumerate(CORNERS):
        lines.append(f"  {c:6s} {err['rms_N'][i]:9.0f} {err['peak_N'][i]:9.0f} {err['rms_pct_static'][i]:13.2f}")
    return "\n".join(lines)


def write_toml(path: Path, cfg: ControllerConfig, coef: np.ndarray, pipe: Pipeline, source: str,
               validated: bool = True, ay_range_mps2: float = 0.0) -> None:
    veh = cfg.vehicle
    est = pipe.estimator.result
    lines = [
        f"# written by rt calibrate from {source}",
        "[vehicle]",
        f"wheelbase_m = {veh.wheelbase_m!r}",
        f"track_m = {veh.track_m!r}",
        "unsprung_mass_kg = { " + ", ".join(f"{c} = {m!r}" for c, m in zip(CORNERS, veh.unsprung_mass_kg)) + " }",
    ]
    for k, v in veh.chassis.values:                 # the description the prior came from
        lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
    if veh.aero_cda_m2 or veh.aero_pitch_arm_m:     # and the drag's, which the estimator's speed term used
        lines += [f"aero_cda_m2 = {veh.aero_cda_m2!r}", f"aero_pitch_arm_m = {veh.aero_pitch_arm_m!r}"]
    if veh.strut_friction_asym:                      # and the struts' friction asymmetry, its friction sign's
        lines += [f"strut_friction_asym = {veh.strut_friction_asym!r}"]
    if veh.cg_height_m is not None:                  # and the CG height the stability monitor uses
        lines += [f"cg_height_m = {veh.cg_height_m!r}"]
    lines += [
        "",
        "[estimator]",
        f"mode = {cfg.estimator.mode!r}",
        f"body_inertia = {'true' if cfg.estimator.n_params > 9 else 'false'}",
        f"strut_friction = {'true' if cfg.estimator.n_params > 12 else 'false'}",
        f"aero_pitch = {'true' if cfg.estimator.n_params > 16 else 'false'}",
        # WARP has unit length: the mode vector's length is the configured standard deviation
        f"warp_std_N = {math.hypot(*cfg.estimator.meas_mode) if cfg.estimator.meas_mode else 0.0!r}",
        "# the calibration run's final estimates, as the starting point",
        "prior_mean = [" + ", ".join(f"{v:.4f}" for v in est.mean) + "]",
        "prior_std = [" + ", ".join(["30.0"] * 4 + ["0.3"] * 5 + [f"{v!r}" for v in cfg.estimator.prior_std[9:]]) + "]",
        "",
        "[calibration]",
        f'source = "{source}"',
        f"validated = {'true' if validated else 'false'}",
        f"h_s_m = {cfg.mapping.h_s_m!r}",
        "# the training drives' lateral range (|ay| at the CG, m/s^2): beyond it the mapping returns to the",
        f"# [vehicle] description's coefficients, fully at {1 + CAL_BLEND_SPAN:g} x",
        f"ay_range_mps2 = {ay_range_mps2:.4g}",
    ]
    for i, c in enumerate(CORNERS):
        lines.append(f"[calibration.{c}]")
        for f_, v in zip(FEATURES, coef[i]):
            lines.append(f"{f_} = {v:.8g}")
    path.write_text("\n".join(lines) + "\n")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", description="Fit the per-wheel normal-force mapping to drive logs with wheel-force truth "
                    "(true_tire_fz_* columns), pulled toward the physical mapping of the vehicle description "
                    "(regularised least squares; features the drives do not excite stay at the description), "
                    "validate it on other drives and write a controller TOML. Refused (exit 1, nothing "
                    "written) when the drives do not identify the map or validation fails.",
        epilog="Example: rt calibrate lap1.csv.gz --validate lap2.csv.gz -o vehicle.toml.  "
               "Refusal rules: a wheel's validation RMS above --max-error % of its static load; validation "
               "more than 3x training (and above 1 %); validation worse than the uncalibrated description; "
               "sf_own, roll or pitch not excited on every wheel.  --force writes anyway, marked "
               "validated = false (the output stays flagged uncalibrated).")
    p.add_argument("train", nargs="+", help="training log(s) with true_tire_fz_{fl,fr,rl,rr}_N")
    p.add_argument("--validate", action="append", default=[], metavar="LOG",
                   help="validation log, not used for training (repeatable; at least one)")
    p.add_argument("-o", "--output", required=True, help="controller TOML to write")
    p.add_argument("--config", help="start from this controller TOML (default: the first log's sidecar vehicle)")
    p.add_argument("--every", type=int, default=5, help="use every N-th row (default 5)")
    p.add_argument("--max-error", type=float, default=VALIDATION_MAX_ERROR_PCT, metavar="PCT",
                   help="largest validation RMS allowed, %% of the static load (default %(default)g)")
    p.add_argument("--force", action="store_true", help="write even when refused (marked validated = false)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if not args.validate:
            raise ValueError("give at least one --validate LOG: a drive not used for training (a calibration "
                             "checked only on its own data can be worse than none)")
        same = sorted({str(Path(v).resolve()) for v in args.validate} & {str(Path(t).resolve()) for t in args.train})
        if same:
            raise ValueError(f"{', '.join(same)}: used for training and validation; validate on a drive the fit "
                             "has not seen")
        if not 0 < args.max_error <= 100 or args.every < 1:
            raise ValueError("--max-error must be in (0, 100] % and --every >= 1")
        logs = [read_log(t) for t in args.train]
        cfg = load_config(args.config) if args.config else ControllerConfig(
            vehicle=vehicle_from_sidecar(logs[0].sidecar) or ControllerConfig().vehicle)
        prior = np.asarray(cfg.vehicle.mapping().coef)
        parts = [collect(log, cfg, args.every) for log in logs]
        X = np.concatenate([p[0] for p in parts])
        Y = np.concatenate([p[1] for p in parts])
        S = np.concatenate([p[2] for p in parts])
        pipe = parts[-1][4]
        f = fit(X, Y, prior)
        names = ", ".join(log.path.name for log in logs)
        train_err = errors(X, Y, S, f.coef)
        veh = cfg.vehicle
        ay_range = lateral_range(X, S, veh.track_m, veh.unsprung_mass_kg)
        print(_table(f"training: {names} ({X.shape[0]} samples)", train_err))
        print(f"lateral range of the training drives: |ay| <= {ay_range:.2f} m/s^2 ({RANGE_PERCENTILE:g}th percentile); "
              f"beyond it the mapping returns to the vehicle description, fully at {(1 + CAL_BLEND_SPAN) * ay_range:.2f}")
        print(excitation_table(f))
        reasons = []
        missing = not_excited(f, REQUIRED)
        if missing:
            reasons.append("the training drives do not identify " + "; ".join(
                f"{n} (needs {EXCITE_HINT[n]})" for n in missing))
        held = [n for n in not_excited(f) if n not in missing]
        if held:
            print("held at the vehicle description (not excited): " + "; ".join(
                _held_reason(n, f, prior) for n in held))
        for v in args.validate:
            vlog = read_log(v)
            ev, e0, why = validate(vlog, cfg, f.coef, prior, args.max_error, train_err, args.every, ay_range)
            print(_table(f"validation: {vlog.path.name}", ev))
            print("  uncalibrated (vehicle description): RMS % static "
                  + ", ".join(f"{c} {x:.2f}" for c, x in zip(CORNERS, e0["rms_pct_static"])))
            reasons += why
        out = Path(args.output)
        if reasons:
            print("rt calibrate: refused:\n  " + "\n  ".join(reasons), file=sys.stderr)
            if not args.force:
                print(f"rt calibrate: nothing written to {out} (--force writes it marked validated = false)",
                      file=sys.stderr)
                return 1
        write_toml(out, cfg, f.coef, pipe, names, validated=not reasons, ay_range_mps2=ay_range)
        load_config(out)                       # what we wrote must load
        print(f"wrote {out}" + (" (validated = false: refused, written because of --force)" if reasons else ""))
    except (LogError, ConfigError, ValueError) as e:
        print(f"rt calibrate: {e}", file=sys.stderr)
        return 2
    return 0
