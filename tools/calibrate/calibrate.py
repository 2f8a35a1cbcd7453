"""``rt calibrate TRAIN_LOG [--validate LOG ...] -o vehicle.toml``: fit the normal-force mapping.

Runs the real-time pipeline over a log that has wheel-force-transducer truth
(``true_tire_fz_{c}_N``), builds the mapping features of :mod:`rt.stability.mapping`
from the live sensors and the estimator's mass and CG at every ``--every``-th row, and
fits the coefficients of each wheel by least squares [9.1.1].  Reports training and
validation RMS and peak error per wheel, in N and as a share of the static load (the
form of Tables 9.2-9.9), and writes the calibration, with the vehicle and the final
estimates as the estimator's starting point, into a controller TOML.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from rt.config import ConfigError, ControllerConfig, load_config, vehicle_from_sidecar
from rt.logio import CORNERS, LogError, read_log
from rt.pipeline import Pipeline
from rt.stability.mapping import FEATURES, N_FEATURES, MappingConfig, features

WARMUP_S = 10.0


def collect(log, config: ControllerConfig, every: int = 5):
    """Features (k, 4, F), truth (k, 4), static loads (k, 4), time (k,) after the warm-up."""
    from rt.tools.analysis.analyze import _held, config_for_log

    config = config_for_log(log, config)
    names = ([f"strut_force_{c}_N" for c in CORNERS] + [f"az_body_{c}_mps2" for c in CORNERS]
             + ["ax_mps2", "ay_mps2"] + [f"az_unsprung_{c}_mps2" for c in CORNERS]
             + [f"strut_disp_{c}_m" for c in CORNERS] + ["yaw_rate_radps"])
    missing = [n for n in names[10:] + [f"true_tire_fz_{c}_N" for c in CORNERS] if n not in log.columns]
    if missing:
        raise LogError(f"{log.path}: calibration needs column(s) {', '.join(missing)}")
    arr, first = _held(log, names)
    truth = np.column_stack([log.columns[f"true_tire_fz_{c}_N"] for c in CORNERS])
    # the Python path: the features below read the mapping's strut-velocity and yaw-acceleration
    # state, which the compiled kernel keeps to itself (the two paths agree, tests/test_kernel.py)
    pipe = Pipeline(config, backend="numpy")
    t = log.t_s
    X, Y, S, tt = [], [], [], []
    phi = np.zeros((4, N_FEATURES))
    h_s = config.mapping.h_s_m
    veh = config.vehicle
    for k in range(first, arr.shape[0]):
        row = arr[k]
        res = pipe.step(row[4:10], row[0:4], row[10:14], row[14:18], config.estimator.dt_s, yaw_rate=float(row[18]))
        if (k - first) % every or t[k] - t[first] < WARMUP_S or not np.isfinite(truth[k]).all():
            continue
        features(row[0:4], row[10:14], row[14:18], float(row[8]), float(row[9]),
                 res.sprung_mass_kg + sum(veh.unsprung_mass_kg), res.a_m, res.l_m, veh.wheelbase_m,
                 veh.track_m, h_s, phi, pipe.mapping._vel, pipe.mapping._racc)
        X.append(phi.copy())
        Y.append(truth[k])
        S.append(res.static_N.copy())
        tt.append(t[k])
    if not X:
        raise LogError(f"{log.path}: no rows after the {WARMUP_S:.0f} s warm-up to calibrate on")
    return np.array(X), np.array(Y), np.array(S), np.array(tt), pipe


def fit(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    coef = np.zeros((4, N_FEATURES))
    for i in range(4):
        coef[i], *_ = np.linalg.lstsq(X[:, i, :], Y[:, i], rcond=None)
    return coef


def errors(X: np.ndarray, Y: np.ndarray, S: np.ndarray, coef: np.ndarray) -> dict:
    pred = np.einsum("kif,if->ki", X, coef)
    e = pred - Y
    rms = np.sqrt(np.mean(e ** 2, axis=0))
    static = np.median(S, axis=0)
    return {"rms_N": rms, "peak_N": np.max(np.abs(e), axis=0), "rms_pct_static": 100 * rms / static}


def _table(name: str, err: dict) -> str:
    lines = [f"{name}"]
    lines.append(f"  {'wheel':6s} {'RMS (N)':>9s} {'peak (N)':>9s} {'RMS % static':>13s}")
    for i, c in enumerate(CORNERS):
        lines.append(f"  {c:6s} {err['rms_N'][i]:9.0f} {err['peak_N'][i]:9.0f} {err['rms_pct_static'][i]:13.2f}")
    return "\n".join(lines)


def write_toml(path: Path, cfg: ControllerConfig, coef: np.ndarray, pipe: Pipeline, source: str) -> None:
    veh = cfg.vehicle
    est = pipe.estimator.result
    lines = [
        f"# written by rt calibrate from {source}",
        "[vehicle]",
        f"wheelbase_m = {veh.wheelbase_m!r}",
        f"track_m = {veh.track_m!r}",
        "unsprung_mass_kg = { " + ", ".join(f"{c} = {m!r}" for c, m in zip(CORNERS, veh.unsprung_mass_kg)) + " }",
        "",
        "[estimator]",
        f"mode = {cfg.estimator.mode!r}",
        "# the calibration run's final estimates, as the starting point",
        "prior_mean = [" + ", ".join(f"{v:.4f}" for v in est.mean) + "]",
        "prior_std = [" + ", ".join(["30.0"] * 4 + ["0.3"] * 5) + "]",
        "",
        "[calibration]",
        f'source = "{source}"',
        f"h_s_m = {cfg.mapping.h_s_m!r}",
    ]
    for i, c in enumerate(CORNERS):
        lines.append(f"[calibration.{c}]")
        for f_, v in zip(FEATURES, coef[i]):
            lines.append(f"{f_} = {v:.8g}")
    path.write_text("\n".join(lines) + "\n")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", description="Fit the per-wheel normal-force mapping coefficients by least squares from a drive "
                    "log with true_tire_fz_* columns, report training/validation errors per wheel and write "
                    "a controller TOML with the calibration.",
        epilog="Example: rt calibrate lap1.csv.gz --validate lap2.csv.gz -o vehicle.toml")
    p.add_argument("train", help="training log with true_tire_fz_{fl,fr,rl,rr}_N")
    p.add_argument("--validate", action="append", default=[], metavar="LOG", help="validation log (repeatable)")
    p.add_argument("-o", "--output", required=True, help="controller TOML to write")
    p.add_argument("--config", help="start from this controller TOML (default: the sidecar's vehicle)")
    p.add_argument("--every", type=int, default=5, help="use every N-th row (default 5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        log = read_log(args.train)
        cfg = load_config(args.config) if args.config else ControllerConfig(
            vehicle=vehicle_from_sidecar(log.sidecar) or ControllerConfig().vehicle)
        X, Y, S, _, pipe = collect(log, cfg, args.every)
        coef = fit(X, Y)
        print(_table(f"training: {log.path.name} ({X.shape[0]} samples)", errors(X, Y, S, coef)))
        for v in args.validate:
            vlog = read_log(v)
            Xv, Yv, Sv, _, _ = collect(vlog, cfg, args.every)
            print(_table(f"validation: {vlog.path.name}", errors(Xv, Yv, Sv, coef)))
        out = Path(args.output)
        write_toml(out, cfg, coef, pipe, log.path.name)
        load_config(out)                       # what we wrote must load
        print(f"wrote {out}")
    except (LogError, ConfigError, ValueError) as e:
        print(f"rt calibrate: {e}", file=sys.stderr)
        return 2
    return 0
