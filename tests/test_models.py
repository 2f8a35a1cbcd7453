"""Vehicle models: vectorised = scalar, static balance, sign conventions, derived geometry."""
import numpy as np
import pytest

from rt.estimation.models import G_MPS2, Hfltm, Ltm, Mltm, RollPlane, derived_geometry


def _random_case(rng, rows=30):
    P = np.column_stack([rng.uniform(300, 700, (rows, 4)), rng.uniform(-0.5, 1.5, (rows, 5))])
    u = np.concatenate([G_MPS2 + rng.normal(0, 2, 4), rng.normal(0, 4, 2)])
    return P, u


def _three_ways(model, P, u):
    """The model's in-place evaluator, its formula and its scalar loop agree on (P, u); returns the
    evaluator, the input buffer it is bound to (a copy of u) and its output, and the formula's."""
    out = np.empty((P.shape[0], 4))
    Pb, ub = P.copy(), u.copy()
    run = model.bind(Pb, ub, out)
    run()
    ref = model.predict(P, u)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(ref, np.array([model.predict_scalar(p, u) for p in P]), rtol=1e-12, atol=1e-9)
    return run, ub, out, ref


def test_hfltm_in_place_evaluator_equals_formula_and_scalar_loop():
    rng = np.random.default_rng(0)
    model = Hfltm()
    for _ in range(20):
        P, u = _random_case(rng)
        out = np.empty((P.shape[0], 4))
        ub = u.copy()
        model.bind(P, ub, out)()
        ref = model.predict(P, u)
        loop = np.array([model.predict_scalar(p, u) for p in P])
        np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(ref, loop, rtol=1e-12, atol=1e-9)


def test_hfltm_static_balance_sum_of_strut_forces_is_m_g():
    p = np.array([520.0, 480.0, 450.0, 470.0, 0.5, 0.6, 0.5, 0.9, 1.0])
    u = np.array([G_MPS2] * 4 + [0.0, 0.0])
    F = Hfltm().predict(p, u)[0]
    assert F.sum() == pytest.approx(p[:4].sum() * G_MPS2)


def test_hfltm_left_turn_unloads_left_and_acceleration_unloads_front():
    p = np.array([500.0] * 4 + [0.5] * 5)
    static = Hfltm().predict(p, np.array([G_MPS2] * 4 + [0.0, 0.0]))[0]
    left = Hfltm().predict(p, np.array([G_MPS2] * 4 + [0.0, 3.0]))[0] - static
    accel = Hfltm().predict(p, np.array([G_MPS2] * 4 + [2.0, 0.0]))[0] - static
    assert left[0] < 0 < left[1] and left[2] < 0 < left[3]
    assert accel[0] < 0 and accel[1] < 0 and accel[2] > 0 and accel[3] > 0
    # with equal heights a load transfer conserves the total
    assert left.sum() == pytest.approx(0.0, abs=1e-9)
    assert accel.sum() == pytest.approx(0.0, abs=1e-9)


def test_mltm_reduces_to_hfltm_with_shared_heights_and_no_aero_or_angles():
    rng = np.random.default_rng(1)
    P, u = _random_case(rng)
    P[:, 5] = P[:, 4]          # h_rfr = h_rfl
    P[:, 6] = P[:, 4]          # h_rr = h_rfl
    P[:, 8] = P[:, 7]          # h_pr = h_pf
    hf = Hfltm().predict(P, u)
    Pm = np.column_stack([P[:, :4], P[:, 4], P[:, 7], np.zeros(P.shape[0])])
    um = np.concatenate([u, [25.0, 0.0, 0.0]])
    np.testing.assert_allclose(Mltm().predict(Pm, um)[:, :4], hf, rtol=1e-12)
    np.testing.assert_allclose(Mltm().predict(Pm, um)[:, 4], (P[:, :4] * u[:4]).sum(axis=1), rtol=1e-12)


