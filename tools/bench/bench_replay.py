#!/usr/bin/env python3
"""Benchmark: rt replay's timing against its schedule, and its maximum frame rate.

1. The 30 s lap's sensor frames (5 kHz) at real time onto the in-process virtual bus:
   lateness p50/p99/max against the absolute schedule, early sends, stalls.
2. Maximum sustained rate onto the virtual bus (every frame due at once): frames/s with
   no receiver, and with one receiver attached (python-can deep-copies every frame
   into each receiver's queue).  Needed for real time: 5000 frames/s.
3. One 15 ms stall (the process descheduled) 2 s into the same frames, under each stall
   policy: lateness against the log's own timestamps afterwards (p99, the last frame's,
   frames more than 1 ms behind), how long the catch-up took, and the closest two sends
   came during it (the burst's density).

    python tools/bench/bench_replay.py [--seconds 10]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys

import can
import numpy as np

from rt.tools.replay.cli import load_source
from rt.tools.replay.player import play

LOG = pathlib.Path(__file__).resolve().parents[2] / "tests" / "data" / "lap_30s.csv.gz"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of the lap to replay at real time")
    a = ap.parse_args(argv)
    print(f"Python {platform.python_version()}, python-can {can.__version__}, {os.cpu_count()} cores")
    src = load_source(LOG, end_s=a.seconds)
    bus = can.Bus(interface="virtual", channel="bench-replay")
    st = play(src.t_s, src.ids, src.payloads, bus)
    r = st.report()
    print(f"1. real time, {r['sent']} frames in {r['wall_s']:.2f} s: lateness p50 {r['lateness_p50_us']:.1f} us, "
          f"p99 {r['lateness_p99_us']:.1f} us, max {r['lateness_max_us']:.0f} us; early (>10 us) {r['early_over_10us']}; "
          f"stalls {r['stalls']}")
    n = len(src.t_s)
    zero = np.zeros(n)
    st = play(zero, src.ids, src.payloads, bus, stall_policy="burst")    # as fast as it goes
    print(f"2. max rate, no receiver:  {st.sent / st.wall_s:9.0f} frames/s")
    rx = can.Bus(interface="virtual", channel="bench-replay")
    st = play(zero, src.ids, src.payloads, bus, stall_policy="burst")    # as fast as it goes
    print(f"   max rate, one receiver: {st.sent / st.wall_s:9.0f} frames/s (real time needs 5000)")
    rx.shutdown()
    print("3. one 15 ms stall at 2 s, against the log's own timestamps:")
    k = int(np.searchsorted(src.t_s, 2.0))
    for pol in ("catchup", "reanchor", "burst"):
        sb = _Stall(bus, k, 0.015)
        st = play(src.t_s, src.ids, src.payloads, sb, stall_policy=pol)
        sb.shutdown()
        r = st.report()
        beh = st.behind_log_us[: st.sent]
        after = beh[k:]
        ok = np.nonzero(after < 1000.0)[0]
        rec = (src.t_s[k + ok[0]] - src.t_s[k]) * 1e3 if ok.size else float("nan")
        gap = f"{st.min_gap_us:6.0f} us" if np.isfinite(st.min_gap_us) else "     -"
        print(f"   {pol:8s}: behind the log p99 {r['behind_log_p99_us'] / 1e3:6.2f} ms, last frame "
              f"{r['behind_log_last_us'] / 1e3:6.2f} ms, {r['frames_over_1ms_behind_log']:6d} frames > 1 ms behind; "
              f"back within 1 ms after {rec:6.1f} ms; closest sends {gap}; stalls {r['stalls']}, "
              f"re-anchors {r['reanchors']}")
    bus.shutdown()
    return 0


class _Stall(can.BusABC):
    """Passes frames on; the ``at``-th send stalls ``s`` seconds (as a descheduled process)."""

    def __init__(self, bus, at: int, s: float) -> None:
        super().__init__(channel="stall")
        self.bus, self.at, self.s, self.n = bus, at, s, 0

    def send(self, msg, timeout=None):
        self.n += 1
        if self.n == self.at:
            import time
            time.sleep(self.s)
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        return None, False


if __name__ == "__main__":
    sys.exit(main())
