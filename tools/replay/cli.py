"""``rt replay``: drive logs and raw CAN logs onto any python-can bus, plus conversions.

    rt replay LOG [--interface virtual --channel vcan0] [--speed 1] [--record out.log] ...
    rt replay convert drive.csv.gz drive.log            (.log candump -L, .asc, .blf, .csv, .trc)
    rt replay decode drive.log [--dbc dbc/rt.dbc] -o drive.csv.gz

LOG is a drive log (LOG_FORMAT.md, ``.csv``/``.csv.gz``: encoded with the DBC, every
message on its own cycle with counters and CRCs) or a raw CAN log (candump ``-L``
``.log``, ``.asc``, ``.blf``, ``.trc``, python-can ``.csv``: replayed with its own timing).
"""
from __future__ import annotations

import argparse
import gzip
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "load_source", "parse_filter", "Source"]

RAW_SUFFIXES = (".log", ".asc", ".blf", ".trc")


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
    name = path.name.lower()
    if not (name.endswith(".csv") or name.endswith(".csv.gz")):
        return False
    opener = gzip.open if name.endswith(".gz") else open
    with opener(path, "rt") as f:
        head = f.readline()
    return not head.lower().startswith("timestamp,arbitration_id")     # python-can's CSV header


def load_source(path: str | Path, dbc: str | None = None, start_s: float | None = None, end_s: float | None = None,
                filters: list[tuple[int, int, bool]] | None = None) -> Source:
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file")
    notes: list[str] = []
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
    else:
        import can

        if p.suffix.lower() not in RAW_SUFFIXES + (".csv",):
            raise ValueError(f"{p}: unknown log type (drive log .csv/.csv.gz, or CAN log {', '.join(RAW_SUFFIXES)}, "
                             f".csv)")
        ts, idl, payloads, chans, ext = [], [], [], [], []
        skipped = 0
        try:
            for m in can.LogReader(str(p)):
                if m.is_error_frame or m.is_remote_frame:
                    skipped += 1
                    continue
                ts.append(m.timestamp)
                idl.append(m.arbitration_id)
                payloads.append(bytes(m.data))
                chans.append(None if m.channel is None else str(m.channel))
                ext.append(bool(m.is_extended_id))
        except Exception as e:  # the readers raise ValueError, struct.error, ... on a malformed line
            raise ValueError(f"{p}: cannot read CAN log after {len(ts)} frame(s): {type(e).__name__}: {e}") from None
        if not ts:
            raise ValueError(f"{p}: no data frames in the log")
        if skipped:
            notes.append(f"{skipped} error/remote frame(s) not replayed")
        t = np.asarray(ts, dtype=float)
        order = np.argsort(t, kind="stable")
        if (order != np.arange(t.size)).any():
            notes.append("frames were not in time order: sorted")
        t = t[order]
        idl = [idl[i] for i in order]
        payloads = [payloads[i] for i in order]
        chans = [chans[i] for i in order]
        ext = [ext[i] for i in order]
        t0 = float(t[0])
        t = t - t0
        ids = np.asarray(idl, dtype=np.int64)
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
    return Source(np.asarray(t, dtype=float), np.asarray(ids), payloads, chans, ext, t0, kind, notes)


