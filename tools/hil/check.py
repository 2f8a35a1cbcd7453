"""What a bus recording of a controller run must show (shared by the udp_multicast and HIL tests).

``analyse_recording(bus_log, drive_log)`` decodes a candump ``-L`` recording of the
replayed sensor frames and the controller's outputs and returns the facts the tests
assert: output E2E status, first warning against the first wheel lift, the
STALE_INPUTS timeline, the final sprung mass.  Times are drive seconds from the first
IMU_MOTION frame, counted in frames (the k-th IMU_MOTION frame is k ms into the
drive): unlike the recording's wall-clock stamps, that is not shifted when the replay
re-anchors its schedule after a stall.  Tests that use this never drop IMU_MOTION.
"""
from __future__ import annotations

from dataclasses import dataclass

import can

from rt.drivers.codec import Codec, RxStatus
from rt.logio import read_log
from rt.runtime import OUTPUT_PHASE_S
from rt.stability.warnings import Level

OUTPUTS = tuple(OUTPUT_PHASE_S)              # the controller's output frames, as the runtime sends them


@dataclass
class Recording:
    n_outputs: int
    e2e_bad: dict                 # message -> frames whose counter or CRC did not check
    first_warning_s: float | None
    first_lift_s: float
    judging_from_s: float | None  # after the last INVALID before the first lift (the latch, a drop's end)
    stale: list                   # (t, STALE_INPUTS)
    final_mass_kg: float
    truth_mass_kg: float
    n_sensor_frames: int


def analyse_recording(bus_log, drive_log) -> Recording:
    codec = Codec()
    rows = []
    n_imu = 0
    cyc = codec["IMU_MOTION"].cycle_s
    for m in can.LogReader(str(bus_log)):
        mc = codec.by_id.get(m.arbitration_id)
        if mc is None or m.is_extended_id:
            continue
        if mc.name == "IMU_MOTION":
            n_imu += 1
        vals = [0.0] * len(mc.signals)
        st = mc.decode_into(bytes(m.data), vals)
        rows.append(((n_imu - 1) * cyc, mc.name, dict(zip(mc.names, vals)), st))
    if not rows:
        raise AssertionError(f"{bus_log}: no frames of the DBC recorded")
    t = lambda r: r[0]          # noqa: E731
    log = read_log(drive_log)
    lifts = [v for v in (log.truth().get("wheel_lift_s") or {}).values() if v is not None]
    outs = [r for r in rows if r[1] in OUTPUTS]
    bad: dict[str, int] = {}
    for r in outs:
        if r[3] != RxStatus.OK:
            bad[r[1]] = bad.get(r[1], 0) + 1
    warn = [t(r) for r in rows if r[1] == "STABILITY" and Level.WARNING <= r[2]["ROLLOVER_LEVEL"] < Level.INVALID]
    mass = [r[2]["SPRUNG_MASS"] for r in rows if r[1] == "ESTIMATES_MASS"]
    lift = (min(lifts) - float(log.t_s[0])) if lifts else float("inf")
    invalid = [t(r) for r in rows if r[1] == "STABILITY" and r[2]["ROLLOVER_LEVEL"] == Level.INVALID and t(r) < lift]
    return Recording(
        n_outputs=len(outs), e2e_bad=bad, first_warning_s=warn[0] if warn else None, first_lift_s=lift,
        judging_from_s=invalid[-1] if invalid else None,
        stale=[(t(r), int(r[2]["STALE_INPUTS"])) for r in rows if r[1] == "CONTROLLER_STATUS"],
        final_mass_kg=mass[-1] if mass else float("nan"), truth_mass_kg=float(log.truth()["sprung_mass_kg"]),
        n_sensor_frames=sum(1 for r in rows if r[1] not in OUTPUTS))


def fishhook_drop_problems(rec: Recording, drop_s: tuple[float, float] = (4.0, 5.0)) -> list[str]:
    """What is wrong with a fishhook run whose STRUT_RL was dropped over ``drop_s`` (empty: nothing)."""
    from rt.runtime import STALE_BITS

    bit = 1 << STALE_BITS["STRUT_RL"]
    out = []
    if rec.n_outputs <= 100:
        out.append(f"only {rec.n_outputs} output frames recorded")
    if rec.e2e_bad:
        out.append(f"output frames with a bad counter or CRC: {rec.e2e_bad}")
    if rec.first_warning_s is None or rec.first_warning_s >= rec.first_lift_s - 0.3:
        out.append(f"first warning {rec.first_warning_s} s, not 0.3 s before the first lift at {rec.first_lift_s} s "
                   f"(judging from {rec.judging_from_s} s)")
    # margins: the flag needs 30 ms to rise (stale factor) and 3 good frames to clear,
    # and the 10 Hz status frames sample it
    during = [m for t, m in rec.stale if drop_s[0] + 0.2 < t < drop_s[1] - 0.2]
    after = [m for t, m in rec.stale if drop_s[1] + 0.5 < t < rec.first_lift_s - 0.3]
    if not during or not all(m & bit for m in during):
        out.append(f"STRUT_RL stale flag not set throughout the drop: {during}")
    # after it, RL must not be stale on its own.  A status frame with every 1 kHz input
    # stale at once is a stall of the whole process (this shared VM pauses now and then),
    # not the dropped strut; those must stay rare
    stalls = [m for m in after if (m & 0x1F) == 0x1F]
    if not after or any(m & bit and (m & 0x1F) != 0x1F for m in after) or len(stalls) > 0.1 * len(after):
        out.append(f"STRUT_RL stale flag not cleared after the drop: {after[:40]}")
    if not abs(rec.final_mass_kg / rec.truth_mass_kg - 1) < 0.02:
        out.append(f"final sprung mass {rec.final_mass_kg} kg, truth {rec.truth_mass_kg} kg (more than 2 % off)")
    return out
