"""One rule at the input edge: every accepted frame's values pass the same checks, whatever its counter says.

The case that blinded the monitor (issue 13): a STRUT_FL frame whose alive counter skips
(one frame lost) and whose force is "not available".  It used to be accepted without the
finite check, its NaN entered the monitor's filters for good, and the level read `none`.
"""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from rt.drivers.codec import Codec, MessageCodec, SignalCodec
from rt.drivers.inputs import InputFault, InputGroup
from rt.stability.warnings import Level

from test_can_runtime import _drive

DATA = pathlib.Path(__file__).parent / "data"


def _strut():
    c = Codec()["STRUT_FL"]
    return c, InputGroup(c, 10.0, ("STRUT_FORCE", "AZ_BODY"))


def _frame(c, force, counter):
    return c.encode([force, 0.001, 9.81, 9.81], counter=counter)


@pytest.mark.parametrize("skip", [False, True], ids=["counter ok", "counter skipped"])
def test_a_not_available_required_signal_makes_the_group_invalid_at_once(skip):
    c, g = _strut()
    for k in range(5):
        g.on_frame(_frame(c, 5000.0 + k, k), k * 1e-3)
        g.update(k * 1e-3)
    assert g.valid and g.values[0] == 5004.0
    g.on_frame(_frame(c, math.nan, 6 if skip else 5), 5e-3)       # 6: frame 5 was lost on the way
    assert not g.update(5e-3)                                     # invalid in the same tick
    assert g.values[0] == 5004.0                                  # the NaN never entered
    n = g.counts()
    assert n["not_available"] == 1 and n["rejected"] == 1 and n["invalid_events"] == 1
    assert n["bad_counter"] == (1 if skip else 0)
    assert g.faults & InputFault.NOT_FINITE
    # recovery: the bad count decays and three good frames in a row restart it
    t, ctr = 6e-3, (7 if skip else 6)
    for _ in range(3):
        g.on_frame(_frame(c, 5100.0, ctr & 0xF), t)
        g.update(t)
        t += 1e-3
        ctr += 1
    assert g.valid and g.values[0] == 5100.0 and g.counts()["recoveries"] == 1


def _ranged_codec():
    # a signal whose DBC range ([-100, 100]) is narrower than its 12-bit field (+-2047)
    sig = [SignalCodec("REQ", 0, 12, True, 1.0, 0.0, -100.0, 100.0, "", -2048),
           SignalCodec("OPT", 16, 12, True, 1.0, 0.0, -100.0, 100.0, "", -2048)]
    return MessageCodec(0x300, "RANGED", 4, 0.001, sig)


def test_out_of_range_values_reject_a_required_signal_and_blank_an_optional_one():
    mc = _ranged_codec()
    g = InputGroup(mc, 10.0, ("REQ",))
    for k in range(4):
        g.on_frame(bytes([10, 0, 20, 0]), k * 1e-3)
        g.update(k * 1e-3)
    assert g.valid and g.values == [10.0, 20.0]
    g.on_frame(bytes([10, 0, 0xF4, 0x01]), 4e-3)                 # OPT = 500: outside, optional
    assert g.update(4e-3) and g.values[0] == 10.0 and math.isnan(g.values[1])
    g.on_frame(bytes([0xF4, 0x01, 20, 0]), 5e-3)                 # REQ = 500: outside, required
    assert not g.update(5e-3) and g.values[0] == 10.0
    n = g.counts()
    assert n["out_of_range"] == 2 and n["rejected"] == 1 and n["invalid_events"] == 1


def _lost_then_not_available(t_bad):
    def edit(ft):
        idx = np.flatnonzero(ft.ids == 0x100)
        j = idx[np.searchsorted(ft.t_s[idx], t_bad)]
        c = Codec()["STRUT_FL"]
        vals = [0.0] * len(c.signals)
        c.decode_into(ft.payload(j), vals)
        vals[c.index["STRUT_FORCE"]] = math.nan
        nxt = c.counter_of(ft.payload(j))
        bad = np.frombuffer(c.encode(vals, counter=(nxt + 1) & 0xF), dtype=np.uint8)
        ft.data[j, : bad.size] = bad              # frame j carries the next counter (one lost) and n/a force
        return ft
    return edit


