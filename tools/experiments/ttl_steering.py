#!/usr/bin/env python3
"""Study (issue 12, not a product path): a time to lift with the driver's steering held.

Issue 12 names Chen & Peng's time to rollover: propagate a lateral model with the current
steering and speed held.  The DBC carries no steering angle, so the product's ``trend``
holds the *lateral acceleration's* trend instead.  This asks what a steering signal would
buy, on the recordings of ``ttl_candidates.py`` (60 drives, uncalibrated), which keep the
simulator's road-wheel angle and speed beside the monitor's inputs.

With the road-wheel angle ``delta`` and speed ``v`` held, a bicycle model's lateral
acceleration goes to ``ay_ss = v^2 delta / (L + K v^2)`` (``L`` the wheelbase, ``K`` the
understeer gradient, measured online in quasi-steady cornering and starting at 0), capped
by ``tyre_mu g``, as a first-order lag of time constant ``tau``:
``ay(t) = ay_ss + (ay - ay_ss) exp(-t / tau)``.  The lift is where that reaches the lift's
``ay`` (``1 / gain``, the LTR / ay gain ``trend`` measures).  Variants, each scored by issue
12's rule as ``ttl_candidates.py`` scores (on a lift, warning >= 0.75 s and critical >= 0.2 s
ahead; on a drive peaking below |LTR| 0.75 that lifts nothing, no warning or critical entry):

* ``steer tau T``: the steering-held lift alone;
* ``steer+trend tau T``: the sooner of it and the product's ``trend``;
* ``trend, gain at |ay'| < Q``: the product's ``trend`` with its LTR / ay gain measured only
  in quasi-steady cornering (no steering; ``QuasiSteadyGain``).

    python tools/experiments/ttl_steering.py --out DIR [--seed N] [--vehicles ...]
    python tools/experiments/ttl_steering.py --out DIR --vehicles defender --figure docs/fig_ttl_steering.png

``DIR`` can be one ``ttl_candidates.py`` recorded since the recordings kept the steering
(stop 34); older ones are recorded again.

First it prints, for each lift the rule scores, how long before the lift the steering first
moved (``steering_to_lift``: |road-wheel angle| past 0.3 deg).  Nothing the drive does can
be foreseen before the driver's input that causes it, so that bounds every time to lift's
lead, with a steering signal or without.  On the study's seeds, seed 7 and seed 11 alike
(the manoeuvres' steering does not depend on the seed): the van's j-turns 0.34 / 0.37 s
(+250 kg / unloaded), its loaded fishhook 0.37 s (it lifts in the first swing), the
Defender's j-turns 0.54 / 0.57 s: five lifts per seed set that no warning can precede by
0.75 s, the five ``ttl_separability.py`` finds no monotone rule can meet.  The others: 1.29 s
and more (fishhooks, 80 km/h lane changes, ramps); the constant-radius runs begin in the circle.  The product's ``trend`` is scored beside them.
Measured at stop 34 and at stop 35 (the rule's lift at a true |LTR| of 0.75; ``trend``'s
``critical_ttl_s`` 0.6 s, which the variants inherit), failing issue 12's rule, of 60 (false
warnings on drives that lift nothing):

| seeds: stop 34 -> 35 | ``trend`` (product) | ``steer`` tau 0.15 / 0.25 / 0.35 s | ``steer+trend`` tau 0.25 s | ``trend``, gain at |ay'| < 1 / 2 / 4 m/s^3 |
|---|---|---|---|---|
| the study's (1, lap 2) | 13 (1) -> 12 (1) | 11 (3) / 11 (3) / 16 (3) -> 12 (3) each | 11 (3) -> 12 (3) | 15 (2) each -> 15 / 15 / 13 (2) |
| seed 7, which set nothing | 12 (0) -> 11 (0) | 11 (3) / 11 (3) / 16 (3) -> 12 (3) each | 11 (3) -> 12 (3) | 14 (1) each -> 14 / 14 / 12 (1) |

The steering held meets all four 80 km/h lane changes that lift, by warning from their first
swing on, and warns in the 70 km/h ones, which lift nothing (the Defender's, unloaded and
loaded, and the van's): held, their largest swing's road-wheel angle would take the Defender
to 10.3 m/s^2 against its lift at 8.5.  The driver unwinds within 0.1 s.  The fishhook warns 0.56 s ahead,
not at its first swing: ``trend``'s online LTR / ay gain falls while the roll lags a rising ay
(the lift's ay reads 10.6 m/s^2 there, above the tyres' 9.8).  Measuring that gain only in
quasi-steady cornering (``QuasiSteadyGain``) fails more drives, not fewer.
"""
from __future__ import annotations

