"""CAN frames as they were: read any CAN log into ``can.Message`` objects with every flag
kept, and write them in candump ``-L`` form exactly as can-utils does.

Rules (can-utils ``lib.c`` ``snprintf_canframe`` and ``candump.c`` for ``-L``):

* ``(SSSSSSSSSS.UUUUUU) IF FRAME``: seconds zero-padded to 10 digits, microseconds to 6;
* a standard ID is 3 upper-case hex digits, an extended one 8;
* classic data ``ID#DATA``; a remote frame ``ID#R`` with its DLC as one hex digit when it
  is 1..8; an FD frame ``ID##F DATA`` with ``F`` the flags nibble (BRS 1, ESI 2);
* an error frame carries ``CAN_ERR_FLAG`` (0x20000000) and its error class in the ID,
  printed as 8 digits, then its 8 data bytes (``CAN_ERR_DLC``); a frame from a log that
  records no class is a bus error (0x80), as can-utils' ``asc2log`` writes it.

The interface name (``log-if``) of a frame: its channel as the log has it, an integer
channel ``n`` (python-can's BLF/ASC/TRC channels) as ``can<n>`` (python-can's own candump
writer does the same), and a frame without a channel gets the default.

Reading: candump ``.log`` (and ``.log.gz``) with our own parser, so that a bad line is
named by its number and error frames keep their class bits; every other format with
python-can's readers (``.gz`` for the text ones), the text ones through a line counter so
that what python-can raises, logs or skips is named by its line.  A BLF whose header
promises more bytes or objects than the file holds is truncated, and so is a text log
whose last record is cut: an error naming the object or line, unless ``allow_truncated``
(then what is before it is read, and a note says what was lost).
"""
from __future__ import annotations

import gzip
import logging
import os
import re
from pathlib import Path

import can

__all__ = ["CAN_ERR_FLAG", "FORMATS", "candump_line", "extended", "log_if", "parse_candump_line", "read_messages",
           "wire", "wire_diff", "write_messages", "LogError"]

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS, CANFD_ESI = 0x01, 0x02
FORMATS = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4")   # python-can's Logger/LogReader suffixes
GZ_OK = (".log", ".asc", ".csv", ".trc")                   # the text ones: python-can reads and writes them gzipped
_LINE = re.compile(r"\((\d+)\.(\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{1,8})#(.*?)(?:\s+[RT])?\s*$")


class LogError(ValueError):
    """A CAN log that cannot be read as it claims to be: names the file and the line or object."""


def log_if(channel, default: str) -> str:
    if channel is None or channel == "":
        return default
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{int(channel)}"
    return str(channel)


CAN_ERR_BUSERROR = 0x80
CAN_ERR_DLC = 8


def error_class(msg: can.Message) -> int:
    """An error frame's class bits as SocketCAN has them; a log that records none (ASC, and
    python-can's writers) means a bus error, 0x80, as can-utils' asc2log and python-can write it."""
    return (msg.arbitration_id & CAN_EFF_MASK) or CAN_ERR_BUSERROR


def extended(msg: can.Message) -> bool:
    """An ID above 0x7FF is extended whatever the flag says (some BLF writers leave it unset)."""
    return bool(msg.is_extended_id) or msg.arbitration_id > 0x7FF


def wire(msg: can.Message, default_if: str = "vcan0", origin: float = 0.0, numbered: bool = False,
         shift: int = 0) -> tuple:
    """A frame as it is on the bus (ISO 11898, as SocketCAN carries it): the key that two
    readings of one frame must share.  Flags a frame cannot have are dropped: CAN FD has no
    remote frame and an error frame is neither FD nor classic (FD/BRS/ESI of those are
    ignored); a classic data frame's DLC 9..15 means 8 bytes.  Time in whole microseconds
    from ``origin``; the channel as :func:`log_if` names it (``numbered``: its number, as the
    formats that store channel numbers keep it: vcan0 and can0 are both 0; plus ``shift``)."""
    t = int(round((msg.timestamp - origin) * 1e6))
    ch = log_if(msg.channel, default_if)
    if numbered:
        from can.util import channel2int
        ch = channel2int(ch)
        ch = None if ch is None else ch + shift
    if msg.is_error_frame:
        return (t, ch, "error", error_class(msg))
    if msg.is_remote_frame:
        return (t, ch, "remote", msg.arbitration_id, extended(msg), min(msg.dlc, 8))
    if msg.is_fd:
        return (t, ch, "fd", msg.arbitration_id, extended(msg), bool(msg.bitrate_switch),
                bool(msg.error_state_indicator), bytes(msg.data))
    return (t, ch, "data", msg.arbitration_id, extended(msg), bytes(msg.data))


