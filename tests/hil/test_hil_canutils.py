"""can-utils and rt replay side by side on real SocketCAN (issue 14), in the VM.

Given every sample log of tests/data/replay_samples (PROVENANCE.md) printed by
``rt replay --dry-run``, then can-utils' own ``canplayer`` accepts every line unchanged (it
prints back the same frames through its ``stdout=`` hook), and ``canplayer`` and
``rt replay`` put the same frames, kind for kind (classic, FD with BRS/ESI, remote, error),
on vcan0 (in CAN FD mode, MTU 72, for this module), as can-utils' ``candump -L`` sees them.

Needs can-utils (Debian package, .ci/run installs it) and SocketCAN: collected only in the VM.
"""
from __future__ import annotations

import pathlib
import shutil
import signal
import subprocess
import time

import pytest

from rt.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
SAMPLES = sorted(p for p in (ROOT / "tests" / "data" / "replay_samples").iterdir() if p.name != "PROVENANCE.md")
IF = "vcan0"

pytestmark = pytest.mark.skipif(shutil.which("canplayer") is None,
                                reason="can-utils not installed (apt-get install can-utils; .ci/run does)")


def _mtu(n: int) -> None:
    for cmd in (["down"], ["mtu", str(n)], ["up"]):
        subprocess.run(["ip", "link", "set", IF, *cmd], check=True)


@pytest.fixture(scope="module")
def fd_vcan():
    """vcan0 (tools/hil/run_vm.sh made it) switched to CAN FD for this module, then back."""
    _mtu(72)
    # candump under emulation falls behind for a moment now and then: a receive buffer that
    # holds a whole sample's frames, so that a slow observer drops nothing
    subprocess.run(["sysctl", "-q", "-w", "net.core.rmem_max=16777216"], check=True)
    yield IF
    _mtu(16)


@pytest.fixture(scope="module")
def dry_runs(tmp_path_factory):
    """Each sample's --dry-run output, written to a file (what a user would pipe to canplayer)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("dry")
    files = []
    for p in SAMPLES:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["replay", str(p), "--dry-run", "--no-progress"]) == 0, p
        f = out / (p.name + ".dry.log")
        f.write_text(buf.getvalue())
        files.append(f)
    return files


def _frames(text: str) -> list[str]:
    """The frame field of each candump -L line; of an FD frame's flags only BRS and ESI (the
    kernel adds CANFD_FDF, 0x04, to FD frames it delivers since Linux 5.14)."""
    out = []
    for ln in text.splitlines():
        if ln.startswith("("):
            fr = ln.split()[2]
            if "##" in fr:
                head, tail = fr.split("##", 1)
                fr = f"{head}##{int(tail[0], 16) & 0x3:X}{tail[1:]}"
            out.append(fr)
    return out


def _ifs(f: pathlib.Path) -> list[str]:
    return sorted({ln.split()[1] for ln in f.read_text().splitlines()})


def test_canplayer_accepts_every_dry_run_line_unchanged(dry_runs, fd_vcan):
    """canplayer's stdout=<log-if> hook prints each frame as it parsed it."""
    total = 0
    for f in dry_runs:
        r = subprocess.run(["canplayer", "-t", "-g", "0", "-I", str(f)] + [f"stdout={i}" for i in _ifs(f)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, (f.name, r.stderr)
        ours = _frames(f.read_text())
        theirs = _frames(r.stdout) if r.stdout.startswith("(") else [ln.split()[-1] for ln in r.stdout.splitlines()]
        print(f"{f.name}: {len(ours)} frames, canplayer printed {len(theirs)}")
        assert theirs == ours, (f.name, r.stdout[:400])
        total += len(ours)
    assert total > 1500


def _capture(play, out: pathlib.Path) -> list[str]:
    """candump -L on the FD vcan (error frames too) while ``play()`` runs; to a file, not a
    pipe: a full pipe would block candump and its socket would drop frames."""
    with open(out, "w") as f:
        cd = subprocess.Popen(["candump", "-L", "-r", "16777216", f"{IF},0:0,#FFFFFFFF"], stdout=f)
        time.sleep(2.0)                              # candump bound (slow start under emulation)
        try:
            play()
            time.sleep(2.0)
        finally:
            cd.send_signal(signal.SIGINT)
            cd.wait(timeout=60)
    return _frames(out.read_text())


def test_canplayer_and_rt_replay_put_the_same_frames_on_vcan(dry_runs, fd_vcan, tmp_path):
    def with_canplayer():
        for f in dry_runs:
            subprocess.run(["canplayer", "-t", "-g", "2", "-I", str(f)] + [f"{IF}={i}" for i in _ifs(f)],
                           check=True, timeout=300)

    def with_rt():
        for f in dry_runs:
            assert main(["replay", str(f), "-t", "-g", "2", "--interface", "socketcan", "--fd", "--error-frames",
                         "--no-progress"] + [f"{IF}={i}" for i in _ifs(f)]) == 0, f.name

    a = _capture(with_canplayer, tmp_path / "canplayer.log")
    b = _capture(with_rt, tmp_path / "rt.log")
    want = [x for f in dry_runs for x in _frames(f.read_text())]
    kinds = {"fd": sum("##" in x for x in a), "remote": sum("#R" in x for x in a),
             "error": sum(x.startswith("2000") and len(x.split("#")[0]) == 8 for x in a)}
    print(f"candump saw {len(a)} frames from canplayer, {len(b)} from rt replay, {len(want)} in the logs; {kinds}")
    import difflib
    assert a == want, "canplayer vs the logs: " + " ".join(list(difflib.unified_diff(want, a, lineterm=""))[:40])
    assert b == a, "rt replay vs canplayer: " + " ".join(list(difflib.unified_diff(a, b, lineterm=""))[:40])
    assert all(kinds.values()), kinds
