"""The compiled Pipeline step (rt/_kernel.c) against the Python reference path, step by step.

The kernel is a transcription of rt/estimation/gpc_ekf.py, rt/stability/mapping.py and
rt/stability/warnings.py; these tests run both on the same inputs and require the same
decisions (flags, gates, convergence, warning levels, traction flags, validity) on every
step and the same numbers to rounding (plain loops against BLAS: not bit for bit).
"""
import dataclasses
import math
import pathlib

import numpy as np
import pytest

from rt import kernel
from rt.config import ControllerConfig, load_config, vehicle_from_sidecar
from rt.estimation import hfltm_config
from rt.logio import read_log
from rt.pipeline import Pipeline
from rt.stability.mapping import FEATURES, Chassis
from rt.tools.analysis.analyze import analyze

DATA = pathlib.Path(__file__).parent / "data"
C = ("fl", "fr", "rl", "rr")

pytestmark = pytest.mark.skipif(
    bool(kernel.UNAVAILABLE),
    reason=f"rt._kernel is not built here: {kernel.UNAVAILABLE} (.ci/run builds it with pip install -e .)")


def _rows(log):
    c = log.columns
    U = np.column_stack([c[f"az_body_{x}_mps2"] for x in C] + [c["ax_mps2"], c["ay_mps2"]])
    Z = np.column_stack([c[f"strut_force_{x}_N"] for x in C])
    A = np.column_stack([c[f"az_unsprung_{x}_mps2"] for x in C])
    D = np.column_stack([c[f"strut_disp_{x}_m"] for x in C])
    return U, Z, A, D, c["yaw_rate_radps"], c["speed_mps"]


SHIPPED = pathlib.Path(__file__).parent.parent / "config" / "defender110.toml"


#: the IMU's position on the simulated Defender (tools/sim/vehicle.py): the mapping's lever arm on
IMU = (("imu_x_m", 1.15), ("imu_y_m", 0.053), ("imu_z_m", -0.15))


def _config(log, mode="sqrt", shipped=False, imu=None):
    # shipped: the calibrated mapping (every feature weighted) and its converged prior
    # imu: None where the config puts the IMU (the shipped one places it, the drives' sidecars
    # at the CG); True off the CG (IMU); False at the CG (no imu_ keys)
    cfg = load_config(SHIPPED) if shipped else ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    if imu is not None:
        veh = cfg.vehicle
        chassis = Chassis(tuple(kv for kv in veh.chassis.values if not kv[0].startswith("imu_")) + (IMU if imu else ()))
        cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(veh, chassis=chassis))
    if mode != "sqrt":
        cfg = dataclasses.replace(cfg, estimator=hfltm_config(mode))
    dt = float(np.median(np.diff(log.t_s)))
    return dataclasses.replace(cfg, estimator=cfg.estimator.replace(dt_s=dt)), dt


def _close(a, b, rel, what, k):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same_nan = np.isnan(a) == np.isnan(b)
    assert same_nan.all(), f"step {k}: {what} NaN pattern differs: {a} vs {b}"
    fa, fb = a[~np.isnan(a)], b[~np.isnan(b)]
    same = fa == fb                                  # covers equal infinities (no lift predicted)
    with np.errstate(invalid="ignore"):
        ok = same | (np.abs(fa - fb) <= rel * np.maximum(np.abs(fa), 1.0))
    assert ok.all(), f"step {k}: {what}: {fa} vs {fb}"


def _compare(pn, pc, U, Z, A, D, Y, dt, rows, drop_aux=False, every_check=1, inputs_valid=True, S=None,
             drop_azu=False):
    decisions = 0
    _compare.flags = 0
    _compare.no_excitation = 0
    for k in rows:
        azu = None if drop_aux or drop_azu else A[k]
        disp = None if drop_aux else D[k]
        yaw = None if drop_aux else float(Y[k])
        speed = None if drop_aux or S is None else float(S[k])
        rn = pn.step(U[k], Z[k], azu, disp, dt, inputs_valid, yaw, speed)
        rc = pc.step(U[k], Z[k], azu, disp, dt, inputs_valid, yaw, speed)
        en, ec = rn.estimate, rc.estimate
        _compare.flags |= int(ec.flags)
        _compare.no_excitation += int(not ec.excited.any())
        # decisions: exactly equal
        assert en.flags == ec.flags, (k, en.flags, ec.flags)
        assert (en.excited == ec.excited).all() and (en.converged == ec.converged).all(), k
        assert rn.valid == rc.valid and rn.stability.level == rc.stability.level, k
        assert (rn.stability.traction == rc.stability.traction).all(), k
        assert rn.stability.nonfinite == rc.stability.nonfinite, k
        assert (en.steps, en.skipped, en.resets, en.outliers) == (ec.steps, ec.skipped, ec.resets, ec.outliers), k
        decisions += int(en.flags != 0) + int(rn.stability.level != 0)
        if k % every_check:
            continue
        # numbers: to rounding
        _close(en.mean, ec.mean, 1e-7, "mean", k)
        _close(en.std, ec.std, 1e-7, "std", k)
        _close(en.predicted, ec.predicted, 1e-9, "predicted strut force", k)
        _close(en.nis, ec.nis, 1e-6, "NIS", k)
        _close(rn.normal_force_N, rc.normal_force_N, 1e-8, "normal force", k)
        _close(rn.stability.force_N, rc.stability.force_N, 1e-8, "filtered normal force", k)
        _close(rn.normal_force_std_N, rc.normal_force_std_N, 1e-7, "normal-force band", k)
        _close(rn.static_N, rc.static_N, 1e-9, "static loads", k)
        _close([rn.sprung_mass_kg, rn.a_m, rn.l_m, rn.sigma_m_kg, rn.sigma_a_m, rn.sigma_l_m],
               [rc.sprung_mass_kg, rc.a_m, rc.l_m, rc.sigma_m_kg, rc.sigma_a_m, rc.sigma_l_m], 1e-8, "geometry", k)
        sn, sc = rn.stability, rc.stability
        _close([sn.ltr, sn.ltr_front, sn.ltr_rear, sn.ssf, sn.threshold_g, sn.threshold_low_g, sn.margin,
                sn.min_load_frac], [sc.ltr, sc.ltr_front, sc.ltr_rear, sc.ssf, sc.threshold_g, sc.threshold_low_g,
                                    sc.margin, sc.min_load_frac], 1e-7, "stability indices", k)
        _close(sn.ttl_s, sc.ttl_s, 1e-6, "time to lift", k)
        _same_state(pn.state(), pc.state(), k)
    assert pn.monitor.result.entries == pc.monitor.result.entries
    assert pn.estimates_converged == pc.estimates_converged
    return decisions


