"""rt fleet watch (issue 16, first part): every vehicle seen, silent ones marked and kept."""
from __future__ import annotations

import json
import math
import os
import pathlib
import subprocess
import sys
import time

import pytest

from rt.diag_schema import KINDS, encode
from rt.tools.fleet.view import FleetView
from rt.tools.ports import can_unshare_net, free_tcp_port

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


def test_watch_json_over_zenoh_sees_every_vehicle_and_one_going_silent():
    """Six vehicles publish at their real rates through one peer on loopback; one stops and
    drops its liveliness token: rt fleet watch --json shows all six, that one silent."""
    import zenoh

    from rt.config import DiagConfig
    from rt.diagnostics import zenoh_config

    port = free_tcp_port()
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


# ------------------------------------------------------------------ rt fleet record
def test_recorder_batches_resumes_and_reads_back(tmp_path):
    import pandas as pd

    from rt.tools.fleet.store import Recorder, gaps

    rec = Recorder(tmp_path, batch_rows=3, batch_s=10.0)
    for i in range(7):
        rec.add("veh-a", _decoded(1, sprung_mass_kg=1900.0 + i) | {"seq": i}, recv_unix_s=1.8e9 + i, now=float(i))
    assert rec.files_written == 2 and rec.rows_written == 6           # full batches written as they fill
    rec.tick(now=20.0)                                               # the last one by age
    assert rec.files_written == 3 and rec.rows_written == 7
    rec2 = Recorder(tmp_path, batch_rows=100, batch_s=10.0)          # a restart: continues, never overwrites
    rec2.add("veh-a", _decoded(1, sprung_mass_kg=2000.0) | {"seq": 9}, recv_unix_s=1.8e9 + 9, now=0.0)
    rec2.add("veh-b", _decoded(5, stale_mask=1) | {"seq": 0}, recv_unix_s=1.8e9, now=0.0)
    rec2.close()
    d = tmp_path / "estimates" / "vehicle=veh-a" / "date=2027-01-15"
    assert sorted(p.name for p in d.iterdir()) == [f"part-{i:06d}.parquet" for i in range(4)]
    df = pd.read_parquet(tmp_path / "estimates")
    assert len(df) == 8 and set(df["vehicle"].astype(str)) == {"veh-a"}
    assert sorted(df["seq"]) == [0, 1, 2, 3, 4, 5, 6, 9] and gaps(df["seq"]) == 2
    assert df["sprung_mass_kg"].dtype == "float32" and df["converged_mask"].dtype == "uint32"
    h = pd.read_parquet(tmp_path / "health")
    assert len(h) == 1 and int(h["stale_mask"].iloc[0]) == 1
    with pytest.raises(ValueError):
        Recorder(tmp_path, batch_rows=0)