_WIRE_FIELDS = {"error": ("time", "channel", "kind", "error class"),
                "remote": ("time", "channel", "kind", "ID", "extended", "DLC"),
                "fd": ("time", "channel", "kind", "ID", "extended", "BRS", "ESI", "data"),
                "data": ("time", "channel", "kind", "ID", "extended", "data")}


def wire_diff(a: tuple, b: tuple) -> list[str]:
    """What differs between two :func:`wire` keys, by name ('time', 'kind', 'data', ...)."""
    if a[2] != b[2]:
        return ["kind"] + (["time"] if a[0] != b[0] else [])
    return [f for f, x, y in zip(_WIRE_FIELDS[a[2]], a, b) if x != y]


def _stamp(t: float) -> str:
    us = int(round(t * 1e6))
    return f"({us // 1_000_000:010d}.{us % 1_000_000:06d})"


def candump_line(msg: can.Message, ifname: str) -> str:
    """One candump ``-L`` line (no newline)."""
    if msg.is_error_frame:                     # always CAN_ERR_DLC bytes, as the kernel sends them
        data = (bytes(msg.data or b"") + bytes(CAN_ERR_DLC))[:CAN_ERR_DLC]
        frame = f"{CAN_ERR_FLAG | error_class(msg):08X}#{data.hex().upper()}"
    else:
        fid = f"{msg.arbitration_id:08X}" if extended(msg) else f"{msg.arbitration_id:03X}"
        if msg.is_remote_frame:
            frame = f"{fid}#R" + (f"{min(msg.dlc, 8):X}" if msg.dlc > 0 else "")     # DLC 9..15: 8
        elif msg.is_fd:
            flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
            frame = f"{fid}##{flags:X}{bytes(msg.data).hex().upper()}"
        else:
            frame = f"{fid}#{bytes(msg.data).hex().upper()}"
    return f"{_stamp(msg.timestamp)} {ifname} {frame}"


_FD_LENS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def parse_candump_line(line: str) -> can.Message | None:
    """A candump ``-L`` line as canplayer reads it; ``None`` for a blank or comment line.
    Raises ``ValueError`` saying what is wrong."""
    s = line.strip()
    if not s or s.startswith("#"):
        return None
    m = _LINE.fullmatch(s)
    if not m:
        raise ValueError(f"not a candump -L line: {s[:60]!r}")
    sec, frac, ifname, fid, rest = m.groups()
    t = int(sec) + int(frac) / 10 ** len(frac)
    can_id = int(fid, 16)
    ext = len(fid) > 3
    if ext and can_id & CAN_ERR_FLAG:
        data = _hex(rest, 8)
        return can.Message(timestamp=t, arbitration_id=can_id & CAN_EFF_MASK, is_extended_id=True,
                           is_error_frame=True, data=data, channel=ifname)
    if can_id > CAN_EFF_MASK or (not ext and can_id > 0x7FF):
        raise ValueError(f"CAN ID {fid} out of range")
    if rest.startswith("#"):                                   # FD
        if len(rest) < 2 or rest[1] not in "0123456789ABCDEFabcdef":
            raise ValueError("FD frame without its flags nibble (ID##<flags><data>)")
        flags = int(rest[1], 16)
        data = _hex(rest[2:], 64)
        if len(data) not in _FD_LENS:
            raise ValueError(f"FD frame of {len(data)} bytes (an FD length is one of {_FD_LENS})")
        return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=ext, is_fd=True,
                           bitrate_switch=bool(flags & CANFD_BRS), error_state_indicator=bool(flags & CANFD_ESI),
                           data=data, channel=ifname)
    if rest[:1] in ("R", "r"):
        dlc = int(rest[1], 16) if len(rest) > 1 else 0
        if len(rest) > 2 or dlc > 8:
            raise ValueError(f"remote frame {rest!r}: expected R or R<dlc 0-8>")
        return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=ext, is_remote_frame=True, dlc=dlc,
                           channel=ifname)
    return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=ext, data=_hex(rest, 8), channel=ifname)


