#!/usr/bin/env python3
"""Benchmark (issue 16): a fleet through one ``rt fleet router`` on loopback.

``--vehicles`` publishers (one process each, as vehicles are), each at the controller's
real rates (estimates, normal forces, stability 50 Hz; timing, health 1 Hz), through one
router to one subscriber process.  Printed: samples sent and received per stream, gaps in
the sequence numbers (what DROP lost), end-to-end latency p50/p99 (the publisher's wall
clock in the header's time field against the subscriber's), and the router's CPU.

Part 2 (``--loop-seconds``, 0 to skip): one controller's 1 kHz loop with diagnostics in
client mode through the router, in phases of the same run: diagnostics off (reference),
router healthy, router stopped (killed), router flapping (killed and started again every
``--flap-s``), each ``--loop-cycles`` times, alternating.  Printed: lateness p50/p99/max per phase, the ratio
of each phase's p99 to the healthy one's (target <= 1.05), and the puts and put errors.

    python tools/bench/bench_fleet.py [--vehicles 20] [--seconds 10] [--loop-seconds 5]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import threading
import time
from rt.tools.ports import free_tcp_port

ROOT = pathlib.Path(__file__).resolve().parents[2]
RATES = {1: 50, 2: 50, 3: 50, 4: 1, 5: 1}
QUIET_S = 2.0                      # the subscriber stops this long after the last sample


def _cfg(port: int, user: str = "", password: str = ""):
    import zenoh
    c = zenoh.Config()
    for k, v in (("mode", "client"), ("scouting/multicast/enabled", False),
                 ("connect/endpoints", [f"tcp/127.0.0.1:{port}"])):
        c.insert_json5(k, json.dumps(v))
    if user:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return c


def _body(kind: int, mass: float) -> tuple:
    from rt.diag_schema import KINDS, field_codes
    return tuple(mass if n == "sprung_mass_kg" else (0.0 if c in "fd" else 0)
                 for n, c in zip(KINDS[kind][1], field_codes(kind)))


def publisher(port: int, vid: str, seconds: float, user: str = "", intrude: str = "") -> None:
    """One vehicle at the controller's real rates; its estimates carry ``sprung_mass_kg`` =
    1000 + its number.  ``intrude``: also publish estimates under that other vehicle's key,
    with sequence numbers from 1 000 000 (the router must refuse them)."""
    import zenoh

    from rt.diag_schema import KINDS, encode
    s = zenoh.open(_cfg(port, user, os.environ.get("RT_ZENOH_PASSWORD", "")))
    pubs = {k: s.declare_publisher(f"rt/{vid}/{KINDS[k][0]}", congestion_control=zenoh.CongestionControl.DROP)
            for k in RATES}
    token = s.liveliness().declare_token(f"rt/{vid}/alive")
    other = s.declare_publisher(f"rt/{intrude}/estimates") if intrude else None
    num = int("".join(ch for ch in vid if ch.isdigit()) or 999)
    body = {k: _body(k, 1000.0 + num) for k in RATES}
    seq = dict.fromkeys(RATES, 0)
    t0 = time.monotonic()
    tick = 0
    while time.monotonic() - t0 < seconds:
        for k, hz in RATES.items():
            if tick % (1000 // hz) == 0:
                pubs[k].put(encode(k, seq[k], time.time_ns(), body[k]))
                if other is not None and k == 1:
                    other.put(encode(1, 1_000_000 + seq[k], time.time_ns(), body[k]))
                seq[k] += 1
        tick += 20                                     # 50 Hz ticks: every 20 ms
        nxt = t0 + tick / 1000.0
        time.sleep(max(0.0, nxt - time.monotonic()))
    print(json.dumps({KINDS[k][0]: seq[k] for k in RATES}), flush=True)
    token.undeclare()
    s.close()


def subscriber(port: int, seconds: float, user: str = "") -> None:
    import zenoh

    from rt.diag_schema import HEADER
    s = zenoh.open(_cfg(port, user, os.environ.get("RT_ZENOH_PASSWORD", "")))
    sub = s.declare_subscriber("rt/**", zenoh.handlers.FifoChannel(1 << 16))
    print("ready", flush=True)
    seen: dict[str, list] = {}
    lat = []
    # until the fleet has gone quiet (2 s without a sample once samples came) or `seconds` at
    # most: a fixed window ended before the last of 21 publishers, started together on a
    # loaded 2-core VM, had sent their last samples (CI: 7911 of 8400 received, no gap)
    t_end = time.monotonic() + seconds
    last = None
    while time.monotonic() < t_end:
        smp = sub.try_recv()
        if smp is None:
            if last is not None and time.monotonic() - last > QUIET_S:
                break
            time.sleep(0.0005)
            continue
        last = time.monotonic()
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


def _start_router(env, port: int, extra: list[str] = ()) -> subprocess.Popen:
    r = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "router", "--listen", f"tcp/127.0.0.1:{port}",
                          *extra], env=env, stderr=subprocess.PIPE, text=True)
    r.stderr.readline()                          # "listening on ..."
    return r


def _stop(r: subprocess.Popen | None) -> None:
    if r is not None and r.poll() is None:
        r.kill()
        r.wait(timeout=30)


def flapper(port: int, seconds: float, period: float) -> None:
    """Zenoh's router on ``port`` (the engine ``rt fleet router`` runs, opened in this process so
    that a restart is not a Python start-up) up for ``period`` s, down for ``period`` s, for
    ``seconds``; left down.  Prints how many times it came up."""
    from rt.tools.fleet.router import open_router, router_config

    cfg = router_config([f"tcp/127.0.0.1:{port}"], [])
    t_end = time.monotonic() + seconds
    ups = 0
    while time.monotonic() < t_end:
        r = open_router(cfg)
        ups += 1
        time.sleep(max(0.0, min(period, t_end - time.monotonic())))
        r.close()
        time.sleep(max(0.0, min(period, t_end - time.monotonic())))
    print(ups, flush=True)


def loop_under_router(seconds: float, flap_s: float, cycles: int = 4) -> None:
    import gc

    import numpy as np

    from rt.config import BusConfig, ControllerConfig, DiagConfig
    from rt.diagnostics import Diagnostics
    from rt.runtime import Controller

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    port = free_tcp_port()
    router = _start_router(env, port)
    ctrl = Controller(ControllerConfig(bus=BusConfig(channel="bench-fleet-loop")))
    diag = Diagnostics(DiagConfig(enabled=True, vehicle_id="veh-loop", mode="client", listen=(),
                                  connect=(f"tcp/127.0.0.1:{port}",), retry_s=1.0), ctrl)
    print(f"2. one controller, diagnostics in client mode through the router: {diag.start()}")
    phases = ("off", "healthy", "stopped", "flapping") * cycles
    lat: dict[str, list] = {p: [] for p in phases}
    puts = {p: [0, 0] for p in phases}
    flaps = 0
    gc.collect()
    gc.freeze()
    for ph in phases:
        flap = None
        if ph in ("off", "healthy") and router.poll() is not None:
            router = _start_router(env, port)
        if ph == "stopped":
            _stop(router)
        if ph == "flapping":
            _stop(router)
            flap = subprocess.Popen([sys.executable, __file__, "--role", "flap", "--port", str(port), "--seconds",
                                     str(seconds), "--flap-s", str(flap_s)], env=env, stdout=subprocess.PIPE, text=True)
        time.sleep(1.0 if ph == "healthy" else 0.1)     # the session finds the router again
        ctrl.diag = None if ph == "off" else diag
        n0, p0, e0 = ctrl.stats.ticks, diag.puts, diag.put_errors
        gc.disable()
        ctrl.run(seconds)
        gc.enable()
        n = ctrl.stats.ticks - n0
        lat[ph].append(ctrl.stats.recent(n)[0][100:] / 1e3)
        puts[ph][0] += diag.puts - p0
        puts[ph][1] += diag.put_errors - e0
        if flap is not None:
            flaps += int(flap.communicate(timeout=60)[0].strip() or 0)
    _stop(router)
    diag.close()
    ctrl.close()
    ref = np.percentile(np.concatenate(lat["healthy"]), 99)
    ref_med = np.median([np.percentile(y, 99) for y in lat["healthy"]])
    print(f"   1 kHz loop, {seconds:g} s x {cycles} per phase, alternating; the router was started {flaps} times "
          f"while flapping (every {flap_s:g} s)")
    for ph in ("off", "healthy", "stopped", "flapping"):
        x = np.concatenate(lat[ph])
        p99 = np.percentile(x, 99)
        each = [np.percentile(y, 99) for y in lat[ph]]
        print(f"   {ph:9s}: lateness p50 {np.percentile(x, 50):5.1f}  p99 {p99:6.1f}  max {x.max():7.0f} us, "
              f"p99 / healthy {p99 / ref:.2f}; median of the {len(each)} phases' p99 {np.median(each):6.1f} us, "
              f"/ healthy {np.median(each) / ref_med:.2f} (range {min(each):.1f}-{max(each):.1f}); "
              f"puts {puts[ph][0]}, errors {puts[ph][1]}")


def _read_record(root: pathlib.Path) -> dict:
    """What ``rt fleet record`` wrote: rows and sequence numbers per (vehicle, stream)."""
    import pyarrow.dataset as ds
    out: dict = {}
    for stream_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        t = ds.dataset(stream_dir, format="parquet", partitioning="hive").to_table(columns=["seq", "vehicle"])
        for v, q in zip(t.column("vehicle").to_pylist(), t.column("seq").to_pylist()):
            out.setdefault((v, stream_dir.name), []).append(q)
    return out


def _result(name: str, out: str) -> dict:
    """The JSON result a child printed last, or an error that names the child and shows its output."""
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (IndexError, ValueError):
        raise RuntimeError(f"{name} printed no JSON result; its output ends: {out[-400:]!r}") from None


def fleet_run(a, env, port: int, tmp: pathlib.Path) -> dict:
    """Part 1: the router, the fleet, a subscriber, and with --acl/--record the fleet tools.
    Every child is killed on the way out, whatever happened: a router left running holds
    this process's stdout open, and whoever waits for it would wait forever."""
    children: list[subprocess.Popen] = []
    try:
        return _fleet_run(a, env, port, tmp, children)
    finally:
        for p in children:
            _stop(p)


