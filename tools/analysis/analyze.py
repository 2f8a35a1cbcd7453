"""``rt analyze LOG``: the real-time estimator over a recorded drive, scored and plotted.

It drives exactly the :class:`rt.pipeline.Pipeline` that the real-time loop drives,
one log row per step, so what it reports is what the controller would have done.

Outputs (in ``--out-dir``, default ``<log stem>_analysis/`` beside the log):

* ``estimates.csv.gz``: every ``--every``-th row: each parameter's mean and standard
  deviation, derived sprung mass / a / l with their standard deviations, the
  predicted strut forces, NIS, excitation and convergence flags;
* figures after the dissertation's 8.1-8.5: strut force estimate vs measurement,
  sprung mass, horizontal CG, roll- and pitch-centre heights, each with +-2 sigma;
* with truth in the sidecar: scores (mass error %, a and l errors in cm, strut-force
  RMS/peak per corner, convergence time);
* ``--summary-json FILE``: a machine-readable summary (schema in the README).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rt.config import ConfigError, ControllerConfig, load_config, vehicle_from_sidecar
from rt.estimation import Hfltm, HfltmAero
from rt.estimation.rls import HfltmRls
from rt.logio import CORNERS, DriveLog, LogError, read_log, sidecar_path, write_log
from rt.kernel import BACKENDS
from rt.layout import REC
from rt.pipeline import Pipeline
from rt.stability.warnings import resolve_ttl_model

# the most an estimator has (16: body inertia and strut friction); a smaller one leaves the rest NaN
PARAMS, UNITS = HfltmAero.params, HfltmAero.param_units


def friction_truth(log) -> dict[str, float]:
    """Per corner, the mean |friction| the simulator applied while the strut moved (|F| above half
    its largest): what a symmetric Coulomb estimate should find.  Empty for a log without it."""
    out = {}
    for c in CORNERS:
        f = log.columns.get(f"true_strut_friction_{c}_N")
        if f is None or not np.isfinite(f).any():
            continue
        a = np.abs(f[np.isfinite(f)])
        if a.max() > 0:
            out[c] = float(a[a > 0.5 * a.max()].mean())
    return out


@dataclass
class EstimatorRun:
    name: str
    t_s: np.ndarray                       # decimated times
    mean: np.ndarray                      # (k, 9), or (k, 12): the record's columns, NaN where not estimated
    std: np.ndarray | None                # the same
    geometry: dict[str, np.ndarray]       # sprung_mass_kg, a_m, l_m (k,)
    geometry_std: dict[str, np.ndarray] | None
    predicted_N: np.ndarray               # (T, 4) a-priori strut forces, every row
    nis: np.ndarray | None = None
    excited: np.ndarray | None = None
    converged: np.ndarray | None = None
    wall_s: float = 0.0
    resets: int = 0
    skipped: int = 0
    normal_force_N: np.ndarray | None = None        # (T, 4) mapped, every row
    normal_force_std_N: np.ndarray | None = None    # (k, 4)
    level: np.ndarray | None = None                 # (T,) rollover level per row (Level values)
    traction: np.ndarray | None = None              # (T, 4)
    stability: dict | None = None                   # decimated indices
    entries: dict | None = None
    backend: str = "numpy"                          # Pipeline implementation that ran (rt/kernel.py)
    backend_reason: str = ""
    steps: np.ndarray | None = None                 # (k,) cumulative estimator steps (the NIS health)
    outliers: np.ndarray | None = None              # (k,) cumulative steps gated (NIS above nis_gate)


@dataclass
class Analysis:
    log: DriveLog
    config: ControllerConfig
    runs: dict[str, EstimatorRun]
    scores: dict[str, dict[str, Any]] = field(default_factory=dict)
    rows_used: int = 0


def _held(log: DriveLog, names: list[str]) -> tuple[np.ndarray, int]:
    """Sample-and-hold multi-rate columns; returns the array and the first row where all have a value."""
    import pandas as pd

    df = pd.DataFrame({n: log.columns[n] for n in names}).ffill()
    arr = df.to_numpy(dtype=float)
    ok = np.isfinite(arr).all(axis=1)
    if not ok.any():
        raise LogError(f"{log.path}: no row where all of {', '.join(names)} have a value")
    return arr, int(np.argmax(ok))


def run_pipeline(log: DriveLog, config: ControllerConfig, every: int = 10, progress: bool = False,
                 backend: str | None = None) -> tuple[EstimatorRun, int]:
    names = ([f"strut_force_{c}_N" for c in CORNERS] + [f"az_body_{c}_mps2" for c in CORNERS]
             + ["ax_mps2", "ay_mps2"])
    has_unspr = all(log.has(f"az_unsprung_{c}_mps2") for c in CORNERS)
    has_disp = all(log.has(f"strut_disp_{c}_m") for c in CORNERS)
    has_yaw = log.has("yaw_rate_radps")
    has_speed = log.has("speed_mps")
    opt = ([f"az_unsprung_{c}_mps2" for c in CORNERS] if has_unspr else []) + \
          ([f"strut_disp_{c}_m" for c in CORNERS] if has_disp else []) + (["speed_mps"] if has_speed else []) + \
          (["yaw_rate_radps"] if has_yaw else [])
    arr, first = _held(log, names + opt)
    col_of = {n: i for i, n in enumerate(names + opt)}
    Z = np.ascontiguousarray(arr[:, 0:4])
    U = np.ascontiguousarray(arr[:, 4:10])       # az_fl..az_rr, ax, ay: the pipeline's input order
    AZU = np.ascontiguousarray(arr[:, 10:14]) if has_unspr else None
    D = np.ascontiguousarray(arr[:, 10 + 4 * has_unspr:14 + 4 * has_unspr]) if has_disp else None
    YR = np.ascontiguousarray(arr[:, -1]) if has_yaw else None
    SP = np.ascontiguousarray(arr[:, col_of["speed_mps"]]) if has_speed else None
    T = arr.shape[0]
    pipe = Pipeline(config, backend=backend)
    est = pipe.estimator
    idx = np.arange(first, T, every)
    rec = np.full((idx.size, REC.size), np.nan)
    pred = np.full((T, 4), np.nan)
    nforce = np.full((T, 4), np.nan)
    level = np.full(T, -1, dtype=np.int8)
    traction = np.zeros((T, 4), dtype=bool)
    tt = log.t_s
    dts = np.diff(tt, prepend=tt[0] - (tt[1] - tt[0] if T > 1 else config.estimator.dt_s))
    bar = _bar(progress, log.duration_s, "estimate")
    chunk = max(every, 20000 // every * every)          # progress every 20 s of a 1 kHz drive
    t_wall = time.perf_counter()
    for k0 in range(first, T, chunk):
        k1 = min(T, k0 + chunk)
        pipe.run_rows(U, Z, AZU, D, YR, dts, k0, k1, first, every, rec, pred, nforce, level, traction, SP)
        if bar is not None:
            bar.update(tt[k1 - 1] - tt[first] - bar.n)
    wall = time.perf_counter() - t_wall
    if bar is not None:
        bar.update(log.duration_s - bar.n)
        bar.close()
    col = lambda k: rec[:, REC.slice(k)] if REC.width[k] > 1 else rec[:, REC.index(k)]   # noqa: E731
    mean, std, nis = col("mean"), col("std"), col("nis")
    exc, conv = col("excited") > 0.5, col("converged") > 0.5
    geo = {k: col(k) for k in ("sprung_mass_kg", "a_m", "l_m")}
    geo_std = {k: col(s) for k, s in (("sprung_mass_kg", "sigma_m_kg"), ("a_m", "sigma_a_m"), ("l_m", "sigma_l_m"))}
    nf_std = col("nf_std")
    stab = {k: col(k) for k in ("ltr", "ltr_front", "ltr_rear", "margin", "threshold_low_g", "min_ttl_s")}
    res_e = est.result
    run = EstimatorRun("gpc-ekf " + config.estimator.mode, log.t_s[idx], mean, std, geo, geo_std, pred, nis,
                       exc, conv, wall, res_e.resets, res_e.skipped)
    run.steps, run.outliers = col("steps"), col("outliers")
    run.normal_force_N = nforce
    run.normal_force_std_N = nf_std
    run.level = level
    run.traction = traction
    run.stability = stab
    run.entries = dict(pipe.monitor.result.entries)
    run.backend = pipe.backend
    run.backend_reason = pipe.backend_reason
    return run, first


def run_rls(log: DriveLog, config: ControllerConfig, every: int = 10, progress: bool = False) -> EstimatorRun:
    names = ([f"az_body_{c}_mps2" for c in CORNERS] + ["ax_mps2", "ay_mps2"]
             + [f"strut_force_{c}_N" for c in CORNERS])
    arr, first = _held(log, names)
    U = arr[:, 0:6]
    Z = arr[:, 6:10]
    T = arr.shape[0]
    est = HfltmRls(Hfltm(wheelbase_m=config.vehicle.wheelbase_m, track_m=config.vehicle.track_m))
    idx = np.arange(first, T, every)
    mean = np.full((idx.size, 9), np.nan)
    pred = np.full((T, 4), np.nan)
    bar = _bar(progress, log.duration_s, "rls")
    j = 0
    t0 = time.perf_counter()
    rows_U, rows_Z = list(U), list(Z)
    for k in range(first, T):
        p = est.step(rows_U[k], rows_Z[k])
        pred[k] = est.predicted
        if j < idx.size and k == idx[j]:
            mean[j] = p
            j += 1
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.update(log.duration_s)
        bar.close()
    veh = config.vehicle
    m = mean[:, :4].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        geo = {"sprung_mass_kg": m, "a_m": (mean[:, 2] + mean[:, 3]) * veh.wheelbase_m / m,
               "l_m": (mean[:, 1] + mean[:, 3]) * veh.track_m / m}
    return EstimatorRun("rls", log.t_s[idx], mean, None, geo, None, pred, wall_s=wall, skipped=est.rls.skipped)


def _bar(progress: bool, total: float, desc: str):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=round(total, 1), unit="s", desc=desc, file=sys.stderr,
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s of log [{elapsed}<{remaining}]")


def truth_series(log: DriveLog) -> dict[str, Any]:
    """Truth for scoring: from the sidecar, with a payload step if the simulator recorded one."""
    tr = log.truth()
    if "sprung_mass_kg" not in tr:
        return {}
    t = log.t_s
    out = {}
    for key in ("sprung_mass_kg", "a_m", "l_m"):
        if key in tr and tr[key] is not None:
            out[key] = np.full(t.size, float(tr[key]))
    after = tr.get("after_payload")
    tp = tr.get("payload_time_s")
    if after and tp is not None:
        for key, val in after.items():
            if key in out:
                out[key][t >= float(tp)] = float(val)
    return out


def score(log: DriveLog, run: EstimatorRun, first: int, warmup_s: float = 10.0) -> dict[str, Any]:
    t = log.t_s
    s: dict[str, Any] = {}
    meas = np.column_stack([log.columns[f"strut_force_{c}_N"] for c in CORNERS])
    use = (t >= t[first] + warmup_s) & np.isfinite(meas).all(axis=1) & np.isfinite(run.predicted_N).all(axis=1)
    if use.sum() < 10:                                    # short log: score all of it
        use = np.isfinite(meas).all(axis=1) & np.isfinite(run.predicted_N).all(axis=1)
    err = run.predicted_N[use] - meas[use]
    s["strut_force_rms_N"] = {c: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, c in enumerate(CORNERS)}
    s["strut_force_peak_N"] = {c: float(np.max(np.abs(err[:, i]))) for i, c in enumerate(CORNERS)}
    s["strut_force_scored_from_s"] = float(t[use][0]) if use.any() else None
    fin = run.mean[-1]
    g = {k: float(v[-1]) for k, v in run.geometry.items()}
    s["estimates"] = {
        "sprung_mass_kg": g["sprung_mass_kg"], "a_m": g["a_m"], "l_m": g["l_m"],
        "corner_mass_kg": dict(zip(CORNERS, map(float, fin[:4]))),
        "roll_centre_m": {"fl": float(fin[4]), "fr": float(fin[5]), "r": float(fin[6])},
        "pitch_centre_m": {"f": float(fin[7]), "r": float(fin[8])},
    }
    if fin.size > 9 and np.isfinite(fin[9:12]).all():
        s["estimates"]["body_inertia_kg"] = dict(zip(PARAMS[9:12], map(float, fin[9:12])))
    if fin.size > 12 and np.isfinite(fin[12:16]).all():
        s["estimates"]["strut_friction_N"] = dict(zip(CORNERS, map(float, fin[12:16])))
        s["estimates"]["strut_friction_std_N"] = dict(zip(CORNERS, map(float, run.std[-1][12:16])))
        ft = friction_truth(log)
        if ft:
            s["strut_friction_true_N"] = ft
            s["strut_friction_err_pct"] = {c: 100.0 * (s["estimates"]["strut_friction_N"][c] - v) / v
                                           for c, v in ft.items()}
    truth = truth_series(log)
    if truth:
        idx = np.searchsorted(t, run.t_s)
        idx = np.clip(idx, 0, t.size - 1)
        m_true = truth["sprung_mass_kg"][idx]
        m_est = run.geometry["sprung_mass_kg"]
        s["sprung_mass_err_pct"] = float(100.0 * (m_est[-1] - m_true[-1]) / m_true[-1])
        if "a_m" in truth:
            s["a_err_cm"] = float(100.0 * (run.geometry["a_m"][-1] - truth["a_m"][idx][-1]))
        if "l_m" in truth:
            s["l_err_cm"] = float(100.0 * (run.geometry["l_m"][-1] - truth["l_m"][idx][-1]))
        # over the run, not just its last sample: a drive can end on a good or a bad moment
        t_from = t[first] + min(30.0, 0.5 * (t[-1] - t[first]))
        late = run.t_s >= t_from
        if late.sum() >= 10:
            s["error_rms"] = {
                "from_s": float(t_from),
                "sprung_mass_pct": float(100.0 * np.sqrt(np.mean(((m_est - m_true) / m_true)[late] ** 2))),
                **{f"{k[0]}_cm": float(100.0 * np.sqrt(np.nanmean((run.geometry[k] - truth[k][idx])[late] ** 2)))
                   for k in ("a_m", "l_m") if k in truth},
                **{f"{k[0]}_max_abs_cm": float(100.0 * np.nanmax(np.abs(run.geometry[k] - truth[k][idx])[late]))
                   for k in ("a_m", "l_m") if k in truth},
            }
            ft = friction_truth(log) if run.mean.shape[1] > 12 and np.isfinite(run.mean[late, 12]).all() else {}
            if ft:                  # each corner's friction estimate against its truth, over the run too
                s["error_rms"]["strut_friction_pct"] = {
                    c: float(100.0 * np.sqrt(np.mean(((run.mean[late, 12 + i] - ft[c]) / ft[c]) ** 2)))
                    for i, c in enumerate(CORNERS) if c in ft}
        rel = np.abs(m_est - m_true) / m_true
        outside = np.nonzero(~(rel <= 0.02))[0]
        if outside.size == 0:
            s["convergence_time_s"] = float(run.t_s[0] - t[first])
        elif outside[-1] + 1 < rel.size:
            s["convergence_time_s"] = float(run.t_s[outside[-1] + 1] - t[first])
        else:
            s["convergence_time_s"] = None               # never settled within 2 %
    if run.normal_force_N is not None:
        s.update(score_stability(log, run, first, use))
    if run.steps is not None:
        s["nis_health"] = nis_health(run)
    s["x_realtime"] = float(log.duration_s / run.wall_s) if run.wall_s > 0 else None
    s["resets"] = run.resets
    s["skipped_steps"] = run.skipped
    return s


def nis_health(run: EstimatorRun) -> dict[str, Any]:
    """The gated fraction of the drive and over 10 s windows (rt/estimation/health.py)."""
    from rt.estimation.health import INADEQUATE_FRAC, WINDOW_S, windowed_fraction

    ok = np.isfinite(run.steps) & np.isfinite(run.outliers)
    st, ou, t = run.steps[ok], run.outliers[ok], run.t_s[ok]
    if st.size < 2 or st[-1] <= st[0]:
        return {"gated_frac": None, "threshold": INADEQUATE_FRAC, "model_adequate": None}
    frac = float((ou[-1] - ou[0]) / (st[-1] - st[0]))
    w = np.asarray(windowed_fraction(t, st, ou, WINDOW_S))
    full = t >= t[0] + WINDOW_S                       # windows that hold 10 s
    w = w[full & np.isfinite(w)]
    return {"gated_frac": frac, "window_s": WINDOW_S, "threshold": INADEQUATE_FRAC,
            "windowed_max": float(w.max()) if w.size else None,
            "inadequate_windows_frac": float((w > INADEQUATE_FRAC).mean()) if w.size else None,
            "model_adequate": frac <= INADEQUATE_FRAC}


def config_for_log(log: DriveLog, config: ControllerConfig) -> ControllerConfig:
    """The filter's time step (random-walk rates, windows) set to the log's sample period."""
    import dataclasses

    dt = float(np.median(np.diff(log.t_s))) if log.n_rows > 1 else config.estimator.dt_s
    if abs(dt - config.estimator.dt_s) > 0.01 * config.estimator.dt_s:
        config = dataclasses.replace(config, estimator=config.estimator.replace(dt_s=dt))
    return config


def score_stability(log: DriveLog, run: EstimatorRun, first: int, use: np.ndarray) -> dict[str, Any]:
    """Normal-force errors against the wheel-force truth, and the warning timeline."""
    from rt.stability.warnings import Level

    t = log.t_s
    out: dict[str, Any] = {}
    truth_cols = [f"true_tire_fz_{c}_N" for c in CORNERS]
    if all(c in log.columns for c in truth_cols):
        T = np.column_stack([log.columns[c] for c in truth_cols])
        ok = use & np.isfinite(T).all(axis=1) & np.isfinite(run.normal_force_N).all(axis=1)
        e = run.normal_force_N[ok] - T[ok]
        if e.size:
            out["normal_force_rms_N"] = {c: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, c in enumerate(CORNERS)}
            out["normal_force_peak_N"] = {c: float(np.max(np.abs(e[:, i]))) for i, c in enumerate(CORNERS)}
    lv = run.level
    first_t = {}
    for name, L in (("caution", Level.CAUTION), ("warning", Level.WARNING), ("critical", Level.CRITICAL)):
        hit = np.nonzero((lv >= int(L)) & (lv != int(Level.INVALID)))[0]
        first_t[f"first_{name}_s"] = float(t[hit[0]]) if hit.size else None
    valid = np.nonzero((lv >= 0) & (lv != int(Level.INVALID)))[0]
    out["warnings"] = dict(first_t, counts={k: int(v) for k, v in (run.entries or {}).items() if k != "none"},
                           valid_from_s=float(t[valid[0]]) if valid.size else None)
    lifts = {c: v for c, v in (log.truth().get("wheel_lift_s") or {}).items() if v is not None}
    if lifts:
        t_lift = min(lifts.values())
        out["first_wheel_lift_s"] = t_lift
        for name in ("warning", "critical"):
            tw = first_t[f"first_{name}_s"]
            out[f"{name}_lead_s"] = None if tw is None else float(t_lift - tw)
    # false warnings: episodes at warning or above that end without a wheel lift during
    # them or within 1 s after
    hi = (lv >= int(Level.WARNING)) & (lv != int(Level.INVALID))
    edges = np.diff(np.concatenate([[0], hi.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    lift_times = np.array(sorted(lifts.values())) if lifts else np.array([])
    false = 0
    for k0, k1 in zip(starts, ends):
        t0, t1 = t[k0], t[min(k1, t.size - 1)] + 1.0
        if not np.any((lift_times >= t0) & (lift_times <= t1)):
            false += 1
    out["warnings"]["false_warnings"] = false
    return out


def analyze(log: DriveLog, config: ControllerConfig, every: int = 10, compare: tuple[str, ...] = (),
            progress: bool = False, backend: str | None = None) -> Analysis:
    config = config_for_log(log, config)
    main, first = run_pipeline(log, config, every, progress, backend)
    runs = {main.name: main}
    for name in compare:
        if name == "rls":
            runs["rls"] = run_rls(log, config, every, progress)
        else:
            raise ValueError(f"unknown estimator to compare: {name!r} (registered: rls)")
    a = Analysis(log, config, runs, rows_used=log.n_rows - first)
    for name, run in runs.items():
        a.scores[name] = score(log, run, first)
    return a


def drive_config(log: DriveLog, config_path: str | None = None) -> tuple[ControllerConfig, str | None]:
    """The configuration ``rt analyze`` runs a log with: the TOML when one is given, else the
    sidecar's vehicle with the default estimator, else the defaults (and a note saying so)."""
    if config_path:
        return load_config(config_path), None
    cfg = ControllerConfig()
    veh = vehicle_from_sidecar(log.sidecar)
    if veh is None:
        return cfg, f"{log.path.name} has no sidecar vehicle: using the default vehicle geometry"
    return ControllerConfig(vehicle=veh, estimator=cfg.estimator, source="sidecar vehicle + defaults"), None


