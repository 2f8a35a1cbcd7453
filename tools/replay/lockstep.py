"""Frames and controller ticks interleaved on one virtual bus, in drive time (tests, benchmarks).

No clock: before the controller's tick at drive time ``t``, every frame scheduled at
or before ``t`` is sent; after it, the controller's output frames are collected.  The
result is deterministic run to run, and the controller code is exactly the one that
``rt run`` runs (only the scheduler differs).
"""
from __future__ import annotations

from collections.abc import Callable

import can

from .encode import FrameTable

__all__ = ["run_lockstep"]


def run_lockstep(ctrl, frames: FrameTable, on_output: Callable[[float, can.Message], None] | None = None,
                 t_end_s: float | None = None, inject: Callable[[float, can.BusABC], None] | None = None,
                 on_tick: Callable[[float], None] | None = None) -> None:
    """Feed ``frames`` to ``ctrl`` (a :class:`rt.runtime.Controller` on a ``virtual`` bus)."""
    if ctrl.config.bus.interface != "virtual":
        raise ValueError("run_lockstep needs a controller on the virtual interface")
    channel = ctrl.config.bus.channel
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        dt = ctrl.dt_s
        n = len(frames)
        t_last = float(frames.t_s[-1]) if t_end_s is None else t_end_s
        ids, ts = frames.ids.tolist(), frames.t_s.tolist()
        msgs = [can.Message(arbitration_id=ids[j], data=frames.payload(j), is_extended_id=False) for j in range(n)]
        j = 0
        k = 0
        while True:
            t = k * dt
            if t > t_last + 1e-9:
                break
            while j < n and ts[j] <= t + 1e-9:
                tx.send(msgs[j])
                j += 1
            if inject is not None:
                inject(t, tx)
            ctrl.tick(t)
            if on_tick is not None:
                on_tick(t)
            while True:
                m = rx.recv(0)
                if m is None:
                    break
                if on_output is not None and m.arbitration_id not in frames.names:
                    on_output(t, m)
            k += 1
    finally:
        tx.shutdown()
        rx.shutdown()
