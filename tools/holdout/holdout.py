"""Hold-out acceptance of the normal-force mapping and the warnings, per vehicle (issue 12).

For every simulator vehicle (``defender``, ``saloon``, ``van``): simulate its drives,
unloaded and with +250 kg that moves the CG back; calibrate with ``rt calibrate``'s
code on **one** unloaded drive (validated on a second), then score every *other* drive
with that calibration and with the vehicle description alone (uncalibrated).  Scores
come from ``rt analyze``'s code: normal-force RMS per wheel as a share of the static
load (after 5 s, up to the first wheel lift: beyond a lift the tyre carries nothing and
the vehicle leaves the model), the first caution/warning/critical, and their lead on
the first lift.  The calibration and description always come from the *unloaded*
vehicle: the loaded drives test what the calibration never saw.

    python -m rt.tools.holdout.holdout -o out/holdout [--vehicles defender saloon van] [--ttl-model auto]

Writes ``holdout.md`` (the README's tables) and ``holdout.json``.  A few minutes per vehicle.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from rt.stability.warnings import TTL_CHOICES, resolve_ttl_model

TRAIN = ("dynamic-lap", 1)
VALIDATE = ("sine-sweep", 2)
DRIVES = [("dynamic-lap", 2), ("double-lane-change", 1), ("double-lane-change-70", 1), ("sine-sweep", 1),
          ("constant-radius-0.6g", 1), ("fishhook", 1), ("ramp-to-lift", 1), ("constant-radius-ccw", 1),
          ("urban", 1), ("rural", 1)]
DURATION = {"urban": 120.0, "rural": 120.0}
PAYLOAD_KG, PAYLOAD_POS = 250.0, (-1.0, 0.0, 0.15)
NO_WARNING_BELOW_LTR = 0.75      # a drive that lifts no wheel and peaks below this must give no warning;
#                                  a lift on a drive peaking below it is a wheel hop (a pothole), not a rollover
WARNING_LEAD_S, CRITICAL_LEAD_S = 0.75, 0.2   # issue 12: a rollover lift's first warning and critical this far ahead


def _log(vehicle: str, maneuver: str, seed: int, loaded: bool):
    from rt.logio import DriveLog
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    v = load_vehicle(vehicle)
    if loaded:
        v = v.loaded(PAYLOAD_KG, PAYLOAD_POS)
    res = simulate(v, MANEUVERS[maneuver](seed=seed, duration_s=DURATION.get(maneuver)), seed=seed)
    return DriveLog(path=pathlib.Path(f"{vehicle}-{maneuver}-{seed}{'-loaded' if loaded else ''}.csv.gz"),
                    columns=res.columns, sidecar=res.sidecar)


def _true_peak_ltr(log) -> float:
    F = np.column_stack([log.columns[f"true_tire_fz_{c}_N"] for c in ("fl", "fr", "rl", "rr")])
    w = F.sum(axis=1)
    return float(np.nanmax(np.abs((F[:, 1] + F[:, 3] - F[:, 0] - F[:, 2]) / w)))


def score_drive(log, cfg) -> dict:
    from rt.stability.mapping import static_loads
    from rt.tools.analysis.analyze import analyze

    a = analyze(log, cfg)
    run = next(iter(a.runs.values()))
    s = next(iter(a.scores.values()))
    t = log.t_s
    T = np.column_stack([log.columns[f"true_tire_fz_{c}_N"] for c in ("fl", "fr", "rl", "rr")])
    lifts = [v for v in (log.truth().get("wheel_lift_s") or {}).values() if v is not None]
    t_end = min(lifts) if lifts else np.inf
    ok = (t >= 5.0) & (t < t_end) & np.isfinite(run.normal_force_N).all(axis=1)
    tr = log.truth()
    veh = cfg.vehicle
    static = static_loads(tr["sprung_mass_kg"], tr["a_m"], tr["l_m"], veh.wheelbase_m, veh.track_m,
                          veh.unsprung_mass_kg)
    e = run.normal_force_N[ok] - T[ok]
    pct = 100 * np.sqrt(np.mean(e ** 2, axis=0)) / static
    w = s["warnings"]
    out = {"nf_rms_pct": [round(float(x), 2) for x in pct], "peak_ltr_true": round(_true_peak_ltr(log), 3),
           "lift_s": round(float(min(lifts)), 3) if lifts else None, "first_caution_s": w["first_caution_s"],
           "first_warning_s": w["first_warning_s"], "first_critical_s": w["first_critical_s"],
           "valid_from_s": w.get("valid_from_s"),
           "ttl_model": resolve_ttl_model(cfg.stability.ttl_model, cfg.mapping.scaled)[0],
           "mass_err_pct": round(100 * (float(run.geometry["sprung_mass_kg"][-1]) / tr["sprung_mass_kg"] - 1), 2),
           "a_err_cm": round(100 * (float(run.geometry["a_m"][-1]) - tr["a_m"]), 2),
           "l_err_cm": round(100 * (float(run.geometry["l_m"][-1]) - tr["l_m"]), 2)}
    for name in ("warning", "critical"):
        tw = out[f"first_{name}_s"]
        out[f"{name}_lead_s"] = None if (tw is None or not lifts) else round(min(lifts) - tw, 3)
    return out


def _vehicle(vehicle: str, out_dir: pathlib.Path, ttl_model: str) -> dict:
    from rt.config import ControllerConfig, load_config, vehicle_from_sidecar
    from rt.tools.calibrate import calibrate as cal

    train = _log(vehicle, *TRAIN, loaded=False)
    val = _log(vehicle, *VALIDATE, loaded=False)
    stab = dataclasses.replace(ControllerConfig().stability, ttl_model=ttl_model)
    desc = ControllerConfig(vehicle=vehicle_from_sidecar(train.sidecar), stability=stab)
    X, Y, S, _, pipe = cal.collect(train, desc)
    prior = np.asarray(desc.mapping.coef)
    f = cal.fit(X, Y, prior)
    # rt calibrate's own refusal rules (identified; validation within 3 %, not far above training,
    # not worse than the description); the calibration is scored either way, and the table says
    refused = [f"not identified: {n}" for n in cal.not_excited(f, cal.REQUIRED)]
    ay_range = cal.lateral_range(X, S, desc.vehicle.track_m, desc.vehicle.unsprung_mass_kg)
    ev, _, why = cal.validate(val, desc, f.coef, prior, train_err=cal.errors(X, Y, S, f.coef), ay_range_mps2=ay_range)
    refused += why
    validated = not refused
    path = out_dir / f"{vehicle}.toml"
    cal.write_toml(path, desc, f.coef, pipe, train.path.name, validated=validated, ay_range_mps2=ay_range)
    calibrated = dataclasses.replace(load_config(path), stability=stab)
    rows = []
    for maneuver, seed in DRIVES:
        for loaded in (False, True):
            log = _log(vehicle, maneuver, seed, loaded)
            rows.append({"drive": f"{maneuver}{' +250 kg' if loaded else ''}", "loaded": loaded,
                         "calibrated": score_drive(log, calibrated), "uncalibrated": score_drive(log, desc)})
            print(f"{vehicle:9s} {rows[-1]['drive']:32s} cal {rows[-1]['calibrated']['nf_rms_pct']} "
                  f"uncal {rows[-1]['uncalibrated']['nf_rms_pct']}", file=sys.stderr, flush=True)
    return {"vehicle": vehicle, "train": train.path.name, "validated": validated, "refused": refused,
            "validation_pct": [round(float(x), 2) for x in ev["rms_pct_static"]],
            "not_excited": cal.not_excited(f), "rows": rows}


def rollover_lift(r: dict) -> bool:
    """A scored drive lifts a wheel through load transfer, so issue 12's leads apply.

    Every drive is one of three: it lifts a wheel with its true |LTR| at or above
    :data:`NO_WARNING_BELOW_LTR` (a rollover lift: warned of ahead); it peaks below that
    (no warning or critical allowed; a lift there is a wheel hop over a pothole, rural
    peaks 0.50-0.65); or it peaks above it and lifts nothing (not scored).  The van lifts a
    front wheel when its front axle's LTR reaches 1, with the overall |LTR| at 0.78-0.81
    (its constant-radius runs, its loaded fishhook): those are rollover lifts too.  Until
    stop 35 this took a lift as one only at a true peak of 0.9, and those three van drives
    went unscored.
    """
    return r["lift_s"] is not None and r["peak_ltr_true"] >= NO_WARNING_BELOW_LTR


def verdict(r: dict) -> str:
    """The issue's warning rule for one scored drive: 'ok' or what failed."""
    if rollover_lift(r):
        wl, cl = r["warning_lead_s"], r["critical_lead_s"]
        bad = []
        if wl is None or wl < WARNING_LEAD_S:
            bad.append(f"warning lead {wl}")
        if cl is None or cl < CRITICAL_LEAD_S:
            bad.append(f"critical lead {cl}")
        return "ok" if not bad else "; ".join(bad)
    if r["peak_ltr_true"] < NO_WARNING_BELOW_LTR and (r["first_warning_s"] is not None or r["first_critical_s"] is not None):
        return "false warning"
    return "ok"