def _same_state(a: dict, b: dict, k) -> None:
    """Pipeline.state() of both backends: the same keys, the same values (to rounding)."""
    assert a.keys() == b.keys(), k
    for part in a:
        assert a[part].keys() == b[part].keys(), (k, part)
        for key, x in a[part].items():
            _close(np.atleast_1d(x).astype(float), np.atleast_1d(b[part][key]).astype(float), 1e-7,
                   f"state {part}.{key}", k)


def _reported(r, p):
    """What rt.kernel.sync sets after a step, with its types."""
    e, s = r.estimate, r.stability
    vals = (e.nis, e.flags, e.steps, e.skipped, e.resets, e.outliers, r.sprung_mass_kg, r.a_m, r.l_m, r.sigma_m_kg,
            r.sigma_a_m, r.sigma_l_m, r.valid, s.level, s.ltr, s.ltr_front, s.ltr_rear, s.ssf, s.threshold_g,
            s.threshold_low_g, s.margin, s.min_load_frac, s.nonfinite, p.mapping.result.nonfinite, p._latched)
    return vals, tuple(type(v) for v in vals)


def test_step_takes_inputs_as_the_python_path_does_and_refuses_before_it_copies():
    """Pipeline.step hands u and z to the kernel when they are float64 rows of the right length
    and takes anything else through np.copyto (lists, float32) as the numpy path does; a wrong
    length raises as np.copyto would, and a refused call copies nothing.  What the kernel
    reports comes back with the numpy path's types (int counters and level, bool validity)."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    U, Z, A, D, Y, S = _rows(log)
    pn, pa, pl, pf = (Pipeline(cfg, backend=b) for b in ("numpy", "compiled", "compiled", "compiled"))
    for k in range(3000):
        rn = pn.step(U[k], Z[k], A[k], D[k], dt, True, float(Y[k]))
        ra = pa.step(U[k], Z[k], A[k], D[k], dt, True, float(Y[k]))                 # the kernel copies
        rl = pl.step(U[k].tolist(), Z[k].tolist(), A[k].tolist(), D[k].tolist(), dt, True, float(Y[k]))
        rf = pf.step(U[k].astype(np.float32), Z[k].astype(np.float32), A[k], D[k], dt, True, float(Y[k]))
        if k % 97 == 0 or k == 2999:
            vn, tn = _reported(rn, pn)
            for r, p in ((ra, pa), (rl, pl), (rf, pf)):
                v, t = _reported(r, p)
                assert t == tn, (k, t, tn)
            _close(ra.estimate.mean, rn.estimate.mean, 1e-7, "mean (kernel copy)", k)
            assert np.array_equal(rl.estimate.mean, ra.estimate.mean), k                # same float64 values
            _close(rf.estimate.mean, ra.estimate.mean, 1e-2, "mean (float32 inputs)", k)
    assert ra.estimate.steps == 3000 and ra.estimate.flags == rn.estimate.flags
    # a wrong length: the error np.copyto gives, in both backends, and nothing stepped or copied
    u_before, steps = pa.estimator.u.copy(), pa.result.estimate.steps
    for p in (pn, pa):
        with pytest.raises(ValueError):
            p.step(np.zeros(7), Z[0], A[0], D[0], dt, True, 0.0)
    with pytest.raises(TypeError, match="az_unsprung"):
        pa._kern.step(U[5], Z[5], np.zeros(4, dtype=np.float32), None, dt, True, math.nan, False, math.nan)
    with pytest.raises(TypeError, match="expected 4 contiguous"):
        pa._kern.step(U[5], np.zeros(5), None, None, dt, True, math.nan, False, math.nan)
    assert np.array_equal(pa.estimator.u, u_before) and pa.result.estimate.steps == steps


def test_state_is_public_in_both_backends_and_the_estimator_resets_in_both():
    """Pipeline.state() gives the state that lives only in C in compiled mode (the gate window,
    the strut velocities, the level's hold time) by the numpy path's names; estimator.reset()
    alone (not Pipeline.reset) resets the kernel's filter too."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log, shipped=True)
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    U, Z, A, D, Y, S = _rows(log)
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 8000), every_check=17, S=S)
    st = pc.state()
    # every estimated parameter excited on the lap; the speed's term is held (never excited), so the
    # gates stay in force (gates_open is all excited)
    exc = pc.result.estimate.excited
    assert exc[:16].all() and not exc[16] and not st["estimator"]["gates_open"], st
    assert st["estimator"]["gate"] == tuple(float(e) for e in exc), st
    assert any(v != 0.0 for v in st["mapping"]["strut_vel_mps"]) and st["pipeline"]["pipeline_steps"] == 8000
    mean_before = pc.result.estimate.mean.copy()
    for p in (pn, pc):
        p.estimator.reset()
    st = pc.state()
    assert not st["estimator"]["gates_open"] and all(g == 0.0 for g in st["estimator"]["gate"]), st
    assert not np.allclose(pc.result.estimate.mean, mean_before)
    _same_state(pn.state(), pc.state(), "after reset")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(8000, 12000), every_check=13, S=S)


