"""``rt replay``: drive logs and raw CAN logs onto any python-can bus, plus conversions.

    rt replay LOG [--interface virtual --channel vcan0] [--speed 1] [--record out.log] ...
    rt replay convert drive.csv.gz drive.log            (.log candump -L, .asc, .blf, .csv, .trc, .mf4)
    rt replay decode drive.log [--dbc dbc/rt.dbc] -o drive.csv.gz

LOG is a drive log (LOG_FORMAT.md, ``.csv``/``.csv.gz``: encoded with the DBC, every
message on its own cycle with counters and CRCs) or a raw CAN log (candump ``-L``
``.log``, ``.asc``, ``.blf``, ``.trc``, ``.mf4``, python-can ``.csv``: replayed with its own timing).
"""
from __future__ import annotations

import argparse
import gzip
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "load_source", "parse_filter", "Source"]

@dataclass
class Source:
    t_s: np.ndarray          # seconds from the first frame
    ids: np.ndarray
    payloads: list[bytes]
    channels: list[str | None]
    extended: list[bool]
    t0_abs: float            # absolute time of the first frame (for the recorded candump timestamps)
    kind: str
    notes: list[str]
    msgs: list | None = None  # CAN logs: every frame as read (flags: FD, BRS, ESI, remote, error; channel)

    def message(self, i: int):
        """Frame ``i`` as a ``can.Message`` with every flag (a drive log's: classic data frames)."""
        import can

        m = self.msgs[i] if self.msgs is not None else None
        if m is None:
            return can.Message(arbitration_id=int(self.ids[i]), data=self.payloads[i], is_extended_id=self.extended[i])
        return m


def parse_filter(spec: str) -> tuple[int, int, bool]:
    """canplayer/candump filter ``id:mask`` (accept) or ``id~mask`` (reject), hex."""
    m = re.fullmatch(r"([0-9A-Fa-f]{1,8})([:~])([0-9A-Fa-f]{1,8})", spec.strip())
    if not m:
        raise ValueError(f"filter {spec!r}: expected hex id:mask (accept) or id~mask (reject), e.g. 100:7F0")
    return int(m.group(1), 16), int(m.group(3), 16), m.group(2) == "~"


def _passes(fid: int, filters: list[tuple[int, int, bool]]) -> bool:
    if not filters:
        return True
    acc = [f for f in filters if not f[2]]
    rej = [f for f in filters if f[2]]
    if any((fid & m) == (i & m) for i, m, _ in rej):
        return False
    return not acc or any((fid & m) == (i & m) for i, m, _ in acc)


def _is_drive_log(path: Path) -> bool:
    if str(path) == "-" or path.is_dir():
        return False
    name = path.name.lower()
    if not (name.endswith(".csv") or name.endswith(".csv.gz")):
        return False
    opener = gzip.open if name.endswith(".gz") else open
    with opener(path, "rt") as f:
        head = f.readline()
    return not head.lower().startswith("timestamp,arbitration_id")     # python-can's CSV header


def load_source(path: str | Path, dbc: str | None = None, start_s: float | None = None, end_s: float | None = None,
                filters: list[tuple[int, int, bool]] | None = None, allow_truncated: bool = False) -> Source:
    from .frames import log_if

    p = Path(path)
    if str(path) != "-" and not p.exists():
        raise ValueError(f"{p}: no such file")
    notes: list[str] = []
    msgs = None
    if _is_drive_log(p):
        from rt.drivers.codec import DEFAULT_DBC, Codec
        from rt.drivers.logmap import SIGNAL_COLUMNS
        from rt.logio import read_log

        from .encode import encode_log

        log = read_log(p)
        ft = encode_log(log, Codec(dbc or DEFAULT_DBC))
        carried = {c for m in SIGNAL_COLUMNS.values() for c in m.values()} | {"t_s"}
        extra = sorted(c for c in log.columns if c not in carried and not c.startswith("true_"))
        if extra:
            notes.append(f"not carried on CAN (no DBC signal): {', '.join(extra)}")
        for k, v in ft.saturated.items():
            notes.append(f"{k}: {v} value(s) outside the DBC range, clamped")
        for k, v in ft.not_available.items():
            notes.append(f"{k}: {v} frame(s) sent as 'not available' (no such column or no sample yet)")
        t, ids = ft.t_s, ft.ids
        payloads = [ft.payload(i) for i in range(len(ft))]
        chans: list[str | None] = [None] * len(ft)
        ext = [False] * len(ft)
        t0 = float(log.t_s[0])
        kind = "drive log"
        msgs = [None] * len(t)
    else:
        from .frames import read_messages

        msgs, more = read_messages(p, allow_truncated)
        notes += more
        if not msgs:
            raise ValueError(f"{p}: no frames in the log")
        ts = np.asarray([m.timestamp for m in msgs], dtype=float)
        order = np.argsort(ts, kind="stable")
        if (order != np.arange(ts.size)).any():
            notes.append("frames were not in time order: sorted")
            msgs = [msgs[i] for i in order]
        t0 = float(ts[order[0]])
        t = ts[order] - t0
        ids = np.asarray([m.arbitration_id for m in msgs], dtype=np.int64)
        payloads = [bytes(m.data or b"") for m in msgs]
        chans = [None if m.channel is None else log_if(m.channel, "") for m in msgs]
        ext = [bool(m.is_extended_id) for m in msgs]
        kind = "CAN log"
    keep = np.ones(len(t), dtype=bool)
    if start_s is not None:
        keep &= t >= start_s
    if end_s is not None:
        keep &= t <= end_s
    if filters:
        keep &= np.fromiter((_passes(int(i), filters) for i in ids), dtype=bool, count=len(ids))
    if not keep.all():
        idx = np.nonzero(keep)[0]
        if idx.size == 0:
            raise ValueError(f"{p}: no frames left after --start/--end/--filter")
        t, ids = t[idx], ids[idx]
        payloads = [payloads[i] for i in idx]
        chans = [chans[i] for i in idx]
        ext = [ext[i] for i in idx]
        msgs = [msgs[i] for i in idx]
    return Source(np.asarray(t, dtype=float), np.asarray(ids), payloads, chans, ext, t0, kind, notes, msgs)


