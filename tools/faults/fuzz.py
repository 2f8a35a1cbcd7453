"""Fuzzing the controller's input edge: arbitrary frame sequences into a running controller.

A converged controller (a clean lap first) is fed the lap's frames with faults mixed in,
tick by tick, through a stand-in link (no bus: 10^6 frames take seconds, not minutes).
Each frame is, by a seeded draw, left alone or turned into one of the faults a vehicle
bus produces; what was injected is booked, and after every tick the invariants are checked:

1. a tick never raises (and none was swallowed: ``tick_errors`` stays 0);
2. nothing non-finite is judged: while the level is not INVALID the mapped forces and
   LTR are finite, and every output frame that claims validity carries available values
   and passes its own E2E check;
3. the level is INVALID whenever a required input (a strut or the IMU) is invalid;
4. every frame is counted: per input, accepted + rejected = frames delivered; unknown and
   extended IDs are counted as such; every wrong DLC, bad CRC, repeated counter and
   not-available required signal lands in its own counter, exactly;
5. after the faults end, clean frames bring every input back and the level out of INVALID.

``python tools/faults/fuzz.py --frames 1000000`` prints the counts (tests/test_faults.py runs it).
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar
from rt.drivers.codec import CRC8_TABLE, Codec, RxStatus
from rt.logio import read_log
from rt.runtime import Controller
from rt.stability.warnings import Level

FAULTS = ("unknown_id", "extended_id", "bad_crc", "random_payload", "wrong_dlc", "stuck_counter",
          "skipped_counter", "not_available", "drop", "burst", "silence")
INPUT_IDS = (0x100, 0x101, 0x102, 0x103, 0x110, 0x111, 0x120)
REQUIRED = {0x100: ("STRUT_FORCE", "AZ_BODY"), 0x101: ("STRUT_FORCE", "AZ_BODY"), 0x102: ("STRUT_FORCE", "AZ_BODY"),
            0x103: ("STRUT_FORCE", "AZ_BODY"), 0x110: ("AX", "AY")}
LAP = pathlib.Path(__file__).resolve().parents[2] / "tests" / "data" / "lap_30s.csv.gz"


class FeedLink:
    """Stands in for :class:`rt.drivers.bus.BusLink`: frames in from a queue, outputs kept."""

    class _Stats:
        def as_dict(self):
            return {}

    def __init__(self) -> None:
        self.rx: deque = deque()
        self.tx: list[tuple[int, bytes]] = []
        self.stats = self._Stats()

    def service(self, now_s):
        pass

    def report(self) -> dict:
        return self.stats.as_dict()

    def recv_nowait(self):
        return self.rx.popleft() if self.rx else None

    def send(self, msg) -> bool:
        self.tx.append((msg.arbitration_id, bytes(msg.data)))
        return True

    def close(self):
        pass


def _crc_ok(mc, data: bytes) -> bool:
    c = mc._crc_init
    for b in data[:-1]:
        c = CRC8_TABLE[c ^ b]
    return (c ^ 0xFF) == data[-1]


def _with_crc(mc, payload: bytearray, counter: int | None = None) -> bytes:
    if counter is not None:
        raw = int.from_bytes(payload, "little") & ~(0xF << mc._ctr_shift)
        payload = bytearray((raw | (counter & 0xF) << mc._ctr_shift).to_bytes(mc.dlc, "little"))
    c = mc._crc_init
    for b in payload[:-1]:
        c = CRC8_TABLE[c ^ b]
    payload[-1] = c ^ 0xFF
    return bytes(payload)


def _raw_field(mc, data: bytes, name: str) -> int:
    s = mc.signals[mc.index[name]]
    r = (int.from_bytes(data, "little") >> s.start) & ((1 << s.length) - 1)
    return r - (1 << s.length) if s.signed and r & (1 << (s.length - 1)) else r


@dataclass
class Truth:
    delivered: dict = field(default_factory=lambda: dict.fromkeys(INPUT_IDS, 0))
    bad_crc: dict = field(default_factory=lambda: dict.fromkeys(INPUT_IDS, 0))
    bad_dlc: dict = field(default_factory=lambda: dict.fromkeys(INPUT_IDS, 0))
    stuck: dict = field(default_factory=lambda: dict.fromkeys(INPUT_IDS, 0))
    not_available: dict = field(default_factory=lambda: dict.fromkeys(INPUT_IDS, 0))
    injected: dict = field(default_factory=lambda: dict.fromkeys(FAULTS, 0))
    unknown: int = 0
    own_echo: int = 0
    frames: int = 0
    ticks: int = 0
    violations: list = field(default_factory=list)


class Fuzzer:
    def __init__(self, seed: int = 1, fault_p: float = 0.2) -> None:
        from rt.tools.replay.encode import encode_log

        self.log = read_log(LAP)
        self.codec = Codec()
        self.ft = encode_log(self.log, self.codec)
        self.rng = np.random.default_rng(seed)
        self.fault_p = fault_p
        self.link = FeedLink()
        cfg = ControllerConfig(vehicle=vehicle_from_sidecar(self.log.sidecar),
                               bus=BusConfig(interface="virtual", channel="fuzz"))
        self.ctrl = Controller(cfg, link=self.link, codec=self.codec)
        self.ref = Codec()                                  # decodes the outputs independently
        self.truth = Truth()
        self.msgs = {i: self.codec.by_id[i] for i in INPUT_IDS}
        self._probe = Codec()                               # to re-encode frames without touching the receiver
        self._j = 0
        self._k = 0
        self._lap_t0 = 0.0
        self._last_ctr = dict.fromkeys(INPUT_IDS)           # counter of the last CRC-valid frame per ID
        self._silent_until = -1

    def _due_frames(self, t: float) -> list:
        ft, out = self.ft, []
        while True:
            if self._j >= len(ft):                          # the lap again (counters run on: one skip)
                self._j, self._lap_t0 = 0, t
            if ft.t_s[self._j] <= t - self._lap_t0 + 1e-9:
                out.append((int(ft.ids[self._j]), ft.payload(self._j)))
                self._j += 1
            else:
                return out

    def _deliver(self, fid: int, data: bytes) -> None:
        """One frame onto the feed, booked as the receiver must judge it (inputs.py's rules)."""
        tr = self.truth
        tr.frames += 1
        self.link.rx.append((fid, data))
        mc = self.msgs.get(fid)
        if mc is None:
            if fid in self.ctrl._own_ids:
                tr.own_echo += 1                          # one of the controller's own output IDs
            else:
                tr.unknown += 1
            return
        tr.delivered[fid] += 1
        if len(data) != mc.dlc:
            tr.bad_dlc[fid] += 1
            return
        if not _crc_ok(mc, data):
            tr.bad_crc[fid] += 1
            return
        ctr, last = mc.counter_of(data), self._last_ctr[fid]
        self._last_ctr[fid] = ctr
        if last is not None and ctr == last:
            tr.stuck[fid] += 1
            return
        if any(_raw_field(mc, data, n) == mc.signals[mc.index[n]].sna_raw for n in REQUIRED.get(fid, ())):
            tr.not_available[fid] += 1

    def _fault(self, fid: int, data: bytes) -> None:
        rng, tr, mc = self.rng, self.truth, self.msgs[fid]
        kind = FAULTS[int(rng.integers(len(FAULTS)))]
        tr.injected[kind] += 1
        nxt = ((self._last_ctr[fid] if self._last_ctr[fid] is not None else -1) + 1) & 0xF
        if kind == "unknown_id":
            self._deliver(int(rng.integers(0x300, 0x7FF)), rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            self._deliver(fid, data)
        elif kind == "extended_id":
            self._deliver(fid | 0x80000000, data)
            self._deliver(fid, data)
        elif kind == "bad_crc":
            b = bytearray(data)
            b[-1] ^= int(rng.integers(1, 256))
            self._deliver(fid, bytes(b))
        elif kind == "random_payload":          # any bits, with a valid CRC and (half the time) counter
            b = bytearray(rng.integers(0, 256, mc.dlc, dtype=np.uint8).tobytes())
            self._deliver(fid, _with_crc(mc, b, nxt if rng.random() < 0.5 else None))
        elif kind == "wrong_dlc":
            n = int(rng.integers(0, 9))
            self._deliver(fid, rng.integers(0, 256, n, dtype=np.uint8).tobytes() if n != mc.dlc else data[:-1])
        elif kind == "stuck_counter":
            self._deliver(fid, data)
            self._deliver(fid, data)
        elif kind == "skipped_counter":
            self._deliver(fid, _with_crc(mc, bytearray(data), (mc.counter_of(data) + int(rng.integers(2, 15))) & 0xF))
        elif kind == "not_available":           # one signal (required or not) sent as "not available"
            p = self._probe[mc.name]
            vals = [0.0] * len(p.signals)
            p.decode_into(data, vals)
            vals[int(rng.integers(len(vals)))] = math.nan
            self._deliver(fid, p.encode(vals, counter=mc.counter_of(data)))
        elif kind == "burst":
            for _ in range(int(rng.integers(2, 40))):
                self._deliver(fid, data)
        elif kind == "silence":
            self._silent_until = self._k + int(rng.integers(5, 300))
        # "drop": the frame is lost

    def tick(self, faults: bool) -> None:
        ctrl, rng = self.ctrl, self.rng
        t = self._k * ctrl.dt_s
        for fid, data in self._due_frames(t):
            if faults and self._k < self._silent_until:
                continue
            if faults and rng.random() < self.fault_p:
                self._fault(fid, data)
            else:
                self._deliver(fid, data)
        self.link.tx.clear()
        ctrl.tick(t)
        self._k += 1
        self.truth.ticks += 1
        self._check()

    def _check(self) -> None:
        ctrl, v = self.ctrl, self.truth.violations
        if ctrl.stats.tick_errors:
            v.append((self._k, "tick raised", ctrl.first_tick_error))
        r = ctrl.pipe.result.stability
        if int(r.level) != int(Level.INVALID):
            if not (np.isfinite(r.force_N).all() and math.isfinite(r.ltr)):
                v.append((self._k, "non-finite while judged", r.force_N.tolist(), r.ltr))
            if ctrl.stale_mask & 0x1F:
                v.append((self._k, "a required input is invalid but the level is", int(r.level), hex(ctrl.stale_mask)))
        for fid, data in self.link.tx:
            mc = self.ref.by_id[fid]
            vals = [0.0] * len(mc.signals)
            if mc.decode_into(data, vals) != RxStatus.OK:
                v.append((self._k, "output frame fails its E2E check", mc.name))
            d = dict(zip(mc.names, vals))
            if mc.name == "STABILITY" and d["ROLLOVER_LEVEL"] != int(Level.INVALID) and not all(
                    math.isfinite(d[s]) for s in ("LTR", "LTR_FRONT", "LTR_REAR")):
                v.append((self._k, "STABILITY judged with LTR not available", d))
            if mc.name == "NORMAL_FORCES":
                for c in ("FL", "FR", "RL", "RR"):
                    if d[f"FZ_VALID_{c}"] and not math.isfinite(d[f"FZ_{c}"]):
                        v.append((self._k, "FZ_VALID with FZ not available", c))
        if len(v) > 50:
            raise AssertionError(v[:10])

    def counting_errors(self) -> list[str]:
        """Invariant 4: what the receiver counted against what was injected."""
        s, tr, errs = self.ctrl.summary(), self.truth, []
        if s["unknown_ids"] != tr.unknown:
            errs.append(f"unknown_ids {s['unknown_ids']} != injected {tr.unknown}")
        if s["own_echo"] != tr.own_echo:
            errs.append(f"own_echo {s['own_echo']} != injected {tr.own_echo}")
        for fid in INPUT_IDS:
            g = self.ctrl.by_id[fid]
            n = g.counts()
            if n["accepted"] + n["rejected"] != tr.delivered[fid]:
                errs.append(f"{g.name}: accepted {n['accepted']} + rejected {n['rejected']} != {tr.delivered[fid]}")
            for key, want in (("bad_dlc", tr.bad_dlc[fid]), ("bad_crc", tr.bad_crc[fid]),
                              ("stuck_counter", tr.stuck[fid]), ("not_available", tr.not_available[fid])):
                if n[key] != want:
                    errs.append(f"{g.name}.{key} {n[key]} != injected {want}")
        return errs


def campaign(frames: int, seed: int = 1, fault_p: float = 0.2, warmup_s: float = 12.0,
             recover_s: float = 3.0) -> Fuzzer:
    """Warm up clean, fuzz until ``frames`` frames went in, then recover on clean frames."""
    fz = Fuzzer(seed, fault_p)
    for _ in range(int(warmup_s * 1000)):
        fz.tick(False)
    if int(fz.ctrl.pipe.result.stability.level) == int(Level.INVALID):
        raise RuntimeError("the controller did not converge in the warm-up")
    f0 = fz.truth.frames
    while fz.truth.frames - f0 < frames:
        fz.tick(True)
    fz.fault_frames = fz.truth.frames - f0
    fz.fault_ticks = fz.truth.ticks
    for _ in range(int(recover_s * 1000)):
        fz.tick(False)
    return fz


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def soak(hours: float, fault_p: float = 0.002, seed: int = 11, sample_every_s: float = 600.0) -> tuple[Fuzzer, list]:
    """``hours`` of drive time (the lap, looped) with faults sprinkled at ``fault_p`` per frame.

    Returns the fuzzer and ``[(drive_s, rss_mb)]`` sampled every ``sample_every_s``: memory
    must stay flat, the counting identity hold and no invariant break over the whole run."""
    fz = Fuzzer(seed, fault_p)
    for _ in range(12_000):
        fz.tick(False)
    rss = [(fz._k / 1000.0, _rss_mb())]
    n = int(hours * 3_600_000)
    every = int(sample_every_s * 1000)
    for k in range(1, n + 1):
        fz.tick(True)
        if k % every == 0:
            rss.append((fz._k / 1000.0, _rss_mb()))
    for _ in range(3000):
        fz.tick(False)
    return fz, rss


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fault-p", type=float, default=None,
                    help="share of frames turned into a fault (default 0.2; with --soak-hours 0.002)")
    ap.add_argument("--soak-hours", type=float, help="instead: this much drive time with faults sprinkled; "
                                                      "prints memory every 10 min of drive time")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    if a.soak_hours:
        fz, rss = soak(a.soak_hours, 0.002 if a.fault_p is None else a.fault_p, a.seed)
        print(f"soak: {fz.truth.ticks} ticks ({fz.truth.ticks / 3.6e6:.2f} h of drive time), {fz.truth.frames} frames, "
              f"in {time.perf_counter() - t0:.0f} s; faults {fz.truth.injected}")
        print("RSS MB over drive time: " + ", ".join(f"{t / 60:.0f} min {m:.1f}" for t, m in rss))
        print(f"violations {len(fz.truth.violations)}; counting errors {fz.counting_errors()}; "
              f"tick errors {fz.ctrl.summary()['tick_errors']}")
        return 1 if fz.truth.violations or fz.counting_errors() else 0
    a.fault_p = 0.2 if a.fault_p is None else a.fault_p
    fz = campaign(a.frames, a.seed, a.fault_p)
    s = fz.ctrl.summary()
    print(f"{fz.fault_frames} frames in the fault phase ({fz.truth.frames} in all, {fz.truth.ticks} ticks) in "
          f"{time.perf_counter() - t0:.1f} s; faults injected: {fz.truth.injected}")
    print(f"violations: {len(fz.truth.violations)}; counting errors: {fz.counting_errors()}")
    print(f"after recovery: level {Level(int(fz.ctrl.pipe.result.stability.level)).name}, stale "
          f"0x{fz.ctrl.stale_mask:02x}; rejected {s['rejected_frames']}, unknown IDs {s['unknown_ids']}, "
          f"tick errors {s['tick_errors']}")
    return 1 if fz.truth.violations or fz.counting_errors() else 0


if __name__ == "__main__":
    sys.exit(main())