@pytest.mark.parametrize("name, mode, shipped, ttl, imu", [("lap_30s", "sqrt", False, "trend", False),
                                                           ("lap_30s", "sqrt", True, "trend", False),
                                                           ("lap_30s", "sqrt", False, "trend", True),
                                                           ("fishhook", "sqrt", True, "trend", False),
                                                           ("fishhook", "sqrt", True, "linear", True),
                                                           ("fishhook", "sqrt", True, "auto", True),
                                                           ("fishhook", "sqrt", False, "auto", False),
                                                           ("fishhook", "seed", False, "trend", False),
                                                           ("urban_20s_200hz", "sqrt", False, "trend", True)])
def test_kernel_equals_the_python_path_step_by_step(name, mode, shipped, ttl, imu):
    log = read_log(DATA / f"{name}.csv.gz")
    cfg, dt = _config(log, mode, shipped, imu)
    cfg = dataclasses.replace(cfg, stability=dataclasses.replace(cfg.stability, ttl_model=ttl))
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    assert (pn.backend, pc.backend) == ("numpy", "compiled")
    assert pn.mapping.lever.on == imu
    if ttl == "auto":       # resolved once, the same in both: trend on the shipped calibration, linear bare
        assert pn.monitor.config.ttl_model == pc.monitor.config.ttl_model == ("trend" if shipped else "linear")
    U, Z, A, D, Y, S = _rows(log)
    decisions = _compare(pn, pc, U, Z, A, D, Y, dt, range(log.n_rows), every_check=7, S=S)
    # the drive exercised the decisions compared (gating, outliers, warning levels)
    assert decisions > 100
    if name == "fishhook" and shipped:     # the drive reached the warning levels (calibrated mapping)
        assert pc.monitor.result.entries["critical"] + pc.monitor.result.entries["warning"] >= 1


@pytest.mark.parametrize("imu", [False, True])
def test_kernel_without_wheel_accelerometers_displacements_or_gyro(imu):
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log, shipped=True, imu=imu)
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    U, Z, A, D, Y, S = _rows(log)
    _compare(pn, pc, U, Z, A, D, Y, dt, range(12000), drop_aux=True, every_check=11, S=S)


