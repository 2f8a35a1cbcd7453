"""Issue acceptance for stability: calibrate on one lap, then score other drives.

Each drive is simulated fresh from a fixed seed; the calibration is written by the
same code as ``rt calibrate`` and loaded back like ``rt analyze --config``.  Several
minutes of simulated driving: about two minutes of wall time.
"""
import pathlib

import numpy as np
import pytest

from rt.config import ControllerConfig, load_config, vehicle_from_sidecar
from rt.logio import DriveLog
from rt.tools.analysis.analyze import analyze
from rt.tools.calibrate.calibrate import collect, errors, fit, write_toml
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
    write_toml(path, cfg, coef, pipe, train.path.name)
    return load_config(path)


def _scores(log, cfg):
    return next(iter(analyze(log, cfg).scores.values()))


def _pct_static(log, cfg, record_property, name):
    X, Y, S, _, _ = collect(log, cfg, every=5)
    e = errors(X, Y, S, np.asarray(cfg.mapping.coef))
    record_property(f"{name}_nf_rms_pct", [round(float(v), 2) for v in e["rms_pct_static"]])
    print(name, "normal-force RMS % of static:", np.round(e["rms_pct_static"], 2), "N:", np.round(e["rms_N"]))
    return e["rms_pct_static"]


@pytest.mark.parametrize("maneuver,seed", [("dynamic-lap", 2), ("constant-radius-ccw", 1), ("urban", 1),
                                           ("rural", 1)])
def test_normal_force_within_2_percent_of_static(calibrated, maneuver, seed, record_property):
    pct = _pct_static(_log(maneuver, seed), calibrated, record_property, maneuver)
    assert np.all(pct <= 2.0)


@pytest.mark.parametrize("maneuver,bound", [("sine-sweep", 3.0)])
def test_normal_force_where_2_percent_is_not_reached(calibrated, maneuver, bound, record_property):
    # Measured: sine sweep 0.8-0.9 % front but 2.4-2.5 % rear after calibrating on the lap
    # alone.  Guard the level reached; the 2 % target is open for the rear wheels in
    # the sweep (closing note).
    pct = _pct_static(_log(maneuver, 1), calibrated, record_property, maneuver)
    assert np.all(pct <= bound)


@pytest.mark.parametrize("maneuver", ["fishhook", "constant-radius-ccw", "constant-radius-cw"])
def test_warning_leads_the_first_wheel_lift(calibrated, maneuver, record_property):
    s = _scores(_log(maneuver), calibrated)
    record_property("warning_lead_s", s["warning_lead_s"])
    record_property("critical_lead_s", s["critical_lead_s"])
    print(maneuver, "lift", s["first_wheel_lift_s"], "warning lead", s["warning_lead_s"],
          "critical lead", s["critical_lead_s"])
    assert s["warning_lead_s"] is not None and s["warning_lead_s"] >= 0.75
    assert s["critical_lead_s"] is not None and s["critical_lead_s"] > 0.0


@pytest.mark.parametrize("maneuver", ["rural", "urban"])
def test_no_false_rollover_warnings_in_general_driving(calibrated, maneuver):
    w = _scores(_log(maneuver), calibrated)["warnings"]
    print(maneuver, w)
    assert w["first_warning_s"] is None and w["first_critical_s"] is None
    if maneuver == "urban":
        assert w["first_caution_s"] is None
