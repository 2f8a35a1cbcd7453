"""The fixed-rate loop: CAN frames in, estimates, normal forces and warnings out.

Each tick (default 1 kHz, the method's 1 ms step), in this order:

1. drain every pending frame without blocking; each known ID updates its
   :class:`~rt.drivers.inputs.InputGroup` in place, unknown IDs are counted;
2. judge every input group (fresh, counter, CRC, DLC: ``inputs.py``);
3. copy the samples into the estimator's buffers and run the :class:`~rt.pipeline.Pipeline`
   (HFLTM gPC-EKF, normal-force mapping, stability);
4. encode and send the output frames whose cycle time has come.

Degraded modes (all counted, all visible in CONTROLLER_STATUS.STALE_INPUTS):
IMU stale -> estimator frozen (its ax, ay are HFLTM inputs) and warnings ``INVALID``;
one strut stale -> estimator frozen, that corner's FZ_VALID cleared (and its axle
partner's, when the calibration weights the partner strut) and warnings ``INVALID``
(the load-transfer ratio needs all four wheels); inputs back -> the estimator resumes
from where it was frozen.

Time: ``tick(now_s)`` takes the controller clock (monotonic seconds, multiplied by
``loop.time_scale`` so that a time-scaled HIL run sees drive time); the core reads no
clock.  ``run()`` is the absolute-deadline scheduler: sleep until ``spin_us`` before the
deadline, spin to it, ``next += period``; an overrun is counted and the missed ticks
are skipped (re-anchored), never caught up in a burst.
"""
from __future__ import annotations

import gc
import math
import os
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from .clock import wait_until
from .config import ControllerConfig
from .drivers.bus import BusLink
from .drivers.codec import DEFAULT_DBC, Codec
from .drivers.inputs import InputGroup
from .pipeline import Pipeline
from .stability.mapping import FEATURES
from .stability.warnings import Level

__all__ = ["Controller", "LoopStats", "apply_realtime", "STALE_BITS"]

CORNER_MSGS = ("STRUT_FL", "STRUT_FR", "STRUT_RL", "STRUT_RR")
#: CONTROLLER_STATUS.STALE_INPUTS bit per input message (dbc/rt.dbc says the same)
STALE_BITS = {"STRUT_FL": 0, "STRUT_FR": 1, "STRUT_RL": 2, "STRUT_RR": 3, "IMU_MOTION": 4, "IMU_AUX": 5,
              "VEHICLE_SPEED": 6}