def test_ltm_static_corner_loads_follow_the_cg_position():
    m, a, l, L, B = 1900.0, 1.3, 0.7, 2.79, 1.49
    b, r = L - a, B - l
    F = Ltm(wheelbase_m=L, track_m=B).predict(np.array([m, a, l, 0.5, 0.5, 0.0]),
                                               np.array([G_MPS2, 0, 0, 0, 0, 0]))[0]
    np.testing.assert_allclose(F[:4], m * G_MPS2 / (B * L) * np.array([b * r, b * l, a * r, a * l]))
    assert F[:4].sum() == pytest.approx(F[4])


def test_derived_geometry_inverts_corner_loads():
    # corner masses from a known CG, then [124]-[125] must give it back
    m, a, l, L, B = 1900.0, 1.3, 0.7, 2.79, 1.49
    b, r = L - a, B - l
    corners = m / (B * L) * np.array([b * r, b * l, a * r, a * l])
    g = derived_geometry(corners, L, B)
    assert g["sprung_mass_kg"] == pytest.approx(m)
    assert g["a_m"] == pytest.approx(a)
    assert g["l_m"] == pytest.approx(l)
    assert g["b_m"] == pytest.approx(b) and g["r_m"] == pytest.approx(r)


def test_roll_plane_equations():
    m, jr, jp, h = 3000.0, 650.0, 2200.0, 0.55
    rp = RollPlane()
    u = np.array([100.0, -50.0, 30.0, 20.0, 1.0, 2.0])
    y = rp.predict(np.array([m, jr, jp, h]), u)[0]
    assert y[0] == pytest.approx(100.0 / m)
    assert y[1] == pytest.approx((rp.l_m * 130.0 - rp.r_m * -30.0 + m * h * 2.0) / jr)
    assert y[2] == pytest.approx((-rp.a_m * 50.0 + rp.b_m * 50.0 + m * h * 1.0) / jp)


def test_hfltm_inertia_adds_the_rotational_terms_and_nothing_else():
    """HfltmInertia (issue 17): HFLTM's nine plus q_roll_f q_roll_r q_pitch, each times half the
    difference of a corner's acceleration and its axle partner's (roll) or its side neighbour's
    (pitch); its in-place evaluator and scalar loop are the formula."""
    from rt.estimation.models import HfltmInertia, hfltm_for

    rng = np.random.default_rng(4)
    model = HfltmInertia()
    assert model.params[:9] == Hfltm.params and model.params[9:] == ("q_roll_f", "q_roll_r", "q_pitch")
    for _ in range(10):
        P9, u = _random_case(rng)
        P = np.column_stack([P9, rng.uniform(-300, 300, (P9.shape[0], 3))])
        run, ub, out, ref = _three_ways(model, P, u)
        # the terms written out, corner by corner
        az = u[:4]
        qf, qr, qp = P[:, 9], P[:, 10], P[:, 11]
        want = Hfltm().predict(P9, u) + np.column_stack([
            qf * (az[0] - az[1]) / 2 + qp * (az[0] - az[2]) / 2, qf * (az[1] - az[0]) / 2 + qp * (az[1] - az[3]) / 2,
            qr * (az[2] - az[3]) / 2 + qp * (az[2] - az[0]) / 2, qr * (az[3] - az[2]) / 2 + qp * (az[3] - az[1]) / 2])
        np.testing.assert_allclose(ref, want, rtol=1e-12, atol=1e-9)
        # the evaluator reads the buffers it was bound to
        ub[:] = u[::-1]
        run()
        np.testing.assert_allclose(out, model.predict(P, ub), rtol=1e-12, atol=1e-9)
    # a body in pure heave (every corner alike) sees no inertia term
    P = np.array([[500.0, 480, 450, 470, 0.5, 0.6, 0.5, 0.9, 1.0, 200.0, -150.0, 90.0]])
    u = np.array([G_MPS2 + 1.0] * 4 + [0.3, -0.4])
    np.testing.assert_allclose(model.predict(P, u), Hfltm().predict(P[:, :9], u), rtol=1e-14)
    assert type(hfltm_for(9, 2.8, 1.5)) is Hfltm and type(hfltm_for(12, 2.8, 1.5)) is HfltmInertia
    with pytest.raises(ValueError, match="9 parameters, 12 with body inertia, 16 with .*, or 17"):
        hfltm_for(10, 2.8, 1.5)


