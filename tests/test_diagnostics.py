"""Zenoh diagnostics with real sessions on loopback (explicit endpoints, multicast scouting off).

Given a controller fed a simulated drive with diagnostics on, when ``rt diag record`` /
``watch`` / ``status`` run as separate processes, then they receive what the README
lists, at the stated rates; and a slow subscriber, a missing router or a peer that
accepts TCP but never answers leave the loop running with its puts short.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rt.config import BusConfig, ConfigError, ControllerConfig, DiagConfig, load_config, vehicle_from_sidecar
from rt.diag_schema import KINDS, SCHEMA_VERSION, decode, encode, field_codes
from rt.diagnostics import Diagnostics, DiagError, config_digest
from rt.drivers.codec import Codec
from rt.logio import read_log
from rt.runtime import Controller, LoopStats
from rt.tools.replay.encode import encode_log
from rt.tools.replay.lockstep import run_lockstep
from rt.tools.ports import free_tcp_port

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
_chan = itertools.count()
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _controller(diag: DiagConfig, log=None):
    veh = vehicle_from_sidecar(log.sidecar) if log is not None else None
    cfg = ControllerConfig(**({"vehicle": veh} if veh else {}),
                           bus=BusConfig(interface="virtual", channel=f"diag-test-{next(_chan)}"), diagnostics=diag)
    return Controller(cfg, codec=Codec())


def _wait_line(proc, text, timeout=20.0):
    t_end = time.monotonic() + timeout
    buf = ""
    while time.monotonic() < t_end:
        line = proc.stderr.readline()
        buf += line
        if text in line:
            return buf
        if proc.poll() is not None:
            break
    raise AssertionError(f"{text!r} not seen: {buf}")


# --- payloads -------------------------------------------------------------------------------
def test_every_payload_kind_round_trips_and_foreign_payloads_are_refused():
    rng = np.random.default_rng(1)
    for kind, (name, fields, fmt) in KINDS.items():
        codes = field_codes(kind)
        assert len(codes) == len(fields)
        vals = [float(np.float32(rng.normal())) if c == "f" else int(rng.integers(0, 200)) for c in codes]
        d = decode(encode(kind, 7, 123_456_789, vals))
        assert d["kind"] == name and d["seq"] == 7 and d["t_s"] == pytest.approx(0.123456789)
        assert [d[f] for f in fields] == pytest.approx(vals)
    good = encode(3, 0, 0, [0.0] * 12 + [0, 0])
    with pytest.raises(ValueError, match="magic"):
        decode(b"XX" + good[2:])
    with pytest.raises(ValueError, match=f"schema version 9, this rt reads {SCHEMA_VERSION}"):
        decode(good[:2] + bytes([9]) + good[3:])
    with pytest.raises(ValueError, match="expected"):
        decode(good + b"\0")


def test_bad_diagnostics_config_is_refused_naming_the_key(tmp_path):
    p = tmp_path / "c.toml"
    for text, match in (("[diagnostics]\nlisten = ['tcp/127.0.0.1']\n", r"diagnostics.listen = 'tcp/127.0.0.1': not a zenoh endpoint"),
                        ("[diagnostics]\nmode = 'router'\n", "must be 'peer' or 'client'"),
                        ("[diagnostics]\nmode = 'client'\n", "client mode needs a router endpoint"),
                        ("[diagnostics]\nvehicle_id = 'a/b'\n", "letters, digits"),
                        ("[diagnostics]\nauth_user = 'u'\n", "give both or neither")):
        p.write_text(text)
        with pytest.raises(ConfigError, match=match):
            load_config(p)


class _RecordingSession:
    """Stands in for a zenoh session: records what the publisher declares, refuses anything else."""

    def __init__(self):
        self.calls = []

    def declare_publisher(self, key, **kw):
        self.calls.append(("publisher", key, kw))
        return type("Pub", (), {"put": lambda self, payload: None})()

    def declare_queryable(self, key, handler=None, **kw):
        self.calls.append(("queryable", key, kw))
        return type("Q", (), {"try_recv": lambda self: None})()

    def liveliness(self):
        outer = self

        class _L:
            def declare_token(self, key):
                outer.calls.append(("token", key, {}))
                return object()
        return _L()

    def __getattr__(self, name):           # a subscriber, querier, get ... would be a way in
        raise AssertionError(f"the controller asked zenoh for {name}")


def test_the_controller_declares_only_drop_remote_publishers_and_no_write_path():
    import zenoh

    dcfg = DiagConfig(enabled=True, vehicle_id="decl")
    ctrl = _controller(dcfg)
    diag = Diagnostics(dcfg, ctrl)
    sess = _RecordingSession()
    diag._declare(sess)
    for k in range(2000):                  # every stream published, status served, through the recorder
        diag.on_tick(k)
    ctrl.close()
    pubs = [c for c in sess.calls if c[0] == "publisher"]
    assert len(pubs) == 5
    for _, key, kw in pubs:
        assert kw.get("congestion_control") == zenoh.CongestionControl.DROP, key
        assert kw.get("allowed_destination") == zenoh.Locality.REMOTE, key
    assert {c[0] for c in sess.calls} == {"publisher", "queryable", "token"}
    assert diag.puts > 0 and diag.put_errors == 0


# --- a controller with a subscriber in another process --------------------------------------
@pytest.fixture(scope="module")
def published(tmp_path_factory):
    out = tmp_path_factory.mktemp("diag")
    port = free_tcp_port()
    log = read_log(DATA / "lap_30s.csv.gz")
    # the drag described (the simulator's Defender), so that the estimates carry a k_aero that is not 0
    log.sidecar["vehicle"] = {**log.sidecar["vehicle"], "aero_cda_m2": 2.0, "aero_pitch_arm_m": 0.429}
    dcfg = DiagConfig(enabled=True, vehicle_id="test-veh", listen=(f"tcp/127.0.0.1:{port}",))
    ctrl = _controller(dcfg, log)
    diag = Diagnostics(dcfg, ctrl)
    diag.start()
    ctrl.diag = diag
    rec = subprocess.Popen([sys.executable, "-m", "rt.cli", "diag", "record", str(out / "rec.jsonl"), "--connect",
                            f"tcp/127.0.0.1:{port}", "--vehicle", "test-veh", "--duration", "60"], env=ENV,
                           stderr=subprocess.PIPE, text=True)
    _wait_line(rec, "listening")
    time.sleep(1.0)                                   # the peer link and the subscription propagate
    status = subprocess.Popen([sys.executable, "-m", "rt.cli", "diag", "status", "--connect", f"tcp/127.0.0.1:{port}",
                               "--vehicle", "test-veh", "--timeout", "30"], env=ENV, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    watch = subprocess.Popen([sys.executable, "-m", "rt.cli", "diag", "watch", "--json", "--count", "20", "--connect",
                              f"tcp/127.0.0.1:{port}", "--duration", "60"], env=ENV, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    _wait_line(watch, "listening")
    time.sleep(1.0)
    ft = encode_log(log, ctrl.codec)
    run_lockstep(ctrl, ft)
    # answer the status query from "the loop" for a little longer, as a live controller would
    t_end = time.monotonic() + 3.0
    k = ctrl.stats.ticks
    while time.monotonic() < t_end and status.poll() is None:
        diag._serve_status()
        time.sleep(0.05)
    st_out, _ = status.communicate(timeout=30)
    w_out, _ = watch.communicate(timeout=60)
    time.sleep(0.5)
    rec.terminate()
    rec.wait(timeout=30)
    report = diag.close()
    ctrl.close()
    lines = [json.loads(x) for x in (out / "rec.jsonl").read_text().splitlines()]
    return {"ctrl": ctrl, "diag": diag, "records": lines, "status": st_out, "status_rc": status.returncode,
            "watch": w_out, "report": report, "log": log, "ticks": k}


def test_record_receives_every_stream_at_its_rate_in_drive_time(published):
    recs = published["records"]
    dur = published["log"].duration_s
    counts = {}
    for r in recs:
        counts[r["kind"]] = counts.get(r["kind"], 0) + 1
        assert r["key"] == f"rt/test-veh/{r['kind']}"
    # 50 Hz and 1 Hz of drive time (the lockstep run goes faster than real time); a few
    # samples at the start may precede the subscription
    for kind, hz in (("estimates", 50), ("normal_forces", 50), ("stability", 50), ("timing", 1), ("health", 1)):
        assert dur * hz * 0.95 - 2 <= counts.get(kind, 0) <= dur * hz + 1, (kind, counts)
    seqs = [r["seq"] for r in recs if r["kind"] == "estimates"]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    last = [r for r in recs if r["kind"] == "estimates"][-1]
    ctrl = published["ctrl"]
    assert last["sprung_mass_kg"] == pytest.approx(ctrl.pipe.result.sprung_mass_kg, rel=1e-3)
    assert last["valid"] == 1 and 0 <= last["converged_mask"] < 1 << ctrl.pipe.estimator.n   # one bit per parameter
    # the body-inertia terms (schema 3), as the filter has them
    assert last["q_pitch_mean"] == pytest.approx(ctrl.pipe.result.estimate.mean[11], abs=1.0)
    hs = [r for r in recs if r["kind"] == "health"]
    h = hs[-1]
    assert h["strut_fl_ok"] > 25_000 and h["diag_put_errors"] == 0 and h["stale_mask"] == 0
    assert published["diag"].put_errors == 0
    # and the strut friction (schema 4)
    assert last["f_rr_mean"] == pytest.approx(ctrl.pipe.result.estimate.mean[15], abs=1.0)
    # and the speed's pitch load transfer (schema 5)
    assert last["k_aero_mean"] == pytest.approx(ctrl.pipe.result.estimate.mean[16], abs=1e-3)
    assert last["k_aero_mean"] > 0.1 and last["k_aero_mean"] == pytest.approx(ctrl.config.vehicle.aero_pitch_k(), abs=1e-3)
    # the NIS health: the gated fraction over the last 10 s (0.045 on this lap with strut friction
    # and the warp mode, 0.3 without), the flag set exactly above the documented 5 %, and the whole
    # run's fraction is the estimator's own outliers / steps
    e = ctrl.pipe.result.estimate
    assert 0.0 < h["nis_gated_frac"] < 1.0 and h["model_inadequate"] == int(h["nis_gated_frac"] > 0.05), h
    fracs = [r["nis_gated_frac"] for r in hs if r["nis_gated_frac"] is not None]   # NaN (no steps yet): null
    assert len(fracs) >= 20 and max(fracs) >= e.outliers / e.steps


def test_watch_json_and_status_query(published):
    lines = [json.loads(x) for x in published["watch"].splitlines()]
    assert len(lines) == 20 and {ln["kind"] for ln in lines} <= set(v[0] for v in KINDS.values())
    assert published["status_rc"] == 0, published["status"]
    st = json.loads(published["status"])
    ctrl = published["ctrl"]
    assert st["schema"] == "rt.diag.status/1" and st["vehicle_id"] == "test-veh"
    assert st["config_digest"] == config_digest(ctrl.config)
    assert 0 < st["counters"]["ticks"] <= published["ticks"] and "rt/test-veh/estimates" in st["keys"]
    assert st["stability"] == {"cg_height_m": ctrl.config.vehicle.cg_height,
                               "cg_height_defaulted": ctrl.config.vehicle.cg_height_defaulted,
                               "ttl_model": ctrl.pipe.monitor.config.ttl_model, "ttl_reason": ctrl.pipe.monitor.ttl_reason}
    # what the loop runs, never "auto": the lap's bare description leaves keys at their defaults
    assert st["stability"]["ttl_model"] == "linear" and st["stability"]["ttl_reason"].startswith("auto:")


# --- the loop is never held up ---------------------------------------------------------------
SLOW_SUB = r"""
import sys, time, zenoh, json
c = zenoh.Config()
c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]])); c.insert_json5("listen/endpoints", "[]")
c.insert_json5("transport/link/tcp", '{so_rcvbuf: 4096}')
s = zenoh.open(c)
n = [0]
def slow(sample):
    n[0] += 1
    time.sleep(0.010)          # 10 ms per sample: far slower than the 150 samples/s published