def test_kernel_with_displacements_but_no_wheel_accelerometers():
    """Without the wheel accelerometers the strut velocity is the displacements' rate low-passed
    (not the complementary filter): the same in both backends, and it moves."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log, shipped=True)
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    U, Z, A, D, Y, S = _rows(log)
    _compare(pn, pc, U, Z, A, D, Y, dt, range(6000), every_check=11, S=S, drop_azu=True)
    assert np.any(np.abs(np.asarray(pn.state()["mapping"]["strut_vel_mps"])) > 1e-3)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")   # the reference path warns on the bad rows
def test_kernel_guards_match_bad_inputs_freeze_and_reset():
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log, shipped=True)
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    U, Z, A, D, Y, S = _rows(log)
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 15000), S=S)
    bad_u = U.copy()
    bad_z = Z.copy()
    bad_z[15003, 2] = math.nan                  # a NaN strut force: skipped
    bad_u[15010, 5] = math.inf                  # an infinite ay: skipped
    bad_z[15020, 0] = 1e308                     # overflow in the innovation: skipped or reset, alike
    bad_d, bad_y = D.copy(), Y.copy()
    bad_d[15030, 1] = math.inf                  # the mapping's filters: started again, alike
    bad_y[15040] = math.inf
    _compare(pn, pc, bad_u, bad_z, A, bad_d, bad_y, dt, range(15000, 15100))
    assert pn.mapping.result.nonfinite == pc.mapping.result.nonfinite >= 2
    assert pc.result.estimate.skipped >= 2
    # the NaN force reached the monitor's second line in both (refused, counted, INVALID), and the
    # monitor judges again afterwards
    assert pc.monitor.result.nonfinite >= 1 and pc.monitor.result.entries["invalid"] >= 1
    # frozen (a stale input): parameters held, the monitor still runs
    for p in (pn, pc):
        p.estimator.freeze(True)
    m_before = pc.result.estimate.mean.copy()
    _compare(pn, pc, U, Z, A, D, Y, dt, range(15100, 15400), S=S)
    np.testing.assert_array_equal(pc.result.estimate.mean, m_before)
    assert pc.result.estimate.flags & 32
    for p in (pn, pc):
        p.estimator.freeze(False)
        p.reset()
    _compare(pn, pc, U, Z, A, D, Y, dt, range(15400, 22000), every_check=5, S=S)


def test_run_rows_is_the_step_loop_for_both_backends():
    log = read_log(DATA / "fishhook.csv.gz")
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    an = analyze(log, cfg, every=5, backend="numpy")
    ac = analyze(log, cfg, every=5, backend="compiled")
    rn, rc = next(iter(an.runs.values())), next(iter(ac.runs.values()))
    assert (rn.backend, rc.backend) == ("numpy", "compiled")
    np.testing.assert_allclose(rc.mean, rn.mean, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rc.std, rn.std, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rc.predicted_N, rn.predicted_N, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(rc.normal_force_N, rn.normal_force_N, rtol=1e-8, atol=1e-6)
    np.testing.assert_array_equal(rc.level, rn.level)
    np.testing.assert_array_equal(rc.traction, rn.traction)
    np.testing.assert_array_equal(rc.excited, rn.excited)
    for k in rn.stability:
        np.testing.assert_allclose(rc.stability[k], rn.stability[k], rtol=1e-6, atol=1e-9)
    assert rc.entries == rn.entries
    sn, sc = an.scores[rn.name], ac.scores[rc.name]
    assert sc["warnings"] == sn["warnings"]
    assert sc["sprung_mass_err_pct"] == pytest.approx(sn["sprung_mass_err_pct"], abs=1e-6)


def test_backend_choice(monkeypatch):
    log = read_log(DATA / "fishhook.csv.gz")
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    assert Pipeline(cfg).backend == "compiled"
    monkeypatch.setenv("RT_BACKEND", "numpy")
    assert Pipeline(cfg).backend == "numpy"
    assert Pipeline(cfg, backend="compiled").backend == "compiled"        # the argument wins
    monkeypatch.setenv("RT_BACKEND", "fortran")
    with pytest.raises(ValueError, match="auto, compiled, numpy"):
        Pipeline(cfg)
    monkeypatch.delenv("RT_BACKEND")
    # without the built extension: auto falls back and says why, compiled refuses
    monkeypatch.setattr(kernel, "UNAVAILABLE", "not built (test)")
    p = Pipeline(cfg)
    assert p.backend == "numpy" and "not built" in p.backend_reason
    with pytest.raises(ValueError, match="not available: not built"):
        Pipeline(cfg, backend="compiled")
    # models other than HFLTM have no compiled form
    monkeypatch.setattr(kernel, "UNAVAILABLE", "")
    from rt.estimation.models import Mltm
    assert kernel.resolve("auto", Mltm()) == ("numpy", "the compiled kernel implements HFLTM only, not Mltm")


def test_kernel_refuses_a_malformed_spec():
    log = read_log(DATA / "fishhook.csv.gz")
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    p = Pipeline(cfg, backend="numpy")
    p.estimator.coef = np.zeros((3, 9))          # wrong size for S x n
    with pytest.raises(ValueError, match="coef"):
        kernel.make_kernel(p)
    with pytest.raises(TypeError, match="az_unsprung"):
        Pipeline(cfg, backend="compiled")._kern.step(None, None, np.zeros(4, dtype=np.float32), None, 0.001,
                                                      True, math.nan, False, math.nan)
    # a setting Python passes that the C step does not read is refused, not ignored
    real = kernel._kernel.Kernel
    try:
        kernel._kernel.Kernel = lambda spec: real({**spec, "new_setting": 1.0})
        with pytest.raises(ValueError, match="a key the C step does not know"):
            Pipeline(cfg, backend="compiled")
    finally:
        kernel._kernel.Kernel = real
    # and one the C step needs but Python no longer gives is named
    try:
        kernel._kernel.Kernel = lambda spec: real({k: v for k, v in spec.items() if k != "tyre_mu"})
        with pytest.raises(KeyError, match="missing tyre_mu"):
            Pipeline(cfg, backend="compiled")
    finally:
        kernel._kernel.Kernel = real


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("inertia", [True, False], ids=["12 parameters", "9 parameters"])
def test_kernel_reaches_every_guard_branch_as_the_python_path_does(inertia):
    """Each guard of the step, reached on purpose, decided alike in C and Python step by step:
    a mean clipped at its bound, a covariance that is not positive definite, the excitation
    test's Cholesky failing, inputs not valid, and the catch-all of a failed gain solve with
    finite state and inputs (C_yy overflowing: reset, then the filter runs on from its prior).
    Only the borderline where the predicted deviations themselves reach overflow (a spread of
    about 1e153 on this drive) is left out: there LAPACK's solve and the C step's Cholesky may
    part ways."""
    import dataclasses

    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    cfg = dataclasses.replace(cfg, estimator=hfltm_config("sqrt", body_inertia=inertia))
    n = cfg.estimator.n_params
    U, Z, A, D, Y, S = _rows(log)
    # 1. bound hit: the corner masses may not pass 420 kg (they head for ~470)
    est = dataclasses.replace(cfg.estimator, upper=(420.0,) * 4 + cfg.estimator.upper[4:])
    c1 = dataclasses.replace(cfg, estimator=est)
    pn, pc = Pipeline(c1, backend="numpy"), Pipeline(c1, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 12000), every_check=13, S=S)
    assert _compare.flags & 16, "BOUND_HIT never reached"
    # 2. not positive definite: the square-root factor collapsed and no random walk to refill it
    est = dataclasses.replace(cfg.estimator, rw_rate=(0.0,) * n)
    c2 = dataclasses.replace(cfg, estimator=est)
    pn, pc = Pipeline(c2, backend="numpy"), Pipeline(c2, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 3000), every_check=7, S=S)
    for p in (pn, pc):
        p.estimator.coef[4:, :] = 0.0            # the factor loses rank: C = Ph Ph^T is singular
    resets = pc.result.estimate.resets
    _compare(pn, pc, U, Z, A, D, Y, dt, range(3000, 3200), S=S)
    assert _compare.flags & 4 and pc.result.estimate.resets > resets, "RESET_NOT_PD never reached"
    # 3. the excitation test's Cholesky fails (a non-finite information matrix): nothing is excited
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 3000), every_check=7, S=S)
    for p in (pn, pc):
        p.estimator._J[0, 1] = p.estimator._J[1, 0] = np.nan
    _compare(pn, pc, U, Z, A, D, Y, dt, range(3000, 3300), S=S)
    assert _compare.no_excitation > 0, "the VIF-failure branch never ran"
    # 4. inputs not valid (a stale input): the level is INVALID in both, the estimates held alike
    _compare(pn, pc, U, Z, A, D, Y, dt, range(3300, 3600), inputs_valid=False, S=S)
    assert pc.result.stability.level == 7 and pn.result.stability.level == 7
    # 5. the catch-all: state and inputs finite (a spread of 1e140 gives deviations near 1e291)
    # but C_yy = Yc Yc^T overflows, so no gain: reset to the prior (RESET_NONFINITE), counted,
    # and the next steps are plain updates again
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    prior = pn.estimator.coef.copy()
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 3000), every_check=11, S=S)
    for p in (pn, pc):
        p.estimator.coef[1:, :] *= 1e140
        assert np.isfinite(p.estimator.coef).all()
    resets, steps = pc.result.estimate.resets, pc.result.estimate.steps
    _compare(pn, pc, U, Z, A, D, Y, dt, range(3000, 3001), S=S)
    for p in (pn, pc):
        e = p.result.estimate
        assert e.flags & 2 and e.resets == resets + 1, "the catch-all reset did not happen"
        assert np.array_equal(p.estimator.coef, prior), "not back at the prior"
    _compare(pn, pc, U, Z, A, D, Y, dt, range(3001, 3500), every_check=7, S=S)
    assert pc.result.estimate.resets == resets + 1 and pc.result.estimate.steps >= steps + 499


def test_the_friction_and_speed_terms_read_this_steps_inputs_in_both_backends():
    """With strut friction (16 parameters), the model's inputs 6..9 are tanh(v / SIGN_VEL_MPS) of
    the strut velocities the mapping's filter gives on the same step (computed before the
    estimator's update, so the update sees them), in both backends; without displacements they
    are 0 (no friction regressor: the terms are not excited and hold).  With the speed's term (17),
    input 10 is the step's speed, 0 when there is none or it is not finite."""
    from rt.estimation import HfltmFriction

    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    U, Z, A, D, Y, S = _rows(log)
    for backend in ("numpy", "compiled"):
        p = Pipeline(cfg, backend=backend)
        assert isinstance(p.model, HfltmFriction) and p.estimator.u.size == 11     # and the speed (u[10])
        for k in range(3000):
            p.step(U[k], Z[k], A[k], D[k], dt, True, float(Y[k]), float(S[k]))
            assert p.estimator.u[10] == S[k]                        # the speed's term reads this step's speed
            if k % 500 == 499:
                v = np.asarray(p.state()["mapping"]["strut_vel_mps"])
                assert np.any(np.abs(v) > 1e-3)
                # (to the last bit or two: C's tanh and numpy's round differently)
                np.testing.assert_allclose(p.estimator.u[6:10], np.tanh(v / HfltmFriction.SIGN_VEL_MPS),
                                           rtol=1e-14, atol=1e-16)
                assert p.result.estimate.excited[12:16].any()       # the struts move: the terms learn
        p.step(U[3000], Z[3000], A[3000], None, dt, True, float(Y[3000]))
        assert not p.estimator.u[6:10].any(), backend
        # no speed, or a non-finite one: no speed term (its regressor 0), in both backends
        assert p.estimator.u[10] == 0.0, backend
        p.step(U[3001], Z[3001], A[3001], D[3001], dt, True, float(Y[3001]), 12.0)
        assert p.estimator.u[10] == 12.0
        p.step(U[3002], Z[3002], A[3002], D[3002], dt, True, float(Y[3002]), math.nan)
        assert p.estimator.u[10] == 0.0, backend


