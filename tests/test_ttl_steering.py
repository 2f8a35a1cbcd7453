"""The steering-held study (tools/experiments/ttl_steering.py): its lift time solves its own model,
its monitor reads each row's steering and speed, and it times the steering's first movement
before each lift the rule scores."""
import math

import numpy as np
import pytest

from rt.stability.warnings import StabilityConfig
from rt.tools.experiments.ttl_steering import SteerHeld, steer_time_to_lift, steering_to_lift


def test_the_steering_held_lift_is_where_the_lagged_ay_reaches_the_lift():
    """ay(t) = ay_ss + (ay - ay_ss) exp(-t / tau), solved numerically: the lift comes where |ay(t)|
    reaches lift_ay on the held steering's side (also from the other side, in a reversal); none
    when ay_ss stays below it; now when |ay| is past it."""
    from scipy.optimize import brentq

    tau, lift = 0.25, 8.5
    for ay, ay_ss in ((2.0, 12.0), (6.0, 9.0), (-4.0, 11.0), (3.0, -10.0), (-8.0, -8.6)):
        t = steer_time_to_lift(ay, ay_ss, lift, tau)
        side = math.copysign(1.0, ay_ss)
        exact = brentq(lambda s: side * (ay_ss + (ay - ay_ss) * math.exp(-s / tau)) - lift, 0.0, 20.0)
        assert t == pytest.approx(exact, rel=1e-9), (ay, ay_ss)
    assert math.isinf(steer_time_to_lift(6.0, 8.4, lift, tau))       # the steady state stays below the lift
    assert math.isinf(steer_time_to_lift(6.0, -8.0, lift, tau))
    assert steer_time_to_lift(-8.6, 3.0, lift, tau) == 0.0             # past the lift already, either side


def test_the_monitor_predicts_a_lift_only_from_a_steering_that_would_reach_it():
    """Steady cornering at 4 m/s^2 with LTR 0.6 (so the lift at 6.7 m/s^2, once the gain is
    measured): a road-wheel angle whose steady state v^2 delta / L is 9 m/s^2 predicts a lift
    within a second; one of 5 m/s^2 none.  The angle is read from the row being judged.
    (Held on, with ay staying at 4 m/s^2, it would teach the understeer estimate that this
    angle's steady state is 4 m/s^2: the prediction is read just after the step.)"""
    n, L, v = 3000, 2.8, 20.0
    f = np.array([2000.0, 8000.0, 2000.0, 8000.0])                    # LTR 0.6
    static = np.full(4, 5000.0)
    out = {}
    for delta in (9.0 * L / v ** 2, 5.0 * L / v ** 2):
        steer = np.concatenate([np.zeros(n // 2), np.full(n // 2, delta)])
        data = {"steer_rad": steer, "speed_mps": np.full(n, v), "wheelbase_m": L}
        mon = SteerHeld(StabilityConfig(ttl_model="trend"), 1.6, 0.65, data=data, tau=0.25, with_trend=False)
        ttl = [float(mon.step(0.001, f, static, 4.0, 0.0, 0.74, 0.746, 0.0, True).ttl_s.min()) for _ in range(n)]
        out[delta] = ttl
    hi, lo = out.values()
    assert all(math.isinf(t) for t in hi[: n // 2])                    # straight wheels: no lift ahead
    assert 0.0 < hi[n // 2 + 5] < 1.0                                  # 9 m/s^2 held: a lift
    assert all(math.isinf(t) for t in lo)                              # 5 m/s^2 held: none


def test_the_steering_is_timed_from_its_first_movement_to_a_scored_lift_only():
    """Straight until 8.0 s, then a steer: timed from the first row past 0.3 deg to the lift.
    No time for a drive the rule does not score (no lift; a lift below a true |LTR| of 0.75,
    a wheel hop) nor for one whose steering was turned from its first row (a constant-radius
    run begins in the circle: its first movement is not in the recording)."""
    t = np.arange(0.0, 10.0, 0.001)
    steer = np.where(t < 8.0, 0.0, np.minimum(np.radians(40.0) * (t - 8.0), np.radians(8.0)))
    d = {"t": t, "steer_rad": steer, "lift_s": 8.55, "peak_ltr": 1.0}
    # 0.3 deg at 40 deg/s: 7.5 ms after the steering starts
    assert steering_to_lift(d) == pytest.approx(8.55 - 8.0 - 0.3 / 40.0, abs=1.5e-3)
    assert steering_to_lift({**d, "steer_rad": -steer}) == pytest.approx(steering_to_lift(d))   # either way
    assert steering_to_lift({**d, "lift_s": None}) is None
    assert steering_to_lift({**d, "peak_ltr": 0.6}) is None                           # a wheel hop
    assert steering_to_lift({**d, "steer_rad": np.full_like(t, 0.05)}) is None        # turned from the start
