"""RLS baseline [80]-[85] and the roll-plane comparison of Tables 3.8-3.10."""
import numpy as np
import pytest

from rt.estimation import GpcEkfConfig, Hfltm, RegressionGpcEkf, RollPlane
from rt.estimation.rls import HfltmRls, Rls
from rt.estimation.synthetic import TRUE_HFLTM, hfltm_drive


@pytest.mark.parametrize("lam", [1.0, 0.99])
def test_rls_equals_the_weighted_batch_least_squares_solution(lam):
    rng = np.random.default_rng(0)
    n, m, steps = 4, 2, 300
    theta0 = rng.normal(size=n)
    p0 = 50.0
    rls = Rls(n, m, lam=lam, theta0=theta0, p0=p0)
    phis = rng.normal(size=(steps, m, n))
    ys = phis @ np.array([1.0, -2.0, 0.5, 3.0]) + rng.normal(0, 0.1, (steps, m))
    for k in range(steps):
        rls.update(phis[k], ys[k])
    # batch: minimise lam^N |theta - theta0|^2 / p0 + sum_k lam^(N-1-k) |y_k - Phi_k theta|^2
    w = lam ** (steps - 1 - np.arange(steps))
    A = lam ** steps * np.eye(n) / p0 + np.einsum("k,kmi,kmj->ij", w, phis, phis)
    b = lam ** steps * theta0 / p0 + np.einsum("k,kmi,km->i", w, phis, ys)
    np.testing.assert_allclose(rls.theta, np.linalg.solve(A, b), rtol=1e-8)
    np.testing.assert_allclose(rls.P, np.linalg.inv(A), rtol=1e-6, atol=1e-12)


def test_rls_skips_nonfinite_samples():
    rls = Rls(2, 1)
    rls.update(np.array([[1.0, np.nan]]), np.array([1.0]))
    assert rls.skipped == 1 and rls.updates == 0


def test_hfltm_rls_recovers_the_parameters_on_synthetic_data():
    d = hfltm_drive(seed=1, duration_s=20.0)
    est = HfltmRls(lam=0.9999)
    for k in range(d.u.shape[0]):
        p = est.step(d.u[k], d.z[k])
    assert abs(p[:4].sum() - TRUE_HFLTM[:4].sum()) / TRUE_HFLTM[:4].sum() < 0.01
    np.testing.assert_allclose(p[4:], TRUE_HFLTM[4:], atol=0.05)


def _roll_plane_data(seed=7, T=300.0, dt=0.01):
    n = int(T / dt)
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    U = np.zeros((n, 6))
    # "a set of sine waves at various frequencies and amplitudes" [3.9]
    for c in range(4):
        for _ in range(3):
            U[:, c] += rng.uniform(300, 900) * np.sin(2 * np.pi * rng.uniform(0.1, 2.0) * t + rng.uniform(0, 6.28))
    for c in (4, 5):
        for _ in range(3):
            U[:, c] += rng.uniform(0.5, 1.5) * np.sin(2 * np.pi * rng.uniform(0.05, 1.0) * t + rng.uniform(0, 6.28))
    truth = np.array([3000.0, 650.0, 2200.0, 0.55])
    model = RollPlane()
    Y = np.array([model.predict(truth, U[i])[0] for i in range(n)])
    # 0.2-variance white noise on the synthetic acceleration sensors (Table 3.10)
    Yn = Y + rng.normal(0.0, np.sqrt(0.2), Y.shape)
    return U, Yn, truth


def test_roll_plane_gpc_ekf_beats_rls_on_cg_height_with_noise(record_property):
    U, Y, truth = _roll_plane_data()
    dt = 0.01
    model = RollPlane()
    # Table 3.10: PO 2, Q 4, dt 0.01, c = 1/10000 (m, J) and 1/20000 (h), R = 0.1; prior [77]
    cfg = GpcEkfConfig(prior_mean=(2850.0, 600.0, 2000.0, 0.4), prior_std=(200.0, 100.0, 400.0, 0.2),
                       meas_var=(0.1,) * 3, po=2, q=4, dt_s=dt, c_add=(1e-4, 1e-4, 1e-4, 5e-5),
                       excite_inv_vif_min=0.0, excite_decim=1, excite_every=10,
                       lower=(100.0, 10.0, 10.0, 0.0), upper=(1e5, 1e5, 1e5, 5.0))
    f = RegressionGpcEkf(model, cfg)
    # RLS [84]-[85], lambda = 0.999 (Table 3.9): theta = [1/m, 1/J_roll, 1/J_pitch, mh/J_roll, mh/J_pitch]
    rls = Rls(5, 3, 0.999, theta0=[1 / 2850, 1 / 600, 1 / 2000, 2850 * 0.4 / 600, 2850 * 0.4 / 2000],
              p0=[1e-8, 1e-4, 1e-6, 10.0, 1.0])
    a, b, l, r = model.a_m, model.b_m, model.l_m, model.r_m
    h_gpc = np.empty(U.shape[0])
    h_rls = np.empty(U.shape[0])
    phi = np.zeros((3, 5))
    for i in range(U.shape[0]):
        h_gpc[i] = f.step(U[i], Y[i]).mean[3]
        fl, fr, rl, rr, ax, ay = U[i]
        phi[0, 0] = fl + fr + rl + rr
        phi[1, 1], phi[1, 3] = l * (fl + rl) - r * (fr + rr), ay
        phi[2, 2], phi[2, 4] = -a * (fl + fr) + b * (rl + rr), ax
        th = rls.update(phi, Y[i])
        h_rls[i] = th[3] / th[1] * th[0]                 # h = (mh/J)/(1/J) * (1/m)
    k = U.shape[0] // 2
    e_gpc = np.sqrt(np.mean((h_gpc[k:] - truth[3]) ** 2))
    e_rls = np.sqrt(np.mean((h_rls[k:] - truth[3]) ** 2))
    record_property("h_rms_gpc_m", e_gpc)
    record_property("h_rms_rls_m", e_rls)
    print(f"CG height RMS error, second half: gPC-EKF {e_gpc:.4f} m, RLS {e_rls:.4f} m")
    assert e_gpc < e_rls
    assert e_gpc < 0.02