def summarize(log: DriveLog, config: ControllerConfig, every: int = 10, backend: str | None = None) -> dict[str, Any]:
    """``rt analyze LOG --summary-json``'s summary, without the estimates CSV and the figures
    (``wall_s`` holds the estimation's time only).  ``rt fleet analyze`` runs this per drive."""
    t0 = time.perf_counter()
    a = analyze(log, config, every, backend=backend)
    summ = summary_json(a)
    summ["wall_s"] = {"estimation": next(iter(a.runs.values())).wall_s, "total": time.perf_counter() - t0}
    return _clean(summ)


def write_estimates(a: Analysis, path: Path) -> Path:
    run = next(iter(a.runs.values()))
    cols: dict[str, np.ndarray] = {"t_s": run.t_s}
    # the parameters this estimator has (a record's columns beyond them are NaN)
    have = [(i, p) for i, p in enumerate(PARAMS[:run.mean.shape[1]]) if np.isfinite(run.mean[:, i]).any()]
    for i, p in have:
        unit = UNITS[i]
        cols[f"{p}_{unit}"] = run.mean[:, i]
        cols[f"{p}_std_{unit}"] = run.std[:, i]
    for key, val in run.geometry.items():
        cols[key] = val
        base, unit = key.rsplit("_", 1)
        cols[f"{base}_std_{unit}"] = run.geometry_std[key]
    idx = np.clip(np.searchsorted(a.log.t_s, run.t_s), 0, a.log.n_rows - 1)
    for i, c in enumerate(CORNERS):
        cols[f"pred_strut_force_{c}_N"] = run.predicted_N[idx, i]
    if run.normal_force_N is not None:
        for i, c in enumerate(CORNERS):
            cols[f"normal_force_{c}_N"] = run.normal_force_N[idx, i]
            cols[f"normal_force_std_{c}_N"] = run.normal_force_std_N[:, i]
        for key, val in run.stability.items():
            cols[key] = val
        cols["rollover_level"] = run.level[idx].astype(float)
        for i, c in enumerate(CORNERS):
            cols[f"traction_{c}"] = run.traction[idx, i].astype(float)
    cols["nis"] = run.nis
    for i, p in have:
        cols[f"excited_{p}"] = run.excited[:, i].astype(float)
    for i, p in have:
        cols[f"converged_{p}"] = run.converged[:, i].astype(float)
    return write_log(path, cols, None, compresslevel=1)


