"""Send timed frames onto a bus on an absolute schedule.

Frame ``i`` is due at ``t0 + t_i / speed``.  The player sleeps until ``spin_us`` before
that, spins to it, and sends: it is never early by more than the clock read (the
report counts sends earlier than 10 us, which should stay 0).  Stall policy: when a
send is more than ``stall_s`` late (the process was descheduled, a VM paused), the
schedule is re-anchored to now instead of bursting the backlog onto the bus
(``stall_policy="reanchor"``, default); ``"burst"`` keeps the original schedule and
sends the backlog as fast as it can, as canplayer does.

``--record``: a second bus on the same channel is drained between sends (no thread:
it would take the GIL from the sender) and written in candump ``-L`` format, so the
log holds the replayed frames and the controller's outputs.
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
    stalls: int = 0           # re-anchors (or, with burst, frames more than stall_s late)
    recorded: int = 0
    wall_s: float = 0.0
    lateness_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    errors: dict = field(default_factory=dict)

    def report(self) -> dict:
        lat = self.lateness_us[: self.sent]
        out = {"frames": self.frames, "sent": self.sent, "dropped": self.dropped, "early_over_10us": self.early,
               "stalls": self.stalls, "recorded": self.recorded, "wall_s": round(self.wall_s, 3),
               "rate_fps": round(self.sent / self.wall_s, 1) if self.wall_s > 0 else 0.0}
        if lat.size:
            out.update(lateness_p50_us=float(np.percentile(lat, 50)), lateness_p99_us=float(np.percentile(lat, 99)),
                       lateness_max_us=float(lat.max()))
        if self.errors:
            out["errors"] = dict(self.errors)
        return out


def play(times_s, ids, payloads, bus: can.BusABC, speed: float = 1.0, stall_policy: str = "reanchor",
         stall_s: float = 0.01, spin_us: float = 300.0, record_bus: can.BusABC | None = None,
         record_writer=None, progress: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None,
         extended: list[bool] | None = None, retries: int = 3, messages: list | None = None) -> PlayStats:
    """Send ``payloads[i]`` with ``ids[i]`` (or ``messages[i]``, flags and all) at ``times_s[i] / speed``
    after the start.  ``record_bus`` may be one bus or a list of them (several channels)."""
    if speed <= 0 or not math.isfinite(speed):
        raise ValueError(f"speed = {speed}: must be a positive number")
    if stall_policy not in ("reanchor", "burst"):
        raise ValueError(f"stall_policy = {stall_policy!r}: must be 'reanchor' or 'burst'")
    n = len(times_s)
    st = PlayStats(frames=n, lateness_us=np.zeros(n))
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
    lat = st.lateness_us
    for i in range(n):
        if stop is not None and (i & 1023) == 0 and stop():
            break
        due = anchor + (t_rel[i] - base) * inv
        if rec and due - mono() > spin:
            for rb in rec:
                st.recorded += _drain(rb, record_writer)
        now = wait_until(due, spin, mono, sleep)
        late = now - due
        if late > stall_s:
            st.stalls += 1
            if stall_policy == "reanchor":
                anchor, base = now, t_rel[i]
                late = 0.0
        elif late < -10e-6:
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
            st.sent += 1
        else:
            st.dropped += 1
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
