"""Does status reporting hold up the loop?  Loop lateness with and without 10 Hz status lines.

    python tools/bench/bench_status.py [--seconds 5] [--pairs 4]

Runs the idle 1 kHz loop (virtual bus, no traffic) alternately alone and with the
supervisor thread of ``rt run`` (rt/service.py) producing a status line every 0.1 s:
percentiles over the ticks since the last line, the line formatted, put on the logging
queue, written by the listener thread (to /dev/null here), plus a watchdog check each
interval.  Alternating A/B pairs in the same run keeps the VM's drift out of the ratio.
A third run of each triple does the same work without waiting for the loop's idle
window (Controller.idle_window), to show what the window buys.  Reports each run's
lateness p50/p99/max and the ratio of the medians of the p99s (issue 13's target:
within 5 %, i.e. a ratio <= 1.05).  No pass/fail: figures only.
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
import platform
import statistics
import sys

import numpy as np

from rt.config import BusConfig, ControllerConfig
from rt.runtime import Controller
from rt.service import Notifier, Supervisor, setup_logging


def one(seconds: float, status_hz: float, k: int, window: bool = True) -> dict:
    ctrl = Controller(ControllerConfig(bus=BusConfig(channel=f"bench-status-{k}")))
    sup = listener = None
    if status_hz:
        log, listener = setup_logging("stderr", name=f"rt-bench-{k}")
        sink = open(os.devnull, "w")
        h = logging.StreamHandler(sink)
        listener.handlers = (h,)

        def snapshot():
            st = ctrl.stats
            return {"ticks": st.ticks, "overruns": st.overruns, "stale_mask": ctrl.stale_mask}

        def line(s, now):
            n = int(1000 / status_hz) + 1
            lp, cp = ctrl.stats.recent_p99_us(n, "lateness"), ctrl.stats.recent_p99_us(n, "compute")
            return f"ticks {s['ticks']} late p99 {lp:.0f} us compute p99 {cp:.0f} us overruns {s['overruns']}"

        sup = Supervisor(Notifier(), 1000.0, snapshot, line, 1.0 / status_hz, log,
                         window=ctrl.idle_window if window else None)
        sup.interval_s = 1.0 / status_hz          # the watchdog check at the status rate too
        sup.start()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        st = ctrl.run(seconds)
    finally:
        gc.enable()
        if sup is not None:
            sup.halt()
            sup.join(2)
            listener.stop()
    ctrl.close()
    p = st.percentiles()
    p["lines"] = sup.pings + sup.missed_pings if sup else 0
    return p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--status-hz", type=float, default=10.0)
    ap.add_argument("--switch-us", type=float, default=None,
                    help="sys.setswitchinterval for the whole run (default: what rt run sets)")
    a = ap.parse_args(argv)
    from rt.config import LoopConfig

    sys.setswitchinterval((a.switch_us if a.switch_us is not None else LoopConfig().gil_switch_us) * 1e-6)
    print(f"Python {platform.python_version()}, NumPy {np.__version__}, {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}; {a.pairs} triples of {a.seconds:g} s, 1 kHz idle loop; "
          f"GIL switch interval {sys.getswitchinterval() * 1e6:.0f} us")
    p99 = {0: [], 1: [], 2: []}
    names = {0: "alone                          ", 1: "status lines in the idle window",
             2: "status lines, no window        "}
    for k in range(a.pairs):
        for mode in (0, 1, 2):
            p = one(a.seconds, a.status_hz if mode else 0.0, 3 * k + mode, window=mode == 1)
            p99[mode].append(p["lateness_p99_us"])
            print(f"  {names[mode]}: lateness p50 {p['lateness_p50_us']:6.1f} p99 {p['lateness_p99_us']:7.1f} "
                  f"max {p['lateness_max_us']:8.0f} us" + (f"  ({p['lines']} supervisor wakes)" if mode else ""),
                  flush=True)
    a0, a1, a2 = (statistics.median(p99[m]) for m in (0, 1, 2))
    print(f"median lateness p99: alone {a0:.1f} us; with {a.status_hz:g} Hz status lines {a1:.1f} us "
          f"(ratio {a1 / a0:.3f}, target <= 1.05); the same without the idle window {a2:.1f} us "
          f"(ratio {a2 / a0:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