def test_the_drags_load_transfer_is_the_same_in_both_backends_and_moves_front_to_rear():
    """With the drag described (the simulator's Defender: k_aero 0.184 N s^2/m^2), the two backends
    agree step by step on the lap with its speed, and the term is there: against the same steps
    without a speed, every predicted strut force differs by sign_c k v|v|/2 (front less, rear more)
    on the step the speed first enters, when nothing else has yet diverged."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, aero_cda_m2=2.0, aero_pitch_arm_m=0.429))
    k = cfg.vehicle.aero_pitch_k()
    assert k == pytest.approx(0.184, abs=1e-3)
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 6000), every_check=7, S=S)
    assert pc.result.estimate.mean[16] == pytest.approx(k)
    for backend in ("numpy", "compiled"):
        with_v, without = Pipeline(cfg, backend=backend), Pipeline(cfg, backend=backend)
        for j in range(2000):
            with_v.step(U[j], Z[j], A[j], D[j], dt, True, float(Y[j]), None)
            without.step(U[j], Z[j], A[j], D[j], dt, True, float(Y[j]), None)
        v = float(S[2000])
        a = with_v.step(U[2000], Z[2000], A[2000], D[2000], dt, True, float(Y[2000]), v).estimate.predicted.copy()
        b = without.step(U[2000], Z[2000], A[2000], D[2000], dt, True, float(Y[2000]), None).estimate.predicted
        assert v > 5.0
        np.testing.assert_allclose(a - b, np.array([-1, -1, 1, 1]) * k * v * abs(v) / 2, rtol=1e-9), backend


def _when_displacements_enter(cfg_x, cfg_0, backend, rows, dt, j=2000):
    """Two pipelines fed the lap's rows without displacements for j steps (the same history for
    both: without displacements there is no bar push and no friction sign), then row j with them:
    per pipeline the step's predicted strut forces and innovation, its friction-sign inputs and
    the friction estimates the prediction used (copies)."""
    U, Z, A, D, Y, S = rows
    out = []
    for cfg in (cfg_x, cfg_0):
        p = Pipeline(cfg, backend=backend)
        for k in range(j):
            p.step(U[k], Z[k], A[k], None, dt, True, float(Y[k]), float(S[k]))
        f = p.estimator.result.mean[12:16].copy()
        r = p.step(U[j], Z[j], A[j], D[j], dt, True, float(Y[j]), float(S[j])).estimate
        out.append((r.predicted.copy(), r.innovation.copy(), p.estimator.u[6:10].copy(), f))
    return out


def test_the_anti_roll_bars_force_on_the_body_is_added_to_the_struts_in_both_backends():
    """With bars described (the saloon's 26 000 / 11 000 N/m), the two backends agree step by
    step on the lap, and the bar is there: against the same steps without the bars, on the step
    the displacements first enter (nothing has diverged before: without displacements the bars
    push nothing), every predicted strut force is lower by the bar's push on the body,
    rate (D_i - D_partner), and the innovation higher by as much."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    veh = cfg.vehicle
    bars = (("anti_roll_bar_front_Npm", 26000.0), ("anti_roll_bar_rear_Npm", 11000.0))
    cfg_b = dataclasses.replace(cfg, vehicle=dataclasses.replace(veh, chassis=Chassis(veh.chassis.values + bars)))
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg_b, backend="numpy"), Pipeline(cfg_b, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 6000), every_check=7, S=S)
    rate = np.array([26000.0, 26000.0, 11000.0, 11000.0])
    push = rate * (D[2000] - D[2000][[1, 0, 3, 2]])
    assert np.abs(push).min() > 1.0, push                      # the body is rolled: the bars push
    for backend in ("numpy", "compiled"):
        (a, nu_a, _, _), (b, nu_b, _, _) = _when_displacements_enter(cfg_b, cfg, backend, (U, Z, A, D, Y, S), dt)
        np.testing.assert_allclose(b - a, push, rtol=1e-9), (backend, b - a)
        np.testing.assert_allclose(nu_a - nu_b, push, rtol=1e-9), backend


