"""DBC contract, codec against cantools, input validity and the bus link's error handling."""
from __future__ import annotations

import errno
import pathlib
import math
import re
import socket
import time

import can
import numpy as np
import pytest

from rt.config import BusConfig, ConfigError, load_config
from rt.drivers.bus import BusLink, set_rcvbuf, socket_drops
from rt.drivers.busload import frame_bits_worst, total_load
from rt.drivers.codec import Codec, RxStatus, crc8_j1850
from rt.drivers.inputs import InputFault, InputGroup
from rt.drivers.logmap import SIGNAL_COLUMNS
from rt.logio import read_log
from rt.tools.replay.encode import encode_log
from rt.tools.sim.vehicle import Sensors as SensorConfig

DATA = pathlib.Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def codec():
    return Codec()


# --- the DBC ------------------------------------------------------------------------------
def test_every_message_is_cyclic_protected_and_opendbc_named(codec):
    for m in codec.db.messages:
        assert m.cycle_time and m.cycle_time > 0, m.name
        assert re.fullmatch(r"[A-Z][A-Z0-9_]*", m.name), m.name
        names = [s.name for s in m.signals]
        assert "COUNTER" in names and "CHECKSUM" in names, m.name     # all are sensor or safety frames
        for s in m.signals:
            assert re.fullmatch(r"[A-Z][A-Z0-9_]*", s.name), s.name
    level = codec.db.get_message_by_name("STABILITY").get_signal_by_name("ROLLOVER_LEVEL")
    assert {str(v) for v in level.choices.values()} == {"NONE", "CAUTION", "WARNING", "CRITICAL", "INVALID"}


def test_bus_load_with_worst_case_stuffing_is_within_budget(codec):
    assert frame_bits_worst(8) == 135 and frame_bits_worst(0) == 55        # Davis et al. 2007, eq. 3
    assert total_load(codec, 1_000_000) <= 0.70
    assert total_load(codec, 500_000) > 1.0                                 # why the bus runs at 1 Mbit/s


def test_quantisation_stays_below_sensor_noise(codec):
    # uniform quantisation error has RMS = resolution / sqrt(12); compare with the noise the
    # simulated sensors have (tools/sim/vehicle.py SensorConfig defaults)
    sc = SensorConfig()
    noise = {"STRUT_FORCE": sc.strut_force_noise_N, "STRUT_DISP": sc.strut_disp_noise_m,
             "AZ_BODY": sc.accel_noise_mps2, "AZ_UNSPRUNG": sc.accel_noise_mps2, "AX": sc.imu_noise_mps2,
             "AY": sc.imu_noise_mps2, "AZ": sc.imu_noise_mps2, "YAW_RATE": sc.gyro_noise_radps,
             "ROLL_RATE": sc.gyro_noise_radps, "PITCH_RATE": sc.gyro_noise_radps}
    for msg in SIGNAL_COLUMNS:
        for s in codec[msg].signals:
            if s.name in noise:
                assert s.scale / math.sqrt(12) < 0.5 * noise[s.name], (msg, s.name)


# --- codec --------------------------------------------------------------------------------
def test_crc8_sae_j1850_check_value():
    assert crc8_j1850(b"123456789") == 0x4B                  # the published check value


def test_decode_and_encode_match_cantools_on_random_frames(codec):
    rng = np.random.default_rng(7)
    for mc in codec.by_id.values():
        m = codec.db.get_message_by_frame_id(mc.frame_id)
        out = [0.0] * len(mc.signals)
        for _ in range(200):
            vals = {s.name: float(rng.uniform(s.minimum, s.maximum)) for s in mc.signals}
            data = mc.encode([vals[n] for n in mc.names])
            assert mc.decode_into(data, out) in (RxStatus.OK, RxStatus.BAD_COUNTER)
            ref = m.decode(data, decode_choices=False)
            for i, s in enumerate(mc.signals):
                assert out[i] == pytest.approx(ref[s.name], abs=1e-9), (mc.name, s.name)
                assert abs(out[i] - vals[s.name]) <= 0.5 * s.scale + 1e-9
            ref_bytes = m.encode({**{s.name: out[i] for i, s in enumerate(mc.signals)},
                                  "COUNTER": ref["COUNTER"], "CHECKSUM": ref["CHECKSUM"]})
            assert ref_bytes == data


