"""Issue acceptance for stability: calibrate on one lap, then score other drives.

Each drive is simulated fresh from a fixed seed; the calibration is written by the
same code as ``rt calibrate`` and loaded back like ``rt analyze --config``.  Several
minutes of simulated driving: about two minutes of wall time.
"""
import dataclasses
import pathlib

import numpy as np
import pytest

from rt.config import ControllerConfig, load_config, vehicle_from_sidecar
from rt.logio import DriveLog
from rt.tools.analysis.analyze import analyze
from rt.tools.calibrate.calibrate import collect, errors, fit, lateral_acceleration, lateral_range, write_toml
from rt.tools.sim.maneuvers import MANEUVERS
from rt.tools.sim.simulator import simulate
from rt.tools.sim.vehicle import load_vehicle


def _log(maneuver, seed=1):
    res = simulate(load_vehicle(), MANEUVERS[maneuver](seed=seed), seed=seed)
    return DriveLog(path=pathlib.Path(f"{maneuver}-{seed}.csv.gz"), columns=res.columns, sidecar=res.sidecar)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    train = _log("dynamic-lap", seed=1)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(train.sidecar))
    X, Y, S, _, pipe = collect(train, cfg)
    coef = fit(X, Y, np.asarray(cfg.mapping.coef)).coef
    path = tmp_path_factory.mktemp("cal") / "vehicle.toml"
    write_toml(path, cfg, coef, pipe, train.path.name,
               ay_range_mps2=lateral_range(X, S, cfg.vehicle.track_m, cfg.vehicle.unsprung_mass_kg))
    return load_config(path)


def _scores(log, cfg):
    return next(iter(analyze(log, cfg).scores.values()))


def _pct_static(log, cfg, record_property, name):
    X, Y, S, _, _ = collect(log, cfg, every=5)
    mp, veh = cfg.mapping, cfg.vehicle          # as the step maps: the description's beyond the range
    e = errors(X, Y, S, np.asarray(mp.coef), np.asarray(mp.prior_coef or mp.coef),
               lateral_acceleration(X, S, veh.track_m, veh.unsprung_mass_kg), mp.ay_range_mps2)
    record_property(f"{name}_nf_rms_pct", [round(float(v), 2) for v in e["rms_pct_static"]])
    print(name, "normal-force RMS % of static:", np.round(e["rms_pct_static"], 2), "N:", np.round(e["rms_N"]))
    return e["rms_pct_static"]


@pytest.mark.parametrize("maneuver,seed", [("dynamic-lap", 2), ("constant-radius-ccw", 1), ("urban", 1),
                                           ("rural", 1), ("sine-sweep", 1)])
def test_normal_force_within_2_percent_of_static(calibrated, maneuver, seed, record_property):
    # the sine sweep's rear wheels were at 2.4-2.5 % until the IMU's lever arm, the body roll over
    # the strut spacing and yaw_acc held at the description (issue 12); now 1.6 %
    pct = _pct_static(_log(maneuver, seed), calibrated, record_property, maneuver)
    assert np.all(pct <= 2.0)


@pytest.mark.parametrize("vehicle", ["saloon", "van"])
def test_vehicles_unlike_the_defender_hold_out(vehicle, tmp_path, record_property):
    """Issue 12 hold-out on the other simulated vehicles: calibrated on one unloaded lap, within 2 %
    of static on drives it never saw (a payload among them); the description alone within 5 % on a
    ramp to lift. These seeds informed holding yaw_acc (tools/calibrate): a regression guard; the
    fresh-seed figures are in the README."""
    from rt.tools.holdout import holdout as ho

    train = ho._log(vehicle, *ho.TRAIN, loaded=False)
    desc = ControllerConfig(vehicle=vehicle_from_sidecar(train.sidecar))
    X, Y, S, _, pipe = collect(train, desc)
    path = tmp_path / f"{vehicle}.toml"
    write_toml(path, desc, fit(X, Y, np.asarray(desc.mapping.coef)).coef, pipe, train.path.name,
               ay_range_mps2=lateral_range(X, S, desc.vehicle.track_m, desc.vehicle.unsprung_mass_kg))
    cal = load_config(path)
    for maneuver, loaded in (("sine-sweep", True), ("double-lane-change-70", False)):
        r = ho.score_drive(ho._log(vehicle, maneuver, 1, loaded), cal)
        record_property(f"{maneuver}{'_loaded' if loaded else ''}_nf_rms_pct", r["nf_rms_pct"])
        assert max(r["nf_rms_pct"]) <= 2.0, (maneuver, loaded, r["nf_rms_pct"])
    r = ho.score_drive(ho._log(vehicle, "ramp-to-lift", 1, False), desc)
    record_property("ramp_uncalibrated_nf_rms_pct", r["nf_rms_pct"])
    assert max(r["nf_rms_pct"]) <= 5.0, r["nf_rms_pct"]


