#!/usr/bin/env python3
"""Study (issue 17, not a product path): which part of the estimator's error each model term removes.

Simulates one Defender drive four times, with the simulator's own body inertias or a body that
HFLTM's four corner masses describe exactly (dynamic index 1), and with its strut friction on
or off; then runs the product's Pipeline over each drive with the model's terms added one at a
time (plain HFLTM, + body inertia, + strut friction, + the drag's pitch term: the shipped
model) and prints one table: errors over the run from 30 s against the log's truth, the NIS
gated fraction and, where the struts have friction, the friction estimates' RMS error.

    python tools/experiments/dynamic_index.py --maneuver rural --seed 43 --duration 300 --out DIR

Dynamic index 1 here is HFLTM's: its corner masses sit at the struts, where the body
accelerometers are, so a rigid body that four masses describe exactly has
``I_roll = m ((s/2)^2 - y_cg^2)`` (``s`` the strut spacing, ``y_cg`` the CG's lateral offset) and
``I_pitch = m a b``.  The simulated Defender's 950 and 3300 kg m^2 are 1.39 (roll, its struts
1.2 m apart) and 0.89 (pitch) of that.  Measured with it: README, "Which part each term removes".
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

#: the model's terms, added one at a time ([estimator] keys; each needs the one before it)
MODELS = {
    "HFLTM (9)": {"body_inertia": False, "strut_friction": False, "aero_pitch": False},
    "+ body inertia (12)": {"strut_friction": False, "aero_pitch": False},
    "+ strut friction (16)": {"aero_pitch": False},
    "+ drag's pitch term (17, shipped)": {},
}


def index_one(v):
    """The simulator's vehicle with the body inertias HFLTM's corner masses imply."""
    s, y_cg = v.suspension.spring_track_m, v.track_m / 2 - v.l_m
    return dataclasses.replace(v, roll_inertia_kgm2=v.sprung_mass_kg * ((s / 2) ** 2 - y_cg ** 2),
                               pitch_inertia_kgm2=v.sprung_mass_kg * v.a_m * v.b_m)


def variants(v):
    no_friction = dataclasses.replace(v.suspension, friction_N=0.0)
    one = index_one(v)
    roll, pitch = v.roll_inertia_kgm2 / one.roll_inertia_kgm2, v.pitch_inertia_kgm2 / one.pitch_inertia_kgm2
    own = f"own inertias (index roll {roll:.2f}, pitch {pitch:.2f})"
    return {f"{own}, friction": v,
            f"{own}, no friction": dataclasses.replace(v, suspension=no_friction),
            "index 1, friction": one,
            "index 1, no friction": dataclasses.replace(one, suspension=no_friction)}


def run(maneuver: str, seed: int, duration_s: float) -> list[dict]:
    from rt.config import MODEL_TERMS, ControllerConfig, vehicle_from_sidecar
    from rt.estimation import hfltm_config
    from rt.logio import DriveLog
    from rt.tools.analysis.analyze import analyze
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    rows = []
    for sim, veh in variants(load_vehicle()).items():
        print(f"simulating {maneuver} seed {seed}, {duration_s:g} s: {sim}", file=sys.stderr, flush=True)
        res = simulate(veh.validate(), MANEUVERS[maneuver](seed=seed, duration_s=duration_s), seed=seed)
        log = DriveLog(path=pathlib.Path(f"{maneuver}-{seed}.csv.gz"), columns=res.columns, sidecar=res.sidecar)
        for model, terms in MODELS.items():
            cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
            est = hfltm_config("sqrt", **dict(MODEL_TERMS["sqrt"], **terms))
            s = next(iter(analyze(log, dataclasses.replace(cfg, estimator=est)).scores.values()))
            rows.append({"sim": sim, "model": model, "error_rms": s["error_rms"], "nis_health": s["nis_health"]})
    return rows


def table(rows: list[dict]) -> str:
    out = ["| simulated | model | mass RMS | a RMS (worst) | l RMS (worst) | NIS gated | friction RMS fl/fr/rl/rr |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        e, f = r["error_rms"], r["error_rms"].get("strut_friction_pct")
        fr = "/".join(f"{v:.0f}" for v in f.values()) + " %" if f else "–"
        out.append(f"| {r['sim']} | {r['model']} | {e['sprung_mass_pct']:.2f} % | {e['a_cm']:.2f} "
                   f"({e['a_max_abs_cm']:.1f}) cm | {e['l_cm']:.2f} ({e['l_max_abs_cm']:.1f}) cm | "
                   f"{100 * r['nis_health']['gated_frac']:.1f} % | {fr} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--maneuver", default="rural", help="an rt sim manoeuvre (default rural)")
    p.add_argument("--seed", type=int, default=43, help="the drive's seed (default 43: no choice looked at it)")
    p.add_argument("--duration", type=float, default=300.0, help="seconds (default 300)")
    p.add_argument("--out", type=pathlib.Path, required=True, help="folder for the JSON and the Markdown table")
    a = p.parse_args(argv)
    rows = run(a.maneuver, a.seed, a.duration)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = a.out / f"{a.maneuver}-{a.seed}"
    stem.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    md = table(rows)
    stem.with_suffix(".md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