_RING = 1 << 16                 # ticks kept for the timing percentiles (65 s at 1 kHz)
#: the longest step handed to the pipeline; a longer gap (a stalled process) is taken as
#: one nominal step: by then every input is stale and the estimator frozen anyway
_DT_MAX_S = 0.25
#: the output frames and their first-send offsets (s): no two outputs ever fall due on the same
#: tick (cycles 20/50/100/100/1000/100 ms)
OUTPUT_PHASE_S = {"STABILITY": 0.0, "NORMAL_FORCES": 0.003, "ESTIMATES_MASS": 0.007, "ESTIMATES_GEOMETRY": 0.013,
                  "ESTIMATES_FRICTION": 0.019, "CONTROLLER_STATUS": 0.017}


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0            # ticks whose work ended after the next deadline
    skipped_ticks: int = 0       # deadlines given up after an overrun (re-anchored)
    unknown_ids: int = 0
    own_echo: int = 0            # our own output frames seen again (udp_multicast loops them back)
    estimator_steps: int = 0
    frozen_ticks: int = 0
    invalid_ticks: int = 0
    tx_due: int = 0
    tick_errors: int = 0         # exceptions caught in a tick (outputs INVALID until a clean one)
    gc_collections: int = 0
    lateness_ns: np.ndarray = field(default_factory=lambda: np.zeros(_RING, dtype=np.int64))
    compute_ns: np.ndarray = field(default_factory=lambda: np.zeros(_RING, dtype=np.int64))
    max_lateness_ns: int = 0
    max_compute_ns: int = 0
    cpu_percent: float = 0.0     # process CPU time / wall time over run() (100 = one core)

    def record(self, late_ns: int, comp_ns: int) -> None:
        """The tick just completed (``tick()`` has counted it: it is number ``ticks - 1``)."""
        i = (self.ticks - 1) & (_RING - 1)
        self.lateness_ns[i] = late_ns
        self.compute_ns[i] = comp_ns
        if late_ns > self.max_lateness_ns:
            self.max_lateness_ns = late_ns
        if comp_ns > self.max_compute_ns:
            self.max_compute_ns = comp_ns

    def recent_p99_us(self, n: int, which: str = "lateness") -> float:
        """p99 of the last ``n`` ticks' lateness (or ``compute``), cheaply: a slice and a sort
        take 3 us for 100 ticks where np.percentile takes 30 us of a helper thread's
        interpreter lock, which the loop may be waiting for."""
        ring = self.lateness_ns if which == "lateness" else self.compute_ns
        end = self.ticks
        n = max(0, min(n, end, _RING))
        if n == 0:
            return 0.0
        i = (end - n) & (_RING - 1)
        j = i + n
        a = ring[i:j].tolist() if j <= _RING else ring[i:].tolist() + ring[:j - _RING].tolist()
        a.sort()
        return a[min(n - 1, int(0.99 * n))] / 1e3

    def recent(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the last ``n`` ticks' lateness and compute (ns), oldest first."""
        end = self.ticks
        n = max(0, min(n, end, _RING))
        idx = np.arange(end - n, end) & (_RING - 1)
        return self.lateness_ns[idx], self.compute_ns[idx]

    def percentiles(self) -> dict[str, float]:
        n = min(self.ticks, _RING)
        if n == 0:
            return {}
        lat = self.lateness_ns[:n] / 1e3
        comp = self.compute_ns[:n] / 1e3
        return {"lateness_p50_us": float(np.percentile(lat, 50)), "lateness_p99_us": float(np.percentile(lat, 99)),
                "lateness_max_us": self.max_lateness_ns / 1e3,
                "compute_p50_us": float(np.percentile(comp, 50)), "compute_p99_us": float(np.percentile(comp, 99)),
                "compute_max_us": self.max_compute_ns / 1e3}


def apply_realtime(cfg, pid: int = 0) -> dict[str, str]:
    """SCHED_FIFO, CPU affinity and gc.freeze from ``[loop]``; each reports what happened."""
    rep: dict[str, str] = {}
    if cfg.sched_fifo_priority:
        try:
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            rep["sched_fifo"] = f"priority {cfg.sched_fifo_priority}"
        except (PermissionError, OSError, AttributeError) as e:
            rep["sched_fifo"] = f"not applied: {e}"
    if cfg.cpu_affinity:
        try:
            os.sched_setaffinity(pid, set(cfg.cpu_affinity))
            rep["cpu_affinity"] = ",".join(map(str, sorted(os.sched_getaffinity(pid))))
        except (PermissionError, OSError, AttributeError) as e:
            rep["cpu_affinity"] = f"not applied: {e}"
    import sys

    sys.setswitchinterval(cfg.gil_switch_us * 1e-6)
    rep["gil_switch"] = f"{sys.getswitchinterval() * 1e6:.0f} us"
    if cfg.gc_freeze:
        gc.collect()
        gc.freeze()
        gc.disable()          # re-enabled around idle collections in run(); none inside a tick
        rep["gc"] = f"frozen ({gc.get_freeze_count()} objects), automatic collection off"
    return rep


class _Output:
    __slots__ = ("codec", "msg", "buf", "period", "next_t", "values", "phase")

    def __init__(self, codec, period_s: float, phase_s: float) -> None:
        self.codec = codec
        self.buf = bytearray(codec.dlc)
        self.msg = can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=self.buf, dlc=codec.dlc)
        self.period = period_s
        self.next_t = math.nan            # set on the first tick: now + phase
        self.phase = phase_s
        self.values = [0.0] * len(codec.signals)


