#!/usr/bin/env python3
"""Study (issue 12, not a product path): the estimator's convergence test, a window against an EMA.

Until stop 33 a parameter was converged when its spread was small and ``|mean - EMA(mean)|``
was within ``conv_drift``, the EMA's time constant ``conv_window_s`` (1 s).  After the
first updates move a corner mass ~110 kg from the prior, that difference decays as
``110 e^(-t / 1 s)`` and reaches 2 kg ~4 s later: the monitor said ``invalid`` for the
first 3-6 s of every drive (8 s on the laps), and three 80 km/h lane changes lifted a
wheel at 4.7 s, before it could judge.  The product's test now (``window``): the mean has
stayed within ``conv_drift`` of its current value over the last ``conv_window_s`` (its
20 Hz samples).  For a steady drift it asks the same (slope x window); it forgets a jump
one window later.

``--rules ema`` patches the former rule back into the numpy estimator (its EMA sampled at
the 20 Hz of the test here, at 100 Hz before: the same 1 s time constant); ``window`` is
the product.  Both record the 60 drives of ``ttl_candidates.py`` and score the monitor with
``trend`` by issue 12's rule.

    python tools/experiments/convergence_window.py --out DIR [--rules ema window] [--seed N]

Measured at stop 33 (product EMA rule at 100 Hz against the window; valid from, median; the rule's
lift then at a true |LTR| of 0.9 and ``critical_ttl_s`` 0.3 s, both changed at stop 35):

| seeds | valid from, manoeuvres / constant radius / laps | fail issue 12's rule (false warnings) |
|---|---|---|
| the study's (1, lap 2), EMA | 4.35 / 4.55 / 8.25 s | 12 (0) |
| the study's, window | 1.25 / 2.60 / 4.83 s | 13 (1) |
| seed 7, which set nothing: window | 1.30 / 2.30 / 5.18 s | 12 (0) |

The drives the window brings into reach still miss the leads: the Defender's 80 km/h lane
changes warn 0.36-0.39 s ahead, the van's warn 1.2 s ahead but go critical 0.01 s ahead /
0.02 s after the lift.  The loaded Defender's constant radius is never valid under either
rule (its left corners are never excited).  The one false warning is the loaded Defender's
70 km/h lane change of seed 1 (true peak |LTR| 0.743): the map reads 0.753 at 5.2 s, which
the EMA rule did not see because it was still ``invalid`` there (valid from 5.6 s).
"""
from __future__ import annotations

import argparse
import math
import pathlib
import pickle
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from rt.tools.experiments import ttl_candidates as T


def use_ema_rule() -> None:
    """Patch the former EMA convergence test into the numpy estimator (this process only)."""
    from rt.estimation import gpc_ekf as G

    if getattr(G.RegressionGpcEkf, "_ema_rule", False):
        return
    orig_reset = G.RegressionGpcEkf.reset

    def reset(self):
        orig_reset(self)
        self._ema_mean = self._mean.copy()              # the EMA starts at the prior

    def refresh(self):
        r, cfg = self.result, self.config
        lam = math.exp(-cfg.dt_s * cfg.excite_every / cfg.conv_window_s)
        self._ema_mean = lam * self._ema_mean + (1.0 - lam) * self._mean
        r.converged[:] = (np.abs(self._mean - self._ema_mean) <= self._conv_drift) & (r.std <= self._conv_std)
        hit = bool(np.any(self._mean <= self._lower) or np.any(self._mean >= self._upper))
        self._bound_flag = G._BOUND_HIT if hit else 0

    G.RegressionGpcEkf.reset = reset
    G.RegressionGpcEkf._refresh_convergence = refresh
    G.RegressionGpcEkf._ema_rule = True


def record(job: tuple) -> str:
    rule, inner = job
    if rule == "ema":
        use_ema_rule()
    return T.record(inner)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    T.recording_args(ap)
    ap.add_argument("--rules", nargs="+", default=["ema", "window"], choices=("ema", "window"))
    a = ap.parse_args(argv)
    for rule in a.rules:
        jobs = [(rule, job) for job in T.drive_jobs(a, pathlib.Path(a.out) / rule)]
        # a fresh pool per rule: the patch must not leak into the other rule's workers
        with ProcessPoolExecutor(a.jobs) as ex:
            paths = list(ex.map(record, jobs))
        fails, false, starts = 0, 0, []
        for p in paths:
            d = pickle.loads(pathlib.Path(p).read_bytes())
            r = T.replay(d, T.stability(ttl_model="trend"))
            v = T.verdict(r)
            valid = d["x"][:, 14] > 0.5
            t0 = float(d["t"][np.argmax(valid)]) if valid.any() else math.nan
            if math.isfinite(t0):
                starts.append(t0)
            fails += v != "ok"
            false += v == "false warning"
            print(f"{rule:6s} {d['name']:42s} valid from {t0:6.2f} s  lift {d['lift_s']}  "
                  f"warning/critical lead {r['warning_lead_s']} / {r['critical_lead_s']}: {v}", flush=True)
        print(f"{rule}: {fails}/{len(paths)} drives fail issue 12's rule ({false} false warnings); valid from "
              f"median {statistics.median(starts):.2f} s, never on {len(paths) - len(starts)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