def test_a_beam_axle_with_its_struts_inside_the_wheels_is_the_same_in_both_backends():
    """A van-like description (independent front with a bar, a beam rear with its springs 1.1 m
    apart in the 1.49 m track): the estimator's R takes the warp of that spacing (a warp_std_N
    along the equal-spacing WARP turned to warp_mode(B, 1.1), the same length; a meas_mode in
    another direction kept as given), the strut velocity takes the axle where the strut meets
    it, and the two backends agree step by step."""
    from rt.estimation import WARP, warp_mode
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    veh = cfg.vehicle
    van = (("suspension_rear", "beam"), ("spring_track_rear_m", 1.1), ("anti_roll_bar_front_Npm", 30000.0))
    cfg_v = dataclasses.replace(cfg, vehicle=dataclasses.replace(veh, chassis=Chassis(veh.chassis.values + van)))
    amp = float(np.linalg.norm(cfg.estimator.meas_mode))
    assert amp > 0 and np.allclose(np.array(cfg.estimator.meas_mode) / amp, WARP)
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg_v, backend="numpy"), Pipeline(cfg_v, backend="compiled")
    for p in (pn, pc):
        np.testing.assert_allclose(p.estimator.config.meas_mode, amp * np.array(warp_mode(veh.track_m, 1.1)),
                                   rtol=1e-12)
    assert pn.mapping.unsprung_at_strut[2] == pytest.approx(((1 + 1.1 / veh.track_m) / 2, (1 - 1.1 / veh.track_m) / 2))
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 6000), every_check=7, S=S)
    # equal spacing: WARP as configured; another direction: as given
    assert Pipeline(cfg, backend="numpy").estimator.config.meas_mode == cfg.estimator.meas_mode
    other = (300.0, 300.0, -300.0, -300.0)
    cfg_o = dataclasses.replace(cfg_v, estimator=cfg_v.estimator.replace(meas_mode=other))
    assert Pipeline(cfg_o, backend="numpy").estimator.config.meas_mode == other