import argparse
import math
import pathlib
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from rt.estimation.models import G_MPS2
from rt.stability.warnings import CRITICAL_TTL_S, Level, StabilityMonitor, trend_time_to_lift
from rt.tools.experiments import ttl_candidates as T
from rt.tools.holdout.holdout import WARNING_LEAD_S

TAUS = (0.15, 0.25, 0.35)
QS = (1.0, 2.0, 4.0)                  # m/s^3
STEER_MOVED_RAD = 0.005               # 0.3 deg road-wheel: the steering has left straight ahead


def steer_time_to_lift(ay: float, ay_ss: float, lift_ay: float, tau: float) -> float:
    """Time (s) until ``ay(t) = ay_ss + (ay - ay_ss) exp(-t / tau)`` reaches ``|ay| = lift_ay``; ``inf`` if never."""
    sgn = 1.0 if ay_ss >= 0.0 else -1.0
    target, y = abs(ay_ss), sgn * ay              # toward the held steering's side
    if abs(ay) >= lift_ay:
        return 0.0
    if target <= lift_ay:
        return math.inf
    return -tau * math.log((target - lift_ay) / (target - y))


class SteerHeld(StabilityMonitor):
    """The monitor with ``trend``'s lift from the held steering (``with_trend``: the sooner of the two)."""

    def __init__(self, config, track_m, cg_height_m, *, data: dict, tau: float, with_trend: bool):
        self._delta, self._v, self._L = data["steer_rad"], data["speed_mps"], data["wheelbase_m"]
        self._tau, self._with_trend = tau, with_trend
        super().__init__(config, track_m, cg_height_m)

    def reset(self) -> None:
        super().reset()
        self._k = -1
        self._K = 0.0                                  # understeer gradient, rad per m/s^2

    def step(self, *args):
        self._k += 1                                   # the recording's row: its steering and speed
        return super().step(*args)

    def _trend_lift(self, dt_s, ayf, r):
        trend_f, trend_r = StabilityMonitor._trend_lift(self, dt_s, ayf, r)   # updates the gain, as shipped
        delta, v = float(self._delta[self._k]), float(self._v[self._k])
        if not (math.isfinite(delta) and math.isfinite(v)) or v < 3.0:
            return trend_f, trend_r
        # the understeer gradient in quasi-steady cornering (|ay| > 2, |ay'| < 1 m/s^3; 0.5 Hz)
        if abs(ayf) > 2.0 and abs(self._day) < 1.0 and delta * ayf > 0:
            k_meas = delta / ayf - self._L / (v * v)
            self._K += (1.0 - math.exp(-math.pi * dt_s)) * (min(max(k_meas, -0.002), 0.02) - self._K)
        cap = self.config.tyre_mu * G_MPS2
        ay_ss = v * v * delta / (self._L + self._K * v * v)
        ay_ss = max(-cap, min(cap, ay_ss))
        lift_ay = 1.0 / self._gain if self._gain > 1e-3 else math.inf
        t = steer_time_to_lift(ayf, ay_ss, lift_ay, self._tau)
        if self._with_trend:
            return min(t, trend_f), min(t, trend_r)
        return t, t


