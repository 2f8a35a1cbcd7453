#!/usr/bin/env python3
"""Benchmark (issue 16): a fleet through one ``rt fleet router`` on loopback.

``--vehicles`` publishers (one process each, as vehicles are), each at the controller's
real rates (estimates, normal forces, stability 50 Hz; timing, health 1 Hz), through one
router to one subscriber process.  Printed: samples sent and received per stream, gaps in
the sequence numbers (what DROP lost), end-to-end latency p50/p99 (the publisher's wall
clock in the header's time field against the subscriber's), and the router's CPU.

    python tools/bench/bench_fleet.py [--vehicles 20] [--seconds 10]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
RATES = {1: 50, 2: 50, 3: 50, 4: 1, 5: 1}


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _cfg(port: int):
    import zenoh
    c = zenoh.Config()
    for k, v in (("mode", "client"), ("scouting/multicast/enabled", False),
                 ("connect/endpoints", [f"tcp/127.0.0.1:{port}"])):
        c.insert_json5(k, json.dumps(v))
    return c


def publisher(port: int, vid: str, seconds: float) -> None:
    import zenoh

    from rt.diag_schema import KINDS, encode
    s = zenoh.open(_cfg(port))
    pubs = {k: s.declare_publisher(f"rt/{vid}/{KINDS[k][0]}", congestion_control=zenoh.CongestionControl.DROP)
            for k in RATES}
    body = {k: tuple(0 for _ in KINDS[k][1]) for k in RATES}
    seq = dict.fromkeys(RATES, 0)
    t0 = time.monotonic()
    tick = 0
    while time.monotonic() - t0 < seconds:
        for k, hz in RATES.items():
            if tick % (1000 // hz) == 0:
                pubs[k].put(encode(k, seq[k], time.time_ns(), body[k]))
                seq[k] += 1
        tick += 20                                     # 50 Hz ticks: every 20 ms
        nxt = t0 + tick / 1000.0
        time.sleep(max(0.0, nxt - time.monotonic()))
    print(json.dumps({KINDS[k][0]: seq[k] for k in RATES}), flush=True)
    s.close()


def subscriber(port: int, seconds: float) -> None:
    import zenoh

    from rt.diag_schema import HEADER
    s = zenoh.open(_cfg(port))
    sub = s.declare_subscriber("rt/**", zenoh.handlers.FifoChannel(1 << 16))
    print("ready", flush=True)
    seen: dict[str, list] = {}
    lat = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        smp = sub.try_recv()
        if smp is None:
            time.sleep(0.0005)
            continue
        now = time.time_ns()
        b = smp.payload.to_bytes()
        _, _, kind, seq, t_ns = HEADER.unpack_from(b)
        seen.setdefault(str(smp.key_expr), []).append(seq)
        lat.append((now - t_ns) / 1e3)
    import numpy as np
    gaps = sum(max(v) - min(v) + 1 - len(set(v)) for v in seen.values())
    per = {}
    for k, v in seen.items():
        per[k.split("/")[-1]] = per.get(k.split("/")[-1], 0) + len(v)
    print(json.dumps({"received": per, "keys": len(seen), "gaps": gaps,
                      "lat_p50_us": float(np.percentile(lat, 50)) if lat else None,
                      "lat_p99_us": float(np.percentile(lat, 99)) if lat else None}), flush=True)
    s.close()


def _cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().split(")")[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--role", choices=("pub", "sub"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "pub":
        publisher(a.port, a.id, a.seconds)
        return 0
    if a.role == "sub":
        subscriber(a.port, a.seconds)
        return 0
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    port = _port()
    router = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              env=env, stderr=subprocess.PIPE, text=True)
    router.stderr.readline()
    me = [sys.executable, __file__, "--port", str(port), "--seconds"]
    sub = subprocess.Popen(me + [str(a.seconds + 6.0), "--role", "sub"], env=env, stdout=subprocess.PIPE, text=True)
    assert sub.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    cpu0, w0 = _cpu_s(router.pid), time.monotonic()
    pubs = [subprocess.Popen(me + [str(a.seconds), "--role", "pub", "--id", f"veh-{i:03d}"], env=env,
                             stdout=subprocess.PIPE, text=True) for i in range(a.vehicles)]
    sent: dict[str, int] = {}
    for p in pubs:
        out, _ = p.communicate(timeout=a.seconds + 120)
        for k, v in json.loads(out.strip().splitlines()[-1]).items():
            sent[k] = sent.get(k, 0) + v
    cpu1, w1 = _cpu_s(router.pid), time.monotonic()
    rep = json.loads(sub.communicate(timeout=a.seconds + 120)[0].strip().splitlines()[-1])
    router.terminate()
    router.wait(timeout=30)
    rate = sum(sent.values()) / a.seconds
    print(f"Python {sys.version.split()[0]}, {os.cpu_count()} cores; {a.vehicles} vehicles x 5 streams "
          f"(3 at 50 Hz, 2 at 1 Hz) for {a.seconds:g} s through one rt fleet router on loopback: "
          f"{rate:.0f} samples/s offered")
    for k in sent:
        print(f"   {k:14s} sent {sent[k]:7d}  received {rep['received'].get(k, 0):7d}")
    print(f"   sequence gaps (lost under DROP): {rep['gaps']}; end-to-end latency p50 {rep['lat_p50_us']:.0f} us, "
          f"p99 {rep['lat_p99_us']:.0f} us; router CPU {100 * (cpu1 - cpu0) / (w1 - w0):.0f} % of one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