def _models(v: dict) -> list[tuple[str, str]]:
    """Which time-to-lift model ran, calibrated and uncalibrated (``auto`` resolves per map)."""
    return [(k, "/".join(sorted({row[k]["ttl_model"] for row in v["rows"]}))) for k in ("calibrated", "uncalibrated")]


def markdown(results: list[dict]) -> str:
    lines = []
    for v in results:
        lines += [f"#### {v['vehicle']}: calibrated on `{v['train']}` (validation {v['validation_pct']} % of static)",
                  "", ("rt calibrate would write it." if v["validated"] else
                       "rt calibrate would refuse it (scored here all the same): " + "; ".join(v["refused"])), "",
                  "Time to lift: " + ", ".join(f"{k} {m}" for k, m in _models(v)) + ".", "", "| drive | true peak \\|LTR\\| | lift (s) | NF RMS % static, calibrated (fl fr rl rr) | uncalibrated "
                  "| warning / critical lead (s) | warnings | mass % / a cm / l cm |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in v["rows"]:
            c, u = row["calibrated"], row["uncalibrated"]
            lead = ("" if c["lift_s"] is None else f"{c['warning_lead_s']} / {c['critical_lead_s']}")
            lines.append(f"| {row['drive']} | {c['peak_ltr_true']:.2f} | {c['lift_s'] or '-'} | "
                         f"{' '.join(f'{x:.1f}' for x in c['nf_rms_pct'])} | "
                         f"{' '.join(f'{x:.1f}' for x in u['nf_rms_pct'])} | {lead} | {verdict(c)} (uncal. {verdict(u)}) | "
                         f"{c['mass_err_pct']:+.2f} / {c['a_err_cm']:+.1f} / {c['l_err_cm']:+.1f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rt.tools.holdout.holdout", description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", default="out/holdout", help="output folder (default out/holdout)")
    p.add_argument("--vehicles", nargs="+", default=["defender", "saloon", "van"])
    p.add_argument("--ttl-model", default="auto", choices=TTL_CHOICES,
                   help="[stability] ttl_model for every score (default auto, the product's: trend on the "
                        "calibrated and the fully described maps these vehicles give)")
    p.add_argument("-j", "--jobs", type=int, default=3, help="vehicles in parallel (default 3)")
    args = p.parse_args(argv)
    out = pathlib.Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        results = list(ex.map(_vehicle, args.vehicles, [out] * len(args.vehicles),
                              [args.ttl_model] * len(args.vehicles)))
    (out / "holdout.json").write_text(json.dumps(results, indent=1))
    md = markdown(results)
    (out / "holdout.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
