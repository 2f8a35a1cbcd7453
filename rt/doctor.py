"""``rt doctor``: check the machine before a run, and say what to fix.

Each check gives a status and, when it is not ``ok``, the fix:

- ``ok``: ready;
- ``warn``: the controller runs, but worse than it could (a small receive buffer, no
  SCHED_FIFO, an unpinned loop, the numpy pipeline, a vehicle description that leaves
  the CG height or the mapping at another vehicle's defaults);
- ``fail``: ``rt run`` with this config would not start or would be blind (no SocketCAN,
  the interface missing or down, bus-off, a bad config or DBC, a listen endpoint in use);
- ``skip``: does not apply to this config (bitrate on a virtual bus, Zenoh when off).

Exit status: 0 when nothing failed (``--strict``: nothing failed or warned), 1 otherwise,
2 for bad arguments.  ``--json`` prints one object (``rt.doctor/1``) for fleet tooling.
The checks read ``/sys`` and ``/proc`` below ``sys_root`` (``/``), so tests can give
them a made-up machine.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Check", "run_checks", "add_parser"]

ARPHRD_CAN = 280
IFF_UP = 0x1
BITRATE = 1_000_000          # dbc/rt.dbc's budget (69 % worst case) is for 1 Mbit/s
MIN_TXQUEUELEN = 100         # SocketCAN's default 10 fills in one output burst (ENOBUFS)
GOOD_CLOCKSOURCES = ("tsc", "arch_sys_counter", "kvm-clock", "hyperv_clocksource_tsc_page")


@dataclass
class Check:
    name: str
    status: str                 # ok | warn | fail | skip
    detail: str
    fix: str = ""


def _read(root: Path, rel: str) -> str | None:
    try:
        return (root / rel.lstrip("/")).read_text().strip()
    except OSError:
        return None


def _ip_details(channel: str) -> dict | None:
    try:
        out = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    try:
        data = json.loads(out.stdout)
    except ValueError:
        return None
    return data[0] if data else None


def run_checks(cfg, sys_root: str | Path = "/", ip_details=_ip_details) -> list[Check]:
    """All checks for a validated :class:`~rt.config.ControllerConfig`."""
    root = Path(sys_root)
    out: list[Check] = []
    out += _pipeline()
    out += _dbc(cfg)
    out += _vehicle(cfg)
    out += _can(cfg, root, ip_details)
    out += _realtime(cfg, root)
    out += _zenoh(cfg)
    out += _systemd()
    return out


def _pipeline() -> list[Check]:
    from . import kernel

    if kernel.UNAVAILABLE:
        return [Check("pipeline", "warn", f"compiled step not available: {kernel.UNAVAILABLE}; the numpy path runs "
                      "(about 45 us a step instead of 5)",
                      "install gcc and the Python headers (python3-dev), then reinstall rt")]
    return [Check("pipeline", "ok", "compiled Pipeline step (rt._kernel) built and current")]


def _dbc(cfg) -> list[Check]:
    from .drivers.codec import DEFAULT_DBC, Codec

    path = cfg.bus.dbc or DEFAULT_DBC
    try:
        c = Codec(path)
    except ValueError as e:
        return [Check("dbc", "fail", str(e), "set [bus] dbc to a valid DBC, or leave it empty for the shipped one")]
    return [Check("dbc", "ok", f"{path}: {len(c.by_id)} messages")]


def _vehicle(cfg) -> list[Check]:
    """The warnings run on another vehicle's numbers where the description leaves them out."""
    from .stability.warnings import resolve_ttl_model

    veh, mp = cfg.vehicle, cfg.mapping
    gaps = []
    if veh.cg_height_defaulted:
        gaps.append(f"no cg_height_m: SSF, the rollover threshold and MARGIN use {veh.cg_height:g} m, a Defender 110's")
    if not mp.calibrated:
        gaps.append("the normal-force mapping is uncalibrated"
                    + (f" and leaves {', '.join(mp.defaulted)} at their defaults" if mp.defaulted else ""))
    model, why = resolve_ttl_model(cfg.stability.ttl_model, mp.scaled)
    if model == "linear" and cfg.stability.ttl_model == "auto":
        gaps.append("so the time to lift is 'linear', which warns in fast load swings such as lane changes "
                    f"({why})")
    if gaps:
        return [Check("vehicle", "warn", "; ".join(gaps),
                      "give [vehicle] cg_height_m (axle-lift or tilt-table measurement) and the keys named (unit and "
                      "how to measure each: README, Stability), then fit and validate the map with rt calibrate")]
    return [Check("vehicle", "ok", f"CG height {veh.cg_height:g} m given; mapping calibrated ({mp.source})")]


