"""``rt fleet analyze``: ``rt analyze`` over many drive logs as Dask tasks (issue 16).

Each drive is one task, and the task is the code ``rt analyze`` runs
(:func:`rt.tools.analysis.analyze.summarize`: the same Pipeline, the same scores), so a
drive's summary from the fleet run equals ``rt analyze LOG --summary-json``'s but for the
wall-clock fields.  Dask places the tasks: a ``LocalCluster`` on this machine by default,
any ``dask.distributed`` scheduler with ``--scheduler`` (its workers must see the logs at
the same paths and have ``rt`` installed).

Rules:

* a drive that cannot be analysed for a reason in the drive itself (unreadable log,
  bad configuration) is a row with ``status = error`` and the message, not retried;
* anything else that fails a task (a worker killed, memory) is retried by Dask up to
  ``--retries`` times on any worker, then the row says ``status = failed``;
* nothing is dropped: every input is one row; the exit status is 1 when any row is not ``ok``;
* which vehicle and when: the sidecar's ``vehicle_id`` and ``start_time`` (ISO 8601), else
  a ``vehicle=<id>`` folder in the path (the Hive layout), else the log's folder name, and
  the file's modification time (``start_time_from`` says which);
* the calibration residual of a drive is its worst wheel's normal-force RMS as a share of
  the static load (from the sidecar's truth), checked against ``--max-error``; with
  ``--calibration [VEHICLE=]TOML`` the drives of that vehicle (or all) are analysed with it
  and ``rt calibrate``'s own validation runs on each: its errors per wheel and the reasons
  it would refuse the calibration on that drive.
"""
from __future__ import annotations

import datetime as _dt
import glob
import os
from pathlib import Path
from typing import Any, Iterable

from rt.stability.mapping import VALIDATION_MAX_ERROR_PCT

__all__ = ["expand", "analyze_drive", "table_row", "run", "write_report"]

LOG_SUFFIXES = (".csv", ".csv.gz")
#: Fields of a summary that are wall-clock measurements, not results: they differ between runs.
WALL_FIELDS = ("wall_s", "x_realtime", "x_realtime_total")


def expand(inputs: Iterable[str]) -> list[Path]:
    """Files, folders (every drive log below) and glob patterns, each drive once, sorted.
    Raises ValueError naming an input that matches nothing."""
    out: dict[str, Path] = {}
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = [q for q in p.rglob("*") if q.is_file() and q.name.endswith(LOG_SUFFIXES)]
        elif p.is_file():
            found = [p]
        else:
            found = [Path(q) for q in glob.glob(item, recursive=True)
                     if Path(q).is_file() and q.endswith(LOG_SUFFIXES)]
        if not found:
            raise ValueError(f"{item}: no drive log (.csv or .csv.gz) there")
        for q in found:
            out.setdefault(str(q.resolve()), q.resolve())
    return [out[k] for k in sorted(out)]


def _vehicle_from_path(path: Path) -> str:
    hive = [part.split("=", 1)[1] for part in path.parts if part.startswith("vehicle=")]
    return hive[-1] if hive else path.parent.name


def _meta(log) -> dict[str, Any]:
    sc = log.sidecar
    vid = sc.get("vehicle_id") or _vehicle_from_path(log.path)
    start, source = sc.get("start_time"), "sidecar"
    if start:
        try:
            t = _dt.datetime.fromisoformat(str(start).replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"{log.path}: sidecar start_time {start!r} is not ISO 8601") from None
        t = t if t.tzinfo else t.replace(tzinfo=_dt.timezone.utc)
    else:
        t, source = _dt.datetime.fromtimestamp(log.path.stat().st_mtime, _dt.timezone.utc), "file mtime"
    return {"vehicle_id": str(vid), "start_time": t.astimezone(_dt.timezone.utc).isoformat(),
            "start_time_from": source, "drive_type": str(sc.get("maneuver") or "unknown")}


def calibration_for(calibrations: dict[str, str] | None, vehicle_id: str) -> str | None:
    """The calibration TOML for a vehicle: its own (``VEHICLE=TOML``), else the one for all."""
    if not calibrations:
        return None
    return calibrations.get(vehicle_id) or calibrations.get("*")


