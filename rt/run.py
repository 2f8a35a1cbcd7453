"""``rt run``: the controller on a CAN bus until SIGINT/SIGTERM (or ``--duration``)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys

from .config import INTERFACES, ConfigError, load_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the controller on a CAN bus (frames in, warnings out)",
        description="Run the fixed-rate controller: read strut and IMU frames (dbc/rt.dbc), estimate mass, "
                    "CG and roll/pitch centres, map tyre normal forces and send STABILITY, NORMAL_FORCES, "
                    "ESTIMATES_* and CONTROLLER_STATUS frames. Stops cleanly on Ctrl-C / SIGTERM. "
                    "Example: rt run --config config/defender110.toml --interface socketcan --channel can0",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", help="controller TOML (vehicle, calibration, estimator, stability, bus, loop); "
                                    "omitted: built-in defaults for the simulator's Defender-like vehicle")
    p.add_argument("--interface", choices=INTERFACES, help="override [bus].interface")
    p.add_argument("--channel", help="override [bus].channel (can0, vcan0, a virtual channel, a multicast group)")
    p.add_argument("--rate-hz", type=float, help="override [loop].rate_hz")
    p.add_argument("--time-scale", type=float, help="override [loop].time_scale (drive s per wall s; "
                                                     "0.05 lets a slow VM keep up)")
    p.add_argument("--duration", type=float, help="stop after this many wall seconds (default: until signalled)")
    p.add_argument("--status-every", type=float, default=5.0, help="seconds between status lines on stderr; 0 = off")
    p.add_argument("--summary-json", help="write the final counters, timing and estimates to this file")
    d = p.add_mutually_exclusive_group()
    d.add_argument("--diag", dest="diag", action="store_true", default=None,
                   help="publish Zenoh diagnostics (overrides [diagnostics].enabled)")
    d.add_argument("--no-diag", dest="diag", action="store_false", help="no Zenoh diagnostics")
    p.add_argument("--vehicle-id", help="override [diagnostics].vehicle_id (Zenoh keys rt/<vehicle_id>/...)")
    p.add_argument("--diag-listen", action="append", metavar="ENDPOINT",
                   help="override [diagnostics].listen, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--diag-connect", action="append", metavar="ENDPOINT",
                   help="override [diagnostics].connect (repeatable)")
    p.add_argument("--backend", choices=("auto", "compiled", "numpy"), default=None,
                   help="Pipeline implementation: auto (default: the compiled kernel when it is built), compiled, "
                        "or numpy (the Python reference path, ~45 us per step); env RT_BACKEND")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config)
        bus = cfg.bus
        if args.interface and args.interface != bus.interface:
            # another interface: the config's channel belongs to the old one unless given
            default_ch = "can0" if args.interface == "socketcan" else "rt"
            bus = dataclasses.replace(bus, interface=args.interface, channel=args.channel or default_ch)
        if args.channel:
            bus = dataclasses.replace(bus, channel=args.channel)
        loop = cfg.loop
        if args.rate_hz is not None:
            loop = dataclasses.replace(loop, rate_hz=args.rate_hz)
        if args.time_scale is not None:
            loop = dataclasses.replace(loop, time_scale=args.time_scale)
        est = dataclasses.replace(cfg.estimator, dt_s=1.0 / loop.rate_hz)
        dg = cfg.diagnostics
        if args.diag is not None:
            dg = dataclasses.replace(dg, enabled=args.diag)
        if args.vehicle_id:
            dg = dataclasses.replace(dg, vehicle_id=args.vehicle_id)
        if args.diag_listen is not None:
            dg = dataclasses.replace(dg, listen=tuple(args.diag_listen))
        if args.diag_connect is not None:
            dg = dataclasses.replace(dg, connect=tuple(args.diag_connect))
        cfg = dataclasses.replace(cfg, bus=bus.validate("--interface/--channel"), loop=loop.validate("--rate-hz"),
                                  estimator=est, diagnostics=dg.validate("--vehicle-id/--diag-*"))
        from .estimation import Hfltm
        from .kernel import resolve

        backend, why = resolve(args.backend, Hfltm())         # a clear error before any bus is opened
    except (ConfigError, ValueError) as e:
        print(f"rt run: {e}", file=sys.stderr)
        return 2
    from .runtime import Controller, apply_realtime

    try:
        ctrl = Controller(cfg, backend=backend)
    except (OSError, ValueError) as e:
        hint = ""
        if getattr(e, "errno", None) == 97:       # EAFNOSUPPORT: no AF_CAN in this kernel
            hint = (" (this kernel has no SocketCAN: try --interface virtual or udp_multicast, or the VM of "
                    "tools/hil/run_vm.sh)")
        elif getattr(e, "errno", None) == 19:     # ENODEV
            hint = f" (no interface {cfg.bus.channel}: 'ip link add dev vcan0 type vcan' for a virtual one)"
        print(f"rt run: cannot open {cfg.bus.interface} channel {cfg.bus.channel!r}: {e}{hint}", file=sys.stderr)
        return 3
    except Exception as e:  # python-can raises CanInitializationError and others: name them all plainly
        print(f"rt run: cannot open {cfg.bus.interface} channel {cfg.bus.channel!r}: {type(e).__name__}: {e}",
              file=sys.stderr)
        return 3

    diag = None
    if cfg.diagnostics.enabled:
        from .diagnostics import Diagnostics, DiagError

        diag = Diagnostics(cfg.diagnostics, ctrl)
        try:
            print(f"rt run: {diag.start()}", file=sys.stderr, flush=True)
        except (DiagError, ImportError) as e:
            print(f"rt run: {e}", file=sys.stderr)
            ctrl.close()
            return 2
        ctrl.diag = diag

    def _stop(signum, frame):
        ctrl.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    rt_report = apply_realtime(cfg.loop)
    print(f"rt run: {cfg.bus.interface}:{cfg.bus.channel} at {cfg.loop.rate_hz:g} Hz "
          f"(time scale {cfg.loop.time_scale:g}); config {cfg.source}; pipeline {backend}"
          + (f" ({why})" if backend == "numpy" and why != "requested" else "") + "; "
          + "; ".join(f"{k}: {v}" for k, v in rt_report.items()), file=sys.stderr, flush=True)
    every = args.status_every
    state = {"next": every}

    def on_second(c) -> None:
        if every <= 0 or c.uptime_s / cfg.loop.time_scale < state["next"]:
            return
        state["next"] += every
        r = c.pipe.result
        p = c.stats.percentiles()
        try:
            print(f"t {c.uptime_s:7.1f} s  m {r.sprung_mass_kg:7.1f} kg  a {r.a_m:5.3f} m  l {r.l_m:5.3f} m  "
                  f"level {c.pipe.result.stability.level}  stale 0x{c.stale_mask:02x}  "
                  f"late p99 {p.get('lateness_p99_us', 0):.0f} us  compute p99 {p.get('compute_p99_us', 0):.0f} us  "
                  f"overruns {c.stats.overruns}", file=sys.stderr, flush=True)
        except (BlockingIOError, BrokenPipeError):
            pass                      # a stuck stderr never stalls the loop

    try:
        ctrl.run(args.duration, on_second)
    finally:
        summary = ctrl.summary()
        summary["realtime"] = rt_report
        if diag is not None:
            summary["diagnostics"] = {"puts": diag.puts, "put_errors": diag.put_errors, "slow_puts": diag.slow_puts,
                                      "queries": diag.queries, "unavailable": diag.unavailable_reason}
            print(f"rt run: {diag.close()}", file=sys.stderr)
        ctrl.close()
    if args.summary_json:
        with open(args.summary_json, "w") as f:
            json.dump(summary, f, indent=1, default=float)
    e = summary["estimates"]
    print(f"rt run: stopped after {summary['ticks']} ticks; overruns {summary['overruns']}; "
          f"lateness p99 {summary.get('lateness_p99_us', float('nan')):.0f} us; "
          f"compute p99 {summary.get('compute_p99_us', float('nan')):.0f} us; "
          f"sprung mass {e['sprung_mass_kg']:.1f} kg, a {e['a_m']:.3f} m, l {e['l_m']:.3f} m",
          file=sys.stderr)
    return 0
