"""The separability study (tools/experiments/ttl_separability.py): what it calls covered, and
its premise that the product's warning is a monotone rule of the signals it reads."""
import math

import numpy as np

from rt.stability.warnings import trend_time_to_lift
from rt.tools.experiments.ttl_separability import covers, intervals, latest_free


def test_a_quiet_run_covers_a_lift_run_only_if_each_of_its_states_is_as_severe_as_one_of_the_lifts():
    """Two signals, runs of three states.  A quiet run covers the lift's run when every quiet
    state is at least some lift state in both signals: the same states in another order do, one
    quiet state below all of the lift's in one signal does not (a rule true on the lift's run
    could be false there), and the tolerance lets a state that close cover."""
    I = np.array([[0.5, 1.0], [0.6, 2.0], [0.7, 1.5]])
    same = I[::-1]
    low = I.copy()
    low[1] = [0.55, 0.9]                         # above 0.5 in the first, but below every lift state in the second
    J = np.stack([same, low])
    assert covers(J, I, 0.0).tolist() == [True, False]
    assert covers(J, I, np.array([0.0, 0.1])).tolist() == [True, True]


def test_the_latest_free_run_is_the_last_one_no_quiet_run_covers():
    """Rising signals: a lift window that climbs past the quiet drive is free from the run whose
    least (first) state passes the least state of the quiet drive's most severe run (a rule
    held through that run holds through the lift's); one that stays below it is covered."""
    quiet = intervals(np.column_stack([np.linspace(0, 0.7, 50), np.linspace(0, 3.0, 50)]), 3)
    climb = intervals(np.column_stack([np.linspace(0, 0.9, 40), np.linspace(0, 4.0, 40)]), 3)
    j = latest_free(climb, quiet, 0.0)
    assert j == climb.shape[0] - 1
    firsts = climb[:, 0, :]
    first_free = next(i for i in range(climb.shape[0]) if latest_free(climb[:i + 1], quiet, 0.0) == i)
    best = quiet[-1].min(axis=0)                 # (0.657, 2.816): the quiet peak run's least state
    assert np.any(firsts[first_free] > best) and np.all(firsts[first_free - 1] <= best)
    fall = climb[::-1, ::-1, :]                  # the same states falling: a run's least state is its last
    j = latest_free(fall, quiet, 0.0)
    assert np.any(fall[j].min(axis=0) > best) and np.all(fall[j + 1].min(axis=0) <= best)
    below = intervals(np.column_stack([np.linspace(0, 0.6, 30), np.linspace(0, 2.5, 30)]), 3)
    assert latest_free(below, quiet, 0.0) is None


def test_trends_lift_comes_no_later_as_ay_its_rate_or_the_gain_grows():
    """The study's premise: the product's predicted lift is monotone in what it reads.  Seeded
    states on a grid of |ay|, its rate away from zero and the LTR / ay gain; making any one more
    severe never makes the lift later."""
    rng = np.random.default_rng(12)
    tau, cap = 0.25, 9.81
    for _ in range(3000):
        y, yd, gain = rng.uniform(0, 9), rng.uniform(-30, 60), rng.uniform(0.05, 0.2)
        ltr = min(gain * y, 0.99)
        t0 = trend_time_to_lift(y, yd, ltr, gain, tau, cap)
        for dy, dyd, dg in ((0.3, 0, 0), (0, 3.0, 0), (0, 0, 0.01)):
            y1, g1 = y + dy, gain + dg
            t1 = trend_time_to_lift(y1, yd + dyd, min(g1 * y1, 0.99), g1, tau, cap)
            assert t1 <= t0 or (math.isinf(t0) and math.isinf(t1)), (y, yd, gain, dy, dyd, dg, t0, t1)
