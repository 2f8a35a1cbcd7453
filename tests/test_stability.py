"""Stability: mapping signs and equivalence, static loads, indices, the warning state machine."""
import dataclasses
import math
import pathlib

import numpy as np
import pytest

from rt.estimation.models import G_MPS2
from rt.stability.mapping import (CAL_BLEND_SPAN, FEATURES, Chassis, ImuLever, MappingConfig, NormalForceMapping,
                                  acc_at_cg, body_roll_rad, calibration_weight, features, static_loads,
                                  tyre_roll_rad)
from rt.stability.warnings import DEFAULT_CG_HEIGHT_M, Level, StabilityConfig, StabilityMonitor, trend_time_to_lift

DATA = pathlib.Path(__file__).parent / "data"

L, B, MU = 2.794, 1.486, (125.0, 125.0, 125.0, 125.0)


def test_dissertation_mapping_signs():
    m = NormalForceMapping(MappingConfig.dissertation(MU), L, B, MU)
    sf = np.array([4700.0, 4700.0, 4500.0, 4500.0])
    g = np.full(4, G_MPS2)
    base = m.map(sf, g, None, 0.0, 0.0, 1900.0, 1.35, 0.74).copy()
    # at rest: strut force plus the unsprung weight
    np.testing.assert_allclose(base, sf + np.array(MU) * G_MPS2)
    left = m.map(sf, g, None, 0.0, 3.0, 1900.0, 1.35, 0.74) - base
    assert left[0] < 0 < left[1] and left[2] < 0 < left[3]          # ay > 0 unloads the left wheels
    accel = m.map(sf, g, None, 2.0, 0.0, 1900.0, 1.35, 0.74) - base
    assert accel[0] < 0 and accel[1] < 0 and accel[2] > 0 and accel[3] > 0
    # [147]: the front-left roll share is b / (L B) h_rc m_s ay (the sprung mass: the
    # unsprung masses' own lateral force is the unsprung_lat feature)
    b = L - 1.35
    assert left[0] == pytest.approx(-b / (L * B) * 0.57 * 1900 * 3.0)


def test_fast_map_equals_feature_product():
    rng = np.random.default_rng(0)
    coef = rng.normal(size=(4, len(FEATURES)))
    cfg = MappingConfig(coef=tuple(map(tuple, coef)))
    m = NormalForceMapping(cfg, L, B, MU)
    phi = np.zeros((4, len(FEATURES)))
    for _ in range(20):
        sf, azu, d = rng.normal(5000, 500, 4), rng.normal(9.8, 1, 4), rng.normal(0, 0.02, 4)
        ax, ay, r = rng.normal(0, 2), rng.normal(0, 3), rng.normal(0, 0.3)
        got = m.map(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, 0.001, r).copy()
        features(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, L, B, cfg.h_s_m, phi, m._vel, m._racc, MU)
        np.testing.assert_allclose(got, (phi * coef).sum(axis=1), rtol=1e-12)


def _rigid_body_readings(rng, a_m, l_m, lever):
    """A rigid body turning about z at yaw rate r with angular acceleration alpha: what an IMU
    at the lever's position and the four strut-top accelerometers read (exact kinematics)."""
    acc_cg = rng.normal(0, 3, 3)
    alpha = rng.normal(0, 2, 3)                       # roll, pitch, yaw accelerations (rad/s^2)
    omega = np.array([0.0, 0.0, rng.normal(0, 0.5)])  # yaw rate only: omega x (omega x r) is then exact
    def at(p):
        return acc_cg + np.cross(alpha, p) + np.cross(omega, np.cross(omega, p))
    y_cg = B / 2 - l_m                                # the CG left of the centre line
    imu = at(np.array([a_m - lever.x_m, lever.y_m - y_cg, lever.z_m]))
    tops = [at(np.array([x, y - y_cg, 0.3]))[2] for x, y in
            ((a_m, lever.track_front_m / 2), (a_m, -lever.track_front_m / 2),
             (a_m - L, lever.track_rear_m / 2), (a_m - L, -lever.track_rear_m / 2))]
    return acc_cg, imu, omega[2], alpha[2], np.array(tops)


def test_imu_ax_ay_moved_to_the_cg_as_a_rigid_body_moves():
    rng = np.random.default_rng(3)
    ch = Chassis((("suspension_rear", "beam"), ("spring_track_rear_m", 1.2), ("imu_x_m", 1.15),
                  ("imu_y_m", 0.05), ("imu_z_m", -0.15)))
    lever = ImuLever.of(ch, B)
    assert lever.on and (lever.track_front_m, lever.track_rear_m) == (B, 1.2)
    for a_m, l_m in ((1.35, 0.74), (1.52, 0.70)):     # the lever arm follows the estimated CG
        for _ in range(20):
            acc_cg, imu, r, rdot, tops = _rigid_body_readings(rng, a_m, l_m, lever)
            ax, ay = acc_at_cg(imu[0], imu[1], r, rdot, tops, a_m, l_m, L, B, lever)
            assert (ax, ay) == pytest.approx((acc_cg[0], acc_cg[1]), abs=1e-9)
            assert abs(imu[1] - acc_cg[1]) > 1e-3 or abs(imu[0] - acc_cg[0]) > 1e-3
    # no position given: the IMU is taken to be at the CG, and its keys are reported defaulted
    off = ImuLever.of(Chassis(), B)
    assert not off.on and acc_at_cg(1.0, 2.0, 0.3, 1.0, tops, 1.35, 0.74, L, B, off) == (1.0, 2.0)
    assert "imu_x_m" in Chassis().defaulted and "imu_z_m" not in Chassis().defaulted
    assert "imu_x_m" not in ch.defaulted


