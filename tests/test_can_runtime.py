"""The controller end to end over python-can's in-process virtual bus (lockstep, no clock).

Given a simulated drive encoded frame by frame at each message's cycle time, when the
controller runs tick by tick, then its output frames carry the estimates ``rt analyze``
finds on the same log, warnings come before the wheel lifts, counters advance and
CRCs check, stale inputs flip their status bits and recover, and garbage is counted.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import pathlib

import can
import numpy as np
import pytest

from rt.cli import main
from rt.config import BusConfig, ControllerConfig, vehicle_from_sidecar
from rt.drivers.codec import Codec, RxStatus
from rt.logio import read_log
from rt.runtime import OUTPUT_PHASE_S, STALE_BITS, Controller
from rt.stability.warnings import Level
from rt.tools.analysis.analyze import run_pipeline
from rt.tools.replay.encode import encode_log
from rt.tools.replay.lockstep import run_lockstep

DATA = pathlib.Path(__file__).parent / "data"
_chan = itertools.count()
OUT_IDS = {Codec()[n].frame_id: n for n in OUTPUT_PHASE_S}      # the runtime's output frames, by CAN ID


def _config(log):
    # a channel of its own per controller: virtual buses with one name share frames
    return ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar),
                            bus=BusConfig(interface="virtual", channel=f"test-rt-{next(_chan)}"))


def _drive(name, frames_edit=None, inject=None, t_end_s=None, vehicle=None, on_tick=None):
    log = read_log(DATA / f"{name}.csv.gz")
    codec = Codec()
    ft = encode_log(log, codec)
    if frames_edit is not None:
        ft = frames_edit(ft)
    cfg = _config(log)
    if vehicle is not None:
        cfg = dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, **vehicle))
    ctrl = Controller(cfg, codec=codec)
    ref = Codec()                          # an independent decoder, as another ECU on the bus
    out: list[tuple[float, str, dict, int]] = []

    def on_output(t, m):
        if on_tick is not None:
            on_tick(t, ctrl)
        name = OUT_IDS.get(m.arbitration_id)
        if name is None:
            return
        mc = ref[name]
        vals = [0.0] * len(mc.signals)
        st = mc.decode_into(bytes(m.data), vals)
        d = dict(zip(mc.names, vals))
        d["_heights"] = ctrl.pipe.result.estimate.mean[4:9].copy()      # what the frame was built from
        d["_friction"] = ctrl.pipe.result.estimate.mean[12:16].copy()
        d["_friction_std"] = float(ctrl.pipe.result.estimate.std[12:16].max())
        d["_friction_conv"] = int(ctrl.pipe.result.estimate.converged[12:16].all())
        out.append((t, name, d, st))

    run_lockstep(ctrl, ft, on_output, t_end_s=t_end_s, inject=inject)
    ctrl.close()
    return log, ctrl, out


def _series(out, name, sig):
    t = np.array([o[0] for o in out if o[1] == name])
    v = np.array([o[2][sig] for o in out if o[1] == name])
    return t, v


@pytest.fixture(scope="module")
def lap():
    return _drive("lap_30s")


@pytest.fixture(scope="module")
def fishhook():
    return _drive("fishhook")


def test_estimates_on_the_bus_match_rt_analyze_on_the_same_log(lap):
    log, ctrl, out = lap
    run, _ = run_pipeline(log, ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar)), every=10)
    _, m = _series(out, "ESTIMATES_MASS", "SPRUNG_MASS")
    _, a = _series(out, "ESTIMATES_MASS", "CG_A")
    _, l_ = _series(out, "ESTIMATES_MASS", "CG_L")
    # tolerance: the frames quantise the sensors (force 1 N, accel 0.02-0.05 m/s^2, IMU
    # 0.001 m/s^2) and the controller starts 3 frames later (its input start condition)
    assert m[-1] == pytest.approx(run.geometry["sprung_mass_kg"][-1], rel=0.002)
    assert a[-1] == pytest.approx(run.geometry["a_m"][-1], abs=0.005)
    assert l_[-1] == pytest.approx(run.geometry["l_m"][-1], abs=0.005)
    truth = log.truth()
    assert m[-1] == pytest.approx(truth["sprung_mass_kg"], rel=0.03)
    _, valid = _series(out, "ESTIMATES_MASS", "ESTIMATES_VALID")
    assert valid[-1] == 1
    geo = [o[2] for o in out if o[1] == "ESTIMATES_GEOMETRY"]
    names = ("ROLL_CENTRE_FL", "ROLL_CENTRE_FR", "ROLL_CENTRE_R", "PITCH_CENTRE_F", "PITCH_CENTRE_R")
    for g in geo[-50:]:
        np.testing.assert_allclose([g[n] for n in names], g["_heights"], atol=0.005 + 1e-9)   # 0.01 m steps


def test_the_friction_frame_carries_the_estimators_friction(lap):
    """ESTIMATES_FRICTION (1 Hz): each strut's friction estimate to its 2 N step, the largest
    sigma, and the converged bit, as the filter had them when the frame was sent."""
    _, ctrl, out = lap
    fr = [o[2] for o in out if o[1] == "ESTIMATES_FRICTION"]
    assert len(fr) >= 25
    for d in fr[1:]:                              # the first may precede the controller's start
        got = [d[f"FRICTION_{c}"] for c in ("FL", "FR", "RL", "RR")]
        np.testing.assert_allclose(got, d["_friction"], atol=1.0 + 1e-9)                   # 2 N steps
        assert d["FRICTION_STD_MAX"] == pytest.approx(d["_friction_std"], abs=0.5 + 1e-9)
        assert d["FRICTION_CONVERGED"] == d["_friction_conv"]
    assert any(d["FRICTION_CONVERGED"] for d in fr) and 20.0 < min(fr[-1][f"FRICTION_{c}"] for c in "FL FR RL RR".split())


def test_output_counters_advance_by_one_and_crcs_check(lap):
    _, _, out = lap
    for name in OUT_IDS.values():
        sts = [o[3] for o in out if o[1] == name]
        assert len(sts) > 10
        # the reference decoder saw every frame in order: all OK (a skip or repeat would
        # be BAD_COUNTER / STUCK_COUNTER, a corrupt frame BAD_CRC)
        assert set(sts) == {RxStatus.OK}, name


def test_output_rates_follow_the_dbc(lap):
    log, _, out = lap
    dur = log.duration_s
    for name, hz in (("STABILITY", 50), ("NORMAL_FORCES", 20), ("ESTIMATES_MASS", 10), ("CONTROLLER_STATUS", 10),
                     ("ESTIMATES_FRICTION", 1)):
        n = sum(1 for o in out if o[1] == name)
        assert abs(n - dur * hz) <= 2, (name, n)


def test_stability_says_when_its_cg_height_is_the_default_and_uses_the_vehicles_when_given(lap):
    """STABILITY.CG_HEIGHT_DEFAULTED is 1 in every frame (invalid ones too) without [vehicle]
    cg_height_m, 0 with it; at half the default height the rollover threshold r / h - phi
    nearly doubles, so MARGIN (|Ay| over it) is about half on the same frames."""
    _, _, out = lap
    _, flag = _series(out, "STABILITY", "CG_HEIGHT_DEFAULTED")
    assert flag.size and (flag == 1).all()
    _, _, low = _drive("lap_30s", t_end_s=15.0, vehicle={"cg_height_m": 0.42})
    _, flag_low = _series(low, "STABILITY", "CG_HEIGHT_DEFAULTED")
    assert flag_low.size and (flag_low == 0).all()
    _, m = _series(out, "STABILITY", "MARGIN")
    _, m_low = _series(low, "STABILITY", "MARGIN")
    n = min(m.size, m_low.size)
    use = np.isfinite(m[:n]) & np.isfinite(m_low[:n]) & (m[:n] > 0.2)
    assert use.sum() > 50
    assert 0.4 < np.median(m_low[:n][use] / m[:n][use]) < 0.6


def test_rollover_warning_on_the_bus_before_the_first_wheel_lift(fishhook):
    log, ctrl, out = fishhook
    t_lift = min(v for v in log.truth()["wheel_lift_s"].values() if v is not None) - log.t_s[0]
    t, lvl = _series(out, "STABILITY", "ROLLOVER_LEVEL")
    warn = t[(lvl >= Level.WARNING) & (lvl != Level.INVALID)]
    assert warn.size and warn[0] < t_lift - 0.5          # at least half a second of warning
    assert lvl[0] == Level.INVALID                       # before the estimator has converged
    assert ctrl.summary()["unknown_ids"] == 0 and ctrl.summary()["rejected_frames"] == 0


def test_stale_strut_freezes_estimator_invalidates_its_corner_and_recovers():
    rl = 0x102
    log, ctrl, out = _drive("lap_30s", frames_edit=lambda ft: ft.without(rl, 20.0, 21.0))
    t, stale = _series(out, "CONTROLLER_STATUS", "STALE_INPUTS")
    during = (t > 20.05) & (t < 20.95)
    after = t > 21.1
    assert np.all(stale[during].astype(int) & (1 << STALE_BITS["STRUT_RL"]))
    assert not np.any(stale[after].astype(int))                       # recovery clears it
    tf, vrl = _series(out, "NORMAL_FORCES", "FZ_VALID_RL")
    _, vfl = _series(out, "NORMAL_FORCES", "FZ_VALID_FL")
    d = (tf > 20.05) & (tf < 20.95)
    assert np.all(vrl[d] == 0) and np.all(vfl[d] == 1)               # only that corner
    assert vrl[-1] == 1
    ts, lvl = _series(out, "STABILITY", "ROLLOVER_LEVEL")
    assert np.all(lvl[(ts > 20.05) & (ts < 20.95)] == Level.INVALID)
    tm, frozen = _series(out, "ESTIMATES_MASS", "ESTIMATOR_FROZEN")
    assert np.all(frozen[(tm > 20.05) & (tm < 20.95)] == 1) and frozen[-1] == 0
    s = ctrl.summary()
    assert s["inputs"]["STRUT_RL"]["invalid_events"] == 1 and s["inputs"]["STRUT_RL"]["recoveries"] == 1
    assert s["frozen_ticks"] >= 950
    _, m = _series(out, "ESTIMATES_MASS", "SPRUNG_MASS")
    assert m[-1] == pytest.approx(log.truth()["sprung_mass_kg"], rel=0.03)   # resumed and still right


def test_the_estimators_speed_is_vehicle_speed_while_fresh_and_none_when_stale():
    """VEHICLE_SPEED (0x120, 20 Hz) reaches the estimator's speed term (u[10]) as the latest frame's
    speed, to its 0.01 m/s resolution and the up to 50 ms it is held; stale (no frame for 20-21 s), the
    speed is not known and the term is 0; it comes back with the frames."""
    seen = []
    log, ctrl, out = _drive("lap_30s", frames_edit=lambda ft: ft.without(0x120, 20.0, 21.0),
                            vehicle={"aero_cda_m2": 2.0, "aero_pitch_arm_m": 0.429},
                            on_tick=lambda t, c: seen.append((t, float(c.pipe.estimator.u[10]))))
    t = np.array([x[0] for x in seen])
    u10 = np.array([x[1] for x in seen])
    v = np.interp(t, log.t_s, log.columns["speed_mps"])
    fresh = ((t > 2.0) & (t < 19.9)) | (t > 21.3)
    # held up to a cycle (50 ms) while the lap accelerates at up to 2.5 m/s^2: 0.13 m/s, and 0.01 quantised
    assert fresh.sum() > 1000 and np.all(np.abs(u10[fresh] - v[fresh]) < 0.15), np.abs(u10[fresh] - v[fresh]).max()
    stale = (t > 20.6) & (t < 20.95)                      # stale after 10 cycles (0.5 s) without a frame
    assert stale.sum() > 20 and np.all(u10[stale] == 0.0)            # (seen on each output frame: ~100 a second)
    assert ctrl.pipe.result.estimate.mean[16] == pytest.approx(ctrl.config.vehicle.aero_pitch_k())


def test_stale_imu_makes_warnings_invalid():
    log, ctrl, out = _drive("fishhook", frames_edit=lambda ft: ft.without(0x110, 5.0, 5.5))
    ts, lvl = _series(out, "STABILITY", "ROLLOVER_LEVEL")
    assert np.all(lvl[(ts > 5.05) & (ts < 5.45)] == Level.INVALID)
    t, stale = _series(out, "CONTROLLER_STATUS", "STALE_INPUTS")
    assert np.any(stale[(t > 5.05) & (t < 5.45)].astype(int) & (1 << STALE_BITS["IMU_MOTION"]))
    assert lvl[-1] != Level.INVALID


def test_garbage_frames_are_counted_and_ignored(lap):
    _, clean_ctrl, _ = lap
    rng = np.random.default_rng(3)
    codec = Codec()
    good = codec["STRUT_FL"].encode([5000.0, 0.0, 9.8, 9.8], counter=0)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    counts = {"unknown": 0, "crc": 0, "dlc": 0, "ext": 0}

    def inject(t, bus):
        k = int(round(t * 1000))
        if k % 97 == 13:
            bus.send(can.Message(arbitration_id=int(rng.integers(0x300, 0x7FF)), data=rng.bytes(8),
                                 is_extended_id=False))
            counts["unknown"] += 1
        if k % 101 == 50:
            bus.send(can.Message(arbitration_id=0x100, data=bytes(bad_crc), is_extended_id=False))
            counts["crc"] += 1
        if k % 211 == 7:
            bus.send(can.Message(arbitration_id=0x101, data=good[:5], is_extended_id=False))
            counts["dlc"] += 1
        if k % 307 == 1:
            bus.send(can.Message(arbitration_id=0x100, data=good, is_extended_id=True))
            counts["ext"] += 1

    log, ctrl, out = _drive("lap_30s", inject=inject)
    s = ctrl.summary()
    assert s["unknown_ids"] == counts["unknown"] + counts["ext"]
    assert s["inputs"]["STRUT_FL"]["bad_crc"] == counts["crc"]
    assert s["inputs"]["STRUT_FR"]["bad_dlc"] == counts["dlc"]
    assert s["rejected_frames"] == counts["crc"] + counts["dlc"]
    # rejected frames change nothing: the estimates equal the clean run's bit for bit
    np.testing.assert_array_equal(ctrl.pipe.result.estimate.mean, clean_ctrl.pipe.result.estimate.mean)


def test_non_finite_strut_force_is_rejected_not_used():
    nan_frame = Codec()["STRUT_FL"]

    def edit(ft):
        # replace one second of FL frames with "force not available" (counters kept valid)
        sel = np.nonzero((ft.ids == 0x100) & (ft.t_s >= 10.0) & (ft.t_s < 11.0))[0]
        data = ft.data.copy()
        for i in sel:
            ctr = nan_frame.counter_of(bytes(data[i]))
            data[i] = np.frombuffer(nan_frame.encode([math.nan, 0.0, 9.8, 9.8], counter=ctr), dtype=np.uint8)
        return dataclasses.replace(ft, data=data)

    log, ctrl, out = _drive("lap_30s", frames_edit=edit, t_end_s=12.0)
    s = ctrl.summary()
    assert s["inputs"]["STRUT_FL"]["not_available"] == 1000
    assert np.isfinite(ctrl.pipe.result.estimate.mean).all()
    t, stale = _series(out, "CONTROLLER_STATUS", "STALE_INPUTS")
    assert np.any(stale[(t > 10.05) & (t < 10.95)].astype(int) & 1)


def test_rt_run_on_a_virtual_bus_writes_a_summary(tmp_path, capsys):
    js = tmp_path / "s.json"
    assert main(["run", "--interface", "virtual", "--channel", "test-run-cli", "--duration", "0.5",
                 "--status-every", "0", "--log", "stderr", "--summary-json", str(js)]) == 0
    assert "no [vehicle] cg_height_m: SSF, the rollover threshold and MARGIN use 0.84 m" in capsys.readouterr().err
    s = json.loads(js.read_text())
    assert s["ticks"] > 100 and s["stale_mask"] == 0x7F          # nothing on the bus: all inputs missing
    assert s["stability"]["level"] == "INVALID"
    assert s["bus"]["tx_frames"] > 5


def test_rt_run_refuses_a_bad_config_with_the_key_named(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text("[loop]\nrate_hz = 50000\n")
    assert main(["run", "--config", str(p), "--duration", "0.1"]) == 2
    assert "loop.rate_hz = 50000.0: must be a number in [1, 5000]" in capsys.readouterr().err


def test_no_two_outputs_fall_due_on_the_same_tick():
    """OUTPUT_PHASE_S staggers the output frames (their DBC cycles from staggered first sends):
    over 10 s of 1 ms ticks, never two on one tick (the loop's heaviest tick stays one frame)."""
    codec = Codec()
    due = {}
    for name, phase in OUTPUT_PHASE_S.items():
        cyc = round(codec[name].cycle_s * 1000)
        for t in range(round(phase * 1000), 10_000, cyc):
            due.setdefault(t, []).append(name)
    assert max(len(v) for v in due.values()) == 1, {t: v for t, v in due.items() if len(v) > 1}
    assert len(OUTPUT_PHASE_S) == 6 and "ESTIMATES_FRICTION" in OUTPUT_PHASE_S
