"""CAN frames as they were: read any CAN log into ``can.Message`` objects with every flag
kept, and write them in candump ``-L`` form exactly as can-utils does.

Rules (can-utils ``lib.c`` ``snprintf_canframe`` and ``candump.c`` for ``-L``):

* ``(SSSSSSSSSS.UUUUUU) IF FRAME``: seconds zero-padded to 10 digits, microseconds to 6;
* a standard ID is 3 upper-case hex digits, an extended one 8;
* classic data ``ID#DATA``; a remote frame ``ID#R`` with its DLC as one hex digit when it
  is 1..8; an FD frame ``ID##F DATA`` with ``F`` the flags nibble (BRS 1, ESI 2);
* an error frame carries ``CAN_ERR_FLAG`` (0x20000000) and its error class in the ID,
  printed as 8 digits, then its data bytes.

The interface name (``log-if``) of a frame: its channel as the log has it, an integer
channel ``n`` (python-can's BLF/ASC/TRC channels) as ``can<n>`` (python-can's own candump
writer does the same), and a frame without a channel gets the default.

Reading: candump ``.log`` (and ``.log.gz``) with our own parser, so that a bad line is
named by its number and error frames keep their class bits; every other format with
python-can's readers (``.gz`` wherever python-can reads it compressed).  A BLF whose
header promises more bytes or objects than the file holds is truncated: an error that
names the object index, unless ``allow_truncated``.
"""
from __future__ import annotations

import gzip
import os
import re
from pathlib import Path

import can

__all__ = ["CAN_ERR_FLAG", "FORMATS", "candump_line", "log_if", "parse_candump_line", "read_messages",
           "write_messages", "LogError"]

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS, CANFD_ESI = 0x01, 0x02
FORMATS = (".log", ".asc", ".blf", ".csv", ".trc")      # python-can's Logger/LogReader suffixes (.mf4: not yet)
_LINE = re.compile(r"\((\d+)\.(\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{1,8})#(.*?)(?:\s+[RT])?\s*$")


class LogError(ValueError):
    """A CAN log that cannot be read as it claims to be: names the file and the line or object."""


def log_if(channel, default: str) -> str:
    if channel is None or channel == "":
        return default
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{int(channel)}"
    return str(channel)


def _stamp(t: float) -> str:
    us = int(round(t * 1e6))
    return f"({us // 1_000_000:010d}.{us % 1_000_000:06d})"


def candump_line(msg: can.Message, ifname: str) -> str:
    """One candump ``-L`` line (no newline)."""
    if msg.is_error_frame:
        frame = f"{CAN_ERR_FLAG | (msg.arbitration_id & CAN_EFF_MASK):08X}#{bytes(msg.data or b'').hex().upper()}"
    else:
        fid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id & 0x7FF:03X}"
        if msg.is_remote_frame:
            frame = f"{fid}#R" + (f"{msg.dlc:X}" if 0 < msg.dlc <= 8 else "")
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


def read_messages(path: str | Path, allow_truncated: bool = False, stdin=None) -> tuple[list[can.Message], list[str]]:
    """Every frame of a CAN log, of every kind, in file order, and notes (what was lost)."""
    notes: list[str] = []
    if str(path) == "-":
        return _read_candump(stdin, "<stdin>"), notes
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
                return _read_candump(f, str(p)), notes
        except (OSError, EOFError) as e:                       # a cut .gz
            raise LogError(f"{p}: {type(e).__name__}: {e}") from None
    suffix = p.suffixes[-2] if p.name.lower().endswith(".gz") and len(p.suffixes) > 1 else p.suffix
    if suffix.lower() not in FORMATS:
        raise LogError(f"{p}: unknown CAN log type (candump -L .log, .asc, .blf, .csv, .trc; .gz for the "
                       "text ones)")
    msgs: list[can.Message] = []
    try:
        reader = can.LogReader(str(p))
        for m in reader:
            msgs.append(m)
    except Exception as e:  # noqa: BLE001 - the readers raise ValueError, struct.error, BLFParseError, ...
        raise LogError(f"{p}: frame {len(msgs) + 1}: cannot read: {type(e).__name__}: {e}") from None
    if suffix.lower() == ".blf":
        size = p.stat().st_size
        want, objs = getattr(reader, "file_size", 0), getattr(reader, "object_count", 0)
        if (want and size < want) or (objs and len(msgs) < objs and size < want):
            lost = f"the header records {objs} objects in {want} bytes; the file has {size} bytes and " \
                   f"{len(msgs)} frames were read (truncated at object {len(msgs) + 1})"
            if not allow_truncated:
                raise LogError(f"{p}: truncated BLF: {lost}; --allow-truncated replays what is there")
            notes.append(f"truncated BLF: {lost}: {max(objs - len(msgs), 0)} object(s) lost")
    return msgs, notes


def _read_candump(f, name: str) -> list[can.Message]:
    out = []
    for n, line in enumerate(f, 1):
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
    n = p.name.lower()
    if n.endswith(".gz"):
        n = n[:-3]
    return os.path.splitext(n)[1] in FORMATS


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


def open_writer(path: str | Path, default_if: str = "vcan0"):
    """The writer for ``path``: exact candump ``-L`` for ``.log`` (and a path with no known
    suffix, e.g. a device), python-can's for the other formats."""
    if _is_candump(Path(path)) or not file_kind_ok(path):
        return CandumpWriter(path, default_if)
    return can.Logger(str(path))
