"""On the gateway: lazy CLI, packaged files, the systemd unit, notify/watchdog, journal, rt doctor."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rt.config import load_config
from rt.doctor import run_checks
from rt.resources import dbc_path, deploy_file, example_config
from rt.service import Notifier, Supervisor, TARGETS, setup_logging

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
RT = str(Path(PY).with_name("rt"))
OFFLINE = ("pandas", "matplotlib", "tqdm", "msgpack", "rt.tools", "scipy.stats")


def imported_modules(args: list[str], expect: str = "rt.run") -> set[str]:
    """Module names that ``python -X importtime -m rt ARGS`` imports."""
    r = subprocess.run([PY, "-X", "importtime", "-m", "rt", *args], capture_output=True, text=True, cwd="/",
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    mods = set()
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            mods.add(line.rsplit("|", 1)[1].strip())
    assert expect in mods, "importtime output not understood"
    return mods


@pytest.mark.parametrize("command", ["run", "doctor", "service"])
def test_gateway_commands_import_nothing_offline(command):
    mods = imported_modules([command, "--help"], expect=f"rt.{command}")
    bad = sorted(m for m in mods if any(m == o or m.startswith(o + ".") for o in OFFLINE))
    assert not bad, bad


def test_top_level_help_lists_every_command_without_loading_them():
    r = subprocess.run([PY, "-X", "importtime", "-m", "rt", "--help"], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0
    for cmd in ("run", "doctor", "service", "sim", "analyze", "calibrate", "replay", "diag", "bench"):
        assert f"\n    {cmd}" in r.stdout, cmd
    assert "rt.tools" not in r.stderr and "rt.run" not in r.stderr


def test_an_offline_command_without_its_extra_says_what_to_install():
    """pandas made unimportable: rt analyze names the extra instead of a traceback."""
    code = ("import sys; sys.modules['pandas'] = None; from rt.cli import main; "
            f"sys.exit(main(['analyze', {str(ROOT / 'tests/data/lap_30s.csv.gz')!r}, '-o', '/tmp/rt-x']))")
    r = subprocess.run([PY, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "pip install 'rt[offline]'" in r.stderr and "Traceback" not in r.stderr


def test_packaged_files_are_found_through_the_package():
    assert dbc_path().read_text().startswith("VERSION")
    assert (dbc_path().parent / "README.md").exists()
    load_config(example_config("defender110"))
    for name in TARGETS:
        assert deploy_file(name).stat().st_size > 0
    with pytest.raises(FileNotFoundError, match="not in the installed package"):
        example_config("no-such-vehicle")


# --- the unit ------------------------------------------------------------------------------
def _install(tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([RT, "service", "install", "--root", str(tmp_path), "--exec", RT, *extra],
                          capture_output=True, text=True)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (.ci/run "
                    "installs systemd)")
def test_installed_unit_passes_systemd_analyze_verify(tmp_path):
    r = _install(tmp_path, "--channel", "can1")
    assert r.returncode == 0, r.stderr
    unit = tmp_path / "etc/systemd/system/rt.service"
    text = unit.read_text()
    assert f"ExecStart={RT} run --config /etc/rt/rt.toml" in text
    v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    # verify exits 0 on unknown keys too, and only says so: both must be clean
    assert v.returncode == 0 and v.stdout.strip() == "" and v.stderr.strip() == "", v.stdout + v.stderr
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "AmbientCapabilities=CAP_SYS_NICE",
                "User=rt", "ProtectSystem=strict", "AF_CAN"):
        assert key in text, key
    # the other files, with the channel chosen
    assert "Name=can1" in (tmp_path / "etc/systemd/network/80-rt-can1.network").read_text()
    assert "BitRate=1M" in (tmp_path / "etc/systemd/network/80-rt-can1.network").read_text()
    assert "OriginalName=can1" in (tmp_path / "etc/systemd/network/80-rt-can1.link").read_text()
    assert "net.core.rmem_max = 1048576" in (tmp_path / "etc/sysctl.d/60-rt.conf").read_text()
    cfg = load_config(tmp_path / "etc/rt/rt.toml")
    assert (cfg.bus.interface, cfg.bus.channel) == ("socketcan", "can1")


def test_service_install_keeps_an_existing_config_and_refuses_bad_input(tmp_path):
    (tmp_path / "etc/rt").mkdir(parents=True)
    (tmp_path / "etc/rt/rt.toml").write_text("# mine\n")
    r = _install(tmp_path)
    assert r.returncode == 0 and "exists, kept" in r.stdout
    assert (tmp_path / "etc/rt/rt.toml").read_text() == "# mine\n"
    assert _install(tmp_path, "--channel", "can0; rm -rf /").returncode == 2
    r = subprocess.run([RT, "service", "install", "--root", str(tmp_path), "--exec", "rt"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "absolute" in r.stderr
    dry = tmp_path / "dry"
    r = subprocess.run([RT, "service", "install", "--root", str(dry), "--exec", RT, "--dry-run"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "would write" in r.stdout and not dry.exists()


# --- notify and watchdog against a real notify socket ------------------------------------------
class NotifySocket:
    """An AF_UNIX datagram socket where systemd would listen; records (time, message)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.msgs: list[tuple[float, str]] = []
        self._stop = False
        self.th = threading.Thread(target=self._read, daemon=True)
        self.th.start()

    def _read(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            for line in data.decode().splitlines():
                self.msgs.append((time.monotonic(), line))

    def close(self) -> None:
        self._stop = True
        self.th.join(1)
        self.sock.close()

    def times(self, msg: str) -> list[float]:
        return [t for t, m in self.msgs if m == msg]


def _notify_env(monkeypatch, ns, watchdog_usec="300000"):
    monkeypatch.setenv("NOTIFY_SOCKET", ns.path)
    monkeypatch.setenv("WATCHDOG_USEC", watchdog_usec)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)


