"""State-space gPC-EKF on the dissertation's demonstration systems [3.4]."""
import numpy as np
import pytest

from rt.estimation.models import SpringMass, SpringMassDamper
from rt.estimation.statespace import StateSpaceConfig, StateSpaceGpcEkf
from rt.estimation.synthetic import band_limited_noise, simulate_msd

DT = 0.01


def test_spring_mass_tracks_a_50_percent_mass_step_table_3_5():
    # Given Table 3.5's settings: PO 3, Q 6, dt 0.01 s, c = 0.005, m1 = 600, m2 = 0,
    # initial-state white noise, R = 0.1, and a measured position with white noise
    n = 12000
    t = np.arange(n) * DT
    force = 200.0 * np.sin(t)                                   # [55]
    mass = np.where(t < 40.0, 100.0, 150.0)                     # 100 -> 150 kg at 40 s
    x = simulate_msd(force, DT, mass, SpringMass().k_Npm)
    z = x + np.random.default_rng(0).normal(0.0, 0.1, n)
    # c1 = 0 in the table, yet its text has information added to the mass each step
    # (with m2 = 0 nothing else could move it): c_add = 0.03 kg per step, our choice.
    cfg = StateSpaceConfig(x0=(0.0, 0.0), prior_mean=(600.0,), prior_std=(0.0,), meas_var=(0.1,),
                           dt_s=DT, po=3, q=6, c_cov=(0.005, 0.0, 0.0), c_add=(0.03,), add_scale=(1.0,),
                           init_noise_std=(1.0, 1.0), lower=(1.0,), seed=0)
    f = StateSpaceGpcEkf(SpringMass(), cfg)
    m_hat = np.empty(n)
    for k in range(n):
        m_hat[k] = f.step(force[k:k + 1], z[k:k + 1]).mean[0]
    # Then the estimate is within 3 % of 150 kg by 80 s, and stays there on average
    assert abs(m_hat[7999] - 150.0) / 150.0 < 0.03
    assert abs(m_hat[8000:].mean() - 150.0) / 150.0 < 0.03
    # and it was on its way down from 600 kg toward the first mass before the step
    assert m_hat[3999] < 350.0


def _smd_run(force, seed=3, n_steps=None):
    m, k, c = 100.0, 400.0, 40.0
    x = simulate_msd(force, DT, m, k, c)
    z = x + np.random.default_rng(seed).normal(0.0, 0.01, force.size)
    cfg = StateSpaceConfig(x0=(0.0, 0.0), prior_mean=(70.0, 550.0, 70.0), prior_std=(10.0, 50.0, 10.0),
                           meas_var=(1e-4,), dt_s=DT, po=1, q=2, c_cov=(1e-4, 0, 0, 0, 0),
                           c_add=(1e-3, 1e-3, 1e-3), init_noise_std=(0.01, 0.01), lower=(1.0, 1.0, 0.0),
                           sg_pairs=((0, 1),))
    f = StateSpaceGpcEkf(SpringMassDamper(), cfg)
    mean = np.empty((force.size, 3))
    std = np.empty((force.size, 3))
    exc = np.empty((force.size, 3), dtype=bool)
    for i in range(force.size):
        r = f.step(force[i:i + 1], z[i:i + 1])
        mean[i], std[i], exc[i] = r.mean, r.std, r.excited
    return np.array([m, k, c]), mean, std, exc


@pytest.fixture(scope="module")
def smd_white():
    n = 20000
    force = band_limited_noise(np.random.default_rng(3), n, DT, 2.0, 200.0)
    return _smd_run(force)


@pytest.fixture(scope="module")
def smd_sine():
    n = 20000
    return _smd_run(200.0 * np.sin(np.arange(n) * DT))


def test_smd_band_limited_white_noise_identifies_all_three(smd_white):
    truth, mean, _, exc = smd_white
    err = np.abs(mean[-1] - truth) / truth
    assert np.all(err < 0.05), err
    assert exc[2000:].mean(axis=0).min() > 0.9


def test_smd_pure_sine_does_not_and_the_filter_says_so(smd_sine, smd_white):
    truth, mean, std, exc = smd_sine
    err = np.abs(mean[-1] - truth) / truth
    # a single frequency gives two numbers (gain, phase) for three parameters
    assert err.max() > 0.05, err
    # mass and stiffness are confounded (k - m w^2): flagged not excited most of the
    # time after 20 s (once the widened distribution lets the filter jump along the
    # confounded direction the flag rises again: measured 61 % low), never with white noise
    low = ~exc[2000:, :2]
    assert low.mean() > 0.5
    assert (~smd_white[3][2000:, :2]).mean() < 0.1
    # the damping (c w, the phase) is still found
    assert err[2] < 0.1
    # and the distribution widens where the data say nothing
    assert std[10000:, 0].max() > 3.0 * std[3000, 0]


def test_savitzky_golay_convergence_residual_falls_as_parameters_converge(smd_white):
    # re-run briefly to read the residual trajectory
    n = 6000
    force = band_limited_noise(np.random.default_rng(3), n, DT, 2.0, 200.0)
    x = simulate_msd(force, DT, 100.0, 400.0, 40.0)
    z = x + np.random.default_rng(3).normal(0.0, 0.01, n)
    cfg = StateSpaceConfig(x0=(0.0, 0.0), prior_mean=(70.0, 550.0, 70.0), prior_std=(10.0, 50.0, 10.0),
                           meas_var=(1e-4,), dt_s=DT, po=1, q=2, c_cov=(1e-4, 0, 0, 0, 0),
                           c_add=(1e-3,) * 3, init_noise_std=(0.01, 0.01), lower=(1.0, 1.0, 0.0),
                           sg_pairs=((0, 1),), sg_tol=0.08, sg_smooth_s=1.0)
    f = StateSpaceGpcEkf(SpringMassDamper(), cfg)
    res = np.empty(n)
    conv = np.empty(n, dtype=bool)
    for i in range(n):
        r = f.step(force[i:i + 1], z[i:i + 1])
        res[i], conv[i] = r.sg_residual, r.converged[0]
    assert np.nanmean(res[200:600]) > 2.0 * np.nanmean(res[-1000:])
    assert conv[-500:].all() and not conv[100:300].all()


def test_statespace_skips_nonfinite_measurements():
    cfg = StateSpaceConfig(x0=(0.0, 0.0), prior_mean=(100.0,), prior_std=(10.0,), meas_var=(0.1,))
    f = StateSpaceGpcEkf(SpringMass(), cfg)
    r = f.step(np.array([1.0]), np.array([np.nan]))
    assert r.skipped == 1 and r.steps == 0