MISSED_FISHHOOK = ("issue 12 open: on this calibrated map ttl_model 'auto' runs trend, which warns 0.27 s before the "
                   "fishhook's lift (critical 0.27 s), not 0.75 s; linear meets it with a warning on the first swing, "
                   "the one it also gives in lane changes (README, 'Time to lift')")


@pytest.mark.parametrize("maneuver,ttl_model", [
    ("fishhook", "linear"),
    pytest.param("fishhook", "auto", marks=pytest.mark.xfail(strict=True, reason=MISSED_FISHHOOK)),
    ("constant-radius-ccw", "auto"), ("constant-radius-cw", "auto")])
def test_warning_leads_the_first_wheel_lift(calibrated, maneuver, ttl_model, record_property):
    """Issue 12's leads on a drive that lifts a wheel: first warning >= 0.75 s and critical >= 0.2 s
    before the lift."""
    cfg = dataclasses.replace(calibrated, stability=dataclasses.replace(calibrated.stability, ttl_model=ttl_model))
    s = _scores(_log(maneuver), cfg)
    record_property("warning_lead_s", s["warning_lead_s"])
    record_property("critical_lead_s", s["critical_lead_s"])
    print(maneuver, "lift", s["first_wheel_lift_s"], "warning lead", s["warning_lead_s"],
          "critical lead", s["critical_lead_s"])
    assert s["warning_lead_s"] is not None and s["warning_lead_s"] >= 0.75
    assert s["critical_lead_s"] is not None and s["critical_lead_s"] >= 0.2


@pytest.mark.parametrize("maneuver,seed", [("dynamic-lap", 2), ("double-lane-change-70", 1)])
def test_no_rollover_warning_on_a_lap_or_a_lane_change_that_lifts_nothing(calibrated, maneuver, seed):
    """Issue 12: no warning and no critical where no wheel lifts (caution allowed).  The default
    time to lift on this calibrated map is trend; linear enters warning and critical on both
    (the lap's peak |LTR| 0.73, the lane change's 0.70)."""
    assert calibrated.stability.ttl_model == "auto"
    s = _scores(_log(maneuver, seed), calibrated)
    w = s["warnings"]
    print(maneuver, w)
    assert s.get("first_wheel_lift_s") is None                    # no lift in the truth
    assert w["first_warning_s"] is None and w["first_critical_s"] is None


@pytest.mark.parametrize("maneuver", ["rural", "urban"])
def test_no_false_rollover_warnings_in_general_driving(calibrated, maneuver):
    w = _scores(_log(maneuver), calibrated)["warnings"]
    print(maneuver, w)
    assert w["first_warning_s"] is None and w["first_critical_s"] is None
    if maneuver == "urban":
        assert w["first_caution_s"] is None


def test_the_lap_calibration_holds_the_ramp_to_lift_beyond_its_lateral_range(calibrated, record_property):
    """The lap it was fitted on peaks at |LTR| 0.73, the ramp goes to the lift: beyond the lap's
    |ay| the map hands back to the description (ay_range_mps2), and the ramp stays within 2 % of
    static to the lift, unloaded and +250 kg (2.37 / 2.90 % with the lap's coefficients
    everywhere). These seeds informed the range's percentile and span: a regression guard."""
    from rt.tools.holdout import holdout as ho

    assert calibrated.mapping.ay_range_mps2 > 0
    for loaded in (False, True):
        r = ho.score_drive(ho._log("defender", "ramp-to-lift", 1, loaded), calibrated)
        record_property(f"ramp{'_loaded' if loaded else ''}_nf_rms_pct", r["nf_rms_pct"])
        assert r["lift_s"] is not None
        assert max(r["nf_rms_pct"]) <= 2.0, (loaded, r["nf_rms_pct"])


@pytest.mark.parametrize("maneuver", ["fishhook", "ramp-to-lift"])
def test_the_description_alone_holds_the_defender_to_the_lift(maneuver, record_property):
    """Uncalibrated, from the unloaded vehicle's description: within 2 % of static up to the lift,
    unloaded and +250 kg. It needs the tyres' roll in the gravity term (ramp: 2.96 % without) and
    the yaw acceleration through the Panhard rod and the beam axles' own mass (fishhook: 2.47 %
    loaded without). These seeds informed both: a regression guard (fresh seeds: README)."""
    from rt.tools.holdout import holdout as ho

    desc = ControllerConfig(vehicle=vehicle_from_sidecar(ho._log("defender", maneuver, 1, False).sidecar))
    for loaded in (False, True):
        r = ho.score_drive(ho._log("defender", maneuver, 1, loaded), desc)
        record_property(f"{maneuver}{'_loaded' if loaded else ''}_nf_rms_pct", r["nf_rms_pct"])
        assert r["lift_s"] is not None
        assert max(r["nf_rms_pct"]) <= 2.0, (loaded, r["nf_rms_pct"])