def test_not_available_round_trips_as_nan_and_unrepresentable_nan_is_refused(codec):
    mc = codec["STRUT_FL"]
    out = [0.0] * 4
    data = mc.encode([5000.0, math.nan, 9.81, math.nan])
    assert mc.decode_into(data, out) == RxStatus.OK
    assert out[0] == 5000.0 and math.isnan(out[1]) and math.isnan(out[3])
    with pytest.raises(ValueError, match="not available"):
        codec["CONTROLLER_STATUS"].encode([math.nan, 0, 0, 0])
    sat = mc.saturated
    mc.encode([1e6, 0.0, 9.81, 0.0])
    assert mc.saturated == sat + 1                           # clamped and counted, not wrapped


def test_crc_counter_and_dlc_faults_are_told_apart(codec):
    mc = codec["IMU_MOTION"]
    mc.reset_rx()
    out = [0.0] * 3
    f0, f1, f2 = (mc.encode([0.1, 0.2, 0.0], counter=c) for c in (0, 1, 3))
    assert mc.decode_into(f0, out) == RxStatus.OK
    assert mc.decode_into(f1, out) == RxStatus.OK
    assert mc.decode_into(f1, out) == RxStatus.STUCK_COUNTER
    assert mc.decode_into(f2, out) == RxStatus.BAD_COUNTER
    bad = bytearray(f2)
    bad[0] ^= 0x01
    assert mc.decode_into(bytes(bad), out) == RxStatus.BAD_CRC
    assert mc.decode_into(f2[:7], out) == RxStatus.BAD_DLC


def test_vectorised_log_encoding_equals_frame_by_frame(codec):
    log = read_log(DATA / "fishhook.csv.gz")
    ft = encode_log(log, codec)
    seen: dict[int, int] = {}
    ref = Codec()
    for i in range(0, 3000):
        fid = int(ft.ids[i])
        mc = ref.by_id[fid]
        out = [0.0] * len(mc.signals)
        assert codec.by_id[fid].decode_into(ft.payload(i), out) in (RxStatus.OK, RxStatus.BAD_COUNTER)
        k = seen.get(fid, 0)
        seen[fid] = k + 1
        assert mc.encode(out, counter=k & 0xF) == ft.payload(i)
    # held, not zeroed: the first IMU frame carries the first logged sample
    assert np.isfinite(ft.t_s).all() and (np.diff(ft.t_s) >= 0).all()
    assert not ft.saturated


# --- input validity -----------------------------------------------------------------------
def _group(codec, stale_factor=10.0):
    return InputGroup(codec["STRUT_FL"], stale_factor, ("STRUT_FORCE", "AZ_BODY"))


def test_input_group_start_continue_and_stale(codec):
    g = _group(codec)
    mc = g.codec
    frames = [mc.encode([5000.0 + k, 0.0, 9.8, 9.8], counter=k & 0xF) for k in range(40)]
    t = 0.0
    for k in range(2):
        g.on_frame(frames[k], t)
        assert not g.update(t)                       # start needs 3 good frames in a row
        t += 0.001
    g.on_frame(frames[2], t)
    assert g.update(t) and g.values[0] == 5002.0
    assert not g.update(t + 0.0105)                  # older than 10 cycle times: stale
    assert g.faults & InputFault.STALE and g.n_invalid_events == 1
    for k in range(3, 6):
        t += 0.001
        g.on_frame(frames[k], t)
    assert g.update(t) and g.n_recoveries == 1 and not g.faults & InputFault.STALE


def test_bad_frames_are_rejected_and_saturate_into_invalid_with_hysteresis(codec):
    g = _group(codec)
    mc = g.codec
    t = 0.0
    k = 0
    for k in range(5):
        g.on_frame(mc.encode([100.0 * k, 0.0, 9.8, 9.8], counter=k), t)
        t += 0.001
    assert g.update(t)
    good = g.values[0]
    corrupt = bytearray(mc.encode([1.0, 0.0, 9.8, 9.8], counter=5))
    corrupt[1] ^= 0x40
    for _ in range(5):
        g.on_frame(bytes(corrupt), t)
    assert g.values[0] == good and g.n_bad_crc == 5 and g.n_rejected == 5
    assert not g.update(t)                          # five bad frames: invalid although fresh
    c = 5
    for j in range(4):                              # bad counter 5 -> 1: still invalid (hysteresis)
        g.on_frame(mc.encode([7.0, 0.0, 9.8, 9.8], counter=c), t)
        c += 1
        assert not g.update(t)
    g.on_frame(mc.encode([8.0, 0.0, 9.8, 9.8], counter=c), t)
    assert g.update(t) and g.values[0] == 8.0
    # a required signal "not available" is a rejected frame, not a zero
    g.on_frame(mc.encode([math.nan, 0.0, 9.8, 9.8], counter=c + 1), t)
    assert g.values[0] == 8.0 and g.n_not_finite == 1


