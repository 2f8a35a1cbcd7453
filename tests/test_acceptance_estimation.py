"""Issue acceptance on simulated drives, default tuning, no per-drive tuning.

Each drive is simulated fresh from a fixed seed (deterministic), then analysed with
the same code as ``rt analyze``.  Takes about a minute.
"""
import pathlib

import pytest

from rt.config import ControllerConfig, vehicle_from_sidecar
from rt.logio import DriveLog
from rt.tools.analysis.analyze import analyze
from rt.tools.sim.maneuvers import MANEUVERS
from rt.tools.sim.simulator import simulate
from rt.tools.sim.vehicle import load_vehicle


def _scores(maneuver, suspension="soft", seed=1):
    veh = load_vehicle(suspension=suspension)
    res = simulate(veh, MANEUVERS[maneuver](seed=seed), seed=seed)
    log = DriveLog(path=pathlib.Path(f"{maneuver}.csv.gz"), columns=res.columns, sidecar=res.sidecar)
    a = analyze(log, ControllerConfig(vehicle=vehicle_from_sidecar(res.sidecar)))
    s = next(iter(a.scores.values()))
    # Over the run, not just at the last sample: the mass holds the 2 % all along
    # (README: 0.9-1.2 % RMS on these drives).
    assert s["error_rms"]["sprung_mass_pct"] < 2.0, s["error_rms"]
    return s


def test_dynamic_lap_soft(record_property):
    s = _scores("dynamic-lap")
    for k in ("sprung_mass_err_pct", "a_err_cm", "l_err_cm"):
        record_property(k, s[k])
    record_property("fl_rms_N", s["strut_force_rms_N"]["fl"])
    print("lap soft:", {k: s[k] for k in ("sprung_mass_err_pct", "a_err_cm", "l_err_cm")}, s["strut_force_rms_N"])
    assert abs(s["sprung_mass_err_pct"]) < 2.0
    assert s["strut_force_rms_N"]["fl"] < 116.0             # the dissertation's soft-suspension figure


def test_dynamic_lap_hard(record_property):
    s = _scores("dynamic-lap", suspension="hard")
    record_property("fl_rms_N", s["strut_force_rms_N"]["fl"])
    print("lap hard:", s["sprung_mass_err_pct"], s["strut_force_rms_N"])
    assert abs(s["sprung_mass_err_pct"]) < 2.0
    assert s["strut_force_rms_N"]["fl"] < 254.0             # the dissertation's hard-suspension figure


@pytest.mark.parametrize("maneuver", ["rural", "urban"])
def test_general_driving_cg(maneuver, record_property):
    s = _scores(maneuver)
    record_property("a_err_cm", s["a_err_cm"])
    record_property("l_err_cm", s["l_err_cm"])
    print(maneuver, s["a_err_cm"], s["l_err_cm"], s["sprung_mass_err_pct"])
    assert abs(s["a_err_cm"]) < 3.0 and abs(s["l_err_cm"]) < 3.0
    # Issue 17's bounds on the wander over the drive (with the body-inertia terms; without them
    # rural wandered 3.3 cm RMS in a, 8.1 cm worst): a and l RMS <= 1 cm, worst <= 3 cm, mass
    # RMS <= 0.5 %.  Seeds no test uses are in the README ("Body inertia").
    e = s["error_rms"]
    assert e["a_cm"] <= 1.0 and e["l_cm"] <= 1.0, e
    assert e["a_max_abs_cm"] <= 3.0 and e["l_max_abs_cm"] <= 3.0, e
    assert e["sprung_mass_pct"] <= 0.5, e
    assert abs(s["sprung_mass_err_pct"]) < 2.0
    record_property("nis_gated_frac", s["nis_health"]["gated_frac"])
    # issue 17: each corner's friction within 20 % of the simulator's where the struts move, over
    # the run (RMS of the relative error after 30 s), in town too since the strut-velocity filter's
    # 0.13 s (with the 50 ms filter the town's were 40 % low: its velocity noise was half the
    # town's strut velocity).  Rural seed 1 and urban seed 11 are where the filter and the sign
    # scale were chosen; seeds no test uses are in the README ("Strut friction").
    f = e["strut_friction_pct"]
    assert set(f) == {"fl", "fr", "rl", "rr"} and max(f.values()) <= 20.0, f
