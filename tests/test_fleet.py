"""rt fleet watch (issue 16, first part): every vehicle seen, silent ones marked and kept."""
from __future__ import annotations

import json
import math
import os
import pathlib
import socket
import subprocess
import sys
import time

import pytest

from rt.diag_schema import KINDS, encode
from rt.tools.fleet.view import FleetView

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _body(kind: int, **over) -> tuple:
    name, fields, _ = KINDS[kind]
    vals = dict.fromkeys(fields, 0)
    vals.update(over)
    return tuple(vals[f] for f in fields)


def _decoded(kind: int, **over) -> dict:
    from rt.diag_schema import decode
    return decode(encode(kind, 1, 0, _body(kind, **over)))


def test_the_view_keeps_every_vehicle_and_marks_the_silent_ones():
    v = FleetView(silent_s=3.0)
    v.sample("veh-b", "estimates", _decoded(1, sprung_mass_kg=1900.0, a_m=1.35, l_m=0.74, valid=1), now=0.0)
    v.token("veh-a", True, now=0.1)                             # a token before any sample
    v.sample("veh-a", "health", _decoded(5, stale_mask=3, nis_gated_frac=0.3, model_inadequate=1), now=0.5)
    v.sample("veh-c", "stability", _decoded(3, level=2, ltr=0.71), now=1.0)
    rows = {r["vehicle"]: r for r in v.rows(now=2.0)}
    assert list(rows) == ["veh-a", "veh-b", "veh-c"] and all(r["state"] == "live" for r in rows.values())
    assert rows["veh-b"]["sprung_mass_kg"] == pytest.approx(1900.0) and rows["veh-b"]["valid"] is True
    assert rows["veh-a"]["stale_mask"] == 3 and rows["veh-a"]["model_inadequate"] is True
    assert rows["veh-a"]["nis_gated_frac"] == pytest.approx(0.3) and rows["veh-c"]["level"] == "warning"
    assert rows["veh-a"]["age_s"] == pytest.approx(1.5)
    v.token("veh-c", False, now=2.5)                            # its token gone: silent at once
    rows = {r["vehicle"]: r for r in v.rows(now=3.2)}
    assert rows["veh-c"]["state"] == "silent" and rows["veh-b"]["state"] == "silent"   # b: 3.2 s without a sample
    assert rows["veh-a"]["state"] == "live"
    v.sample("veh-c", "stability", _decoded(3, level=0), now=4.0)                       # it speaks again
    rows = {r["vehicle"]: r for r in v.rows(now=4.1)}
    assert rows["veh-c"]["state"] == "live" and len(rows) == 3                          # never dropped
    with pytest.raises(ValueError):
        FleetView(silent_s=0.0)


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def test_watch_json_over_zenoh_sees_every_vehicle_and_one_going_silent():
    """Six vehicles publish at their real rates through one peer on loopback; one stops and
    drops its liveliness token: rt fleet watch --json shows all six, that one silent."""
    import zenoh

    from rt.config import DiagConfig
    from rt.diagnostics import zenoh_config

    port = _free_port()
    cfg = DiagConfig(enabled=True, mode="peer", listen=(f"tcp/127.0.0.1:{port}",))
    session = zenoh.open(zenoh_config(cfg))
    ids = [f"veh-{i:02d}" for i in range(6)]
    pubs = {(v, k): session.declare_publisher(f"rt/{v}/{KINDS[k][0]}") for v in ids for k in (1, 3, 5)}
    tokens = {v: session.liveliness().declare_token(f"rt/{v}/alive") for v in ids}
    watch = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "watch", "--json", "--connect",
                              f"tcp/127.0.0.1:{port}", "--interval", "0.5", "--silent-s", "2", "--duration", "9"],
                             env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        t0 = time.monotonic()
        seq = 0
        stopped = False
        while watch.poll() is None and time.monotonic() - t0 < 12:
            t = time.monotonic() - t0
            if t > 4.5 and not stopped:                # veh-05 stops: no more samples, token gone
                tokens.pop("veh-05").undeclare()
                stopped = True
            for i, v in enumerate(ids):
                if stopped and v == "veh-05":
                    continue
                pubs[(v, 1)].put(encode(1, seq, int(t * 1e9), _body(1, sprung_mass_kg=1800.0 + i, valid=1)))
                pubs[(v, 3)].put(encode(3, seq, int(t * 1e9), _body(3, level=0, ltr=0.1 * i)))
                if seq % 10 == 0:
                    pubs[(v, 5)].put(encode(5, seq, int(t * 1e9), _body(5, estimator_resets=i,
                                                                        nis_gated_frac=0.01 * i)))
            seq += 1
            time.sleep(0.02)                          # 50 Hz estimates and stability, 5 Hz health
        out, err = watch.communicate(timeout=30)
    finally:
        if watch.poll() is None:
            watch.kill()
        for t in tokens.values():
            t.undeclare()
        session.close()
    assert watch.returncode == 0, err
    snaps = [json.loads(ln) for ln in out.splitlines()]
    assert len(snaps) >= 10
    first = next(s for s in snaps if len(s["vehicles"]) == 6)                # everyone seen
    assert first["t_s"] < 4.5
    last = {r["vehicle"]: r for r in snaps[-1]["vehicles"]}
    assert sorted(last) == ids                                                 # silent kept, not dropped
    assert last["veh-05"]["state"] == "silent" and last["veh-05"]["alive_token"] is False
    assert all(last[v]["state"] == "live" and last[v]["alive_token"] is True for v in ids[:5]), last
    assert [last[v]["sprung_mass_kg"] for v in ids[:5]] == pytest.approx([1800.0 + i for i in range(5)])
    assert last["veh-03"]["estimator_resets"] == 3 and last["veh-03"]["nis_gated_frac"] == pytest.approx(0.03)
    assert not math.isnan(last["veh-00"]["age_s"]) and last["veh-00"]["age_s"] < 1.0


def test_the_text_table_marks_silent_vehicles():
    from rt.tools.fleet.cli import _table

    v = FleetView(silent_s=1.0)
    v.sample("veh-a", "estimates", _decoded(1, sprung_mass_kg=1900.0, a_m=1.35, l_m=0.74, valid=1), now=0.0)
    v.sample("veh-b", "health", _decoded(5, nis_gated_frac=0.3, model_inadequate=1), now=0.9)
    lines = _table(v.rows(now=1.5))
    assert lines[0].split()[:3] == ["vehicle", "state", "age"] and len(lines) == 3
    assert lines[1].split()[:4] == ["veh-a", "SILENT", "1.5", "1900"]
    assert "live" in lines[2] and "30.0" in lines[2] and "INADEQ." in lines[2]
