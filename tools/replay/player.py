"""Send timed frames onto a bus on an absolute schedule.

Frame ``i`` is due at ``t0 + t_i / speed``.  The player sleeps until ``spin_us`` before
that, spins to it, and sends: it is never early by more than the clock read (the
report counts sends earlier than 10 us, which should stay 0).  A stall is a send more
than ``stall_s`` late (the process was descheduled, a VM paused).  After one:

* ``"catchup"`` (default): the log's schedule stays; the frames it left behind go out no
  closer than ``catchup_gap_s`` apart (100 us: 10 000 frames/s, about what a 1 Mbit/s bus
  carries), a bounded burst, until the schedule is met again.  A lag beyond
  ``max_lag_s`` (a VM paused for seconds) is not caught up: the schedule re-anchors.
* ``"reanchor"``: the schedule moves to now; every later frame keeps the stall's delay.
* ``"burst"``: the schedule stays and the backlog goes out as fast as the bus takes it,
  as canplayer does.

Every send's lateness is kept twice: against the schedule it was sent on, and against the
log's own timing (``behind_log``: what a re-anchor leaves for the rest of the replay).

``--record``: a second bus on the same channel is drained between sends (no thread:
it would take the GIL from the sender), and every 32nd send of a catch-up burst, and
written in candump ``-L`` format, so the log holds the replayed frames and the
controller's outputs.
"""
from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from rt.clock import wait_until

__all__ = ["PlayStats", "play"]


@dataclass
class PlayStats:
    frames: int = 0
    sent: int = 0
    dropped: int = 0          # send failed (no buffer space, interface down) after the retries
    early: int = 0            # sent more than 10 us before due
    stalls: int = 0           # stall episodes (a send more than stall_s late after one on time)
    reanchors: int = 0        # schedule moves (reanchor; catchup beyond max_lag_s)
    recorded: int = 0
    wall_s: float = 0.0
    lateness_us: np.ndarray = field(default_factory=lambda: np.zeros(0))     # against the schedule in force
    behind_log_us: np.ndarray = field(default_factory=lambda: np.zeros(0))   # against the log's own timing
    min_gap_us: float = float("inf")   # the closest two sends came while catching up (the burst's density)
    errors: dict = field(default_factory=dict)

    def report(self) -> dict:
        lat = self.lateness_us[: self.sent]
        out = {"frames": self.frames, "sent": self.sent, "dropped": self.dropped, "early_over_10us": self.early,
               "stalls": self.stalls, "reanchors": self.reanchors, "recorded": self.recorded,
               "wall_s": round(self.wall_s, 3), "rate_fps": round(self.sent / self.wall_s, 1) if self.wall_s > 0 else 0.0}
        if lat.size:
            beh = self.behind_log_us[: self.sent]
            out.update(lateness_p50_us=float(np.percentile(lat, 50)), lateness_p99_us=float(np.percentile(lat, 99)),
                       lateness_max_us=float(lat.max()), behind_log_p50_us=float(np.percentile(beh, 50)),
                       behind_log_p99_us=float(np.percentile(beh, 99)), behind_log_first_us=float(beh[0]),
                       behind_log_last_us=float(beh[-1]),
                       frames_over_1ms_behind_log=int((beh > 1000.0).sum()))
        if self.errors:
            out["errors"] = dict(self.errors)
        return out


STALL_POLICIES = ("catchup", "reanchor", "burst")


