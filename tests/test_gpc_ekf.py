"""Regression gPC-EKF on the HFLTM: accuracy, the collapse test, equivalences, guards, gating."""
import math
import tracemalloc

import numpy as np
import pytest

from rt.estimation import EstimatorFlag, GpcEkfConfig, Hfltm, RegressionGpcEkf, hfltm_config
from rt.estimation.synthetic import TRUE_HFLTM, concat, hfltm_drive


def run(filt, drive):
    hist = np.empty((drive.u.shape[0], filt.n))
    for k in range(drive.u.shape[0]):
        hist[k] = filt.step(drive.u[k], drive.z[k]).mean
    return hist


@pytest.fixture(scope="module")
def drive20():
    # band-limited ax, ay; road-excited az; 30 N strut noise; seeded
    return hfltm_drive(seed=1, duration_s=20.0)


@pytest.mark.parametrize("mode", ["sqrt", "seed"])
def test_hfltm_masses_from_synthetic_load_transfer(drive20, mode, record_property):
    # Given synthetic HFLTM data from known parameters and the default tuning
    f = RegressionGpcEkf(Hfltm(), hfltm_config(mode))
    # When the filter runs for 10 s
    hist = run(f, drive20)
    at10 = hist[9999]
    m_err = abs(at10[:4].sum() - TRUE_HFLTM[:4].sum()) / TRUE_HFLTM[:4].sum()
    corner_err = np.abs(at10[:4] - TRUE_HFLTM[:4]) / TRUE_HFLTM[:4]
    record_property("sprung_mass_err_pct", 100 * m_err)
    record_property("corner_err_pct_max", 100 * corner_err.max())
    print(f"{mode}: sprung mass error {100 * m_err:.2f} %, worst corner {100 * corner_err.max():.2f} %")
    if mode == "sqrt":
        # Then (our update) sprung mass within 1 % and every corner within 2 % after 10 s
        assert m_err < 0.01
        assert np.all(corner_err < 0.02)
        # and the heights within 0.05 m
        assert np.all(np.abs(at10[4:] - TRUE_HFLTM[4:]) < 0.05)
    else:
        # The dissertation's update at Table 8.1 rates collapses (the "paradox" [39]-[42]):
        # within seconds the mass spread is far below the error, and the estimate only
        # creeps (measured: 4 % sprung-mass error at 10 s, 12 % worst corner), which is
        # what the sqrt mode exists to fix.
        std_end = f.result.std[:4]                     # at 20 s
        assert np.all(std_end < 1.0)
        assert np.all(np.abs(at10[:4] - TRUE_HFLTM[:4]) > 5.0 * std_end)
        assert m_err < 0.10
    assert f.result.resets == 0


def _payload_drive(straight_s):
    p1 = TRUE_HFLTM.copy()
    p1[:4] += [25.0, 25.0, 50.0, 50.0]                       # +150 kg, mostly rear
    warm = hfltm_drive(seed=1, duration_s=20.0)
    straight = hfltm_drive(seed=2, duration_s=straight_s, ay_std_mps2=0, ax_std_mps2=0)
    after = hfltm_drive(seed=3, duration_s=30.0, params=p1, ay_std_mps2=0, ax_std_mps2=0)
    return concat(warm, straight, after), int(round((20.0 + straight_s) / 0.001)), p1[:4].sum()


@pytest.fixture(scope="module")
def payload_drive():
    return _payload_drive(600.0)


@pytest.mark.parametrize("mode", ["sqrt", "seed"])
def test_collapse_payload_step_after_600_s_straight(payload_drive, mode, record_property):
    # Given 600 s of straight driving (the distribution has had time to collapse)
    drive, k_step, m_after = payload_drive
    f = RegressionGpcEkf(Hfltm(), hfltm_config(mode))
    m = np.empty(drive.u.shape[0])
    for k in range(drive.u.shape[0]):
        m[k] = f.step(drive.u[k], drive.z[k]).mean[:4].sum()
    # When 150 kg are added
    err = np.abs(m[k_step:] - m_after) / m_after
    outside = np.nonzero(err > 0.01)[0]
    recover_s = 0.0 if outside.size == 0 else (outside[-1] + 1) * 0.001
    record_property("recover_s", recover_s)
    print(f"{mode}: back within 1 % after {recover_s:.2f} s")
    # Then the estimate is back within 1 % and stays there
    if mode == "sqrt":
        assert recover_s <= 5.0
    else:
        # the dissertation's update recovers, more slowly (measured ~13 s)
        assert recover_s <= 30.0
    assert err[-1] < 0.01


