"""The NIS as a health signal (issue 17): the gated fraction over a window, the threshold, and
where it is reported (rt analyze, the run summary, the diagnostics' health stream)."""
from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pytest

from rt.config import ControllerConfig, vehicle_from_sidecar
from rt.estimation import hfltm_config
from rt.estimation.health import INADEQUATE_FRAC, GatedFraction, windowed_fraction
from rt.logio import read_log

DATA = pathlib.Path(__file__).parent / "data"


def test_the_window_counts_only_its_own_steps():
    g = GatedFraction(window_s=10.0)
    assert math.isnan(g.update(0.0, 0, 0)) and not g.inadequate           # nothing to judge yet
    # 10 s at 1 kHz with 1 % gated: adequate
    assert g.update(10.0, 10_000, 100) == pytest.approx(0.01) and not g.inadequate
    # the next 10 s gate 20 %: the window sees only those
    for t in range(11, 21):
        g.update(float(t), 10_000 + (t - 10) * 1000, 100 + (t - 10) * 200)
    assert g.fraction == pytest.approx(0.2) and g.inadequate
    # back to 1 %: after one window the old stretch is forgotten
    for t in range(21, 32):
        g.update(float(t), 20_000 + (t - 20) * 1000, 2100 + (t - 20) * 10)
    assert g.fraction == pytest.approx(0.01) and not g.inadequate
    # counters started again (an estimator or controller restart): a new window, not a negative fraction
    assert math.isnan(g.update(32.0, 0, 0))
    assert g.update(33.0, 1000, 60) == pytest.approx(0.06) and g.inadequate


def test_threshold_and_bad_settings():
    assert INADEQUATE_FRAC == 0.05
    with pytest.raises(ValueError):
        GatedFraction(window_s=0.0)
    with pytest.raises(ValueError):
        GatedFraction(threshold=1.5)
    assert windowed_fraction([0, 1, 2], [0, 100, 200], [0, 1, 50], window_s=1.0)[1:] == [0.01, 0.49]


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_analyze_reports_the_gated_fraction_from_the_estimators_own_counters(backend):
    """rt analyze's gated fraction is the estimator's outliers / steps, and the verdict is that
    fraction against the documented 5 %: on the simulator's lap (strut friction, dynamic indices
    not 1) the shipped model gates about 6 % (issue 17's 5 % not yet met), and plain HFLTM (no
    body inertia, no friction, no warp mode) far more than 10 %: inadequate."""
    from rt import kernel
    from rt.pipeline import Pipeline
    from rt.tools.analysis.analyze import analyze

    if backend == "compiled" and kernel.UNAVAILABLE:
        pytest.skip(f"compiled kernel not built: {kernel.UNAVAILABLE} (.ci/run builds it)")
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    a = analyze(log, cfg, backend=backend, progress=False)
    run = next(iter(a.runs.values()))
    h = a.scores[run.name]["nis_health"]
    # the same drive stepped by hand on the reference path: the counters the record must carry
    pipe = Pipeline(a.config, backend="numpy")
    c = log.columns
    corners = ("fl", "fr", "rl", "rr")
    U = np.column_stack([c[f"az_body_{x}_mps2"] for x in corners] + [c["ax_mps2"], c["ay_mps2"]])
    Z = np.column_stack([c[f"strut_force_{x}_N"] for x in corners])
    A = np.column_stack([c[f"az_unsprung_{x}_mps2"] for x in corners])
    D = np.column_stack([c[f"strut_disp_{x}_m"] for x in corners])
    last = int(np.nonzero(np.isin(log.t_s, run.t_s[-1]))[0][0])           # the row of the last record
    for k in range(last + 1):
        pipe.step(U[k], Z[k], A[k], D[k], a.config.estimator.dt_s, True, float(c["yaw_rate_radps"][k]),
                  float(c["speed_mps"][k]))
    e = pipe.result.estimate
    assert (run.steps[-1], run.outliers[-1]) == (e.steps, e.outliers)
    assert h["threshold"] == INADEQUATE_FRAC and h["window_s"] == 10.0
    assert run.outliers[-1] > 0 and run.steps[-1] > 0
    assert h["gated_frac"] == pytest.approx((run.outliers[-1] - run.outliers[0]) / (run.steps[-1] - run.steps[0]))
    assert h["model_adequate"] is (h["gated_frac"] <= INADEQUATE_FRAC) and h["windowed_max"] >= h["gated_frac"]
    assert np.all(np.diff(run.steps) >= 0) and np.all(np.diff(run.outliers) >= 0)
    plain = analyze(log, dataclasses.replace(cfg, estimator=hfltm_config("sqrt")), backend=backend, progress=False)
    hp = plain.scores[next(iter(plain.runs))]["nis_health"]
    assert hp["gated_frac"] > 0.10 and hp["model_adequate"] is False and hp["gated_frac"] > h["gated_frac"]


def test_diag_watch_shows_the_model_health(monkeypatch, capsys):
    import argparse

    import rt.tools.diag.cli as diag

    def fake(a, out):
        out({"vehicle": "v1", "kind": "health", "stale_mask": 0, "nis_gated_frac": 0.31, "model_inadequate": 1})
        return 1
    monkeypatch.setattr(diag, "_samples", fake)
    assert diag._watch(argparse.Namespace(json=False)) == 0
    out = capsys.readouterr().out
    assert "NIS gated 31.0 % of steps over 10 s  MODEL INADEQUATE (> 5 %)" in out
