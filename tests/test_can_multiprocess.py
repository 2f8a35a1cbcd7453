"""Controller and replay as separate processes on udp_multicast, in a private network namespace.

Given ``rt run`` and ``rt replay`` started as two processes inside ``unshare -n`` (so no
frame can leave the machine, ENVIRONMENT.md), when the fishhook drive is replayed at
real time with the rear-left strut dropped for a second, then the recorded bus
carries warnings before the wheel lift, valid counters and CRCs, the stale flag while
the strut is missing and not after, and the controller stops cleanly on SIGTERM.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import can
import numpy as np
import pytest

from rt.drivers.codec import Codec, RxStatus
from rt.logio import read_log
from rt.runtime import STALE_BITS
from rt.stability.warnings import Level

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


def _can_unshare() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode == 0


pytestmark = pytest.mark.skipif(not _can_unshare(),
                                reason="'unshare -n' is not permitted here (needs root or user namespaces); "
                                       "udp_multicast is never run in the machine's own network namespace")

SCRIPT = r"""
set -e
ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo
"$PY" -m rt.cli run --interface udp_multicast --status-every 0 --summary-json "$OUT/run.json" 2> "$OUT/run.err" &
P=$!
sleep 2.5
"$PY" -m rt.cli replay "$LOG" --interface udp_multicast --drop 102@4-5 --record "$OUT/bus.log" \
      --report-json "$OUT/replay.json" --no-progress 2> "$OUT/replay.err"
kill -TERM $P
wait $P
"""


@pytest.fixture(scope="module")
def bus_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("udp")
    env = dict(os.environ, PY=sys.executable, OUT=str(out), LOG=str(DATA / "fishhook.csv.gz"),
               PYTHONPATH=str(ROOT))
    r = subprocess.run(["unshare", "-n", "sh", "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, (r.stdout, r.stderr, (out / "run.err").read_text() if (out / "run.err").exists() else "")
    return out


def _frames(path):
    codec = Codec()
    rows = []
    for m in can.LogReader(str(path)):
        mc = codec.by_id.get(m.arbitration_id)
        if mc is None:
            continue
        vals = [0.0] * len(mc.signals)
        st = mc.decode_into(bytes(m.data), vals)
        rows.append((m.timestamp, mc.name, dict(zip(mc.names, vals)), st))
    return rows


def test_controller_stops_cleanly_on_sigterm_and_reports(bus_run):
    s = json.loads((bus_run / "run.json").read_text())
    assert s["ticks"] > 5000
    rep = json.loads((bus_run / "replay.json").read_text())
    assert rep["dropped"] == 0 and rep["early_over_10us"] == 0
    # every frame the replay sent reached the controller (it counts its own outputs apart)
    assert s["bus"]["rx_frames"] - s["own_echo"] == rep["sent"]
    assert s["unknown_ids"] == 0


def test_recorded_bus_has_warning_before_lift_valid_e2e_and_the_stale_flag(bus_run):
    rows = _frames(bus_run / "bus.log")
    outs = [r for r in rows if r[1] in ("STABILITY", "ESTIMATES_MASS", "CONTROLLER_STATUS", "NORMAL_FORCES")]
    assert outs and all(r[3] == RxStatus.OK for r in outs)              # counters advance, CRCs check
    t0 = min(r[0] for r in rows if r[1] == "STRUT_FL")
    log = read_log(DATA / "fishhook.csv.gz")
    t_lift = min(v for v in log.truth()["wheel_lift_s"].values() if v is not None) - log.t_s[0]
    st = [(r[0] - t0, r[2]["ROLLOVER_LEVEL"]) for r in rows if r[1] == "STABILITY"]
    warn = [t for t, lv in st if Level.WARNING <= lv < Level.INVALID]
    assert warn and warn[0] < t_lift - 0.3
    stale = [(r[0] - t0, int(r[2]["STALE_INPUTS"])) for r in rows if r[1] == "CONTROLLER_STATUS"]
    during = [m for t, m in stale if 4.2 < t < 4.8]
    after = [m for t, m in stale if 5.5 < t < 9.0]
    assert during and all(m & (1 << STALE_BITS["STRUT_RL"]) for m in during)
    assert after and not any(m & (1 << STALE_BITS["STRUT_RL"]) for m in after)
    mass = [r[2]["SPRUNG_MASS"] for r in rows if r[1] == "ESTIMATES_MASS"]
    assert np.isfinite(mass[-1]) and abs(mass[-1] / log.truth()["sprung_mass_kg"] - 1) < 0.02