class _LinearModel:
    """y = Phi(u) p with Phi = reshape(u): a model the gPC projection represents exactly."""

    params = ("p0", "p1", "p2")
    inputs = tuple(f"u{i}" for i in range(6))
    outputs = ("y0", "y1")

    def predict(self, P, u):
        return np.atleast_2d(P) @ u.reshape(2, 3).T

    def bind(self, P, u, out):
        def run_():
            np.dot(P, u.reshape(2, 3).T, out=out)
        return run_


@pytest.mark.parametrize("mode_vec", [(), (0.8, -0.6)])
def test_sqrt_mode_equals_the_exact_linear_kalman_filter(mode_vec):
    # Given a linear-in-parameters model, the sqrt update must be Bayes exactly; with meas_mode,
    # for the full R = diag(meas_var) + v v^T (the HFLTM's warp mode)
    rng = np.random.default_rng(4)
    cfg = GpcEkfConfig(prior_mean=(1.0, -2.0, 0.5), prior_std=(2.0, 1.0, 0.5), meas_var=(0.3, 0.2),
                       mode="sqrt", rw_rate=(0.01, 0.02, 0.0), dt_s=0.01, excite_inv_vif_min=0.0,
                       meas_mode=mode_vec)
    f = RegressionGpcEkf(_LinearModel(), cfg)
    f._gate.fill(1.0)
    f._gates_open = True                          # compare the update itself, ungated
    x = np.array(cfg.prior_mean)
    P = np.diag(np.square(cfg.prior_std))
    R = np.diag(cfg.meas_var) + (np.outer(mode_vec, mode_vec) if mode_vec else 0.0)
    Q = np.diag(cfg.rw_rate) * cfg.dt_s
    p_true = np.array([0.3, -1.0, 1.2])
    for _ in range(200):
        u = rng.normal(size=6)
        H = u.reshape(2, 3)
        z = H @ p_true + rng.normal(0, 0.4, 2)
        f.step(u, z)
        f._gate.fill(1.0)
        f._gates_open = True
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        P = P - K @ S @ K.T + Q
    hi = f.coef[1:]
    np.testing.assert_allclose(f.result.mean, x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hi.T @ hi, P, rtol=1e-8, atol=1e-14)


def test_seed_mode_shrinks_the_covariance_faster_than_bayes():
    rng = np.random.default_rng(5)
    common = dict(prior_mean=(1.0, -2.0, 0.5), prior_std=(2.0, 1.0, 0.5), meas_var=(0.3, 0.2),
                  excite_inv_vif_min=0.0)
    seed = RegressionGpcEkf(_LinearModel(), GpcEkfConfig(mode="seed", **common))
    exact = RegressionGpcEkf(_LinearModel(), GpcEkfConfig(mode="sqrt", **common))
    for f in (seed, exact):
        f._gate.fill(1.0)
        f._gates_open = True
    for _ in range(50):
        u = rng.normal(size=6)
        z = rng.normal(size=2)
        for f in (seed, exact):
            f.step(u, z)
            f._gate.fill(1.0)
            f._gates_open = True
    # the missing K R K^T term: every variance smaller than Bayes
    assert np.all(seed.result.std < exact.result.std)