def test_body_roll_from_the_displacements_over_each_axles_strut_spacing():
    # a body rolled 0.05 rad (left up) over beam axles whose struts sit 1.2 m (front) and 1.1 m
    # (rear) apart: the right struts compress by phi s / 2, the left extend by as much
    phi = 0.05
    d = [-phi * 0.6, phi * 0.6, -phi * 0.55, phi * 0.55]
    assert body_roll_rad(d, 1.2, 1.1) == pytest.approx(phi)
    ch = Chassis((("suspension_front", "beam"), ("spring_track_front_m", 1.2), ("suspension_rear", "beam"),
                  ("spring_track_rear_m", 1.1)))
    assert NormalForceMapping(MappingConfig.physical(ch, L, B, MU), L, B, MU,
                              ImuLever.of(ch, B)).strut_track == (1.2, 1.1)
    assert NormalForceMapping(MappingConfig.physical(Chassis(), L, B, MU), L, B, MU).strut_track == (B, B)


def test_fast_map_with_the_lever_arm_equals_the_feature_product_at_the_cg():
    rng = np.random.default_rng(1)
    coef = rng.normal(size=(4, len(FEATURES)))
    cfg = MappingConfig(coef=tuple(map(tuple, coef)))
    lever = ImuLever(True, 1.15, 0.05, -0.15, 1.2, 1.2)
    m = NormalForceMapping(cfg, L, B, MU, lever)
    phi = np.zeros((4, len(FEATURES)))
    for _ in range(20):
        sf, azu, d = rng.normal(5000, 500, 4), rng.normal(9.8, 1, 4), rng.normal(0, 0.02, 4)
        azb = rng.normal(9.8, 2, 4)
        ax, ay, r = rng.normal(0, 2), rng.normal(0, 3), rng.normal(0, 0.3)
        got = m.map(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, 0.001, r, azb, azb).copy()
        axc, ayc = acc_at_cg(ax, ay, r, m._racc, azb, 1.3, 0.75, L, B, lever)
        assert m.state()["acc_cg"] == (axc, ayc) and (axc, ayc) != (ax, ay)
        features(sf, azu, d, axc, ayc, 1900.0, 1.3, 0.75, L, B, cfg.h_s_m, phi, m._vel, m._racc, MU, (1.2, 1.2))
        np.testing.assert_allclose(got, (phi * coef).sum(axis=1), rtol=1e-12)


def test_the_tyres_roll_joins_the_body_roll_of_the_gravity_term():
    """The struts show the body's roll on its axles; the accelerometer reads gravity through the
    body's whole roll, the tyres' included.  tyre_roll_rad: 0 at the static loads (whatever the
    CG's side), 2 dF / (B k_t) for dF more on each right wheel and less on each left; the fast
    map is the feature product at the tyre roll of its own output (the fixed point, solved), and
    differs from the map without tyres by the gravity term of that roll."""
    kt, m, a, l = 260000.0, 1900.0, 1.3, 0.70
    MU = (110.0, 125.0, 140.0, 165.0)             # unequal: the static difference has the unsprung part too
    st = static_loads(m, a, l, L, B, MU)
    assert tyre_roll_rad(st, m, a, l, L, B, MU, kt) == pytest.approx(0.0, abs=1e-15)
    dF = 800.0
    assert tyre_roll_rad(st + dF * np.array([-1, 1, -1, 1]), m, a, l, L, B, MU, kt) == pytest.approx(2 * dF / (B * kt))
    assert tyre_roll_rad(st + 500.0, m, a, l, L, B, MU, kt) == pytest.approx(0.0, abs=1e-15)   # heave: no roll
    assert tyre_roll_rad(st + dF * np.array([-1, 1, -1, 1]), m, a, l, L, B, MU, 0.0) == 0.0
    rng = np.random.default_rng(4)
    coef = rng.normal(size=(4, len(FEATURES)))
    coef[:, FEATURES.index("body_roll")] = -rng.uniform(0.1, 0.6, 4)       # -h_rc, as the physics gives
    cfg = MappingConfig(coef=tuple(map(tuple, coef)))
    with_t, without = NormalForceMapping(cfg, L, B, MU, tyre_rate_Npm=kt), NormalForceMapping(cfg, L, B, MU)
    phi = np.zeros((4, len(FEATURES)))
    ib = FEATURES.index("body_roll")
    for _ in range(20):
        sf, azu, d = rng.normal(5000, 500, 4), rng.normal(9.8, 1, 4), rng.normal(0, 0.02, 4)
        ax, ay, r = rng.normal(0, 2), rng.normal(0, 3), rng.normal(0, 0.3)
        got = with_t.map(sf, azu, d, ax, ay, m, a, l, 0.001, r).copy()
        base = without.map(sf, azu, d, ax, ay, m, a, l, 0.001, r).copy()
        phi_t = tyre_roll_rad(got, m, a, l, L, B, MU, kt)
        features(sf, azu, d, ax, ay, m, a, l, L, B, cfg.h_s_m, phi, with_t._vel, with_t._racc, MU, None, phi_t)
        np.testing.assert_allclose(got, (phi * coef).sum(axis=1), rtol=1e-12)
        share = np.array([-(L - a), L - a, -a, a]) * m / (L * B)
        np.testing.assert_allclose(got - base, coef[:, ib] * share * G_MPS2 * phi_t, rtol=1e-9, atol=1e-9)
        assert abs(phi_t) > 1e-4


