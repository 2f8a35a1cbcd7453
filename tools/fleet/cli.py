"""``rt fleet``: many vehicles' diagnostics at once (issue 16).

    rt fleet watch [--connect tcp/router:7447] [--json] [--silent-s 3] [--interval 1]

``watch`` subscribes to every vehicle's streams (``rt/*/estimates``, ``stability``,
``health``) and liveliness tokens (``rt/*/alive``) through a router or a peer, and shows
one row per vehicle seen: mass, ``a``, ``l``, rollover level, stale inputs, estimator
resets, the NIS health, diagnostics drops and the age of its last sample.  A vehicle that
goes silent (token gone, or no sample for ``--silent-s``) is marked, not dropped (rules:
``tools/fleet/view.py``).  ``--json``: one JSON object per refresh, ``{"t_s": ..,
"vehicles": [rows]}``, for scripts.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="fleet_command", metavar="{watch}")
    w = s.add_parser("watch", help="a live table of every vehicle seen (or --json snapshots)")
    w.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="a router's (or a controller's) endpoint, repeatable; default tcp/127.0.0.1:7447")
    w.add_argument("--prefix", default="rt")
    w.add_argument("--open-timeout-ms", type=float, default=500.0)
    w.add_argument("--json", action="store_true", help="one JSON snapshot of the table per refresh on stdout")
    w.add_argument("--interval", type=float, default=1.0, help="seconds between refreshes")
    w.add_argument("--silent-s", type=float, default=3.0,
                   help="a vehicle with no sample for this long is marked silent")
    w.add_argument("--count", type=int, help="stop after this many refreshes")
    w.add_argument("--duration", type=float, help="stop after this many seconds")
    w.set_defaults(func=_watch)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _watch(a) -> int:
    import zenoh

    from rt.diag_schema import decode

    from ..diag.cli import _clean, _session
    from .view import FleetView

    if not (a.interval > 0 and math.isfinite(a.interval)):
        print(f"rt fleet watch: --interval {a.interval}: seconds > 0", file=sys.stderr)
        return 2
    try:
        view = FleetView(a.silent_s)
    except ValueError as e:
        print(f"rt fleet watch: --silent-s: {e}", file=sys.stderr)
        return 2
    if not a.connect:
        a.connect = ["tcp/127.0.0.1:7447"]
    try:
        session = _session(a)
    except Exception as e:                        # noqa: BLE001 - zenoh's errors are one exception type
        print(f"rt fleet watch: cannot open zenoh to {a.connect}: {str(e).split(' at /')[0]}", file=sys.stderr)
        return 2
    subs = [session.declare_subscriber(f"{a.prefix}/*/{k}", zenoh.handlers.FifoChannel(8192))
            for k in ("estimates", "stability", "health")]
    alive = session.liveliness().declare_subscriber(f"{a.prefix}/*/alive", history=True,
                                                    handler=zenoh.handlers.FifoChannel(1024))
    print(f"rt fleet watch: listening on {a.prefix}/*/{{estimates,stability,health,alive}} via "
          f"{', '.join(a.connect)}", file=sys.stderr, flush=True)
    tty = sys.stdout.isatty() and not a.json
    t0 = time.monotonic()
    t_end = t0 + a.duration if a.duration else math.inf
    nxt = t0 + a.interval
    shown = bad = lines = 0
    try:
        while time.monotonic() < t_end and (a.count is None or shown < a.count):
            got = False
            for sub in subs:
                while (smp := sub.try_recv()) is not None:
                    got = True
                    key = str(smp.key_expr)
                    try:
                        d = decode(smp.payload.to_bytes())
                    except ValueError as e:
                        bad += 1
                        if bad <= 3:
                            print(f"rt fleet watch: {key}: {e}", file=sys.stderr)
                        continue
                    view.sample(key.split("/")[-2], d["kind"], d, time.monotonic())
            while (tok := alive.try_recv()) is not None:
                got = True
                view.token(str(tok.key_expr).split("/")[-2], tok.kind == zenoh.SampleKind.PUT, time.monotonic())
            now = time.monotonic()
            if now >= nxt:
                nxt += a.interval
                rows = view.rows(now)
                shown += 1
                try:
                    if a.json:
                        sys.stdout.write(json.dumps({"t_s": round(now - t0, 3), "vehicles": [_clean(r) for r in rows]})
                                         + "\n")
                    else:
                        text = _table(rows)
                        if tty and lines:
                            sys.stdout.write(f"\x1b[{lines}F")
                        sys.stdout.write("".join(ln + ("\x1b[K" if tty else "") + "\n" for ln in text))
                        lines = len(text)
                    sys.stdout.flush()
                except BrokenPipeError:
                    break
            if not got:
                time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        for sub in subs:
            sub.undeclare()
        alive.undeclare()
        session.close()
    if bad:
        print(f"rt fleet watch: {bad} sample(s) not decodable", file=sys.stderr)
    return 0 if view.vehicles else 1


def _table(rows: list[dict]) -> list[str]:
    f = lambda v, p: "--" if v is None else f"{v:.{p}f}"                       # noqa: E731
    out = [f"{'vehicle':16s} {'state':6s} {'age s':>6s} {'mass kg':>8s} {'a m':>6s} {'l m':>6s} {'level':8s} "
           f"{'LTR':>5s} {'stale':>5s} {'resets':>6s} {'NIS %':>6s} {'model':8s} {'drops':>5s}"]
    for r in rows:
        nis = None if r["nis_gated_frac"] is None else 100.0 * r["nis_gated_frac"]
        model = "--" if r["model_inadequate"] is None else ("INADEQ." if r["model_inadequate"] else "ok")
        stale = "--" if r["stale_mask"] is None else f"0x{r['stale_mask']:02x}"
        out.append(f"{r['vehicle'][:16]:16s} {r['state'].upper() if r['state'] == 'silent' else r['state']:6s} "
                   f"{f(r['age_s'], 1):>6s} {f(r['sprung_mass_kg'], 0):>8s} {f(r['a_m'], 3):>6s} "
                   f"{f(r['l_m'], 3):>6s} {(r['level'] or '--'):8s} {f(r['ltr'], 2):>5s} {stale:>5s} "
                   f"{str(r['estimator_resets'] if r['estimator_resets'] is not None else '--'):>6s} "
                   f"{f(nis, 1):>6s} {model:8s} {str(r['diag_put_errors'] if r['diag_put_errors'] is not None else '--'):>5s}")
    return out