def test_po0_reduces_to_the_model_at_the_prior_mean():
    cfg = hfltm_config("seed", po=0, q=1)
    f = RegressionGpcEkf(Hfltm(), cfg)
    d = hfltm_drive(seed=6, duration_s=0.2)
    for k in range(d.u.shape[0]):
        r = f.step(d.u[k], d.z[k])
        np.testing.assert_allclose(r.predicted, Hfltm().predict(np.array(cfg.prior_mean), d.u[k])[0])
    # zero covariance: the plain filter with parameters at their means does not move them
    np.testing.assert_array_equal(r.mean, cfg.prior_mean)
    assert np.all(r.std == 0)


def test_nonfinite_inputs_are_skipped_and_counted(drive20):
    f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    for k in range(500):
        f.step(drive20.u[k], drive20.z[k])
    before = f.result.mean.copy()
    u = drive20.u[500].copy()
    u[2] = np.nan
    z = drive20.z[500].copy()
    r = f.step(u, z)
    assert r.skipped == 1 and r.flags & EstimatorFlag.SKIPPED_NONFINITE_INPUT
    np.testing.assert_array_equal(r.mean, before)
    z[1] = np.inf
    r = f.step(drive20.u[501], z)
    assert r.skipped == 2
    np.testing.assert_array_equal(r.mean, before)
    # and the next good sample updates again
    r = f.step(drive20.u[502], drive20.z[502])
    assert not r.flags & EstimatorFlag.SKIPPED_NONFINITE_INPUT and r.steps == 501


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # 1e300 inputs overflow on purpose
def test_nonfinite_state_resets_to_prior_and_is_counted(drive20):
    cfg = hfltm_config("sqrt")
    f = RegressionGpcEkf(Hfltm(), cfg)
    for k in range(100):
        f.step(drive20.u[k], drive20.z[k])
    f.coef[1, 3] = np.nan                         # corrupt the internal state
    r = f.step(drive20.u[100], drive20.z[100])
    assert r.resets == 1
    assert r.flags & (EstimatorFlag.RESET_NOT_PD | EstimatorFlag.RESET_NONFINITE)
    np.testing.assert_array_equal(r.mean, cfg.prior_mean)
    # absurd but finite inputs never raise: the step is skipped and counted, the state untouched
    before, skipped, resets = r.mean.copy(), r.skipped, r.resets
    r = f.step(np.full(6, 1e300), np.full(4, -1e300))
    assert r.skipped == skipped + 1 and r.resets == resets
    np.testing.assert_array_equal(r.mean, before)
    r = f.step(drive20.u[101], drive20.z[101])
    assert np.all(np.isfinite(r.mean))


def test_nis_is_consistent_in_sqrt_mode_when_r_is_the_true_noise(drive20):
    # R = 30^2, the drive's noise; its accelerometers are exact (no input noise in R)
    f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt", accel_noise_mps2=0.0))
    nis = np.empty(drive20.u.shape[0])
    for k in range(drive20.u.shape[0]):
        nis[k] = f.step(drive20.u[k], drive20.z[k]).nis
    # chi-square with 4 degrees of freedom: mean 4
    assert 3.5 < nis[10000:].mean() < 4.6


def test_steady_cornering_is_not_excitation_but_varying_ay_is():
    # Given a steady 3 m/s^2 left turn on a smooth road, the corner masses and roll
    # heights enter as constants the data cannot tell apart: the masses (slow) must
    # hold, the heights (fast) take the residual
    steady = hfltm_drive(seed=7, duration_s=4.0, ax_std_mps2=0.0, ay_std_mps2=0.0, road_std_mps2=0.02)
    steady.u[:, 5] = 3.0
    from rt.estimation.synthetic import hfltm_forces_series
    steady.z = hfltm_forces_series(Hfltm(), steady.truth, steady.u) + \
        np.random.default_rng(8).normal(0, 30, steady.z.shape)
    f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    for k in range(steady.u.shape[0]):
        r = f.step(steady.u[k], steady.z[k])
    assert not r.excited[:4].any() and r.excited[4] and r.excited[5]
    assert r.flags & EstimatorFlag.GATED
    np.testing.assert_allclose(r.mean[:4], f.config.prior_mean[:4], atol=1e-9)
    # Given the same with ay varying, the roll heights become excited
    varied = hfltm_drive(seed=9, duration_s=4.0)
    g = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    for k in range(varied.u.shape[0]):
        r = g.step(varied.u[k], varied.z[k])
    assert r.excited.all()
    # and on a straight road the roll heights are gated by magnitude while masses learn
    straight = hfltm_drive(seed=10, duration_s=4.0, ax_std_mps2=0.0, ay_std_mps2=0.0)
    h = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    for k in range(straight.u.shape[0]):
        r = h.step(straight.u[k], straight.z[k])
    assert r.excited[:4].all() and not r.excited[4:].any()
    np.testing.assert_allclose(r.mean[4:], hfltm_config("sqrt").prior_mean[4:], atol=1e-12)