def test_beyond_the_calibrations_lateral_range_the_description_takes_over():
    """A calibration knows only the |ay| its training drives reached: up to that range the map is
    the calibrated coefficients' feature product, from (1 + CAL_BLEND_SPAN) x the range the
    description's, linearly between (the blend of the two coefficient sets, so the tyres' roll
    term, which depends on the coefficients, blends with them); no range: the calibration
    everywhere.  A range needs the description's coefficients."""
    R = 3.0
    assert calibration_weight(2.9, R) == 1.0 and calibration_weight(-R * (1 + CAL_BLEND_SPAN), R) == 0.0
    assert calibration_weight(R * (1 + CAL_BLEND_SPAN / 2), R) == pytest.approx(0.5)
    np.testing.assert_array_equal(calibration_weight(np.array([0.0, 9.0, -9.0]), 0.0), [1.0, 1.0, 1.0])
    rng = np.random.default_rng(5)
    coef, prior = rng.normal(size=(4, len(FEATURES))), rng.normal(size=(4, len(FEATURES)))
    coef[:, FEATURES.index("body_roll")] = -rng.uniform(0.1, 0.6, 4)
    prior[:, FEATURES.index("body_roll")] = -rng.uniform(0.1, 0.6, 4)
    rows = lambda c: tuple(map(tuple, c))
    with pytest.raises(ValueError, match="needs prior_coef"):
        MappingConfig(coef=rows(coef), ay_range_mps2=R).validate()
    with pytest.raises(ValueError, match="ay_range_mps2"):
        MappingConfig(coef=rows(coef), ay_range_mps2=-1.0, prior_coef=rows(prior)).validate()
    cfg = MappingConfig(coef=rows(coef), ay_range_mps2=R, prior_coef=rows(prior)).validate()
    for kt in (0.0, 260000.0):
        m = NormalForceMapping(cfg, L, B, MU, tyre_rate_Npm=kt)
        phi = np.zeros((4, len(FEATURES)))
        seen = set()
        for ay in (0.5, -2.9, 3.2, -3.7, 4.2, -4.5, 6.0, -9.0):
            sf, azu, d = rng.normal(5000, 500, 4), rng.normal(9.8, 1, 4), rng.normal(0, 0.02, 4)
            ax, r = rng.normal(0, 2), rng.normal(0, 0.3)
            got = m.map(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, 0.001, r).copy()
            w = calibration_weight(ay, R)
            seen.add(float(w) if w in (0.0, 1.0) else "between")
            blended = prior + w * (coef - prior)
            if kt:                   # the tyres' roll: the fixed point of the blended coefficients
                features(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, L, B, cfg.h_s_m, phi, m._vel, m._racc, MU, None,
                         tyre_roll_rad(got, 1900.0, 1.3, 0.75, L, B, MU, kt))
                np.testing.assert_allclose(got, (phi * blended).sum(axis=1), rtol=1e-12)
            else:
                features(sf, azu, d, ax, ay, 1900.0, 1.3, 0.75, L, B, cfg.h_s_m, phi, m._vel, m._racc, MU)
                np.testing.assert_allclose(got, (phi * blended).sum(axis=1), rtol=1e-12)
                if w == 1.0:
                    assert not np.allclose(got, (phi * prior).sum(axis=1))
        assert seen == {0.0, 1.0, "between"}


def test_static_loads_sum_to_the_weight_and_follow_the_cg():
    s = static_loads(1900.0, 1.35, 0.74, L, B, MU)
    assert s.sum() == pytest.approx((1900 + 500) * G_MPS2)
    assert (s[2] + s[3] - 2 * 125 * G_MPS2) / (1900 * G_MPS2) * L == pytest.approx(1.35)


def _monitor(cg_height_m=DEFAULT_CG_HEIGHT_M, **kw):
    return StabilityMonitor(StabilityConfig(**kw), B, cg_height_m)


def _run(mon, forces, ay=0.0, dt=0.001, valid=True, static=None):
    static = np.full(4, 6000.0) if static is None else static
    r = None
    for f in forces:
        r = mon.step(dt, np.asarray(f, dtype=float), static, ay, 0.0, 0.74, 0.746, 0.01, valid)
    return r


def test_ltr_and_threshold():
    mon = _monitor()
    r = _run(mon, [[3000, 9000, 3000, 9000]] * 500, ay=5.0)
    assert r.ltr == pytest.approx(0.5, abs=1e-6)
    assert r.ltr_front == pytest.approx(0.5, abs=1e-6)
    assert r.ssf == pytest.approx(B / (2 * 0.84))
    assert r.threshold_g == pytest.approx(0.746 / 0.84)              # left turn: r / h
    assert r.threshold_low_g < r.threshold_g
    assert r.margin == pytest.approx((5.0 / G_MPS2) / r.threshold_low_g)