# --- bus link -----------------------------------------------------------------------------
class _FlakyBus(can.BusABC):
    """A bus whose send fails in scripted ways, and whose receive queue is scripted."""

    def __init__(self, send_errors=(), rx=()):
        super().__init__(channel="flaky")
        self.send_errors = list(send_errors)
        self.rx = list(rx)
        self.sent = []

    def send(self, msg, timeout=None):
        if self.send_errors:
            e = self.send_errors.pop(0)
            if e is not None:
                raise e
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        if self.rx:
            return self.rx.pop(0), False
        return None, False

    def shutdown(self):
        super().shutdown()


def test_send_retries_no_buffer_space_then_drops_and_counts():
    enobufs = can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available", errno.ENOBUFS)
    bus = _FlakyBus([enobufs, None, enobufs, enobufs, enobufs])
    link = BusLink(BusConfig(tx_retries=2), bus=bus)
    msg = can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False)
    assert link.send(msg)                    # failed once, retried, sent
    assert not link.send(msg)                # failed three times: dropped
    assert link.stats.tx_frames == 1 and link.stats.tx_retries == 3 and link.stats.tx_dropped == 1
    assert link.up                           # no buffer space is not "interface down"


def test_interface_down_reconnects_with_backoff(monkeypatch):
    down = can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)
    bus = _FlakyBus([down])
    link = BusLink(BusConfig(reconnect_min_s=0.1, reconnect_max_s=0.4), bus=bus)
    attempts = []

    def fake_make_bus(cfg, rx_ids):
        attempts.append(1)
        if len(attempts) < 3:
            raise OSError(errno.ENODEV, "No such device")
        return _FlakyBus()

    monkeypatch.setattr("rt.drivers.bus.make_bus", fake_make_bus)
    clock = [1000.0]
    link._clock = lambda: clock[0]            # the link's monotonic clock, stepped by hand
    msg = can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False)
    assert not link.send(msg) and not link.up and link.stats.down_events == 1
    # the controller's time (scaled or synthetic) plays no part: the backoff is wall time
    link.service(0.0)                        # still inside the first backoff: no attempt
    assert attempts == []
    for t, n in ((0.11, 1), (0.2, 1), (0.32, 2), (0.5, 2), (0.73, 3)):
        clock[0] = 1000.0 + t                # attempt 1 fails -> 0.2 s, attempt 2 fails -> 0.4 s
        link.service(123456.0)
        link.settle()                        # the attempt runs on its own thread, never in the tick
        assert len(attempts) == n, t
    assert not link.up                       # the tick adopts the new bus on its next look
    link.service(123456.0)
    assert link.up
    assert link.stats.reconnect_attempts == 3 and link.stats.reconnects == 1
    assert link.send(msg)


class _RawSock:
    """Stands in for a non-blocking SocketCAN raw socket: 16-byte struct can_frame per recv."""

    def __init__(self, frames):
        self.frames = list(frames)

    def recv(self, n):
        if not self.frames:
            raise BlockingIOError
        return self.frames.pop(0)


def _can_frame(can_id: int, data: bytes) -> bytes:
    return can_id.to_bytes(4, "little") + bytes([len(data), 0, 0, 0]) + data.ljust(8, b"\0")


def test_raw_socketcan_path_skips_a_burst_of_error_frames_and_flags_extended_ids():
    err, eff = 0x20000000, 0x80000000
    burst = [_can_frame(err | 0x004, bytes(8))] * 5000 + [_can_frame(err | 0x040, bytes(8))]
    link = BusLink(BusConfig(), bus=_FlakyBus())
    link._raw = _RawSock(burst + [_can_frame(0x100, b"\x01\x02"), _can_frame(eff | 0x100, b"\x03")])
    assert link.recv_nowait() == (0x100, b"\x01\x02")         # no recursion through 5001 error frames
    assert link.stats.rx_error_frames == 5001 and link.stats.rx_bus_off == 1
    assert link.recv_nowait() == (0x80000100, b"\x03")         # extended: never matches a standard ID
    assert link.recv_nowait() is None
    link.close()


def test_error_frames_are_counted_and_bus_off_told_apart():
    err = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8))
    busoff = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    data = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    link = BusLink(BusConfig(), bus=_FlakyBus(rx=[err, busoff, data]))
    m = link.recv_nowait()
    assert m is not None and m[0] == 0x100
    assert link.stats.rx_error_frames == 2 and link.stats.rx_bus_off == 1
    assert link.recv_nowait() is None
    link.close()