def test_converged_flags_rise_after_convergence(drive20):
    f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    assert not f.result.converged.any()
    run(f, drive20)
    assert f.result.converged.all()


def test_a_parameter_is_converged_one_window_after_its_mean_has_settled(drive20):
    """The rule (GpcEkfConfig.conv_window_s, conv_drift, conv_std): at each convergence test
    (every excite_every steps) a parameter is converged when its spread is within conv_std and
    its mean has stayed within conv_drift of its value now at every test of the last
    conv_window_s.  On this drive the masses settle 1.7-2.9 s in and are converged 2.4-2.7 s
    in; the EMA of the mean used before remembered the first jump from the prior,
    e^(-t / 1 s), and called three of them converged only at 4.8-5.3 s."""
    from rt.estimation.gpc_ekf import CONVERGENCE_PHASE

    cfg = hfltm_config("sqrt")
    f = RegressionGpcEkf(Hfltm(), cfg)
    T, n = drive20.u.shape[0], f.n
    M, S, C = np.empty((T, n)), np.empty((T, n)), np.zeros((T, n), dtype=bool)
    for k in range(T):
        r = f.step(drive20.u[k], drive20.z[k])
        M[k], S[k], C[k] = r.mean, r.std, r.converged
    assert r.resets == 0
    every = cfg.excite_every
    rows = round(cfg.conv_window_s / (cfg.dt_s * every))          # tests in the window before this one
    drift, spread = np.asarray(cfg.conv_drift), np.asarray(cfg.conv_std)
    tests = [k for k in range(T) if (k + 1) % every == CONVERGENCE_PHASE]
    for k in tests:
        past = [k - j * every for j in range(rows + 1)]
        if past[-1] < CONVERGENCE_PHASE - 1:                       # the window reaches back before the start
            expected = np.zeros(n, dtype=bool)
        else:
            expected = (np.abs(M[past] - M[k]) <= drift).all(axis=0) & (S[k] <= spread)
        np.testing.assert_array_equal(C[k], expected, err_msg=f"step {k + 1}")
    for i in range(4):                                              # the masses
        moved = np.nonzero(np.abs(M[:, i] - M[-1, i]) > drift[i])[0]
        settled_s = (moved[-1] + 1) * cfg.dt_s if moved.size else 0.0
        first_s = (np.argmax(C[:, i]) + 1) * cfg.dt_s
        assert C[-1, i] and first_s <= settled_s + cfg.conv_window_s + every * cfg.dt_s, (i, settled_s, first_s)


def test_freeze_holds_parameters():
    d = hfltm_drive(seed=11, duration_s=1.0)
    f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt"))
    run(f, d)
    before = f.result.mean.copy()
    f.freeze(True)
    d2 = hfltm_drive(seed=12, duration_s=0.5, params=TRUE_HFLTM * 1.2)
    run(f, d2)
    assert f.result.flags & EstimatorFlag.FROZEN
    np.testing.assert_array_equal(f.result.mean, before)


@pytest.mark.parametrize("bad,match", [
    (dict(prior_std=(1.0, 2.0)), "prior_std"),
    (dict(meas_var=(10.0, -1.0, 10.0, 10.0)), "meas_var"),
    (dict(mode="fast"), "mode"),
    (dict(lower=(450.0,) * 4 + (-2.0,) * 5), "prior_mean"),
    (dict(lower=(6000.0,) * 9), "lower < upper"),
    (dict(excite_every=15), "excite_every"),
])
def test_config_errors_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        hfltm_config("sqrt").replace(**bad)


