"""Hardware-in-loop on real SocketCAN: vcan0 in a VM with Debian's kernel (tools/hil/run_vm.sh).

Given ``rt run --interface socketcan --channel vcan0`` and ``rt replay`` as separate
processes on the kernel's vcan driver, time-scaled to a tenth (slower when the emulated
CPU does not keep up: ``SCALES``), when the fishhook drive is replayed with the rear-left
strut dropped for a second, then the bus carries warnings before the wheel lift, estimates near the truth,
valid counters and CRCs, and the stale flag exactly while the strut was missing.

Collected only with RT_HIL=1 (tests/conftest.py): the host kernel has no SocketCAN.
"""
from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import pytest

from rt.tools.hil.check import analyse_recording, fishhook_drop_problems

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"


#: drive seconds per wall second, slowest last.  The emulated CPU is slow and shared: a
#: controller that cannot keep up skips ticks, and its estimator, which converges in
#: filter steps, latches later in drive time.  In lockstep runs of this drive with ticks
#: lost at random, the latch moves from 3.95 s to 6.3 s at 40 % lost, 7.6 s at 50 % and
#: past the lift at 60 %; between the last two it passes the first warning (8.48 s), which
#: then comes on the second swing, 0.1 s before the lift, as on a CI run that failed.  Here
#: the VM skipped 23 % of the ticks at 0.1 and 15 % at 0.05.  So a run whose
#: controller skipped more than MAX_SKIPPED of its ticks is the machine's, not the code's:
#: it is run again at half the speed, and the tests judge the last run.
SCALES = (0.1, 0.05, 0.025)
MAX_SKIPPED = 0.25


def _run_on_vcan(out: pathlib.Path, scale: float) -> dict:
    (out / "c.toml").write_text("[loop]\nstale_factor = 30\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ctrl = subprocess.Popen([sys.executable, "-m", "rt.cli", "run", "--config", str(out / "c.toml"), "--interface",
                             "socketcan", "--channel", "vcan0", "--time-scale", str(scale), "--status-every", "20",
                             "--summary-json", str(out / "run.json")], env=env, cwd=ROOT,
                            stderr=open(out / "run.err", "w"))
    try:
        import time
        time.sleep(15)                                     # interpreter start-up is slow under emulation
        rep = subprocess.run([sys.executable, "-m", "rt.cli", "replay", str(DATA / "fishhook.csv.gz"), "--interface",
                              "socketcan", "--channel", "vcan0", "--speed", str(scale), "--drop", "102@4-5",
                              "--stall-ms", "100", "--record", str(out / "bus.log"), "--report-json",
                              str(out / "replay.json"), "--no-progress"], env=env, cwd=ROOT, capture_output=True,
                             text=True, timeout=900)
        assert rep.returncode == 0, rep.stderr
    finally:
        ctrl.terminate()
        ctrl.wait(timeout=120)
    assert ctrl.returncode == 0, (out / "run.err").read_text()
    for f in ("run.err", "run.json", "replay.json"):
        print(f"--- {f}\n{(out / f).read_text()[-3000:]}")
    return json.loads((out / "run.json").read_text())


def skipped_fraction(summary: dict) -> float:
    """The share of the loop's deadlines given up after overruns (each one a filter step not taken)."""
    n = summary["ticks"] + summary["skipped_ticks"]
    return summary["skipped_ticks"] / n if n else 1.0


@pytest.fixture(scope="module")
def vcan_run(tmp_path_factory):
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)    # fails loudly without SocketCAN
    s.bind(("vcan0",))
    s.close()
    for scale in SCALES:
        out = tmp_path_factory.mktemp("hil")
        lost = skipped_fraction(_run_on_vcan(out, scale))
        print(f"HIL: time scale {scale}: the controller skipped {lost:.1%} of its ticks")
        if lost <= MAX_SKIPPED:
            break
        if scale != SCALES[-1]:
            print(f"HIL: more than {MAX_SKIPPED:.0%}: the emulated CPU did not keep up; once more at half the speed")
    return out


def test_controller_on_vcan_receives_everything_through_kernel_filters(vcan_run):
    s = json.loads((vcan_run / "run.json").read_text())
    rep = json.loads((vcan_run / "replay.json").read_text())
    assert rep["dropped"] == 0
    assert s["bus"]["rx_frames"] == rep["sent"]            # nothing lost in the enlarged receive buffer
    assert s["unknown_ids"] == 0 and s["own_echo"] == 0     # the kernel filters pass only the sensor IDs
    assert s["bus"]["rcvbuf_bytes"] > 212992                 # enlarged past the kernel default
    assert s["bus"]["tx_dropped"] == 0 and s["bus"]["tx_frames"] > 100
    assert s["bus"]["rx_kernel_dropped"] == 0                # and the kernel says so too
    # the recorder's socket (rt replay --record) lost nothing either: a frame it missed
    # would read as a counter gap in the controller's outputs
    assert rep["record_kernel_dropped"] == 0 and rep["record_rcvbuf_bytes"] > 212992, rep


def test_warnings_estimates_e2e_and_stale_handling_on_vcan(vcan_run):
    rec = analyse_recording(vcan_run / "bus.log", DATA / "fishhook.csv.gz")
    rep = json.loads((vcan_run / "replay.json").read_text())
    assert rec.n_sensor_frames == rep["sent"]             # the recording is whole: a gap below is the controller's
    lost = skipped_fraction(json.loads((vcan_run / "run.json").read_text()))
    assert fishhook_drop_problems(rec, (4.0, 5.0)) == [], f"the controller skipped {lost:.1%} of its ticks"


def test_doctor_in_the_vm_passes_socketcan_and_names_what_vcan_lacks():
    """rt doctor on a kernel with SocketCAN: the interface checks pass on vcan0; bitrate does not apply."""
    r = subprocess.run([sys.executable, "-m", "rt", "doctor", "--interface", "socketcan", "--channel", "vcan0",
                        "--json"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    print(r.stdout[-3000:])
    rep = json.loads(r.stdout)
    c = {x["name"]: x for x in rep["checks"]}
    assert c["socketcan"]["status"] == "ok" and c["interface"]["status"] == "ok", c
    assert c["bitrate"]["status"] == "skip" and "virtual CAN" in c["bitrate"]["detail"]
    assert c["txqueuelen"]["status"] in ("ok", "warn") and c["rmem_max"]["status"] in ("ok", "warn")
    # vcan0 down: the same check fails and says how to bring it up
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    try:
        r = subprocess.run([sys.executable, "-m", "rt", "doctor", "--interface", "socketcan", "--channel", "vcan0",
                            "--json"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    c = {x["name"]: x for x in json.loads(r.stdout)["checks"]}
    assert r.returncode == 1 and c["interface"]["status"] == "fail" and "ip link set vcan0 up" in c["interface"]["fix"]
