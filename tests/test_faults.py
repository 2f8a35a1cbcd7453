"""The fault campaign: arbitrary frame sequences into a converged controller (tools/faults/fuzz.py).

Invariants after every tick (fuzz.py's docstring): no exception, nothing non-finite
judged or claimed valid on the bus, INVALID whenever a required input is invalid, every
frame counted in its place, and recovery once the faults end.
"""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt.stability.warnings import Level
from rt.tools.faults.fuzz import INPUT_IDS, Fuzzer, campaign


def _assert_clean(fz):
    assert fz.truth.violations == []
    assert fz.counting_errors() == []
    assert fz.ctrl.summary()["tick_errors"] == 0


def test_a_million_fuzzed_frames():
    fz = campaign(1_000_000, seed=7)
    _assert_clean(fz)
    inj = fz.truth.injected
    assert fz.fault_frames >= 1_000_000 and min(inj.values()) > 10_000, inj      # every kind, many times
    s = fz.ctrl.summary()
    assert s["rejected_frames"] > 100_000
    # recovered: every input back, and judging again
    assert fz.ctrl.stale_mask == 0 and int(fz.ctrl.pipe.result.stability.level) != int(Level.INVALID)


@pytest.fixture(scope="module")
def warm():
    fz = Fuzzer(seed=3, fault_p=0.0)
    for _ in range(12_000):
        fz.tick(False)
    assert int(fz.ctrl.pipe.result.stability.level) != int(Level.INVALID)
    return fz


# one frame: a known or unknown ID, any length, any bytes, optionally a valid CRC and/or the next counter
frame = st.tuples(st.sampled_from(INPUT_IDS + (0x080, 0x2AB, 0x7FF)), st.integers(0, 8), st.binary(min_size=8, max_size=8),
                  st.booleans(), st.booleans())
burst = st.lists(frame, min_size=0, max_size=30)                       # the frames of one tick (0: silence)


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(burst, min_size=1, max_size=60))
def test_arbitrary_frame_sequences_keep_every_invariant(warm, ticks):
    from rt.tools.faults.fuzz import _with_crc

    fz = warm
    for frames in ticks:
        for fid, n, data, crc, ctr in frames:
            mc = fz.msgs.get(fid)
            payload = data[:n]
            if mc is not None and crc and n == mc.dlc:
                nxt = ((fz._last_ctr[fid] if fz._last_ctr[fid] is not None else -1) + 1) & 0xF
                payload = _with_crc(mc, bytearray(payload), nxt if ctr else None)
            fz._deliver(fid, payload)
        fz.link.tx.clear()
        fz.ctrl.tick(fz._k * fz.ctrl.dt_s)
        fz._k += 1
        fz._check()
    for _ in range(500):                  # clean frames again (the lap goes on where it was): the 20 Hz inputs
        # need 3 good frames after their bad count has decayed, up to 8 cycles of 50 ms
        fz.tick(False)
    _assert_clean(fz)
    assert fz.ctrl.stale_mask == 0


def test_the_fault_table_detects_every_fault_and_loses_nothing():
    from rt.tools.faults.table import table

    rows = table()
    assert len(rows) == 28
    for r in rows:
        what = (r["input"], r["fault"])
        assert r["violations"] == 0 and r["lost"] == 0 and not r["errors"], what
        assert r["detected_ticks"] is not None and r["recovered_ticks"] is not None, what
        if r["input"] in ("STRUT_FL", "IMU_MOTION"):               # required inputs: INVALID in the same tick
            assert r["detected_ticks"] <= 10 and r["level_invalid_ticks"] == r["detected_ticks"], what
        elif r["input"] != "the bus":                               # optional: flagged, never INVALID
            assert r["level_invalid_ticks"] is None, what
        if r["counter"] and r["input"] != "the bus":
            # every faulty frame counted (a skipped counter also counts the jump back after the window;
            # a stuck sender's first frame is still a good one)
            assert r["injected"] - 1 <= r["counted"] <= r["injected"] + 1, (what, r["counted"], r["injected"])
    na = {r["input"]: r["detected_ticks"] for r in rows if r["fault"].startswith("not available")}
    assert na == {"STRUT_FL": 0, "IMU_MOTION": 0}                  # at once: the frame
    bus = {r["fault"]: r for r in rows if r["input"] == "the bus"}
    assert bus["bus down"]["detected_ticks"] == 0 and bus["bus down"]["level_invalid_ticks"] <= 10
    assert "reconnects 1" in bus["bus down"]["counter"]


def test_an_hour_of_driving_with_faults_sprinkled_keeps_memory_flat_and_counts_consistent():
    from rt.tools.faults.fuzz import soak

    fz, rss = soak(1.0)
    _assert_clean(fz)
    assert fz.truth.ticks >= 3_600_000 and min(fz.truth.injected.values()) > 500
    after_warmup = [m for t, m in rss if t >= 600]
    assert max(after_warmup) - min(after_warmup) < 5.0, rss        # MB: nothing grows with the drive
    assert fz.ctrl.stale_mask == 0 and int(fz.ctrl.pipe.result.stability.level) != int(Level.INVALID)
