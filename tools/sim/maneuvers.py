"""Maneuvers: what the driver does and what the road is like, deterministic from a seed.

A maneuver gives, as functions of time ``t`` and distance travelled ``s``:
the speed target, either an open-loop road-wheel steer angle or a path curvature
(followed by a path-tracking driver), the road grade and bank, and the road
height under the left and right wheel tracks.  Road roughness follows ISO 8608
(displacement PSD ``Gd(n) = Gd(n0) (n/n0)^-2``, n0 = 0.1 cycle/m).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

ISO8608_GD = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6}   # m^3, class geometric means


class Road:
    """Left/right track heights on a distance grid, with optional potholes."""

    def __init__(self, length_m: float, roughness: str | None, seed: int, dx_m: float = 0.05,
                 potholes_per_km: float = 0.0, coherence_m: float = 1.5) -> None:
        self.dx = dx_m
        n = int(length_m / dx_m) + 2
        self.n = n
        self.left = np.zeros(n)
        self.right = np.zeros(n)
        rng = np.random.default_rng(seed)
        if roughness:
            gd = ISO8608_GD[roughness]
            freqs = np.fft.rfftfreq(n, dx_m)                     # cycles/m
            nf = np.clip(freqs, 0.01, None)
            psd = gd * (nf / 0.1) ** -2.0
            psd[(freqs < 0.01) | (freqs > 10.0)] = 0.0
            amp = np.sqrt(psd * n / (2 * dx_m))
            # left and right share the long waves: coherence falls off over coherence_m
            common = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, freqs.size))
            own_l = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, freqs.size))
            own_r = amp * np.exp(1j * rng.uniform(0, 2 * np.pi, freqs.size))
            w = np.exp(-freqs * coherence_m)
            self.left = np.fft.irfft(w * common + np.sqrt(1 - w ** 2) * own_l, n)
            self.right = np.fft.irfft(w * common + np.sqrt(1 - w ** 2) * own_r, n)
        if potholes_per_km > 0:
            count = int(length_m / 1000.0 * potholes_per_km)
            for _ in range(count):
                s0 = rng.uniform(50.0, length_m)
                depth = rng.uniform(0.02, 0.05)
                width = rng.uniform(0.4, 0.9)
                track = self.left if rng.random() < 0.5 else self.right
                i0, i1 = int(s0 / dx_m), int((s0 + width) / dx_m)
                k = np.arange(i1 - i0)
                track[i0:i1] -= depth * np.sin(np.pi * k / max(1, i1 - i0)) ** 2
        # fade the profile in over the first 20 m so that a drive starts at static equilibrium
        ramp = np.clip(np.arange(n) * dx_m / 20.0, 0.0, 1.0)
        self.left *= ramp
        self.right *= ramp

    def height(self, s_m: float, left: bool) -> float:
        x = s_m / self.dx
        i = int(x)
        if i < 0 or i >= self.n - 1:
            return 0.0
        f = x - i
        tr = self.left if left else self.right
        return tr[i] * (1.0 - f) + tr[i + 1] * f


def _interp(points: list[tuple[float, float]]) -> Callable[[float], float]:
    xs = np.array([p[0] for p in points])
    ys = np.array([p[1] for p in points])
    return lambda x: float(np.interp(x, xs, ys))


@dataclass
class Maneuver:
    name: str
    duration_s: float
    speed_ref: Callable[[float, float], float]              # (t, s) -> m/s
    curvature: Callable[[float], float] | None = None       # s -> 1/m (path-following driver)
    steer: Callable[[float, float], float] | None = None    # (t, s) -> rad (open loop)
    grade: Callable[[float], float] = lambda s: 0.0         # rad, positive uphill
    bank: Callable[[float], float] = lambda s: 0.0          # rad, positive left side up
    road: Road | None = None
    stop_after_lift_s: float | None = None                  # end this long after a wheel lifts
    initial_speed_mps: float = 0.0
    notes: str = ""
    meta: dict = field(default_factory=dict)


def _course(segments: list[tuple[float, float]]) -> tuple[Callable[[float], float], float]:
    """Curvature as a function of distance from (length, curvature) segments, with 10 m clothoid blends."""
    edges = np.cumsum([0.0] + [seg[0] for seg in segments])
    kappas = [seg[1] for seg in segments]
    pts = []
    for i, k in enumerate(kappas):
        a, b = edges[i], edges[i + 1]
        blend = min(10.0, 0.3 * (b - a))
        pts += [(a + blend / 2, k), (b - blend / 2, k)]
    return _interp(pts), float(edges[-1])


def constant_radius(seed: int, direction: str = "ccw", radius_m: float = 30.0,
                    duration_s: float | None = None) -> Maneuver:
    sign = 1.0 if direction == "ccw" else -1.0
    dur = duration_s or 200.0
    return Maneuver(
        name=f"constant-radius-{direction}", duration_s=dur,
        speed_ref=lambda t, s: min(4.0 + 0.1 * max(0.0, t - 5.0), 25.0),
        curvature=lambda s: sign / radius_m,
        stop_after_lift_s=1.5, initial_speed_mps=4.0,
        notes=f"R = {radius_m} m, speed rising 0.1 m/s^2 until a wheel lifts",
    )


def constant_radius_to(seed: int, ay_g: float = 0.6, radius_m: float = 40.0,
                       duration_s: float | None = None) -> Maneuver:
    """Constant radius, speed rising 0.1 m/s^2 until the path needs ``ay_g``, then held: no lift."""
    v_max = math.sqrt(ay_g * 9.80665 * radius_m)
    dur = duration_s or (5.0 + (v_max - 4.0) / 0.1 + 15.0)
    return Maneuver(
        name=f"constant-radius-{ay_g:g}g", duration_s=dur,
        speed_ref=lambda t, s: min(4.0 + 0.1 * max(0.0, t - 5.0), v_max),
        curvature=lambda s: 1.0 / radius_m, initial_speed_mps=4.0,
        notes=f"R = {radius_m} m, speed rising 0.1 m/s^2 to {v_max:.1f} m/s ({ay_g:g} g), held 15 s")


def ramp_to_lift(seed: int, duration_s: float | None = None, speed_mps: float = 22.0,
                 rate_rad_s: float = math.radians(0.5)) -> Maneuver:
    """Slowly increasing steer (0.5 deg/s road-wheel) at 80 km/h until a wheel lifts (or 40 s)."""
    def steer(t: float, s: float) -> float:
        return 0.0 if t < 3.0 else rate_rad_s * (t - 3.0)

    return Maneuver(name="ramp-to-lift", duration_s=duration_s or 43.0, speed_ref=lambda t, s: speed_mps,
                    steer=steer, initial_speed_mps=speed_mps, stop_after_lift_s=1.0,
                    notes=f"{speed_mps * 3.6:.0f} km/h, road-wheel steer ramp {math.degrees(rate_rad_s):g} deg/s")


def sine_sweep(seed: int, duration_s: float | None = None) -> Maneuver:
    dur = duration_s or 60.0
    f0, f1, amp = 0.2, 2.0, math.radians(2.5)

    def steer(t: float, s: float) -> float:
        if t < 3.0:
            return 0.0
        tt = t - 3.0
        k = (f1 - f0) / max(dur - 3.0, 1.0)
        return amp * math.sin(2 * math.pi * (f0 * tt + 0.5 * k * tt * tt))

    return Maneuver(name="sine-sweep", duration_s=dur, speed_ref=lambda t, s: 16.7, steer=steer,
                    initial_speed_mps=16.7, notes="60 km/h, 2.5 deg road-wheel, 0.2 -> 2 Hz")


def double_lane_change(seed: int, duration_s: float | None = None, speed_mps: float = 16.7) -> Maneuver:
    # ISO 3888-1 layout: 15 m entry, 30 m offset 3.5 m, 25 m, 30 m back, exit
    s0, L1, L2, L3, off = 60.0, 30.0, 25.0, 30.0, 3.5

    def offset(s: float) -> float:
        def smooth(x: float) -> float:
            x = min(max(x, 0.0), 1.0)
            return x * x * x * (10 - 15 * x + 6 * x * x)
        return off * (smooth((s - s0) / L1) - smooth((s - s0 - L1 - L2) / L3))

    def curvature(s: float) -> float:
        h = 0.5
        return (offset(s + h) - 2 * offset(s) + offset(s - h)) / (h * h)

    kmh = round(speed_mps * 3.6)
    return Maneuver(name="double-lane-change" + ("" if kmh == 60 else f"-{kmh}"), duration_s=duration_s or 14.0,
                    speed_ref=lambda t, s: speed_mps, curvature=curvature, initial_speed_mps=speed_mps,
                    notes=f"ISO 3888-1 geometry at {kmh} km/h", meta={"offset": offset})


def fishhook(seed: int, duration_s: float | None = None, amplitude_rad: float = math.radians(7.0)) -> Maneuver:
    # NHTSA fishhook shape: ramp left, hold 0.25 s, ramp right to -A, hold
    def steer(t: float, s: float) -> float:
        t0, rate = 8.0, math.radians(40.0)        # 8 s straight lead-in; road-wheel rate ~680 deg/s at the handwheel
        t1 = t0 + amplitude_rad / rate
        t2 = t1 + 0.25
        t3 = t2 + 2 * amplitude_rad / rate
        if t < t0:
            return 0.0
        if t < t1:
            return rate * (t - t0)
        if t < t2:
            return amplitude_rad
        if t < t3:
            return amplitude_rad - rate * (t - t2)
        return -amplitude_rad

    return Maneuver(name="fishhook", duration_s=duration_s or 14.0, speed_ref=lambda t, s: 18.0, steer=steer,
                    initial_speed_mps=18.0, stop_after_lift_s=1.0, notes="65 km/h, 7 deg road-wheel")


def j_turn(seed: int, duration_s: float | None = None, amplitude_rad: float = math.radians(8.0)) -> Maneuver:
    def steer(t: float, s: float) -> float:
        return 0.0 if t < 8.0 else min(amplitude_rad, math.radians(40.0) * (t - 8.0))

    return Maneuver(name="j-turn", duration_s=duration_s or 13.0, speed_ref=lambda t, s: 18.0, steer=steer,
                    initial_speed_mps=18.0, stop_after_lift_s=1.0, notes="65 km/h step to 8 deg road-wheel")


def _speed_for(curv: Callable[[float], float], ay_max: float, v_max: float, length: float,
               a_long: float = 1.5) -> Callable[[float, float], float]:
    """A speed profile from a course: capped by ay_max in corners, with braking ahead of them."""
    ds = 1.0
    s = np.arange(0.0, length + 200.0, ds)
    v = np.array([min(v_max, math.sqrt(ay_max / max(abs(curv(x)), 1e-6))) for x in s])
    for i in range(len(v) - 2, -1, -1):                   # brake in time
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a_long * ds))
    for i in range(1, len(v)):                            # accelerate gently
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * 0.8 * a_long * ds))
    return lambda t, x: float(np.interp(x, s, v))


def dynamic_lap(seed: int, duration_s: float | None = None, ay_max: float = 4.0) -> Maneuver:
    """A dynamic-handling-track-like lap: sweepers, a decreasing-radius hairpin, banks, grades."""
    segments = [(80, 0.0), (90, 1 / 60), (40, 0.0), (60, -1 / 45), (50, -1 / 30), (40, -1 / 20),
                (60, 0.0), (50, 1 / 35), (30, -1 / 35), (30, 1 / 35), (120, 0.0), (110, 1 / 70),
                (60, 0.0), (70, -1 / 40), (100, 0.0), (75, 1 / 25), (120, 0.0)]
    curv, length = _course(segments)
    grade = _interp([(0, 0), (250, 0), (300, 0.06), (380, 0.06), (430, -0.05), (520, -0.05),
                     (570, 0), (length, 0)])
    bank = _interp([(0, 0), (90, 0), (110, 0.08), (160, 0.08), (180, 0), (820, 0), (840, -0.06),
                    (900, -0.06), (920, 0), (length, 0)])
    speed = _speed_for(curv, ay_max, 24.0, length)
    road = Road(length + 600.0, "A", seed)
    return Maneuver(name="dynamic-lap", duration_s=duration_s or 110.0, speed_ref=speed, curvature=curv,
                    grade=grade, bank=bank, road=road, initial_speed_mps=8.0,
                    notes=f"{length:.0f} m course, ay target {ay_max} m/s^2, banks 8 %/-6 %, grades +6 %/-5 %")


def rural(seed: int, duration_s: float | None = None) -> Maneuver:
    """Rough rural road (ISO 8608 class C, potholes), gentle curves, traffic-like speed."""
    rng = np.random.default_rng(seed)
    dur = duration_s or 300.0
    length = 30.0 * dur + 500.0
    segs, total = [], 0.0
    while total < length:
        seg_len = rng.uniform(80, 300)
        k = 0.0 if rng.random() < 0.45 else rng.choice([-1, 1]) / rng.uniform(90, 350)
        segs.append((seg_len, k))
        total += seg_len
    curv, _ = _course(segs)
    knots = np.arange(0.0, dur + 20.0, 8.0)
    vk = np.clip(18.0 + np.cumsum(rng.normal(0, 1.5, knots.size)), 10.0, 24.0)
    base = lambda t: float(np.interp(t, knots, vk))       # noqa: E731
    cap = _speed_for(curv, 2.5, 24.0, length)

    def speed(t: float, s: float) -> float:
        return min(base(t), cap(t, s), 4.0 + 1.5 * t)

    grade = _interp(list(zip(np.arange(0.0, length, 400.0), rng.uniform(-0.04, 0.04, int(length / 400) + 1))))
    return Maneuver(name="rural", duration_s=dur, speed_ref=speed, curvature=curv, grade=grade,
                    road=Road(length, "C", seed + 1, potholes_per_km=3.0), initial_speed_mps=4.0,
                    notes="ISO 8608 class C with potholes, 10-24 m/s, curves R 90-350 m")


def urban(seed: int, duration_s: float | None = None) -> Maneuver:
    """Smooth urban road (class A), stops, grades, slow turns at junctions."""
    rng = np.random.default_rng(seed)
    dur = duration_s or 300.0
    length = 14.0 * dur + 500.0
    segs, total = [], 0.0
    while total < length:
        seg_len = rng.uniform(120, 350)
        segs.append((seg_len, 0.0))
        segs.append((20.0, rng.choice([-1, 1, 0, 0]) / 18.0))
        total += seg_len + 20.0
    curv, _ = _course(segs)
    cap = _speed_for(curv, 1.8, 13.9, length, a_long=1.2)
    stops_t = np.cumsum(rng.uniform(25.0, 45.0, int(dur / 25) + 2))

    def speed(t: float, s: float) -> float:
        v = min(cap(t, s), 2.0 + 1.2 * t)
        for ts in stops_t:                                # decelerate into a stop, wait 5 s, go
            if ts - 8.0 <= t < ts:
                v = min(v, 1.4 * (ts - t))
            elif ts <= t < ts + 5.0:
                v = 0.0
            elif ts + 5.0 <= t < ts + 15.0:
                v = min(v, 1.3 * (t - ts - 5.0))
        return v

    grade = _interp(list(zip(np.arange(0.0, length, 300.0), rng.uniform(-0.05, 0.05, int(length / 300) + 1))))
    return Maneuver(name="urban", duration_s=dur, speed_ref=speed, curvature=curv, grade=grade,
                    road=Road(length, "A", seed + 1), initial_speed_mps=0.0,
                    notes="ISO 8608 class A, <= 50 km/h, stops every 25-45 s, grades +-5 %")


MANEUVERS: dict[str, Callable[..., Maneuver]] = {
    "constant-radius-ccw": lambda seed, duration_s=None: constant_radius(seed, "ccw", duration_s=duration_s),
    "constant-radius-cw": lambda seed, duration_s=None: constant_radius(seed, "cw", duration_s=duration_s),
    "sine-sweep": sine_sweep,
    "constant-radius-0.6g": constant_radius_to,
    "ramp-to-lift": ramp_to_lift,
    "double-lane-change": double_lane_change,
    "double-lane-change-70": lambda seed, duration_s=None: double_lane_change(seed, duration_s, 70 / 3.6),
    "double-lane-change-80": lambda seed, duration_s=None: double_lane_change(seed, duration_s, 80 / 3.6),
    "fishhook": fishhook,
    "j-turn": j_turn,
    "dynamic-lap": dynamic_lap,
    "rural": rural,
    "urban": urban,
}