def _hex(s: str, most: int) -> bytes:
    s = s.replace(".", "")                                     # canplayer accepts 11.22.33
    if len(s) % 2 or not re.fullmatch(r"[0-9A-Fa-f]*", s):
        raise ValueError(f"data {s[:40]!r} is not whole hex bytes")
    b = bytes.fromhex(s)
    if len(b) > most:
        raise ValueError(f"{len(b)} data bytes (at most {most})")
    return b


def _is_candump(p: Path) -> bool:
    n = p.name.lower()
    return n.endswith(".log") or n.endswith(".log.gz")


def _suffix(p: Path) -> str:
    """The format suffix of ``p`` (``.asc`` for ``x.asc.gz``), lower case."""
    n = p.name.lower().removesuffix(".gz")
    return os.path.splitext(n)[1]


class _Lines:
    """A text file that counts the lines read from it, so that an error raised (or a warning
    logged) inside python-can's text readers can name its line."""

    def __init__(self, f) -> None:
        self.f, self.n = f, 0
        self.since: list[tuple[int, str]] = []      # lines read since the reader last gave a frame

    def __iter__(self):
        return self

    def __next__(self) -> str:
        line = next(self.f)
        self.n += 1
        self.since.append((self.n, line))
        return line

    def readline(self, *a) -> str:
        line = self.f.readline(*a)
        if line:
            self.n += 1
            self.since.append((self.n, line))
        return line

    def skipped(self) -> list[tuple[int, str]]:
        """The lines read before the one that gave the latest frame (the reader skipped them)."""
        out, self.since = self.since[:-1], []
        return out

    def read(self, *a):
        return self.f.read(*a)

    def write(self, s):                  # python-can takes an object with read and write as a file
        raise OSError("read-only")

    def close(self) -> None:
        self.f.close()

    @property
    def closed(self) -> bool:
        return self.f.closed


class _Warnings(logging.Handler):
    """python-can's readers log a line they cannot parse and skip it: collect those."""

    def __init__(self, lines: _Lines | None) -> None:
        super().__init__(logging.WARNING)
        self.lines, self.seen = lines, []

    def emit(self, record) -> None:
        self.seen.append((self.lines.n if self.lines is not None else 0, record.getMessage()))


# an ASC line that has the shape of a frame (time, channel, ..., Rx/Tx): python-can's reader
# skips what it cannot parse; a skipped line of this shape is a corrupt frame, not an event
_ASC_FRAME_SHAPE = re.compile(
    r"^\s*\d+\.\d+\s+(?:\S+\s+[0-9A-Fa-f]{1,8}x?\s+\S+\s+[dr]\s"          # time chan id Rx d|r
    r"|CANFD\s+\S+\s+\S+\s+[0-9A-Fa-f]{1,8}x?\s)", re.IGNORECASE)       # time CANFD chan Rx id
# what else an ASC file holds: blank lines, comments, the header, trigger blocks, events
_ASC_OTHER = re.compile(r"^\s*(?:$|//|date\s|base\s|internal events|no internal events|begin triggerblock|"
                        r"end triggerblock|\d+\.\d+\s)", re.IGNORECASE)


def _check_text_frame(m: can.Message | None, lines: _Lines, suffix: str) -> str:
    """'line: what is wrong' for a frame of a text log that cannot be as the file says (or, with
    ``m`` None at the end, for the lines after the last frame), or ''."""
    skipped = lines.skipped() if m is not None else lines.since
    for n, text in skipped:
        if suffix == ".asc" and _ASC_FRAME_SHAPE.match(text):
            return f"{n}: cannot read: a frame line python-can's reader could not parse: {text.strip()[:70]!r}"
        if suffix == ".asc" and not _ASC_OTHER.match(text):
            return f"{n}: cannot read: not an ASC line (no timestamp): {text.strip()[:70]!r}"
    if m is not None and not (m.is_remote_frame or m.is_error_frame):
        want = m.dlc if m.is_fd else min(m.dlc, 8)
        if len(m.data) < want:
            return (f"{lines.n}: a frame with {len(m.data)} data byte(s) where its DLC says {want} (the line is "
                    "cut or corrupt)")
    return ""


def _last_record(p: Path, n: int) -> bool:
    """Whether line ``n`` of the text log ``p`` is its last non-blank one (a cut file's end)."""
    with (gzip.open(p, "rt", errors="replace") if p.name.lower().endswith(".gz") else open(p, errors="replace")) as f:
        return all(not line.strip() for k, line in enumerate(f, 1) if k > n)


def _collect_quietly() -> None:
    import gc
    import sys

    hook, sys.unraisablehook = sys.unraisablehook, lambda u: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