def _can(cfg, root: Path, ip_details) -> list[Check]:
    bus = cfg.bus
    if bus.interface != "socketcan":
        return [Check("socketcan", "skip", f"[bus] interface is {bus.interface} (tests and demos, not a vehicle)")]
    out = []
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        out.append(Check("socketcan", "ok", "AF_CAN raw sockets available"))
    except (OSError, AttributeError) as e:
        out.append(Check("socketcan", "fail", f"this kernel has no SocketCAN raw sockets ({e})",
                         "modprobe can_raw (and the adapter's driver); a kernel built with CONFIG_CAN_RAW"))
    ch = bus.channel
    net = f"sys/class/net/{ch}"
    typ = _read(root, f"{net}/type")
    if typ is None:
        out.append(Check("interface", "fail", f"no network interface {ch}",
                         f"plug in / load the CAN adapter, or for a bench: ip link add dev {ch} type vcan"))
        return out
    if typ != str(ARPHRD_CAN):
        out.append(Check("interface", "fail", f"{ch} is not a CAN interface (type {typ})",
                         "set [bus] channel to the CAN interface (ip -br link)"))
        return out
    flags = int(_read(root, f"{net}/flags") or "0", 16)
    oper = _read(root, f"{net}/operstate") or "?"
    if not flags & IFF_UP:
        out.append(Check("interface", "fail", f"{ch} is down (operstate {oper})",
                         f"ip link set {ch} up, or install 80-rt-can.network (rt service install)"))
    else:
        out.append(Check("interface", "ok", f"{ch} is up (operstate {oper})"))
    info = ip_details(ch) or {}
    li = info.get("linkinfo", {})
    kind = li.get("info_kind")
    if kind == "vcan":
        out.append(Check("bitrate", "skip", f"{ch} is virtual CAN (no bitrate, no bus-off)"))
    elif kind == "can":
        data = li.get("info_data", {})
        rate = data.get("bittiming", {}).get("bitrate")
        state = data.get("state", "?")
        restart = data.get("restart_ms", 0)
        if rate != BITRATE:
            out.append(Check("bitrate", "warn", f"{ch} at {rate} bit/s; the DBC's budget is for {BITRATE}",
                             f"ip link set {ch} down; ip link set {ch} type can bitrate {BITRATE} restart-ms 100; "
                             f"ip link set {ch} up"))
        else:
            out.append(Check("bitrate", "ok", f"{ch} at {rate} bit/s"))
        if state == "BUS-OFF":
            out.append(Check("can_state", "fail", f"{ch} is bus-off", "check wiring and termination; restart-ms "
                             "recovers it automatically (80-rt-can.network: RestartSec=100ms)"))
        elif state in ("ERROR-WARNING", "ERROR-PASSIVE"):
            out.append(Check("can_state", "warn", f"{ch} is {state}: errors on the bus",
                             "check wiring, termination (120 ohm at both ends) and the bitrate of every node"))
        else:
            out.append(Check("can_state", "ok", f"{ch} is {state}"))
        if not restart:
            out.append(Check("restart_ms", "warn", f"{ch} has no automatic bus-off restart",
                             f"ip link set {ch} type can restart-ms 100 (or RestartSec= in the .network file)"))
        else:
            out.append(Check("restart_ms", "ok", f"bus-off restart after {restart} ms"))
    else:
        out.append(Check("bitrate", "warn", f"could not read {ch}'s CAN settings (ip -details -json link)",
                         "install iproute2"))
    q = _read(root, f"{net}/tx_queue_len")
    if q is not None and int(q) < MIN_TXQUEUELEN:
        out.append(Check("txqueuelen", "warn", f"{ch} txqueuelen {q}: output bursts can fail with ENOBUFS",
                         f"ip link set {ch} txqueuelen 128 (or 80-rt-can.link: TransmitQueueLength=128)"))
    elif q is not None:
        out.append(Check("txqueuelen", "ok", f"{ch} txqueuelen {q}"))
    rmem = _read(root, "proc/sys/net/core/rmem_max")
    want = bus.receive_buffer_bytes
    if rmem is not None and int(rmem) < want:
        out.append(Check("rmem_max", "warn", f"net.core.rmem_max {rmem} < the {want} B receive buffer asked for "
                         "([bus] receive_buffer_bytes): the kernel caps it, and a shorter stall loses frames",
                         f"sysctl -w net.core.rmem_max={want} (persist: /etc/sysctl.d/60-rt.conf, rt service install)"))
    elif rmem is not None:
        out.append(Check("rmem_max", "ok", f"net.core.rmem_max {rmem} >= {want}"))
    return out


