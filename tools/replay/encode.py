"""Drive log -> DBC-encoded frames on each message's own cycle, vectorised.

Every sensor message of the DBC is scheduled at ``t0 + k * cycle`` over the log's
time span; each signal takes the log column's latest sample at or before that time
(sample and hold: an empty cell is "no new sample", LOG_FORMAT.md).  A column the log
does not have becomes the signal's "not available" raw value (never a zero); values
outside the DBC range are clamped and counted per signal.  Counters run 0..15 per
message and CRCs are computed as ``rt.drivers.codec`` checks them (tested equal to
encoding frame by frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rt.drivers.codec import CRC8_TABLE, Codec
from rt.drivers.logmap import SENSOR_MESSAGES, SIGNAL_COLUMNS
from rt.logio import DriveLog

__all__ = ["FrameTable", "encode_log"]

_TAB = np.array(CRC8_TABLE, dtype=np.uint8)


@dataclass
class FrameTable:
    """Frames in send order: times (s, from the log's start), IDs, payloads (N x 8), DLCs."""

    t_s: np.ndarray
    ids: np.ndarray
    data: np.ndarray
    dlc: np.ndarray
    names: dict[int, str] = field(default_factory=dict)
    saturated: dict[str, int] = field(default_factory=dict)      # "MSG.SIGNAL" -> clamped samples
    not_available: dict[str, int] = field(default_factory=dict)  # "MSG.SIGNAL" -> frames sent as n/a

    def __len__(self) -> int:
        return int(self.t_s.size)

    def payload(self, i: int) -> bytes:
        return bytes(self.data[i, : self.dlc[i]])

    def without(self, frame_id: int, t_from_s: float, t_to_s: float = np.inf) -> "FrameTable":
        """A copy with one ID dropped over a time window (fault injection)."""
        keep = ~((self.ids == frame_id) & (self.t_s >= t_from_s) & (self.t_s < t_to_s))
        return FrameTable(self.t_s[keep], self.ids[keep], self.data[keep], self.dlc[keep], self.names,
                          self.saturated, self.not_available)


def _held(t_log: np.ndarray, col: np.ndarray | None, t: np.ndarray) -> np.ndarray:
    if col is None:
        return np.full(t.size, np.nan)
    ok = np.isfinite(col)
    tv, v = t_log[ok], col[ok]
    if tv.size == 0:
        return np.full(t.size, np.nan)
    j = np.searchsorted(tv, t + 1e-9, side="right") - 1
    out = v[np.clip(j, 0, None)]
    out[j < 0] = np.nan
    return out


def encode_message(codec: Codec, name: str, values: dict[str, np.ndarray], counter0: int = 0,
                   saturated: dict | None = None, not_available: dict | None = None) -> np.ndarray:
    """Payloads (N x 8, uint8) of message ``name`` for N rows of physical ``values``."""
    mc = codec[name]
    n = next(iter(values.values())).size
    packed = np.zeros(n, dtype=np.uint64)
    for s in mc.signals:
        v = values.get(s.name)
        v = np.full(n, np.nan) if v is None else np.asarray(v, dtype=float)
        fin = np.isfinite(v)
        if s.sna_raw is None and not fin.all():
            raise ValueError(f"{name}.{s.name}: {int((~fin).sum())} non-finite value(s) and the signal has no "
                             f"'not available' code")
        lo = np.where(fin, v, 0.0) < s.minimum
        hi = np.where(fin, v, 0.0) > s.maximum
        if saturated is not None and (lo.any() or hi.any()):
            saturated[f"{name}.{s.name}"] = saturated.get(f"{name}.{s.name}", 0) + int(lo.sum() + hi.sum())
        if not_available is not None and not fin.all():
            not_available[f"{name}.{s.name}"] = not_available.get(f"{name}.{s.name}", 0) + int((~fin).sum())
        vc = np.clip(np.where(fin, v, 0.0), s.minimum, s.maximum)
        raw = np.clip(np.round((vc - s.offset) / s.scale), s.raw_min, s.raw_max).astype(np.int64)
        if s.sna_raw is not None:
            raw[~fin] = s.sna_raw
        packed |= (raw & ((1 << s.length) - 1)).astype(np.uint64) << np.uint64(s.start)
    if mc.protected:
        ctr = (np.arange(n, dtype=np.int64) + counter0) & 0xF
        packed |= ctr.astype(np.uint64) << np.uint64(mc._ctr_shift)
    data = packed.astype("<u8").view(np.uint8).reshape(n, 8).copy()
    if mc.protected:
        c = np.full(n, mc._crc_init, dtype=np.uint8)
        for i in range(mc.dlc - 1):
            c = _TAB[c ^ data[:, i]]
        data[:, mc.dlc - 1] = c ^ 0xFF
    data[:, mc.dlc:] = 0
    return data


def encode_log(log: DriveLog, codec: Codec | None = None, messages: tuple[str, ...] = SENSOR_MESSAGES,
               t_end_s: float | None = None) -> FrameTable:
    """All sensor frames of a drive log, merged in time order (times from the log's start)."""
    codec = codec or Codec()
    t_log = log.t_s - log.t_s[0]
    span = float(t_log[-1]) if t_end_s is None else min(float(t_log[-1]), t_end_s)
    ts, ids, datas, dlcs, order = [], [], [], [], []
    sat: dict[str, int] = {}
    na: dict[str, int] = {}
    for k, name in enumerate(messages):
        mc = codec[name]
        t = np.arange(0.0, span + 1e-9, mc.cycle_s)
        cols = SIGNAL_COLUMNS.get(name, {})
        vals = {sig: _held(t_log, log.columns[col] if log.has(col) else None, t) for sig, col in cols.items()}
        datas.append(encode_message(codec, name, vals, 0, sat, na))
        ts.append(t)
        ids.append(np.full(t.size, mc.frame_id, dtype=np.int32))
        dlcs.append(np.full(t.size, mc.dlc, dtype=np.uint8))
        order.append(np.full(t.size, k, dtype=np.int32))
    t_all = np.concatenate(ts)
    o = np.lexsort((np.concatenate(order), np.round(t_all * 1e9).astype(np.int64)))
    return FrameTable(t_all[o], np.concatenate(ids)[o], np.concatenate(datas)[o], np.concatenate(dlcs)[o],
                      {codec[n].frame_id: n for n in messages}, sat, na)
