"""``rt diag``: watch, record and query a running controller's Zenoh diagnostics.

    rt diag watch  [--vehicle ID] [--connect tcp/127.0.0.1:7447] [--json]
    rt diag record out.jsonl [--vehicle ID] [--duration S]
    rt diag status [--vehicle ID]

A separate process from the controller (a subscriber in the controller's process would
make its puts wait: issue 7).  Peer mode, explicit endpoints, multicast scouting off.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

__all__ = ["add_parser"]


def _session(a, mode: str = "peer"):
    import zenoh

    from rt.config import DiagConfig
    from rt.diagnostics import zenoh_config

    user, pw = getattr(a, "user", None) or "", ""
    if user:
        pw = _password(a)
    cfg = DiagConfig(enabled=True, mode=mode, listen=(), connect=tuple(a.connect), prefix=a.prefix,
                     open_timeout_ms=a.open_timeout_ms, auth_user=user, auth_password=pw).validate("--connect/--prefix")
    return zenoh.open(zenoh_config(cfg, listen=False))


def _password(a) -> str:
    """--password-file (first line), or RT_ZENOH_PASSWORD: never on the command line (ps shows it)."""
    import os

    if getattr(a, "password_file", None):
        return open(a.password_file).readline().strip()
    pw = os.environ.get("RT_ZENOH_PASSWORD", "")
    if not pw:
        raise ValueError("--user needs --password-file FILE (or RT_ZENOH_PASSWORD in the environment)")
    return pw


def auth_args(q) -> None:
    """--user/--password-file: this session's credentials for a router with access control."""
    q.add_argument("--user", help="user name for a router with access control (rt fleet router --users)")
    q.add_argument("--password-file", metavar="FILE", help="the password, first line (or RT_ZENOH_PASSWORD)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("diag", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="diag_command", metavar="{watch,record,status}")

    def common(q):
        q.add_argument("--vehicle", default="*", help="vehicle ID (default: every vehicle)")
        q.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="the controller's (or a router's) endpoint; default tcp/127.0.0.1:7447")
        q.add_argument("--prefix", default="rt")
        q.add_argument("--open-timeout-ms", type=float, default=500.0)
        auth_args(q)

    w = s.add_parser("watch", help="a live terminal view (or --json lines)")
    common(w)
    w.add_argument("--json", action="store_true", help="one JSON object per sample on stdout")
    w.add_argument("--count", type=int, help="stop after this many samples")
    w.add_argument("--duration", type=float, help="stop after this many seconds")
    w.set_defaults(func=_watch)
    r = s.add_parser("record", help="every sample as a JSON line into a file")
    common(r)
    r.add_argument("output")
    r.add_argument("--count", type=int)
    r.add_argument("--duration", type=float)
    r.set_defaults(func=_record)
    st = s.add_parser("status", help="ask the controller's status queryable (version, config digest, counters)")
    common(st)
    st.add_argument("--timeout", type=float, default=2.0)
    st.set_defaults(func=_status)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _fix(a) -> None:
    if not a.connect:
        a.connect = ["tcp/127.0.0.1:7447"]


def _samples(a, on_sample) -> int:
    """Subscribe and hand each decoded sample to ``on_sample``; returns how many arrived."""
    import zenoh

    from rt.diag_schema import decode

    _fix(a)
    try:
        session = _session(a)
    except Exception as e:
        print(f"rt diag: cannot open zenoh to {a.connect}: {str(e).split(' at /')[0]}", file=sys.stderr)
        return -1
    key = f"{a.prefix}/{a.vehicle}/*"
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
    print(f"rt diag: listening on {key} via {', '.join(a.connect)}", file=sys.stderr, flush=True)
    n = bad = 0
    t_end = time.monotonic() + a.duration if a.duration else math.inf
    try:
        while time.monotonic() < t_end and (a.count is None or n < a.count):
            smp = sub.try_recv()
            if smp is None:
                time.sleep(0.005)
                on_sample(None)
                continue
            k = str(smp.key_expr)
            if k.endswith("/status") or k.endswith("/alive"):
                continue
            try:
                d = decode(smp.payload.to_bytes())
            except ValueError as e:
                bad += 1
                if bad <= 3:
                    print(f"rt diag: {k}: {e}", file=sys.stderr)
                continue
            d["key"] = k
            d["vehicle"] = k.split("/")[-2]
            n += 1
            on_sample(d)
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        session.close()
    if bad:
        print(f"rt diag: {bad} sample(s) not decodable", file=sys.stderr)
    return n