def analyze_drive(path: str, config_path: str | None = None, backend: str | None = None,
                  every: int = 10, calibrations: dict[str, str] | None = None,
                  max_error_pct: float = VALIDATION_MAX_ERROR_PCT) -> dict[str, Any]:
    """One drive: its metadata, ``rt analyze``'s summary and the residuals as shares of the
    static load; with a calibration for its vehicle, the analysis runs with it (as
    ``rt analyze --config``) and ``rt calibrate``'s validation of it on this drive is added.
    Errors that lie in the drive are returned (``status = error``); others raise, for Dask
    to retry."""
    import numpy as np

    from rt.config import ConfigError
    from rt.logio import CORNERS, LogError, read_log
    from rt.stability.mapping import static_loads
    from rt.tools.analysis.analyze import drive_config, summarize

    out: dict[str, Any] = {"path": str(path), "drive": Path(path).name, "status": "ok", "error": None,
                           "vehicle_id": _vehicle_from_path(Path(path))}
    try:
        import distributed
        out["worker"] = distributed.get_worker().address
    except (ImportError, ValueError):
        out["worker"] = None
    try:
        log = read_log(path)
        out.update(_meta(log))
        cal = calibration_for(calibrations, out["vehicle_id"])
        cfg, _ = drive_config(log, cal or config_path)
        s = summarize(log, cfg, every, backend)
        if cal:
            out["calibration"] = _validate(log, cal, max_error_pct)
    except (LogError, ConfigError, ValueError, OSError) as e:
        out.update(status="error", error=str(e))
        return out
    out["summary"] = s
    tr, veh = log.truth(), cfg.vehicle
    rms = s.get("normal_force_rms_N")
    if rms and all(k in tr for k in ("sprung_mass_kg", "a_m", "l_m")):
        static = static_loads(tr["sprung_mass_kg"], tr["a_m"], tr["l_m"], veh.wheelbase_m, veh.track_m,
                              veh.unsprung_mass_kg)
        out["nf_rms_pct_static"] = {c: float(100.0 * rms[c] / static[i]) for i, c in enumerate(CORNERS)}
    out["truth"] = {k: tr.get(k) for k in ("sprung_mass_kg", "a_m", "l_m")}
    out["true_peak_ltr"] = None
    if all(f"true_tire_fz_{c}_N" in log.columns for c in CORNERS):
        F = np.column_stack([log.columns[f"true_tire_fz_{c}_N"] for c in CORNERS])
        w = F.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ltr = np.abs((F[:, 1] + F[:, 3] - F[:, 0] - F[:, 2]) / w)
        out["true_peak_ltr"] = float(np.nanmax(ltr)) if np.isfinite(ltr).any() else None
    return out


def _validate(log, toml: str, max_error_pct: float) -> dict[str, Any]:
    """``rt calibrate``'s validation of the calibration in ``toml`` on this drive: the same
    features (from the vehicle description, as ``rt calibrate`` builds them), errors and
    refusal rules (:func:`rt.tools.calibrate.calibrate.validate`)."""
    import numpy as np

    from rt.config import ControllerConfig, load_config
    from rt.logio import CORNERS
    from rt.tools.calibrate import calibrate as cal

    from rt.logio import LogError

    cc = load_config(toml)
    desc = ControllerConfig(vehicle=cc.vehicle)
    try:
        ev, e0, why = cal.validate(log, desc, np.asarray(cc.mapping.coef), np.asarray(cc.vehicle.mapping().coef),
                                   max_error_pct, ay_range_mps2=cc.mapping.ay_range_mps2)
    except LogError as e:                        # too short, no wheel-force truth: the analysis still stands
        return {"toml": str(toml), "validated_when_written": cc.mapping.calibrated, "rms_pct_static": None,
                "uncalibrated_pct_static": None, "refused": [], "not_validated": str(e)}
    return {"toml": str(toml), "validated_when_written": cc.mapping.calibrated, "not_validated": None,
            "rms_pct_static": {c: float(ev["rms_pct_static"][i]) for i, c in enumerate(CORNERS)},
            "uncalibrated_pct_static": {c: float(e0["rms_pct_static"][i]) for i, c in enumerate(CORNERS)},
            "refused": why}


