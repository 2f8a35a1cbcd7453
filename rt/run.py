"""``rt run``: the controller on a CAN bus until SIGINT/SIGTERM (or ``--duration``)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys

from .config import INTERFACES, ConfigError, load_config
from .stability.warnings import Level


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", description="Run the fixed-rate controller: read strut and IMU frames (dbc/rt.dbc), estimate mass, "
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
    p.add_argument("--status-every", type=float, default=5.0,
                   help="seconds between status lines (stderr or the journal, and systemd's STATUS=); 0 = off")
    p.add_argument("--log", choices=("auto", "journal", "stderr"), default="auto",
                   help="where messages go: the systemd journal with RT_* fields (auto: when stderr is the "
                        "journal stream, as under systemd), or stderr")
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
    from .service import Notifier, Supervisor, setup_logging

    if args.status_every < 0 or args.status_every != args.status_every:
        print(f"rt run: --status-every {args.status_every}: must be >= 0 (0 = off)", file=sys.stderr)
        return 2
    try:
        cfg = _configure(args)
        from .drivers.codec import DEFAULT_DBC, Codec
        from .estimation import Hfltm
        from .kernel import resolve

        codec = Codec(cfg.bus.dbc or DEFAULT_DBC)               # a DBC error is the DBC's, not the bus's
        backend, why = resolve(args.backend, Hfltm())         # a clear error before any bus is opened
        notifier = Notifier()
        log, listener = setup_logging(args.log, cfg.diagnostics.vehicle_id)
    except (ConfigError, ValueError, RuntimeError) as e:
        print(f"rt run: {e}", file=sys.stderr)
        return 2
    try:
        return _run(args, cfg, codec, backend, why, notifier, log, Supervisor)
    finally:
        listener.stop()                                       # flushes what is queued


def _configure(args: argparse.Namespace):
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
    return dataclasses.replace(cfg, bus=bus.validate("--interface/--channel"), loop=loop.validate("--rate-hz"),
                               estimator=est, diagnostics=dg.validate("--vehicle-id/--diag-*"))


def _run(args, cfg, codec, backend, why, notifier, log, Supervisor) -> int:
    from .runtime import Controller, apply_realtime

    try:
        ctrl = Controller(cfg, codec=codec, backend=backend)
    except (OSError, ValueError) as e:
        hint = ""
        if getattr(e, "errno", None) == 97:       # EAFNOSUPPORT: no AF_CAN in this kernel
            hint = (" (this kernel has no SocketCAN: try --interface virtual or udp_multicast, or the VM of "
                    "tools/hil/run_vm.sh)")
        elif getattr(e, "errno", None) == 19:     # ENODEV
            hint = f" (no interface {cfg.bus.channel}: 'ip link add dev vcan0 type vcan' for a virtual one)"
        log.error(f"cannot open {cfg.bus.interface} channel {cfg.bus.channel!r}: {e}{hint}")
        return 3
    except Exception as e:  # python-can raises CanInitializationError and others: name them all plainly
        log.error(f"cannot open {cfg.bus.interface} channel {cfg.bus.channel!r}: {type(e).__name__}: {e}")
        return 3

    diag = None
    if cfg.diagnostics.enabled:
        try:
            from .diagnostics import Diagnostics, DiagError
        except ImportError as e:
            log.error(f"diagnostics are on in the config but cannot load: {e} (pip install eclipse-zenoh, or --no-diag)")
            ctrl.close()
            return 2
        diag = Diagnostics(cfg.diagnostics, ctrl)
        try:
            log.info(diag.start())
        except (DiagError, ImportError) as e:
            log.error(str(e))
            ctrl.close()
            return 2
        ctrl.diag = diag

    def _stop(signum, frame):
        ctrl.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    lc = cfg.loop

    def snapshot() -> dict:
        st, r = ctrl.stats, ctrl.pipe.result
        return {"ticks": st.ticks, "overruns": st.overruns, "skipped_ticks": st.skipped_ticks,
                "stale_mask": ctrl.stale_mask, "uptime_s": round(ctrl.uptime_s, 3),
                "tick_errors": st.tick_errors, "first_tick_error": ctrl.first_tick_error,
                "sprung_mass_kg": round(float(r.sprung_mass_kg), 1), "a_m": round(float(r.a_m), 4),
                "l_m": round(float(r.l_m), 4), "level": Level(int(r.stability.level)).name.lower()}

    def status_line(s: dict, now: float) -> str:
        # percentiles over the ticks since the last line, computed here, not on the loop thread
        n = int(args.status_every * lc.rate_hz * lc.time_scale) + 1
        lp, cp = ctrl.stats.recent_p99_us(n, "lateness"), ctrl.stats.recent_p99_us(n, "compute")
        s["lateness_p99_us"], s["compute_p99_us"] = round(lp, 1), round(cp, 1)
        return (f"t {s['uptime_s']:7.1f} s  m {s['sprung_mass_kg']:7.1f} kg  a {s['a_m']:5.3f} m  "
                f"l {s['l_m']:5.3f} m  level {s['level']}  stale 0x{s['stale_mask']:02x}  late p99 {lp:.0f} us  "
                f"compute p99 {cp:.0f} us  overruns {s['overruns']}")

    # started before SCHED_FIFO is asked for: it inherits a normal policy, only the loop runs real-time
    sup = Supervisor(notifier, lc.rate_hz * lc.time_scale, snapshot, status_line, args.status_every, log,
                     window=ctrl.idle_window)
    sup.start()
    rt_report = apply_realtime(lc)
    log.info(f"{cfg.bus.interface}:{cfg.bus.channel} at {lc.rate_hz:g} Hz "
             f"(time scale {lc.time_scale:g}); config {cfg.source}; DBC {codec.path}; pipeline {backend}"
             + (f" ({why})" if backend == "numpy" and why != "requested" else "") + "; "
             + "; ".join(f"{k}: {v}" for k, v in rt_report.items())
             + (f"; systemd watchdog {notifier.watchdog_s:g} s" if notifier.watchdog_s else ""))
    mon = ctrl.pipe.monitor
    log.info(f"time to lift: {mon.config.ttl_model} ({mon.ttl_reason})")
    if cfg.vehicle.cg_height_defaulted:
        log.warning(f"no [vehicle] cg_height_m: SSF, the rollover threshold and MARGIN use {cfg.vehicle.cg_height:g} m, "
                    "a Defender 110's, not this vehicle's (STABILITY.CG_HEIGHT_DEFAULTED = 1)")
    notifier.ready()
    try:
        ctrl.run(args.duration)
    finally:
        notifier.stopping()
        sup.halt()
        sup.join(2.0)
        summary = ctrl.summary()
        summary["realtime"] = rt_report
        summary["service"] = {"notify": notifier.enabled, "sent": dict(notifier.sent), "notify_errors": notifier.errors,
                              "watchdog_s": notifier.watchdog_s, "watchdog_pings": sup.pings,
                              "intervals_not_on_time": sup.missed_pings, "log": log.rt_target,
                              "log_dropped": log.rt_queue_handler.dropped}
        if diag is not None:
            summary["diagnostics"] = {"puts": diag.puts, "put_errors": diag.put_errors, "slow_puts": diag.slow_puts,
                                      "overtaken": diag.overtaken,
                                      "queries": diag.queries, "unavailable": diag.unavailable_reason}
            log.info(diag.close())
        ctrl.close()
    if args.summary_json:
        with open(args.summary_json, "w") as f:
            json.dump(summary, f, indent=1, default=float)
    e = summary["estimates"]
    log.info(f"stopped after {summary['ticks']} ticks; overruns {summary['overruns']}; "
             f"lateness p99 {summary.get('lateness_p99_us', float('nan')):.0f} us; "
             f"compute p99 {summary.get('compute_p99_us', float('nan')):.0f} us; "
             f"sprung mass {e['sprung_mass_kg']:.1f} kg, a {e['a_m']:.3f} m, l {e['l_m']:.3f} m",
             extra={"rt_ticks": summary["ticks"], "rt_overruns": summary["overruns"]})
    return 0