def test_the_struts_friction_asymmetry_is_the_same_in_both_backends():
    """[vehicle] strut_friction_asym = 0.3 (the simulator's): the friction's sign is scaled by
    friction_sign_gains in compression and rebound, the two backends agree step by step, and on
    the step the displacements first enter (no sign before: the same history) every predicted
    strut force differs from the symmetric filter's by f_c (s_sym - s_asym)."""
    from rt.estimation import friction_sign_gains
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    cfg_a = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, strut_friction_asym=0.3))
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg_a, backend="numpy"), Pipeline(cfg_a, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 6000), every_check=7, S=S)
    g_in, g_out = friction_sign_gains(0.3)
    for backend in ("numpy", "compiled"):
        (a, _, s_a, f), (b, _, s_s, _) = _when_displacements_enter(cfg_a, cfg, backend, (U, Z, A, D, Y, S), dt)
        assert np.all(s_s != 0.0) and (s_s > 0).any() and (s_s < 0).any(), s_s
        np.testing.assert_allclose(s_a, np.where(s_s > 0, s_s * g_in, s_s * g_out), rtol=1e-12), backend
        np.testing.assert_allclose(b - a, f * (s_a - s_s), rtol=1e-9, atol=1e-9), backend


def test_an_axle_without_a_described_friction_takes_the_estimators_in_both_backends():
    """The uncalibrated mapping's friction: the description's strut_friction_*_N where given;
    on an axle without one, the estimator's friction force f_c s_c in the share a described
    friction would have ((1 + s_tr/B)/2 on a beam axle), the same in both backends, and on the
    lap, the rest of the description right, it brings the normal forces closer to the wheel-force
    truth than no friction at all (FL/FR/RL/RR RMS 114/141/156/172 N without, 78/112/131/141 N
    with the estimate, 66/99/130/137 N with the true friction described)."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    veh = cfg.vehicle
    both = (("suspension_rear", "beam"), ("spring_track_rear_m", 1.2), ("strut_friction_front_N", 138.0),
            ("strut_friction_rear_N", 138.0))
    assert dataclasses.replace(veh, chassis=Chassis(both)).mapping().friction_gain == (0.0,) * 4
    front_only = dataclasses.replace(veh, chassis=Chassis(both[:3])).mapping()
    assert front_only.friction_gain == (0.0, 0.0) + ((1 + 1.2 / veh.track_m) / 2,) * 2     # the rear's, beam
    assert front_only.coef[0][FEATURES.index("friction")] == 138.0                     # the front's described
    # this log's sidecar describes no friction (independent corners): the estimate, all of it
    assert veh.mapping().friction_gain == (1.0,) * 4 == cfg.mapping.friction_gain
    pn, pc = Pipeline(cfg, backend="numpy"), Pipeline(cfg, backend="compiled")
    U, Z, A, D, Y, S = _rows(log)
    _compare(pn, pc, U, Z, A, D, Y, dt, range(log.n_rows), every_check=7, S=S)
    # against the truth, with the rest of the description right: the simulator's own
    # description of the Defender (beam axles, roll centres, ...) without its friction (this
    # log's sidecar predates those keys, and the mapping's 550-900 N error with defaults
    # drowns a friction term of 100 N)
    from rt.tools.sim.vehicle import load_vehicle
    desc = {k: v for k, v in load_vehicle().description().items() if not k.startswith("strut_friction_")}
    veh = vehicle_from_sidecar({**log.sidecar, "vehicle": {**log.sidecar["vehicle"], **desc}})
    cfg = dataclasses.replace(cfg, vehicle=veh, mapping=veh.mapping())
    assert cfg.mapping.friction_gain == ((1 + 1.2 / veh.track_m) / 2,) * 4       # beam axles
    rms, _ = _normal_force_rms(log, cfg, dt)
    assert np.all(rms["estimate"] < rms["none"]), rms
    # and only once that corner's friction has converged: on the 8 s fishhook the struts move
    # only in the last swings, the estimates leave the prior for 220-320 N (138 simulated)
    # without converging, and taking them anyway made the rear normal forces worse than none
    # (RL/RR 167/184 N against 114/150 N)
    # (the tyres' roll off: it couples the wheels, so a converged corner's friction moves the
    # others' forces by a few hundredths of a newton, which this per-wheel check would read)
    fh = read_log(DATA / "fishhook.csv.gz")
    cfg_f, dt_f = _config(fh)
    no_tyre = Chassis(veh.chassis.values + (("tyre_rate_Npm", 0.0),))
    cfg_f = dataclasses.replace(cfg_f, vehicle=dataclasses.replace(cfg_f.vehicle, chassis=no_tyre),
                                mapping=veh.mapping())
    rms, est = _normal_force_rms(fh, cfg_f, dt_f)
    assert not est.converged[12:16].all() and np.ptp(est.mean[12:16]) > 50
    assert np.all(rms["estimate"] <= rms["none"] * (1 + 1e-9)), rms


def _normal_force_rms(log, cfg, dt, first=5000):
    """Per-wheel normal-force RMS against the log's wheel-force truth from row ``first``, with the
    mapping taking the estimator's friction ("estimate", the config's friction_gain) and without
    ("none"); and the estimator's result at the end of the run with the estimate."""
    U, Z, A, D, Y, _ = _rows(log)
    truth = np.column_stack([log.columns[f"true_tire_fz_{x}_N"] for x in C])
    rms, est = {}, None
    for name, gain in (("estimate", cfg.mapping.friction_gain), ("none", (0.0,) * 4)):
        p = Pipeline(dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, friction_gain=gain)))
        err = []
        for k in range(log.n_rows):
            p.step(U[k], Z[k], A[k], D[k], dt, True, float(Y[k]))
            if k >= first:
                err.append(p.result.normal_force_N - truth[k])
        rms[name] = np.sqrt(np.mean(np.square(err), axis=0))
        est = est or p.result.estimate
    return rms, est