def test_record_killed_and_restarted_loses_at_most_a_batch_and_reads_with_pandas_and_duckdb(tmp_path):
    """Three vehicles at 50 Hz (estimates) and 5 Hz (health); the recorder is killed with SIGKILL
    mid-run and started again: what it had written survives, the kill loses at most the batch
    it held (1 s of samples), and the dataset reads back with pandas and DuckDB."""
    import signal

    import duckdb
    import pandas as pd
    import zenoh

    from rt.config import DiagConfig
    from rt.diagnostics import zenoh_config
    from rt.tools.fleet.store import gaps

    port = free_tcp_port()
    session = zenoh.open(zenoh_config(DiagConfig(enabled=True, mode="peer", listen=(f"tcp/127.0.0.1:{port}",))))
    ids = ["veh-00", "veh-01", "veh-02"]
    pubs = {(v, k): session.declare_publisher(f"rt/{v}/{KINDS[k][0]}") for v in ids for k in (1, 5)}
    ds = tmp_path / "fleet"

    def recorder():
        return subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "record", str(ds), "--connect",
                                 f"tcp/127.0.0.1:{port}", "--batch-s", "1", "--stream", "estimates", "--stream",
                                 "health"], env=ENV, stderr=subprocess.PIPE, text=True, cwd=ROOT)

    def wait_listening(p):
        line = p.stderr.readline()
        assert "listening" in line, line

    seq = 0
    killed_at = None
    try:
        r1 = recorder()
        wait_listening(r1)
        time.sleep(1.0)                                    # the subscription reaches the publisher
        t0 = time.monotonic()
        phase = 1
        r2 = None
        while time.monotonic() - t0 < 9.0:
            t = time.monotonic() - t0
            if phase == 1 and t > 3.5:
                r1.send_signal(signal.SIGKILL)
                r1.wait(timeout=30)
                killed_at = seq
                r2 = recorder()
                wait_listening(r2)
                time.sleep(1.0)
                phase = 2
            for i, v in enumerate(ids):
                pubs[(v, 1)].put(encode(1, seq, int(t * 1e9), _body(1, sprung_mass_kg=1800.0 + i, valid=1)))
                if seq % 10 == 0:
                    pubs[(v, 5)].put(encode(5, seq // 10, int(t * 1e9), _body(5, estimator_resets=i)))
            seq += 1
            time.sleep(0.02)
        r2.send_signal(signal.SIGTERM)                     # a clean stop flushes what it holds
        assert r2.wait(timeout=60) == 0, r2.stderr.read()
    finally:
        for p in (locals().get("r1"), locals().get("r2")):
            if p is not None and p.poll() is None:
                p.kill()
        session.close()
    df = pd.read_parquet(ds / "estimates")
    assert sorted(set(df["vehicle"].astype(str))) == ids
    for v in ids:
        s = sorted(df.loc[df["vehicle"].astype(str) == v, "seq"].astype(int))
        first_run = [x for x in s if x < killed_at]
        second = [x for x in s if x >= killed_at]
        assert first_run and second, (v, s[:5], killed_at)
        assert gaps(first_run) == 0 and gaps(second) == 0                 # nothing lost within a run
        lost_at_kill = killed_at - 1 - first_run[-1]                        # what the killed process held
        assert 0 <= lost_at_kill <= 75, (v, lost_at_kill)                   # one 1 s batch at 50 Hz (+ scheduling)
        assert second[-1] >= seq - 2                                        # the clean stop flushed to the end
    con = duckdb.connect()
    n = con.execute(f"SELECT vehicle, count(*), max(sprung_mass_kg) FROM read_parquet('{ds}/estimates/*/*/*.parquet', "
                    "hive_partitioning = true) GROUP BY vehicle ORDER BY vehicle").fetchall()
    assert [(r[0], r[1]) for r in n] == [(v, int((df["vehicle"].astype(str) == v).sum())) for v in ids]
    assert [round(r[2]) for r in n] == [1800, 1801, 1802]
    h = pd.read_parquet(ds / "health")
    assert set(h["vehicle"].astype(str)) == set(ids) and h["estimator_resets"].max() == 2


# ------------------------------------------------------------------ rt fleet router
def test_router_config_gives_each_vehicle_only_its_own_prefix(tmp_path):
    from rt.tools.fleet.router import acl_config, read_users, router_config

    users = tmp_path / "users.txt"
    users.write_text("# fleet\nveh-01:a\nveh-02:b\neng:c\ndepot:d\n")
    assert read_users(users) == ["veh-01", "veh-02", "eng", "depot"]
    acl = acl_config(read_users(users), ["eng"], ["depot"])
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["publish-veh-01"]["key_exprs"] == ["rt/veh-01/**"] and "put" in rules["publish-veh-01"]["messages"]
    assert "put" not in rules["read"]["messages"] and rules["read"]["key_exprs"] == ["rt/**"]
    pol = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    assert pol == {"veh-01": ["publish-veh-01", "deliver"], "veh-02": ["publish-veh-02", "deliver"],
                   "eng": ["read", "deliver"], "depot": ["relay", "deliver"]}
    cfg = router_config(["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], str(users), ["eng"], ["depot"], user="d1",
                        password="x")
    assert cfg["mode"] == "router" and cfg["transport"]["auth"]["usrpwd"]["user"] == "d1"
    for bad, match in (("veh-01\n", "expected user:password"), ("a b:c\n", "letters, digits"), ("a:1\na:2\n", "twice"),
                       ("", "no users")):
        users.write_text(bad)
        with pytest.raises(ValueError, match=match):
            read_users(users)
    users.write_text("veh-01:a\n")
    with pytest.raises(ValueError, match="--readers: eng not in the users file"):
        acl_config(read_users(users), ["eng"], [])
    up = acl_config(["veh-01"], [], [], uplinks=["c10d0001"])
    assert {"id": "uplinks", "zids": ["c10d0001"]} in up["subjects"]
    with pytest.raises(ValueError, match="hex"):
        acl_config(["veh-01"], [], [], uplinks=["Cloud!"])


def test_chained_routers_with_access_control(tmp_path):
    """vehicle -> depot router -> cloud router -> engineer, all with user/password: each vehicle's
    samples reach the cloud; a vehicle publishing under another's prefix and an engineer
    publishing at all are refused; a wrong password cannot connect."""
    import zenoh

    # the depot connects up and authenticates at the cloud as a relay; the cloud, not
    # authenticated on that link, is named at the depot by its fixed Zenoh ID (an uplink)
    (tmp_path / "depot_users.txt").write_text("veh-01:p1\nveh-02:p2\neng:pe\n")
    (tmp_path / "cloud_users.txt").write_text("depot:pd\neng:pe\n")
    (tmp_path / "depot.pw").write_text("pd\n")
    (tmp_path / "eng.pw").write_text("pe\n")
    (tmp_path / "bad.pw").write_text("nope\n")
    p_depot, p_cloud = free_tcp_port(), free_tcp_port()
    rt = [sys.executable, "-m", "rt.cli", "fleet"]
    procs = []

    def start(args, wait="listening"):
        p = subprocess.Popen(rt + args, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        procs.append(p)
        line = p.stderr.readline()
        assert wait in line, line + p.stderr.read()
        return p

    def client(user, pw, port):
        c = zenoh.Config()
        for k, v in (("mode", "client"), ("scouting/multicast/enabled", False),
                     ("connect/endpoints", [f"tcp/127.0.0.1:{port}"]), ("transport/auth/usrpwd/user", user),
                     ("transport/auth/usrpwd/password", pw)):
            c.insert_json5(k, json.dumps(v))
        return zenoh.open(c)

    sessions = []
    try:
        start(["router", "--listen", f"tcp/127.0.0.1:{p_cloud}", "--users", str(tmp_path / "cloud_users.txt"),
               "--readers", "eng", "--relays", "depot", "--id", "c10d0001"])
        start(["router", "--listen", f"tcp/127.0.0.1:{p_depot}", "--connect", f"tcp/127.0.0.1:{p_cloud}", "--users",
               str(tmp_path / "depot_users.txt"), "--readers", "eng", "--uplinks", "c10d0001", "--user", "depot",
               "--password-file", str(tmp_path / "depot.pw")])
        watch = start(["watch", "--json", "--connect", f"tcp/127.0.0.1:{p_cloud}", "--user", "eng", "--password-file",
                       str(tmp_path / "eng.pw"), "--interval", "0.5", "--duration", "7"])
        time.sleep(1.5)
        v1, v2, eng = client("veh-01", "p1", p_depot), client("veh-02", "p2", p_depot), client("eng", "pe", p_depot)
        sessions += [v1, v2, eng]
        tok = [v1.liveliness().declare_token("rt/veh-01/alive"), v2.liveliness().declare_token("rt/veh-02/alive")]
        t0 = time.monotonic()
        seq = 0
        while time.monotonic() - t0 < 4.0:
            v1.put("rt/veh-01/estimates", encode(1, seq, 0, _body(1, sprung_mass_kg=1801.0, valid=1)))
            v2.put("rt/veh-02/estimates", encode(1, seq, 0, _body(1, sprung_mass_kg=1802.0, valid=1)))
            v1.put("rt/veh-02/estimates", encode(1, seq, 0, _body(1, sprung_mass_kg=9999.0, valid=1)))   # spoof
            eng.put("rt/veh-09/estimates", encode(1, seq, 0, _body(1, sprung_mass_kg=9999.0, valid=1)))  # a reader
            seq += 1
            time.sleep(0.02)
        out, err = watch.communicate(timeout=30)
        assert watch.returncode == 0, err
        snaps = [json.loads(ln) for ln in out.splitlines()]
        seen = {r["vehicle"]: r for s in snaps for r in s["vehicles"]}
        assert sorted(seen) == ["veh-01", "veh-02"], seen                      # veh-09 (the reader's) refused
        masses = {(r["vehicle"], r["sprung_mass_kg"]) for s in snaps for r in s["vehicles"]
                  if r["sprung_mass_kg"] is not None}
        assert masses == {("veh-01", 1801.0), ("veh-02", 1802.0)}, masses      # the spoof never arrived
        assert seen["veh-01"]["samples"] > 50 and seen["veh-02"]["samples"] > 50
        assert all(seen[v]["alive_token"] for v in seen)
        for t in tok:
            t.undeclare()
        r = subprocess.run(rt + ["watch", "--json", "--connect", f"tcp/127.0.0.1:{p_cloud}", "--user", "eng",
                                 "--password-file", str(tmp_path / "bad.pw"), "--duration", "1"], env=ENV,
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 2 and "cannot open zenoh" in r.stderr and "Traceback" not in r.stderr, r.stderr
    finally:
        for s in sessions:
            s.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=30)


def test_a_controller_through_an_access_controlled_router_to_rt_diag_watch_and_fleet_watch(tmp_path):
    """The real publisher (rt.diagnostics, client mode, logged in as its vehicle) through
    rt fleet router: rt diag watch (one vehicle) and rt fleet watch (the fleet) both see it."""
    from rt.config import BusConfig, ControllerConfig, DiagConfig, vehicle_from_sidecar
    from rt.diagnostics import Diagnostics
    from rt.drivers.codec import Codec
    from rt.logio import read_log
    from rt.runtime import Controller
    from rt.tools.replay.encode import encode_log
    from rt.tools.replay.lockstep import run_lockstep

    (tmp_path / "users.txt").write_text("truck-7:pt\neng:pe\n")
    (tmp_path / "eng.pw").write_text("pe\n")
    port = free_tcp_port()
    router = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--users", str(tmp_path / "users.txt"), "--readers", "eng"], env=ENV,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT)
    procs = [router]
    try:
        assert "listening" in router.stderr.readline()
        common = ["--connect", f"tcp/127.0.0.1:{port}", "--user", "eng", "--password-file", str(tmp_path / "eng.pw")]
        dw = subprocess.Popen([sys.executable, "-m", "rt.cli", "diag", "watch", "--json", "--vehicle", "truck-7",
                               "--count", "30", "--duration", "40", *common], env=ENV, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT)
        fw = subprocess.Popen([sys.executable, "-m", "rt.cli", "fleet", "watch", "--json", "--interval", "0.5",
                               "--duration", "12", *common], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=ROOT)
        procs += [dw, fw]
        for p in (dw, fw):
            assert "listening" in p.stderr.readline()
        time.sleep(1.5)
        log = read_log(ROOT / "tests" / "data" / "lap_30s.csv.gz")
        dcfg = DiagConfig(enabled=True, vehicle_id="truck-7", mode="client", listen=(),
                          connect=(f"tcp/127.0.0.1:{port}",), auth_user="truck-7", auth_password="pt")
        cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar),
                               bus=BusConfig(interface="virtual", channel="fleet-router-test"), diagnostics=dcfg)
        ctrl = Controller(cfg, codec=Codec())
        diag = Diagnostics(dcfg, ctrl)
        diag.start()
        ctrl.diag = diag
        run_lockstep(ctrl, encode_log(log, ctrl.codec))
        time.sleep(1.0)
        d_out, d_err = dw.communicate(timeout=60)
        f_out, f_err = fw.communicate(timeout=60)
        diag.close()
        ctrl.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=30)
    assert dw.returncode == 0, d_err
    lines = [json.loads(x) for x in d_out.splitlines()]
    assert len(lines) == 30 and {ln["vehicle"] for ln in lines} == {"truck-7"}
    assert fw.returncode == 0, f_err
    last = json.loads(f_out.splitlines()[-1])["vehicles"]
    assert [r["vehicle"] for r in last] == ["truck-7"] and last[0]["sprung_mass_kg"] is not None


@pytest.mark.skipif(not can_unshare_net(), reason="'unshare -n' is not permitted here (needs root or user namespaces); "
                    ".ci/run runs as root")
def test_twenty_vehicles_through_an_access_controlled_router_in_a_private_network_namespace(tmp_path):
    """Issue 16's fleet test: a router with access control, 20 vehicles (one process each, at the
    controller's real rates, logged in as themselves) and one more that also publishes under
    veh-000's prefix, rt fleet watch --json and rt fleet record, all inside ``unshare -n``."""
    script = ('ip link set lo up && exec "$PY" tools/bench/bench_fleet.py --vehicles 20 --seconds 8 --acl '
              '--record "$OUT/rec" --json "$OUT/fleet.json" --loop-seconds 0')
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], env=dict(ENV, PY=sys.executable, OUT=str(tmp_path)),
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, (r.stdout, r.stderr[-3000:])
    d = json.loads((tmp_path / "fleet.json").read_text())
    ids = [f"veh-{i:03d}" for i in range(20)] + ["veh-rogue"]
    w = d["watch"]
    assert w["snapshots"] >= 3, w                                    # one a second, read as they came
    assert w["seen"] == sorted(ids)                                  # every vehicle, silent ones kept
    assert all(w["mass"][f"veh-{i:03d}"] == 1000.0 + i for i in range(20))   # each its own numbers
    rec = d["record"]
    assert rec["vehicles"] == sorted(ids)
    assert rec["missing"] == {} and rec["duplicates"] == 0           # every sequence number, once
    assert rec["rows"] == sum(d["sent"].values())
    assert rec["intruded_rows"] == 0, "the router let a vehicle publish under another's prefix"
    assert rec["rogue_rows"] > 0                                     # it was connected: refused, not absent
    assert d["gaps"] == 0 and d["received"] == d["sent"]
