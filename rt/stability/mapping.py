"""Per-wheel tyre normal force from strut forces and the estimated parameters [146]-[150].

The dissertation's mapping, per wheel i (corners fl fr rl rr)::

    F_ground,i = m_u,i A_zu,i + s_y,i h_rc,i m ay + s_x,i h_pc,i m ax + SF_i          [146]
    h_rc,fl = b / (L B) h_rc eta1,   h_pc,fl = r / (L B) h_pc eta2                   [147]-[148]

Signs (ISO 8855): ``s_y = -1`` for the left wheels (they lose load when ``ay > 0``),
``+1`` for the right; ``s_x = -1`` for the front (they lose load when ``ax > 0``),
``+1`` for the rear.  The shares are ``b`` (front) / ``a`` (rear) for roll and ``r``
(left) / ``l`` (right) for pitch, from the estimated CG, so that the coefficients do
not change when the CG moves.  ``m`` is the total mass (estimated sprung mass plus
the configured unsprung masses).

We fit it as a linear map with one coefficient vector per wheel, of features

    [SF_i, SF_k (the other strut of the axle), A_zu,i, A_zu,k, roll term, pitch term,
     roll term x sign(ay) sum(D)/h_s, roll term x sign(ay) (D_rl - D_rr)/B, 1]

The dissertation's form is the special case ``[1, 0, m_u,i, 0, h_rc, h_pc, 0, 0, 0]``;
the axle partner's strut force and wheel acceleration are there because on a beam
axle whose springs sit inside the wheels the tyre sees ``(1 + s/B)/2`` of its own
strut and ``(1 - s/B)/2`` of the other, and the axle's roll inertia couples the two
wheels; the two ``eta`` features are the first-order terms of eta1's relative
suspension height and rear roll corrections [149] (their printed form is garbled;
coefficient 0 means eta = 1, the default); ``friction`` is ``tanh(v / 0.02 m/s)`` of
the strut velocity (low-passed difference of the displacement), for the Coulomb
friction that the pressure transducer cannot see, the dissertation's main error
source.  Without calibration the coefficients
are the dissertation's Table 9.1 values (``h_rc`` 0.57, ``h_pc`` 0.96, ``h_s``
0.21 m) with the configured unsprung masses.

Pure numpy; ``map`` allocates nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..estimation.models import G_MPS2

N_FEATURES = 12
FEATURES = ("sf_own", "sf_partner", "az_unsprung", "az_unsprung_partner", "roll", "pitch", "eta_height",
            "eta_roll", "friction", "yaw_acc", "body_roll", "const")
FRICTION_VEL_MPS = 0.02          # tanh scale of the strut-velocity friction feature
PARTNER = (1, 0, 3, 2)
SIGN_Y = np.array([-1.0, 1.0, -1.0, 1.0])
SIGN_X = np.array([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class MappingConfig:
    """Mapping coefficients, one row of ``N_FEATURES`` per wheel (fl fr rl rr)."""

    coef: tuple[tuple[float, ...], ...] = ()
    h_s_m: float = 0.21                    # Table 9.1: suspension height for eta
    source: str = "Table 9.1 defaults (uncalibrated)"

    @staticmethod
    def dissertation(unsprung_mass_kg: tuple[float, float, float, float], h_rc_m: float = 0.57,
                     h_pc_m: float = 0.96, h_s_m: float = 0.21) -> "MappingConfig":
        rows = tuple((1.0, 0.0, float(m_u), 0.0, h_rc_m, h_pc_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                     for m_u in unsprung_mass_kg)
        return MappingConfig(coef=rows, h_s_m=h_s_m)

    def validate(self) -> "MappingConfig":
        arr = np.asarray(self.coef, dtype=float)
        if arr.shape != (4, N_FEATURES) or not np.all(np.isfinite(arr)):
            raise ValueError(f"mapping coef must be 4 rows of {N_FEATURES} finite numbers "
                             f"({', '.join(FEATURES)}), got shape {arr.shape}")
        if not 0.01 < self.h_s_m < 2.0:
            raise ValueError(f"mapping h_s_m = {self.h_s_m}: must be in (0.01, 2) m")
        return self


def features(sf_N: np.ndarray, az_unsprung_mps2: np.ndarray, disp_m: np.ndarray, ax_mps2: float,
             ay_mps2: float, total_mass_kg: float, a_m: float, l_m: float, wheelbase_m: float,
             track_m: float, h_s_m: float, out: np.ndarray, strut_vel_mps: np.ndarray | None = None,
             yaw_acc_radps2: float = 0.0) -> np.ndarray:
    """Feature matrix (4 x N_FEATURES) for the current sample, written into ``out``."""
    L, B = wheelbase_m, track_m
    b, r = L - a_m, B - l_m
    m = total_mass_kg
    roll_share = (b, b, a_m, a_m)
    pitch_share = (r, l_m, r, l_m)
    sgn = 1.0 if ay_mps2 > 0 else (-1.0 if ay_mps2 < 0 else 0.0)
    d_sum = float(disp_m[0] + disp_m[1] + disp_m[2] + disp_m[3]) if disp_m is not None else 0.0
    d_roll = float(disp_m[2] - disp_m[3]) if disp_m is not None else 0.0
    phi_d = (float(disp_m[1] + disp_m[3] - disp_m[0] - disp_m[2]) / (2.0 * track_m)
             if disp_m is not None else 0.0)
    for i in range(4):
        roll = SIGN_Y[i] * roll_share[i] / (L * B) * m * ay_mps2
        row = out[i]
        row[0] = sf_N[i]
        row[1] = sf_N[PARTNER[i]]
        row[2] = az_unsprung_mps2[i]
        row[3] = az_unsprung_mps2[PARTNER[i]]
        row[4] = roll
        row[5] = SIGN_X[i] * pitch_share[i] / (L * B) * m * ax_mps2
        row[6] = roll * sgn * d_sum / h_s_m
        row[7] = roll * sgn * d_roll / B
        # strut Coulomb friction, which the pressure transducer does not see [9]
        row[8] = math.tanh(strut_vel_mps[i] / FRICTION_VEL_MPS) if strut_vel_mps is not None else 0.0
        # yaw acceleration: the share of the axles' lateral link forces that turns the body
        # (I_z r' / L) rather than accelerating it, which ay does not carry
        row[9] = yaw_acc_radps2
        # body roll from the displacements: the share of the measured ay that is gravity
        # (g sin phi) rather than lateral acceleration
        row[10] = SIGN_Y[i] * roll_share[i] / (L * B) * m * G_MPS2 * phi_d
        row[11] = 1.0
    return out


@dataclass
class MappingResult:
    force_N: np.ndarray = field(default_factory=lambda: np.zeros(4))
    std_N: np.ndarray = field(default_factory=lambda: np.zeros(4))
    nonfinite: int = 0               # filter state gone non-finite and started again (strut velocity, yaw acc)


class NormalForceMapping:
    """``map(...)`` -> per-wheel normal force; ``band(samples)`` -> its spread over gPC samples."""

    def __init__(self, config: MappingConfig, wheelbase_m: float, track_m: float,
                 unsprung_mass_kg: tuple[float, float, float, float]) -> None:
        self.config = config.validate()
        self.coef = np.asarray(config.coef, dtype=float)
        self.L, self.B = wheelbase_m, track_m
        self.m_u = float(sum(unsprung_mass_kg))
        self._phi = np.zeros((4, N_FEATURES))
        self.result = MappingResult()
        self._tmp = np.zeros((4, N_FEATURES))
        self._ones = np.ones(N_FEATURES)
        self._coef_rows = [list(map(float, row)) for row in self.coef]
        self._prev_d = np.zeros(4)
        self._dv = np.zeros(4)
        self._vel = np.zeros(4)
        self._have_prev = False
        self._prev_r: float | None = None
        self._racc = 0.0

    def strut_velocity(self, disp_m: np.ndarray | None, dt_s: float,
                       az_body_mps2: np.ndarray | None = None,
                       az_unsprung_mps2: np.ndarray | None = None) -> np.ndarray | None:
        """Strut compression velocity for the friction feature.

        With both accelerometers, a complementary filter: the relative acceleration
        ``az_unsprung - az_body`` integrated (fast, but drifts) and pulled toward the
        differentiated displacement (slow, noisy) with a 50 ms time constant; without
        them, the displacement difference low-passed at 5 ms.
        """
        if disp_m is None or dt_s <= 0:
            return None
        if not self._have_prev:
            np.copyto(self._prev_d, disp_m)
            self._have_prev = True
        np.subtract(disp_m, self._prev_d, out=self._dv)
        np.multiply(self._dv, 1.0 / dt_s, out=self._dv)              # raw displacement rate
        if az_body_mps2 is not None and az_unsprung_mps2 is not None:
            k = dt_s / 0.05
            np.subtract(self._dv, self._vel, out=self._dv)
            np.multiply(self._dv, k, out=self._dv)                    # pull toward the rate
            np.add(self._vel, self._dv, out=self._vel)
            np.subtract(az_unsprung_mps2, az_body_mps2, out=self._dv)
            np.multiply(self._dv, dt_s, out=self._dv)                 # integrate the relative accel
            np.add(self._vel, self._dv, out=self._vel)
        else:
            alpha = 1.0 - math.exp(-dt_s / 0.005)
            np.multiply(self._dv, alpha, out=self._dv)
            np.multiply(self._vel, 1.0 - alpha, out=self._vel)
            np.add(self._vel, self._dv, out=self._vel)
        np.copyto(self._prev_d, disp_m)
        v = self._vel
        sv = v[0] + v[1] + v[2] + v[3]
        if sv - sv != 0.0:             # a second line: the filter starts again from the next sample
            self.result.nonfinite += 1
            self._vel.fill(0.0)
            self._have_prev = False
        return self._vel

    def yaw_acceleration(self, yaw_rate_radps: float | None, dt_s: float) -> float:
        """Low-passed (20 ms) derivative of the yaw rate; 0 without a gyro."""
        if yaw_rate_radps is None or dt_s <= 0 or yaw_rate_radps != yaw_rate_radps:
            return 0.0
        if self._prev_r is None:
            self._prev_r = yaw_rate_radps
        alpha = 1.0 - math.exp(-dt_s / 0.02)
        self._racc += alpha * ((yaw_rate_radps - self._prev_r) / dt_s - self._racc)
        self._prev_r = yaw_rate_radps
        if self._racc - self._racc != 0.0:   # an infinite yaw rate: start again
            self.result.nonfinite += 1
            self._racc, self._prev_r = 0.0, None
        return self._racc

    def map(self, sf_N, az_unsprung_mps2, disp_m, ax_mps2, ay_mps2, sprung_mass_kg, a_m, l_m,
            dt_s: float = 0.001, yaw_rate_radps: float | None = None,
            az_body_mps2: np.ndarray | None = None) -> np.ndarray:
        """Normal forces (N, 4) into ``self.result.force_N``.

        The same sum as ``features(...) @ coef`` per wheel (tested equal), written with
        Python floats: for four wheels that is three times faster than numpy calls.
        """
        vel = self.strut_velocity(disp_m, dt_s, az_body_mps2, az_unsprung_mps2)
        racc = self.yaw_acceleration(yaw_rate_radps, dt_s)
        sf = sf_N.tolist()
        azu = az_unsprung_mps2.tolist()
        L, B = self.L, self.B
        m = sprung_mass_kg + self.m_u
        b, r = L - a_m, B - l_m
        k = m / (L * B)
        share = (-b * k, b * k, -a_m * k, a_m * k)
        roll = (share[0] * ay_mps2, share[1] * ay_mps2, share[2] * ay_mps2, share[3] * ay_mps2)
        pitch = (-r * k * ax_mps2, -l_m * k * ax_mps2, r * k * ax_mps2, l_m * k * ax_mps2)
        sgn = 1.0 if ay_mps2 > 0 else (-1.0 if ay_mps2 < 0 else 0.0)
        if disp_m is not None:
            d = disp_m.tolist()
            eh = sgn * (d[0] + d[1] + d[2] + d[3]) / self.config.h_s_m
            er = sgn * (d[2] - d[3]) / B
            v = vel.tolist()
            fr = [math.tanh(x / FRICTION_VEL_MPS) for x in v]
            phi_g = G_MPS2 * (d[1] + d[3] - d[0] - d[2]) / (2.0 * B)
        else:
            eh = er = phi_g = 0.0
            fr = [0.0, 0.0, 0.0, 0.0]
        out = self.result.force_N
        C = self._coef_rows
        for i in range(4):
            c = C[i]
            j = PARTNER[i]
            ro = roll[i]
            out[i] = (c[0] * sf[i] + c[1] * sf[j] + c[2] * azu[i] + c[3] * azu[j] + c[4] * ro
                      + c[5] * pitch[i] + c[6] * ro * eh + c[7] * ro * er + c[8] * fr[i] + c[9] * racc
                      + c[10] * share[i] * phi_g + c[11])
        return out

    def band(self, sf_N, az_unsprung_mps2, disp_m, ax_mps2, ay_mps2, sprung_kg: np.ndarray,
             a_m: np.ndarray, l_m: np.ndarray, A_pinv: np.ndarray) -> np.ndarray:
        """Per-wheel standard deviation from the estimator's collocation samples of (m, a, l).

        Only the roll and pitch features depend on (m, a, l), so the mapped force of every
        sample is the current force plus those terms' change, vectorised over samples.
        """
        L, B = self.L, self.B
        m = sprung_kg + self.m_u
        k = m / (L * B)
        b, r = L - a_m, B - l_m
        share = np.column_stack([-b, b, -a_m, a_m]) * k[:, None]
        roll = share * ay_mps2
        pitch = np.column_stack([-r, -l_m, r, l_m]) * (k * ax_mps2)[:, None]
        sgn = 1.0 if ay_mps2 > 0 else (-1.0 if ay_mps2 < 0 else 0.0)
        eh = er = phi_g = 0.0
        if disp_m is not None:
            eh = sgn * float(np.sum(disp_m)) / self.config.h_s_m
            er = sgn * float(disp_m[2] - disp_m[3]) / B
            phi_g = G_MPS2 * float(disp_m[1] + disp_m[3] - disp_m[0] - disp_m[2]) / (2.0 * B)
        c = self.coef
        F = roll * (c[:, 4] + c[:, 6] * eh + c[:, 7] * er) + pitch * c[:, 5] + share * (phi_g * c[:, 10])
        coef = A_pinv @ F
        np.sqrt((coef[1:] ** 2).sum(axis=0), out=self.result.std_N)
        return self.result.std_N


def static_loads(sprung_mass_kg: float, a_m: float, l_m: float, wheelbase_m: float, track_m: float,
                 unsprung_mass_kg: tuple[float, float, float, float]) -> np.ndarray:
    """Static tyre loads (N) from the mass and CG: the shares that warnings are measured against."""
    L, B = wheelbase_m, track_m
    b, r = L - a_m, B - l_m
    share = np.array([b * r, b * l_m, a_m * r, a_m * l_m]) / (L * B)
    return G_MPS2 * (sprung_mass_kg * share + np.asarray(unsprung_mass_kg, dtype=float))
