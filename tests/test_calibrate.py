"""rt calibrate: fits, reports, writes a TOML that rt analyze loads; clear errors."""
import pathlib

import numpy as np
import pytest

from rt.cli import main
from rt.config import load_config
from rt.stability.mapping import FEATURES
from rt.tools.calibrate.calibrate import fit, not_excited

DATA = pathlib.Path(__file__).parent / "data"


def test_least_squares_fit_recovers_known_coefficients():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 4, len(FEATURES)))
    true = rng.normal(size=(4, len(FEATURES)))
    Y = np.einsum("kif,if->ki", X, true)
    np.testing.assert_allclose(fit(X, Y).coef, true, atol=1e-10)


def test_the_fit_keeps_unexcited_features_at_the_prior_and_has_no_free_constant():
    """A feature that never varies stays at its described value; the constant is never fitted,
    so an offset in the data cannot be carried by it (it would break with payload)."""
    rng = np.random.default_rng(1)
    n, F = 4000, len(FEATURES)
    X = rng.normal(size=(n, 4, F)) * 1000.0
    X[:, :, FEATURES.index("pitch")] = 0.0            # no braking in these data
    X[:, :, FEATURES.index("const")] = 1.0
    prior = rng.normal(size=(4, F))
    true = prior + 0.01 * rng.normal(size=(4, F))
    Y = np.einsum("kif,if->ki", X, true)
    f = fit(X, Y, prior)
    jp, jc = FEATURES.index("pitch"), FEATURES.index("const")
    assert not f.excited[:, jp].any() and not f.excited[:, jc].any()
    np.testing.assert_array_equal(f.coef[:, jp], prior[:, jp])
    np.testing.assert_array_equal(f.coef[:, jc], prior[:, jc])
    j = FEATURES.index("sf_own")
    assert f.excited[:, j].all()
    np.testing.assert_allclose(f.coef[:, j], true[:, j], atol=2e-3)
    assert "pitch" in not_excited(f)
    # yaw_acc is excited in these data and still held at the description (NOT_FITTED), and not
    # reported as "not excited"
    jy = FEATURES.index("yaw_acc")
    np.testing.assert_array_equal(f.coef[:, jy], prior[:, jy])
    assert "yaw_acc" not in not_excited(f) and "const" not in not_excited(f)


def test_an_axle_without_an_anti_roll_bar_keeps_none():
    """A bar rate of 0 stays 0 however the data pull (on a lap the struts' displacement
    difference follows ay, and a fit gave barless axles 2600-6600 N/m that missed a loaded ramp
    to lift); a described bar is fitted within its prior."""
    rng = np.random.default_rng(2)
    n, F = 4000, len(FEATURES)
    X = rng.normal(size=(n, 4, F)) * 1000.0
    X[:, :, FEATURES.index("arb")] = rng.normal(size=(n, 4)) * 0.02        # metres of travel difference
    ja = FEATURES.index("arb")
    prior = np.abs(rng.normal(size=(4, F)))
    prior[:, ja] = (20000.0, 20000.0, 0.0, 0.0)                          # a front bar, none at the rear
    true = prior.copy()
    true[:, ja] = (24000.0, 24000.0, 3000.0, 3000.0)
    f = fit(X, np.einsum("kif,if->ki", X, true), prior)
    np.testing.assert_array_equal(f.coef[2:, ja], 0.0)
    assert f.excited[:2, ja].all() and not f.excited[2:, ja].any()
    np.testing.assert_allclose(f.coef[:2, ja], 24000.0, rtol=0.02)
    # and rt calibrate says why it is held: none described, not a drive that would excite it
    from rt.tools.calibrate.calibrate import _held_reason
    assert _held_reason("arb", f, prior) == "arb (none described on rl rr: kept at 0)"


