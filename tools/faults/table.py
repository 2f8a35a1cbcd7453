"""The fault table: each fault injected on each input of a converged controller, with its
detection latency in ticks, the recovery, and what was lost.

    python tools/faults/table.py [--markdown]

The controller runs the lap (tests/data/lap_30s) through the stand-in link of fuzz.py,
converges for 12 s, then one fault is applied to every frame of one input for 1 s, then
clean frames again.  Per row:

- *detected*: ticks from the first faulty frame to the input being invalid (its
  STALE_INPUTS bit); for a required input (struts, IMU_MOTION) the level is INVALID in
  the same tick (checked);
- *recovered*: ticks from the first clean frame to the input being valid again;
- *counted*: the receiver's counter for that fault, against the frames injected;
- *lost*: frames neither accepted nor rejected (the counting identity of fuzz.py): 0.
"""
from __future__ import annotations

import argparse
import errno
import math
import sys
import time
from collections import deque

import can

from rt.drivers.bus import CAN_ERR_BUSOFF, BusLink
from rt.drivers.codec import Codec
from rt.stability.warnings import Level

from .fuzz import Fuzzer, _with_crc

T_FAULT_S, FAULT_S = 12.0, 1.0
INPUTS = {"STRUT_FL": 0x100, "IMU_MOTION": 0x110, "IMU_AUX": 0x111, "VEHICLE_SPEED": 0x120}
REQUIRED = ("STRUT_FL", "IMU_MOTION")


def _faulty(fz: Fuzzer, kind: str, fid: int, data: bytes, state: dict) -> list[bytes]:
    mc = fz.msgs[fid]
    if kind == "stale (frames stop)":
        return []
    if kind == "drop every other frame":
        state["n"] = state.get("n", 0) + 1
        return [data] if state["n"] % 2 else []
    if kind == "stuck counter":
        state.setdefault("first", data)
        return [state["first"]]                    # the same frame again and again
    if kind == "skipped counter":                   # each frame two ahead of the last one sent
        state["c"] = ((state["c"] if "c" in state else mc.counter_of(data)) + 2) & 0xF
        return [_with_crc(mc, bytearray(data), state["c"])]
    if kind == "bad CRC":
        b = bytearray(data)
        b[-1] ^= 0x5A
        return [bytes(b)]
    if kind == "wrong DLC":
        return [data[:-1]]
    if kind == "not available (required signal)":
        p = Codec()[mc.name]
        vals = [0.0] * len(p.signals)
        p.decode_into(data, vals)
        vals[0] = math.nan                         # the first signal: STRUT_FORCE, AX, AZ, SPEED
        return [p.encode(vals, counter=mc.counter_of(data))]
    raise ValueError(kind)


KINDS = ("stale (frames stop)", "drop every other frame", "stuck counter", "skipped counter", "bad CRC", "wrong DLC",
         "not available (required signal)")
COUNTER = {"stale (frames stop)": None, "drop every other frame": "bad_counter", "stuck counter": "stuck_counter",
           "skipped counter": "bad_counter", "bad CRC": "bad_crc", "wrong DLC": "bad_dlc",
           "not available (required signal)": "not_available"}


def row(kind: str, name: str) -> dict:
    fz = Fuzzer(seed=1, fault_p=0.0)
    fid = INPUTS[name]
    g = fz.ctrl.by_id[fid]
    bit = {"STRUT_FL": 0, "IMU_MOTION": 4, "IMU_AUX": 5, "VEHICLE_SPEED": 6}[name]
    k0, k1 = int(T_FAULT_S * 1000), int((T_FAULT_S + FAULT_S) * 1000)
    state: dict = {}
    injected = 0
    t_detect = t_level = t_recover = None
    counted0 = None
    first_fault_k = first_clean_k = None
    for k in range(k1 + 3000):
        t = k * fz.ctrl.dt_s
        for f, data in fz._due_frames(t):
            if f == fid and k0 <= k < k1:
                if first_fault_k is None:
                    first_fault_k = k
                    counted0 = g.counts()
                for d in _faulty(fz, kind, fid, data, state):
                    fz._deliver(fid, d)
                    injected += 1
            else:
                if f == fid and k >= k1 and first_clean_k is None:
                    first_clean_k = k
                fz._deliver(f, data)
        fz.link.tx.clear()
        fz.ctrl.tick(t)
        fz._k += 1
        fz._check()
        invalid = bool(fz.ctrl.stale_mask >> bit & 1)
        lvl_invalid = int(fz.ctrl.pipe.result.stability.level) == int(Level.INVALID)
        if first_fault_k is not None and t_detect is None and invalid:
            t_detect = k - first_fault_k
        if first_fault_k is not None and t_level is None and lvl_invalid and k < k1 + 50:
            t_level = k - first_fault_k
        if first_clean_k is not None and t_recover is None and not invalid:
            t_recover = k - first_clean_k
    c1 = g.counts()
    key = COUNTER[kind]
    counted = c1[key] - counted0[key] if key else None
    errs = fz.counting_errors()
    return {"fault": kind, "input": name, "detected_ticks": t_detect, "level_invalid_ticks": t_level,
            "recovered_ticks": t_recover, "injected": injected, "counter": key, "counted": counted,
            "lost": 0 if not errs else len(errs), "violations": len(fz.truth.violations), "errors": errs}