def _try_fifo(prio: int) -> str | None:
    """Ask for SCHED_FIFO on a throw-away thread (the caller's policy is left alone)."""
    res: list[str | None] = ["not tried"]

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            res[0] = None
        except (OSError, AttributeError) as e:
            res[0] = str(e)

    t = threading.Thread(target=probe, name="rt-doctor-fifo")
    t.start()
    t.join(5)
    return res[0]


def _realtime(cfg, root: Path) -> list[Check]:
    lc = cfg.loop
    out = []
    prio = lc.sched_fifo_priority
    err = _try_fifo(prio or 1)
    if prio and err:
        out.append(Check("sched_fifo", "fail",
                         f"[loop] sched_fifo_priority = {prio} but SCHED_FIFO is not permitted: {err}",
                         "run as root, or with CAP_SYS_NICE (the shipped unit: AmbientCapabilities=CAP_SYS_NICE), "
                         "or an RLIMIT_RTPRIO >= the priority"))
    elif prio:
        out.append(Check("sched_fifo", "ok", f"SCHED_FIFO priority {prio} permitted"))
    else:
        out.append(Check("sched_fifo", "warn", "[loop] sched_fifo_priority = 0: the loop runs SCHED_OTHER"
                         + ("" if err else " (SCHED_FIFO would be permitted)"),
                         "set [loop] sched_fifo_priority (e.g. 50) on a gateway"))
    avail = sorted(os.sched_getaffinity(0))
    iso = _read(root, "sys/devices/system/cpu/isolated") or ""
    if lc.cpu_affinity:
        bad = sorted(set(lc.cpu_affinity) - set(avail))
        if bad:
            out.append(Check("cpu_affinity", "fail", f"[loop] cpu_affinity names CPU(s) {bad} this process cannot use "
                             f"(allowed: {avail})", "choose CPUs from the allowed set"))
        elif not iso:
            out.append(Check("cpu_affinity", "warn", f"loop pinned to {list(lc.cpu_affinity)}, but no CPU is isolated",
                             "add isolcpus=N nohz_full=N rcu_nocbs=N for that CPU to the kernel command line"))
        else:
            out.append(Check("cpu_affinity", "ok", f"loop pinned to {list(lc.cpu_affinity)}; isolated CPUs: {iso}"))
    else:
        out.append(Check("cpu_affinity", "warn", f"loop not pinned (CPUs {avail}; isolated: {iso or 'none'})",
                         "set [loop] cpu_affinity to an isolated CPU on a gateway"))
    cs = _read(root, "sys/devices/system/clocksource/clocksource0/current_clocksource")
    if cs is None:
        out.append(Check("clocksource", "warn", "clock source unknown", ""))
    elif cs in GOOD_CLOCKSOURCES:
        out.append(Check("clocksource", "ok", f"clock source {cs}"))
    else:
        out.append(Check("clocksource", "warn", f"clock source {cs}: every clock read is a slow device access",
                         "check the kernel log for an unstable TSC; clocksource=tsc on the kernel command line"))
    return out