def table_row(r: dict[str, Any], max_error_pct: float) -> dict[str, Any]:
    """One flat row of the fleet table from a task's result."""
    from rt.logio import CORNERS

    s = r.get("summary") or {}
    est, rms, w = s.get("estimates") or {}, s.get("error_rms") or {}, s.get("warnings") or {}
    cnt = w.get("counts") or {}
    nis = s.get("nis_health") or {}
    row: dict[str, Any] = {
        "vehicle_id": r.get("vehicle_id"), "start_time": r.get("start_time"), "drive_type": r.get("drive_type"),
        "drive": r["drive"], "path": r["path"], "status": r["status"], "error": r.get("error"),
        "start_time_from": r.get("start_time_from"), "worker": r.get("worker"),
        "duration_s": s.get("duration_s"), "backend": s.get("backend"), "config": s.get("config"),
        "mapping_calibrated": (s.get("mapping") or {}).get("calibrated"),
        "sprung_mass_kg": est.get("sprung_mass_kg"), "a_m": est.get("a_m"), "l_m": est.get("l_m"),
        "true_sprung_mass_kg": (r.get("truth") or {}).get("sprung_mass_kg"),
        "true_a_m": (r.get("truth") or {}).get("a_m"), "true_l_m": (r.get("truth") or {}).get("l_m"),
        "sprung_mass_err_pct": s.get("sprung_mass_err_pct"), "a_err_cm": s.get("a_err_cm"),
        "l_err_cm": s.get("l_err_cm"), "mass_err_rms_pct": rms.get("sprung_mass_pct"),
        "a_err_rms_cm": rms.get("a_cm"), "l_err_rms_cm": rms.get("l_cm"),
        "convergence_time_s": s.get("convergence_time_s"), "resets": s.get("resets"),
        "nis_gated_frac": nis.get("gated_frac"), "model_adequate": nis.get("model_adequate"),
        "caution_entries": cnt.get("caution"), "warning_entries": cnt.get("warning"),
        "critical_entries": cnt.get("critical"), "false_warnings": w.get("false_warnings"),
        "first_wheel_lift_s": s.get("first_wheel_lift_s"), "warning_lead_s": s.get("warning_lead_s"),
        "critical_lead_s": s.get("critical_lead_s"), "true_peak_ltr": r.get("true_peak_ltr"),
    }
    pct = r.get("nf_rms_pct_static")
    for c in CORNERS:
        row[f"nf_rms_N_{c}"] = (s.get("normal_force_rms_N") or {}).get(c)
        row[f"nf_rms_pct_static_{c}"] = pct[c] if pct else None
    row["nf_rms_pct_static_max"] = max(pct.values()) if pct else None
    row["residual_ok"] = None if not pct else bool(max(pct.values()) <= max_error_pct)
    cv = r.get("calibration")
    done = bool(cv and cv["rms_pct_static"])
    row["calibration"] = cv["toml"] if cv else None
    for c in CORNERS:
        row[f"cal_val_pct_static_{c}"] = cv["rms_pct_static"][c] if done else None
    row["cal_val_pct_static_max"] = max(cv["rms_pct_static"].values()) if done else None
    row["cal_refused"] = bool(cv["refused"]) if done else None
    row["cal_reasons"] = ("; ".join(cv["refused"]) if done else cv["not_validated"]) if cv else None
    row["x_realtime"] = s.get("x_realtime")
    return row


def client_for(scheduler: str | None, workers: int, timeout_s: float = 30.0):
    """A ``dask.distributed`` client: to the scheduler when given, else to a new LocalCluster of
    ``workers`` single-threaded worker processes (no dashboard).  Returns (client, cluster or None)."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout=f"{timeout_s}s"), None
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")       # one task per core, not one per BLAS thread
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=40)
    return Client(cluster), cluster


def run(paths: list[Path], client, config_path: str | None = None, backend: str | None = None,
        retries: int = 2, progress: bool = True, calibrations: dict[str, str] | None = None,
        max_error_pct: float = VALIDATION_MAX_ERROR_PCT) -> list[dict[str, Any]]:
    """Every drive as a task; results in the inputs' order, each drive exactly once."""
    from dask.distributed import as_completed

    futs = client.map(analyze_drive, [str(p) for p in paths], config_path=config_path, backend=backend,
                      calibrations=calibrations, max_error_pct=max_error_pct, retries=retries, pure=False)
    index = {f.key: i for i, f in enumerate(futs)}
    results: list[dict[str, Any] | None] = [None] * len(futs)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(futs), unit="drive", desc="rt fleet analyze", smoothing=0)
    try:
        for fut in as_completed(futs):
            i = index[fut.key]
            try:
                results[i] = fut.result()
            except Exception as e:                        # noqa: BLE001 - retried by Dask already
                results[i] = {"path": str(paths[i]), "drive": paths[i].name, "status": "failed",
                              "error": f"{type(e).__name__}: {e}", "worker": None,
                              "vehicle_id": _vehicle_from_path(paths[i])}
            if bar is not None:
                bar.update(1)
                bad = sum(1 for r in results if r is not None and r["status"] != "ok")
                if bad:
                    bar.set_postfix(not_ok=bad)
    finally:
        if bar is not None:
            bar.close()
    return results                                        # type: ignore[return-value]