def test_a_calibrations_lateral_range_hands_over_to_the_description_in_both_backends():
    """A calibration with its training range recorded (ay_range_mps2): both backends blend its
    coefficients toward the description's beyond the range alike, step by step on the lap, and
    the blend is there: where |ay| passes 1.5x the range the forces are the description's, where
    it stays inside, the calibration's."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    desc = cfg.vehicle.mapping()
    cal = np.asarray(desc.coef) * 1.05
    cal[:, FEATURES.index("const")] += 80.0
    R = 1.5
    mk = lambda **kw: dataclasses.replace(cfg, mapping=dataclasses.replace(desc, coef=tuple(map(tuple, cal)), **kw))
    cfg_r = mk(ay_range_mps2=R, prior_coef=desc.coef)
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg_r, backend="numpy"), Pipeline(cfg_r, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 8000), every_check=7, S=S)
    for backend in ("numpy", "compiled"):
        runs = {}
        for name, c in (("range", cfg_r), ("cal", mk()), ("desc", dataclasses.replace(cfg, mapping=desc))):
            p = Pipeline(c, backend=backend)
            f = []
            for k in range(8000):
                r = p.step(U[k], Z[k], A[k], D[k], dt, True, float(Y[k]), float(S[k]))
                f.append(r.normal_force_N.copy())
            runs[name] = np.array(f)
        ay = np.abs(U[:8000, 5])                  # the lap's IMU is at the CG (no lever arm)
        far, near = ay > 1.6 * R, ay < 0.9 * R
        assert far.sum() > 100 and near.sum() > 100, backend
        np.testing.assert_allclose(runs["range"][far], runs["desc"][far], rtol=1e-9)
        np.testing.assert_allclose(runs["range"][near], runs["cal"][near], rtol=1e-9)
        assert np.abs(runs["cal"][far] - runs["desc"][far]).max() > 50.0


def test_the_vehicles_cg_height_reaches_both_backends():
    """[vehicle] cg_height_m = 0.6 with the trend's time to lift (which starts from 2h / (B g)): the
    backends agree step by step, and SSF is the track over twice that height, not the default's."""
    log = read_log(DATA / "lap_30s.csv.gz")
    cfg, dt = _config(log)
    cfg_h = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, cg_height_m=0.6),
                                stability=dataclasses.replace(cfg.stability, ttl_model="trend"))
    U, Z, A, D, Y, S = _rows(log)
    pn, pc = Pipeline(cfg_h, backend="numpy"), Pipeline(cfg_h, backend="compiled")
    _compare(pn, pc, U, Z, A, D, Y, dt, range(0, 6000), every_check=7, S=S)
    for p in (pn, pc):
        assert p.result.stability.ssf == pytest.approx(cfg.vehicle.track_m / 1.2)