def test_levels_rise_with_ltr_and_need_the_debounce():
    mon = _monitor(ttl_load_frac=0.01)          # LTR alone here; time to lift has its own test
    _run(mon, [[6000] * 4] * 100)
    assert mon.result.level == Level.NONE
    # 30 ms of LTR 0.8 is shorter than the 50 ms debounce: no warning
    r = _run(mon, [[1200, 10800, 1200, 10800]] * 30)
    assert r.level == Level.NONE
    r = _run(mon, [[1200, 10800, 1200, 10800]] * 200)
    assert r.level == Level.WARNING
    r = _run(mon, [[300, 11700, 300, 11700]] * 200)
    assert r.level == Level.CRITICAL
    assert r.entries["warning"] == 1 and r.entries["critical"] == 1


def test_hold_time_and_hysteresis_before_stepping_down():
    mon = _monitor(hold_s=0.5, ttl_load_frac=0.01)
    _run(mon, [[6000] * 4] * 100)
    _run(mon, [[1200, 10800, 1200, 10800]] * 300)                    # warning (LTR 0.8) for ~0.25 s
    r = _run(mon, [[6000] * 4] * 100)                                # quiet, but the hold has not elapsed
    assert r.level == Level.WARNING
    r = _run(mon, [[6000] * 4] * 600)
    assert r.level == Level.NONE
    _run(mon, [[1200, 10800, 1200, 10800]] * 300)
    r = _run(mon, [[1680, 10320, 1680, 10320]] * 1000)               # LTR 0.72: inside the 0.70-0.75 band
    assert r.level == Level.WARNING
    r = _run(mon, [[2400, 9600, 2400, 9600]] * 1000)                 # LTR 0.6: below the band
    assert r.level == Level.CAUTION


def test_invalid_inputs_say_so_at_once():
    mon = _monitor(ttl_load_frac=0.01)
    _run(mon, [[1200, 10800, 1200, 10800]] * 300)
    r = _run(mon, [[1200, 10800, 1200, 10800]], valid=False)
    assert r.level == Level.INVALID and not r.traction.any()
    r = _run(mon, [[6000] * 4] * 800)                                # back, after the hold time
    assert r.level == Level.NONE


def test_pothole_unloading_is_traction_not_rollover():
    mon = _monitor()
    _run(mon, [[6000] * 4] * 200)
    r = _run(mon, [[0, 6000, 6000, 6000]] * 150)                     # one wheel off the ground, LTR small
    assert r.level == Level.NONE
    assert r.traction[0] and not r.traction[1:].any()


def test_time_to_lift_predicts_a_falling_wheel():
    mon = _monitor(ttl_model="linear")        # the wheel-load slope predictor
    _run(mon, [[6000] * 4] * 200, ay=2.0)
    # the left wheels fall 10 kN/s while the right ones gain: lift in well under a second
    fl = np.linspace(6000, 2000, 400)
    forces = np.column_stack([fl, 12000 - fl, fl, 12000 - fl])
    r = _run(mon, forces, ay=6.0)
    assert math.isfinite(r.ttl_s[0]) and 0.05 < r.ttl_s[0] < 0.5
    assert r.level >= Level.WARNING


@pytest.mark.parametrize("bad", [dict(caution_ltr=0.8), dict(critical_ttl_s=1.0), dict(hold_s=-1.0),
                                 dict(traction_load_frac=1.5)])
def test_config_errors(bad):
    with pytest.raises(ValueError, match="stability"):
        StabilityConfig(**bad).validate()


def test_uncertainty_band_equals_the_per_sample_mapping():
    from rt.estimation.gpc import GpcBasis

    rng = np.random.default_rng(1)
    coef = rng.normal(size=(4, len(FEATURES)))
    m = NormalForceMapping(MappingConfig(coef=tuple(map(tuple, coef))), L, B, MU)
    basis = GpcBasis(9, 1, 2)
    ms, a, l_ = 1900 + rng.normal(0, 20, 20), 1.35 + rng.normal(0, .02, 20), 0.74 + rng.normal(0, .02, 20)
    sf, azu, d = rng.normal(5000, 500, 4), rng.normal(9.8, 1, 4), rng.normal(0, 0.02, 4)
    std = m.band(sf, azu, d, 1.0, 2.0, ms, a, l_, basis.A_pinv).copy()
    phi = np.zeros((4, len(FEATURES)))
    F = np.empty((20, 4))
    for k in range(20):
        features(sf, azu, d, 1.0, 2.0, ms[k], a[k], l_[k], L, B, 0.21, phi, None, 0.0, MU)
        F[k] = (phi * coef).sum(axis=1)
    c = basis.A_pinv @ F
    np.testing.assert_allclose(std, np.sqrt((c[1:] ** 2).sum(axis=0)), rtol=1e-10)
    assert np.all(std > 0)


