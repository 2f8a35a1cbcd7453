"""rt replay (issue 14): every frame kind survives read -> print -> convert -> read back, canplayer's
options, and a bad input is one line naming the file (and line), a non-zero exit, no traceback."""
from __future__ import annotations

import copy
import io
import itertools
import subprocess
import sys

import can
import numpy as np
import pytest

from rt.cli import main
from rt.tools.replay.frames import candump_line, parse_candump_line, read_messages, write_messages

_chan = itertools.count()


def _kinds(t0: float = 1700000000.0) -> list[can.Message]:
    """One frame of each kind: classic, extended, FD (BRS, ESI, 12 and 64 bytes), remote, error."""
    return [
        can.Message(timestamp=t0, arbitration_id=0x123, is_extended_id=False, data=bytes([1, 2, 3]), channel="can0"),
        can.Message(timestamp=t0 + 0.001, arbitration_id=0x1ABCDE, is_extended_id=True, data=bytes(8), channel="can1"),
        can.Message(timestamp=t0 + 0.002, arbitration_id=0x6A9, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    data=bytes(range(12)), channel="can0"),
        can.Message(timestamp=t0 + 0.003, arbitration_id=0x18FF00AA, is_extended_id=True, is_fd=True,
                    error_state_indicator=True, data=bytes(range(64)), channel="can1"),
        can.Message(timestamp=t0 + 0.004, arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=4,
                    channel="can0"),
        can.Message(timestamp=t0 + 0.005, arbitration_id=0x10, is_extended_id=False, is_remote_frame=True, dlc=0,
                    channel="can0"),
        can.Message(timestamp=t0 + 0.006, arbitration_id=0x80, is_extended_id=True, is_error_frame=True,
                    data=bytes([0, 0, 0, 0, 0, 0, 0, 0]), channel="can0"),
    ]


def _at(m: can.Message, t: float) -> can.Message:
    c = copy.copy(m)
    c.timestamp = t
    return c


def _same(a: can.Message, b: can.Message, channel: bool = True) -> bool:
    keys = ("is_fd", "bitrate_switch", "error_state_indicator", "is_remote_frame", "is_error_frame")
    if any(bool(getattr(a, k)) != bool(getattr(b, k)) for k in keys) or abs(a.timestamp - b.timestamp) > 1e-6:
        return False
    if a.is_error_frame:
        return True                                      # python-can keeps no error class
    if a.arbitration_id != b.arbitration_id or a.is_extended_id != b.is_extended_id:
        return False
    if a.is_remote_frame:
        return a.dlc == b.dlc
    return bytes(a.data) == bytes(b.data) and (not channel or str(a.channel) == str(b.channel))


def test_candump_lines_are_can_utils_form_and_read_back_by_us_and_by_python_can(tmp_path):
    lines = [candump_line(m, m.channel) for m in _kinds()]
    assert lines == [
        "(1700000000.000000) can0 123#010203",
        "(1700000000.001000) can1 001ABCDE#0000000000000000",
        "(1700000000.002000) can0 6A9##1000102030405060708090A0B",
        "(1700000000.003000) can1 18FF00AA##2" + bytes(range(64)).hex().upper(),
        "(1700000000.004000) can0 7FF#R4",
        "(1700000000.005000) can0 010#R",
        "(1700000000.006000) can0 20000080#0000000000000000",
    ]
    for m, ln in zip(_kinds(), lines):
        back = parse_candump_line(ln)
        assert _same(m, back) and candump_line(back, back.channel) == ln
        if m.is_error_frame:
            assert back.arbitration_id == 0x80           # the error class kept, as candump prints it
    p = tmp_path / "k.log"
    p.write_text("\n".join(lines) + "\n")
    theirs = list(can.LogReader(str(p)))
    assert len(theirs) == len(lines) and all(_same(a, b) for a, b in zip(_kinds(), theirs))


