"""rt replay: drive logs and CAN logs onto a bus, conversions both ways, filters, windows, faults."""
from __future__ import annotations

import itertools
import pathlib
import time

import can
import numpy as np
import pytest

from rt.cli import main
from rt.drivers.codec import Codec
from rt.logio import read_log
from rt.tools.replay.cli import load_source, parse_filter
from rt.tools.replay.player import play

DATA = pathlib.Path(__file__).parent / "data"
LOG = DATA / "fishhook.csv.gz"
_chan = itertools.count()


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".trc", ".csv"])
def test_convert_then_decode_gives_the_drive_log_back_within_resolution(tmp_path, suffix, capsys):
    can_log = tmp_path / f"drive{suffix}"
    assert main(["replay", "convert", str(LOG), str(can_log)]) == 0
    # the CAN log replays with its own timing (a python-can CSV is told from a drive log by its header)
    capsys.readouterr()
    assert main(["replay", str(can_log), "--dry-run", "--end", "0.0095"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(load_source(LOG, end_s=0.0095).t_s)
    back = tmp_path / "back.csv.gz"
    assert main(["replay", "decode", str(can_log), "-o", str(back)]) == 0
    a, b = read_log(LOG), read_log(back)
    assert b.n_rows == a.n_rows
    codec = Codec()
    for msg, col, sig in (("STRUT_FL", "strut_force_fl_N", "STRUT_FORCE"), ("STRUT_RR", "az_unsprung_rr_mps2", "AZ_UNSPRUNG"),
                          ("IMU_MOTION", "ax_mps2", "AX"), ("STRUT_RL", "strut_disp_rl_m", "STRUT_DISP")):
        res = codec[msg].signals[codec[msg].index[sig]].scale
        err = np.abs(a.columns[col] - b.columns[col])
        assert np.nanmax(err) <= 0.5 * res + 1e-9, col
    # the 20 Hz messages come back as a multi-rate log: empty cells between samples, never zeros
    az = b.columns["az_mps2"]
    assert np.isnan(az).mean() > 0.9 and np.isfinite(az).sum() >= 190


def test_dry_run_prints_candump_lines_with_filters_window_and_loops(capsys):
    assert main(["replay", str(LOG), "--dry-run", "--channel", "vcan0", "--filter", "100:7FF", "--filter", "110:7FF",
                 "--start", "1.0", "--end", "1.0095", "--loop", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 * 2 * 10                      # two IDs, 10 ms window, two loops
    for ln in lines:
        ts, ch, frame = ln.split()
        assert ch == "vcan0" and frame.split("#")[0] in ("100", "110") and len(frame.split("#")[1]) == 16
        float(ts.strip("()"))
    assert main(["replay", str(LOG), "--dry-run", "--filter", "100~7F0", "--end", "0.0005"]) == 0
    ids = {ln.split()[2].split("#")[0] for ln in capsys.readouterr().out.splitlines()}
    assert ids and not ids & {"100", "101", "102", "103"}            # 0x10x rejected


def test_can_log_replays_with_its_own_timing_and_canplayer_assignments(tmp_path, capsys):
    p = tmp_path / "raw.log"
    p.write_text("(1000.000000) can1 123#0102030405060708\n"
                 "(1000.010000) can2 124#AA\n"
                 "(1000.020000) can1 12345678#DEADBEEF\n")
    # no assignment: every frame on its own log interface, timestamps as candump -L writes them
    assert main(["replay", str(p), "--dry-run"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "(0000001000.000000) can1 123#0102030405060708", "(0000001000.010000) can2 124#AA",
        "(0000001000.020000) can1 12345678#DEADBEEF"]
    # canplayer's write-if=log-if: can1's frames go to vcan0, and can2 (not assigned) is not sent
    for args in (["vcan0=can1"], ["--map", "vcan0=can1"]):
        assert main(["replay", str(p), "--dry-run", *args]) == 0
        cap = capsys.readouterr()
        assert cap.out.splitlines() == ["(0000001000.000000) vcan0 123#0102030405060708",
                                        "(0000001000.020000) vcan0 12345678#DEADBEEF"]
        assert "1 frame(s) on log interfaces without an assignment not sent" in cap.err
    # two assignments, one to stdout-named output; --channel sends everything to one channel
    assert main(["replay", str(p), "--dry-run", "vcan0=can1", "vcan1=can2"]) == 0
    assert [ln.split()[1] for ln in capsys.readouterr().out.splitlines()] == ["vcan0", "vcan1", "vcan0"]
    assert main(["replay", str(p), "--dry-run", "--channel", "vcan9"]) == 0
    assert {ln.split()[1] for ln in capsys.readouterr().out.splitlines()} == {"vcan9"}
    assert main(["replay", str(p), "--dry-run", "vcan0=can1", "vcan1=can1"]) == 2
    assert "assigned twice" in capsys.readouterr().err


def test_play_on_a_virtual_bus_sends_every_frame_in_order_never_early(tmp_path):
    ch = f"replay-test-{next(_chan)}"
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        rep = tmp_path / "rep.json"
        assert main(["replay", str(LOG), "--interface", "virtual", "--channel", ch, "--end", "0.5", "--speed", "5",
                     "--no-progress", "--report-json", str(rep)]) == 0
        got = []
        while (m := rx.recv(0)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
    finally:
        rx.shutdown()
    src = load_source(LOG, end_s=0.5)
    assert got == [(int(i), p) for i, p in zip(src.ids, src.payloads)]
    import json
    r = json.loads(rep.read_text())
    assert r["sent"] == len(got) and r["early_over_10us"] == 0 and r["dropped"] == 0


def test_record_captures_the_replayed_frames_in_candump_format(tmp_path):
    rec = tmp_path / "rec.log"
    ch = f"replay-test-{next(_chan)}"
    assert main(["replay", str(LOG), "--interface", "virtual", "--channel", ch, "--end", "0.2", "--speed", "2",
                 "--record", str(rec), "--no-progress"]) == 0
    lines = rec.read_text().splitlines()
    src = load_source(LOG, end_s=0.2)
    assert len(lines) == len(src.t_s)
    assert all(ln.startswith("(") and "#" in ln for ln in lines)


def test_drop_window_removes_one_id_midway(capsys):
    assert main(["replay", str(LOG), "--dry-run", "--end", "0.02", "--drop", "102@0.005-0.010"]) == 0
    ids = [ln.split()[2].split("#")[0] for ln in capsys.readouterr().out.splitlines()]
    assert ids.count("102") == 21 - 5 and ids.count("101") == 21


class _StallingBus(can.BusABC):
    def __init__(self, stall_at: int, stall_s: float):
        super().__init__(channel="stall")
        self.n = 0
        self.stall_at, self.stall_s = stall_at, stall_s

    def send(self, msg, timeout=None):
        self.n += 1
        if self.n == self.stall_at:
            time.sleep(self.stall_s)

    def _recv_internal(self, timeout):
        return None, False


@pytest.mark.parametrize("policy", ["catchup", "reanchor", "burst", "catchup-past-max-lag"])
def test_after_a_stall_each_policy_does_what_it_says_against_the_logs_own_timing(policy):
    """An 80 ms stall in a 1 kHz log.  catchup: the backlog goes out no closer than 100 us
    apart and the replay ends on the log's timing; reanchor: every later frame keeps the
    80 ms; burst: back on time, but the backlog went out back to back; a lag beyond
    max_lag_s re-anchors even with catchup."""
    t = np.arange(400) * 0.001                    # 1 kHz, 0.4 s
    bus = _StallingBus(stall_at=50, stall_s=0.08)
    pol = policy.split("-")[0]
    st = play(t, [0x100] * 400, [bytes(8)] * 400, bus, stall_policy=pol, stall_s=0.01,
              max_lag_s=0.05 if policy.endswith("max-lag") else 1.0)
    bus.shutdown()
    r = st.report()
    # the bus's 80 ms is one stall; a shared CI machine can add a descheduling of its own
    # past the 10 ms stall threshold, so more than one is allowed, never none
    assert st.sent == 400 and st.stalls >= 1 and st.early == 0, r
    # "back on the log's timing": the median over the last 100 frames, not the last frame alone,
    # which one late wake-up on a shared VM puts 2.6 ms behind (a CI run did)
    tail_behind_us = float(np.median(st.behind_log_us[300:400]))
    if policy == "catchup":
        assert st.reanchors == 0 and st.min_gap_us >= 95.0, r           # a bounded burst
        assert tail_behind_us < 1000 and r["frames_over_1ms_behind_log"] < 150, r
    elif policy == "burst":
        assert st.reanchors == 0 and st.min_gap_us < 50.0, r            # back to back
        assert tail_behind_us < 1000, r
    else:                                          # reanchor (every stall), and catchup past its max lag
        assert st.reanchors == (st.stalls if pol == "reanchor" else 1) and r["behind_log_last_us"] > 70_000, r
        assert np.median(st.lateness_us[60:st.sent]) < 5000            # on time on the moved schedule


def test_the_report_gives_the_first_frames_own_delay_which_a_recording_measured_from_it_carries():
    """A recording has no schedule origin, only the first frame's arrival: the replay
    reports how late that frame went out against the log (the conformance test's bound),
    also when the schedule re-anchored on it and its lateness against that reads 0."""
    t = np.arange(20) * 0.001
    first = [True]

    def deschedule_first():                         # called before the first frame is due: 30 ms lost
        if first[0]:
            first[0] = False
            time.sleep(0.03)
        return False

    bus = _StallingBus(stall_at=0, stall_s=0.0)
    late = play(t, [0x100] * 20, [bytes(8)] * 20, bus, stall_policy="reanchor", stall_s=0.01,
                stop=deschedule_first).report()
    on_time = play(t, [0x100] * 20, [bytes(8)] * 20, bus, stall_policy="reanchor", stall_s=0.01).report()
    bus.shutdown()
    assert late["behind_log_first_us"] > 29_000 and late["reanchors"] >= 1, late
    assert late["behind_log_first_us"] <= late["behind_log_last_us"] + 1000, late    # re-anchored on the first
    assert on_time["behind_log_first_us"] < 20_000, on_time       # apart from the 30 ms case, with room for a busy machine


class _Mirror(can.BusABC):
    """A recording socket: every frame the player sends lands in its queue; the deepest the
    queue got between drains is what a kernel receive buffer would have had to hold."""

    def __init__(self):
        super().__init__(channel="mirror")
        self.q: list = []
        self.deepest = 0

    def send(self, msg, timeout=None):
        raise AssertionError("the recorder never sends")

    def _recv_internal(self, timeout):
        return (self.q.pop(0), False) if self.q else (None, False)


def test_a_catch_up_burst_is_recorded_as_it_goes_not_after_it():
    """An 80 ms stall in a 1 kHz log leaves 80 frames to send back to back, with no time
    between them: the recording socket is drained every 32nd of them, so it never has to
    hold the whole backlog (a SocketCAN socket that cannot drops frames, and the recording
    shows counter gaps the controller never made)."""
    rec = _Mirror()

    class _Sender(_StallingBus):
        def send(self, msg, timeout=None):
            super().send(msg, timeout)
            rec.q.append(msg)
            rec.deepest = max(rec.deepest, len(rec.q))

    t = np.arange(400) * 0.001
    bus = _Sender(stall_at=50, stall_s=0.08)
    got = []

    class _W:
        def on_message_received(self, m):
            got.append(m)

    st = play(t, [0x100] * 400, [bytes(8)] * 400, bus, stall_policy="catchup", stall_s=0.01,
              record_bus=rec, record_writer=_W())
    bus.shutdown()
    rec.shutdown()
    assert st.stalls >= 1 and st.sent == 400 and st.recorded == 400 and len(got) == 400
    assert rec.deepest <= 33, rec.deepest            # 80 without the drain inside the burst


@pytest.mark.parametrize("content, match", [
    ("(1000.0) can0 123#00\n(1000.1) can0 12G#00\n", "bad.log:2: not a candump -L line"),
    ("(1000.0) can0 123#0\n", "bad.log:1: data '0' is not whole hex bytes"),
    ("", "empty file"),
])
def test_bad_can_log_is_a_clear_error(tmp_path, capsys, content, match):
    p = tmp_path / "bad.log"
    p.write_text(content)
    assert main(["replay", str(p), "--dry-run"]) == 2
    assert match in capsys.readouterr().err


def test_bad_options_are_clear_errors(capsys):
    assert main(["replay", str(LOG), "--filter", "xyz", "--dry-run"]) == 2
    assert "expected hex id:mask" in capsys.readouterr().err
    assert main(["replay", "nope.csv.gz", "--dry-run"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["replay", str(LOG), "--speed", "0", "--dry-run"]) == 2
    assert main(["replay", str(LOG), "--record-rcvbuf", "-5", "--dry-run"]) == 2
    assert "--record-rcvbuf -5: bytes in [4096, 2^30]" in capsys.readouterr().err
    assert parse_filter("7E0~7F0") == (0x7E0, 0x7F0, True)


def test_unknown_ids_and_bad_crcs_in_a_can_log_are_counted_not_decoded(tmp_path, capsys):
    codec = Codec()
    good = codec["IMU_MOTION"].encode([0.5, -0.25, 0.0], counter=0).hex().upper()
    bad = bytearray(codec["IMU_MOTION"].encode([0.5, -0.25, 0.0], counter=1))
    bad[-1] ^= 1
    p = tmp_path / "mixed.log"
    p.write_text(f"(1.000) vcan0 110#{good}\n(1.001) vcan0 7AB#0011\n(1.002) vcan0 110#{bad.hex().upper()}\n")
    out = tmp_path / "d.csv"
    assert main(["replay", "decode", str(p), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "unknown_id 1" in err and "bad_crc 1" in err and "0x7AB x1" in err
    d = read_log(out, required=("t_s",))
    assert d.columns["ax_mps2"][0] == 0.5 and np.isnan(d.columns["ax_mps2"][2])


def test_out_of_range_log_values_are_clamped_and_reported(tmp_path, capsys):
    from rt.logio import write_log
    src = read_log(LOG)
    cols = {k: v[:200].copy() for k, v in src.columns.items()}
    cols["ax_mps2"][10] = 99.0                      # beyond AX's +-32.767 m/s^2
    p = write_log(tmp_path / "oor.csv.gz", cols, src.sidecar)
    assert main(["replay", str(p), "--dry-run"]) == 0
    assert "IMU_MOTION.AX: 1 value(s) outside the DBC range, clamped" in capsys.readouterr().err


def test_a_full_disk_for_record_is_reported_and_the_replay_goes_on():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "rt", "replay", str(DATA / "lap_30s.csv.gz"), "--interface", "virtual",
                        "--channel", "full-disk", "--end", "0.5", "--record", "/dev/full", "--no-progress"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "--record /dev/full: OSError: [Errno 28] No space left on device" in r.stderr
    assert "dropped 0" in r.stderr and "record_lost" in r.stderr