def test_a_steady_cornering_calibration_is_refused_with_the_reason(tmp_path, capsys):
    """Issue 12: a constant-radius run fits its own data and misses every other drive: refused,
    nothing written, the unexcited features named; --force writes it marked validated = false."""
    from rt.logio import write_log
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    v = load_vehicle("van")
    paths = []
    for name, man in (("cr", MANEUVERS["constant-radius-0.6g"](seed=3, duration_s=60.0)),
                      ("sweep", MANEUVERS["sine-sweep"](seed=4, duration_s=40.0))):
        res = simulate(v, man, seed=3)
        paths.append(str(write_log(tmp_path / f"{name}.csv.gz", res.columns, res.sidecar)))
    out = tmp_path / "cal.toml"
    assert main(["calibrate", paths[0], "--validate", paths[1], "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "refused" in err and "do not identify" in err and "pitch" in err and not out.exists()
    assert main(["calibrate", paths[0], "-o", str(out)]) == 2          # validation is required
    assert "--validate" in capsys.readouterr().err and not out.exists()
    assert main(["calibrate", paths[0], "--validate", paths[0], "-o", str(out)]) == 2   # ... on another drive
    assert "used for training and validation" in capsys.readouterr().err and not out.exists()
    assert main(["calibrate", paths[0], "--validate", paths[1], "-o", str(out), "--force"]) == 0
    cfg = load_config(out)
    assert not cfg.mapping.calibrated
    # the written config keeps the description's drag, and the model that used it
    assert cfg.vehicle.aero_cda_m2 == v.description()["aero_cda_m2"] > 0 and cfg.estimator.n_params == 17
    assert cfg.vehicle.aero_pitch_arm_m == pytest.approx(v.description()["aero_pitch_arm_m"])
    assert cfg.vehicle.strut_friction_asym == v.description()["strut_friction_asym"] > 0


def test_cli_writes_a_config_that_analyze_uses(tmp_path, capsys):
    out = tmp_path / "vehicle.toml"
    assert main(["calibrate", str(DATA / "lap_30s.csv.gz"), "--validate", str(DATA / "urban_20s_200hz.csv.gz"),
                 "-o", str(out), "--force"]) == 0
    text = capsys.readouterr().out
    assert "training: lap_30s.csv.gz" in text and "validation: urban_20s_200hz.csv.gz" in text
    cfg = load_config(out)
    assert cfg.mapping.source == "lap_30s.csv.gz"
    assert np.asarray(cfg.mapping.coef).shape == (4, len(FEATURES))
    assert main(["analyze", str(DATA / "fishhook.csv.gz"), "--config", str(out), "--no-plots", "--no-progress",
                 "-o", str(tmp_path / "a")]) == 0


def test_the_lateral_range_is_what_the_training_drive_reached_and_the_config_carries_it(tmp_path, capsys):
    """The ay at the CG that each sample's features were made with comes back out of them; the
    range is its RANGE_PERCENTILE; rt calibrate writes it and the config's mapping uses it with
    the description's coefficients beyond it; validation scores the blend, as the step maps."""
    from rt.config import ControllerConfig, vehicle_from_sidecar
    from rt.logio import read_log
    from rt.tools.calibrate import calibrate as cal

    log = read_log(DATA / "lap_30s.csv.gz")
    desc = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    X, Y, S, t, _ = cal.collect(log, desc)
    veh = desc.vehicle
    ay = cal.lateral_acceleration(X, S, veh.track_m, veh.unsprung_mass_kg)
    # this lap's IMU is at the CG: the features' ay is the logged one (to the static loads' mass,
    # refreshed at 10 Hz: within a few tenths of a percent)
    logged = np.interp(t, log.t_s, log.columns["ay_mps2"])
    np.testing.assert_allclose(ay, logged, rtol=5e-3, atol=1e-6)
    assert np.abs(logged).max() > 4.0
    R = cal.lateral_range(X, S, veh.track_m, veh.unsprung_mass_kg)
    assert R == pytest.approx(np.percentile(np.abs(ay), cal.RANGE_PERCENTILE)) and 1.0 < R < np.abs(ay).max()
    prior = np.asarray(desc.mapping.coef)
    coef = prior * 1.05 + 40.0 * (np.arange(len(FEATURES)) == FEATURES.index("const"))
    inside, far = np.abs(ay) <= R, np.abs(ay) >= 0.75 * R
    assert far.sum() > 100
    np.testing.assert_array_equal(cal.predict(X, coef, prior, ay, R)[inside], cal.predict(X, coef)[inside])
    np.testing.assert_allclose(cal.predict(X, coef, prior, ay, 0.5 * R)[far], cal.predict(X, prior)[far])
    assert np.abs(cal.predict(X, coef) - cal.predict(X, prior))[far].min() > 10.0
    out = tmp_path / "vehicle.toml"
    assert main(["calibrate", str(DATA / "lap_30s.csv.gz"), "--validate", str(DATA / "urban_20s_200hz.csv.gz"),
                 "-o", str(out), "--force"]) == 0
    assert f"|ay| <= {R:.2f} m/s^2" in capsys.readouterr().out
    cfg = load_config(out)
    assert cfg.mapping.ay_range_mps2 == pytest.approx(R, rel=1e-3)
    np.testing.assert_array_equal(cfg.mapping.prior_coef, cfg.vehicle.mapping().coef)
    bad = tmp_path / "bad.toml"
    bad.write_text(out.read_text().replace(f"ay_range_mps2 = ", "ay_range_mps2 = -"))
    with pytest.raises(ValueError, match="ay_range_mps2"):
        load_config(bad)


def test_cli_errors(tmp_path, capsys):
    # a log without wheel-force truth cannot calibrate
    from rt.logio import read_log, write_log
    log = read_log(DATA / "fishhook.csv.gz")
    cols = {k: v for k, v in log.columns.items() if not k.startswith("true_tire_fz")}
    p = write_log(tmp_path / "nofz.csv.gz", cols, log.sidecar)
    assert main(["calibrate", str(p), "--validate", str(DATA / "urban_20s_200hz.csv.gz"), "-o", str(tmp_path / "v.toml")]) == 2
    assert "true_tire_fz_fl_N" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[calibration.fl]\nsf_own = 1.0\n")
    with pytest.raises(ValueError, match="calibration.fr: missing table"):
        load_config(bad)
    bad.write_text("[calibration.fl]\nsf_owm = 1.0\n")
    with pytest.raises(ValueError, match="unknown coefficient"):
        load_config(bad)


def test_unsupported_config_sections_are_refused(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[zenoh]\nmode = 'peer'\n")
    with pytest.raises(ValueError, match=r"unknown section \[zenoh\] \(known: vehicle, estimator, stability, "
                                         r"calibration, bus, loop, diagnostics\)"):
        load_config(p)
    p.write_text("[stability]\nwarning_ltr = 0.7\n")
    assert load_config(p).stability.warning_ltr == 0.7
