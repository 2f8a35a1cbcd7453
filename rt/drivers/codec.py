"""DBC codec: built once from the DBC into per-ID decoders and encoders.

cantools parses the DBC (and is the reference the tests compare against); the hot
path does not call it, because ``Message.decode`` builds a dict per frame.  Here each
message becomes a :class:`MessageCodec` with its signals' bit positions, scales and
"not available" raw value precomputed; ``decode_into`` writes physical values into a
caller-owned list and checks DLC, CRC and alive counter in the same pass.

Conventions of ``dbc/rt.dbc`` that this module relies on (checked at build time):
all signals little-endian (Intel); a protected message has ``COUNTER`` (4 bit) and
``CHECKSUM`` (8 bit, the last byte).

E2E protection (AUTOSAR E2E profile 1 style): CRC-8 SAE J1850 (poly 0x1D, init and
final XOR 0xFF) over the 16-bit data ID (the frame ID, low byte first) followed by
every payload byte except the checksum byte; a 4-bit alive counter that advances by
one per frame (mod 16).

Signal not available: when a signal's DBC range [min, max] leaves out a raw value of
its bit field (-2048 of a signed 12-bit field whose range is +-2047, 255 of an 8-bit
field whose max is 254 ...), that raw value means "not available": it decodes to NaN
and NaN encodes to it.  A log without unsprung accelerometers can be replayed
without sending zeros that look like measurements.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..resources import dbc_path

__all__ = ["Codec", "MessageCodec", "SignalCodec", "crc8_j1850", "DEFAULT_DBC", "RxStatus"]

#: the shipped dbc/rt.dbc, wherever the package is installed (package data: rt/resources.py)
DEFAULT_DBC = dbc_path()


def _crc_table() -> tuple[int, ...]:
    tab = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        tab.append(c)
    return tuple(tab)


CRC8_TABLE = _crc_table()


def crc8_j1850(data: bytes | bytearray, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF); check value of b"123456789" is 0x4B."""
    c = init
    tab = CRC8_TABLE
    for b in data:
        c = tab[c ^ b]
    return c ^ 0xFF


class RxStatus:
    """Result codes of :meth:`MessageCodec.decode_into` (plain ints: hot path)."""

    OK = 0
    BAD_DLC = 1
    BAD_CRC = 2
    BAD_COUNTER = 3          # decoded, but the counter skipped (frames lost on the way)
    STUCK_COUNTER = 4        # decoded, but the counter repeated (a stuck sender)


@dataclass(frozen=True)
class SignalCodec:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    sna_raw: int | None          # raw value meaning "not available", if the range leaves one out

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def resolution(self) -> float:
        return self.scale


