"""Typed input samples with per-group validity, as opendbc's CAN parser judges them.

One :class:`InputGroup` per received message: a preallocated list of physical values
(DBC signal order) overwritten in place, the time of the last good frame, and a
validity with separate conditions for starting and for continuing:

- a frame is *rejected* (values kept from before) on a wrong DLC, a CRC mismatch or a
  repeated alive counter (a stuck sender);
- a counter that skips (frames lost on the way) is accepted but counts as bad;
- **one rule for the values of every accepted frame**, whatever its counter status: a
  required signal that is "not available" (NaN) or outside its DBC range rejects the
  whole frame (values kept from before, nothing non-finite ever reaches the estimator or
  the monitor) and makes the group *invalid at once*, counted; an optional signal outside
  its range becomes "not available" (NaN), counted;
- every bad frame raises a saturating counter by one (max 5), every good frame lowers
  it by one;
- *continuing*: the group stays valid while the bad counter is below 5 and the last
  good frame is younger than ``stale_factor`` cycle times;
- *starting* (at start-up, or after it went invalid): 3 good frames in a row, the bad
  counter back at 0, and fresh.

Faults are :class:`InputFault` bits, one per reason; every rejection is counted.
"""
from __future__ import annotations

import enum
import math

from .codec import MessageCodec, RxStatus

__all__ = ["InputFault", "InputGroup", "MAX_BAD", "START_GOOD"]

MAX_BAD = 5
START_GOOD = 3


class InputFault(enum.IntFlag):
    NONE = 0
    NEVER_RECEIVED = 1
    STALE = 2
    BAD_COUNTER = 4
    BAD_CRC = 8
    BAD_DLC = 16
    NOT_FINITE = 32           # a required signal decoded as "not available"
    OUT_OF_RANGE = 64         # a signal outside its DBC range


# plain ints for the hot path (IntFlag arithmetic costs about 1 us per operation)
_NEVER, _STALE, _CTR, _CRC, _DLC, _NAN, _RANGE = (int(f) for f in (
    InputFault.NEVER_RECEIVED, InputFault.STALE, InputFault.BAD_COUNTER, InputFault.BAD_CRC, InputFault.BAD_DLC,
    InputFault.NOT_FINITE, InputFault.OUT_OF_RANGE))
_FRAME_FAULTS = _CTR | _CRC | _DLC


def _can_exceed(s) -> bool:
    """Can a raw value other than the "not available" code decode outside [min, max]?"""
    lo = math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
    hi = math.floor((s.maximum - s.offset) / s.scale + 1e-9)
    outside = max(0, lo - s.raw_min) + max(0, s.raw_max - hi)
    if s.sna_raw is not None and not lo <= s.sna_raw <= hi:
        outside -= 1
    return outside > 0


class InputGroup:
    def __init__(self, codec: MessageCodec, stale_factor: float = 10.0, required: tuple[str, ...] = ()) -> None:
        self.codec = codec
        self.name = codec.name
        self.values: list[float] = [math.nan] * len(codec.signals)
        self._scratch: list[float] = [math.nan] * len(codec.signals)
        self.stale_after_s = stale_factor * codec.cycle_s
        self._req = tuple(codec.index[r] for r in required)
        # the signals whose bit field can hold values outside the DBC range (the others
        # cannot be out of range once decoded): (index, min, max, required)
        self._ranged = tuple((i, s.minimum, s.maximum, i in self._req) for i, s in enumerate(codec.signals)
                             if _can_exceed(s))
        self.reset()

    def reset(self) -> None:
        self.t_s = -math.inf              # receive time (controller clock) of the last accepted frame
        self.valid = False
        self.bad = 0
        self.good_run = 0
        self.faults = _NEVER
        self.n_ok = self.n_bad_crc = self.n_bad_dlc = self.n_bad_counter = self.n_stuck = 0
        self.n_not_finite = self.n_out_of_range = self.n_invalid_events = self.n_recoveries = 0
        self.n_rejected = 0               # frames whose values were not taken
        self.n_accepted = 0               # frames whose values were taken: every frame is one or the other
        self.ever_valid = False
        self.codec.reset_rx()

    def _values_ok(self, scratch: list) -> bool:
        """The one rule for an accepted frame's values (module docstring)."""
        for i in self._req:
            if scratch[i] != scratch[i]:
                self.n_not_finite += 1
                self.faults |= _NAN
                self._reject_invalid()
                return False
        for i, lo, hi, req in self._ranged:
            v = scratch[i]
            if v < lo or v > hi:
                self.n_out_of_range += 1
                self.faults |= _RANGE
                if req:
                    self._reject_invalid()
                    return False
                scratch[i] = math.nan          # optional: "not available"
        return True

    def _reject_invalid(self) -> None:
        self.n_rejected += 1
        self._bad()
        if self.valid:
            self.valid = False
            self.n_invalid_events += 1

    def on_frame(self, data, t_s: float) -> None:
        scratch = self._scratch
        st = self.codec.decode_into(data, scratch)
        if st == RxStatus.OK:
            if not self._values_ok(scratch):
                return
            self.values, self._scratch = scratch, self.values
            self.t_s = t_s
            self.n_ok += 1
            self.n_accepted += 1
            self.good_run += 1
            if self.bad:
                self.bad -= 1
            self.faults &= ~(_NEVER | _NAN)
            if self.bad == 0:
                self.faults &= ~_FRAME_FAULTS
            return
        if st == RxStatus.BAD_COUNTER:          # frames lost on the way: the values may be good
            if not self._values_ok(scratch):
                self.n_bad_counter += 1
                self.faults |= _CTR
                return
            self.values, self._scratch = scratch, self.values
            self.t_s = t_s
            self.n_accepted += 1
            self.n_bad_counter += 1
            self.faults |= _CTR
        elif st == RxStatus.STUCK_COUNTER:      # a repeat: stale data, rejected
            self.n_stuck += 1
            self.n_rejected += 1
            self.faults |= _CTR
        elif st == RxStatus.BAD_CRC:
            self.n_bad_crc += 1
            self.n_rejected += 1
            self.faults |= _CRC
        else:
            self.n_bad_dlc += 1
            self.n_rejected += 1
            self.faults |= _DLC
        self._bad()

    def _bad(self) -> None:
        self.good_run = 0

        if self.bad < MAX_BAD:
            self.bad += 1

    def update(self, now_s: float) -> bool:
        """Re-judge validity at ``now_s``; returns it."""
        fresh = now_s - self.t_s <= self.stale_after_s
        if fresh:
            self.faults &= ~_STALE
        elif self.ever_valid or self.n_ok:
            self.faults |= _STALE
        if self.valid:
            if not fresh or self.bad >= MAX_BAD:
                self.valid = False
                self.n_invalid_events += 1
        elif fresh and self.bad == 0 and self.good_run >= START_GOOD:
            self.valid = True
            if self.ever_valid:
                self.n_recoveries += 1
            self.ever_valid = True
        return self.valid

    def counts(self) -> dict[str, int]:
        return {"ok": self.n_ok, "bad_crc": self.n_bad_crc, "bad_dlc": self.n_bad_dlc,
                "bad_counter": self.n_bad_counter, "stuck_counter": self.n_stuck,
                "not_available": self.n_not_finite, "out_of_range": self.n_out_of_range,
                "invalid_events": self.n_invalid_events,
                "recoveries": self.n_recoveries, "rejected": self.n_rejected, "accepted": self.n_accepted}