def _fleet_run(a, env, port: int, tmp: pathlib.Path, children: list) -> dict:
    router_args = []
    sub_user = ""
    ids = [f"veh-{i:03d}" for i in range(a.vehicles)]
    if a.acl:
        users = tmp / "users.txt"
        users.write_text("".join(f"{v}:pw-{v}\n" for v in ids + ["veh-rogue"]) + "eng:pw-eng\nrec:pw-rec\n")
        (tmp / "eng.pw").write_text("pw-eng\n")
        (tmp / "rec.pw").write_text("pw-rec\n")
        router_args = ["--users", str(users), "--readers", "eng,rec"]
        sub_user = "eng"
    router = _start_router(env, port, router_args)
    children.append(router)
    tools = {}
    if a.record:
        login = lambda u: ["--user", u, "--password-file", str(tmp / f"{u}.pw")] if a.acl else []  # noqa: E731
        ep = ["--connect", f"tcp/127.0.0.1:{port}"]
        tools["watch"] = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "watch", "--json", *ep,
                                           *login("eng"), "--interval", "1"], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True)
        tools["record"] = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "record", str(a.record), *ep,
                                            *login("rec"), "--batch-s", "1"], env=env, stdout=subprocess.DEVNULL,
                                           stderr=subprocess.PIPE, text=True)
        children += tools.values()
        for p in tools.values():
            line = p.stderr.readline()
            assert "listening" in line, line
        # read the watcher's snapshots as they come, as a consumer of a JSON-lines stream does: a
        # pipe left unread fills (a 20-vehicle snapshot is ~5 kB a second) and blocks its writes
        w_lines: list[str] = []
        w_reader = threading.Thread(target=lambda: w_lines.extend(iter(tools["watch"].stdout.readline, "")),
                                    daemon=True)
        w_reader.start()
    me = [sys.executable, __file__, "--port", str(port), "--seconds"]
    sub = subprocess.Popen(me + [str(a.seconds + 120.0), "--role", "sub"] + (["--user", sub_user] if sub_user else []),
                           env=dict(env, RT_ZENOH_PASSWORD="pw-eng"), stdout=subprocess.PIPE, text=True)
    children.append(sub)
    assert sub.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    cpu0, w0 = _cpu_s(router.pid), time.monotonic()
    pubs = []
    for v in ids + (["veh-rogue"] if a.acl else []):
        extra = ["--user", v] if a.acl else []
        if v == "veh-rogue":
            extra += ["--intrude", ids[0]]
        pubs.append(subprocess.Popen(me + [str(a.seconds), "--role", "pub", "--id", v, *extra],
                                     env=dict(env, RT_ZENOH_PASSWORD=f"pw-{v}"), stdout=subprocess.PIPE, text=True))
        children.append(pubs[-1])
    sent: dict[str, int] = {}
    sent_per: dict[tuple, int] = {}
    for v, p in zip(ids + ["veh-rogue"], pubs):
        out, _ = p.communicate(timeout=a.seconds + 120)
        for k, n in _result(f"publisher {v}", out).items():
            sent_per[(v, k)] = n
            sent[k] = sent.get(k, 0) + n
    cpu1, w1 = _cpu_s(router.pid), time.monotonic()
    rep = _result("the subscriber", sub.communicate(timeout=a.seconds + 180)[0])
    res = {"vehicles": len(pubs), "seconds": a.seconds, "sent": sent, "received": rep["received"],
           "gaps": rep["gaps"], "lat_p50_us": rep["lat_p50_us"], "lat_p99_us": rep["lat_p99_us"],
           "router_cpu_pct": 100 * (cpu1 - cpu0) / (w1 - w0)}
    if tools:
        time.sleep(2.0)                              # the last batch and a last snapshot
        for p in tools.values():
            p.terminate()
        tools["watch"].wait(timeout=60)
        w_reader.join(timeout=30)
        tools["record"].communicate(timeout=60)
        # every snapshot is one whole line; a last one without its newline was cut by the stop and
        # is counted, any other that does not parse fails the run (naming the child)
        cut = 1 if w_lines and not w_lines[-1].endswith("\n") else 0
        snaps = [_result("rt fleet watch --json", x) for x in w_lines[:len(w_lines) - cut] if x.strip()]
        last = snaps[-1]["vehicles"] if snaps else []
        res["watch"] = {"seen": sorted(r["vehicle"] for r in last), "snapshots": len(snaps), "cut_last_line": cut,
                        "mass": {r["vehicle"]: r["sprung_mass_kg"] for r in last},
                        "states": sorted({r["state"] for r in last})}
        rec = _read_record(pathlib.Path(a.record))
        missing = {f"{v}/{k}": n - len(set(q for q in rec.get((v, k), []) if q < 1_000_000))
                   for (v, k), n in sent_per.items()}
        res["record"] = {"rows": sum(len(x) for x in rec.values()), "vehicles": sorted({v for v, _ in rec}),
                         "missing": {k: n for k, n in missing.items() if n},
                         "duplicates": sum(len(x) - len(set(x)) for x in rec.values()),
                         "intruded_rows": sum(1 for q in rec.get((ids[0], "estimates"), []) if q >= 1_000_000) if ids else 0,
                         "rogue_rows": sum(len(x) for (v, _), x in rec.items() if v == "veh-rogue")}
    router.terminate()
    router.wait(timeout=30)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--acl", action="store_true", help="access control: every vehicle logs in as itself, the "
                    "readers as eng/rec, and one more vehicle (veh-rogue) also publishes under veh-000's prefix")
    ap.add_argument("--record", metavar="DIR", help="also run rt fleet watch --json and rt fleet record DIR, and "
                    "check what they saw against what was sent")
    ap.add_argument("--json", metavar="FILE", help="write part 1's figures as JSON")
    ap.add_argument("--loop-seconds", type=float, default=2.0, help="part 2's phase length (0: skip part 2)")
    ap.add_argument("--flap-s", type=float, default=0.25, help="part 2: the router is up, then down, this long")
    ap.add_argument("--loop-cycles", type=int, default=8, help="part 2: times each phase comes round")
    ap.add_argument("--role", choices=("pub", "sub", "flap"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    ap.add_argument("--user", default="", help=argparse.SUPPRESS)
    ap.add_argument("--intrude", default="", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "pub":
        publisher(a.port, a.id, a.seconds, a.user, a.intrude)
        return 0
    if a.role == "sub":
        subscriber(a.port, a.seconds, a.user)
        return 0
    if a.role == "flap":
        flapper(a.port, a.seconds, a.flap_s)
        return 0
    import tempfile
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        res = fleet_run(a, env, free_tcp_port(), pathlib.Path(tmp))
    rate = sum(res["sent"].values()) / a.seconds
    print(f"1. Python {sys.version.split()[0]}, {os.cpu_count()} cores; {res['vehicles']} vehicles x 5 streams "
          f"(3 at 50 Hz, 2 at 1 Hz) for {a.seconds:g} s through one rt fleet router on loopback"
          f"{' with access control' if a.acl else ''}: {rate:.0f} samples/s offered")
    for k in res["sent"]:
        print(f"   {k:14s} sent {res['sent'][k]:7d}  received {res['received'].get(k, 0):7d}")
    print(f"   sequence gaps (lost under DROP): {res['gaps']}; end-to-end latency p50 {res['lat_p50_us']:.0f} us, "
          f"p99 {res['lat_p99_us']:.0f} us; router CPU {res['router_cpu_pct']:.0f} % of one core")
    if "record" in res:
        r, w = res["record"], res["watch"]
        print(f"   rt fleet watch saw {len(w['seen'])} vehicles ({', '.join(w['states'])}); rt fleet record wrote "
              f"{r['rows']} rows of {len(r['vehicles'])} vehicles, missing {sum(r['missing'].values())}, "
              f"duplicates {r['duplicates']}; samples under another vehicle's prefix recorded: {r['intruded_rows']}")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    if a.loop_seconds > 0:
        loop_under_router(a.loop_seconds, a.flap_s, a.loop_cycles)
    return 0


if __name__ == "__main__":
    sys.exit(main())
