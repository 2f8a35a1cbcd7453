"""Controller and replay as separate processes on udp_multicast, in a private network namespace.

Given ``rt run`` and ``rt replay`` started as two processes inside ``unshare -n`` (so no
frame can leave the machine, ENVIRONMENT.md), when the fishhook drive is replayed at
half speed with the rear-left strut dropped for a second, then the recorded bus
carries warnings before the wheel lift, valid counters and CRCs, the stale flag while
the strut is missing and not after, and the controller stops cleanly on SIGTERM.
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

from rt.tools.hil.check import analyse_recording, fishhook_drop_problems
from rt.tools.ports import can_unshare_net

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


pytestmark = pytest.mark.skipif(not can_unshare_net(),
                                reason="'unshare -n' is not permitted here (needs root or user namespaces); "
                                       "udp_multicast is never run in the machine's own network namespace")

SCRIPT = r"""
set -e
ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo
"$PY" -m rt.cli run --config "$OUT/c.toml" --interface udp_multicast --time-scale 0.5 --status-every 0 \
      --summary-json "$OUT/run.json" 2> "$OUT/run.err" &
P=$!
sleep 2.5
"$PY" -m rt.cli replay "$LOG" --interface udp_multicast --speed 0.5 --drop 102@4-5 --record "$OUT/bus.log" \
      --report-json "$OUT/replay.json" --no-progress 2> "$OUT/replay.err"
kill -TERM $P
wait $P
"""


@pytest.fixture(scope="module")
def bus_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("udp")
    # Half speed, and stale after 50 ms of drive time (100 ms wall): this shared VM pauses
    # processes for tens of ms now and then, which at full speed and the default 10 ms
    # flags the struts stale at random; the dropped strut below is gone for 1000 ms.
    (out / "c.toml").write_text("[loop]\nstale_factor = 50\n")
    env = dict(os.environ, PY=sys.executable, OUT=str(out), LOG=str(DATA / "fishhook.csv.gz"),
               PYTHONPATH=str(ROOT))
    r = subprocess.run(["unshare", "-n", "sh", "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, (r.stdout, r.stderr, (out / "run.err").read_text() if (out / "run.err").exists() else "")
    return out


def test_controller_stops_cleanly_on_sigterm_and_reports(bus_run):
    s = json.loads((bus_run / "run.json").read_text())
    assert s["ticks"] > 5000
    rep = json.loads((bus_run / "replay.json").read_text())
    assert rep["dropped"] == 0 and rep["early_over_10us"] == 0
    # every frame the replay sent reached the controller (it counts its own outputs apart)
    assert s["bus"]["rx_frames"] - s["own_echo"] == rep["sent"]
    assert s["unknown_ids"] == 0


def test_recorded_bus_has_warning_before_lift_valid_e2e_and_the_stale_flag(bus_run):
    rec = analyse_recording(bus_run / "bus.log", DATA / "fishhook.csv.gz")
    assert fishhook_drop_problems(rec, (4.0, 5.0)) == []