def envelope(t: np.ndarray, y: np.ndarray, buckets: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """A long series reduced for drawing: per bucket of rows, its minimum and maximum in time order.

    A 1000-pixel-wide figure shows at most a column of ink per pixel, so this draws the same
    picture (peaks kept, which plain decimation would drop) from 4000 points instead of
    600 000: a 10-minute log's figures take 1 s instead of 7.
    """
    n = t.size
    if n <= 4 * buckets:
        return t, y
    w = n // buckets
    m = w * buckets
    tb = t[:m].reshape(buckets, w)
    yb = y[:m].reshape(buckets, w)
    fin = np.isfinite(yb)
    i_lo = np.argmin(np.where(fin, yb, np.inf), axis=1)
    i_hi = np.argmax(np.where(fin, yb, -np.inf), axis=1)
    rows = np.arange(buckets)
    first, second = np.minimum(i_lo, i_hi), np.maximum(i_lo, i_hi)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()      # NaN stays NaN (a gap)
    return np.concatenate([tt, t[m:]]), np.concatenate([yy, y[m:]])


def plot(a: Analysis, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = a.runs[next(iter(a.runs))]
    t_log = a.log.t_s
    truth = truth_series(a.log)
    stem = out_dir
    paths = []

    def band(ax, t, m, s, label, color):
        # estimates are smooth: every k-th row of a long run draws the same curve
        k = max(1, t.size // 8000)
        t, m, s = t[::k], m[::k], (s[::k] if s is not None else None)
        ax.plot(t, m, color=color, lw=1.2, label=label)
        if s is not None:
            ax.fill_between(t, m - 2 * s, m + 2 * s, color=color, alpha=0.2, lw=0, label=f"{label} ±2σ")

    def finish(fig, ax, name, ylabel, title):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        p = stem / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    # Fig 8.1: strut force estimate vs measurement (front left), whole run and a zoom
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6))
    meas = a.log.columns["strut_force_fl_N"]
    ax1.plot(*envelope(t_log, meas), color="0.6", lw=0.6, label="measured")
    for name, r in a.runs.items():
        ax1.plot(*envelope(t_log, r.predicted_N[:, 0]), lw=0.8, label=f"{name} estimate")
    ax1.set_ylabel("strut force FL (N)")
    ax1.set_title(f"Front-left strut force: {a.log.path.name}")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    mid = t_log[0] + 0.5 * (t_log[-1] - t_log[0])
    w = (t_log >= mid) & (t_log <= mid + 5.0)
    ax2.plot(t_log[w], meas[w], color="0.6", lw=0.8, label="measured")
    for name, r in a.runs.items():
        ax2.plot(t_log[w], r.predicted_N[w, 0], lw=1.0, label=f"{name} estimate")
    finish(fig, ax2, "fig_strut_force.png", "strut force FL (N)", "5 s zoom")

    # Fig 8.2: sprung mass
    fig, ax = plt.subplots(figsize=(9, 4))
    band(ax, run.t_s, run.geometry["sprung_mass_kg"], run.geometry_std["sprung_mass_kg"], run.name, "C0")
    for name, r in a.runs.items():
        if r is not run:
            ax.plot(*envelope(r.t_s, r.geometry["sprung_mass_kg"]), lw=1.0, color="C3", label=name)
    if "sprung_mass_kg" in truth:
        ax.plot(*envelope(t_log, truth["sprung_mass_kg"]), "k--", lw=1.0, label="truth")
    finish(fig, ax, "fig_mass.png", "sprung mass (kg)", "Sprung mass estimate")

    # Fig 8.3: horizontal CG
    fig, ax = plt.subplots(figsize=(9, 4))
    band(ax, run.t_s, run.geometry["a_m"], run.geometry_std["a_m"], "a (front axle to CG)", "C0")
    band(ax, run.t_s, run.geometry["l_m"], run.geometry_std["l_m"], "l (left track to CG)", "C1")
    for key in ("a_m", "l_m"):
        if key in truth:
            ax.plot(*envelope(t_log, truth[key]), "k--", lw=0.8)
    finish(fig, ax, "fig_cg.png", "distance (m)", "Horizontal CG position (dashed: truth)")

    # Fig 8.4 / 8.5: roll and pitch centre heights
    for fname, idx, title in (("fig_roll_centres.png", (4, 5, 6), "Roll-centre heights (effective)"),
                              ("fig_pitch_centres.png", (7, 8), "Pitch-centre heights (effective)")):
        fig, ax = plt.subplots(figsize=(9, 4))
        for n_, i in enumerate(idx):
            band(ax, run.t_s, run.mean[:, i], run.std[:, i], PARAMS[i], f"C{n_}")
        finish(fig, ax, fname, "height (m)", title)
    if run.normal_force_N is not None:
        paths += _plot_stability(a, run, out_dir, plt)
    return paths


def _plot_stability(a: Analysis, run: EstimatorRun, out_dir: Path, plt) -> list[Path]:
    from rt.stability.warnings import Level

    t = a.log.t_s
    paths = []
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    has_truth = all(f"true_tire_fz_{c}_N" in a.log.columns for c in CORNERS)
    for i, (ax, c) in enumerate(zip(axes, CORNERS)):
        if has_truth:
            ax.plot(*envelope(t, a.log.columns[f"true_tire_fz_{c}_N"]), color="0.55", lw=0.6,
                    label="wheel-force truth")
        ax.plot(*envelope(t, run.normal_force_N[:, i]), color="C0", lw=0.7, label="mapped")
        ax.set_ylabel(f"Fz {c} (N)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title(f"Tyre normal force per wheel: {a.log.path.name}")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    p = out_dir / "fig_normal_forces.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(*envelope(run.t_s, run.stability["ltr"]), lw=0.9, label="LTR")
    ax1.plot(*envelope(run.t_s, run.stability["margin"]), lw=0.9, label="|Ay| / threshold (2σ)")
    cfg = a.config.stability
    for y, name in ((cfg.caution_ltr, "caution"), (cfg.warning_ltr, "warning"), (cfg.critical_ltr, "critical")):
        ax1.axhline(y, color="0.5", ls=":", lw=0.8)
        ax1.axhline(-y, color="0.5", ls=":", lw=0.8)
    lifts = {c: v for c, v in (a.log.truth().get("wheel_lift_s") or {}).items() if v is not None}
    for c, tl in lifts.items():
        for ax in (ax1, ax2):
            ax.axvline(tl, color="C3", lw=1.0)
        ax1.text(tl, 1.02, f"{c} lifts", color="C3", fontsize=8, rotation=90, va="bottom")
    ax1.set_ylim(-1.1, 1.3)
    ax1.set_ylabel("load transfer ratio")
    ax1.legend(fontsize=8, loc="upper left")
    ax1.grid(alpha=0.3)
    ax1.set_title("Rollover indices and warning level")
    lv = run.level.astype(float)
    lv[lv == int(Level.INVALID)] = -1
    ax2.step(*envelope(t, lv), where="post", color="k", lw=0.9)
    ax2.set_yticks([-1, 0, 1, 2, 3], ["invalid", "none", "caution", "warning", "critical"])
    ax2.set_xlabel("time (s)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "fig_warnings.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def summary_json(a: Analysis) -> dict[str, Any]:
    main = next(iter(a.runs))
    s = dict(a.scores[main])
    ttl = resolve_ttl_model(a.config.stability.ttl_model, a.config.mapping.scaled)
    out: dict[str, Any] = {
        "schema": "rt.analyze.summary/1",
        "log": str(a.log.path),
        "duration_s": a.log.duration_s,
        "estimator": main,
        "config": a.config.source,
        "backend": getattr(a.runs[main], "backend", "numpy"),
        "mapping": {"source": a.config.mapping.source, "calibrated": a.config.mapping.calibrated,
                    "defaulted": list(a.config.mapping.defaulted)},
        "stability": {"cg_height_m": a.config.vehicle.cg_height,
                      "cg_height_defaulted": a.config.vehicle.cg_height_defaulted,
                      "ttl_model": ttl[0], "ttl_reason": ttl[1]},
    }
    out.update(s)
    if len(a.runs) > 1:
        out["compare"] = {k: v for k, v in a.scores.items() if k != main}
    return out


def print_report(a: Analysis, file=None) -> None:
    file = sys.stdout if file is None else file          # at call time: a captured stdout may be replaced
    names = list(a.runs)
    sc = a.scores
    print(f"\n{a.log.path.name}: {a.log.duration_s:.1f} s, {a.rows_used} rows, vehicle L = "
          f"{a.config.vehicle.wheelbase_m} m, B = {a.config.vehicle.track_m} m", file=file)
    mp = a.config.mapping
    print(f"normal-force mapping: {'calibrated' if mp.calibrated else 'UNCALIBRATED'} ({mp.source})", file=file)
    veh = a.config.vehicle
    print(f"CG height for SSF and the rollover threshold: {veh.cg_height:.3f} m"
          + (" (DEFAULT: no [vehicle] cg_height_m given)" if veh.cg_height_defaulted else ""), file=file)
    print("time to lift: %s (%s)" % resolve_ttl_model(a.config.stability.ttl_model, mp.scaled), file=file)
    w = max(14, *(len(n) for n in names))
    print(f"{'':28s}" + "".join(f"{n:>{w}s}" for n in names), file=file)

    def row(label, get, fmt):
        vals = []
        for n in names:
            try:
                v = get(sc[n])
            except (KeyError, TypeError):
                v = None
            vals.append(f"{fmt.format(v):>{w}s}" if v is not None else f"{'-':>{w}s}")
        print(f"{label:28s}" + "".join(vals), file=file)

    row("sprung mass (kg)", lambda s: s["estimates"]["sprung_mass_kg"], "{:.1f}")
    row("sprung mass error (%)", lambda s: s["sprung_mass_err_pct"], "{:+.2f}")
    row("a (m)", lambda s: s["estimates"]["a_m"], "{:.3f}")
    row("a error (cm)", lambda s: s["a_err_cm"], "{:+.1f}")
    row("l (m)", lambda s: s["estimates"]["l_m"], "{:.3f}")
    row("l error (cm)", lambda s: s["l_err_cm"], "{:+.1f}")
    row("mass error RMS (%)", lambda s: s["error_rms"]["sprung_mass_pct"], "{:.2f}")
    row("a error RMS (cm)", lambda s: s["error_rms"]["a_cm"], "{:.1f}")
    row("l error RMS (cm)", lambda s: s["error_rms"]["l_cm"], "{:.1f}")
    row("errors RMS from (s)", lambda s: s["error_rms"]["from_s"], "{:.0f}")
    for c in CORNERS:
        row(f"strut force RMS {c} (N)", lambda s, c=c: s["strut_force_rms_N"][c], "{:.0f}")
    for c in CORNERS:
        row(f"strut force peak {c} (N)", lambda s, c=c: s["strut_force_peak_N"][c], "{:.0f}")
    for c in CORNERS:
        row(f"normal force RMS {c} (N)", lambda s, c=c: s["normal_force_rms_N"][c], "{:.0f}")
    row("first warning (s)", lambda s: s["warnings"]["first_warning_s"], "{:.2f}")
    row("first critical (s)", lambda s: s["warnings"]["first_critical_s"], "{:.2f}")
    row("warning lead on lift (s)", lambda s: s["warning_lead_s"], "{:.2f}")
    row("false warnings", lambda s: s["warnings"]["false_warnings"], "{}")
    for c in CORNERS:
        row(f"strut friction {c} (N)", lambda s, c=c: s["estimates"]["strut_friction_N"][c], "{:.0f}")
    for c in CORNERS:
        row(f"strut friction error {c} (%)", lambda s, c=c: s["strut_friction_err_pct"][c], "{:+.0f}")
    for c in CORNERS:
        row(f"friction error RMS {c} (%)", lambda s, c=c: s["error_rms"]["strut_friction_pct"][c], "{:.0f}")
    row("NIS gated (% of steps)", lambda s: 100.0 * s["nis_health"]["gated_frac"], "{:.1f}")
    row("NIS gated, worst 10 s (%)", lambda s: 100.0 * s["nis_health"]["windowed_max"], "{:.1f}")
    row("model adequate (<= 5 %)", lambda s: {True: "yes", False: "NO"}[s["nis_health"]["model_adequate"]], "{}")
    row("convergence time (s)", lambda s: s["convergence_time_s"], "{:.1f}")
    row("x real time", lambda s: s["x_realtime"], "{:.0f}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze", description="Run the real-time estimator (the same Pipeline the controller runs) over a drive log "
                    "(LOG_FORMAT.md), much faster than real time, and write an estimates CSV, figures "
                    "like the dissertation's 8.1-8.5 and, when the sidecar has truth, scores.",
        epilog="Example: rt sim dynamic-lap -o lap.csv.gz && rt analyze lap.csv.gz --compare rls")
    p.add_argument("log", help="drive log (.csv or .csv.gz; sidecar .json beside it)")
    p.add_argument("--config", help="controller TOML (vehicle, estimator); default: the sidecar's vehicle")
    p.add_argument("-o", "--out-dir", help="output folder (default: <log stem>_analysis beside the log)")
    p.add_argument("--compare", action="append", default=[], metavar="NAME",
                   help="also run a baseline on the same log and tabulate it (registered: rls)")
    p.add_argument("--every", type=int, default=10, help="write every N-th row of estimates (default 10)")
    p.add_argument("--summary-json", metavar="FILE", help="write a machine-readable summary")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="Pipeline implementation: auto (default: the compiled kernel when it is built), "
                        "compiled, or numpy (the Python reference, about 6x slower); env RT_BACKEND")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    try:
        if args.every < 1:
            raise ValueError("--every must be >= 1")
        log = read_log(args.log)
        cfg, note = drive_config(log, args.config)
        if note:
            print(f"rt analyze: {note}", file=sys.stderr)
        if args.summary_json and Path(args.summary_json).resolve() == sidecar_path(log.path).resolve():
            raise ValueError(f"--summary-json {args.summary_json} is the log's own sidecar: choose another name")
        for name in args.compare:
            if name != "rls":
                raise ValueError(f"--compare {name}: unknown estimator (registered: rls)")
    except (LogError, ConfigError, ValueError) as e:
        print(f"rt analyze: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        a = analyze(log, cfg, args.every, tuple(args.compare), progress=not args.no_progress,
                    backend=args.backend)
    except ValueError as e:               # e.g. --backend compiled without the built kernel
        print(f"rt analyze: {e}", file=sys.stderr)
        return 2
    out = Path(args.out_dir) if args.out_dir else _default_out(log.path)
    out.mkdir(parents=True, exist_ok=True)
    est_path = write_estimates(a, out / "estimates.csv.gz")
    figs = [] if args.no_plots else plot(a, out)
    print_report(a)
    print(f"\nestimates: {est_path}")
    for f in figs:
        print(f"figure:    {f}")
    if args.summary_json:
        summ = summary_json(a)
        total = time.perf_counter() - t_start
        summ["wall_s"] = {"estimation": next(iter(a.runs.values())).wall_s, "total": total}
        summ["x_realtime_total"] = a.log.duration_s / total if total > 0 else None
        Path(args.summary_json).write_text(json.dumps(_clean(summ), indent=2) + "\n")
        print(f"summary:   {args.summary_json}")
    total = time.perf_counter() - t_start
    print(f"total wall time {total:.1f} s ({a.log.duration_s / total:.0f}x real time: read, estimate, "
          f"score, write, plot; Pipeline backend: {next(iter(a.runs.values())).backend})")
    return 0


def _default_out(path: Path) -> Path:
    name = path.name
    for suf in (".csv.gz", ".csv"):
        if name.endswith(suf):
            name = name[: -len(suf)]
    return path.with_name(name + "_analysis")


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