def test_the_issue_frame_makes_the_level_invalid_within_one_tick_and_the_outputs_recover():
    from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar
    from rt.logio import read_log
    from rt.runtime import Controller
    from rt.tools.replay.encode import encode_log
    from rt.tools.replay.lockstep import run_lockstep

    from test_can_runtime import _series

    t_bad = 12.0
    _, clean, clean_out = _drive("lap_30s")
    log = read_log(DATA / "lap_30s.csv.gz")
    ft = _lost_then_not_available(t_bad)(encode_log(log, Codec()))
    j_bad = np.flatnonzero((ft.ids == 0x100) & (ft.t_s >= t_bad))[0]
    ctrl = Controller(ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar),
                                       bus=BusConfig(interface="virtual", channel="test-input-faults")))
    levels: list[tuple[float, int]] = []
    ref = Codec()
    out = []

    def on_output(t, m):
        from test_can_runtime import OUT_IDS
        name = OUT_IDS.get(m.arbitration_id)
        if name is not None:
            vals = [0.0] * len(ref[name].signals)
            ref[name].decode_into(bytes(m.data), vals)
            out.append((t, name, dict(zip(ref[name].names, vals)), 0))

    run_lockstep(ctrl, ft, on_output, on_tick=lambda t: levels.append((t, int(ctrl.pipe.result.stability.level))))
    ctrl.close()
    s = ctrl.summary()
    assert s["inputs"]["STRUT_FL"]["not_available"] == 1 and s["inputs"]["STRUT_FL"]["invalid_events"] == 1
    # the tick that drains the bad frame already says INVALID
    t_tick, lvl = next((t, v) for t, v in levels if t >= ft.t_s[j_bad] - 1e-9)
    assert lvl == int(Level.INVALID), (t_tick, lvl)
    # nothing non-finite on the bus, and from 1 s after the bad frame on, the clean run's outputs
    for name, sig in (("STABILITY", "LTR"), ("NORMAL_FORCES", "FZ_FL"), ("ESTIMATES_MASS", "SPRUNG_MASS")):
        t1, v1 = _series(out, name, sig)
        t0, v0 = _series(clean_out, name, sig)
        late = t1 >= t_tick + 1.0
        assert np.array_equal(t1, t0)
        assert np.isfinite(v1[late]).all(), (name, sig)
        # within 1, 2 and 5 steps of each signal's scale on the bus (0.01, 10 N, 0.1 kg), counted in
        # steps: in floating point two LTR codes one step apart differ by 0.010000000000000009
        lsb, steps = {"LTR": (0.01, 1), "FZ_FL": (10.0, 2), "SPRUNG_MASS": (0.1, 5)}[sig]
        diff = int(np.max(np.round(np.abs(v1[late] - v0[late]) / lsb)))
        assert diff <= steps, (name, sig, diff)
    t1, lv1 = _series(out, "STABILITY", "ROLLOVER_LEVEL")
    _, lv0 = _series(clean_out, "STABILITY", "ROLLOVER_LEVEL")
    assert np.array_equal(lv1[t1 >= t_tick + 1.0], lv0[t1 >= t_tick + 1.0])


def test_an_exception_in_a_tick_is_caught_counted_and_makes_the_outputs_invalid_until_a_clean_tick():
    from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar
    from rt.logio import read_log
    from rt.runtime import Controller
    from rt.tools.replay.encode import encode_log
    from rt.tools.replay.lockstep import run_lockstep

    log = read_log(DATA / "lap_30s.csv.gz")
    ft = encode_log(log, Codec())
    ctrl = Controller(ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar),
                                       bus=BusConfig(interface="virtual", channel="test-tick-raises")))
    real = ctrl.pipe.step_in_place
    calls = {"n": 0}

    def flaky(*a, **kw):                 # raises on 3 steps in a row at 15 s
        calls["n"] += 1
        if 15000 <= calls["n"] < 15003:
            raise FloatingPointError("injected")
        return real(*a, **kw)

    ctrl.pipe.step_in_place = flaky
    ref = Codec()
    levels = []

    def on_output(t, m):
        if m.arbitration_id == 0x080:
            vals = [0.0] * len(ref["STABILITY"].signals)
            ref["STABILITY"].decode_into(bytes(m.data), vals)
            levels.append((t, int(vals[ref["STABILITY"].index["ROLLOVER_LEVEL"]])))

    run_lockstep(ctrl, ft, on_output, t_end_s=20.0)           # no exception escapes
    ctrl.close()
    s = ctrl.summary()
    assert s["tick_errors"] == 3 and "FloatingPointError: injected" in s["first_tick_error"]
    # the first STABILITY frame after the failing ticks says INVALID, the ones before and later do not
    after = [v for t, v in levels if t > 14.999 + 3e-3][:1]
    assert after and after[0] == int(Level.INVALID)
    assert all(v != int(Level.INVALID) for t, v in levels if 10.0 < t < 14.99)
    assert all(v != int(Level.INVALID) for t, v in levels if 15.1 < t)


def test_the_pipeline_gets_the_measured_step_after_an_overrun():
    from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar
    from rt.logio import read_log
    from rt.runtime import Controller
    from rt.tools.replay.encode import encode_log
    from rt.tools.replay.lockstep import run_lockstep

    log = read_log(DATA / "lap_30s.csv.gz")
    ctrl = Controller(ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar),
                                       bus=BusConfig(interface="virtual", channel="test-dt")))
    real = ctrl.pipe.step_in_place
    dts = []

    def spy(az, disp, dt, ok, yaw, speed):
        dts.append(dt)
        return real(az, disp, dt, ok, yaw, speed)

    ctrl.pipe.step_in_place = spy
    run_lockstep(ctrl, encode_log(log, Codec()), t_end_s=1.0)
    assert set(dts) == {0.001}                          # on time: the nominal step, exactly
    ctrl.tick(1.004)                                    # three deadlines skipped
    ctrl.tick(1.005)
    ctrl.tick(2.0)                                      # a stall past 0.25 s: taken as one nominal step
    ctrl.close()
    assert dts[-3:] == [pytest.approx(0.004), pytest.approx(0.001), 0.001]


def test_a_tick_that_raises_after_it_was_counted_is_counted_once():
    """An exception in the diagnostics hook (after the tick is counted) does not count the tick twice."""
    from rt.config import BusConfig, ControllerConfig
    from rt.runtime import Controller

    ctrl = Controller(ControllerConfig(bus=BusConfig(interface="virtual", channel="test-tick-count")))

    class _Diag:
        def on_tick(self, k):
            if k % 10 == 0:
                raise RuntimeError("publisher broke")

    ctrl.diag = _Diag()
    for k in range(100):
        ctrl.tick(k * 1e-3)
    ctrl.close()
    assert ctrl.stats.ticks == 100 and ctrl.stats.tick_errors == 10