def play(times_s, ids, payloads, bus: can.BusABC, speed: float = 1.0, stall_policy: str = "catchup",
         stall_s: float = 0.01, spin_us: float = 300.0, record_bus: can.BusABC | None = None,
         record_writer=None, progress: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None,
         extended: list[bool] | None = None, retries: int = 3, messages: list | None = None,
         catchup_gap_s: float = 100e-6, max_lag_s: float = 1.0) -> PlayStats:
    """Send ``payloads[i]`` with ``ids[i]`` (or ``messages[i]``, flags and all) at ``times_s[i] / speed``
    after the start.  ``record_bus`` may be one bus or a list of them (several channels)."""
    if speed <= 0 or not math.isfinite(speed):
        raise ValueError(f"speed = {speed}: must be a positive number")
    if stall_policy not in STALL_POLICIES:
        raise ValueError(f"stall_policy = {stall_policy!r}: one of {', '.join(STALL_POLICIES)}")
    n = len(times_s)
    st = PlayStats(frames=n, lateness_us=np.zeros(n), behind_log_us=np.zeros(n))
    t_rel = [float(t) - float(times_s[0]) for t in times_s] if n else []
    msgs = list(messages) if messages is not None else [
        can.Message(arbitration_id=int(ids[i]), data=payloads[i],
                    is_extended_id=bool(extended[i]) if extended else int(ids[i]) > 0x7FF) for i in range(n)]
    rec = [] if record_bus is None else (list(record_bus) if isinstance(record_bus, (list, tuple)) else [record_bus])
    # the message list is large: a full collection over it mid-replay stalls the schedule
    # by tens of ms, so collect once and freeze it out of the collector (as the loop does)
    gc.collect()
    gc.freeze()
    mono, sleep = time.monotonic, time.sleep
    spin = spin_us * 1e-6
    inv = 1.0 / speed
    t_start = mono()
    anchor = t_start                     # schedule origin (moves on re-anchor)
    base = 0.0                           # drive time at the anchor
    lat, beh = st.lateness_us, st.behind_log_us
    catchup = stall_policy == "catchup"
    behind = False                       # catching up after a stall
    last = -math.inf                     # the previous send
    for i in range(n):
        if stop is not None and (i & 1023) == 0 and stop():
            break
        due = anchor + (t_rel[i] - base) * inv
        # drained while there is time before the frame, and every 32nd frame of a catch-up
        # burst (which leaves none): the recording socket must not fill while the backlog goes out
        if rec and (due - mono() > spin or (behind and (i & 31) == 0)):
            for rb in rec:
                st.recorded += _drain(rb, record_writer)
        # catching up: no closer than the gap (a bounded burst), never before the frame is due
        at = max(due, last + catchup_gap_s) if catchup and behind else due
        now = wait_until(at, spin, mono, sleep)
        late = now - due
        if behind:
            st.min_gap_us = min(st.min_gap_us, (now - last) * 1e6)
        if late > stall_s:
            if not behind:
                st.stalls += 1
            if stall_policy == "reanchor" or (catchup and late > max_lag_s):
                anchor, base = now, t_rel[i]
                late = 0.0
                st.reanchors += 1
                behind = False
            else:
                behind = True
        else:
            behind = behind and late > 0.5 * catchup_gap_s       # caught up: the log's timing again
            if late < -10e-6:
                st.early += 1
        ok = False
        for _ in range(retries + 1):
            try:
                bus.send(msgs[i], timeout=0.0)
                ok = True
                break
            except (can.CanError, OSError) as e:
                k = type(e).__name__ + ": " + str(e)[:60]
                st.errors[k] = st.errors.get(k, 0) + 1
        if ok:
            lat[st.sent] = late * 1e6
            beh[st.sent] = (now - (t_start + t_rel[i] * inv)) * 1e6
            st.sent += 1
        else:
            st.dropped += 1
        last = now
        if progress is not None and (i & 4095) == 4095:
            progress(i + 1)
    if rec:
        t_end = mono() + 0.05
        while mono() < t_end:
            for rb in rec:
                st.recorded += _drain(rb, record_writer)
            sleep(0.002)
    st.wall_s = mono() - t_start
    if progress is not None:
        progress(n)
    return st


class RecordWriter:
    """A log writer that survives a full disk: the first write error stops the recording,
    is kept (``error``), and every frame after it is counted (``lost``); the replay goes on."""

    def __init__(self, writer) -> None:
        self.writer = writer
        self.error = ""
        self.lost = 0

    def on_message_received(self, m) -> None:
        if self.error:
            self.lost += 1
            return
        try:
            self.writer.on_message_received(m)
        except OSError as e:
            self.error = f"{type(e).__name__}: {e}"
            self.lost += 1

    def stop(self) -> None:
        try:
            self.writer.stop()
        except OSError as e:                 # the last flush can meet the full disk too
            if not self.error:
                self.error = f"{type(e).__name__}: {e}"


def _drain(bus: can.BusABC, writer) -> int:
    k = 0
    while True:
        m = bus.recv(0.0)
        if m is None:
            return k
        name = getattr(bus, "rt_channel", None)          # set by rt replay: the interface name it opened
        if name is not None:
            m.channel = name
        if writer is not None:
            writer.on_message_received(m)
        k += 1