class Controller:
    """The runtime: owns the bus link, the codec, the input groups and the pipeline."""

    def __init__(self, config: ControllerConfig, link: BusLink | None = None, codec: Codec | None = None,
                 backend: str | None = None) -> None:
        self.config = config
        self.codec = codec or Codec(config.bus.dbc or DEFAULT_DBC)
        lc = config.loop
        self.pipe = Pipeline(config, backend=backend)
        need = {"STRUT_FORCE", "AZ_BODY"}
        self.struts = [InputGroup(self.codec[n], lc.stale_factor, tuple(need)) for n in CORNER_MSGS]
        self.imu = InputGroup(self.codec["IMU_MOTION"], lc.stale_factor, ("AX", "AY"))
        self.aux = InputGroup(self.codec["IMU_AUX"], lc.stale_factor)
        self.speed = InputGroup(self.codec["VEHICLE_SPEED"], lc.stale_factor)
        self.groups = self.struts + [self.imu, self.aux, self.speed]
        self.by_id = {g.codec.frame_id: g for g in self.groups}
        self.link = link if link is not None else BusLink(config.bus, sorted(self.by_id))
        self.stats = LoopStats()
        self.dt_s = lc.period_s
        self.stale_mask = 0
        self._i_force = self.codec["STRUT_FL"].index["STRUT_FORCE"]
        self._i_disp = self.codec["STRUT_FL"].index["STRUT_DISP"]
        self._i_azb = self.codec["STRUT_FL"].index["AZ_BODY"]
        self._i_azu = self.codec["STRUT_FL"].index["AZ_UNSPRUNG"]
        ix = self.imu.codec.index
        self._i_ax, self._i_ay, self._i_yaw = ix["AX"], ix["AY"], ix["YAW_RATE"]
        self._i_speed = self.speed.codec.index["SPEED"]
        self._speed_bit = 1 << self.groups.index(self.speed)
        self._azu = np.zeros(4)
        self._disp = np.zeros(4)
        self._started = False
        self._t0 = None
        self.corner_valid = [False] * 4
        self.imu_ok = False
        # a corner's mapped force uses its own strut, and its axle partner's when the
        # calibration gives the partner features a weight (rt/stability/mapping.py)
        fi = {f: i for i, f in enumerate(FEATURES)}
        coef = self.pipe.mapping.config.coef
        partner = (1, 0, 3, 2)
        self._needs = tuple((c, partner[c]) if (coef[c][fi["sf_partner"]] or coef[c][fi["az_unsprung_partner"]]
                                                or coef[c][fi["arb"]]) else (c,) for c in range(4))
        #: CONTROLLER_STATUS.MAP_UNCALIBRATED
        self._uncalibrated = 0 if self.pipe.mapping.config.calibrated else 1
        #: STABILITY.CG_HEIGHT_DEFAULTED: MARGIN and the threshold use the default CG height
        self._cg_defaulted = 1 if config.vehicle.cg_height_defaulted else 0
        self.outputs = {n: _Output(self.codec[n], self.codec[n].cycle_s, ph) for n, ph in OUTPUT_PHASE_S.items()}
        self._fill = {"STABILITY": self._fill_stability, "NORMAL_FORCES": self._fill_forces,
                      "ESTIMATES_MASS": self._fill_mass, "ESTIMATES_GEOMETRY": self._fill_geometry,
                      "ESTIMATES_FRICTION": self._fill_friction, "CONTROLLER_STATUS": self._fill_status}
        self._out_list = [(o, self._fill[n]) for n, o in self.outputs.items()]
        self._own_ids = frozenset(o.codec.frame_id for o in self.outputs.values())
        self._stop = False
        self.uptime_s = 0.0
        self.diag = None                  # rt.diagnostics.Diagnostics, attached by rt run
        self._t_prev = None
        self._dt_meas = self.dt_s
        self._window = threading.Event()
        self._window_wanted = False
        self._tick_failed = False             # outputs INVALID: a tick raised, and STABILITY has not said so yet
        self._fail_sent = False
        self.first_tick_error = ""

    # ---------------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """One loop iteration at controller time ``now_s`` (seconds).

        Never raises: an exception inside a tick is caught and counted
        (``stats.tick_errors``; the first one's text in ``first_tick_error`` for whoever
        reports it, off this thread), and the outputs say INVALID until a tick completes
        and a STABILITY frame has carried the INVALID (so a brief fault is seen on the bus).
        """
        st = self.stats
        ticks = st.ticks
        try:
            self._tick(now_s)
        except Exception as e:            # the loop must go on, and say that it cannot judge
            st.tick_errors += 1
            if not self.first_tick_error:
                import traceback

                self.first_tick_error = "".join(traceback.format_exception_only(type(e), e)).strip()[:500]
            self._tick_failed = True
            self._fail_sent = False
            if st.ticks == ticks:             # raised before the tick was counted (not in the diagnostics after it)
                st.ticks += 1
            st.invalid_ticks += 1
            return
        if self._tick_failed and self._fail_sent:
            self._tick_failed = False         # a clean tick, and STABILITY has said INVALID once

    def _tick(self, now_s: float) -> None:
        st = self.stats
        link = self.link
        if self._t0 is None:
            self._t0 = now_s
            for o in self.outputs.values():
                o.next_t = now_s + o.phase - 1e-9
        self.uptime_s = now_s - self._t0
        # the drive time since the last tick, as measured: after an overrun the filters,
        # timers and the time to lift must see the real step, not the nominal one
        dt = now_s - self._t_prev if self._t_prev is not None else self.dt_s
        self._t_prev = now_s
        if not 0.0 < dt <= _DT_MAX_S or abs(dt - self.dt_s) < 1e-9 * self.dt_s:
            dt = self.dt_s                 # a stall beyond the limit, or the nominal step up to rounding
        self._dt_meas = dt
        link.service(now_s)
        by_id = self.by_id
        while True:
            fr = link.recv_nowait()
            if fr is None:
                break
            g = by_id.get(fr[0])                  # extended IDs carry bit 31: never a match
            if g is None:
                if fr[0] in self._own_ids:
                    st.own_echo += 1
                else:
                    st.unknown_ids += 1
                continue
            # Age is judged on the tick that drained the frame (resolution one tick, and the
            # same clock in lockstep tests, time-scaled HIL runs and on the vehicle).
            g.on_frame(fr[1], now_s)
        mask = 0
        for bit, g in enumerate(self.groups):
            if not g.update(now_s):
                mask |= 1 << bit
        self.stale_mask = mask
        struts_ok = (mask & 0xF) == 0
        imu_ok = not (mask & 0x10)
        for c in range(4):
            self.corner_valid[c] = not (mask >> c) & 1
        self.imu_ok = imu_ok
        if not self._started:
            self._started = struts_ok and imu_ok
        if self._started:
            self._step(struts_ok, imu_ok)
        else:
            st.invalid_ticks += 1
        self._send_due(now_s)
        st.ticks += 1
        if self.diag is not None:
            self.diag.on_tick(st.ticks)

    def _step(self, struts_ok: bool, imu_ok: bool) -> None:
        pipe, st = self.pipe, self.stats
        est = pipe.estimator
        u, z = est.u, est.z
        azu, disp = self._azu, self._disp
        iF, iD, iB, iU = self._i_force, self._i_disp, self._i_azb, self._i_azu
        have_azu = have_disp = True
        for c in range(4):
            v = self.struts[c].values
            z[c] = v[iF]
            u[c] = v[iB]
            a = v[iU]
            d = v[iD]
            if a != a:
                have_azu = False
            else:
                azu[c] = a
            if d != d:
                have_disp = False
            else:
                disp[c] = d
        iv = self.imu.values
        u[4] = iv[self._i_ax]
        u[5] = iv[self._i_ay]
        yaw = iv[self._i_yaw]
        # the speed (the estimator's speed term) only while fresh: a stale one is not known
        speed = None if self.stale_mask & self._speed_bit else self.speed.values[self._i_speed]
        ok = struts_ok and imu_ok
        est.freeze(not ok)
        if not ok:
            st.frozen_ticks += 1
            st.invalid_ticks += 1
        pipe.step_in_place(azu if have_azu else None, disp if have_disp else None, self._dt_meas, ok,
                           yaw if yaw == yaw else None, speed if speed == speed else None)
        st.estimator_steps += 1

    # --- outputs ----------------------------------------------------------------------
    def _send_due(self, now_s: float) -> None:
        link = self.link
        for o, fill in self._out_list:
            if now_s >= o.next_t:
                # first send now; afterwards on the cycle, re-anchored if more than one behind
                o.next_t = now_s + o.period if now_s - o.next_t >= o.period else o.next_t + o.period
                fill(o.values)
                try:
                    o.codec.encode_into(o.values, o.buf)
                except ValueError:
                    o.codec.not_finite += 1
                    continue
                self.stats.tx_due += 1
                link.send(o.msg)

    def _fill_stability(self, v: list) -> None:
        if self._tick_failed:
            self._fail_sent = True
        r = self.pipe.result.stability if self._started and not self._tick_failed else None
        if r is None:
            v[:] = [math.nan, math.nan, math.nan, math.nan, math.nan, int(Level.INVALID), 0, 0, 0, 0,
                    self._cg_defaulted]
            return
        ttl = min(r.ttl_s.tolist())
        v[0], v[1], v[2] = r.ltr, r.ltr_front, r.ltr_rear
        v[3] = r.margin
        v[4] = ttl if ttl < 5.08 else math.nan            # "not available" = no lift predicted within 5 s
        v[5] = int(r.level)
        t0, t1, t2, t3 = r.traction.tolist()
        v[6], v[7], v[8], v[9] = int(t0), int(t1), int(t2), int(t3)
        v[10] = self._cg_defaulted

    def _fill_forces(self, v: list) -> None:
        if not self._started:
            v[:] = [math.nan] * 4 + [0, 0, 0, 0]
            return
        f = self.pipe.result.stability.force_N.tolist()
        ok = self.pipe.estimates_converged and self.imu_ok and not self._tick_failed
        cv = self.corner_valid
        for c in range(4):
            x = f[c]
            v[c] = (0.0 if x < 0.0 else x) if x == x else math.nan   # a lifted wheel carries 0 N
            need = self._needs[c]
            v[4 + c] = int(ok and cv[need[0]] and cv[need[-1]])

    def _fill_mass(self, v: list) -> None:
        r = self.pipe.result
        if not self._started:
            v[:] = [math.nan] * 4 + [0, 0, 0, 0]
            return
        conv = r.estimate.converged.tolist()
        v[0], v[1], v[2], v[3] = r.sprung_mass_kg, r.a_m, r.l_m, r.sigma_m_kg
        v[4] = int(conv[0] and conv[1] and conv[2] and conv[3])
        v[5] = v[4]
        v[6] = int(r.valid and not self._tick_failed)
        v[7] = int(self.pipe.estimator._frozen)

    def _fill_geometry(self, v: list) -> None:
        if not self._started:
            v[:] = [math.nan] * 5 + [0]
            return
        r = self.pipe.result.estimate
        m = r.mean.tolist()
        v[0], v[1], v[2], v[3], v[4] = m[4], m[5], m[6], m[7], m[8]
        c = r.converged.tolist()
        v[5] = int(all(c[4:9]))

    def _fill_friction(self, v: list) -> None:
        r = self.pipe.result.estimate
        if not self._started or r.mean.size <= 12:      # not started, or a model without friction
            v[:] = [math.nan] * 5 + [0]
            return
        m, s = r.mean.tolist(), r.std.tolist()
        v[0], v[1], v[2], v[3] = m[12], m[13], m[14], m[15]
        v[4] = max(s[12:16])
        v[5] = int(all(r.converged.tolist()[12:16]))

    def _fill_status(self, v: list) -> None:
        st = self.stats
        v[0] = min(int(self.uptime_s), 1048575)
        v[1] = min(st.overruns, 65535)
        v[2] = self.stale_mask
        v[3] = self._uncalibrated
        v[4] = min(self.pipe.result.estimate.resets, 255)

    # --- the loop ---------------------------------------------------------------------
    def idle_window(self, timeout_s: float = 0.05) -> bool:
        """For a helper thread: block until the loop has just finished a tick and sleeps.

        Python threads share one interpreter lock: a helper that runs while the loop wants
        to wake delays it (measured: 10 Hz status lines took the loop's lateness p99 from
        30 to 82 us).  Work started right after a tick has the loop's sleep, most of a
        period, to itself.  Returns False if the loop did not tick within ``timeout_s``
        (stopped, or not running), and the helper then goes ahead anyway.
        """
        self._window.clear()
        self._window_wanted = True
        ok = self._window.wait(timeout_s)
        self._window_wanted = False
        return ok

    def stop(self) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None, on_second=None) -> LoopStats:
        """Absolute-deadline loop until :meth:`stop` (a signal handler) or ``duration_s`` (wall)."""
        lc = self.config.loop
        scale = lc.time_scale
        period = lc.period_s / scale
        spin = lc.spin_us * 1e-6
        mono, sleep, perf = time.monotonic, time.sleep, time.perf_counter_ns
        st = self.stats
        t_start = mono()
        t_end = t_start + duration_s if duration_s is not None else math.inf
        nxt = t_start + period
        next_sec = t_start + 1.0
        gc_off = lc.gc_freeze and not gc.isenabled()
        cpu0 = time.process_time()
        while not self._stop:
            now = wait_until(nxt, spin, mono, sleep)
            late_ns = int((now - nxt) * 1e9)
            c0 = perf()
            self.tick(t_start * scale + (now - t_start) * scale)
            comp_ns = perf() - c0
            st.record(late_ns, comp_ns)
            if self._window_wanted:            # a helper thread waits for the loop's idle time
                self._window_wanted = False
                self._window.set()
            nxt += period
            end = mono()
            if end > nxt:
                st.overruns += 1
                missed = int((end - nxt) / period) + 1
                st.skipped_ticks += missed
                nxt += missed * period
            if end >= next_sec:
                next_sec += 1.0
                if gc_off and gc.get_count()[0] > 5000:
                    gc.collect(0)          # young generation only, once a second at most, off the tick
                    st.gc_collections += 1
                if on_second is not None:
                    on_second(self)
            if end >= t_end:
                break
        wall = mono() - t_start
        st.cpu_percent = 100.0 * (time.process_time() - cpu0) / wall if wall > 0 else 0.0
        return st

    # --- reporting --------------------------------------------------------------------
    def summary(self) -> dict:
        st = self.stats
        r = self.pipe.result
        est = r.estimate
        out = {
            "pipeline_backend": self.pipe.backend,
            "ticks": st.ticks, "overruns": st.overruns, "skipped_ticks": st.skipped_ticks,
            "estimator_steps": st.estimator_steps, "frozen_ticks": st.frozen_ticks, "invalid_ticks": st.invalid_ticks,
            "unknown_ids": st.unknown_ids, "own_echo": st.own_echo, "rejected_frames": sum(g.n_rejected for g in self.groups),
            "tx_due": st.tx_due, "tick_errors": st.tick_errors, "first_tick_error": self.first_tick_error,
            "gc_collections": st.gc_collections, "cpu_percent": round(st.cpu_percent, 1), "stale_mask": self.stale_mask,
            **st.percentiles(),
            "bus": self.link.report(),
            "inputs": {g.name: g.counts() for g in self.groups},
            "estimates": {"sprung_mass_kg": r.sprung_mass_kg, "a_m": r.a_m, "l_m": r.l_m,
                          "valid": bool(r.valid), "resets": est.resets,
                          "mean": [float(x) for x in est.mean]},
            "nis_health": self._nis_health(est),
            "stability": {"level": Level(self.pipe.result.stability.level).name,
                          "entries": dict(self.pipe.result.stability.entries)},
            "encode": {n: {"saturated": o.codec.saturated, "not_available": o.codec.not_finite}
                       for n, o in self.outputs.items()},
        }
        return out

    @staticmethod
    def _nis_health(est) -> dict:
        """The run's gated fraction (rt/estimation/health.py; the windowed one is in diagnostics)."""
        from .estimation.health import INADEQUATE_FRAC

        frac = est.outliers / est.steps if est.steps else None
        return {"gated_frac": frac, "outliers": est.outliers, "steps": est.steps, "threshold": INADEQUATE_FRAC,
                "model_adequate": None if frac is None else frac <= INADEQUATE_FRAC}

    def close(self) -> None:
        self.link.close()