def test_supervisor_pings_only_while_ticks_advance(tmp_path, monkeypatch):
    ns = NotifySocket(tmp_path / "notify")
    _notify_env(monkeypatch, ns)                 # pings every 0.1 s
    n = Notifier()
    assert n.enabled and n.watchdog_s == pytest.approx(0.3)
    ticks = {"n": 0, "run": True}
    stop = threading.Event()

    def loop():                                  # a 1 kHz "loop" that can be stalled
        t0 = time.monotonic()
        while not stop.is_set():
            if ticks["run"]:
                ticks["n"] = int((time.monotonic() - t0) * 1000)
            else:
                t0 = time.monotonic() - ticks["n"] / 1000
            time.sleep(0.001)

    lt = threading.Thread(target=loop, daemon=True)
    lt.start()
    log, listener = setup_logging("stderr")
    sup = Supervisor(n, 1000.0, lambda: {"ticks": ticks["n"]}, None, 0, log)
    assert sup.interval_s == pytest.approx(0.1)
    sup.start()
    try:
        time.sleep(1.0)
        before = len(ns.times("WATCHDOG=1"))
        ticks["run"] = False                     # the loop stops ticking
        t_stall = time.monotonic()
        time.sleep(1.0)
        during = [t for t in ns.times("WATCHDOG=1") if t > t_stall + 0.15]
        ticks["run"] = True
        time.sleep(1.0)
    finally:
        sup.halt()
        sup.join(1)
        stop.set()
        listener.stop()
        ns.close()
    after = [t for t in ns.times("WATCHDOG=1") if t > t_stall + 1.3]
    assert before >= 6, ns.msgs                  # about 10 in the first second
    assert during == [], "watchdog pinged while the loop was not ticking"
    assert len(after) >= 4, "pings did not resume"
    assert sup.missed_pings >= 8