def test_the_monitor_refuses_non_finite_forces_and_state_as_a_second_line():
    """Behind the input edge: a NaN force, or filter state gone non-finite, is counted, INVALID at once,
    and the monitor judges again from the next finite step (issue 13: a NaN once stuck in the filters)."""
    from rt.stability.warnings import StabilityConfig, StabilityMonitor

    m = StabilityMonitor(StabilityConfig(), track_m=1.5)
    static = np.full(4, 5000.0)
    good = np.array([5200.0, 4800.0, 5100.0, 4900.0])
    for _ in range(200):
        r = m.step(0.001, good, static, 1.0, 0.0, 0.75, 0.75, 0.01, True)
    assert r.level == Level.NONE and r.nonfinite == 0
    r = m.step(0.001, np.array([np.nan, 4800.0, 5100.0, 4900.0]), static, 1.0, 0.0, 0.75, 0.75, 0.01, True)
    assert r.level == Level.INVALID and r.nonfinite == 1 and r.entries["invalid"] == 1
    assert np.isfinite(m._fl).all()                     # the filters never saw it
    r = m.step(0.001, good, static, 1.0, 0.0, 0.75, 0.75, 0.01, True)
    assert r.level == Level.NONE                        # judged again at once (leaving INVALID: no debounce yet)
    m._dfl[2] = np.inf                                  # state gone bad some other way
    r = m.step(0.001, good, static, 1.0, 0.0, 0.75, 0.75, 0.01, True)
    assert r.level == Level.INVALID and r.nonfinite == 2
    r = m.step(0.001, good, static, 1.0, 0.0, 0.75, 0.75, 0.01, True)
    assert r.level == Level.NONE and np.isfinite(m._dfl).all() and np.isfinite(r.force_N).all()


def test_the_entry_debounce_completes_while_the_target_moves_among_higher_levels():
    """Issue 12: with the target alternating warning/critical faster than enter_s, the level
    used to stay none (the debounce restarted on every change); it must reach warning."""
    mon = _monitor(enter_s=0.05, hold_s=0.5, ttl_model="trend")   # LTR levels alone (no lift predicted at ay 1)
    base = np.array([4000.0, 8000.0, 4000.0, 8000.0])
    _run(mon, [base] * 50, ay=1.0)
    assert mon.result.level == Level.NONE
    # |LTR| alternating 0.80 / 0.94 every 20 ms (below enter_s): warning, critical, warning, ...
    lo = np.array([1200.0, 10800.0, 1200.0, 10800.0])        # LTR 0.80
    hi = np.array([360.0, 11640.0, 360.0, 11640.0])          # LTR 0.94
    seq = ([lo] * 20 + [hi] * 20) * 10
    levels = set()
    for f in seq:
        levels.add(mon.step(0.001, f, np.full(4, 6000.0), 1.0, 0.0, 0.74, 0.746, 0.01, True).level)
    assert Level.WARNING in levels


def test_leaving_invalid_goes_through_the_debounce():
    mon = _monitor(enter_s=0.05, ttl_model="trend")
    crit = np.array([300.0, 11700.0, 300.0, 11700.0])          # LTR 0.95
    r = _run(mon, [crit] * 100, valid=False)
    assert r.level == Level.INVALID
    levels = [mon.step(0.001, crit, np.full(4, 6000.0), 1.0, 0.0, 0.74, 0.746, 0.01, True).level
              for _ in range(80)]
    assert levels[0] == Level.NONE                              # it can judge again at once...
    first_crit = levels.index(Level.CRITICAL)                    # ...but warns only after enter_s
    assert 45 <= first_crit <= 55


def test_trend_time_to_lift_follows_where_the_load_is_going():
    """The trend model predicts a lift while ay still rises toward the rollover threshold, and
    none once ay holds (the driver stopped winding on) below it, at the same LTR."""
    mon = _monitor(ttl_model="trend")
    static = np.full(4, 6000.0)
    ay_lift = B * G_MPS2 / (2 * DEFAULT_CG_HEIGHT_M)                          # where the static gain puts LTR = 1
    ttl_rising = []
    for k in range(600):                                        # ay ramps up at 20 m/s^3 to 0.75 of ay_lift
        ay = min(20.0 * k * 0.001, 0.75 * ay_lift)
        ltr = ay / ay_lift
        f = np.array([6000 * (1 - ltr), 6000 * (1 + ltr)] * 2)
        r = mon.step(0.001, f, static, ay, 0.0, 0.74, 0.746, 0.01, True)
        ttl_rising.append(float(r.ttl_s.min()))
    assert min(ttl_rising) < 1.5                                # lift predicted while ay rose fast
    for _ in range(1500):                                       # held: the rate decays, no lift ahead
        r = mon.step(0.001, f, static, 0.75 * ay_lift, 0.0, 0.74, 0.746, 0.01, True)
    assert math.isinf(r.ttl_s.min())
    lin = _monitor(ttl_model="linear")
    with pytest.raises(ValueError, match="ttl_model"):
        _monitor(ttl_model="crystal-ball")
    assert lin.config.ttl_model == "linear"


def test_the_trends_lift_time_is_where_the_stated_ay_curve_crosses_the_lift():
    """trend_time_to_lift against its own model, solved numerically: with the steering held
    ay(t) = y + yd tau (1 - exp(-t / tau)), never past tyre_mu g, and the lift comes where
    gain * ay(t) = 1; none when the asymptote (or the tyres) stays below it; now when the
    LTR is already 1."""
    from scipy.optimize import brentq

    gain, tau, cap = 0.1, 0.25, 9.81                           # lift at ay = 10 m/s^2
    for y, yd in ((6.0, 20.0), (8.0, 9.0), (9.5, 40.0), (3.0, 60.0)):
        t = trend_time_to_lift(y, yd, gain * y, gain, tau, 20.0)
        exact = brentq(lambda s: gain * (y + yd * tau * (1 - math.exp(-s / tau))) - 1.0, 0.0, 10.0)
        assert t == pytest.approx(exact, rel=1e-9), (y, yd)
    assert math.isinf(trend_time_to_lift(6.0, 15.0, 0.6, gain, tau, 20.0))   # asymptote 9.75 < 10
    assert math.isinf(trend_time_to_lift(6.0, 40.0, 0.6, gain, tau, cap))    # 16 m/s^2, but the tyres slide at 9.81
    assert math.isinf(trend_time_to_lift(6.0, -5.0, 0.6, gain, tau, 20.0))   # ay falling
    assert trend_time_to_lift(6.0, 0.0, 1.0, gain, tau, 20.0) == 0.0         # the LTR is there already
    assert trend_time_to_lift(10.5, 0.0, 0.9, gain, tau, 20.0) == 0.0        # ay past the lift