# ---------------------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="replay_command", metavar="{play,convert,decode}")
    pl = s.add_parser("play", help="send a log onto a bus (the default: 'rt replay LOG' means 'rt replay play LOG')",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pl.add_argument("log", help="drive log (.csv/.csv.gz) or CAN log (.log candump -L, .asc, .blf, .trc, .csv)")
    pl.add_argument("--interface", default="virtual", choices=("socketcan", "virtual", "udp_multicast"))
    pl.add_argument("--channel", help="target channel: vcan0 / can0 (socketcan, default vcan0), a virtual channel or a "
                                      "multicast group (default 'rt': python-can's default group)")
    pl.add_argument("--map", action="append", default=[], metavar="SRC=DST",
                    help="CAN logs: send frames recorded on SRC to channel DST (repeatable), as canplayer's vcan0=can0")
    pl.add_argument("--filter", action="append", default=[], metavar="ID:MASK",
                    help="hex id:mask to accept, id~mask to reject (repeatable)")
    pl.add_argument("--loop", type=int, default=1, help="play the log this many times (0 = forever)")
    pl.add_argument("--start", type=float, help="first second of the log to play (from the log's start)")
    pl.add_argument("--end", type=float, help="last second of the log to play")
    pl.add_argument("--speed", type=float, default=1.0, help="time factor: 2 plays twice as fast, 0.05 twenty times slower")
    pl.add_argument("--stall-policy", choices=("reanchor", "burst"), default="reanchor",
                    help="after a stall longer than --stall-ms: re-anchor the schedule, or burst the backlog")
    pl.add_argument("--stall-ms", type=float, default=10.0)
    pl.add_argument("--dbc", help="DBC for drive logs (default: the shipped dbc/rt.dbc)")
    pl.add_argument("--drop", action="append", default=[], metavar="ID@FROM[-TO]",
                    help="fault injection: do not send hex ID from FROM s (to TO s), e.g. 102@5-8")
    pl.add_argument("--record", help="capture everything on the bus (replayed frames and the controller's outputs) "
                                     "to this candump -L log")
    pl.add_argument("--dry-run", action="store_true", help="print candump -L lines to stdout instead of sending")
    pl.add_argument("--report-json", help="write the timing report to this file")
    pl.add_argument("--no-progress", action="store_true")
    pl.set_defaults(func=_play)
    cv = s.add_parser("convert", help="drive log -> CAN log (.log candump -L, .asc, .blf, .csv, .trc)")
    cv.add_argument("src")
    cv.add_argument("dst")
    cv.add_argument("--dbc")
    cv.add_argument("--channel", default="vcan0", help="channel name written into the CAN log")
    cv.set_defaults(func=_convert)
    dc = s.add_parser("decode", help="CAN log -> drive log (LOG_FORMAT.md)")
    dc.add_argument("src")
    dc.add_argument("-o", "--output", required=True, help="drive log to write (.csv or .csv.gz; sidecar .json beside it)")
    dc.add_argument("--dbc")
    dc.add_argument("--rate-hz", type=float, default=1000.0,
                    help="row rate of the drive log: each row holds the last sample of each signal in its period")
    dc.set_defaults(func=_decode)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def fix_argv(argv: list[str]) -> list[str]:
    """``rt replay LOG ...`` is ``rt replay play LOG ...``."""
    if len(argv) >= 2 and argv[0] == "replay" and argv[1] not in ("play", "convert", "decode", "-h", "--help"):
        return ["replay", "play"] + argv[1:]
    return argv


def _parse_drop(spec: str) -> tuple[int, float, float]:
    m = re.fullmatch(r"([0-9A-Fa-f]{1,8})@([0-9.]+)(?:-([0-9.]+))?", spec.strip())
    if not m:
        raise ValueError(f"--drop {spec!r}: expected hexID@FROM[-TO] in seconds, e.g. 102@5-8")
    return int(m.group(1), 16), float(m.group(2)), float(m.group(3)) if m.group(3) else float("inf")


def _play(a: argparse.Namespace) -> int:
    import can

    from .player import play

    if a.channel is None:
        a.channel = "vcan0" if a.interface == "socketcan" or a.dry_run else "rt"
    try:
        filters = [parse_filter(f) for f in a.filter]
        drops = [_parse_drop(d) for d in a.drop]
        mapping = {}
        for spec in a.map:
            if "=" not in spec:
                raise ValueError(f"--map {spec!r}: expected SRC=DST, e.g. vcan0=can0")
            src, dst = spec.split("=", 1)
            mapping[src] = dst
        if a.speed <= 0:
            raise ValueError(f"--speed {a.speed}: must be positive")
        if a.loop < 0:
            raise ValueError(f"--loop {a.loop}: must be >= 0")
        src = load_source(a.log, a.dbc, a.start, a.end, filters)
    except ValueError as e:
        print(f"rt replay: {e}", file=sys.stderr)
        return 2
    for n in src.notes:
        print(f"rt replay: note: {n}", file=sys.stderr)
    keep = np.ones(len(src.t_s), dtype=bool)
    for fid, t0, t1 in drops:
        keep &= ~((src.ids == fid) & (src.t_s >= t0) & (src.t_s < t1))
    idx = np.nonzero(keep)[0]
    t = src.t_s[idx]
    ids = src.ids[idx]
    payloads = [src.payloads[i] for i in idx]
    chans = [src.channels[i] for i in idx]
    ext = [src.extended[i] for i in idx]
    if a.dry_run:
        out = sys.stdout
        try:
            for k in range(max(a.loop, 1)):
                span = (float(t[-1]) + 1e-3) * k
                for i in range(len(t)):
                    ch = mapping.get(chans[i], chans[i]) if chans[i] else a.channel
                    fid = f"{ids[i]:08X}" if ext[i] else f"{ids[i]:03X}"
                    out.write(f"({src.t0_abs + span + t[i]:.6f}) {ch} {fid}#{payloads[i].hex().upper()}\n")
            out.flush()
        except BrokenPipeError:          # e.g. piped into head: stop quietly
            sys.stderr.close()
        return 0
    targets = sorted({mapping.get(c, c) if c else a.channel for c in chans} or {a.channel})
    if len(targets) > 1 and a.interface != "virtual" and a.interface != "socketcan":
        print("rt replay: --map to several channels needs socketcan or virtual", file=sys.stderr)
    try:
        buses = {ch: can.Bus(interface=a.interface, channel=_group(a.interface, ch), receive_own_messages=False)
                 for ch in targets}
        rec_bus = rec_writer = None
        if a.record:
            rec_bus = can.Bus(interface=a.interface, channel=_group(a.interface, targets[0]), receive_own_messages=False)
            from .player import RecordWriter

            rec_writer = RecordWriter(can.CanutilsLogWriter(a.record, channel=targets[0]))
    except Exception as e:  # CanInitializationError, OSError: say which interface failed
        print(f"rt replay: cannot open {a.interface} {targets}: {type(e).__name__}: {e}", file=sys.stderr)
        return 3
    bar = None
    if not a.no_progress and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(total=len(t) * max(a.loop, 1), unit="frame", desc="replay", file=sys.stderr)
    reports = []
    try:
        k = 0
        while a.loop == 0 or k < a.loop:
            if len(targets) == 1:
                bus = buses[targets[0]]
                done = [0]

                def prog(i, done=done):
                    if bar is not None:
                        bar.update(i - done[0])
                        done[0] = i
                st = play(t, ids, payloads, bus, a.speed, a.stall_policy, a.stall_ms / 1000.0,
                          record_bus=rec_bus, record_writer=rec_writer, progress=prog, extended=ext)
            else:
                st = _play_multi(t, ids, payloads, chans, ext, buses, mapping, a)
            reports.append(st.report())
            k += 1
    except KeyboardInterrupt:
        pass
    finally:
        if bar is not None:
            bar.close()
        for b in buses.values():
            b.shutdown()
        if rec_bus is not None:
            rec_bus.shutdown()
            rec_writer.stop()
    rep = reports[-1] if reports else {}
    if len(reports) > 1:
        rep = dict(rep, loops=len(reports), sent=sum(r["sent"] for r in reports),
                   dropped=sum(r["dropped"] for r in reports))
    record_failed = rec_writer is not None and rec_writer.error
    if record_failed:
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


def _play_multi(t, ids, payloads, chans, ext, buses, mapping, a):
    """Several target channels: one schedule, each frame to its mapped bus."""
    from .player import PlayStats, play

    class _Fan:
        def __init__(self):
            self.i = 0

        def send(self, msg, timeout=None):
            c = chans[self.i]
            buses[mapping.get(c, c) if c else a.channel].send(msg, timeout=timeout)
            self.i += 1

    fan = _Fan()
    st: PlayStats = play(t, ids, payloads, fan, a.speed, a.stall_policy, a.stall_ms / 1000.0, extended=ext, retries=0)
    return st


def _group(interface: str, ch: str) -> str:
    if interface == "udp_multicast" and ch == "rt":
        from can.interfaces.udp_multicast import UdpMulticastBus
        return UdpMulticastBus.DEFAULT_GROUP_IPv4
    return ch


def _convert(a: argparse.Namespace) -> int:
    import can

    try:
        src = load_source(a.src, a.dbc)
    except ValueError as e:
        print(f"rt replay convert: {e}", file=sys.stderr)
        return 2
    if src.kind != "drive log":
        print(f"rt replay convert: {a.src} is already a CAN log", file=sys.stderr)
        return 2
    dst = Path(a.dst)
    if dst.suffix.lower() not in (".log", ".asc", ".blf", ".csv", ".trc"):
        print(f"rt replay convert: {dst}: choose .log (candump -L), .asc, .blf, .csv or .trc", file=sys.stderr)
        return 2
    for n in src.notes:
        print(f"rt replay convert: note: {n}", file=sys.stderr)
    with can.Logger(str(dst)) as w:
        for i in range(len(src.t_s)):
            w.on_message_received(can.Message(timestamp=src.t0_abs + float(src.t_s[i]), arbitration_id=int(src.ids[i]),
                                              is_extended_id=False, data=src.payloads[i], channel=a.channel))
    print(f"wrote {dst} ({len(src.t_s)} frames, {float(src.t_s[-1]):.1f} s)", file=sys.stderr)
    return 0


def _decode(a: argparse.Namespace) -> int:
    import can

    from rt.drivers.codec import DEFAULT_DBC, Codec, RxStatus
    from rt.drivers.logmap import SIGNAL_COLUMNS
    from rt.logio import write_log

    try:
        codec = Codec(a.dbc or DEFAULT_DBC)
        reader = list(can.LogReader(a.src))
    except (ValueError, OSError) as e:
        print(f"rt replay decode: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # malformed CAN log line
        print(f"rt replay decode: {a.src}: cannot read: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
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