def _zenoh(cfg) -> list[Check]:
    dg = cfg.diagnostics
    if not dg.enabled:
        return [Check("zenoh", "skip", "[diagnostics] enabled = false")]
    out = []
    try:
        import zenoh  # noqa: F401
        out.append(Check("zenoh", "ok", "eclipse-zenoh importable"))
    except ImportError as e:
        return [Check("zenoh", "fail", f"diagnostics on but zenoh missing: {e}", "pip install eclipse-zenoh")]
    for ep in dg.listen:
        host, port = _host_port(ep)
        if host is None:
            continue
        try:
            with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((host.strip("[]"), port))
            out.append(Check("zenoh_listen", "ok", f"{ep} free to listen on"))
        except OSError as e:
            out.append(Check("zenoh_listen", "fail", f"cannot listen on {ep}: {e}",
                             "another process holds it (a second controller?); change [diagnostics] listen"))
    for ep in dg.connect:
        host, port = _host_port(ep)
        if host is None:
            continue
        try:
            with socket.create_connection((host.strip("[]"), port), timeout=0.5):
                pass
            out.append(Check("zenoh_connect", "ok", f"{ep} reachable"))
        except OSError as e:
            out.append(Check("zenoh_connect", "warn", f"{ep} not reachable now: {e} (the controller retries in the "
                             "background)", "start the router, or fix [diagnostics] connect"))
    return out


def _host_port(ep: str) -> tuple[str | None, int]:
    proto, _, rest = ep.partition("/")
    if proto not in ("tcp", "tls"):
        return None, 0
    rest = rest.split("?")[0].split("#")[0]
    host, _, port = rest.rpartition(":")
    return host, int(port)


def _systemd() -> list[Check]:
    try:
        from cysystemd import daemon  # noqa: F401
    except ImportError as e:
        return [Check("systemd", "warn", f"cysystemd missing ({e}): no notify, watchdog or journal fields",
                      "pip install cysystemd (a core dependency on Linux)")]
    under = "started by systemd" if os.environ.get("NOTIFY_SOCKET") else "not started by systemd"
    return [Check("systemd", "ok", f"cysystemd importable (notify, watchdog, journal); {under}")]


# --- the command ------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "doctor", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="the controller TOML to check (default: built-in defaults)")
    p.add_argument("--interface", choices=("socketcan", "virtual", "udp_multicast"), help="override [bus].interface")
    p.add_argument("--channel", help="override [bus].channel")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (rt.doctor/1)")
    p.add_argument("--strict", action="store_true", help="exit 1 on warnings too")
    p.set_defaults(func=_main)


def _main(a: argparse.Namespace) -> int:
    from . import __version__
    from .config import ConfigError, load_config

    checks: list[Check] = []
    try:
        cfg = load_config(a.config)
        bus = cfg.bus
        if a.interface:
            bus = dataclasses.replace(bus, interface=a.interface,
                                      channel=a.channel or ("can0" if a.interface == "socketcan" else "rt"))
        if a.channel:
            bus = dataclasses.replace(bus, channel=a.channel)
        cfg = dataclasses.replace(cfg, bus=bus.validate("--interface/--channel"))
        checks.append(Check("config", "ok", f"{cfg.source} is valid"))
        checks += run_checks(cfg)
    except (ConfigError, ValueError) as e:
        checks.append(Check("config", "fail", str(e), "fix the key named; rt run refuses this config"))
    bad = [c for c in checks if c.status == "fail" or (a.strict and c.status == "warn")]
    if a.json:
        print(json.dumps({"schema": "rt.doctor/1", "version": __version__, "ok": not bad,
                          "checks": [dataclasses.asdict(c) for c in checks]}, indent=1))
    else:
        for c in checks:
            print(f"{c.status.upper():5s} {c.name:14s} {c.detail}")
            if c.fix and c.status in ("warn", "fail"):
                print(f"{'':20s} fix: {c.fix}")
        n = {s: sum(c.status == s for c in checks) for s in ("ok", "warn", "fail", "skip")}
        print(f"\n{n['ok']} ok, {n['warn']} warnings, {n['fail']} failed, {n['skip']} skipped", file=sys.stderr)
    return 1 if bad else 0