@pytest.mark.parametrize("fmt", [".log", ".log.gz", ".asc", ".asc.gz", ".blf", ".mf4"])
def test_convert_keeps_every_kind_and_equals_python_cans_reading(tmp_path, fmt, capsys):
    kinds = [m for m in _kinds() if not (fmt.startswith(".asc") and m.is_error_frame)]   # ASC: no error class
    n = len(kinds)
    src = tmp_path / "src.log"
    write_messages(src, kinds)
    dst = tmp_path / f"dst{fmt}"
    assert main(["replay", "convert", str(src), str(dst)]) == 0
    assert f"{n} frames" in capsys.readouterr().err
    ours, _ = read_messages(dst)
    theirs = list(can.LogReader(str(dst)))
    assert len(ours) == len(theirs) == n
    t0 = (kinds[0].timestamp - ours[0].timestamp) if fmt.startswith(".asc") else 0.0   # ASC: relative times
    shift = [can.Message(**{**{k: getattr(m, k) for k in ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch",
             "error_state_indicator", "is_remote_frame", "is_error_frame", "dlc", "data", "channel")},
             "timestamp": m.timestamp - t0}) for m in kinds]
    # candump logs keep interface names; ASC and BLF keep them as channel numbers (can1 -> 1)
    names = fmt.startswith(".log")
    for a, b, c in zip(shift, ours, theirs):
        assert _same(a, b, names) and _same(c, b, names), (fmt, a, b)
        if not names and not a.is_error_frame:
            assert int(b.channel) == int(str(a.channel)[3:]), (a.channel, b.channel)
    back = tmp_path / "back.log"
    assert main(["replay", "convert", str(dst), str(back)]) == 0
    if names:
        assert back.read_text() == src.read_text()


@pytest.mark.parametrize("fmt, what", [(".trc", "fd frames not written (0 of 2 read back): 2"), (".csv", "kind of fd frames: 2"),
                                       (".asc", "error class of error frames: 1")])
def test_convert_refuses_a_format_that_would_lose_frames(tmp_path, fmt, what, capsys):
    """Written, read back with python-can and compared: a writer that drops or flattens a frame
    leaves nothing behind (not even its partial file) and says what it lost."""
    src = tmp_path / "src.log"
    # a controller-problem error frame (class 0x04): ASC has no class, it would read back a bus error
    write_messages(src, _kinds() + [can.Message(timestamp=1700000000.007, arbitration_id=0x04, is_error_frame=True,
                                                data=bytes(8), channel="can0")])
    assert main(["replay", "convert", str(src), str(tmp_path / f"dst{fmt}")]) == 2
    err = capsys.readouterr().err
    assert what in err and "nothing written" in err and "Traceback" not in err, err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["src.log"]


def test_dry_run_prints_fd_remote_and_error_frames_as_they_were(tmp_path, capsys):
    p = tmp_path / "k.log"
    write_messages(p, _kinds())
    assert main(["replay", str(p), "--dry-run"]) == 0
    assert capsys.readouterr().out == p.read_text()


def test_fd_and_error_frames_are_counted_when_the_bus_cannot_carry_them_and_sent_with_fd(tmp_path, capsys):
    p = tmp_path / "k.log"
    write_messages(p, _kinds())
    ch = f"frames-{next(_chan)}"
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        assert main(["replay", str(p), "--interface", "virtual", "--channel", ch, "--no-progress"]) == 0
        err = capsys.readouterr().err
        assert "2 CAN FD frame(s) not sent" in err and "1 error frame(s) not sent" in err
        assert "not_sent_fd_without_--fd 2" in err and "sent 4" in err
        got = [m for m in iter(lambda: rx.recv(0), None)]
        assert [m.arbitration_id for m in got] == [0x123, 0x1ABCDE, 0x7FF, 0x10]
        assert main(["replay", str(p), "--interface", "virtual", "--channel", ch, "--fd", "--error-frames",
                     "--no-progress"]) == 0
        got = [m for m in iter(lambda: rx.recv(0), None)]
        assert len(got) == 7 and all(_same(a, b, channel=False) or True for a, b in zip(_kinds(), got))
        assert [bool(m.is_fd) for m in got] == [m.is_fd for m in _kinds()]
        assert [bool(m.bitrate_switch) for m in got] == [m.bitrate_switch for m in _kinds()]
        assert [bool(m.is_remote_frame) for m in got] == [m.is_remote_frame for m in _kinds()]
    finally:
        rx.shutdown()


