#!/usr/bin/env python3
"""Study (issue 12, not a product path): time-to-lift candidates on the same drives.

Simulates each vehicle's drives that lift a wheel and those that must not warn (unloaded
and +250 kg), runs the product's Pipeline once per drive and records what the stability
monitor is given every step (mapped forces, static loads, ay, roll, CG, validity), then
replays only the monitor with each candidate and scores it by issue 12's rule: on a lift
(true peak |LTR| >= 0.75; below it a lift is a wheel hop), first ``warning`` >= 0.75 s and
``critical`` >= 0.2 s before it; on a drive peaking below |LTR| 0.75, no ``warning`` or
``critical`` entry.

    python tools/experiments/ttl_candidates.py --out /tmp/ttl [--vehicles defender saloon van] [--seed N]

``--seed`` gives every drive that seed instead of the list's, for a held-out run.
Candidates are :class:`rt.stability.warnings.StabilityConfig` variants (:func:`candidates`).
Measured (README), at stop 35 (the rule's lift at 0.75, ``trend``'s ``critical_ttl_s`` 0.6 s):
``linear`` fails the rule on 22 of the 60 drives (23 on seed 7, which set nothing), ``trend``
on 12 (11), one of them a false warning (a lane change peaking at |LTR| 0.743, mapped 0.753).
At stop 38 (the strut-velocity filter learns its accelerometers' offset): 22 (23) and 12 (12),
seed 7's lane change now over 0.75 for 58 ms of the 50 ms debounce instead of 47.
With stop 33's convergence window and the rule's lift at 0.9: 21 (22) and 13 (12).  Before
the window: 24 (25) and 12 (12),
none false for ``trend`` (10 and 10 before the mapping's
tyre roll and yaw path: the uncalibrated Defender's fishhook now warns 0.28 s ahead, and its
loaded constant radius is never valid), since its predicted lift counts at any |LTR|; the j-turns, 80 km/h lane changes and the fishhook's last
swing lift 0.32-0.64 s after |ay| was last below 1 m/s^2 (too fast to warn 0.75 s ahead
from motion alone), three 80 km/h lane changes lifted before the estimator had converged
(before the window), and the van lifts a front wheel when its front axle's LTR reaches 1 with the overall
|LTR| at 0.75-0.84.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

DRIVES = [("fishhook", 1), ("ramp-to-lift", 1), ("j-turn", 1), ("constant-radius-ccw", 1),
          ("double-lane-change", 1), ("double-lane-change-70", 1), ("double-lane-change-80", 1),
          ("dynamic-lap", 2), ("sine-sweep", 1), ("constant-radius-0.6g", 1)]


def record(job: tuple) -> str:
    """Simulate one drive, run the Pipeline over it, keep the monitor's inputs (a pickle)."""
    vehicle, maneuver, seed, loaded, out = job
    path = pathlib.Path(out) / f"{vehicle}-{maneuver}-{seed}{'-loaded' if loaded else ''}.pkl"
    if path.exists() and "steer_rad" in pickle.loads(path.read_bytes()):   # older ones lack the steering
        return str(path)
    from rt.config import ControllerConfig, vehicle_from_sidecar
    from rt.logio import DriveLog
    from rt.tools.analysis.analyze import _held, config_for_log
    from rt.tools.holdout.holdout import PAYLOAD_KG, PAYLOAD_POS, _true_peak_ltr
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle
    from rt.pipeline import Pipeline

    v = load_vehicle(vehicle)
    if loaded:
        v = v.loaded(PAYLOAD_KG, PAYLOAD_POS)
    res = simulate(v, MANEUVERS[maneuver](seed=seed), seed=seed)
    log = DriveLog(path=path, columns=res.columns, sidecar=res.sidecar)
    cfg = config_for_log(log, ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar)))
    pipe = Pipeline(cfg, backend="numpy")
    rows = []
    orig = pipe.monitor.step

    def spy(dt, force, static, ay, roll, l_m, r_m, sigma_l, valid):
        rows.append((dt, *force.tolist(), *static.tolist(), ay, roll, l_m, r_m, sigma_l, float(valid)))
        return orig(dt, force, static, ay, roll, l_m, r_m, sigma_l, valid)

    pipe.monitor.step = spy
    from rt.logio import CORNERS
    names = ([f"strut_force_{c}_N" for c in CORNERS] + [f"az_body_{c}_mps2" for c in CORNERS]
             + ["ax_mps2", "ay_mps2"] + [f"az_unsprung_{c}_mps2" for c in CORNERS]
             + [f"strut_disp_{c}_m" for c in CORNERS] + ["yaw_rate_radps"])
    arr, first = _held(log, names)
    dt = cfg.estimator.dt_s
    for k in range(first, arr.shape[0]):
        r = arr[k]
        pipe.step(r[4:10], r[0:4], r[10:14], r[14:18], dt, yaw_rate=float(r[18]))
    lifts = [t for t in (res.lift_times_s or {}).values() if t is not None]
    data = {"t": log.t_s[first:], "x": np.array(rows), "track_m": cfg.vehicle.track_m,
            "cg_height_m": cfg.vehicle.cg_height,
            "stability": cfg.stability, "lift_s": min(lifts) if lifts else None,
            "peak_ltr": _true_peak_ltr(log), "name": path.stem,
            # the driver's input, for ttl_steering.py (the DBC carries no steering angle)
            "steer_rad": log.columns["steer_rad"][first:], "speed_mps": log.columns["speed_mps"][first:],
            "wheelbase_m": cfg.vehicle.wheelbase_m}
    path.write_bytes(pickle.dumps(data))
    return str(path)


