"""Waiting for an absolute deadline on the monotonic clock: sleep, then spin.

``time.sleep`` overshoots by 50-100 us on Linux (timer slack plus wake-up); sleeping
until ``spin_s`` before the deadline and spinning the rest keeps the lateness in
microseconds without spinning the whole period.  The real-time loop and the replay
tool both wait this way.
"""
from __future__ import annotations

import time

__all__ = ["wait_until"]


def wait_until(deadline: float, spin_s: float, mono=time.monotonic, sleep=time.sleep) -> float:
    """Return the monotonic time at or just after ``deadline``."""
    rem = deadline - mono()
    if rem > spin_s:
        sleep(rem - spin_s)
    now = mono()
    while now < deadline:
        now = mono()
    return now
