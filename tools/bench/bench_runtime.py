#!/usr/bin/env python3
"""Benchmark: the CAN runtime's per-tick compute and loop timing.

1. Compute with full sensor traffic, in lockstep on the in-process virtual bus
   (30 s lap, 5 sensor frames per tick): decode + estimate + map + stability +
   encode, p50/p99/max per tick; baselines in the same run: the Pipeline alone on
   the same rows (no CAN), and everything again on the numpy reference path
   (``--backend numpy``) against the compiled kernel.  Target: compute p99 <= 150 us.
2. The real-time loop (absolute deadlines, 1 kHz) for a few seconds: idle, and with
   a busy Python thread in the same process (the GIL effect the issue asks to
   measure): lateness p50/p99/max, compute, CPU %.  Target: lateness p99 <= 100 us.
3. With --udp (root; runs inside ``unshare -n``): ``rt run`` and ``rt replay`` as two
   processes on udp_multicast with the lap at real time: the controller's own
   figures from its summary.

These VMs pause for tens of ms now and then: max is reported, never gated.

    python tools/bench/bench_runtime.py [--seconds 5] [--udp]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import threading
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar  # noqa: E402
from rt.drivers.codec import Codec  # noqa: E402
from rt.logio import read_log  # noqa: E402
from rt.pipeline import Pipeline  # noqa: E402
from rt.tools.ports import can_unshare_net  # noqa: E402
from rt.runtime import Controller  # noqa: E402
from rt.tools.replay.encode import encode_log  # noqa: E402
from rt.tools.replay.lockstep import run_lockstep  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
LOG = ROOT / "tests" / "data" / "lap_30s.csv.gz"


def _pct(a) -> str:
    a = np.asarray(a, dtype=float)
    return f"p50 {np.percentile(a, 50):6.1f}  p99 {np.percentile(a, 99):6.1f}  max {a.max():8.0f} us"


def compute_lockstep(backend: str) -> dict:
    log = read_log(LOG)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar), bus=BusConfig(channel="bench-lockstep"))
    codec = Codec()
    ft = encode_log(log, codec)
    ctrl = Controller(cfg, codec=codec, backend=backend)
    times = []
    tick = ctrl.tick
    perf = time.perf_counter_ns

    def timed(t):
        c = perf()
        tick(t)
        times.append(perf() - c)

    ctrl.tick = timed
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        run_lockstep(ctrl, ft)
    finally:
        gc.enable()
    ctrl.close()
    tick_us = np.array(times[100:]) / 1e3
    # the same ticks with the frames handed over as (id, data) tuples, which is what the
    # raw SocketCAN path returns (minus its recv syscall): the virtual bus's share
    from rt.drivers.bus import BusStats

    class _ListLink:
        def __init__(self):
            self.q, self.i, self.stats = [], 0, BusStats()

        def recv_nowait(self):
            if self.i < len(self.q):
                self.i += 1
                return self.q[self.i - 1]
            return None

        def send(self, msg):
            self.stats.tx_frames += 1
            return True

        def service(self, now):
            pass

        def report(self):
            return self.stats.as_dict()

        def close(self):
            pass

    link = _ListLink()
    ctrl2 = Controller(cfg, link=link, codec=Codec(), backend=backend)
    ids, ts = ft.ids.tolist(), ft.t_s.tolist()
    pl = [ft.payload(i) for i in range(len(ft))]
    j, n = 0, len(ft)
    times2 = []
    gc.collect()
    gc.disable()
    try:
        for k in range(int(ts[-1] * 1000) + 1):
            t = k * 0.001
            while j < n and ts[j] <= t + 1e-9:
                link.q.append((ids[j], pl[j]))
                j += 1
            c = perf()
            ctrl2.tick(t)
            times2.append(perf() - c)
    finally:
        gc.enable()
    list_us = np.array(times2[100:]) / 1e3
    # baseline: the pipeline alone on the same rows
    from rt.tools.analysis.analyze import _held
    from rt.logio import CORNERS
    names = ([f"strut_force_{c}_N" for c in CORNERS] + [f"az_body_{c}_mps2" for c in CORNERS] + ["ax_mps2", "ay_mps2"]
             + [f"az_unsprung_{c}_mps2" for c in CORNERS] + [f"strut_disp_{c}_m" for c in CORNERS] + ["yaw_rate_radps"]
             + ["speed_mps"])
    arr, first = _held(log, names)
    pipe = Pipeline(cfg, backend=backend)
    rows = [(r[4:10].copy(), r[0:4].copy(), r[10:14].copy(), r[14:18].copy(), float(r[18]), float(r[19]))
            for r in arr[first:]]

    def step_us(p: Pipeline) -> np.ndarray:
        out = []
        gc.collect()
        gc.disable()
        try:
            for u, z, azu, d, yaw, speed in rows:
                c = perf()
                p.step(u, z, azu, d, 0.001, True, yaw, speed)
                out.append(perf() - c)
        finally:
            gc.enable()
        return np.array(out[100:]) / 1e3

    base_us = step_us(pipe)
    # the same step with fewer model terms: without the speed's term (16 parameters, [estimator]
    # aero_pitch = false), without strut friction too (12, strut_friction = false) and without the
    # body-inertia terms (9, body_inertia = false)
    import dataclasses

    from rt.estimation import hfltm_config
    base16_us = step_us(Pipeline(dataclasses.replace(cfg, estimator=hfltm_config(
        "sqrt", body_inertia=True, strut_friction=True, warp_std_N=1000.0)), backend=backend))
    base12_us = step_us(Pipeline(dataclasses.replace(cfg, estimator=hfltm_config("sqrt", body_inertia=True)),
                                 backend=backend))
    base9_us = step_us(Pipeline(dataclasses.replace(cfg, estimator=hfltm_config("sqrt", body_inertia=False)),
                                backend=backend))
    print(f"1. per-tick compute, full sensor traffic (5 frames/tick), lockstep on the virtual bus; "
          f"Pipeline backend {pipe.backend}:")
    print(f"   controller tick (drain+decode+estimate+map+stability+encode+send): {_pct(tick_us)}")
    print(f"   the same, frames handed over as tuples (raw-socket path, no syscall): {_pct(list_us)}")
    print(f"   baseline, Pipeline.step alone on the same rows:                     {_pct(base_us)}")
    p50 = lambda x: np.percentile(x, 50)                                   # noqa: E731
    print(f"   the same without the speed's term (16 parameters):                   {_pct(base16_us)}")
    print(f"   the same without strut friction too (12 parameters):                 {_pct(base12_us)}")
    print(f"   the same without the body-inertia terms too (9 parameters):          {_pct(base9_us)}"
          f"   ({pipe.estimator.n}/12: p50 {p50(base_us) / p50(base12_us):.2f}, {pipe.estimator.n}/9: "
          f"{p50(base_us) / p50(base9_us):.2f}; target p50 <= 10 us)")
    print(f"   ratio tick/baseline: p50 {np.percentile(tick_us, 50) / np.percentile(base_us, 50):.2f}, "
          f"p99 {np.percentile(tick_us, 99) / np.percentile(base_us, 99):.2f}   (target compute p99 <= 150 us)")
    return {"tick": tick_us, "list": list_us, "pipe": base_us}


def realtime(seconds: float, busy: bool) -> dict:
    cfg = ControllerConfig(bus=BusConfig(channel=f"bench-rt-{int(busy)}"))
    ctrl = Controller(cfg)
    stop = threading.Event()
    th = None
    if busy:
        def spin():
            x = 0
            while not stop.is_set():
                x += 1            # pure-Python work: holds the GIL for its switch interval
        th = threading.Thread(target=spin, daemon=True)
        th.start()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        st = ctrl.run(seconds)
    finally:
        gc.enable()
        stop.set()
        if th is not None:
            th.join()
    ctrl.close()
    p = st.percentiles()
    p.update(overruns=st.overruns, ticks=st.ticks, cpu_percent=st.cpu_percent)
    return p


def udp(seconds: float) -> dict | None:
    if not can_unshare_net():
        print("3. skipped: 'unshare -n' not permitted (or no 'ip')")
        return None
    with tempfile.TemporaryDirectory() as d:
        script = f"""
