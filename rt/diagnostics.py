"""Zenoh diagnostics from inside the running controller: publish only, never stall the loop.

Keys, under ``<prefix>/<vehicle_id>/`` (defaults ``rt/<vehicle_id>/``)::

    estimates       50 Hz   parameter means and std, sprung mass, a, l and their std, flags
    normal_forces   50 Hz   mapped tyre loads, their gPC std, static loads, validity
    stability       50 Hz   LTR (overall, per axle), SSF, thresholds, margin, time to lift, level, traction
    timing           1 Hz   ticks, overruns, lateness and compute p50/p99/max over the last second, CPU %
    health           1 Hz   stale mask, per-input counters, bus counters, diagnostics' own drops
    alive                   liveliness token (present while the controller runs)
    status                  queryable, JSON: version, config digest, uptime, counters

Payloads: :mod:`rt.diag_schema` (versioned packed structs).  There is no subscriber and no
write path: nothing from Zenoh reaches the controller.

How this keeps the loop's timing (the traps measured in issue 7, zenoh-python 1.10.2):

- publishers are declared once at start with ``CongestionControl.DROP`` and
  ``Locality.REMOTE`` (a local subscriber can never make a ``put`` wait on it);
- no Python callback runs in the controller process: the status queryable uses a FIFO
  channel that the loop polls once a second (``try_recv``) and answers itself;
- ``put`` runs on the loop thread at most once per tick (the streams are on distinct
  phases), costs a few us and releases the GIL; puts slower than 1 ms and put errors
  are counted and published in ``health``;
- ``open`` and ``close`` run in a helper thread with a bound (``open_timeout_ms``); in
  client mode a missing router is not fatal: the controller runs without diagnostics,
  says so, and a background thread retries every ``retry_s`` (it sleeps in between and
  holds the GIL only to declare);
- multicast scouting is off, endpoints are explicit; a malformed endpoint or a listen
  address in use is a start-up error naming it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import threading
import time
from typing import Any

import numpy as np

from . import __version__
from .config import DiagConfig
from .diag_schema import KINDS, PARAMS, encode

__all__ = ["Diagnostics", "DiagError", "zenoh_config", "config_digest"]


class DiagError(RuntimeError):
    pass


def config_digest(config) -> str:
    text = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def zenoh_config(cfg: DiagConfig, listen: bool = True):
    """The zenoh.Config for ``cfg``: explicit endpoints, multicast scouting off, bounded open."""
    import zenoh

    c = zenoh.Config()
    ins = c.insert_json5
    ins("mode", json.dumps(cfg.mode))
    ins("scouting/multicast/enabled", "false")
    ins("scouting/delay", "0")
    ins("listen/endpoints", json.dumps(list(cfg.listen) if listen else []))
    ins("listen/exit_on_failure", "true")
    ins("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.mode == "client":
        ins("connect/timeout_ms", str(int(cfg.open_timeout_ms)))
        ins("connect/exit_on_failure", "true")
    else:
        ins("connect/timeout_ms", "0")           # peers: connect in the background, never wait
        ins("connect/exit_on_failure", "false")
    ins("transport/unicast/open_timeout", str(int(cfg.open_timeout_ms)))
    tls = {"root_ca_certificate": cfg.tls_root_ca_certificate, "listen_certificate": cfg.tls_listen_certificate,
           "listen_private_key": cfg.tls_listen_private_key, "connect_certificate": cfg.tls_connect_certificate,
           "connect_private_key": cfg.tls_connect_private_key}
    for k, v in tls.items():
        if v:
            ins(f"transport/link/tls/{k}", json.dumps(v))
    if cfg.tls_enable_mtls:
        ins("transport/link/tls/enable_mtls", "true")
    if cfg.auth_user:
        ins("transport/auth/usrpwd/user", json.dumps(cfg.auth_user))
        ins("transport/auth/usrpwd/password", json.dumps(cfg.auth_password))
    if cfg.auth_dictionary_file:
        ins("transport/auth/usrpwd/dictionary_file", json.dumps(cfg.auth_dictionary_file))
    return c


def _bounded(fn, timeout_s: float, what: str):
    box: dict[str, Any] = {}

    def run():
        try:
            box["v"] = fn()
        except BaseException as e:  # zenoh raises ZError; hand it to the caller as it is
            box["e"] = e

    th = threading.Thread(target=run, name=f"rt-diag-{what}", daemon=True)
    th.start()
    th.join(timeout_s)
    if th.is_alive():
        raise DiagError(f"zenoh {what} did not return within {timeout_s:.1f} s")
    if "e" in box:
        raise box["e"]
    return box.get("v")


class Diagnostics:
    """The publisher.  ``start()`` once, ``on_tick(k)`` from the loop, ``close()`` at the end."""

    def __init__(self, cfg: DiagConfig, ctrl, digest: str = "") -> None:
        self.cfg = cfg
        self.ctrl = ctrl
        self.digest = digest or config_digest(ctrl.config)
        self.base = f"{cfg.prefix}/{cfg.vehicle_id}"
        self.session = None
        self._pubs: dict[int, Any] = {}
        self._token = None
        self._queryable = None
        self._ready = False
        self._closing = False
        self.put_errors = 0
        self.slow_puts = 0
        self.puts = 0
        self.queries = 0
        self.unavailable_reason = ""
        self._seq = {k: 0 for k in KINDS}
        self.put_ns = np.zeros(1 << 14, dtype=np.int64)     # recent put durations (benchmark)
        self._np = 0
        # Scheduler: each stream is released every `period` ticks (staggered phases) and
        # waits in a queue of at most one per stream; each tick publishes the pending stream
        # with the earliest deadline (its next release), ties in this priority order.  With
        # the rates' sum within the loop's (config.check_rates) every stream keeps its rate,
        # and there is never more than one put per tick.
        per = cfg.periods(ctrl.config.loop.rate_hz)
        phases = {3: 7, 1: 3, 2: 11, 5: 997, 4: 501}           # priority order: stability first
        self._sched = [(per[k], ph % per[k], k) for k, ph in phases.items()]
        self._deadline = [-1] * 6          # per kind: tick by which the pending sample is due; -1 none
        self.overtaken = 0                 # samples replaced by a newer one before they went out
        self._fill = {1: self._estimates, 2: self._forces, 3: self._stability, 4: self._timing, 5: self._health}
        from .estimation.health import GatedFraction
        self._gated = GatedFraction()

    # --- life cycle -------------------------------------------------------------------
    def start(self) -> str:
        """Open the session (bounded) and declare everything once; returns a one-line report."""
        import zenoh

        bound = max(1.0, 4 * self.cfg.open_timeout_ms / 1000.0)
        try:
            session = _bounded(lambda: zenoh.open(zenoh_config(self.cfg)), bound, "open")
        except DiagError:
            raise
        except Exception as e:
            msg = str(e).split(" at /")[0]
            if self.cfg.mode == "client" and "Unable to connect" in msg:
                # no router (yet): run without diagnostics and keep trying in the background
                self.unavailable_reason = msg
                threading.Thread(target=self._retry, name="rt-diag-retry", daemon=True).start()
                return f"diagnostics: no router at {', '.join(self.cfg.connect)} ({msg}); retrying every " \
                       f"{self.cfg.retry_s:g} s, the controller runs without"
            raise DiagError(f"diagnostics: cannot open zenoh ({self.cfg.mode}, listen {list(self.cfg.listen)}, "
                            f"connect {list(self.cfg.connect)}): {msg}") from None
        self._declare(session)
        return (f"diagnostics: zenoh {self.cfg.mode} on {', '.join(self.cfg.listen) or '-'}"
                f"{' -> ' + ', '.join(self.cfg.connect) if self.cfg.connect else ''}, keys {self.base}/**")

    def _declare(self, session) -> None:
        import zenoh

        self.session = session
        for k, (name, _, _) in KINDS.items():
            self._pubs[k] = session.declare_publisher(
                f"{self.base}/{name}", congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW, allowed_destination=zenoh.Locality.REMOTE)
        self._token = session.liveliness().declare_token(f"{self.base}/alive")
        self._queryable = session.declare_queryable(f"{self.base}/status", zenoh.handlers.FifoChannel(8))
        self._ready = True
        self.unavailable_reason = ""

    def _retry(self) -> None:
        import zenoh

        while not self._closing and not self._ready:
            time.sleep(self.cfg.retry_s)
            if self._closing:
                return
            try:
                s = zenoh.open(zenoh_config(self.cfg))
            except Exception as e:
                self.unavailable_reason = str(e).split(" at /")[0]
                continue
            self._declare(s)

    def close(self) -> str:
        self._closing = True
        self._ready = False
        s, self.session = self.session, None
        if s is None:
            return "diagnostics: not connected"
        try:
            _bounded(s.close, max(1.0, 4 * self.cfg.open_timeout_ms / 1000.0), "close")
        except Exception as e:
            return f"diagnostics: close: {e}"
        return f"diagnostics: {self.puts} samples published, {self.put_errors} put errors, {self.slow_puts} slow puts"

    # --- the loop's side ----------------------------------------------------------------
    def on_tick(self, k: int) -> None:
        if not self._ready:
            return
        dl = self._deadline
        best, best_d = 0, 1 << 62
        for period, phase, kind in self._sched:
            if k % period == phase:
                if dl[kind] >= 0:
                    self.overtaken += 1
                dl[kind] = k + period
            d = dl[kind]
            if 0 <= d < best_d:
                best, best_d = kind, d
        if best:
            dl[best] = -1
            self._publish(best)
            if best == 5:
                self._serve_status()

    def _publish(self, kind: int) -> None:
        vals = self._fill[kind]()
        c = self.ctrl
        seq = self._seq[kind]
        self._seq[kind] = seq + 1
        payload = encode(kind, seq, int(c.uptime_s * 1e9), vals)
        t0 = time.perf_counter_ns()
        try:
            self._pubs[kind].put(payload)
        except Exception:       # a closed session or transport error: counted, the loop goes on
            self.put_errors += 1
            return
        dt = time.perf_counter_ns() - t0
        self.put_ns[self._np & (self.put_ns.size - 1)] = dt
        self._np += 1
        self.puts += 1
        if dt > 1_000_000:
            self.slow_puts += 1

    def _serve_status(self) -> None:
        q = self._queryable
        if q is None:
            return
        while True:
            try:
                query = q.try_recv()
            except Exception:
                return
            if query is None:
                return
            self.queries += 1
            try:
                query.reply(f"{self.base}/status", json.dumps(self.status(), default=float))
            except Exception:
                self.put_errors += 1
            finally:
                try:
                    query.drop()
                except Exception:  # older zenoh-python has no drop(): the reply is finalised on GC
                    pass

    def status(self) -> dict:
        c = self.ctrl
        st = c.stats
        return {"schema": "rt.diag.status/1", "version": __version__, "vehicle_id": self.cfg.vehicle_id,
                "config_digest": self.digest, "config_source": c.config.source, "uptime_s": round(c.uptime_s, 3),
                "mapping": {"source": c.config.mapping.source, "calibrated": c.config.mapping.calibrated,
                            "defaulted": list(c.config.mapping.defaulted)},
                "stability": {"cg_height_m": c.config.vehicle.cg_height,
                              "cg_height_defaulted": c.config.vehicle.cg_height_defaulted,
                              "ttl_model": c.pipe.monitor.config.ttl_model, "ttl_reason": c.pipe.monitor.ttl_reason},
                "rate_hz": c.config.loop.rate_hz, "time_scale": c.config.loop.time_scale,
                "counters": {"ticks": st.ticks, "overruns": st.overruns, "estimator_steps": st.estimator_steps,
                             "frozen_ticks": st.frozen_ticks, "unknown_ids": st.unknown_ids,
                             "rejected_frames": sum(g.n_rejected for g in c.groups),
                             "stale_mask": c.stale_mask, "diag_puts": self.puts, "diag_put_errors": self.put_errors,
                             "diag_slow_puts": self.slow_puts, **{f"bus_{k}": v for k, v in
                                                                  c.link.report().items() if k != "last_error"}},
                "keys": [f"{self.base}/{v[0]}" for v in KINDS.values()]}

    # --- payload fillers (Python floats, no numpy in the hot path but the ring slices) ----
    def _estimates(self):
        r = self.ctrl.pipe.result
        e = r.estimate
        conv = 0
        for i, b in enumerate(e.converged.tolist()):
            conv |= int(b) << i
        pad = (math.nan,) * (len(PARAMS) - len(e.mean))    # room for every parameter an HFLTM can have
        return (*e.mean.tolist(), *pad, *e.std.tolist(), *pad, r.sprung_mass_kg, r.a_m, r.l_m, r.sigma_m_kg, r.sigma_a_m,
                r.sigma_l_m, conv, int(r.valid), int(self.ctrl.pipe.estimator._frozen), min(e.resets, 65535), e.nis)

    def _forces(self):
        r = self.ctrl.pipe.result
        c = self.ctrl
        mask = 0
        for i, ok in enumerate(c.corner_valid):
            mask |= int(ok and c.pipe.estimates_converged and c.imu_ok) << i
        return (*r.stability.force_N.tolist(), *r.normal_force_std_N.tolist(), *r.static_N.tolist(), mask)

    def _stability(self):
        s = self.ctrl.pipe.result.stability
        tr = 0
        for i, b in enumerate(s.traction.tolist()):
            tr |= int(b) << i
        return (s.ltr, s.ltr_front, s.ltr_rear, s.ssf, s.threshold_g, s.threshold_low_g, s.margin,
                *s.ttl_s.tolist(), s.min_load_frac, int(s.level), tr)

    def _timing(self):
        st = self.ctrl.stats
        n = min(st.ticks, 1000)
        lat = comp = None
        if n:
            i = st.ticks & (st.lateness_ns.size - 1)
            idx = np.arange(i - n, i) & (st.lateness_ns.size - 1)
            lat = np.percentile(st.lateness_ns[idx], (50, 99)) / 1e3
            comp = np.percentile(st.compute_ns[idx], (50, 99)) / 1e3
        nan = math.nan
        return (st.ticks, st.overruns, st.skipped_ticks,
                lat[0] if n else nan, lat[1] if n else nan, st.max_lateness_ns / 1e3,
                comp[0] if n else nan, comp[1] if n else nan, st.max_compute_ns / 1e3,
                self._cpu_percent(), n)

    def _cpu_percent(self) -> float:
        now_w, now_c = time.monotonic(), time.process_time()
        prev = getattr(self, "_cpu_prev", None)
        self._cpu_prev = (now_w, now_c)
        if prev is None or now_w <= prev[0]:
            return math.nan
        return 100.0 * (now_c - prev[1]) / (now_w - prev[0])

    def _health(self):
        c = self.ctrl
        b = c.link.stats
        vals: list = [c.stale_mask]
        for g in c.groups:
            vals += [min(g.n_ok, 0xFFFFFFFF), min(g.n_rejected, 0xFFFFFFFF), min(g.n_invalid_events, 0xFFFF)]
        u32 = lambda x: min(int(x), 0xFFFFFFFF)   # noqa: E731
        e = c.pipe.result.estimate
        vals += [u32(b.rx_frames), u32(b.tx_frames), u32(b.tx_dropped), u32(b.rx_error_frames), u32(b.rx_bus_off),
                 u32(b.down_events), u32(b.reconnects), u32(c.stats.unknown_ids), u32(self.put_errors),
                 u32(self.slow_puts), u32(e.resets), u32(c.stats.frozen_ticks)]
        # the NIS health over the last 10 s of drive time (rt/estimation/health.py), at this 1 Hz
        g = self._gated.update(c.uptime_s, e.steps, e.outliers)
        vals += [g, int(self._gated.inadequate)]
        return vals