class QuasiSteadyGain(StabilityMonitor):
    """``trend`` with its LTR / ay gain measured only while |ay'| < ``qs`` (quasi-steady cornering)."""

    def __init__(self, config, track_m, cg_height_m, *, qs: float):
        self._qs = qs
        super().__init__(config, track_m, cg_height_m)

    def _trend_lift(self, dt_s, ayf, r):
        if abs(ayf) > 2.0 and r.ltr * ayf > 0 and abs(self._day) < self._qs:
            self._gain += (1.0 - math.exp(-math.pi * dt_s)) * (r.ltr / ayf - self._gain)
        ttr = trend_time_to_lift(abs(ayf), self._day if ayf >= 0 else -self._day, abs(r.ltr), self._gain,
                                 self.config.ttl_tau_s, self.config.tyre_mu * G_MPS2)
        return ttr, ttr


def variants() -> dict:
    out = {"trend (product)": None}
    for qs in QS:
        out[f"trend, gain at |ay'| < {qs:g}"] = ("qs", qs)
    for tau in TAUS:
        out[f"steer tau {tau:g}"] = (tau, False)
        out[f"steer+trend tau {tau:g}"] = (tau, True)
    return out


def score(job: tuple) -> tuple[str, list]:
    name, paths = job
    spec = variants()[name]
    rows = []
    for p in paths:
        d = pickle.loads(pathlib.Path(p).read_bytes())
        cfg = T.stability(ttl_model="trend")
        if spec is None:
            rows.append(T.replay(d, cfg))
        elif spec[0] == "qs":
            rows.append(T.replay(d, cfg, monitor=lambda c, B, h, q=spec[1]: QuasiSteadyGain(c, B, h, qs=q)))
        else:
            tau, both = spec
            rows.append(T.replay(d, cfg, monitor=lambda c, B, h, d=d: SteerHeld(c, B, h, data=d, tau=tau,
                                                                                 with_trend=both)))
    return name, rows


def steering_to_lift(d: dict) -> float | None:
    """Seconds from the steering's first movement (|road-wheel angle| > 0.3 deg) to a scored lift.

    No warning caused by the drive can come before the driver's input that causes it, so this
    bounds the lead of any time to lift, with or without a steering signal.  ``None``: the drive
    lifts no wheel the rule scores, or the steering was already turned when the recording began
    (a constant-radius run starts in the circle).
    """
    if not T.rollover_lift({"lift_s": d["lift_s"], "peak_ltr": d["peak_ltr"]}):
        return None
    t, moved = d["t"], np.abs(d["steer_rad"]) > STEER_MOVED_RAD
    if moved[0] or not moved.any():
        return None
    return float(d["lift_s"] - t[np.argmax(moved)])


def traces(d: dict, monitor) -> dict:
    """Per step of a recording: the mapped |LTR|, the shortest predicted lift and the level."""
    n = len(d["x"])
    out = {"ltr": np.empty(n), "ttl": np.empty(n), "level": np.empty(n)}
    for k, r in T.steps(d, T.stability(ttl_model="trend"), monitor):
        out["ltr"][k], out["ttl"][k], out["level"][k] = abs(r.ltr), float(r.ttl_s.min()), r.level
    return out