# ---------------------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="replay_command", metavar="{play,convert,decode}")
    pl = s.add_parser("play", help="send a log onto a bus (the default: 'rt replay LOG' means 'rt replay play LOG')",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pl.add_argument("args", nargs="*", metavar="LOG [WRITE-IF=LOG-IF ...]",
                    help="the log (drive log .csv/.csv.gz, or CAN log: candump -L .log, .asc, .blf, .trc, .mf4, python-can "
                         ".csv; .gz for the text ones), then canplayer's interface assignments: vcan0=can1 sends "
                         "what the log recorded on can1 to vcan0; once any is given only the assigned log interfaces "
                         "are sent; stdout=can1 prints them")
    pl.add_argument("-I", "--infile", metavar="FILE", help="the log, as canplayer's -I ('-' = candump -L on stdin)")
    pl.add_argument("--interface", default="virtual", metavar="NAME",
                    help="any python-can interface: socketcan, virtual, udp_multicast, pcan, kvaser, vector, "
                         "slcan, ... (python-can's list)")
    pl.add_argument("--channel", help="send every frame to this channel, whatever the log recorded it on (default: "
                                      "each frame to its own log interface; a frame without one to vcan0 on "
                                      "socketcan, 'rt' on virtual)")
    pl.add_argument("--bus-kwarg", action="append", default=[], metavar="KEY=VALUE",
                    help="passed to can.Bus (repeatable), e.g. bitrate=500000")
    pl.add_argument("--fd", action="store_true", help="open the bus in CAN FD mode (FD frames are not sent without it)")
    pl.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate, for interfaces that take one")
    pl.add_argument("--error-frames", action="store_true",
                    help="send the log's error frames too (only some interfaces can; counted when refused)")
    pl.add_argument("--map", action="append", default=[], metavar="WRITE-IF=LOG-IF",
                    help="an interface assignment as canplayer's (repeatable), the same as a positional one")
    pl.add_argument("--filter", action="append", default=[], metavar="ID:MASK",
                    help="hex id:mask to accept, id~mask to reject (repeatable)")
    pl.add_argument("-l", "--loop", default="1", metavar="N|i",
                    help="play the log N times; 'i' (or 0) loops forever, as canplayer's -l")
    pl.add_argument("-n", "--count", type=int, help="send only the first COUNT frames (canplayer's -n)")
    pl.add_argument("-t", "--ignore-timestamps", action="store_true",
                    help="ignore the log's timestamps: one frame every --gap ms (canplayer's -t)")
    pl.add_argument("-g", "--gap", type=float, default=1.0, metavar="MS", help="the gap with -t, in ms")
    pl.add_argument("-s", "--skip-gaps", type=float, metavar="S",
                    help="a pause in the log longer than S seconds is skipped (canplayer's -s)")
    pl.add_argument("-x", "--no-loopback", action="store_true",
                    help="socketcan: disable local loopback of the sent frames (canplayer's -x)")
    pl.add_argument("-v", "--verbose", action="store_true", help="print every sent frame (candump -L) on stdout")
    pl.add_argument("--start", type=float, help="first second of the log to play (from the log's start)")
    pl.add_argument("--end", type=float, help="last second of the log to play")
    pl.add_argument("--speed", type=float, default=1.0, help="time factor: 2 plays twice as fast, 0.05 twenty times slower")
    pl.add_argument("--stall-policy", choices=("catchup", "reanchor", "burst"), default="catchup",
                    help="after a send later than --stall-ms: catchup keeps the log's timing and sends the backlog "
                         "no closer than --catchup-gap-us (re-anchoring past --max-lag-s); reanchor moves the "
                         "schedule to now (every later frame keeps the delay); burst sends the backlog at once, as "
                         "canplayer")
    pl.add_argument("--stall-ms", type=float, default=10.0, help="a send this late is a stall")
    pl.add_argument("--catchup-gap-us", type=float, default=100.0,
                    help="catchup: the closest two backlog frames are sent (100 us = 10 000 frames/s)")
    pl.add_argument("--max-lag-s", type=float, default=1.0, help="catchup: a lag beyond this re-anchors instead")
    pl.add_argument("--allow-truncated", action="store_true",
                    help="replay what a truncated BLF holds (and say how much was lost) instead of refusing it")
    pl.add_argument("--dbc", help="DBC for drive logs (default: the shipped dbc/rt.dbc)")
    pl.add_argument("--drop", action="append", default=[], metavar="ID@FROM[-TO]",
                    help="fault injection: do not send hex ID from FROM s (to TO s), e.g. 102@5-8")
    pl.add_argument("--record", help="capture everything on the sent-to buses (replayed frames and the controller's "
                                     "outputs) to this log (.log candump -L, or any format convert writes)")
    pl.add_argument("--record-rcvbuf", type=int, default=8 << 20, metavar="BYTES",
                    help="the recording socket's receive buffer on socketcan, as candump -r: SO_RCVBUF, then "
                         "SO_RCVBUFFORCE past net.core.rmem_max when permitted (default 8 MiB: a few seconds of "
                         "traffic, for when this process is descheduled); frames the kernel still drops are "
                         "counted (record_kernel_dropped) and make the exit status 1")
    pl.add_argument("--dry-run", action="store_true", help="print candump -L lines to stdout instead of sending")
    pl.add_argument("--report-json", help="write the timing report to this file")
    pl.add_argument("--no-progress", action="store_true")
    pl.set_defaults(func=_play)
    cv = s.add_parser("convert", help="drive log or CAN log -> CAN log (.log candump -L, .asc, .blf, .csv, .trc, "
                                      ".mf4; .gz for the text ones), read back and compared frame for frame: "
                                      "refused (nothing written) when the format cannot hold every frame")
    cv.add_argument("src")
    cv.add_argument("dst")
    cv.add_argument("--dbc")
    cv.add_argument("--channel", default="vcan0", help="channel for frames that have none (a drive log's)")
    cv.add_argument("--allow-truncated", action="store_true", help="convert what a truncated BLF holds")
    cv.set_defaults(func=_convert)
    dc = s.add_parser("decode", help="CAN log -> drive log (LOG_FORMAT.md)")
    dc.add_argument("src")
    dc.add_argument("-o", "--output", required=True, help="drive log to write (.csv or .csv.gz; sidecar .json beside it)")
    dc.add_argument("--dbc")
    dc.add_argument("--allow-truncated", action="store_true", help="decode what a truncated BLF holds")
    dc.add_argument("--rate-hz", type=float, default=1000.0,
                    help="row rate of the drive log: each row holds the last sample of each signal in its period")
    dc.set_defaults(func=_decode)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


_TAKES_VALUE = {"-I", "--infile", "--interface", "--channel", "--bus-kwarg", "--data-bitrate", "--map", "--filter",
                "-l", "--loop", "-n", "--count", "-g", "--gap", "-s", "--skip-gaps", "--start", "--end", "--speed",
                "--stall-policy", "--stall-ms", "--catchup-gap-us", "--max-lag-s", "--dbc", "--drop", "--record", "--record-rcvbuf", "--report-json"}


def fix_argv(argv: list[str]) -> list[str]:
    """``rt replay LOG ...`` is ``rt replay play LOG ...``; canplayer's interface assignments
    may come anywhere after the options (as canplayer takes them): they become ``--map``."""
    if len(argv) >= 2 and argv[0] == "replay" and argv[1] not in ("play", "convert", "decode", "-h", "--help"):
        argv = ["replay", "play"] + argv[1:]
    if len(argv) >= 2 and argv[:2] == ["replay", "play"]:
        out, prev = argv[:2], ""
        for tok in argv[2:]:
            if "=" in tok and not tok.startswith("-") and prev not in _TAKES_VALUE:
                out += ["--map", tok]
            else:
                out.append(tok)
            prev = tok
        return out
    return argv


def _parse_drop(spec: str) -> tuple[int, float, float]:
    m = re.fullmatch(r"([0-9A-Fa-f]{1,8})@([0-9.]+)(?:-([0-9.]+))?", spec.strip())
    if not m:
        raise ValueError(f"--drop {spec!r}: expected hexID@FROM[-TO] in seconds, e.g. 102@5-8")
    return int(m.group(1), 16), float(m.group(2)), float(m.group(3)) if m.group(3) else float("inf")


def _bus_kwargs(specs: list[str]) -> dict:
    out = {}
    for spec in specs:
        if "=" not in spec:
            raise ValueError(f"--bus-kwarg {spec!r}: expected KEY=VALUE, e.g. bitrate=500000")
        k, v = spec.split("=", 1)
        low = v.lower()
        if low in ("true", "false"):
            out[k] = low == "true"
        else:
            try:
                out[k] = int(v, 0)
            except ValueError:
                try:
                    out[k] = float(v)
                except ValueError:
                    out[k] = v
    return out


def _args(a: argparse.Namespace) -> tuple[str, dict[str, str]]:
    """The log and canplayer's interface assignments ``write-if=log-if`` -> {log-if: write-if}."""
    logs = [x for x in a.args if "=" not in x]
    specs = [x for x in a.args if "=" in x] + list(a.map)
    if a.infile is not None:
        logs = [a.infile] + logs
    if len(logs) != 1:
        raise ValueError("give one log (LOG or -I FILE)" if not logs else f"one log at a time, got {logs}")
    assign: dict[str, str] = {}
    for spec in specs:
        w, _, lg = spec.partition("=")
        if not w or not lg:
            raise ValueError(f"assignment {spec!r}: expected WRITE-IF=LOG-IF as canplayer's, e.g. vcan0=can1")
        if lg in assign:
            raise ValueError(f"assignment {spec!r}: log interface {lg} is assigned twice")
        assign[lg] = w
    return logs[0], assign


def _speed(v: float) -> float:
    if not (math.isfinite(v) and 1e-6 <= v <= 1e6):
        raise ValueError(f"--speed {v}: must be a number in [1e-6, 1e6] (2 plays twice as fast)")
    return v


def _play(a: argparse.Namespace) -> int:
    import can

    from rt.drivers.bus import set_rcvbuf, socket_drops

    from .frames import candump_line
    from .player import RecordWriter, play

    try:
        log, assign = _args(a)
        filters = [parse_filter(f) for f in a.filter]
        drops = [_parse_drop(d) for d in a.drop]
        _speed(a.speed)
        loops = 0 if a.loop in ("i", "0") else int(a.loop) if a.loop.isdigit() else -1
        if loops < 0:
            raise ValueError(f"--loop {a.loop}: a count >= 1, or i for forever")
        if a.count is not None and a.count < 1:
            raise ValueError(f"-n {a.count}: must be >= 1")
        if not (a.stall_ms > 0 and math.isfinite(a.stall_ms)):
            raise ValueError(f"--stall-ms {a.stall_ms}: milliseconds > 0")
        if not (0 <= a.catchup_gap_us <= 1e6):
            raise ValueError(f"--catchup-gap-us {a.catchup_gap_us}: microseconds in [0, 1e6]")
        if not (a.max_lag_s > 0 and math.isfinite(a.max_lag_s)):
            raise ValueError(f"--max-lag-s {a.max_lag_s}: seconds > 0")
        if not (4096 <= a.record_rcvbuf <= 1 << 30):
            raise ValueError(f"--record-rcvbuf {a.record_rcvbuf}: bytes in [4096, 2^30]")
        if not (0 <= a.gap <= 60_000):
            raise ValueError(f"--gap {a.gap}: milliseconds in [0, 60000]")
        if a.skip_gaps is not None and not (a.skip_gaps > 0 and math.isfinite(a.skip_gaps)):
            raise ValueError(f"--skip-gaps {a.skip_gaps}: seconds > 0")
        if a.interface not in can.interfaces.VALID_INTERFACES:
            raise ValueError(f"--interface {a.interface!r}: not a python-can interface; one of "
                             f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
        kwargs = _bus_kwargs(a.bus_kwarg)
        src = load_source(log, a.dbc, a.start, a.end, filters, allow_truncated=a.allow_truncated)
    except ValueError as e:
        print(f"rt replay: {e}", file=sys.stderr)
        return 2
    for n in src.notes:
        print(f"rt replay: note: {n}", file=sys.stderr)
    default = a.channel or ("vcan0" if a.interface == "socketcan" or a.dry_run else "rt")
    keep = np.ones(len(src.t_s), dtype=bool)
    for fid, t0, t1 in drops:
        keep &= ~((src.ids == fid) & (src.t_s >= t0) & (src.t_s < t1))
    # where each frame goes: canplayer's assignments, else --channel, else its own log interface
    dest: list[str | None] = []
    for i in range(len(src.t_s)):
        lg = src.channels[i] or default
        if assign:
            dest.append(assign.get(lg))
        else:
            dest.append(a.channel or lg)
    unassigned = sum(1 for i in range(len(dest)) if keep[i] and dest[i] is None)
    idx = [i for i in range(len(dest)) if keep[i] and dest[i] is not None]
    msgs = [src.message(i) for i in idx]
    dest = [dest[i] for i in idx]
    t = np.asarray([float(src.t_s[i]) for i in idx])
    if a.ignore_timestamps:
        t = np.arange(len(idx)) * a.gap / 1000.0
    elif a.skip_gaps is not None and len(t) > 1:
        d = np.diff(t)
        d[d > a.skip_gaps] = 0.0
        t = np.concatenate([[0.0], np.cumsum(d)])
    if unassigned:
        print(f"rt replay: note: {unassigned} frame(s) on log interfaces without an assignment not sent "
              f"(assigned: {', '.join(f'{w}={lg}' for lg, w in assign.items())})", file=sys.stderr)
    if not idx:
        print("rt replay: no frames to send", file=sys.stderr)
        return 2
    out = sys.stdout
    if a.dry_run:
        try:
            k = written = 0
            span = float(t[-1]) + 1e-3
            while (loops == 0 or k < loops) and (a.count is None or written < a.count):
                for i, m in enumerate(msgs):
                    if a.count is not None and written >= a.count:
                        break
                    m2 = _at(m, src.t0_abs + span * k + float(t[i]))
                    out.write(candump_line(m2, dest[i]) + "\n")
                    written += 1
                k += 1
            out.flush()
        except BrokenPipeError:          # e.g. piped into head: stop quietly
            sys.stderr.close()
        return 0
    # kinds the bus cannot carry: said up front, counted, not sent
    n_fd = sum(1 for m in msgs if m.is_fd)
    n_err = sum(1 for m in msgs if m.is_error_frame)
    skip = {"fd_without_--fd": n_fd if not a.fd else 0, "error_frames": n_err if not a.error_frames else 0}
    if skip["fd_without_--fd"]:
        print(f"rt replay: note: {n_fd} CAN FD frame(s) not sent: the bus is classic (give --fd)", file=sys.stderr)
    if skip["error_frames"]:
        print(f"rt replay: note: {n_err} error frame(s) not sent (give --error-frames where the interface can "
              "send them)", file=sys.stderr)
    sel = [i for i, m in enumerate(msgs) if not ((m.is_fd and not a.fd) or (m.is_error_frame and not a.error_frames))]
    if not sel:
        print("rt replay: nothing the bus can carry", file=sys.stderr)
        return 2
    # sent without the log's channel: socketcan would otherwise sendto() the log's interface name
    msgs = [_at(msgs[i], msgs[i].timestamp, channel=None) for i in sel]
    dest = [dest[i] for i in sel]
    t = t[sel]
    targets = sorted({d for d in dest if d != "stdout"})
    if a.interface == "socketcan":
        kwargs.setdefault("local_loopback", not a.no_loopback)
    if a.fd:
        kwargs.setdefault("fd", True)
    if a.data_bitrate:
        kwargs.setdefault("data_bitrate", a.data_bitrate)
    buses: dict[str, can.BusABC] = {}
    rec_buses: list = []
    rec_writer = None
    try:
        for ch in targets:
            buses[ch] = can.Bus(interface=a.interface, channel=_group(a.interface, ch), receive_own_messages=False,
                                **kwargs)
        if a.record:
            from .frames import open_writer

            for ch in targets:
                rb = can.Bus(interface=a.interface, channel=_group(a.interface, ch), receive_own_messages=False,
                             **kwargs)
                rb.rt_channel = ch
                if getattr(rb, "socket", None) is not None:
                    rb.rt_rcvbuf = set_rcvbuf(rb.socket, a.record_rcvbuf, force=True)
                rec_buses.append(rb)
            rec_writer = RecordWriter(open_writer(a.record, targets[0] if targets else "vcan0"))
    except Exception as e:  # noqa: BLE001 - CanInitializationError, OSError, TypeError (a bad kwarg): say which
        for b in list(buses.values()) + rec_buses:
            b.shutdown()
        print(f"rt replay: cannot open {a.interface} {', '.join(targets)}: {type(e).__name__}: {e}"
              + (" (the log names its interfaces; assign them, e.g. vcan0=" + targets[0] + ")"
                 if a.interface == "socketcan" and targets and targets[0].startswith("can") and not assign else ""),
              file=sys.stderr)
        return 3
    verbose = out if a.verbose else None
    sink = _Fan(msgs, dest, buses, out, verbose)
    bar = None
    if not a.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(total=len(t) * max(loops, 1), unit="frame", desc="replay", file=sys.stderr)
    reports = []
    try:
        k = 0
        left = a.count if a.count is not None else -1          # -n: frames in all, over the loops
        while (loops == 0 or k < loops) and left != 0:
            n_now = len(t) if left < 0 else min(left, len(t))
            left = -1 if left < 0 else left - n_now
            done = [0]

            def prog(i, done=done):
                if bar is not None:
                    bar.update(i - done[0])
                    done[0] = i
            sink.i = 0
            st = play(t[:n_now], None, None, sink, a.speed, a.stall_policy, a.stall_ms / 1000.0,
                      record_bus=rec_buses or None, record_writer=rec_writer, progress=prog, messages=msgs[:n_now],
                      catchup_gap_s=a.catchup_gap_us * 1e-6, max_lag_s=a.max_lag_s)
            reports.append(st.report())
            k += 1
    except KeyboardInterrupt:
        pass
    finally:
        if bar is not None:
            bar.close()
        rec_drops = [socket_drops(rb.socket) for rb in rec_buses if getattr(rb, "socket", None) is not None]
        for b in list(buses.values()) + rec_buses:
            b.shutdown()
        if rec_writer is not None:
            rec_writer.stop()
    rep = reports[-1] if reports else {}
    if len(reports) > 1:
        rep = dict(rep, loops=len(reports), sent=sum(r["sent"] for r in reports),
                   dropped=sum(r["dropped"] for r in reports))
    rep.update({f"not_sent_{k}": v for k, v in skip.items() if v})
    if unassigned:
        rep["not_assigned"] = unassigned
    record_failed = rec_writer is not None and rec_writer.error
    if rec_drops:
        rep["record_rcvbuf_bytes"] = min(getattr(rb, "rt_rcvbuf", 0) for rb in rec_buses)
        rep["record_kernel_dropped"] = sum(d or 0 for d in rec_drops)
        if rep["record_kernel_dropped"]:
            record_failed = True
            print(f"rt replay: --record {a.record}: the kernel dropped {rep['record_kernel_dropped']} frames on the "
                  f"recording socket (receive buffer {rep['record_rcvbuf_bytes']} B full while this process was "
                  "descheduled): the recording is incomplete; a larger --record-rcvbuf (root, or a higher "
                  "net.core.rmem_max) keeps them", file=sys.stderr)
    if rec_writer is not None and rec_writer.error:
        rep = dict(rep, record_error=rec_writer.error, record_lost=rec_writer.lost)
        print(f"rt replay: --record {a.record}: {rec_writer.error}; the recording stopped at the first failed "
              f"write: {rec_writer.lost} frames after it were not recorded, and what was still buffered may be "
              "lost too (the replay itself went on)", file=sys.stderr)
    print("rt replay: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in rep.items()),
          file=sys.stderr)
    if a.report_json:
        import json
        with open(a.report_json, "w") as f:
            json.dump(rep, f, indent=1)
    return 0 if rep.get("dropped", 0) == 0 and not record_failed else 1


_KEEP = object()


def _at(m, t: float, channel=_KEEP):
    import copy
    m2 = copy.copy(m)
    m2.timestamp = t
    if channel is not _KEEP:
        m2.channel = channel
    return m2


class _Fan:
    """One schedule, each frame to its bus (or printed, for ``stdout=`` and ``-v``)."""

    def __init__(self, msgs, dest, buses, out, verbose) -> None:
        self.dest = {id(m): d for m, d in zip(msgs, dest)}      # by identity: a retried send keeps its bus
        self.buses, self.out, self.verbose = buses, out, verbose
        self.i = 0

    def send(self, msg, timeout=None):
        from .frames import candump_line

        d = self.dest[id(msg)]
        if d == "stdout":
            self.out.write(candump_line(_at(msg, time.time()), "stdout") + "\n")
        else:
            self.buses[d].send(msg, timeout=timeout)
            if self.verbose is not None:
                self.verbose.write(candump_line(_at(msg, time.time()), d) + "\n")


def _group(interface: str, ch: str) -> str:
    if interface == "udp_multicast" and ch == "rt":
        from can.interfaces.udp_multicast import UdpMulticastBus
        return UdpMulticastBus.DEFAULT_GROUP_IPv4
    return ch


# formats that keep a channel number, not a name: vcan0 is written as channel 0 (read back as can0)
_NUMBERED = (".asc", ".blf", ".mf4", ".trc")


def _convert(a: argparse.Namespace) -> int:
    """Write, read back with python-can, compare frame for frame (:func:`frames.wire`); the
    file is put in place only when every frame survived (python-can's writers of some formats
    drop or flatten kinds: TRC has no FD, remote or error frames, CSV no FD or channel, ASC no
    error class)."""
    import os
    from collections import Counter

    from .frames import MEASUREMENT_CLOCK_BEFORE_S, LogError, file_kind_ok, read_messages, wire, wire_diff, \
        write_messages

    try:
        src = load_source(a.src, a.dbc, allow_truncated=a.allow_truncated)
    except ValueError as e:
        print(f"rt replay convert: {e}", file=sys.stderr)
        return 2
    dst = Path(a.dst)
    if not file_kind_ok(dst):
        print(f"rt replay convert: {dst}: choose .log (candump -L), .asc, .blf, .csv, .trc or .mf4 (.gz for .log, "
              ".asc, .csv, .trc)", file=sys.stderr)
        return 2
    for n in src.notes:
        print(f"rt replay convert: note: {n}", file=sys.stderr)
    msgs = []
    for i in range(len(src.t_s)):
        m = _at(src.message(i), src.t0_abs + float(src.t_s[i]))
        if src.kind == "drive log" or m.channel is None:
            m.channel = a.channel
        msgs.append(m)
    fmt = dst.name.lower().removesuffix(".gz")
    fmt = Path(fmt).suffix or ".log"
    tmp = dst.with_name("rt-partial-" + dst.name)
    try:
        k = write_messages(tmp, msgs, a.channel)
        back, _ = read_messages(tmp)
    except (OSError, ValueError, OverflowError, LogError) as e:   # python-can's writers raise what they meet
        tmp.unlink(missing_ok=True)
        why = str(e).replace(str(tmp), str(dst))
        if why.endswith("empty file"):
            why = "it wrote no frame (it skips the kinds it cannot hold)"
        print(f"rt replay convert: {dst}: python-can's {fmt} writer failed on {a.src}: {why}; nothing written",
              file=sys.stderr)
        return 2
    notes: list[str] = []
    problems: dict[str, int] = {}
    numbered = fmt in _NUMBERED
    has_chan = any(m.channel is not None for m in back)
    if not has_chan:
        chans = {wire(m, a.channel)[1] for m in msgs}
        if len(chans) > 1:
            problems[f"channel ({len(chans)} channels, the format holds none)"] = len(msgs)
        else:
            notes.append(f"the {fmt} format holds no channel (all frames were on {chans.pop()})")
    # ASC holds times from the start of measurement (the header has the start to the ms), and
    # python-can reads them so: a log on the epoch clock compares from its first frame
    rel = fmt == ".asc" and msgs and msgs[0].timestamp >= MEASUREMENT_CLOCK_BEFORE_S
    o_a = msgs[0].timestamp if rel else 0.0
    o_b = back[0].timestamp if rel and back else 0.0
    if rel:
        notes.append("ASC keeps times from the measurement start (python-can reads them so); the start is in "
                     "its header to the ms")
    first = ""
    if len(back) != len(msgs):
        kinds_in = Counter(wire(m, a.channel)[2] for m in msgs)
        kinds_out = Counter(wire(m, a.channel)[2] for m in back)
        for kind in kinds_in:
            if kinds_in[kind] != kinds_out.get(kind, 0):
                problems[f"{kind} frames not written ({kinds_out.get(kind, 0)} of {kinds_in[kind]} read back)"] = \
                    kinds_in[kind] - kinds_out.get(kind, 0)
        first = f"{len(back)} of {len(msgs)} frames read back"
    # PEAK's buses count from 1; python-can writes channel n as bus n + 1 and reads bus n as n
    shift = 1 if fmt == ".trc" else 0
    if shift:
        notes.append("TRC buses count from 1: python-can writes channel n (can<n>) as bus n+1 and reads bus n "
                     "back as channel n")
    for i, (x, y) in enumerate(zip(msgs, back) if len(back) == len(msgs) else ()):
        wx = wire(x, a.channel, o_a, numbered, shift)
        wy = wire(y, a.channel, o_b, numbered)
        if not has_chan:
            wx, wy = (wx[0], None) + wx[2:], (wy[0], None) + wy[2:]
        d = wire_diff(wx, wy)
        for f in d:
            key = f"{f} of {wx[2]} frames"
            problems[key] = problems.get(key, 0) + 1
        if d and not first:
            first = (f"frame {i + 1}: {candump_text(x, a.channel)[:90]} read back as "
                     f"{candump_text(y, a.channel)[:90]}")
    if problems:
        tmp.unlink(missing_ok=True)
        what = "; ".join(f"{k}: {v}" for k, v in problems.items())
        print(f"rt replay convert: {dst}: python-can's {fmt} writer does not keep every frame of {a.src} ({what}; "
              f"first: {first}); nothing written. Choose .log (candump -L), .blf or .mf4, which keep every kind", file=sys.stderr)
        return 2
    os.replace(tmp, dst)
    if numbered and any(not str(m.channel).startswith("can") and not str(m.channel).isdigit() for m in msgs):
        notes.append(f"{fmt} stores channel numbers: {', '.join(sorted({str(m.channel) for m in msgs}))} written "
                     "by number (read back as can<n>)")
    for n in notes:
        print(f"rt replay convert: note: {n}", file=sys.stderr)
    kinds = {"FD": sum(m.is_fd and not m.is_remote_frame and not m.is_error_frame for m in msgs),
             "remote": sum(m.is_remote_frame for m in msgs), "error": sum(m.is_error_frame for m in msgs)}
    extra = ", ".join(f"{v} {k}" for k, v in kinds.items() if v)
    print(f"wrote {dst} ({k} frames{', ' + extra if extra else ''}, {float(src.t_s[-1]):.1f} s; read back with "
          f"python-can: every frame equal)", file=sys.stderr)
    return 0


def candump_text(m, default_if: str) -> str:
    from .frames import candump_line, log_if
    return candump_line(m, log_if(m.channel, default_if))


def _decode(a: argparse.Namespace) -> int:
    from rt.drivers.codec import DEFAULT_DBC, Codec, RxStatus
    from rt.drivers.logmap import SIGNAL_COLUMNS
    from rt.logio import write_log

    from .frames import read_messages

    try:
        codec = Codec(a.dbc or DEFAULT_DBC)
        reader, notes = read_messages(a.src, a.allow_truncated)
    except (ValueError, OSError) as e:
        print(f"rt replay decode: {e}", file=sys.stderr)
        return 2
    for n in notes:
        print(f"rt replay decode: note: {n}", file=sys.stderr)
    frames = [m for m in reader if not (m.is_error_frame or m.is_remote_frame)]
    if not frames:
        print(f"rt replay decode: {a.src}: no data frames", file=sys.stderr)
        return 2
    t0 = min(m.timestamp for m in frames)
    period = 1.0 / a.rate_hz
    n_rows = int(round((max(m.timestamp for m in frames) - t0) / period)) + 1
    cols: dict[str, np.ndarray] = {"t_s": t0 + np.arange(n_rows) * period}
    for msg, sigmap in SIGNAL_COLUMNS.items():
        if msg in codec.by_name:
            for col in sigmap.values():
                cols[col] = np.full(n_rows, np.nan)
    counts = {"unknown_id": 0, "not_carried": 0, "bad_dlc": 0, "bad_crc": 0, "bad_counter": 0}
    unknown: dict[int, int] = {}
    for mc in codec.by_id.values():
        mc.reset_rx()
    for m in frames:
        mc = codec.by_id.get(m.arbitration_id)
        if mc is None or m.is_extended_id:
            counts["unknown_id"] += 1
            unknown[m.arbitration_id] = unknown.get(m.arbitration_id, 0) + 1
            continue
        sigmap = SIGNAL_COLUMNS.get(mc.name)
        if sigmap is None:
            counts["not_carried"] += 1             # the controller's outputs: not drive-log columns
            continue
        vals = [0.0] * len(mc.signals)
        stc = mc.decode_into(bytes(m.data), vals)
        if stc == RxStatus.BAD_DLC:
            counts["bad_dlc"] += 1
            continue
        if stc == RxStatus.BAD_CRC:
            counts["bad_crc"] += 1
            continue
        if stc in (RxStatus.BAD_COUNTER, RxStatus.STUCK_COUNTER):
            counts["bad_counter"] += 1             # kept: the values decode fine
        r = int(round((m.timestamp - t0) / period))
        for sig, col in sigmap.items():
            cols[col][r] = vals[mc.index[sig]]
    # columns a log never had stay out (an all-NaN column would read as a sensor that never sent)
    cols = {k: v for k, v in cols.items() if k == "t_s" or np.isfinite(v).any()}
    side = {"source": f"rt replay decode {Path(a.src).name} ({codec.path.name}, {a.rate_hz:g} Hz rows)"}
    out = write_log(a.output, cols, side)
    msg = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
    print(f"wrote {out} ({n_rows} rows){'; skipped: ' + msg if msg else ''}", file=sys.stderr)
    if unknown:
        print("rt replay decode: unknown IDs: " + ", ".join(f"0x{k:X} x{v}" for k, v in sorted(unknown.items())),
              file=sys.stderr)
    return 0