def test_ssf_the_threshold_and_the_trends_starting_gain_are_the_vehicles_cg_heights():
    """The monitor's CG height is the vehicle's: SSF B / 2h, the left-turn threshold r / h, and the
    trend's lift from its starting gain 2h / (B g), which a lower CG puts at a higher ay."""
    f = np.array([4000.0, 8000.0, 4000.0, 8000.0])
    static = np.full(4, 6000.0)
    out = {}
    for h in (0.55, 0.84):
        mon = _monitor(cg_height_m=h, ttl_model="trend")
        ttl = []
        for k in range(300):                                    # ay rises at 20 m/s^3 from 3 m/s^2
            r = mon.step(0.001, f, static, 3.0 + 0.02 * k, 0.0, 0.74, 0.746, 0.0, True)
            ttl.append(float(r.ttl_s.min()))
        out[h] = (r.ssf, r.threshold_g, min(ttl))
        assert r.ssf == pytest.approx(B / (2 * h)) and r.threshold_g == pytest.approx(0.746 / h)
    assert out[0.55][2] > out[0.84][2]                            # the lower CG lifts later (or not at all)
    for bad in (0.1, 5.0):
        with pytest.raises(ValueError, match="vehicle.cg_height_m"):
            _monitor(cg_height_m=bad)


def test_the_physical_mapping_comes_from_the_description():
    """At rest an independent wheel carries its strut and its unsprung weight; a beam axle shares
    its struts by the spring track; the anti-roll bar's twist and a roll centre add load that the
    struts do not see."""
    from rt.stability.mapping import Chassis, physical_coefficients

    g = np.full(4, G_MPS2)
    sf = np.array([4700.0, 4700.0, 4500.0, 4500.0])
    ind = Chassis((("suspension_front", "independent"), ("suspension_rear", "independent"),
                   ("anti_roll_bar_front_Npm", 20000.0), ("roll_centre_front_m", 0.1)))
    m = NormalForceMapping(MappingConfig(coef=physical_coefficients(ind, L, B, MU)), L, B, MU)
    d0 = np.zeros(4)
    np.testing.assert_allclose(m.map(sf, g, d0, 0.0, 0.0, 1900.0, 1.35, 0.74), sf + np.array(MU) * G_MPS2)
    twist = m.map(sf, g, np.array([0.01, -0.01, 0.0, 0.0]), 0.0, 0.0, 1900.0, 1.35, 0.74) - (sf + np.array(MU) * G_MPS2)
    assert twist[0] == pytest.approx(20000.0 * 0.02, rel=0.02) and twist[1] == pytest.approx(-400.0, rel=0.02)
    beam = Chassis((("suspension_front", "beam"), ("spring_track_front_m", 1.2)))
    c = np.asarray(physical_coefficients(beam, L, B, MU))
    assert c[0, 0] == pytest.approx((1 + 1.2 / B) / 2) and c[0, 1] == pytest.approx((1 - 1.2 / B) / 2)
    assert c[0, 0] + c[0, 1] == pytest.approx(1.0) and c[2, 0] == 1.0
    assert "roll_centre_rear_m" in beam.defaulted and "spring_track_rear_m" not in beam.defaulted


def test_the_trends_lift_counts_while_the_ltr_passes_through_zero():
    """Issue 12, a fishhook's reversal: ay swings from one side to the other at 25 m/s^3, so
    |LTR| is below ltr_context (0.5) while the lift the trend predicts is under 0.3 s away.
    The trend's prediction comes from the lateral acceleration, not from one wheel's load,
    so it must raise the level there; linear's wheel-load slope stays gated by the context."""
    static = np.full(4, 6000.0)
    gain = 2 * 0.84 / (B * G_MPS2)                              # the static LTR / ay gain

    def swing(mon):
        seen = []
        for k in range(480):                                    # ay -6 -> +6 m/s^2 in 0.48 s
            ay = -6.0 + 25.0 * k * 0.001
            ltr = ay * gain
            f = np.array([6000 * (1 - ltr), 6000 * (1 + ltr)] * 2)
            r = mon.step(0.001, f, static, ay, 0.0, 0.74, 0.746, 0.01, True)
            seen.append((abs(r.ltr), r.level, float(r.ttl_s.min())))
        return seen

    for model in ("trend", "linear"):
        mon = _monitor(ttl_model=model, enter_s=0.02, hold_s=0.0)
        for _ in range(300):                                    # settled in a right turn first
            mon.step(0.001, np.array([6000 * (1 + 6 * gain), 6000 * (1 - 6 * gain)] * 2), static,
                     -6.0, 0.0, 0.74, 0.746, 0.01, True)
        seen = swing(mon)
        raised = [lv for a, lv, _ in seen if a < 0.5 and lv >= Level.WARNING]
        if model == "trend":
            assert min(t for a, _, t in seen if a < 0.5) <= 0.3   # a lift predicted within critical_ttl_s
            assert raised, "the trend's predicted lift was gated by |LTR| < ltr_context"
        else:
            assert not raised