sub = s.declare_subscriber("rt/**", slow)
print("ready", flush=True)
sys.stdin.read()               # until the test closes our stdin
print(n[0], flush=True)
import os
os._exit(0)                    # closing a session with a callback backlog waits for the backlog
"""


def _window(ctrl, seconds, diag):
    """One window of the loop with ``diag`` as its publisher (None: none): ticks, p99 lateness."""
    ctrl.diag = diag
    ctrl.stats = LoopStats()
    ctrl.run(seconds)
    return ctrl.stats.ticks, ctrl.stats.percentiles()["lateness_p99_us"]


def _run_realtime(ctrl, seconds, rounds=3, diag_s=None):
    """Run the loop with its diagnostics until a window shows it was not held up; fail if none.
    ``diag_s`` (a list) gets the wall time of each window with the diagnostics on.

    Held up: fewer than 90 % of the ticks (the watchdog's criterion, rt/service.py) or a
    p99 lateness above the GIL's 5 ms switch interval, which any Python callback holding
    the loop would show.  These are the machine's figures too: CI once ran the host tests at
    half this VM's speed and a 4 s window lost 938 ticks with nothing holding the loop, and
    with a VM of the HIL tests running beside it, the loop lost 30-40 % of its ticks with
    the diagnostics on and off alike.  So a window that misses the bound is compared with
    one right after it without the diagnostics, on the same machine at the same moment: it
    passes when it lost at most 10 % of the ticks more and its p99 lateness is within twice
    that window's.  A hold that the code causes on every tick shows in every round (a
    20 ms sleep in every 50th tick: 29 % fewer ticks).  A hold that comes once (a put that
    blocks) is for the caller to judge over the whole run."""
    diag = ctrl.diag
    n = seconds * ctrl.config.loop.rate_hz
    tried = []
    for _ in range(rounds):
        t0 = time.monotonic()
        ticks, late = _window(ctrl, seconds, diag)
        if diag_s is not None:
            diag_s.append(time.monotonic() - t0)
        if ticks >= 0.9 * n and late < 5000.0:
            return ctrl.stats
        st = ctrl.stats
        base_ticks, base_late = _window(ctrl, seconds, None)
        ctrl.diag = diag
        if ticks >= base_ticks - 0.1 * n and late < max(5000.0, 2.0 * base_late):
            return st
        tried.append(f"ticks {ticks} against {base_ticks} without, p99 lateness {late:.0f} against {base_late:.0f} us")
    pytest.fail(f"held up in each of {rounds} rounds of {seconds} s windows: {tried}")


def _small_buffers(monkeypatch):
    """The controller's zenoh with small send buffers (a 4 KiB socket, 1 KiB batches), so
    that a subscriber which stops reading fills them within a second instead of the minutes
    the default megabytes take at diagnostics' 30 kB/s: measured with BLOCK, the first put
    then froze for 5 s after 0.4 s; with DROP the worst put was 1.3 ms."""
    import rt.diagnostics as rd
    orig = rd.zenoh_config

    def small(cfg, listen=True):
        c = orig(cfg, listen)
        c.insert_json5("transport/link/tcp", "{so_sndbuf: 4096}")
        c.insert_json5("transport/link/tx/batch_size", "1024")
        return c
    monkeypatch.setattr(rd, "zenoh_config", small)


@pytest.mark.parametrize("subscriber", ["slow", "frozen"])
def test_slow_subscriber_in_another_process_does_not_hold_the_loop(subscriber, monkeypatch):
    """A subscriber in another process that takes 10 ms a sample (issue 7), or that stops
    reading altogether (kill -STOP: a laptop suspended while subscribed)."""
    _small_buffers(monkeypatch)
    port = free_tcp_port()
    dcfg = DiagConfig(enabled=True, vehicle_id="slow", listen=(f"tcp/127.0.0.1:{port}",))
    ctrl = _controller(dcfg)
    diag = Diagnostics(dcfg, ctrl)
    diag.start()
    ctrl.diag = diag
    sub = subprocess.Popen([sys.executable, "-c", SLOW_SUB, f"tcp/127.0.0.1:{port}"], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, env=ENV)
    assert sub.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    if subscriber == "frozen":
        os.kill(sub.pid, signal.SIGSTOP)
    diag_s = []
    try:
        _run_realtime(ctrl, 4.0, diag_s=diag_s)
    finally:
        ran_ms = sum(diag_s) * 1e3                        # the windows that published
        if subscriber == "frozen":
            os.kill(sub.pid, signal.SIGCONT)
        sub.stdin.close()
        got = int(sub.stdout.readline() or -1)
        sub.wait(timeout=30)
        diag.close()
        ctrl.close()
    put_ms = diag.put_ns[:min(diag._np, diag.put_ns.size)] / 1e6
    # over the whole run, not per window: with BLOCK the frozen subscriber froze one put for
    # 5 s (zenoh then closed the link, and the windows after it were fine); with DROP the
    # worst put stays far below that.  The bound is loose: this VM pauses for tens of ms
    # now and then (timing figures are in tools/bench/bench_diag.py, not here)
    assert put_ms.max() < 250.0 and put_ms.sum() < 0.05 * ran_ms, (put_ms.max(), put_ms.sum(), ran_ms)
    assert diag.puts > 400                                # it was publishing
    # the slow one was receiving; the frozen one, stopped before the loop published, answers
    assert got > 50 if subscriber == "slow" else got >= 0


def test_missing_router_in_client_mode_is_bounded_and_the_loop_runs():
    port = free_tcp_port()                                    # nothing listens there
    dcfg = DiagConfig(enabled=True, mode="client", listen=(), connect=(f"tcp/127.0.0.1:{port}",), retry_s=0.5)
    ctrl = _controller(dcfg)
    diag = Diagnostics(dcfg, ctrl)
    t0 = time.monotonic()
    msg = diag.start()
    assert time.monotonic() - t0 < 5.0 and "no router" in msg and "retrying" in msg
    ctrl.diag = diag
    st = _run_realtime(ctrl, 1.5)
    assert st.ticks > 700 and diag.puts == 0 and diag.unavailable_reason
    t0 = time.monotonic()
    diag.close()
    assert time.monotonic() - t0 < 5.0
    ctrl.close()


def test_peer_that_accepts_tcp_but_never_answers_is_bounded():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    port = srv.getsockname()[1]
    held = []
    stop = threading.Event()

    def accept():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])        # accept, then say nothing
            except OSError:
                pass

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        dcfg = DiagConfig(enabled=True, listen=(f"tcp/127.0.0.1:{free_tcp_port()}",), connect=(f"tcp/127.0.0.1:{port}",))
        ctrl = _controller(dcfg)
        diag = Diagnostics(dcfg, ctrl)
        t0 = time.monotonic()
        diag.start()
        assert time.monotonic() - t0 < 5.0
        ctrl.diag = diag
        st = _run_realtime(ctrl, 1.5)
        t0 = time.monotonic()
        diag.close()
        assert time.monotonic() - t0 < 5.0                  # issue 7: 9.5 s without the open timeout
        assert st.ticks > 700 and diag.puts > 100 and diag.put_errors == 0
        ctrl.close()
        assert held                                        # the handshake was really attempted
    finally:
        stop.set()
        th.join()
        srv.close()


def test_listen_endpoint_in_use_is_a_clear_start_up_error():
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        dcfg = DiagConfig(enabled=True, listen=(f"tcp/127.0.0.1:{port}",))
        ctrl = _controller(dcfg)
        with pytest.raises(DiagError, match=f"127.0.0.1:{port}"):
            Diagnostics(dcfg, ctrl).start()
        ctrl.close()
    finally:
        blocker.close()


def test_rt_run_refuses_a_bad_diag_endpoint(capsys):
    from rt.cli import main
    assert main(["run", "--diag", "--diag-listen", "tcp/localhost", "--duration", "0.1"]) == 2
    assert "not a zenoh endpoint" in capsys.readouterr().err


@pytest.mark.parametrize("inertia", [True, False])
def test_the_estimates_sample_holds_every_parameter_and_nan_for_terms_not_estimated(inertia):
    """Schema 3: the estimates sample has room for the twelve parameters of the HFLTM with body
    inertia; a filter without the terms (body_inertia = false) sends NaN in their fields."""
    import dataclasses

    from rt.estimation import hfltm_config

    dcfg = DiagConfig(enabled=True, vehicle_id="pad")
    cfg = ControllerConfig(bus=BusConfig(interface="virtual", channel=f"diag-test-{next(_chan)}"), diagnostics=dcfg)
    cfg = dataclasses.replace(cfg, estimator=hfltm_config("sqrt", body_inertia=inertia))
    ctrl = Controller(cfg, codec=Codec())
    try:
        d = decode(encode(1, 0, 0, Diagnostics(dcfg, ctrl)._estimates()))
    finally:
        ctrl.close()
    assert d["m_fl_mean"] == pytest.approx(ctrl.pipe.result.estimate.mean[0])
    q = [d[f"{p}_{s}"] for p in ("q_roll_f", "q_roll_r", "q_pitch") for s in ("mean", "std")]
    if inertia:
        assert q == pytest.approx([0.0, 100.0, 0.0, 100.0, 0.0, 100.0])   # the terms' prior
    else:
        assert all(math.isnan(x) for x in q)