class MessageCodec:
    """One CAN message: decode into a list, encode from a list, in DBC signal order."""

    def __init__(self, frame_id: int, name: str, dlc: int, cycle_s: float, signals: list[SignalCodec]) -> None:
        self.frame_id = frame_id
        self.name = name
        self.dlc = dlc
        self.cycle_s = cycle_s
        names = [s.name for s in signals]
        self.protected = "COUNTER" in names and "CHECKSUM" in names
        self.signals = tuple(s for s in signals if s.name not in ("COUNTER", "CHECKSUM"))
        self.names = tuple(s.name for s in self.signals)
        self.index = {n: i for i, n in enumerate(self.names)}
        if self.protected:
            ctr = signals[names.index("COUNTER")]
            crc = signals[names.index("CHECKSUM")]
            if ctr.length != 4 or crc.length != 8 or crc.start != 8 * (dlc - 1):
                raise ValueError(f"{name}: COUNTER must be 4 bit and CHECKSUM the last byte (8 bit)")
            self._ctr_shift = ctr.start
        # per signal: (shift, mask, sign bit or 0, scale, offset, sna raw or None)
        self._dec = tuple((s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.signed else 0,
                           s.scale, s.offset, s.sna_raw) for s in self.signals)
        self._enc = tuple((s.start, (1 << s.length) - 1, s.scale, s.offset, s.raw_min, s.raw_max,
                           s.minimum, s.maximum, s.sna_raw) for s in self.signals)
        did = bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF))
        c = 0xFF
        for b in did:
            c = CRC8_TABLE[c ^ b]
        self._crc_init = c               # CRC state after the data ID: computed once
        self._last_counter = -1
        self.tx_counter = 0
        self.saturated = 0               # encodes clamped to the DBC range
        self.not_finite = 0              # NaN/inf encoded as "not available" (or refused)

    # --- receive -------------------------------------------------------------------
    def decode_into(self, data: bytes | bytearray, out: list) -> int:
        """Physical values into ``out`` (len == len(signals)); returns an :class:`RxStatus` code."""
        if len(data) != self.dlc:
            return RxStatus.BAD_DLC
        if self.protected:
            c = self._crc_init
            tab = CRC8_TABLE
            for b in data[:-1]:
                c = tab[c ^ b]
            if (c ^ 0xFF) != data[-1]:
                return RxStatus.BAD_CRC
        raw = int.from_bytes(data, "little")
        i = 0
        for shift, mask, sign, scale, offset, sna in self._dec:
            r = (raw >> shift) & mask
            if sign and r & sign:
                r -= mask + 1
            out[i] = math.nan if r == sna else r * scale + offset
            i += 1
        if self.protected:
            ctr = (raw >> self._ctr_shift) & 0xF
            last = self._last_counter
            self._last_counter = ctr
            if last >= 0 and ctr != ((last + 1) & 0xF):
                return RxStatus.STUCK_COUNTER if ctr == last else RxStatus.BAD_COUNTER
        return RxStatus.OK

    def counter_of(self, data: bytes | bytearray) -> int:
        return (int.from_bytes(data, "little") >> self._ctr_shift) & 0xF if self.protected else -1

    def reset_rx(self) -> None:
        self._last_counter = -1

    # --- transmit ------------------------------------------------------------------
    def encode_into(self, values, buf: bytearray, counter: int | None = None) -> None:
        """Encode ``values`` (DBC signal order) into ``buf`` (len dlc), with counter and CRC.

        Out-of-range values are clamped to the DBC range and counted in ``saturated``;
        NaN/inf become the signal's "not available" raw value and are counted in
        ``not_finite`` (a signal without one refuses them with ``ValueError``).
        """
        raw = 0
        for (shift, mask, scale, offset, rmin, rmax, vmin, vmax, sna), v in zip(self._enc, values):
            if v != v or v in (math.inf, -math.inf):
                if sna is None:
                    raise ValueError(f"{self.name}: non-finite value for a signal without a "
                                     f"'not available' code")
                self.not_finite += 1
                r = sna
            else:
                if v < vmin or v > vmax:
                    self.saturated += 1
                    v = vmin if v < vmin else vmax
                r = round((v - offset) / scale)
                r = rmin if r < rmin else rmax if r > rmax else r
            raw |= (r & mask) << shift
        if self.protected:
            if counter is None:
                counter = self.tx_counter
                self.tx_counter = (counter + 1) & 0xF
            raw |= (counter & 0xF) << self._ctr_shift
        buf[:] = raw.to_bytes(self.dlc, "little")
        if self.protected:
            c = self._crc_init
            tab = CRC8_TABLE
            for b in buf[:-1]:
                c = tab[c ^ b]
            buf[-1] = c ^ 0xFF

    def encode(self, values, counter: int | None = None) -> bytes:
        buf = bytearray(self.dlc)
        self.encode_into(values, buf, counter)
        return bytes(buf)


class Codec:
    """All messages of a DBC, by frame ID and by name."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        import cantools  # parsing only; imported here so the runtime's hot path never touches it

        self.path = Path(dbc_path)
        try:
            self.db = cantools.database.load_file(str(self.path), strict=True)
        except FileNotFoundError:
            raise ValueError(f"DBC not found: {self.path}") from None
        except Exception as e:  # cantools raises several parser error types
            raise ValueError(f"{self.path}: cannot parse DBC: {e}") from None
        self.by_id: dict[int, MessageCodec] = {}
        self.by_name: dict[str, MessageCodec] = {}
        for m in self.db.messages:
            if m.is_extended_frame or m.is_fd:
                raise ValueError(f"{self.path}: {m.name}: only classic CAN, standard IDs are supported")
            if m.cycle_time is None or m.cycle_time <= 0:
                raise ValueError(f"{self.path}: {m.name}: GenMsgCycleTime missing (every message is cyclic)")
            sigs = []
            for s in m.signals:
                if s.byte_order != "little_endian":
                    raise ValueError(f"{self.path}: {m.name}.{s.name}: only little-endian signals are supported")
                scale, offset = float(s.conversion.scale), float(s.conversion.offset)
                lo = s.minimum if s.minimum is not None else -math.inf
                hi = s.maximum if s.maximum is not None else math.inf
                rmin = -(1 << (s.length - 1)) if s.is_signed else 0
                rmax = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
                sna = None
                if rmin * scale + offset < lo - 0.5 * scale:
                    sna = rmin
                elif rmax * scale + offset > hi + 0.5 * scale:
                    sna = rmax
                sigs.append(SignalCodec(s.name, s.start, s.length, bool(s.is_signed), scale, offset,
                                        float(lo), float(hi), s.unit or "", sna))
            mc = MessageCodec(m.frame_id, m.name, m.length, m.cycle_time / 1000.0, sigs)
            self.by_id[m.frame_id] = mc
            self.by_name[m.name] = mc

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"{self.path}: no message {name!r} (have {', '.join(self.by_name)})") from None

    def senders(self, node: str) -> list[MessageCodec]:
        return [self.by_name[m.name] for m in self.db.messages if node in m.senders]
