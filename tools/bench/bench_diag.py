#!/usr/bin/env python3
"""Benchmark: Zenoh diagnostics' cost to the loop.

1. Payload encoding for the 30-field estimates sample: struct (what rt uses), msgpack,
   stdlib json.
2. The 1 kHz loop (no CAN traffic, estimator idle) for --seconds each, alternating
   diagnostics off / on / off / on in the same run, with a remote subscriber in another
   process: loop lateness p50/p99/max and put cost p50/p99/max.  Target: loop p99 with
   diagnostics within 5 % of without.

    python tools/bench/bench_diag.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import timeit

import msgpack
import numpy as np

from rt.config import BusConfig, ControllerConfig, DiagConfig
from rt.diag_schema import KINDS, encode, field_codes
from rt.diagnostics import Diagnostics
from rt.runtime import Controller
from rt.tools.ports import free_tcp_port

SUB = r"""
import sys, time, zenoh, json, os
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]])); c.insert_json5("listen/endpoints", "[]")
s = zenoh.open(c)
sub = s.declare_subscriber("rt/**", zenoh.handlers.FifoChannel(10000))
print("ready", flush=True)
n = 0
t_end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < t_end:
    if sub.try_recv() is not None: n += 1
    else: time.sleep(0.001)
print(n, flush=True); os._exit(0)
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args(argv)
    name, fields, fmt = KINDS[1]
    codes = field_codes(1)
    vals = [float(i) * 1.5 if c == "f" else i for i, c in enumerate(codes)]
    d = dict(zip(fields, vals))
    n = 20000
    t_struct = timeit.timeit(lambda: encode(1, 1, 123, vals), number=n) / n * 1e6
    t_msgpack = timeit.timeit(lambda: msgpack.packb(d), number=n) / n * 1e6
    t_json = timeit.timeit(lambda: json.dumps(d).encode(), number=n) / n * 1e6
    print(f"1. encode {len(fields)}-field estimates: struct {t_struct:.2f} us ({len(encode(1, 1, 123, vals))} B), "
          f"msgpack {t_msgpack:.2f} us ({len(msgpack.packb(d))} B), json {t_json:.2f} us ({len(json.dumps(d))} B)")
    port = free_tcp_port()
    dcfg = DiagConfig(enabled=True, vehicle_id="bench", listen=(f"tcp/127.0.0.1:{port}",))
    sub = subprocess.Popen([sys.executable, "-c", SUB, f"tcp/127.0.0.1:{port}", str(4 * a.seconds + 20)],
                           stdout=subprocess.PIPE, text=True)
    results = {"off": [], "on": []}
    puts = []
    ctrls = []
    for i, mode in enumerate(("off", "on", "off", "on")):
        ctrl = Controller(ControllerConfig(bus=BusConfig(channel=f"bench-diag-{i}")))
        diag = None
        if mode == "on":
            diag = Diagnostics(dcfg, ctrl)
            diag.start()
            ctrl.diag = diag
            if i == 1:
                assert sub.stdout.readline().strip() == "ready"
                time.sleep(1.0)
        import gc
        gc.collect()
        gc.freeze()
        gc.disable()
        st = ctrl.run(a.seconds)
        gc.enable()
        k = min(st.ticks, st.lateness_ns.size)
        results[mode].append(st.lateness_ns[100:k] / 1e3)
        if diag is not None:
            puts.append(diag.put_ns[:min(diag._np, diag.put_ns.size)] / 1e3)
            diag.close()
        ctrls.append(ctrl)
        ctrl.close()
    got = int(sub.stdout.readline())
    sub.wait(timeout=60)
    off = np.concatenate(results["off"])
    on = np.concatenate(results["on"])
    p = np.concatenate(puts)
    print(f"2. loop at 1 kHz, {a.seconds:g} s x 2 each, a remote subscriber received {got} samples:")
    for nm, x in (("diagnostics off", off), ("diagnostics on ", on)):
        print(f"   {nm}: lateness p50 {np.percentile(x, 50):6.1f}  p99 {np.percentile(x, 99):7.1f}  "
              f"max {x.max():8.0f} us")
    print(f"   ratio on/off p99: {np.percentile(on, 99) / np.percentile(off, 99):.2f} (target <= 1.05)")
    print(f"   put: n {p.size}, p50 {np.percentile(p, 50):.1f} us, p99 {np.percentile(p, 99):.1f} us, "
          f"max {p.max():.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