def _overflowed_socket(n: int = 200):
    """A loopback UDP socket with the smallest receive buffer, sent ``n`` datagrams it cannot all
    hold (the kernel's drop count is the same ``sk_drops`` a SocketCAN raw socket keeps)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    set_rcvbuf(rx, 1)
    rx.bind(("127.0.0.1", 0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(n):
            tx.sendto(bytes(16), rx.getsockname())
    time.sleep(0.05)                       # loopback delivery runs in softirq: let it finish
    return rx


def _queued(sock) -> int:
    sock.setblocking(False)
    k = 0
    while True:
        try:
            sock.recv(64)
        except BlockingIOError:
            return k
        k += 1


def test_socket_drops_counts_what_a_full_receive_buffer_lost():
    rx = _overflowed_socket(200)
    try:
        d = socket_drops(rx)
        q = _queued(rx)
        assert d is not None and d > 0 and d + q == 200, (d, q)
        assert set_rcvbuf(rx, 1 << 16) > 2 * 2304        # the granted size is what is reported
    finally:
        rx.close()
    assert socket_drops(object()) is None                # not a socket: the kernel does not say


def test_link_reports_the_kernels_drops_summed_over_reconnects(monkeypatch):
    """Drops on the socket a reconnect closed still count, and the count survives close()."""
    a, b = _overflowed_socket(200), _overflowed_socket(100)
    try:
        da, db = socket_drops(a), socket_drops(b)
        bus = _FlakyBus([can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)])
        bus.socket = a
        link = BusLink(BusConfig(interface="virtual", reconnect_min_s=0.0), bus=bus)
        assert link.report()["rx_kernel_dropped"] == da
        second = _FlakyBus()
        second.socket = b
        monkeypatch.setattr("rt.drivers.bus.make_bus", lambda cfg, rx_ids: second)
        assert not link.send(can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False))
        link.service()
        link.settle()
        link.service()
        assert link.bus is second
        assert link.report()["rx_kernel_dropped"] == da + db
        link.close()
        assert link.report()["rx_kernel_dropped"] == da + db
    finally:
        a.close()
        b.close()


# --- config -------------------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ("[bus]\ninterface = 'slcan'\n", r"bus.interface = 'slcan': must be one of socketcan, virtual, udp_multicast"),
    ("[bus]\nchanel = 'can0'\n", r"bus.chanel: unknown key"),
    ("[loop]\nrate_hz = 0\n", r"loop.rate_hz = 0.0: must be a number in \[1, 5000\]"),
    ("[loop]\ngc_freeze = 1\n", r"loop.gc_freeze = 1: must be true or false"),
    ("[loop]\ncpu_affinity = 'all'\n", r"loop.cpu_affinity = 'all': must be a list of integers"),
    ("[bus]\ntx_retries = 1.5\n", r"bus.tx_retries = 1.5: must be an integer"),
])
def test_bus_and_loop_config_errors_name_key_value_and_range(tmp_path, text, match):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_shipped_example_config_loads_and_matches_the_simulator_vehicle():
    from pathlib import Path

    from rt.tools.sim.vehicle import load_vehicle
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "defender110.toml")
    v = load_vehicle()
    assert cfg.bus.interface == "socketcan" and cfg.loop.rate_hz == 1000.0 and cfg.estimator.dt_s == 0.001
    assert cfg.vehicle.wheelbase_m == pytest.approx(v.wheelbase_m)
    assert cfg.mapping.coef and cfg.mapping.source != "dissertation Table 9.1"


def test_a_reconnect_that_blocks_never_holds_the_tick(monkeypatch):
    """make_bus stuck for a second (a driver waiting on a device): service() returns at once."""
    import threading
    import time

    down = can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)
    link = BusLink(BusConfig(reconnect_min_s=0.001), bus=_FlakyBus([down]))
    gate = threading.Event()

    def slow_make_bus(cfg, rx_ids):
        gate.wait(5.0)
        return _FlakyBus()

    monkeypatch.setattr("rt.drivers.bus.make_bus", slow_make_bus)
    msg = can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False)
    assert not link.send(msg)
    time.sleep(0.01)
    worst = 0.0
    for _ in range(50):
        t0 = time.perf_counter()
        link.service(0.0)
        worst = max(worst, time.perf_counter() - t0)
        time.sleep(0.001)
    assert worst < 0.05 and not link.up and link.stats.reconnect_attempts == 1
    gate.set()
    link.settle()
    link.service(0.0)
    assert link.up and link.stats.reconnects == 1
    link.close()