def _clean(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _watch(a) -> int:
    if a.json:
        def out(d):
            if d is not None:
                try:
                    sys.stdout.write(json.dumps(_clean(d)) + "\n")
                    sys.stdout.flush()
                except BrokenPipeError:
                    raise KeyboardInterrupt from None
        n = _samples(a, out)
        return 0 if n > 0 else 1
    view: dict[str, dict] = {}
    state = {"next": 0.0, "lines": 0}
    tty = sys.stdout.isatty()
    levels = {0: "none", 1: "CAUTION", 2: "WARNING", 3: "CRITICAL", 7: "invalid"}

    def out(d):
        if d is not None:
            view[(d["vehicle"], d["kind"])] = d
        now = time.monotonic()
        if now < state["next"]:
            return
        state["next"] = now + (0.25 if tty else 5.0)
        lines = []
        for veh in sorted({v for v, _ in view}):
            e, f, s = view.get((veh, "estimates"), {}), view.get((veh, "normal_forces"), {}), view.get((veh, "stability"), {})
            t, h = view.get((veh, "timing"), {}), view.get((veh, "health"), {})
            g = lambda dd, k, p=3: f"{dd[k]:.{p}f}" if k in dd and math.isfinite(dd[k]) else "--"   # noqa: E731
            lines += [
                f"{veh}  t {g(e, 't_s', 1)} s  mass {g(e, 'sprung_mass_kg', 1)} kg ±{g(e, 'sprung_mass_std_kg', 1)}  "
                f"a {g(e, 'a_m')} m  l {g(e, 'l_m')} m  {'valid' if e.get('valid') else 'not valid'}"
                f"{'  FROZEN' if e.get('frozen') else ''}",
                f"   Fz fl {g(f, 'fz_fl_N', 0)} fr {g(f, 'fz_fr_N', 0)} rl {g(f, 'fz_rl_N', 0)} rr {g(f, 'fz_rr_N', 0)} N"
                f"   rollover {levels.get(s.get('level'), '?')}  LTR {g(s, 'ltr', 2)}  margin {g(s, 'margin', 2)}",
                f"   loop: lateness p99 {g(t, 'lateness_p99_us', 0)} us  compute p99 {g(t, 'compute_p99_us', 0)} us  "
                f"overruns {t.get('overruns', '--')}  CPU {g(t, 'cpu_percent', 0)} %  stale 0x{h.get('stale_mask', 0):02x}"
                f"  diag drops {h.get('diag_put_errors', 0)}",
                f"   model: NIS gated {g({'x': 100.0 * h['nis_gated_frac']} if h.get('nis_gated_frac') is not None else {}, 'x', 1)}"
                f" % of steps over 10 s{'  MODEL INADEQUATE (> 5 %)' if h.get('model_inadequate') else ''}"]
        if not lines:
            return
        if tty and state["lines"]:
            sys.stdout.write(f"\x1b[{state['lines']}F")
        sys.stdout.write("".join(ln + ("\x1b[K" if tty else "") + "\n" for ln in lines))
        sys.stdout.flush()
        state["lines"] = len(lines)

    n = _samples(a, out)
    return 0 if n > 0 else 1


def _record(a) -> int:
    f = open(a.output, "w")
    state = {"n": 0, "next": time.monotonic() + 1.0}

    def out(d):
        if d is not None:
            d["recv_unix_s"] = time.time()
            f.write(json.dumps(_clean(d)) + "\n")
            state["n"] += 1
        if time.monotonic() >= state["next"]:
            state["next"] += 1.0
            print(f"rt diag record: {state['n']} samples", file=sys.stderr, flush=True)

    try:
        n = _samples(a, out)
    finally:
        f.close()
    print(f"rt diag record: wrote {max(n, 0)} samples to {a.output}", file=sys.stderr)
    return 0 if n > 0 else 1


def _status(a) -> int:
    _fix(a)
    try:
        session = _session(a)
    except Exception as e:
        print(f"rt diag: cannot open zenoh to {a.connect}: {str(e).split(' at /')[0]}", file=sys.stderr)
        return 2
    key = f"{a.prefix}/{a.vehicle}/status"
    got = 0
    try:
        deadline = time.monotonic() + a.timeout
        while not got and time.monotonic() < deadline:
            for rep in session.get(key, timeout=max(0.2, deadline - time.monotonic())):
                if rep.ok is not None:
                    try:
                        print(json.dumps(json.loads(rep.ok.payload.to_string()), indent=1), flush=True)
                    except BrokenPipeError:      # piped into head
                        pass
                    got += 1
            if not got:
                time.sleep(0.1)       # a controller answers from its loop, once a second
    finally:
        session.close()
    if not got:
        print(f"rt diag: no controller answered on {key} via {', '.join(a.connect)} within {a.timeout:g} s",
              file=sys.stderr)
        return 1
    return 0