def test_hfltm_friction_subtracts_each_corners_friction_times_its_sign_and_nothing_else():
    """HfltmFriction (issue 17): HfltmInertia's twelve plus f_fl..f_rr; the load cell's force is
    the body's less the corner's friction times the smooth sign s_c of its compression velocity
    (inputs 6..9); its in-place evaluator and scalar loop are the formula, and a strut at rest
    (s = 0) sees no friction."""
    from rt.estimation.models import HfltmFriction, HfltmInertia, hfltm_for

    rng = np.random.default_rng(5)
    model = HfltmFriction()
    assert model.params[:12] == HfltmInertia.params and model.params[12:] == ("f_fl", "f_fr", "f_rl", "f_rr")
    assert model.inputs == Hfltm.inputs + ("s_fl", "s_fr", "s_rl", "s_rr")
    for _ in range(10):
        P9, u6 = _random_case(rng)
        P = np.column_stack([P9, rng.uniform(-300, 300, (P9.shape[0], 3)), rng.uniform(0, 300, (P9.shape[0], 4))])
        u = np.concatenate([u6, rng.uniform(-1, 1, 4)])
        run, ub, out, ref = _three_ways(model, P, u)
        want = HfltmInertia().predict(P[:, :12], u6) - P[:, 12:16] * u[6:10]
        np.testing.assert_allclose(ref, want, rtol=1e-12, atol=1e-9)
        ub[6:10] = -u[6:10]                 # the evaluator reads the sign buffer it was bound to
        run()
        np.testing.assert_allclose(out, model.predict(P, ub), rtol=1e-12, atol=1e-9)
    u[6:10] = 0.0
    np.testing.assert_allclose(model.predict(P, u), HfltmInertia().predict(P[:, :12], u[:6]), rtol=1e-14)
    assert type(hfltm_for(16, 2.8, 1.5)) is HfltmFriction


def test_hfltm_aero_moves_load_from_front_to_rear_with_the_speed_squared_and_nothing_else():
    """HfltmAero (issue 17): HfltmFriction's sixteen plus k_aero; each rear corner gains and each
    front corner loses k v|v|/2 (one axle's transfer k v^2, split between its corners), the speed
    being input 10; its in-place evaluator and scalar loop are the formula, it follows the speed
    buffer it was bound to, and at rest (v = 0) it is HfltmFriction."""
    from rt.estimation.models import HfltmAero, HfltmFriction, hfltm_for

    rng = np.random.default_rng(8)
    model = HfltmAero()
    assert model.params[:16] == HfltmFriction.params and model.params[16:] == ("k_aero",)
    assert model.inputs == HfltmFriction.inputs + ("speed",)
    for _ in range(10):
        P9, u6 = _random_case(rng)
        n = P9.shape[0]
        P = np.column_stack([P9, rng.uniform(-300, 300, (n, 3)), rng.uniform(0, 300, (n, 4)), rng.uniform(-1, 1, n)])
        u = np.concatenate([u6, rng.uniform(-1, 1, 4), rng.uniform(-5, 30, 1)])
        run, ub, out, ref = _three_ways(model, P, u)
        v = u[10]
        want = HfltmFriction().predict(P[:, :16], u[:10]) + np.outer(P[:, 16], [-1, -1, 1, 1]) * (v * abs(v) / 2)
        np.testing.assert_allclose(ref, want, rtol=1e-12, atol=1e-9)
        # the front loses what the rear gains: the body's total load does not change
        np.testing.assert_allclose((ref - HfltmFriction().predict(P[:, :16], u[:10])).sum(axis=1), 0.0, atol=1e-9)
        ub[10] = -2.0 * u[10]               # the evaluator reads the speed buffer it was bound to
        run()
        np.testing.assert_allclose(out, model.predict(P, ub), rtol=1e-12, atol=1e-9)
    u[10] = 0.0
    np.testing.assert_allclose(model.predict(P, u), HfltmFriction().predict(P[:, :16], u[:10]), rtol=1e-14)
    assert type(hfltm_for(17, 2.8, 1.5)) is HfltmAero


