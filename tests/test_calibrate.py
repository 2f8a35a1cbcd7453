"""rt calibrate: fits, reports, writes a TOML that rt analyze loads; clear errors."""
import pathlib

import numpy as np
import pytest

from rt.cli import main
from rt.config import load_config
from rt.tools.calibrate.calibrate import fit

DATA = pathlib.Path(__file__).parent / "data"


def test_least_squares_fit_recovers_known_coefficients():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 4, 12))
    true = rng.normal(size=(4, 12))
    Y = np.einsum("kif,if->ki", X, true)
    np.testing.assert_allclose(fit(X, Y), true, atol=1e-10)


def test_cli_writes_a_config_that_analyze_uses(tmp_path, capsys):
    out = tmp_path / "vehicle.toml"
    assert main(["calibrate", str(DATA / "lap_30s.csv.gz"), "--validate", str(DATA / "urban_20s_200hz.csv.gz"),
                 "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "training: lap_30s.csv.gz" in text and "validation: urban_20s_200hz.csv.gz" in text
    cfg = load_config(out)
    assert cfg.mapping.source == "lap_30s.csv.gz"
    assert np.asarray(cfg.mapping.coef).shape == (4, 12)
    assert main(["analyze", str(DATA / "fishhook.csv.gz"), "--config", str(out), "--no-plots", "--no-progress",
                 "-o", str(tmp_path / "a")]) == 0


def test_cli_errors(tmp_path, capsys):
    # a log without wheel-force truth cannot calibrate
    from rt.logio import read_log, write_log
    log = read_log(DATA / "fishhook.csv.gz")
    cols = {k: v for k, v in log.columns.items() if not k.startswith("true_tire_fz")}
    p = write_log(tmp_path / "nofz.csv.gz", cols, log.sidecar)
    assert main(["calibrate", str(p), "-o", str(tmp_path / "v.toml")]) == 2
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