def test_sqrt_mode_requires_po1():
    with pytest.raises(ValueError, match="po = 1"):
        hfltm_config("sqrt", po=2)


@pytest.mark.parametrize("mode", ["seed", "sqrt"])
def test_steady_state_step_allocates_nothing(drive20, mode):
    f = RegressionGpcEkf(Hfltm(), hfltm_config(mode))
    u, z = drive20.u[:11000].copy(), drive20.z[:11000].copy()
    rows_u = [u[k] for k in range(11000)]          # views made before measuring
    rows_z = [z[k] for k in range(11000)]
    for k in range(1000):
        f.step(rows_u[k], rows_z[k])
    tracemalloc.start()
    start, _ = tracemalloc.get_traced_memory()
    for k in range(1000, 11000):
        f.step(rows_u[k], rows_z[k])
    end, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # nothing retained over 10 000 steps (a few hundred bytes are tracemalloc's own frames)
    assert end - start < 1024, f"{(end - start) / 10000:.2f} bytes/step retained"


def test_the_accelerometers_noise_in_r_keeps_the_nis_consistent(drive20):
    """The strut forces come from the true accelerations, the filter reads them with 0.1 m/s^2 of
    white noise (about 45 N through a 450 kg corner mass, more than the struts' 30 N): with
    accel_noise_mps2 = 0.1 its NIS averages chi^2_4's 4, without it the innovations are larger
    than the filter says and it averages over 5.5."""
    rng = np.random.default_rng(7)
    u = drive20.u.copy()
    u[:, 0:4] += rng.normal(0.0, 0.1, (u.shape[0], 4))
    mean_nis = {}
    for sigma in (0.1, 0.0):
        f = RegressionGpcEkf(Hfltm(), hfltm_config("sqrt", accel_noise_mps2=sigma))
        nis = np.array([f.step(u[k], drive20.z[k]).nis for k in range(u.shape[0])])
        mean_nis[sigma] = nis[10000:].mean()
    assert 3.5 < mean_nis[0.1] < 4.6 and mean_nis[0.0] > 5.5, mean_nis


def test_sqrt_mode_with_the_accelerometers_noise_is_the_kalman_filter_with_r_eff():
    """One step from the prior with accel_noise_mps2 = s is the same step with R replaced by
    R + s^2 G G^T (G = the model's az_gain at the prior mean): mean and covariance to 1e-9."""
    model = Hfltm()
    cfg = hfltm_config("sqrt", accel_noise_mps2=0.2, nis_gate=math.inf)
    f = RegressionGpcEkf(model, cfg)
    g = RegressionGpcEkf(model, cfg.replace(accel_noise_mps2=0.0))
    u = np.array([9.9, 9.7, 9.8, 9.6, 1.2, 2.5])
    z = np.array([4100.0, 3800.0, 3900.0, 3700.0])
    plain = RegressionGpcEkf(model, cfg.replace(accel_noise_mps2=0.0))
    G = model.az_gain(np.asarray(cfg.prior_mean), u, np.zeros((4, 4)))
    R_eff = np.diag(cfg.meas_var) + 0.2 ** 2 * G @ G.T
    g._R = R_eff                                      # the plain filter, told R_eff
    g._DsqrtR = np.linalg.cholesky(R_eff).T          # M^T M = R_eff: its Joseph rows
    for filt in (f, g, plain):
        filt._gate.fill(1.0)
        filt._gates_open = True
        filt.step(u, z)
    np.testing.assert_allclose(f.result.mean, g.result.mean, rtol=1e-9)
    np.testing.assert_allclose(f.coef[1:].T @ f.coef[1:], g.coef[1:].T @ g.coef[1:], rtol=1e-9, atol=1e-9)
    assert f.result.nis == pytest.approx(g.result.nis, rel=1e-9)
    assert np.abs(f.result.mean - plain.result.mean).max() > 1e-3     # and the noise does something
