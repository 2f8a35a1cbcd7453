#!/usr/bin/env python3
"""Study (issue 12, not a product path): ``trend``'s lift predicted per axle, not from the overall LTR.

The product's ``trend`` predicts when the overall LTR reaches 1.  A wheel lifts when its
*axle's* LTR reaches 1, and on the van the front axle carries more of the transfer: it
lifts with the overall |LTR| near 0.8, so on its 80 km/h lane changes ``critical`` comes
only 0.01 s before, or 0.02 s after, the lift.  Two variants, each replayed over the same
recordings as ``ttl_candidates.py`` (60 drives, uncalibrated; ``trend`` otherwise as
shipped) and scored by issue 12's rule:

* ``axle``: each axle's own gain ``LTR_axle / ay``, measured online like the overall one;
  each axle's unloading wheel gets its own predicted lift (every level reads it);
* ``axle-critical``: the product's prediction for ``caution`` and ``warning``, and
  ``critical`` also when either axle's prediction is within ``critical_ttl_s``.

    python tools/experiments/ttl_per_axle.py --out DIR [--seed N] [--vehicles ...]

``DIR`` can be one ``ttl_candidates.py`` recorded (its pickles are reused).

Measured (fails issue 12's rule, of 60; false warnings on drives that lift nothing), at stop 34
and at stop 35 (the rule's lift at a true |LTR| of 0.75, ``trend``'s ``critical_ttl_s`` 0.6 s,
which the variants inherit):

| seeds: stop 34 -> 35 | ``trend`` (product) | ``axle`` | ``axle-critical`` |
|---|---|---|---|
| the study's (1, lap 2) | 13 (1) -> 12 (1) | 11 (3) -> 12 (3) | 12 (2) -> 11 (2) |
| seed 7, which set nothing | 12 (0) -> 11 (0) | 10 (2) -> 11 (2) | 11 (1) -> 11 (2) |

``axle`` meets the leads on all four 80 km/h lane changes that lift (the Defender's warned
0.36-0.39 s ahead, now 1.1-1.2 s), but by warning at their first swing, as in every fast lane
change: it warns on 70 km/h lane changes that lift nothing, and on the van's (true peak
|LTR| 0.735) it enters ``critical`` under both variants.  The van's front-axle LTR as the
monitor sees it (15 Hz) reaches 0.93 there (0.99 with +250 kg), against 1.00 on the 80 km/h
ones that lift.  No prediction made 0.75 s ahead separates an axle that peaks at 0.93 from one
that reaches 1, and a false ``critical`` in an ordinary lane change was the issue's first
complaint: the product keeps the overall prediction.
"""
from __future__ import annotations

import argparse
import math
import pathlib
import pickle
import sys

from rt.estimation.models import G_MPS2
from rt.stability.warnings import StabilityMonitor, trend_time_to_lift
from rt.tools.experiments import ttl_candidates as T


class AxleTrend(StabilityMonitor):
    """``trend`` with each axle's own LTR / ay gain and lift."""

    def reset(self) -> None:
        super().reset()
        self._axle_gain = None

    def _trend_lift(self, dt_s, ayf, r):
        if self._axle_gain is None:                  # from the static gain, as the overall one starts
            self._axle_gain = [self._gain, self._gain]
        y, yd = abs(ayf), (self._day if ayf >= 0 else -self._day)
        out = []
        for j, lj in enumerate((r.ltr_front, r.ltr_rear)):
            if abs(ayf) > 2.0 and lj * ayf > 0:
                self._axle_gain[j] += (1.0 - math.exp(-math.pi * dt_s)) * (lj / ayf - self._axle_gain[j])
            out.append(trend_time_to_lift(y, yd, abs(lj), self._axle_gain[j], self.config.ttl_tau_s,
                                          self.config.tyre_mu * G_MPS2))
        return out[0], out[1]


class AxleCritical(AxleTrend):
    """The product's prediction for every level, and ``critical`` when an axle's lift is within ``critical_ttl_s``."""

    def _trend_lift(self, dt_s, ayf, r):
        axle = AxleTrend._trend_lift(self, dt_s, ayf, r)
        overall = StabilityMonitor._trend_lift(self, dt_s, ayf, r)
        crit = self.config.critical_ttl_s
        # an axle's lift within critical_ttl_s reaches the level logic as a lift that close
        return tuple(a if a <= crit else o for a, o in zip(axle, overall))


VARIANTS = {"trend": StabilityMonitor, "axle": AxleTrend, "axle-critical": AxleCritical}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    T.recording_args(ap)
    paths = T.record_all(ap.parse_args(argv))
    tally = {name: [0, 0] for name in VARIANTS}
    for p in paths:
        d = pickle.loads(pathlib.Path(p).read_bytes())
        cfg = T.stability(ttl_model="trend")
        cells = []
        for name, cls in VARIANTS.items():
            r = T.replay(d, cfg, cls)
            v = T.verdict(r)
            tally[name][0] += v != "ok"
            tally[name][1] += v == "false warning"
            cells.append(f"{name}: warning {r['first_warning_s']} critical {r['first_critical_s']} {v}")
        print(f"{d['name']:40s} peak {d['peak_ltr']:.3f} lift {d['lift_s']} | " + " | ".join(cells), flush=True)
    for name, (fails, false) in tally.items():
        print(f"{name}: {fails}/{len(paths)} drives fail issue 12's rule ({false} false warnings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