def test_a_beam_axles_strut_velocity_takes_the_axle_where_the_strut_meets_it():
    """The simulated Defender's beam axles carry their springs 1.2 m apart inside a 1.49 m track,
    and the unsprung accelerometers sit at the wheels.  The strut-velocity filter takes the axle's
    acceleration where the strut meets it ((1 + s/B)/2 of its own wheel's, (1 - s/B)/2 of the
    other's): against the displacements' zero-phase derivative (30 Hz) its axle-roll velocity
    error is smaller on both axles than with each wheel's own accelerometer (0.018 / 0.019 m/s
    against 0.021 / 0.022 on the lap, out of 0.05 m/s RMS)."""
    import pathlib

    from scipy.signal import butter, filtfilt

    from rt.logio import read_log
    log = read_log(pathlib.Path(__file__).parent / "data" / "lap_30s.csv.gz")
    c = log.columns
    col = lambda f: np.column_stack([c[f.format(x)] for x in ("fl", "fr", "rl", "rr")])      # noqa: E731
    D, AB, AU = col("strut_disp_{}_m"), col("az_body_{}_mps2"), col("az_unsprung_{}_mps2")
    dt = float(np.median(np.diff(log.t_s)))
    b, a = butter(2, 30 * 2 * dt)
    ref = np.gradient(filtfilt(b, a, D, axis=0), dt, axis=0)
    ch = Chassis((("suspension_front", "beam"), ("suspension_rear", "beam"), ("spring_track_front_m", 1.2),
                  ("spring_track_rear_m", 1.2)))
    unsprung = (60.0, 60.0, 70.0, 70.0)
    err = {}
    for weights in (True, False):
        m = NormalForceMapping(MappingConfig.physical(ch, 2.79, 1.49, unsprung), 2.79, 1.49, unsprung,
                               ImuLever.of(ch, 1.49))
        assert m.unsprung_at_strut == (((1 + 1.2 / 1.49) / 2, (1 - 1.2 / 1.49) / 2),) * 4
        if not weights:
            m.unsprung_at_strut = ((1.0, 0.0),) * 4
        V = np.array([m.strut_velocity(D[k], dt, AB[k], AU[k]).copy() for k in range(len(D))])
        e = (V - ref)[2000:]
        err[weights] = np.sqrt(np.mean(np.column_stack([e[:, 0] - e[:, 1], e[:, 2] - e[:, 3]]) ** 2, axis=0))
    assert np.all(err[True] < 0.92 * err[False]), err
    # an independent corner: its own wheel's accelerometer, nothing of the other's
    ind = NormalForceMapping(MappingConfig(coef=((0.0,) * len(FEATURES),) * 4), 2.79, 1.49, unsprung)
    assert ind.unsprung_at_strut == ((1.0, 0.0),) * 4


def test_auto_runs_trend_on_a_map_with_its_scale_and_linear_without():
    """ttl_model = "auto" (the default) is trend when the map's load transfer has its scale
    (calibrated, or fully described) and linear otherwise; the monitor's config names the
    model it runs, and step for step it is that model.  The drive (a settled turn, then a
    reversal) is one on which the two models differ."""
    static = np.full(4, 6000.0)
    gain = 2 * 0.84 / (B * G_MPS2)

    def drive(mon):
        out = []
        for k in range(900):
            ay = -6.0 if k < 300 else -6.0 + 25.0 * (k - 300) * 0.001
            ltr = ay * gain
            r = mon.step(0.001, np.array([6000 * (1 - ltr), 6000 * (1 + ltr)] * 2), static, ay, 0.0, 0.74, 0.746,
                         0.01, True)
            out.append((r.level, float(r.ttl_s.min())))
        return out

    assert StabilityConfig().ttl_model == "auto"
    runs = {}
    for name, model, scaled in (("trend", "trend", True), ("linear", "linear", True), ("auto scaled", "auto", True),
                                ("auto unscaled", "auto", False), ("trend unscaled", "trend", False)):
        mon = StabilityMonitor(StabilityConfig(ttl_model=model, enter_s=0.02, hold_s=0.0), B, 0.84, map_scaled=scaled)
        runs[name] = (mon.config.ttl_model, mon.ttl_reason, drive(mon))
    assert runs["trend"][2] != runs["linear"][2]
    assert runs["auto scaled"][0] == "trend" and runs["auto scaled"][2] == runs["trend"][2]
    assert runs["auto unscaled"][0] == "linear" and runs["auto unscaled"][2] == runs["linear"][2]
    assert "defaults" in runs["auto unscaled"][1]
    assert runs["trend unscaled"][0] == "trend"                 # asked for by name: kept
    with pytest.raises(ValueError, match="auto, trend, linear"):
        _monitor(ttl_model="crystal-ball")