@pytest.mark.parametrize("s_f, s_r", [(1.2, 1.2), (1.72, 1.10), (1.49, 1.2), (1.0, 1.6)])
def test_the_warp_mode_neither_lifts_rolls_nor_pitches_the_body(s_f, s_r):
    """Strut forces along warp_mode(s_f, s_r), the struts at (+-s_f/2, a) and (+-s_r/2, -b): no net
    force, roll moment or pitch moment, unit length; with equal spacings the fixed WARP."""
    from rt.estimation.models import WARP, warp_mode
    w = np.array(warp_mode(s_f, s_r))
    y = np.array([s_f / 2, -s_f / 2, s_r / 2, -s_r / 2])           # ISO: left +
    x = np.array([1.3, 1.3, -1.5, -1.5])
    assert np.linalg.norm(w) == pytest.approx(1.0)
    assert abs(w.sum()) < 1e-12 and abs(w @ y) < 1e-12 and abs(w @ x) < 1e-12
    assert w[0] > 0 and w[3] > 0                                   # front left and rear right up
    if s_f == s_r:
        np.testing.assert_allclose(w, WARP, atol=1e-15)
    else:                                                          # not the equal-spacing pattern: it rolls
        assert abs(np.array(WARP) @ y) > 1e-3


@pytest.mark.parametrize("n", [9, 12, 16, 17])
def test_az_gain_is_the_strut_forces_derivative_in_the_corner_accelerations(n):
    """az_gain (how the accelerometers' noise reaches the predicted strut forces, for R) equals
    the finite-difference derivative of predict in az_fl..az_rr, for every HFLTM of the family."""
    from rt.estimation.models import hfltm_for
    model = hfltm_for(n, 2.79, 1.49)
    rng = np.random.default_rng(n)
    p = np.concatenate([rng.uniform(300, 600, 4), rng.uniform(-1, 1.5, 5), rng.uniform(-300, 300, 3),
                        rng.uniform(0, 200, 4), [0.2]])[:n]
    u = np.concatenate([G_MPS2 + rng.normal(0, 2, 4), rng.normal(0, 3, 2), rng.uniform(-1, 1, 4), [20.0]])
    u = u[:len(model.inputs)]
    G = model.az_gain(p, u, np.zeros((4, 4)))
    h = 1e-4
    for j in range(4):
        up, um = u.copy(), u.copy()
        up[j] += h
        um[j] -= h
        fd = (model.predict(p, up)[0] - model.predict(p, um)[0]) / (2 * h)
        np.testing.assert_allclose(G[:, j], fd, rtol=1e-6, atol=1e-6)
    assert np.all(np.diag(G) > 100)                  # the corner masses dominate


@pytest.mark.parametrize("asym", [0.0, 0.3, 1.0])
def test_the_friction_signs_gains_keep_the_mean_friction_and_the_asymmetry(asym):
    """friction_sign_gains: compression over rebound is 1 + asym, their mean 1 (the friction
    parameter is the mean of the two, what the simulator reports as the truth)."""
    from rt.estimation.models import friction_sign_gains
    g_in, g_out = friction_sign_gains(asym)
    assert g_in / g_out == pytest.approx(1.0 + asym) and (g_in + g_out) / 2 == pytest.approx(1.0)
    if asym == 0.0:
        assert (g_in, g_out) == (1.0, 1.0)
