#!/usr/bin/env python3
"""Benchmark: rt replay's timing against its schedule, and its maximum frame rate.

1. The 30 s lap's sensor frames (5 kHz) at real time onto the in-process virtual bus:
   lateness p50/p99/max against the absolute schedule, early sends, stalls.
2. Maximum sustained rate onto the virtual bus (every frame due at once): frames/s with
   no receiver, and with one receiver attached (python-can deep-copies every frame
   into each receiver's queue).  Needed for real time: 5000 frames/s.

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
          f"stalls re-anchored {r['stalls']}")
    n = len(src.t_s)
    zero = np.zeros(n)
    st = play(zero, src.ids, src.payloads, bus)
    print(f"2. max rate, no receiver:  {st.sent / st.wall_s:9.0f} frames/s")
    rx = can.Bus(interface="virtual", channel="bench-replay")
    st = play(zero, src.ids, src.payloads, bus)
    print(f"   max rate, one receiver: {st.sent / st.wall_s:9.0f} frames/s (real time needs 5000)")
    rx.shutdown()
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