def figure(paths: list[str], output: str) -> None:
    """The Defender's 70 and 80 km/h lane changes: steering angle, mapped |LTR| and both predictions."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {pathlib.Path(p).stem: p for p in paths}
    # "-70-" and "-80-": with --seed 7 the 60 km/h lane change is "...-change-7"
    names = [n for kmh in (70, 80) for n in by_name
             if n.startswith(f"defender-double-lane-change-{kmh}-") and not n.endswith("loaded")]
    if len(names) != 2:
        raise SystemExit("--figure needs the Defender's unloaded 70 and 80 km/h lane changes among the recordings")
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex="col", gridspec_kw={"height_ratios": [1, 1.4, 1.4]})
    for col, name in enumerate(names):
        d = pickle.loads(pathlib.Path(by_name[name]).read_bytes())
        cfg = T.stability(ttl_model="trend")
        t, delta = d["t"], d["steer_rad"]
        shipped = traces(d, StabilityMonitor)
        held = traces(d, lambda c, B, h: SteerHeld(c, B, h, data=d, tau=0.25, with_trend=False))
        a0, a1, a2 = axes[:, col]
        a0.plot(t, np.degrees(delta), color="k", lw=0.9)
        a1.plot(t, shipped["ltr"], color="k", lw=0.9, label="|LTR| (mapped)")
        for y in (cfg.caution_ltr, cfg.warning_ltr, cfg.critical_ltr):
            a1.axhline(y, color="0.5", ls=":", lw=0.8)
        for tr, label, c in ((shipped, "trend (shipped)", "C0"), (held, "steering held, tau 0.25 s", "C1")):
            ttl = np.where(shipped["level"] == int(Level.INVALID), np.nan, np.minimum(tr["ttl"], 3.0))
            a2.plot(t, ttl, color=c, lw=1.0, label=label)
        on = t[np.argmax(np.abs(delta) > 0.005)]
        crit = cfg.critical_ttl_s if cfg.critical_ttl_s is not None else CRITICAL_TTL_S["trend"]
        for y, lab in ((cfg.warning_ttl_s, "warning"), (crit, "critical")):
            a2.axhline(y, color="0.5", ls=":", lw=0.8)
            a2.text(on - 0.25, y, lab, fontsize=7, color="0.4", va="bottom")
        if d["lift_s"] is not None:
            for ax in (a0, a1, a2):
                ax.axvline(d["lift_s"], color="C3", lw=1.0)
                ax.axvspan(d["lift_s"] - 0.75, d["lift_s"], color="C3", alpha=0.08, lw=0)
            a1.text(d["lift_s"], 1.02, "first lift", color="C3", fontsize=8, rotation=90, va="bottom", ha="right")
        kmh = name.split("-")[4]
        a0.set_title(f"Defender, {kmh} km/h lane change: " + ("no lift" if d["lift_s"] is None else "lifts")
                     + f" (true peak |LTR| {d['peak_ltr']:.2f})", fontsize=10)
        a0.set_xlim(on - 0.3, on + 3.2)
        a1.set_ylim(0, 1.15)
        a2.set_ylim(0, 3.05)
        a2.set_xlabel("time (s)")
        for ax in (a0, a1, a2):
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("road-wheel angle (deg)")
    axes[1, 0].set_ylabel("|LTR|")
    axes[2, 0].set_ylabel("predicted lift (s, 3 = none)")
    axes[2, 0].legend(fontsize=8, loc="center left")
    fig.suptitle("The steering held foresees the 80 km/h lift from the first swing, and one in the 70 km/h lane\n"
                 "change that never comes; trend foresees neither in time (shaded: the 0.75 s before the lift)",
                 fontsize=11)
    fig.tight_layout()
    out = pathlib.Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    T.recording_args(ap)
    ap.add_argument("--figure", metavar="PNG", help="draw the Defender's 70 and 80 km/h lane changes there and stop")
    a = ap.parse_args(argv)
    paths = T.record_all(a)
    if a.figure:
        figure(paths, a.figure)
        return 0
    short = []
    for p in paths:
        d = pickle.loads(pathlib.Path(p).read_bytes())
        s = steering_to_lift(d)
        if s is not None:
            print(f"{d['name']:40s} the steering first moved {s:5.2f} s before the lift", flush=True)
            if s < WARNING_LEAD_S:
                short.append(d["name"])
    print(f"{len(short)} lifts come less than {WARNING_LEAD_S:g} s after the steering first moved: no time to lift, "
          f"with a steering signal or without, can warn of them {WARNING_LEAD_S:g} s ahead: {', '.join(short)}", flush=True)
    with ProcessPoolExecutor(a.jobs) as ex:
        scored = list(ex.map(score, [(n, paths) for n in variants()]))
    for name, rows in scored:
        bad = [(r["drive"], T.verdict(r)) for r in rows if T.verdict(r) != "ok"]
        false = sum(1 for _, v in bad if v == "false warning")
        print(f"{name:22s} fails {len(bad):2d}/{len(rows)} ({false} false warnings); "
              + "; ".join(f"{d}: {v}" for d, v in bad), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