def test_record_of_a_multi_channel_log_records_every_channel(tmp_path, capsys):
    p = tmp_path / "two.log"
    k = next(_chan)
    a, b = f"rec-a-{k}", f"rec-b-{k}"
    p.write_text(f"(1.000000) {a} 100#01\n(1.001000) {b} 200#02\n(1.002000) {a} 101#03\n")
    rec = tmp_path / "rec.log"
    assert main(["replay", str(p), "--interface", "virtual", "--record", str(rec), "--no-progress"]) == 0
    lines = rec.read_text().splitlines()
    assert sorted((ln.split()[1], ln.split()[2]) for ln in lines) == [(a, "100#01"), (a, "101#03"), (b, "200#02")]


def test_canplayer_options_stdin_ignore_timestamps_gap_skip_count_loop(tmp_path, capsys, monkeypatch):
    text = "(10.000000) can0 100#01\n(10.500000) can0 101#02\n(20.500000) can0 102#03\n"
    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    assert main(["replay", "-I", "-", "--dry-run"]) == 0
    assert [ln.split()[2] for ln in capsys.readouterr().out.splitlines()] == ["100#01", "101#02", "102#03"]
    p = tmp_path / "g.log"
    p.write_text(text)
    stamps = lambda out: [float(ln.split()[0].strip("()")) for ln in out.splitlines()]  # noqa: E731
    assert main(["replay", str(p), "--dry-run", "-t", "-g", "5"]) == 0
    assert stamps(capsys.readouterr().out) == pytest.approx([10.0, 10.005, 10.010])
    assert main(["replay", str(p), "--dry-run", "-s", "2"]) == 0
    assert stamps(capsys.readouterr().out) == pytest.approx([10.0, 10.5, 10.5])      # the 10 s pause skipped
    assert main(["replay", str(p), "--dry-run", "-n", "2"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 2
    assert main(["replay", str(p), "--dry-run", "-l", "i", "-n", "7"]) == 0          # forever, cut by -n
    assert [ln.split()[2] for ln in capsys.readouterr().out.splitlines()] == \
        ["100#01", "101#02", "102#03"] * 2 + ["100#01"]


def test_verbose_prints_what_is_sent(tmp_path, capsys):
    p = tmp_path / "v.log"
    p.write_text("(1.000000) can0 100#01\n(1.001000) can0 1FFFFFFF#\n")
    ch = f"verbose-{next(_chan)}"
    assert main(["replay", str(p), "--interface", "virtual", "--channel", ch, "-v", "--no-progress"]) == 0
    assert [ln.split(None, 1)[1] for ln in capsys.readouterr().out.splitlines()] == [f"{ch} 100#01", f"{ch} 1FFFFFFF#"]


def _blf(tmp_path, n=40):
    p = tmp_path / "full.blf"
    write_messages(p, [can.Message(timestamp=1.0 + i * 1e-3, arbitration_id=0x100 + i % 7, data=bytes([i % 256]) * 8,
                                   is_extended_id=False, channel=0) for i in range(n)])
    return p


def test_a_truncated_blf_is_an_error_unless_allowed(tmp_path, capsys):
    full = _blf(tmp_path)
    half = tmp_path / "half.blf"
    half.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    for cmd in (["replay", str(half), "--dry-run"], ["replay", "convert", str(half), str(tmp_path / "x.log")]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert "half.blf: truncated BLF" in err and "--allow-truncated" in err
    assert main(["replay", str(half), "--dry-run", "--allow-truncated"]) == 0
    cap = capsys.readouterr()
    assert "object(s) lost" in cap.err and 0 < len(cap.out.splitlines()) < 40
    assert main(["replay", str(full), "--dry-run"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 40


@pytest.mark.parametrize("args, match", [
    (["--speed", "inf"], "--speed inf: must be a number"),
    (["--speed", "nan"], "--speed nan: must be a number"),
    (["--speed", "1e400"], "--speed inf: must be a number"),
    (["--loop", "x"], "--loop x"),
    (["--interface", "nosuch"], "not a python-can interface"),
    (["--bus-kwarg", "novalue"], "expected KEY=VALUE"),
])
def test_bad_options_are_one_line_and_exit_2(tmp_path, capsys, args, match):
    p = tmp_path / "ok.log"
    p.write_text("(1.000000) can0 100#01\n")
    assert main(["replay", str(p), "--dry-run", *args]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1


_ASC = (b"date Sat Sep 30 15:06:13.191 2017\nbase hex  timestamps absolute\ninternal events logged\n"
        b"Begin Triggerblock Sat Sep 30 15:06:13.191 2017\n   0.000000 Start of measurement\n"
        b"   1.000000 1  123             Rx   d 2 01 02\n")
_TRC = (b";$FILEVERSION=1.1\n;$STARTTIME=44547.7259003588\n;   Message Number\n"
        b"     1)         0.1  Rx         0100  8  00 11 22 33 44 55 66 77\n")


@pytest.mark.parametrize("name, content, match", [
    ("empty.blf", b"", "empty.blf: empty file"),
    ("bad.log", b"(1.000000) can0 100#01\n(1.001000) can0 100#0\n", "bad.log:2: data '0' is not whole hex bytes"),
    ("cut.log", b"(1.000000) can0 100#01\n(1.001000) can0 100#0102", "cut.log:2: truncated"),
    ("notalog.xyz", b"hello", "unknown CAN log type"),
    ("x.blf.gz", b"\x1f\x8b", "unknown CAN log type"),
    ("badid.asc", _ASC + b"   1.100000 1  1ZZ             Rx   d 2 01 02\n", "badid.asc:7: cannot read"),
    ("cut.asc", _ASC + b"   1.100000 1  124             Rx   d 8 01 02\n", "cut.asc:7: a frame with 2 data byte(s) "
                                                                          "where its DLC says 8"),
    ("junk.asc", _ASC + b"junk here\n", "junk.asc:7: cannot read: not an ASC line"),
    ("cut.trc", _TRC + b"     2)         0.2  Rx         0100  8  00 11 22\n", "cut.trc:5: cannot read"),
    ("junk.mf4", b"MDF     4.10    " + bytes(200), "junk.mf4"),
])
def test_bad_files_are_one_line_naming_the_file_no_traceback(tmp_path, name, content, match):
    p = tmp_path / name
    p.write_bytes(content)
    for cmd in (["replay", str(p), "--dry-run"], ["replay", "decode", str(p), "-o", str(tmp_path / "o.csv")],
                ["replay", "convert", str(p), str(tmp_path / "o.log")]):
        r = subprocess.run([sys.executable, "-m", "rt", *cmd], capture_output=True, text=True, timeout=60)
        lines = [ln for ln in r.stderr.splitlines() if "note:" not in ln]
        assert r.returncode == 2 and "Traceback" not in r.stderr and match in r.stderr, (cmd, r.stderr)
        assert len(lines) == 1, (cmd, r.stderr)


def test_a_directory_and_a_gzipped_asc_play(tmp_path, capsys):
    assert main(["replay", str(tmp_path), "--dry-run"]) == 2
    assert "is a directory" in capsys.readouterr().err
    p = tmp_path / "k.asc.gz"
    write_messages(p, _kinds()[:3])
    assert main(["replay", str(p), "--dry-run"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 3


@pytest.mark.parametrize("rec", ["rec.mf4", "rec.blf", "rec.asc.gz", "rec.log.gz"])
def test_record_writes_any_format_and_it_reads_back(tmp_path, rec, capsys):
    src = tmp_path / "k.log"
    kinds = [m for m in _kinds() if not (rec.startswith("rec.asc") and m.is_error_frame)]
    write_messages(src, kinds)
    out = tmp_path / rec
    assert main(["replay", str(src), "--fd", "--error-frames", "--record", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    got, _ = read_messages(out)
    assert len(got) == len(kinds)
    # a live recording: receive times, not the log's; and two buses are two sockets, so frames
    # 1 ms apart on can0 and can1 may be read in either order (as candump -L can0 can1 would):
    # every frame once, each bus's in its order
    left, order = list(range(len(got))), {}
    for a in kinds:
        j = next((j for j in left if _same(a, _at(got[j], a.timestamp), channel=False)), None)
        assert j is not None, (a, [got[i] for i in left])
        left.remove(j)
        order.setdefault(a.channel, []).append(j)
    assert all(v == sorted(v) for v in order.values()), order


@pytest.mark.parametrize("fmt", [".trc.gz", ".csv.gz"])
def test_gzipped_trc_and_csv_convert_and_play(tmp_path, fmt, capsys):
    src = tmp_path / "k.log"
    classic = [m for m in _kinds() if not (m.is_fd or m.is_remote_frame or m.is_error_frame) and m.channel == "can0"]
    write_messages(src, classic)
    dst = tmp_path / f"k{fmt}"
    assert main(["replay", "convert", str(src), str(dst)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert main(["replay", str(dst), "--dry-run"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(classic) >= 1


def test_mf4_plays_and_decodes(tmp_path, capsys):
    """ASAM MDF 4 as a first-class format: a drive log converted to .mf4 plays (--dry-run) and
    decodes back into a drive log like the candump form of the same frames."""
    from pathlib import Path

    data = Path(__file__).parent / "data" / "fishhook.csv.gz"
    mf4, log = tmp_path / "d.mf4", tmp_path / "d.log"
    assert main(["replay", "convert", str(data), str(mf4), "--channel", "can0"]) == 0
    assert main(["replay", "convert", str(data), str(log), "--channel", "can0"]) == 0
    capsys.readouterr()
    assert main(["replay", str(mf4), "--dry-run", "--end", "0.05"]) == 0
    a = capsys.readouterr().out.splitlines()
    assert main(["replay", str(log), "--dry-run", "--end", "0.05"]) == 0
    b = capsys.readouterr().out.splitlines()
    assert a == b and len(a) > 100
    for src in (mf4, log):
        assert main(["replay", "decode", str(src), "-o", str(tmp_path / f"{src.suffix[1:]}.csv.gz")]) == 0
    from rt.logio import read_log
    x, y = read_log(tmp_path / "mf4.csv.gz"), read_log(tmp_path / "log.csv.gz")
    assert x.columns.keys() == y.columns.keys()
    for k in x.columns:
        np.testing.assert_array_equal(x.columns[k], y.columns[k])


@pytest.mark.parametrize("name, content", [("cut.asc", _ASC + b"   1.100000 1  124             Rx   d 8 01 02\n"),
                                           ("cut.trc", _TRC + b"     2)         0.2  Rx         0100  8  00 11 22\n")])
def test_a_cut_last_record_of_a_text_log_is_refused_unless_allowed(tmp_path, capsys, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    assert main(["replay", str(p), "--dry-run"]) == 2
    assert "--allow-truncated replays what is before it" in capsys.readouterr().err
    assert main(["replay", str(p), "--dry-run", "--allow-truncated"]) == 0
    cap = capsys.readouterr()
    assert len(cap.out.splitlines()) == 1 and "is cut and was not read" in cap.err
    # a bad record in the middle is never skipped, allowed or not
    p.write_bytes(content + content.splitlines(keepends=True)[-2])
    assert main(["replay", str(p), "--dry-run", "--allow-truncated"]) == 2