set -e
ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo
{sys.executable} -m rt.cli run --interface udp_multicast --status-every 0 --summary-json {d}/run.json 2>/dev/null &
P=$!
sleep 2.5
{sys.executable} -m rt.cli replay {LOG} --interface udp_multicast --no-progress --end {seconds} \
    --report-json {d}/rep.json 2>/dev/null
kill -TERM $P; wait $P
"""
        subprocess.run(["unshare", "-n", "sh", "-c", script], check=True, cwd=ROOT)
        s = json.load(open(f"{d}/run.json"))
        r = json.load(open(f"{d}/rep.json"))
    return {"controller": s, "replay": r}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="wall seconds per real-time run")
    ap.add_argument("--udp", action="store_true", help="also run controller + replay as two processes (root)")
    a = ap.parse_args(argv)
    print(f"Python {platform.python_version()}, NumPy {np.__version__}, {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}")
    res = {b: compute_lockstep(b) for b in ("compiled", "numpy")}
    c, n = res["compiled"], res["numpy"]
    print("   compiled kernel against the numpy path (numpy / compiled), p50 and p99: "
          + "; ".join(f"{k} {np.percentile(n[k], 50) / np.percentile(c[k], 50):.1f}x, "
                      f"{np.percentile(n[k], 99) / np.percentile(c[k], 99):.1f}x"
                      for k in ("tick", "list", "pipe")))
    print(f"2. real-time loop at 1 kHz for {a.seconds:g} s, no traffic (target lateness p99 <= 100 us):")
    for busy in (False, True):
        p = realtime(a.seconds, busy)
        print(f"   {'with a busy Python thread' if busy else 'alone                    '}: lateness p50 "
              f"{p['lateness_p50_us']:6.1f} p99 {p['lateness_p99_us']:7.1f} max {p['lateness_max_us']:8.0f} us; "
              f"compute p99 {p['compute_p99_us']:6.1f} us; overruns {p['overruns']}; CPU {p['cpu_percent']:.0f} %")
    if a.udp:
        r = udp(min(a.seconds * 4, 30.0))
        if r:
            s, rep = r["controller"], r["replay"]
            print("3. two processes on udp_multicast (netns), lap at real time:")
            print(f"   controller: compute p50 {s['compute_p50_us']:.1f} p99 {s['compute_p99_us']:.1f} us; lateness p50 "
                  f"{s['lateness_p50_us']:.1f} p99 {s['lateness_p99_us']:.1f} max {s['lateness_max_us']:.0f} us; "
                  f"overruns {s['overruns']} of {s['ticks']} ticks; CPU {s['cpu_percent']:.0f} %; "
                  f"frozen ticks {s['frozen_ticks']}")
            print(f"   replay: {rep['sent']} frames, lateness p50 {rep.get('lateness_p50_us', 0):.1f} "
                  f"p99 {rep.get('lateness_p99_us', 0):.1f} us, stalls {rep['stalls']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