def _reader(p: Path, suffix: str):
    """python-can's reader for ``p`` and, for the text formats, the line counter it reads through."""
    from can.io import ASCReader, BLFReader, CSVReader, TRCReader

    if suffix == ".blf":
        return BLFReader(str(p)), None
    if suffix == ".mf4":
        try:
            from can.io import MF4Reader
            return MF4Reader(str(p)), None
        except ImportError:
            raise LogError(f"{p}: reading .mf4 needs asammdf: pip install -e '.[offline]' (or pip install "
                           "asammdf)") from None
    f = gzip.open(p, "rt", errors="replace") if p.name.lower().endswith(".gz") else open(p, errors="replace")
    lines = _Lines(f)
    cls = {".asc": ASCReader, ".trc": TRCReader, ".csv": CSVReader}[suffix]
    return cls(lines), lines


def read_messages(path: str | Path, allow_truncated: bool = False, stdin=None) -> tuple[list[can.Message], list[str]]:
    """Every frame of a CAN log, of every kind, in file order, and notes (what was lost)."""
    notes: list[str] = []
    if str(path) == "-":
        import sys
        return _read_candump(stdin if stdin is not None else sys.stdin, "<stdin>", allow_truncated, notes), notes
    p = Path(path)
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a CAN log")
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise LogError(f"{p}: empty file")
    if _is_candump(p):
        opener = gzip.open if p.name.lower().endswith(".gz") else open
        try:
            with opener(p, "rt", errors="replace") as f:
                return _read_candump(f, str(p), allow_truncated, notes), notes
        except (OSError, EOFError) as e:                       # a cut .gz
            raise LogError(f"{p}: {type(e).__name__}: {e}") from None
    suffix = _suffix(p)
    if suffix not in FORMATS or (p.name.lower().endswith(".gz") and suffix not in GZ_OK):
        raise LogError(f"{p}: unknown CAN log type (candump -L .log, .asc, .blf, .csv, .trc, .mf4; .gz for "
                       f"{', '.join(GZ_OK)})")
    msgs: list[can.Message] = []
    lines = None
    log = logging.getLogger("can.io")
    bad = ""
    at_end = False                      # the bad record was the file's last (a cut file)
    try:
        reader, lines = _reader(p, suffix)
        catch = _Warnings(lines)
        log.addHandler(catch)
        try:
            for m in reader:
                msgs.append(m)
                if catch.seen:
                    break
                if lines is not None:
                    bad = _check_text_frame(m, lines, suffix)
                    if bad:
                        break
            if lines is not None and not bad and not catch.seen:
                bad = _check_text_frame(None, lines, suffix)
        finally:
            log.removeHandler(catch)
            if lines is not None:
                lines.close()
    except LogError:
        raise
    except Exception as e:  # noqa: BLE001 - the readers raise ValueError, struct.error, BLFParseError, ...
        where = f"{p}:{lines.n}" if lines is not None else f"{p}: object {len(msgs) + 1}"
        failed = f"{where}: cannot read: {type(e).__name__}: {e}"
    else:
        failed = ""
    if failed:
        _collect_quietly()              # asammdf's half-built MDF object raises in __del__: not the user's news
        raise LogError(failed)
    if lines is not None and (catch.seen or bad):
        where = catch.seen[0][0] if catch.seen else int(bad.split(":")[0])
        at_end = _last_record(p, where)
    if (catch.seen or bad) and at_end and allow_truncated:
        # the last record is cut (a logger that died mid-line): replay what is before it
        if bad and msgs:
            msgs.pop()                  # the cut frame was read short: not replayed
        notes.append(f"truncated: the last record (line {where}) is cut and was not read")
        return msgs, notes
    hint = "; it is the file's last record: --allow-truncated replays what is before it" if at_end else ""
    if catch.seen:
        n, text = catch.seen[0]
        raise LogError(f"{p}:{n}: cannot read: {text}{hint}")
    if bad:
        raise LogError(f"{p}:{bad}{hint}")
    if suffix == ".blf":
        size = p.stat().st_size
        want, objs = getattr(reader, "file_size", 0), getattr(reader, "object_count", 0)
        if (want and size < want) or (objs and len(msgs) < objs and size < want):
            lost = f"the header records {objs} objects in {want} bytes; the file has {size} bytes and " \
                   f"{len(msgs)} frames were read (truncated at object {len(msgs) + 1})"
            if not allow_truncated:
                raise LogError(f"{p}: truncated BLF: {lost}; --allow-truncated replays what is there")
            notes.append(f"truncated BLF: {lost}: {max(objs - len(msgs), 0)} object(s) lost")
    return msgs, notes


