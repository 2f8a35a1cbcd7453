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
    run = next(iter(a.runs.values()))
    m = run.geometry["sprung_mass_kg"][run.t_s >= 30.0]
    s["mass_mean_err_pct"] = float(100 * (m.mean() / res.sidecar["truth"]["sprung_mass_kg"] - 1))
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
    # no bias: the struts' friction is 1.3x in compression, which a symmetric friction model left
    # in the masses (mean error from 30 s: rural -0.39 %, urban -0.15 %; with the description's
    # strut_friction_asym -0.06 % on both; seeds no test uses in the README, "Strut friction")
    assert abs(s["mass_mean_err_pct"]) <= 0.25, s["mass_mean_err_pct"]
    assert abs(s["sprung_mass_err_pct"]) < 2.0
    record_property("nis_gated_frac", s["nis_health"]["gated_frac"])
    # issue 17: the NIS gate on <= 5 % of steps (on these drives rural 3.8 / urban 4.8 % without the
    # accelerometers' noise in R, 0.4 / 1.7 % with it; other seeds in the README, "Errors in the inputs")
    assert s["nis_health"]["gated_frac"] <= 0.05, s["nis_health"]
    # issue 17: each corner's friction within 20 % of the simulator's where the struts move, over
    # the run (RMS of the relative error after 30 s), in town too since the strut-velocity filter's
    # 0.13 s (with the 50 ms filter the town's were 40 % low: its velocity noise was half the
    # town's strut velocity).  Rural seed 1 and urban seed 11 are where the filter and the sign
    # scale were chosen; seeds no test uses are in the README ("Strut friction").
    f = e["strut_friction_pct"]
    assert set(f) == {"fl", "fr", "rl", "rr"} and max(f.values()) <= 20.0, f


def _rural(vehicle, seed=3, duration_s=120.0):
    """A fresh rural drive of one of the simulator's vehicles, analysed with its own description:
    the summary's NIS health and its errors over the run."""
    res = simulate(load_vehicle(vehicle), MANEUVERS["rural"](seed=seed, duration_s=duration_s), seed=seed)
    log = DriveLog(path=pathlib.Path(f"{vehicle}-rural.csv.gz"), columns=res.columns, sidecar=res.sidecar)
    s = next(iter(analyze(log, ControllerConfig(vehicle=vehicle_from_sidecar(res.sidecar))).scores.values()))
    print(f"{vehicle} rural {seed}:", s["nis_health"]["gated_frac"], s["error_rms"])
    return s["nis_health"], s["error_rms"]


def test_saloon_with_anti_roll_bars_the_model_explains_the_struts():
    """Issue 17 on a vehicle with anti-roll bars (the simulator's saloon, 26 000 / 11 000 N/m),
    whose force on the body the strut load cells do not see: with the bars' push added to the
    strut forces (``rt.pipeline``), the NIS gate fires on <= 5 % of steps and each corner's
    friction is within 20 %.  Without it, on this drive, the gate fired on 11.7 % and the
    friction was 56-62 % off (the filter took the bars' roll moment into its roll heights and
    the friction to 0); seed 3 was not looked at before the change (README, "What the struts miss
    on other vehicles")."""
    nis, e = _rural("saloon")
    assert nis["gated_frac"] <= 0.05, nis
    f = e["strut_friction_pct"]
    assert set(f) == {"fl", "fr", "rl", "rr"} and max(f.values()) <= 20.0, f
    assert e["sprung_mass_pct"] <= 0.5 and e["a_cm"] <= 1.0 and e["l_cm"] <= 1.0, e


def test_van_with_a_narrow_beam_axle_identifies_its_friction():
    """Issue 17's friction bound on the simulator's van (independent front with a bar, a beam rear
    whose springs sit 1.10 m apart in a 1.72 m track): each corner within 20 % over the run.
    Three things made it: the bar's push on the body (rt.pipeline), the warp of that strut
    spacing in R (rt.estimation.warp_mode: the equal-spacing warp rolls the body when the rear
    struts are closer together), and the axle's acceleration where the strut meets it for the
    friction's sign (rt.stability.mapping).  Before them the rear was 58-66 % off on rural seed
    41 (120 s) and the NIS gate fired on 32 % of steps; seed 3 was not looked at before."""
    nis, e = _rural("van")
    # and, with the accelerometers' noise in R, the NIS gate on <= 5 % of steps (15.2 % without it)
    assert nis["gated_frac"] <= 0.05, nis
    f = e["strut_friction_pct"]
    assert set(f) == {"fl", "fr", "rl", "rr"} and max(f.values()) <= 20.0, f
    assert e["sprung_mass_pct"] <= 0.5 and e["a_cm"] <= 1.0 and e["l_cm"] <= 1.0, e