def recording_args(ap: argparse.ArgumentParser) -> None:
    """``--out``, ``--vehicles``, ``--jobs``, ``--seed``: which of the 60 drives, recorded where."""
    ap.add_argument("--out", required=True, help="the recordings' folder (made, or its recordings reused)")
    ap.add_argument("--vehicles", nargs="+", default=["defender", "saloon", "van"])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, help="one seed for every drive instead of the list's (held-out runs)")


def drive_jobs(a: argparse.Namespace, out: pathlib.Path) -> list[tuple]:
    """:func:`record`'s jobs for the drives ``a`` (:func:`recording_args`) names, recorded in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    return [(v, m, s if a.seed is None else a.seed, ld, str(out))
            for v in a.vehicles for m, s in DRIVES for ld in (False, True)]


def record_all(a: argparse.Namespace) -> list[str]:
    """Record (or reuse) the drives ``a`` names in ``a.out``; their pickles' paths."""
    with ProcessPoolExecutor(a.jobs) as ex:
        return list(ex.map(record, drive_jobs(a, pathlib.Path(a.out))))


def stability(**changes):
    """The product's ``[stability]`` defaults as they are now, with ``changes``.

    A recording keeps the config it was made with (``data["stability"]``), which dates from
    its recording: a default changed since (``critical_ttl_s`` 0.3 -> 0.6 at stop 35) must
    reach the replay, so the studies score the product as it is.
    """
    from rt.stability.warnings import StabilityConfig
    return dataclasses.replace(StabilityConfig(), **changes)


def steps(data: dict, cfg, monitor=None):
    """Run the monitor (``monitor``: a StabilityMonitor subclass; the product's by default) over a
    recording's rows (the order :func:`record`'s spy keeps); yields ``(k, result)`` per row."""
    from rt.stability.warnings import DEFAULT_CG_HEIGHT_M, StabilityMonitor

    # the vehicle's own CG height (a recording made before it was a [vehicle] key: the default)
    mon = (monitor or StabilityMonitor)(cfg, data["track_m"], data.get("cg_height_m", DEFAULT_CG_HEIGHT_M))
    x = data["x"]
    for k in range(x.shape[0]):
        row = x[k]
        yield k, mon.step(row[0], row[1:5], row[5:9], row[9], row[10], row[11], row[12], row[13], bool(row[14]))


def replay(data: dict, cfg, monitor=None) -> dict:
    """:func:`steps` scored: the first warning and critical, and their leads on the lift."""
    from rt.stability.warnings import Level

    t = data["t"]
    first = {}
    for k, r in steps(data, cfg, monitor):
        lv = r.level
        if lv != int(Level.INVALID):
            for name, L in (("warning", Level.WARNING), ("critical", Level.CRITICAL)):
                if lv >= int(L) and name not in first:
                    first[name] = float(t[k])
    out = {"drive": data["name"], "peak_ltr": round(data["peak_ltr"], 3), "lift_s": data["lift_s"],
           "first_warning_s": first.get("warning"), "first_critical_s": first.get("critical")}
    for name in ("warning", "critical"):
        tw = first.get(name)
        out[f"{name}_lead_s"] = None if (tw is None or data["lift_s"] is None) else round(data["lift_s"] - tw, 3)
    return out


def verdict(r: dict) -> str:
    """Issue 12's rule for a :func:`replay` result (the hold-out's, one definition)."""
    from rt.tools.holdout.holdout import verdict as v
    return v({**r, "peak_ltr_true": r["peak_ltr"]})


def rollover_lift(r: dict) -> bool:
    """A :func:`replay` result whose leads the rule scores (the hold-out's)."""
    from rt.tools.holdout.holdout import rollover_lift as f
    return f({**r, "peak_ltr_true": r["peak_ltr"]})


def candidates(base):
    """``linear`` and ``trend`` as the product runs them (``critical_ttl_s`` the model's), and
    ``trend``'s settling time and critical time to lift around them."""
    rep = dataclasses.replace
    out = {"linear": rep(base, ttl_model="linear"), "trend": rep(base, ttl_model="trend")}
    for tau in (0.25, 0.3, 0.35, 0.4, 0.5, 0.6):
        for crit in (0.3, 0.4, 0.5, 0.6):
            out[f"trend tau {tau:g} crit {crit:g}"] = rep(base, ttl_model="trend", ttl_tau_s=tau, critical_ttl_s=crit)
    return out


def score(job: tuple) -> tuple[str, list]:
    name, paths = job
    datas = [pickle.loads(pathlib.Path(p).read_bytes()) for p in paths]
    cfg = candidates(stability())[name]
    return name, [replay(d, cfg) for d in datas]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    recording_args(ap)
    ap.add_argument("--only", nargs="*", help="candidate names to score (default all)")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    paths = record_all(a)
    names = [n for n in candidates(stability()) if not a.only or n in a.only]
    table = {}
    with ProcessPoolExecutor(a.jobs) as ex:
        scored = list(ex.map(score, [(n, paths) for n in names]))
    for name, rows in scored:
        bad = [(r["drive"], verdict(r)) for r in rows if verdict(r) != "ok"]
        lifts = [r for r in rows if rollover_lift(r)]
        table[name] = rows
        wl = [r["warning_lead_s"] for r in lifts]
        print(f"{name:24s} failures {len(bad):2d}/{len(rows)}; lift drives {len(lifts)}: warning lead min "
              f"{min((x for x in wl if x is not None), default=math.nan):.2f} s; "
              + "; ".join(f"{d}: {v}" for d, v in bad), flush=True)
    (out / "ttl_candidates.json").write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
