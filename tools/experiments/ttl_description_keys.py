#!/usr/bin/env python3
"""Study (issue 12, README "Time to lift"): what a description with keys left out does to each
time-to-lift model.

Simulates the default Defender's fishhook (a lift) and 70 km/h double lane change (no lift),
then analyses each, uncalibrated, from the full description and from the description with one
group of ``[vehicle]`` keys removed (their defaults then apply), with ``trend`` and with
``linear``: the first warning and critical against the first lift.

    python tools/experiments/ttl_description_keys.py [--seed 1]

Measured (seed 1): without the roll-centre heights ``trend`` neither warns nor goes critical
before the fishhook's lift (``linear`` warns 0.83 s ahead); without the pitch centres, strut
friction, yaw inertia and IMU position it warns 0.26 s ahead, as with the full description
(0.28 s); without the suspension types (beam axles read as independent) it happens to warn
0.84 s ahead.  In the lane change ``trend`` enters no warning with any of them, ``linear``
with all but one.  This is why ``ttl_model = "auto"`` runs ``trend`` only on a map with every key given
or a calibration.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import pathlib
import sys

GROUPS = {
    "full description": [],
    "no pitch centres, strut friction, yaw inertia, IMU position": [
        "pitch_centre_front_m", "pitch_centre_rear_m", "strut_friction_front_N", "strut_friction_rear_N",
        "yaw_inertia_kgm2", "imu_x_m", "imu_y_m", "imu_z_m"],
    "no roll centres": ["roll_centre_front_m", "roll_centre_rear_m"],
    "no tyre rate": ["tyre_rate_Npm"],
    "no suspension types": ["suspension_front", "suspension_rear"],
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)

    from rt.config import ControllerConfig, vehicle_from_sidecar
    from rt.logio import DriveLog
    from rt.tools.analysis.analyze import analyze
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    def r(v):
        return "none" if v is None else f"{v:.2f}"

    print("| drive | description | model | first warning / critical (s) | lead before the lift (s) |")
    print("|---|---|---|---|---|")
    for man in ("fishhook", "double-lane-change-70"):
        res = simulate(load_vehicle(), MANEUVERS[man](seed=a.seed), seed=a.seed)
        for name, drop in GROUPS.items():
            sc = copy.deepcopy(res.sidecar)
            for k in drop:
                sc["vehicle"].pop(k, None)
            log = DriveLog(path=pathlib.Path(f"{man}-{a.seed}.csv.gz"), columns=res.columns, sidecar=sc)
            base = ControllerConfig(vehicle=vehicle_from_sidecar(sc))
            for model in ("trend", "linear"):
                cfg = dataclasses.replace(base, stability=dataclasses.replace(base.stability, ttl_model=model))
                s = next(iter(analyze(log, cfg).scores.values()))
                w = s["warnings"]
                lead = "" if s.get("first_wheel_lift_s") is None else f"{r(s.get('warning_lead_s'))} / {r(s.get('critical_lead_s'))}"
                print(f"| {man} | {name} | {model} | {r(w['first_warning_s'])} / {r(w['first_critical_s'])} | {lead} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