def test_the_pipeline_resolves_auto_from_the_map_it_builds():
    """A description that leaves keys at their defaults (the checked-in fishhook's sidecar gives
    the wheelbase, track and unsprung masses only) runs linear; the simulator's full description
    and a calibrated map run trend."""
    from rt.config import ControllerConfig, vehicle_from_sidecar
    from rt.logio import read_log
    from rt.pipeline import Pipeline
    from rt.tools.sim.vehicle import load_vehicle

    bare = ControllerConfig(vehicle=vehicle_from_sidecar(read_log(DATA / "fishhook.csv.gz").sidecar))
    assert bare.mapping.defaulted and not bare.mapping.calibrated
    assert Pipeline(bare, backend="numpy").monitor.config.ttl_model == "linear"
    full = ControllerConfig(vehicle=vehicle_from_sidecar(load_vehicle().sidecar()))
    assert not full.mapping.defaulted
    assert Pipeline(full, backend="numpy").monitor.config.ttl_model == "trend"
    cal = dataclasses.replace(bare, mapping=dataclasses.replace(bare.mapping, calibrated=True))
    assert Pipeline(cal, backend="numpy").monitor.config.ttl_model == "trend"


def test_the_critical_time_to_lift_is_the_models_own_unless_the_config_gives_one():
    """``critical_ttl_s`` left out: 0.6 s for trend, 0.3 s for linear (CRITICAL_TTL_S), ``auto``
    by the model it resolves to; given, it holds for either.  On a fast swing whose predicted
    lift passes from 0.6 to 0.3 s with |LTR| still below warning_ltr, trend's default enters
    critical where 0.3 s would still be at warning."""
    from rt.stability.warnings import CRITICAL_TTL_S

    assert CRITICAL_TTL_S == {"trend": 0.6, "linear": 0.3}
    for model, crit in CRITICAL_TTL_S.items():
        assert _monitor(ttl_model=model).config.critical_ttl_s == crit
        assert _monitor(ttl_model=model, critical_ttl_s=0.45).config.critical_ttl_s == 0.45
    for scaled, crit in ((True, 0.6), (False, 0.3)):
        assert StabilityMonitor(StabilityConfig(), B, DEFAULT_CG_HEIGHT_M, scaled).config.critical_ttl_s == crit
    with pytest.raises(ValueError, match="critical_ttl_s"):      # the default must stay below warning_ttl_s
        StabilityConfig(warning_ttl_s=0.5, caution_ttl_s=1.0).validate()

    g0 = 2 * DEFAULT_CG_HEIGHT_M / (B * G_MPS2)                  # trend's starting LTR / ay gain
    static = np.full(4, 6000.0)

    def swing(mon):
        seen = []
        for k in range(int(0.7 / g0 / 20.0 / 0.001)):             # ay rising at 20 m/s^3 to 0.7 of the lift's
            ay = 20.0 * k * 0.001
            ltr = g0 * ay
            r = mon.step(0.001, np.array([6000 * (1 - ltr), 6000 * (1 + ltr)] * 2), static, ay, 0.0, 0.74,
                         0.746, 0.01, True)
            seen.append((abs(r.ltr), int(r.level), float(r.ttl_s.min())))
        return seen

    default = swing(_monitor(ttl_model="trend"))
    at_03 = swing(_monitor(ttl_model="trend", critical_ttl_s=0.3))
    k = next(i for i, (_, lv, _) in enumerate(default) if lv == Level.CRITICAL)
    assert default[k][0] < 0.75                                 # from the predicted lift, not the LTR
    assert 0.3 < default[k][2] <= 0.6
    assert at_03[k][1] == Level.WARNING
    assert all(lv < Level.CRITICAL for _, lv, _ in at_03[:k + 50])


def test_an_accelerometer_offset_leaves_no_steady_strut_velocity():
    """The strut-velocity filter learns the relative acceleration's bias (a PI complementary
    filter): a strut held still while its two accelerometers disagree by a constant 0.05 m/s^2
    (the simulator's sensor offsets are of that size) reads no velocity once the bias is learned,
    where the integral-free filter would sit at 0.05 x STRUT_VEL_TAU_S (6.5 mm/s, a third of the
    friction feature's tanh scale).  A moving strut's velocity still comes through: a 1.5 Hz,
    10 mm compression read with the same offset matches its derivative within 3 % of its peak."""
    from rt.stability.mapping import STRUT_VEL_BIAS_S, STRUT_VEL_TAU_S

    dt, off = 0.001, 0.05
    m = NormalForceMapping(MappingConfig(coef=((0.0,) * len(FEATURES),) * 4), 2.79, 1.49, (60.0,) * 4)
    still = np.zeros(4)
    ab, au = np.full(4, G_MPS2), np.full(4, G_MPS2 + off)
    n_settle = int(round(10 * STRUT_VEL_BIAS_S / dt))
    for _ in range(n_settle):
        v = m.strut_velocity(still, dt, ab, au)
    assert np.all(np.abs(v) < 2e-5), v                     # against off * tau = 6.5e-3 without the bias
    assert off * STRUT_VEL_TAU_S > 300 * 2e-5
    assert np.allclose(m.state()["strut_acc_bias_mps2"], off, rtol=1e-3)
    # moving: x = A sin(w t) compression, the unsprung side accelerating by x'' relative to the body
    A, w = 0.01, 2 * np.pi * 1.5
    errs = []
    for k in range(1, 4001):
        t = k * dt
        d = np.full(4, A * np.sin(w * t))
        rel = -A * w * w * np.sin(w * t)
        v = m.strut_velocity(d, dt, ab, ab + off + rel)
        if k > 2000:
            errs.append(np.max(np.abs(v - A * w * np.cos(w * t))))
    assert max(errs) < 0.03 * A * w, max(errs) / (A * w)
