"""Seeded synthetic inputs for estimator tests and benchmarks.

These generate load-transfer data *from the estimator's own model* with known
parameters: right for checking that the filter recovers what it is given, and
useless for judging the model (the vehicle simulator in ``tools/sim`` exists for
that).  Pure numpy/scipy; every random source takes an explicit seed.
"""
from __future__ import annotations

import numpy as np
from scipy import signal

from .models import G_MPS2, Hfltm

__all__ = ["band_limited_noise", "HfltmDrive", "hfltm_drive"]

#: Parameters used by default: a 1920 kg sprung mass, CG slightly front-left.
TRUE_HFLTM = np.array([520.0, 480.0, 450.0, 470.0, 0.55, 0.60, 0.50, 0.90, 1.00])


def band_limited_noise(rng: np.random.Generator, n: int, dt_s: float, cutoff_hz: float,
                       std: float) -> np.ndarray:
    """White noise through a 4th-order Butterworth low-pass, scaled to ``std``."""
    b, a = signal.butter(4, cutoff_hz * 2.0 * dt_s)
    x = signal.lfilter(b, a, rng.standard_normal(n + 2000))[2000:]
    return x * (std / (np.std(x) + 1e-300))


class HfltmDrive:
    """Arrays of a synthetic drive: ``u`` (T x 6), ``z`` (T x 4), ``truth`` (T x 9)."""

    def __init__(self, u: np.ndarray, z: np.ndarray, truth: np.ndarray, dt_s: float) -> None:
        self.u, self.z, self.truth, self.dt_s = u, z, truth, dt_s

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.u.shape[0]) * self.dt_s


def hfltm_drive(
    seed: int,
    duration_s: float,
    dt_s: float = 0.001,
    params: np.ndarray | None = None,
    ay_std_mps2: float = 2.5,
    ax_std_mps2: float = 1.5,
    accel_cutoff_hz: float = 0.5,
    road_std_mps2: float = 0.6,
    road_cutoff_hz: float = 8.0,
    strut_noise_N: float = 30.0,
    model: Hfltm | None = None,
) -> HfltmDrive:
    """Band-limited ``ax``, ``ay``, road-excited strut-top ``az``, HFLTM forces plus noise."""
    model = model or Hfltm()
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_s))
    p = np.array(TRUE_HFLTM if params is None else params, dtype=float)
    u = np.empty((n, 6))
    for c in range(4):
        u[:, c] = G_MPS2 + (band_limited_noise(rng, n, dt_s, road_cutoff_hz, road_std_mps2)
                            if road_std_mps2 > 0 else 0.0)
    u[:, 4] = band_limited_noise(rng, n, dt_s, accel_cutoff_hz, ax_std_mps2) if ax_std_mps2 > 0 else 0.0
    u[:, 5] = band_limited_noise(rng, n, dt_s, accel_cutoff_hz, ay_std_mps2) if ay_std_mps2 > 0 else 0.0
    truth = np.broadcast_to(p, (n, p.size)).copy()
    z = hfltm_forces_series(model, truth, u) + rng.normal(0.0, strut_noise_N, (n, 4))
    return HfltmDrive(u, z, truth, dt_s)


def hfltm_forces_series(model: Hfltm, truth: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Noise-free HFLTM strut forces for per-row parameters ``truth`` and inputs ``u``."""
    z = np.empty((u.shape[0], 4))
    az = u[:, 0:4]
    zdd = az.mean(axis=1)
    Ax, Ay = u[:, 4] / G_MPS2, u[:, 5] / G_MPS2
    B, L = model.track_m, model.wheelbase_m
    P = truth
    for c, (axle, hr, sr, side, hp, sp) in enumerate(model._ROWS):
        z[:, c] = (P[:, c] * az[:, c]
                   + sr * (P[:, axle[0]] + P[:, axle[1]]) * zdd / B * Ay * P[:, hr]
                   + sp * (P[:, side[0]] + P[:, side[1]]) * zdd / L * Ax * P[:, hp])
    return z


def concat(*drives: HfltmDrive) -> HfltmDrive:
    """Drives one after another (same dt)."""
    return HfltmDrive(np.vstack([d.u for d in drives]), np.vstack([d.z for d in drives]),
                      np.vstack([d.truth for d in drives]), drives[0].dt_s)


def simulate_msd(force_N: np.ndarray, dt_s: float, mass_kg: np.ndarray | float, k_Npm: float,
                 c_Nspm: float = 0.0) -> np.ndarray:
    """Exact zero-order-hold response ``x`` of ``m x'' + c x' + k x = F`` from rest.

    ``mass_kg`` may be an array (one value per step) for a payload change; the
    discretisation ``expm`` is recomputed only where it changes.
    """
    from scipy.linalg import expm

    n = force_N.size
    mass = np.broadcast_to(np.asarray(mass_kg, dtype=float), (n,))
    x = np.zeros(2)
    out = np.empty(n)
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    for i in range(n):
        m = float(mass[i])
        if m not in cache:
            M = np.zeros((3, 3))
            M[0, 1] = 1.0
            M[1, 0], M[1, 1], M[1, 2] = -k_Npm / m, -c_Nspm / m, 1.0 / m
            E = expm(M * dt_s)
            cache[m] = (E[:2, :2].copy(), E[:2, 2].copy())
        Ad, Bd = cache[m]
        x = Ad @ x + Bd * force_N[i]
        out[i] = x[0]
    return out