def test_supervisor_does_not_ping_a_loop_that_skips_most_deadlines(tmp_path, monkeypatch):
    ns = NotifySocket(tmp_path / "notify")
    _notify_env(monkeypatch, ns)
    n = Notifier()
    log, listener = setup_logging("stderr")
    t = {"n": 0}
    t0 = time.monotonic()

    def snap():                                   # 800 of 1000 ticks a second: below the 90 % asked for
        t["n"] = int((time.monotonic() - t0) * 800)
        return {"ticks": t["n"]}

    sup = Supervisor(n, 1000.0, snap, None, 0, log)
    sup.start()
    time.sleep(0.8)
    sup.halt()
    sup.join(1)
    listener.stop()
    ns.close()
    assert sup.pings == 0 and sup.missed_pings >= 5


def test_notify_under_systemd_without_cysystemd_refuses_to_start(monkeypatch):
    monkeypatch.setitem(sys.modules, "cysystemd", None)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier().enabled                   # outside systemd nothing is needed
    monkeypatch.setenv("NOTIFY_SOCKET", "/run/nothing")
    with pytest.raises(RuntimeError, match="cysystemd is missing"):
        Notifier()


def test_watchdog_interval_follows_systemds_variables():
    from rt.service import watchdog_interval_s

    assert watchdog_interval_s({"WATCHDOG_USEC": "3000000"}) == 3.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}) == 3.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}) is None   # another process's
    assert watchdog_interval_s({}) is None and watchdog_interval_s({"WATCHDOG_USEC": "x"}) is None


