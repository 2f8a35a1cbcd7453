"""Issue 12's warning rule as the hold-out and the time-to-lift studies score it
(rt.tools.holdout.holdout.verdict, one definition for both)."""
from rt.tools.experiments import ttl_candidates as T
from rt.tools.holdout.holdout import verdict


def _drive(peak, lift=None, warning=None, critical=None):
    r = {"peak_ltr_true": peak, "lift_s": lift, "first_warning_s": warning, "first_critical_s": critical}
    for name, tw in (("warning", warning), ("critical", critical)):
        r[f"{name}_lead_s"] = None if (tw is None or lift is None) else round(lift - tw, 3)
    return r


def test_a_lift_through_load_transfer_must_be_warned_of_ahead_even_below_an_overall_ltr_of_0_9():
    """The van lifts a front wheel with its overall |LTR| near 0.8 (its loaded fishhook: 0.79,
    warning 0.04 s after the lift): a rollover lift, scored for both leads."""
    assert verdict(_drive(0.79, lift=8.377, warning=8.415, critical=8.415)) != "ok"
    assert "warning lead 0.74" in verdict(_drive(0.79, lift=10.0, warning=9.26, critical=9.5))
    assert "critical lead 0.19" in verdict(_drive(1.0, lift=10.0, warning=9.0, critical=9.81))
    assert "warning lead 0.745" in verdict(_drive(1.0, lift=10.0, warning=9.255, critical=9.5))
    assert verdict(_drive(0.79, lift=10.0, warning=9.25, critical=9.8)) == "ok"
    assert verdict(_drive(1.0, lift=10.0)) == "warning lead None; critical lead None"


def test_a_wheel_hop_on_a_drive_peaking_below_0_75_is_not_a_rollover_and_must_not_warn():
    assert verdict(_drive(0.6, lift=42.6)) == "ok"                   # a pothole lifts a wheel in rural driving
    assert verdict(_drive(0.6, lift=42.6, warning=42.0)) == "false warning"
    assert verdict(_drive(0.74, critical=5.2)) == "false warning"
    assert verdict(_drive(0.74, warning=None)) == "ok"
    assert verdict(_drive(0.76, warning=5.2)) == "ok"                # peaks past 0.75, lifts nothing: unscored


def test_the_studies_score_their_replays_by_the_same_rule():
    r = {"peak_ltr": 0.79, "lift_s": 8.377, "first_warning_s": 8.415, "first_critical_s": 8.415,
         "warning_lead_s": -0.038, "critical_lead_s": -0.038}
    assert T.rollover_lift(r)
    assert T.verdict(r) == "warning lead -0.038; critical lead -0.038"
