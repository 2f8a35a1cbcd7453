"""rt analyze: the real-time pipeline over a log, scores, outputs and errors."""
import gzip
import json
import pathlib
import shutil

import numpy as np
import pytest

from rt.cli import main
from rt.config import ControllerConfig, vehicle_from_sidecar
from rt.logio import read_log
from rt.pipeline import Pipeline
from rt.tools.analysis.analyze import analyze

DATA = pathlib.Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def lap_summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("lap")
    summary = out / "summary.json"
    rc = main(["analyze", str(DATA / "lap_30s.csv.gz"), "-o", str(out), "--compare", "rls",
               "--summary-json", str(summary), "--no-progress"])
    assert rc == 0
    return out, json.loads(summary.read_text())


def test_summary_json_schema(lap_summary):
    _, s = lap_summary
    est = s["estimates"]
    for key in ("sprung_mass_kg", "a_m", "l_m"):
        assert isinstance(est[key], float)
    assert set(est["corner_mass_kg"]) == {"fl", "fr", "rl", "rr"}
    assert set(est["roll_centre_m"]) == {"fl", "fr", "r"}
    assert set(est["pitch_centre_m"]) == {"f", "r"}
    assert set(s["strut_force_rms_N"]) == {"fl", "fr", "rl", "rr"}
    assert s["x_realtime"] > 1.0
    assert "rls" in s["compare"]
    assert set(s["normal_force_rms_N"]) == {"fl", "fr", "rl", "rr"}
    w = s["warnings"]
    for k in ("first_caution_s", "first_warning_s", "first_critical_s", "counts", "false_warnings"):
        assert k in w
    # the checked-in lap's sidecar gives no cg_height_m: the summary says the default was used
    from rt.stability.warnings import DEFAULT_CG_HEIGHT_M
    st = dict(s["stability"])
    # and leaves description keys at their defaults: ttl_model "auto" runs linear, and says why
    assert st.pop("ttl_model") == "linear" and st.pop("ttl_reason").startswith("auto: the map leaves")
    assert st == {"cg_height_m": DEFAULT_CG_HEIGHT_M, "cg_height_defaulted": True}


def test_scores_on_the_checked_in_lap(lap_summary):
    _, s = lap_summary
    # 30 s of the soft dynamic lap: mass within 2 %, CG within 3 cm, front-left strut force
    # predicted better than the dissertation's 116 N
    assert abs(s["sprung_mass_err_pct"]) < 2.0
    assert abs(s["a_err_cm"]) < 3.0 and abs(s["l_err_cm"]) < 3.0
    assert s["strut_force_rms_N"]["fl"] < 116.0
    # the errors over the run, from halfway through this short log, bound the final ones' spread
    e = s["error_rms"]
    assert e["from_s"] == pytest.approx(15.0, abs=0.5)
    assert 0 < e["sprung_mass_pct"] < 2.0 and 0 < e["a_cm"] < 3.0 and 0 < e["l_cm"] < 3.0
    assert e["a_max_abs_cm"] >= abs(s["a_err_cm"]) - 1e-9 and e["l_max_abs_cm"] >= abs(s["l_err_cm"]) - 1e-9


def test_outputs_written(lap_summary):
    out, _ = lap_summary
    for name in ("fig_strut_force.png", "fig_mass.png", "fig_cg.png", "fig_roll_centres.png",
                 "fig_pitch_centres.png"):
        p = out / name
        assert p.stat().st_size > 10_000
        assert p.read_bytes()[:4] == b"\x89PNG"
    est = read_log(out / "estimates.csv.gz", required=("t_s",))
    for col in ("m_fl_kg", "m_fl_std_kg", "h_rr_m", "sprung_mass_kg", "sprung_mass_std_kg", "a_m", "l_m",
                "pred_strut_force_fl_N", "nis", "excited_h_rfl", "converged_m_rr"):
        assert col in est.columns, col
    assert est.n_rows == 3000


def test_analyze_runs_exactly_the_pipeline():
    log = read_log(DATA / "fishhook.csv.gz")
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    a = analyze(log, cfg, every=1)
    run = next(iter(a.runs.values()))
    p = Pipeline(cfg)
    c = log.columns
    C = ("fl", "fr", "rl", "rr")
    t = log.t_s                  # the log's own sample periods, as analyze steps them (they reach the
    dts = np.diff(t, prepend=t[0] - (t[1] - t[0]))       # estimator through the strut velocity)
    for k in range(log.n_rows):
        u = np.array([c[f"az_body_{x}_mps2"][k] for x in C] + [c["ax_mps2"][k], c["ay_mps2"][k]])
        z = np.array([c[f"strut_force_{x}_N"][k] for x in C])
        r = p.step(u, z, np.array([c[f"az_unsprung_{x}_mps2"][k] for x in C]),
                   np.array([c[f"strut_disp_{x}_m"][k] for x in C]), dts[k], True, c["yaw_rate_radps"][k],
                   c["speed_mps"][k])
    np.testing.assert_array_equal(run.mean[-1], r.estimate.mean)          # bit-identical
    np.testing.assert_array_equal(run.normal_force_N[-1], r.normal_force_N)
    assert run.level[-1] == r.stability.level


def test_multirate_log_is_sampled_and_held(tmp_path):
    # a 200 Hz log with the IMU at 100 Hz: empty cells in between are held, not zeroed
    src = read_log(DATA / "urban_20s_200hz.csv.gz")
    cols = dict(src.columns)
    for k in ("ax_mps2", "ay_mps2"):
        cols[k] = cols[k].copy()
        cols[k][1::2] = np.nan
    from rt.logio import write_log
    p = write_log(tmp_path / "mr.csv.gz", cols, src.sidecar)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(src.sidecar))
    held = next(iter(analyze(read_log(p), cfg, every=10).scores.values()))
    full = next(iter(analyze(src, cfg, every=10).scores.values()))
    # zeroed cells would wreck the load transfer terms; held ones barely change the result
    assert abs(held["sprung_mass_err_pct"] - full["sprung_mass_err_pct"]) < 0.5
    assert abs(held["l_err_cm"] - full["l_err_cm"]) < 0.5


def test_errors_name_the_problem(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,strut_force_fl_N\n0,1\n")
    assert main(["analyze", str(bad), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "missing required column(s)" in err and "az_body_fl_mps2" in err
    log = tmp_path / "l.csv.gz"
    shutil.copy(DATA / "fishhook.csv.gz", log)
    shutil.copy(DATA / "fishhook.json", tmp_path / "l.json")
    assert main(["analyze", str(log), "--summary-json", str(tmp_path / "l.json"), "--no-progress"]) == 2
    assert "sidecar" in capsys.readouterr().err
    assert main(["analyze", str(log), "--compare", "kalman9000", "--no-progress"]) == 2
    assert "unknown estimator" in capsys.readouterr().err
    cfg = tmp_path / "c.toml"
    cfg.write_text("[estimator]\nmode = 'fast'\n")
    assert main(["analyze", str(log), "--config", str(cfg), "--no-progress"]) == 2
    assert "estimator.mode = 'fast'" in capsys.readouterr().err