def _read_candump(f, name: str, allow_truncated: bool = False, notes: list | None = None) -> list[can.Message]:
    out = []
    for n, line in enumerate(f, 1):
        if not line.endswith("\n"):             # only the last line can lack it: candump ends every line
            if line.strip():
                if not allow_truncated:
                    raise LogError(f"{name}:{n}: truncated: the last line has no line end (the file was cut "
                                   "there); --allow-truncated reads what is before it")
                if notes is not None:
                    notes.append(f"truncated: line {n} of {name} was cut and not read")
                break
        try:
            m = parse_candump_line(line)
        except ValueError as e:
            raise LogError(f"{name}:{n}: {e}") from None
        if m is not None:
            out.append(m)
    return out


def write_messages(path: str | Path, msgs, default_if: str = "vcan0") -> int:
    """Write frames to any python-can log format; candump ``.log`` (and ``.log.gz``) with
    :func:`candump_line` (exactly can-utils' form).  Returns the number written."""
    w = open_writer(path, default_if)
    k = 0
    try:
        for m in msgs:
            w.on_message_received(m)
            k += 1
    finally:
        w.stop()
    return k


def file_kind_ok(path: str | Path) -> bool:
    """Whether ``path`` names a CAN log format :func:`write_messages` can write."""
    p = Path(path)
    return _suffix(p) in FORMATS and (not p.name.lower().endswith(".gz") or _suffix(p) in GZ_OK)


class CandumpWriter:
    """A python-can ``Listener``-like writer of candump ``-L`` lines (``--record``, ``-v``)."""

    def __init__(self, file, default_if: str = "vcan0") -> None:
        self._own = isinstance(file, (str, Path))
        if self._own:
            p = Path(file)
            self.file = (gzip.open(p, "wt") if p.name.lower().endswith(".gz") else open(p, "w"))
        else:
            self.file = file
        self.default_if = default_if

    def on_message_received(self, m: can.Message) -> None:
        self.file.write(candump_line(m, log_if(m.channel, self.default_if)) + "\n")

    def stop(self) -> None:
        if self._own:
            self.file.close()
        else:
            self.file.flush()


# A first timestamp before 1990 is a measurement clock (ASC's and TRC's times from the start
# of measurement), not the epoch: BLF's header cannot hold such a start and python-can's ASC
# and BLF writers would move the log's zero to its first frame.  They are started at 0 instead.
MEASUREMENT_CLOCK_BEFORE_S = 631152000.0


class _Writer:
    """python-can's writer for a format, started so that the times it writes read back as they
    were given (see :data:`MEASUREMENT_CLOCK_BEFORE_S`)."""

    def __init__(self, path: str) -> None:
        self.w = can.Logger(path)
        self.first = True

    def on_message_received(self, m: can.Message) -> None:
        if self.first:
            self.first = False
            if m.timestamp is not None and 0.0 <= m.timestamp < MEASUREMENT_CLOCK_BEFORE_S:
                self._start_at_zero()
        self.w.on_message_received(m)

    def _start_at_zero(self) -> None:
        from datetime import datetime

        from can.io import ASCWriter, BLFWriter

        w = self.w
        if isinstance(w, BLFWriter):
            w.start_timestamp = 0.0
        elif isinstance(w, ASCWriter):           # what ASCWriter.log_event does for its first event, at 0
            w.started = w.last_timestamp = 0.0
            w.file.write(f"Begin Triggerblock {w._format_header_datetime(datetime.fromtimestamp(0.0))}\n")
            w.header_written = True
            w.log_event("Start of measurement")

    def stop(self) -> None:
        self.w.stop()


def open_writer(path: str | Path, default_if: str = "vcan0"):
    """The writer for ``path``: exact candump ``-L`` for ``.log`` (and a path with no known
    suffix, e.g. a device), python-can's for the other formats."""
    if _is_candump(Path(path)) or not file_kind_ok(path):
        return CandumpWriter(path, default_if)
    if _suffix(Path(path)) == ".mf4":
        import importlib.util
        if importlib.util.find_spec("asammdf") is None:
            raise LogError(f"{path}: writing .mf4 needs asammdf: pip install -e '.[offline]' (or pip install "
                           "asammdf)")
    return _Writer(str(path))