def test_rt_run_notifies_systemd_and_a_stopped_process_stops_pinging(tmp_path):
    """The real controller process: READY, WATCHDOG while on time, none while SIGSTOPped, STOPPING."""
    ns = NotifySocket(tmp_path / "notify")
    env = dict(os.environ, NOTIFY_SOCKET=ns.path, WATCHDOG_USEC="600000")   # ping interval 0.2 s
    p = subprocess.Popen([RT, "run", "--interface", "virtual", "--no-diag", "--duration", "14", "--status-every", "1",
                          "--summary-json", str(tmp_path / "s.json")], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not ns.times("READY=1") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ns.times("READY=1"), ns.msgs
        # pings come only while the loop is on time: on a loaded machine the first ones may take a
        # while (a fixed 1.5 s once saw 2 of them), so wait for four, up to 5 s, then stop it
        ready = ns.times("READY=1")[0]
        deadline = time.monotonic() + 5.0
        while len([t for t in ns.times("WATCHDOG=1") if t > ready]) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        p.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(1.5)
        t_cont = time.monotonic()
        p.send_signal(signal.SIGCONT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
        ns.close()
    assert p.returncode == 0, err
    pings = ns.times("WATCHDOG=1")
    ready = ns.times("READY=1")[0]
    assert [m for _, m in ns.msgs][0] == "READY=1"
    assert len([t for t in pings if ready < t < t_stop]) >= 4
    assert not [t for t in pings if t_stop + 0.05 < t < t_cont], "pinged while stopped"
    assert [t for t in pings if t > t_cont + 0.5], "no pings after SIGCONT"
    assert any(m.startswith("STATUS=t ") for _, m in ns.msgs)
    assert ns.msgs[-1][1] == "STOPPING=1"
    s = json.loads((tmp_path / "s.json").read_text())["service"]
    assert s["notify"] and s["watchdog_s"] == pytest.approx(0.6) and s["intervals_not_on_time"] >= 1


# --- the journal ---------------------------------------------------------------------------
JOURNAL_PROBE = r"""
import os, socket, subprocess, sys, json
os.makedirs('/run/systemd/journal', exist_ok=True)
s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
s.bind('/run/systemd/journal/socket')
s.settimeout(0.5)
p = subprocess.run([sys.argv[1], 'run', '--interface', 'virtual', '--no-diag', '--duration', '2.2',
                    '--status-every', '1', '--log', 'journal', '--vehicle-id', 'van-3'], capture_output=True, text=True)
recs = []
while True:
    try:
        d = s.recv(1 << 20)
    except socket.timeout:
        break
    rec, i = {}, 0
    while i < len(d):              # the native protocol: KEY=value\n, or KEY\n<u64 le length><value>\n
        j = d.index(b'\n', i)
        line = d[i:j]
        if b'=' in line:
            k, v = line.split(b'=', 1); rec[k.decode()] = v.decode(); i = j + 1
        else:
            n = int.from_bytes(d[j + 1:j + 9], 'little'); rec[line.decode()] = d[j + 9:j + 9 + n].decode(); i = j + 10 + n
    recs.append(rec)
print(json.dumps({'rc': p.returncode, 'stderr': p.stderr, 'recs': recs}))
"""


@pytest.mark.skipif(subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode != 0,
                    reason="needs a private mount namespace (root) to stand in for journald's socket")
def test_journal_records_carry_structured_fields():
    # a private mount namespace with a tmpfs over /run/systemd: journald's socket path, ours alone
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount --make-rprivate / && mount -t tmpfs tmpfs /run/systemd && "
                        f"exec {PY} -c \"$0\" {RT}", JOURNAL_PROBE], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["rc"] == 0, out["stderr"]
    recs = out["recs"]
    status = [x for x in recs if x.get("MESSAGE", "").startswith("t ")]
    final = [x for x in recs if x.get("MESSAGE", "").startswith("stopped after")]
    assert status and final, [x.get("MESSAGE") for x in recs]
    for x in status + final:
        assert x["PRIORITY"] == "6" and x["SYSLOG_IDENTIFIER"] == "rt" and x["RT_VEHICLE_ID"] == "van-3"
    assert int(status[-1]["RT_TICKS"]) > 500 and "RT_OVERRUNS" in status[-1] and "RT_STALE_MASK" in status[-1]
    assert int(final[0]["RT_TICKS"]) > 1500


def test_a_blocked_log_output_never_blocks_the_logging_thread():
    """A handler stuck for good: records past the queue's bound are dropped and counted, never waited on."""
    import logging

    log, listener = setup_logging("stderr", name="rt-test")
    gate = threading.Event()

    class Stuck(logging.Handler):
        def emit(self, record):
            gate.wait()

    listener.handlers = (Stuck(),)
    t0 = time.perf_counter()
    for i in range(3000):
        log.info("line %d", i)
    dt = time.perf_counter() - t0
    gate.set()
    listener.stop()
    assert dt < 5.0                                # it did not wait for the stuck handler
    assert log.rt_queue_handler.dropped >= 3000 - 1001


# --- rt doctor -------------------------------------------------------------------------------
def _fake_machine(tmp: Path, *, up=True, txq=10, rmem=212992, typ=280) -> Path:
    net = tmp / "sys/class/net/can0"
    net.mkdir(parents=True)
    (net / "type").write_text(f"{typ}\n")
    (net / "flags").write_text("0x41\n" if up else "0x40\n")
    (net / "operstate").write_text("up\n" if up else "down\n")
    (net / "tx_queue_len").write_text(f"{txq}\n")
    (tmp / "proc/sys/net/core").mkdir(parents=True)
    (tmp / "proc/sys/net/core/rmem_max").write_text(f"{rmem}\n")
    cs = tmp / "sys/devices/system/clocksource/clocksource0"
    cs.mkdir(parents=True)
    (cs / "current_clocksource").write_text("hpet\n")
    return tmp


def _can_details(rate=500000, state="ERROR-ACTIVE", restart=0):
    return lambda ch: {"linkinfo": {"info_kind": "can", "info_data": {
        "bittiming": {"bitrate": rate}, "state": state, "restart_ms": restart}}}


def _by_name(checks):
    return {c.name: c for c in checks}


def test_doctor_reports_what_a_gateway_is_missing(tmp_path):
    cfg = load_config(example_config("defender110"))          # socketcan can0, diagnostics on
    root = _fake_machine(tmp_path, up=False, txq=10, rmem=212992)
    c = _by_name(run_checks(cfg, root, ip_details=_can_details(rate=500000, state="BUS-OFF", restart=0)))
    assert c["interface"].status == "fail" and "ip link set can0 up" in c["interface"].fix
    assert c["bitrate"].status == "warn" and "bitrate 1000000" in c["bitrate"].fix
    assert c["can_state"].status == "fail"
    assert c["restart_ms"].status == "warn"
    assert c["txqueuelen"].status == "warn"
    assert c["rmem_max"].status == "warn" and "rmem_max=1048576" in c["rmem_max"].fix
    assert c["clocksource"].status == "warn"


def test_doctor_passes_a_ready_gateway(tmp_path):
    cfg = load_config(example_config("defender110"))
    root = _fake_machine(tmp_path, up=True, txq=128, rmem=1 << 20)
    (root / "sys/devices/system/clocksource/clocksource0/current_clocksource").write_text("tsc\n")
    c = _by_name(run_checks(cfg, root, ip_details=_can_details(rate=1000000, restart=100)))
    for name in ("interface", "bitrate", "can_state", "restart_ms", "txqueuelen", "rmem_max", "clocksource", "dbc",
                 "vehicle"):
        assert c[name].status == "ok", (name, c[name])


def test_doctor_says_when_the_warnings_run_on_another_vehicles_numbers(tmp_path):
    """The built-in defaults: no CG height and an uncalibrated map with defaulted keys, a warning
    naming them; the example config gives both."""
    from rt.config import ControllerConfig
    v = _by_name(run_checks(ControllerConfig(), _fake_machine(tmp_path), ip_details=lambda ch: None))["vehicle"]
    assert v.status == "warn" and "no cg_height_m" in v.detail and "uncalibrated" in v.detail, v
    assert "roll_centre_front_m" in v.detail and "cg_height_m" in v.fix, v
    assert "time to lift is 'linear'" in v.detail, v               # auto on a map without its scale
    pinned = dataclasses.replace(ControllerConfig(), stability=dataclasses.replace(
        ControllerConfig().stability, ttl_model="trend"))
    p = _by_name(run_checks(pinned, _fake_machine(tmp_path / "pinned"), ip_details=lambda ch: None))["vehicle"]
    assert p.status == "warn" and "time to lift" not in p.detail, p  # asked for: not the doctor's to say


def test_doctor_names_a_non_can_interface(tmp_path):
    cfg = load_config(example_config("defender110"))
    c = _by_name(run_checks(cfg, _fake_machine(tmp_path, typ=1), ip_details=lambda ch: None))
    assert c["interface"].status == "fail" and "not a CAN interface" in c["interface"].detail


def test_doctor_command_json_and_exit_status_on_this_machine():
    ok = subprocess.run([RT, "doctor", "--interface", "virtual", "--json"], capture_output=True, text=True)
    rep = json.loads(ok.stdout)
    assert rep["schema"] == "rt.doctor/1" and ok.returncode == (0 if rep["ok"] else 1)
    assert {c["name"] for c in rep["checks"]} >= {"config", "pipeline", "dbc", "sched_fifo", "clocksource"}
    # this kernel has no SocketCAN (and no vcan9): a clear failure with the fix, exit 1
    bad = subprocess.run([RT, "doctor", "--interface", "socketcan", "--channel", "vcan9", "--json"],
                         capture_output=True, text=True)
    rep = json.loads(bad.stdout)
    c = {x["name"]: x for x in rep["checks"]}
    assert bad.returncode == 1 and not rep["ok"]
    assert c["interface"]["status"] == "fail" and "ip link add dev vcan9 type vcan" in c["interface"]["fix"]
    strict = subprocess.run([RT, "doctor", "--interface", "virtual", "--strict"], capture_output=True, text=True)
    assert strict.returncode == 1 and "WARN" in strict.stdout        # sched_fifo 0 is a warning here
    typo = subprocess.run([RT, "doctor", "--config", "/nonexistent.toml", "--json"], capture_output=True, text=True)
    assert typo.returncode == 1 and json.loads(typo.stdout)["checks"][0]["status"] == "fail"


def test_doctor_sees_a_zenoh_listen_endpoint_in_use(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(f'[diagnostics]\nenabled = true\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                        f'connect = ["tcp/127.0.0.1:{port}"]\n')
    try:
        c = _by_name(run_checks(load_config(cfg_path), tmp_path))
    finally:
        s.close()
    assert c["zenoh_listen"].status == "fail"
    assert c["zenoh_connect"].status == "ok"