def write_report(results: list[dict[str, Any]], out_dir: Path, max_error_pct: float = VALIDATION_MAX_ERROR_PCT,
                 plots: bool = True) -> list[Path]:
    """``drives.parquet`` and ``drives.csv`` (one row per drive), ``summaries.jsonl`` (each
    drive's whole result), and the figures."""
    import json

    import pandas as pd

    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [table_row(r, max_error_pct) for r in results]
    df = pd.DataFrame(rows)
    df["start_time"] = pd.to_datetime(df["start_time"], utc=True)
    df = df.sort_values(["vehicle_id", "start_time", "drive"], na_position="last", kind="stable")
    paths = []
    p = out_dir / "drives.parquet"
    tmp = p.with_suffix(".parquet.tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, p)
    paths.append(p)
    p = out_dir / "drives.csv"
    df.to_csv(p, index=False)
    paths.append(p)
    p = out_dir / "summaries.jsonl"
    with open(p, "w") as f:
        for r in results:
            f.write(json.dumps(r, sort_keys=True) + "\n")
    paths.append(p)
    if plots:
        paths += figures(df[df["status"] == "ok"], out_dir, max_error_pct)
    return paths


def figures(df, out_dir: Path, max_error_pct: float) -> list[Path]:
    """Mass and CG per vehicle over time; warning entries per hour by vehicle and drive type;
    calibration residuals per vehicle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    paths: list[Path] = []
    if df.empty:
        return paths
    vehicles = sorted(df["vehicle_id"].unique())
    colours = {v: plt.cm.tab20(i % 20) for i, v in enumerate(vehicles)}
    fig, axs = plt.subplots(3, 1, figsize=(10, 8.5), sharex=True)
    for v in vehicles:
        d = df[df["vehicle_id"] == v]
        for ax, col, k in zip(axs, ("sprung_mass_kg", "a_m", "l_m"), (1.0, 1.0, 1.0)):
            ax.plot(d["start_time"], d[col] * k, "o-", ms=4, lw=1, color=colours[v], label=v)
            tc = "true_" + col
            if d[tc].notna().any():
                ax.plot(d["start_time"], d[tc], "_", ms=12, mew=2, color=colours[v])
    for ax, lab in zip(axs, ("sprung mass (kg)", "a: CG behind front axle (m)", "l: CG from left wheels (m)")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axs[0].set_title("estimate at the end of each drive (dots), truth where the log has it (bars)")
    axs[0].legend(ncol=min(6, len(vehicles)), fontsize=7, loc="best")
    axs[-1].set_xlabel("drive start (UTC)")
    fig.autofmt_xdate()
    fig.tight_layout()
    p = out_dir / "fig_mass_cg.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    types = sorted(df["drive_type"].unique())
    hours = df.groupby(["vehicle_id", "drive_type"])["duration_s"].sum() / 3600.0
    fig, axs = plt.subplots(1, 2, figsize=(max(8, 1.0 * len(types) + 6), 0.45 * len(vehicles) + 2.5))
    for ax, cols, title in zip(axs, (["caution_entries"], ["warning_entries", "critical_entries"]),
                               ("caution entries per hour", "warning + critical entries per hour")):
        n = df.groupby(["vehicle_id", "drive_type"])[cols].sum().sum(axis=1)
        M = np.full((len(vehicles), len(types)), np.nan)
        for (v, t), x in n.items():
            M[vehicles.index(v), types.index(t)] = x / hours[(v, t)] if hours[(v, t)] > 0 else np.nan
        im = ax.imshow(M, aspect="auto", cmap="Reds", vmin=0)
        for i in range(len(vehicles)):
            for j in range(len(types)):
                if np.isfinite(M[i, j]):
                    ax.text(j, i, f"{M[i, j]:.0f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(types)), types, rotation=40, ha="right", fontsize=8)
        ax.set_yticks(range(len(vehicles)), vehicles, fontsize=8)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    p = out_dir / "fig_warning_rates.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    res = df[df["nf_rms_pct_static_max"].notna()]
    if not res.empty:
        fig, ax = plt.subplots(figsize=(10, 0.4 * len(vehicles) + 2.5))
        tcol = {t: plt.cm.tab10(i % 10) for i, t in enumerate(types)}
        for i, v in enumerate(vehicles):
            d = res[res["vehicle_id"] == v]
            jitter = np.linspace(-0.25, 0.25, len(d)) if len(d) > 1 else np.zeros(len(d))
            ax.scatter(d["nf_rms_pct_static_max"], i + jitter, s=18, c=[tcol[t] for t in d["drive_type"]])
        ax.axvline(max_error_pct, color="k", ls="--", lw=1)
        ax.text(max_error_pct, len(vehicles) - 0.5, f" --max-error {max_error_pct:g} %", fontsize=8, va="top")
        ax.set_yticks(range(len(vehicles)), vehicles, fontsize=8)
        ax.set_xlabel("normal-force RMS, worst wheel (% of static load)")
        ax.set_title("calibration residuals per drive (colour: drive type)")
        for t in types:
            ax.scatter([], [], s=18, color=tcol[t], label=t)
        ax.legend(fontsize=7, ncol=3, loc="best")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out_dir / "fig_calibration_residuals.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