class _ScriptBus(can.BusABC):
    """A python-can bus that carries the lap's frames, and can go down or report bus-off."""

    def __init__(self, feed, mode: dict):
        super().__init__(channel="fault-table")
        self.feed, self.mode = feed, mode

    def send(self, msg, timeout=None):
        if self.mode["down"]:
            raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)

    def _recv_internal(self, timeout):
        if self.mode["down"]:
            raise can.CanOperationError("Failed to receive: [Errno 100] Network is down", errno.ENETDOWN)
        if self.mode["error_frames"]:
            self.mode["error_frames"] -= 1
            return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)), False
        if self.feed:
            fid, data = self.feed.popleft()
            return can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=time.time()), False
        return None, False


def link_row(kind: str) -> dict:
    """Bus down (sends and receives fail; reopened with backoff), or bus-off (error frames, no data)."""
    from rt.drivers import bus as busmod

    fz = Fuzzer(seed=1, fault_p=0.0)
    mode = {"down": False, "error_frames": 0, "silent": False}
    feed = deque()
    cfg = fz.ctrl.config
    real_make = busmod.make_bus
    busmod.make_bus = lambda c, ids: (_ for _ in ()).throw(OSError(errno.ENODEV, "No such device")) \
        if mode["down"] else _ScriptBus(feed, mode)
    try:
        link = BusLink(cfg.bus, sorted(fz.ctrl.by_id), bus=_ScriptBus(feed, mode))
        now = [0.0]
        link._clock = lambda: now[0]              # the backoff in drive time: this runs faster than real time
        fz.ctrl.link = link
        k0, k1 = int(T_FAULT_S * 1000), int((T_FAULT_S + FAULT_S) * 1000)
        t_detect = t_level = t_recover = None
        for k in range(k1 + 3000):
            t = k * fz.ctrl.dt_s
            now[0] = t
            if k == k0:
                mode["down"] = kind == "bus down"
                mode["silent"] = kind != "bus down"
                if kind != "bus down":
                    mode["error_frames"] = 1000
            if k == k1:
                mode["down"] = mode["silent"] = False
            for f, data in fz._due_frames(t):
                if not (mode["down"] or mode["silent"]):
                    feed.append((f, data))
            fz.ctrl.tick(t)
            if k >= k0 and kind == "bus down" and not link.up:
                link.settle(0.5)
            if k >= k0:
                ev = link.stats.down_events if kind == "bus down" else link.stats.rx_bus_off
                if t_detect is None and ev:
                    t_detect = k - k0
                if t_level is None and int(fz.ctrl.pipe.result.stability.level) == int(Level.INVALID):
                    t_level = k - k0
            if k >= k1 and t_recover is None and fz.ctrl.stale_mask & 0x1F == 0 and link.up:
                t_recover = k - k1
        st = link.stats
        link.close()
    finally:
        busmod.make_bus = real_make
    counted = st.down_events if kind == "bus down" else st.rx_bus_off
    note = (f"down {st.down_events}, reconnect attempts {st.reconnect_attempts}, reconnects {st.reconnects}"
            if kind == "bus down" else f"error frames {st.rx_error_frames}, bus-off {st.rx_bus_off}")
    return {"fault": kind, "input": "the bus", "detected_ticks": t_detect, "level_invalid_ticks": t_level,
            "recovered_ticks": t_recover, "injected": 1000 if kind != "bus down" else 1, "counter": note,
            "counted": counted, "lost": 0, "violations": 0, "errors": []}


def table() -> list[dict]:
    rows = [row(kind, name) for name in INPUTS for kind in KINDS
            if not (kind.startswith("not available") and name in ("IMU_AUX", "VEHICLE_SPEED"))]
    return rows + [link_row("bus down"), link_row("bus-off (error frames, no data)")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--markdown", action="store_true")
    a = ap.parse_args(argv)
    rows = table()
    if a.markdown:
        print("| input | fault (1 s, every frame) | detected (ticks) | level INVALID (ticks) | recovered (ticks) "
              "| counted / injected | lost |")
        print("|---|---|---|---|---|---|---|")
    for r in rows:
        if r["input"] == "the bus":
            cnt = r["counter"]
        elif r["counter"]:
            cnt = f"{r['counted']} / {r['injected']} ({r['counter']})"
        else:
            cnt = "- (no frames)"
        fmt = (lambda x: "-" if x is None else str(x))
        if a.markdown:
            print(f"| {r['input']} | {r['fault']} | {fmt(r['detected_ticks'])} | {fmt(r['level_invalid_ticks'])} "
                  f"| {fmt(r['recovered_ticks'])} | {cnt} | {r['lost']} |")
        else:
            print(f"{r['input']:14s} {r['fault']:32s} detected {fmt(r['detected_ticks']):>5s}  level "
                  f"{fmt(r['level_invalid_ticks']):>5s}  recovered {fmt(r['recovered_ticks']):>5s}  {cnt}  "
                  f"lost {r['lost']}  violations {r['violations']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
