"""rt replay against logs from real tools (tests/data/replay_samples/PROVENANCE.md), issue 14.

For every sample and every frame kind in it:
* ``read_messages`` gives what python-can's own ``LogReader`` gives;
* ``rt replay --dry-run`` prints candump ``-L`` lines that can-utils' own parser (``log2asc``,
  the same ``parse_canframe`` as ``canplayer``) reads as the same frames;
* play onto a bus -> ``--record`` -> ``convert`` to every format that can hold the kinds ->
  read back with python-can: equal to python-can's reading of the original (IDs, flags,
  data, channel; times to 1 us on the file legs, to the replay's timing on the live one).

The VM half (canplayer and rt replay side by side on vcan0) is tests/hil/test_hil_canutils.py.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import can
import pytest

from rt.cli import main
from rt.tools.replay.frames import log_if, read_messages, wire, wire_diff, write_messages

SAMPLES = Path(__file__).resolve().parent / "data" / "replay_samples"
LOGS = sorted(p for p in SAMPLES.iterdir() if p.name != "PROVENANCE.md")


def _ref(p: Path) -> list[can.Message]:
    return list(can.LogReader(str(p)))


def _keys(msgs, origin: float = 0.0, numbered: bool = False) -> list[tuple]:
    return [wire(m, "can0", origin, numbered) for m in msgs]


def _vs_ref(ref: can.Message, ours: can.Message, path: Path, origin=(0.0, 0.0)) -> tuple[tuple, tuple]:
    """The keys to compare with python-can's reading ``ref``: python-can's candump reader
    keeps no error class, data or channel of an error frame (ours does, test_replay_frames.py),
    so of those only time and kind can agree."""
    ka, kb = wire(ref, "can0", origin[0]), wire(ours, "can0", origin[1])
    if ka[2] == "error" and path.suffix == ".log":
        return (ka[0], ka[2]), (kb[0], kb[2])
    return ka, kb


def test_the_samples_cover_every_kind_and_format():
    kinds = {k[2] for p in LOGS for k in _keys(_ref(p))}
    suffixes = {"".join(p.suffixes[-2:]) if p.name.endswith(".gz") else p.suffix for p in LOGS}
    assert kinds == {"data", "fd", "remote", "error"}, kinds
    assert {".asc", ".blf", ".trc", ".log", ".asc.gz"} <= suffixes, suffixes
    assert len(LOGS) >= 25


@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_read_messages_equals_python_cans_reading(path):
    ours, notes = read_messages(path)
    theirs = _ref(path)
    assert notes == [] and len(ours) == len(theirs) > 0
    for a, b in zip(theirs, ours):
        ka, kb = _vs_ref(a, b, path)
        assert ka == kb and a.is_fd == b.is_fd, (a, b)
        assert a.dlc == b.dlc or a.is_error_frame, (a, b)


def test_wire_tells_apart_what_a_frame_is():
    """The comparison itself must be able to fail: each field that matters changes the key."""
    def msg(**kw):
        return can.Message(**{"timestamp": 1.0, "arbitration_id": 0x123, "is_extended_id": False,
                              "data": b"\x01\x02", "channel": "can0", **kw})
    base = msg()
    fd = msg(is_fd=True, bitrate_switch=True)
    variants = {"time": msg(timestamp=1.000002), "channel": msg(channel="can1"), "ID": msg(arbitration_id=0x124),
                "extended": msg(is_extended_id=True), "data": msg(data=b"\x01\x03"), "kind": fd}
    for field, m in variants.items():
        assert wire_diff(wire(base), wire(m)) == [field], field
    assert wire_diff(wire(fd), wire(msg(is_fd=True))) == ["BRS"]
    assert wire_diff(wire(msg(is_remote_frame=True, dlc=4, data=None)),
                     wire(msg(is_remote_frame=True, dlc=5, data=None))) == ["DLC"]


def _dry_run(path: Path, capsys) -> str:
    assert main(["replay", str(path), "--dry-run", "--no-progress"]) == 0
    return capsys.readouterr().out


@pytest.mark.skipif(shutil.which("log2asc") is None,
                    reason="can-utils not installed (.ci/run installs it: apt-get install can-utils)")
@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_dry_run_output_is_read_by_can_utils_parser_as_the_same_frames(path, tmp_path, capsys):
    """log2asc reads each line with can-utils' parse_canframe (canplayer's); its ASC holds the
    frames as can-utils understood them; python-can reads that ASC back."""
    out = _dry_run(path, capsys)
    lines = out.splitlines()
    (tmp_path / "dry.log").write_text(out)
    ifs = sorted({ln.split()[1] for ln in lines})
    r = subprocess.run(["log2asc", "-I", str(tmp_path / "dry.log"), "-O", str(tmp_path / "cu.asc"), *ifs],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cu = _ref(tmp_path / "cu.asc")
    orig = _ref(path)
    assert len(cu) == len(orig) == len(lines), (len(cu), len(orig), len(lines))
    for a, b, ln in zip(orig, cu, lines):
        ka, kb = wire(a, "can0"), wire(b, "can0")
        # log2asc numbers the interfaces in the order given (ASC channel 1 = ifs[0]); its ASC has no
        # error class and keeps times from its own start: compare the rest
        assert ka[2] == kb[2], (ln, a, b)
        if ka[2] != "error":
            assert ka[3:] == kb[3:], (ln, a, b)
        assert ifs[kb[1] and int(kb[1][3:])] == ln.split()[1]


def _carried(fmt: str, msgs) -> bool:
    """Whether python-can's writer of ``fmt`` can hold every kind in ``msgs`` (convert refuses
    the others, tested in test_replay_frames.py)."""
    kinds = {wire(m)[2] for m in msgs}
    if fmt == ".trc":
        return kinds <= {"data"}
    if fmt == ".csv":
        return "fd" not in kinds and len({log_if(m.channel, "can0") for m in msgs}) == 1
    if fmt == ".asc":
        return "error" not in kinds
    if fmt == ".mf4":                                # MF4's bus channel is a uint8
        from can.util import channel2int
        return all((channel2int(log_if(m.channel, "can0")) or 0) < 256 for m in msgs)
    return True


@pytest.mark.parametrize("path", LOGS, ids=lambda p: p.name)
def test_play_record_convert_read_back_equals_python_cans_reading(path, tmp_path, capsys):
    orig = _ref(path)
    span = orig[-1].timestamp - orig[0].timestamp
    speed = max(1.0, span / 0.5)                    # each sample plays in about half a second
    rec, rep = tmp_path / "rec.log", tmp_path / "report.json"
    rc = main(["replay", str(path), "--fd", "--error-frames", "--record", str(rec), "--speed", f"{speed:g}",
               "--no-progress", "--report-json", str(rep)])
    err = capsys.readouterr().err
    assert rc == 0 and "not_sent" not in err, err
    got, _ = read_messages(rec)
    assert len(got) == len(orig), (len(got), len(orig), err)
    # the live leg: same frames on the same interfaces, in order, on the replay's timing.  The
    # record has no schedule origin, so times are taken from the first frame's arrival: a frame
    # sent on time looks early against it by as much as the first one was late (a CI machine
    # descheduled the first send 1.5 ms), which the replay reports
    first_late = json.loads(rep.read_text())["behind_log_first_us"] * 1e-6
    for a, b in zip(orig, got):
        ka, kb = _vs_ref(a, b, path)
        assert ka[1:] == kb[1:], (a, b)
        lag = (b.timestamp - got[0].timestamp) - (a.timestamp - orig[0].timestamp) / speed
        assert -0.001 - first_late < lag < 0.25, (lag, first_late, a, b)
    # the file legs: every format that holds these kinds, read back to 1 us equal to the record
    for fmt in (".log", ".log.gz", ".asc", ".blf", ".mf4", ".trc", ".csv"):
        if not _carried(fmt.removesuffix(".gz"), got):
            continue
        dst = tmp_path / f"conv{fmt}"
        assert main(["replay", "convert", str(rec), str(dst)]) == 0, capsys.readouterr().err
        capsys.readouterr()
        back = _ref(dst)
        assert len(back) == len(got), fmt
        numbered = fmt in (".asc", ".blf", ".mf4", ".trc")
        shift = 1 if fmt == ".trc" else 0
        o_a = got[0].timestamp if fmt == ".asc" else 0.0
        o_b = back[0].timestamp if fmt == ".asc" else 0.0
        for a, b in zip(got, back):
            ka = wire(a, "can0", o_a, numbered, shift)
            kb = wire(b, "can0", o_b, numbered)
            if ka[2] == "error" and ".log" in fmt:   # python-can's candump reader: see _vs_ref
                ka, kb = (ka[0], ka[2]), (kb[0], kb[2])
            if fmt == ".csv":                        # CSV holds no channel: one-channel logs only
                ka, kb = ka[:1] + ka[2:], kb[:1] + kb[2:]
            assert ka == kb, (fmt, a, b)


@pytest.mark.parametrize("fmt", [".log", ".asc", ".blf", ".trc", ".csv", ".mf4"])
def test_logs_written_by_python_cans_writers_read_as_written(fmt, tmp_path):
    """python-can's own writers (the logs a python-can user has): what we read is what was written."""
    src = [m for m in _ref(SAMPLES / "test_CanMessage_V2_1.trc")]
    p = tmp_path / f"pc{fmt}"
    with can.Logger(str(p)) as w:
        for m in src:
            if fmt != ".trc" or not m.is_remote_frame:
                w.on_message_received(m)
    ours, _ = read_messages(p)
    theirs = _ref(p)
    assert len(ours) == len(theirs) >= 10 and _keys(ours) == _keys(theirs)


def test_written_candump_logs_are_byte_for_byte_what_can_utils_asc2log_wrote(tmp_path):
    """A candump -L log written by can-utils (asc2log) comes out of convert unchanged but for
    the direction marks that asc2log appends and candump -L does not print."""
    for p in sorted(SAMPLES.glob("asc2log_*.log")):
        dst = tmp_path / p.name
        assert main(["replay", "convert", str(p), str(dst)]) == 0
        want = [" ".join(ln.split()[:3]) for ln in p.read_text().splitlines()]
        assert dst.read_text().splitlines() == want, p.name


def test_asc2log_samples_exist():
    assert len(list(SAMPLES.glob("asc2log_*.log"))) >= 5
    write_messages  # noqa: B018 - imported for the python-can-writer test's symmetry
