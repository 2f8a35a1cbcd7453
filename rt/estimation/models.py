"""Vehicle and demonstration models, vectorised over gPC samples.

Reference: Kolansky 2014.  Conventions (docs/METHOD.md): ISO 8855 axes (x forward,
y left, z up), SI units, corners ordered fl, fr, rl, rr.  Accelerations come in
as specific force in m/s^2 (vertical channels read about +9.81 at rest); the
dissertation's ``Ax``, ``Ay`` in g are formed here, at the model boundary:
``Ax = ax / g``, ``Ay = ay / g``.  Strut forces are positive in compression with
the static load included.

Every model is a small frozen object with

* ``params``/``param_units``, ``inputs``, ``outputs``: names, in vector order;
* ``predict(P, u) -> Y``: the straightforward formula, ``P`` (N, n_params),
  ``u`` (n_inputs,), ``Y`` (N, n_outputs).  Allocates; used for tests and offline;
* ``bind(P, u, out) -> callable``: an evaluator that reads the caller's
  preallocated ``P`` and ``u`` buffers and writes ``out`` in place, with views and
  scratch made once here, so the filter's hot path allocates nothing.

Regression models (no state): LTM [105]-[110], MLTM [117]-[132], HFLTM
[137]-[140] (production), simple roll plane [71]-[73].  State-space models:
spring-mass [55] and spring-mass-damper [63].
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

G_MPS2 = 9.80665  # standard gravity, converts ax, ay (m/s^2) to the dissertation's g

CORNERS = ("fl", "fr", "rl", "rr")

__all__ = [
    "G_MPS2",
    "CORNERS",
    "Hfltm",
    "HfltmInertia",
    "HfltmFriction",
    "HfltmAero",
    "WARP",
    "warp_mode",
    "hfltm_for",
    "friction_sign_gains",
    "Mltm",
    "Ltm",
    "RollPlane",
    "SpringMass",
    "SpringMassDamper",
    "derived_geometry",
]


def _generic_bind(predict: Callable[[np.ndarray, np.ndarray], np.ndarray],
                  P: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
    """Evaluator for models without a hand-written in-place path (allocates)."""

    def run() -> None:
        np.copyto(out, predict(P, u))

    return run


@dataclass(frozen=True)
class Hfltm:
    """High Frequency Load Transfer Model [137]-[140], the production model.

    Parameters (n = 9): corner sprung masses ``m_fl m_fr m_rl m_rr`` (kg), roll-centre
    heights ``h_rfl h_rfr h_rr`` (m; the panhard-rod front has one per side) and
    pitch-centre heights ``h_pf h_pr`` (m).  Inputs: strut-top vertical
    accelerations ``az_fl..az_rr`` and body ``ax``, ``ay`` (m/s^2).  Outputs: strut
    forces ``F_fl..F_rr`` (N).  With ``zdd = mean(az)`` [117] (rotation terms
    dropped: no gyro in the production input set), ``Ay = ay/g``, ``Ax = ax/g``::

        F_fl = m_fl az_fl - (m_fl+m_fr) zdd/B Ay h_rfl - (m_fl+m_rl) zdd/L Ax h_pf
        F_fr = m_fr az_fr + (m_fl+m_fr) zdd/B Ay h_rfr - (m_fr+m_rr) zdd/L Ax h_pf
        F_rl = m_rl az_rl - (m_rl+m_rr) zdd/B Ay h_rr  + (m_fl+m_rl) zdd/L Ax h_pr
        F_rr = m_rr az_rr + (m_rl+m_rr) zdd/B Ay h_rr  + (m_fr+m_rr) zdd/L Ax h_pr

    Signs (ISO 8855): ``ay > 0`` turning left unloads the left struts, ``ax > 0``
    accelerating unloads the front ones.  The heights are effective heights of the
    CG above the roll/pitch centres; they absorb linkage, aerodynamic and
    body-angle effects through fast updates [145].
    """

    wheelbase_m: float = 2.79
    track_m: float = 1.49

    params = ("m_fl", "m_fr", "m_rl", "m_rr", "h_rfl", "h_rfr", "h_rr", "h_pf", "h_pr")
    param_units = ("kg", "kg", "kg", "kg", "m", "m", "m", "m", "m")
    inputs = ("az_fl", "az_fr", "az_rl", "az_rr", "ax", "ay")
    outputs = ("F_fl", "F_fr", "F_rl", "F_rr")
    # Which K rows a lateral / longitudinal excitation gate acts on [8.2].
    roll_params = (4, 5, 6)
    pitch_params = (7, 8)

    # Structure of the bilinear model, shared by predict() and bind():
    # per corner, (axle pair, roll-height index, roll sign, side pair, pitch-height index, pitch sign)
    _ROWS = (
        ((0, 1), 4, -1.0, (0, 2), 7, -1.0),
        ((0, 1), 5, +1.0, (1, 3), 7, -1.0),
        ((2, 3), 6, -1.0, (0, 2), 8, +1.0),
        ((2, 3), 6, +1.0, (1, 3), 8, +1.0),
    )

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        az, ax, ay = u[0:4], u[4], u[5]
        zdd = float(np.mean(az))
        Ay, Ax = ay / G_MPS2, ax / G_MPS2
        Y = np.empty((P.shape[0], 4))
        for c, (axle, hr, sr, side, hp, sp) in enumerate(self._ROWS):
            Y[:, c] = (P[:, c] * az[c]
                       + sr * (P[:, axle[0]] + P[:, axle[1]]) * zdd / self.track_m * Ay * P[:, hr]
                       + sp * (P[:, side[0]] + P[:, side[1]]) * zdd / self.wheelbase_m * Ax * P[:, hp])
        return Y

    def az_gain(self, p: np.ndarray, u: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out[c, j] = dF_c / daz_j`` (4 x 4) at the parameters ``p`` and inputs ``u``: how noise
        on the corner accelerometers reaches the predicted strut forces (the estimator adds it to
        R, ``GpcEkfConfig.accel_noise_mps2``).  Each corner's own mass, and through ``zdd`` a
        quarter of its roll and pitch terms from every accelerometer."""
        rows = self._az_gain_rows(p.tolist() if isinstance(p, np.ndarray) else [float(v) for v in p],
                                  float(u[4]), float(u[5]))
        out[:4, :4] = rows
        return out

    def _az_gain_rows(self, p: list[float], ax: float, ay: float) -> list[list[float]]:
        """:meth:`az_gain`'s rows on Python floats (at 1 kHz, numpy scalars cost several times more)."""
        Ay, Ax = ay / G_MPS2, ax / G_MPS2
        B, L = self.track_m, self.wheelbase_m
        rows = []
        for c, (axle, hr, sr, side, hp, sp) in enumerate(self._ROWS):
            k = 0.25 * (sr * (p[axle[0]] + p[axle[1]]) / B * Ay * p[hr]
                        + sp * (p[side[0]] + p[side[1]]) / L * Ax * p[hp])
            row = [k, k, k, k]
            row[c] += p[c]
            rows.append(row)
        return rows

    def predict_scalar(self, p: np.ndarray, u: np.ndarray) -> list[float]:
        """The four equations written out for one parameter vector (reference for tests)."""
        m_fl, m_fr, m_rl, m_rr, h_rfl, h_rfr, h_rr, h_pf, h_pr = (float(v) for v in p)
        az_fl, az_fr, az_rl, az_rr, ax, ay = (float(v) for v in u)
        zdd = (az_fl + az_fr + az_rl + az_rr) / 4.0
        Ay, Ax = ay / G_MPS2, ax / G_MPS2
        B, L = self.track_m, self.wheelbase_m
        return [
            m_fl * az_fl - (m_fl + m_fr) * zdd / B * Ay * h_rfl - (m_fl + m_rl) * zdd / L * Ax * h_pf,
            m_fr * az_fr + (m_fl + m_fr) * zdd / B * Ay * h_rfr - (m_fr + m_rr) * zdd / L * Ax * h_pf,
            m_rl * az_rl - (m_rl + m_rr) * zdd / B * Ay * h_rr + (m_fl + m_rl) * zdd / L * Ax * h_pr,
            m_rr * az_rr + (m_rl + m_rr) * zdd / B * Ay * h_rr + (m_fr + m_rr) * zdd / L * Ax * h_pr,
        ]

    def bind(self, P: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
        """In-place evaluator: three products and three ufuncs, no allocation.

        ``v = M u`` gives ``[zdd, az_i, k_roll_i ay, k_pitch_i ax]`` (``k`` carry the
        signs, 1/B or 1/L and 1/g); ``blocks = P W`` gives per corner the own mass,
        axle mass, side mass, roll height and pitch height; the products are summed
        per corner by one more matrix product.
        """
        n_rows = P.shape[0]
        W = np.zeros((9, 20))                 # columns: own | axle | side || h_r | h_p, 4 corners each
        M = np.zeros((13, 6))
        M[0, 0:4] = 0.25                      # zdd = mean(az)      [117]
        for c, (axle, hr, sr, side, hp, sp) in enumerate(self._ROWS):
            W[c, c] = 1.0
            W[axle[0], 4 + c] = W[axle[1], 4 + c] = 1.0
            W[side[0], 8 + c] = W[side[1], 8 + c] = 1.0
            W[hr, 12 + c] = 1.0
            W[hp, 16 + c] = 1.0
            M[1 + c, c] = 1.0                                        # az_i
            M[5 + c, 5] = sr / (self.track_m * G_MPS2)               # sign Ay / B
            M[9 + c, 4] = sp / (self.wheelbase_m * G_MPS2)           # sign Ax / L
        S = np.zeros((12, 4))
        for c in range(4):
            S[c, c] = S[4 + c, c] = S[8 + c, c] = 1.0
        # No broadcasting ufuncs on the hot path (each sets up an iterator: ~1.5 us and a
        # few kB of transient buffers).  The samples are processed transposed, one row per
        # quantity, so that every block is contiguous; the per-step scalings form one
        # (12 x 4) matrix filled by a product with a fixed 0/1 scatter matrix.
        WT = np.ascontiguousarray(W.T)        # (20, 9)
        T12 = np.zeros((48, 12))              # vec(D12) = T12 [az; c8], D12 = [diag(az); diag(c8) S8]
        for c in range(4):
            T12[4 * c + c, c] = 1.0                       # row c      <- az_c        (own mass)
            T12[4 * (4 + c) + c, 4 + c] = 1.0             # row 4+c    <- roll term of corner c
            T12[4 * (8 + c) + c, 8 + c] = 1.0             # row 8+c    <- pitch term of corner c
        O8 = np.ones((8, 1))
        v = np.zeros(13)
        zdd, scale, c8 = v[0:1], v[1:13], v[5:13]
        z8 = np.zeros(8)
        D12 = np.zeros((12, 4))
        D12T = D12.T                          # BLAS takes the transposed view as is
        D12f = D12.reshape(48)
        PT = P.T
        blocks = np.empty((20, n_rows))
        prod, m8, h8 = blocks[0:12], blocks[4:12], blocks[12:20]
        outT = np.empty((4, n_rows))
        dot, mul = np.dot, np.multiply

        def run() -> None:
            dot(M, u, out=v)                  # [zdd, az_i, sign Ay/B, sign Ax/L]
            dot(O8, zdd, out=z8)
            mul(c8, z8, out=c8)               # sign zdd Ay / B, sign zdd Ax / L per corner
            dot(T12, scale, out=D12f)
            dot(WT, PT, out=blocks)           # own mass, axle/side mass sums, heights; per sample
            mul(m8, h8, out=m8)               # (m_i + m_j) h
            dot(D12T, prod, out=outT)         # m_i az_i + load transfers, per corner
            np.copyto(out, outT.T)
        return run


@dataclass(frozen=True)
class HfltmInertia(Hfltm):
    """HFLTM with body-inertia terms (issue 17): n = 12, the nine of :class:`Hfltm` and
    ``q_roll_f q_roll_r q_pitch`` (kg)::

        F_c = HFLTM_c + q_roll,axle(c) (az_c - az_partner(c))/2 + q_pitch (az_c - az_side(c))/2

    with the partner the other corner of the axle and the side corner the other corner of the
    same side.  HFLTM's corner masses alone make the body's roll and pitch inertia about the
    strut tops ``sum m_c y_c^2`` and ``m a b`` (a dynamic index of 1); these terms carry the
    difference, from the rotational accelerations the corner accelerometers already give.  A
    rigid body needs ``q_pitch = (I_yy - m a b) / L^2``, but the estimates also take up what
    else follows the body's rotation (beam-axle and linkage dynamics): on the simulator's
    Defender they come out at -100...-300 kg where the inertia alone asks about -50, so they
    are estimated, not configured (README, "Body inertia").
    """

    params = Hfltm.params + ("q_roll_f", "q_roll_r", "q_pitch")
    param_units = Hfltm.param_units + ("kg", "kg", "kg")
    # per corner: (roll-term index, axle partner, pitch-term index, side corner)
    _INERTIA = (
        (9, 1, 11, 2),
        (9, 0, 11, 3),
        (10, 3, 11, 0),
        (10, 2, 11, 1),
    )

    def _az_gain_rows(self, p: list[float], ax: float, ay: float) -> list[list[float]]:
        """:meth:`Hfltm.az_gain` and the inertia terms': ``(q_roll + q_pitch)/2`` on the corner's own
        accelerometer, ``-q_roll/2`` on its axle partner's, ``-q_pitch/2`` on its side corner's."""
        rows = super()._az_gain_rows(p, ax, ay)
        for c, (qr, partner, qp, side) in enumerate(self._INERTIA):
            row = rows[c]
            row[c] += 0.5 * (p[qr] + p[qp])
            row[partner] -= 0.5 * p[qr]
            row[side] -= 0.5 * p[qp]
        return rows

    def _terms(self, az: np.ndarray) -> np.ndarray:
        """(3, 4): per corner, the regressor of each inertia parameter."""
        T = np.zeros((3, 4))
        for c, (qr, partner, qp, side) in enumerate(self._INERTIA):
            T[qr - 9, c] = 0.5 * (az[c] - az[partner])
            T[qp - 9, c] = 0.5 * (az[c] - az[side])
        return T

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        return super().predict(P[:, :9], u) + P[:, 9:12] @ self._terms(u[0:4])

    def predict_scalar(self, p: np.ndarray, u: np.ndarray) -> list[float]:
        y = super().predict_scalar(p[:9], u)
        for c, (qr, partner, qp, side) in enumerate(self._INERTIA):
            y[c] += float(p[qr]) * 0.5 * (float(u[c]) - float(u[partner])) \
                + float(p[qp]) * 0.5 * (float(u[c]) - float(u[side]))
        return y

    def bind(self, P: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
        """:meth:`Hfltm.bind` on the first nine columns, then one product adds the terms."""
        base = super().bind(P[:, :9], u, out)
        Tq = np.zeros((12, 4))                # vec(T) = Tq az
        for c, (qr, partner, qp, side) in enumerate(self._INERTIA):
            for row, other in ((qr - 9, partner), (qp - 9, side)):
                Tq[4 * row + c, c] += 0.5
                Tq[4 * row + c, other] -= 0.5
        az = u[0:4]
        T = np.zeros((3, 4))
        Tf = T.reshape(12)
        Pq = P[:, 9:12]
        extra = np.empty_like(out)
        dot, add = np.dot, np.add

        def run() -> None:
            base()
            dot(Tq, az, out=Tf)
            dot(Pq, T, out=extra)
            add(out, extra, out=out)
        return run


def warp_mode(strut_track_front_m: float, strut_track_rear_m: float) -> tuple[float, float, float, float]:
    """The strut forces' warp mode (fl, fr, rl, rr), unit length, for struts ``s_f`` and ``s_r``
    apart: ``(1/s_f, -1/s_f, -1/s_r, 1/s_r)``, the force pattern that neither lifts, rolls nor
    pitches the body, so that the body's accelerations cannot predict it (the suspension's twist,
    statically indeterminate).  With the struts closer together on one axle (a beam axle's
    springs inside its wheels), that axle's forces are larger for the same twist."""
    v = (1.0 / strut_track_front_m, -1.0 / strut_track_front_m, -1.0 / strut_track_rear_m, 1.0 / strut_track_rear_m)
    n = math.sqrt(sum(x * x for x in v))
    return tuple(x / n for x in v)


#: the warp mode of struts equally spaced on both axles; ``[estimator] warp_std_N`` gives the warp
#: its variance along this, turned to the vehicle's strut spacing by :class:`rt.pipeline.Pipeline`
WARP = warp_mode(1.0, 1.0)


def friction_sign_gains(asym: float) -> tuple[float, float]:
    """The friction sign's gains (compression, rebound) for a strut whose compression friction is
    ``1 + asym`` times its rebound friction: ``((1 + asym) / (1 + asym/2), 1 / (1 + asym/2))``,
    whose mean is 1, so that the friction parameter is the mean of the two.  Over a drive a strut
    compresses about as long as it extends, so an asymmetric friction does not average out: the
    load cell reads ``asym/2`` of the rebound friction less than the body's share on average, and
    with a symmetric model the corner masses took it (the simulated Defender's mass 0.4 % low)."""
    return (1.0 + asym) / (1.0 + 0.5 * asym), 1.0 / (1.0 + 0.5 * asym)


@dataclass(frozen=True)
class HfltmFriction(HfltmInertia):
    """:class:`HfltmInertia` with per-corner strut friction (issue 17): n = 16, the twelve and
    ``f_fl f_fr f_rl f_rr`` (N), Coulomb friction the load cell does not see::

        F_c = HfltmInertia_c - f_c s_c,     s_c = tanh(v_c / SIGN_VEL_MPS) x (g_in if v_c > 0 else g_out)

    with ``v_c`` the strut's compression velocity (the mapping's strut-velocity filter), given
    as four more inputs ``s_fl..s_rr`` that the pipeline computes before the estimator's step,
    and ``(g_in, g_out)`` = :func:`friction_sign_gains` of the struts' compression/rebound
    asymmetry (``[vehicle] strut_friction_asym``; 1, 1 without one), so that ``f_c`` is the mean
    of the compression and rebound friction.
    The body feels the strut's whole force, spring, damper and friction; the load cell sits
    beside the friction and reads the rest, so the model's prediction of the cell is the
    body's force less the friction, which opposes the compression velocity.  ``s`` is a smooth
    sign: at the strut-velocity filter's noise (a few mm/s) a sharp sign would follow the noise.
    """

    params = HfltmInertia.params + ("f_fl", "f_fr", "f_rl", "f_rr")
    param_units = HfltmInertia.param_units + ("N", "N", "N", "N")
    inputs = Hfltm.inputs + ("s_fl", "s_fr", "s_rl", "s_rr")
    #: tanh scale of the friction's sign model (m/s); chosen with the strut-velocity filter's
    #: time constant on rural seed 1 and urban seed 11 (README "Strut friction")
    SIGN_VEL_MPS = 0.04
    #: per corner, the friction parameter's index
    _FRICTION = (12, 13, 14, 15)

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        return super().predict(P[:, :12], u[:6]) - P[:, 12:16] * u[6:10]

    def predict_scalar(self, p: np.ndarray, u: np.ndarray) -> list[float]:
        y = super().predict_scalar(p[:12], u[:6])
        return [y[c] - float(p[f]) * float(u[6 + c]) for c, f in enumerate(self._FRICTION)]

    def bind(self, P: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
        """:meth:`HfltmInertia.bind` on the first twelve columns, then the friction in place."""
        base = super().bind(P[:, :12], u[:6], out)
        Pf, s = P[:, 12:16], u[6:10]
        extra = np.empty_like(out)
        mul, sub = np.multiply, np.subtract

        def run() -> None:
            base()
            mul(Pf, s, out=extra)
            sub(out, extra, out=out)
        return run


@dataclass(frozen=True)
class HfltmAero(HfltmFriction):
    """:class:`HfltmFriction` with the speed's pitch load transfer (issue 17): n = 17, the sixteen
    and ``k_aero`` (N s^2/m^2), as the dissertation's MLTM has it [118]::

        F_c = HfltmFriction_c + sign_c k_aero v|v| / 2,     sign = (-1, -1, +1, +1) (front, rear)

    with ``v`` the vehicle's speed, one more input.  At a steady speed the body's acceleration
    is zero, so the HFLTM's ``Ax`` terms see nothing, yet the aerodynamic drag acts at its own
    height while the drive force that balances it comes in at the pitch centres: a pitch moment
    that grows with ``v^2`` and moves load from one axle to the other (``k_aero`` is that
    transfer per axle per (m/s)^2, split equally between the axle's corners).  Without it the
    transfer goes into the corner masses, and ``a`` follows the speed: on the simulator's rural
    drives +2.3 cm at 24 m/s, 0 at 11 m/s.  ``k_aero`` comes from the vehicle description
    (:meth:`rt.config.VehicleConfig.aero_pitch_k`) and is held; with no speed signal the input is 0.
    """

    params = HfltmFriction.params + ("k_aero",)
    param_units = HfltmFriction.param_units + ("N s2/m2",)
    inputs = HfltmFriction.inputs + ("speed",)
    #: the parameter's index, and per corner the sign of its load transfer (Hfltm._ROWS' pitch signs)
    _AERO = 16
    AERO_SIGN = tuple(r[5] for r in Hfltm._ROWS)

    def _aero_terms(self, speed: float) -> np.ndarray:
        return 0.5 * speed * abs(speed) * np.asarray(self.AERO_SIGN)

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        return super().predict(P[:, :16], u[:10]) + np.outer(P[:, 16], self._aero_terms(float(u[10])))

    def predict_scalar(self, p: np.ndarray, u: np.ndarray) -> list[float]:
        y = super().predict_scalar(p[:16], u[:10])
        v = float(u[10])
        return [y[c] + float(p[16]) * 0.5 * v * abs(v) * s for c, s in enumerate(self.AERO_SIGN)]

    def bind(self, P: np.ndarray, u: np.ndarray, out: np.ndarray) -> Callable[[], None]:
        """:meth:`HfltmFriction.bind` on the first sixteen columns, then the speed's term in place."""
        base = super().bind(P[:, :16], u[:10], out)
        col = P[:, 16:17]
        sign = np.asarray(self.AERO_SIGN, dtype=float)
        row = np.empty((1, 4))
        extra = np.empty_like(out)
        mul, add, dot = np.multiply, np.add, np.dot

        def run() -> None:
            base()
            v = float(u[10])
            mul(sign, 0.5 * v * abs(v), out=row[0])
            dot(col, row, out=extra)
            add(out, extra, out=out)

        return run


def hfltm_for(n_params: int, wheelbase_m: float, track_m: float) -> Hfltm:
    """The HFLTM a filter configuration of ``n_params`` parameters is for (9, 12, 16 or 17)."""
    for cls in (Hfltm, HfltmInertia, HfltmFriction, HfltmAero):
        if n_params == len(cls.params):
            return cls(wheelbase_m=wheelbase_m, track_m=track_m)
    raise ValueError(f"an HFLTM has {len(Hfltm.params)} parameters, {len(HfltmInertia.params)} with "
                     f"body inertia, {len(HfltmFriction.params)} with body inertia and strut friction, or "
                     f"{len(HfltmAero.params)} with those and the speed's pitch load transfer; "
                     f"the estimator configuration has {n_params}")


@dataclass(frozen=True)
class Mltm:
    """Modified Load Transfer Model [117]-[132]: strut-top accelerometers.

    Parameters: ``m_fl m_fr m_rl m_rr`` (kg), ``h_r``, ``h_p`` (m), aerodynamic ``C``
    (N s^2/m^2 per m of height, as [118]).  Inputs: ``az_fl..az_rr``, ``ax``, ``ay``
    (m/s^2), speed ``vx`` (m/s), body ``roll``, ``pitch`` (rad).  Outputs: the four
    strut forces and the bounce force ``F_bounce = sum m_i az_i`` [132].
    """

    wheelbase_m: float = 2.79
    track_m: float = 1.49

    params = ("m_fl", "m_fr", "m_rl", "m_rr", "h_r", "h_p", "C")
    param_units = ("kg", "kg", "kg", "kg", "m", "m", "N s2/m3")
    inputs = ("az_fl", "az_fr", "az_rl", "az_rr", "ax", "ay", "vx", "roll", "pitch")
    outputs = ("F_fl", "F_fr", "F_rl", "F_rr", "F_bounce")
    roll_params = (4,)
    pitch_params = (5,)

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        m = [P[:, i] for i in range(4)]
        hr, hp, C = P[:, 4], P[:, 5], P[:, 6]
        az = u[0:4]
        Ax, Ay, vx, phi, theta = u[4] / G_MPS2, u[5] / G_MPS2, u[6], u[7], u[8]
        zdd = float(np.mean(az))
        B, L = self.track_m, self.wheelbase_m
        mbar = m[0] + m[1] + m[2] + m[3]
        front, rear = m[0] + m[1], m[2] + m[3]
        left, right = m[0] + m[2], m[1] + m[3]
        aero = hp * vx * vx * C / L
        Y = np.empty((P.shape[0], 5))
        # [128]-[131]
        Y[:, 0] = (m[0] * az[0] - front * zdd / B * Ay * hr - left * zdd / L * Ax * hp
                   - aero * left / mbar - front * hr * zdd * phi / B - left * hp * zdd * theta / L)
        Y[:, 1] = (m[1] * az[1] + front * zdd / B * Ay * hr - right * zdd / L * Ax * hp
                   - aero * right / mbar + front * hr * zdd * phi / B - right * hp * zdd * theta / L)
        Y[:, 2] = (m[2] * az[2] - rear * zdd / B * Ay * hr + left * zdd / L * Ax * hp
                   + aero * left / mbar - rear * hr * zdd * phi / B + left * hp * zdd * theta / L)
        Y[:, 3] = (m[3] * az[3] + rear * zdd / B * Ay * hr + right * zdd / L * Ax * hp
                   + aero * right / mbar + rear * hr * zdd * phi / B + right * hp * zdd * theta / L)
        Y[:, 4] = m[0] * az[0] + m[1] * az[1] + m[2] * az[2] + m[3] * az[3]   # [132]
        return Y

    def bind(self, P, u, out):
        return _generic_bind(self.predict, P, u, out)


@dataclass(frozen=True)
class Ltm:
    """Load Transfer Model [105]-[110], CG-mounted accelerometer.

    Parameters: total sprung mass ``m`` (kg), CG position ``a`` (front axle to CG)
    and ``l`` (left track to CG) (m), ``h_r``, ``h_p`` (m), aerodynamic ``C``.
    Inputs: ``az``, ``ax``, ``ay`` at the CG (m/s^2), ``vx`` (m/s), ``roll``,
    ``pitch`` (rad).  Outputs: four strut forces and ``F_bounce = m az`` [110].
    """

    wheelbase_m: float = 2.79
    track_m: float = 1.49

    params = ("m", "a", "l", "h_r", "h_p", "C")
    param_units = ("kg", "m", "m", "m", "m", "N s2/m3")
    inputs = ("az", "ax", "ay", "vx", "roll", "pitch")
    outputs = ("F_fl", "F_fr", "F_rl", "F_rr", "F_bounce")
    roll_params = (3,)
    pitch_params = (4,)

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        m, a, l, hr, hp, C = (P[:, i] for i in range(6))
        Az, Ax, Ay, vx, phi, theta = u[0], u[1] / G_MPS2, u[2] / G_MPS2, u[3], u[4], u[5]
        B, L = self.track_m, self.wheelbase_m
        b, r = L - a, B - l
        k = m * Az / (B * L)
        aero = hp * vx * vx * C / (B * L)
        Y = np.empty((P.shape[0], 5))
        # [106]-[109]
        Y[:, 0] = k * (b * r - Ay * b * hr - Ax * r * hp) - r * aero - k * b * hr * phi - k * r * hp * theta
        Y[:, 1] = k * (b * l + Ay * b * hr - Ax * l * hp) - l * aero + k * b * hr * phi - k * l * hp * theta
        Y[:, 2] = k * (a * r - Ay * a * hr + Ax * r * hp) + r * aero - k * a * hr * phi + k * r * hp * theta
        Y[:, 3] = k * (a * l + Ay * a * hr + Ax * l * hp) + l * aero + k * a * hr * phi + k * l * hp * theta
        Y[:, 4] = m * Az                                                     # [110]
        return Y

    def bind(self, P, u, out):
        return _generic_bind(self.predict, P, u, out)


@dataclass(frozen=True)
class RollPlane:
    """Simple roll/pitch plane model [71]-[73], a regression demonstration.

    Parameters: ``m`` (kg), roll inertia ``J_roll`` and pitch inertia ``J_pitch``
    (kg m^2), CG height ``h`` (m).  Inputs: dynamic suspension forces
    ``SF_fl..SF_rr`` (N) and ``ax``, ``ay`` (m/s^2).  Outputs: bounce, roll and
    pitch accelerations::

        m zdd = sum SF                                        [71]
        J_roll phidd = l (SF_fl + SF_rl) - r (SF_fr + SF_rr) + m h ay   [72]
        J_pitch thetadd = -a (SF_fl + SF_fr) + b (SF_rl + SF_rr) + m h ax  [73]

    The dissertation writes ``A_y`` here without saying g; we use m/s^2 so that
    ``m h ay`` is a moment in N m.  Its [72] pairs "J_phi" with the values it calls
    the roll inertia; we name the inertias by axis.
    """

    a_m: float = 1.4
    b_m: float = 1.39
    l_m: float = 0.745
    r_m: float = 0.745

    params = ("m", "J_roll", "J_pitch", "h")
    param_units = ("kg", "kg m2", "kg m2", "m")
    inputs = ("SF_fl", "SF_fr", "SF_rl", "SF_rr", "ax", "ay")
    outputs = ("zdd", "roll_acc", "pitch_acc")
    roll_params = ()
    pitch_params = ()

    def predict(self, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(P)
        m, jr, jp, h = (P[:, i] for i in range(4))
        fl, fr, rl, rr, ax, ay = (float(v) for v in u)
        Y = np.empty((P.shape[0], 3))
        Y[:, 0] = (fl + fr + rl + rr) / m
        Y[:, 1] = (self.l_m * (fl + rl) - self.r_m * (fr + rr) + m * h * ay) / jr
        Y[:, 2] = (-self.a_m * (fl + fr) + self.b_m * (rl + rr) + m * h * ax) / jp
        return Y

    def bind(self, P, u, out):
        return _generic_bind(self.predict, P, u, out)


@dataclass(frozen=True)
class SpringMass:
    """Forced spring-mass system [55]: ``x' = v``, ``v' = (-k x + F) / m``.

    State ``[x (m), v (m/s)]``, parameter ``m`` (kg), input force ``F`` (N); the
    stiffness ``k`` is known.  The dissertation forces it with ``200 sin(t)`` and
    does not print ``k``; ``k = 400 N/m`` is our choice (natural frequency 2 rad/s
    at 100 kg, away from the 1 rad/s forcing).
    """

    k_Npm: float = 400.0

    states = ("x", "v")
    params = ("m",)
    param_units = ("kg",)
    inputs = ("F",)
    measured = (0,)           # H = [1 0] [59]

    def derivative(self, X: np.ndarray, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        dX = np.empty_like(X)
        dX[:, 0] = X[:, 1]
        dX[:, 1] = (-self.k_Npm * X[:, 0] + u[0]) / P[:, 0]
        return dX


@dataclass(frozen=True)
class SpringMassDamper:
    """Forced spring-mass-damper [63]: ``v' = (-k x - c v + F) / m``.

    State ``[x, v]``, parameters ``m`` (kg), ``k`` (N/m), ``c`` (N s/m), input ``F``
    (N).  The printed [63] has ``c/m * x``; a damper acts on velocity, so we use
    ``c/m * v``.
    """

    states = ("x", "v")
    params = ("m", "k", "c")
    param_units = ("kg", "N/m", "N s/m")
    inputs = ("F",)
    measured = (0,)           # H = [1 0 0 0 0] [67]

    def derivative(self, X: np.ndarray, P: np.ndarray, u: np.ndarray) -> np.ndarray:
        dX = np.empty_like(X)
        dX[:, 0] = X[:, 1]
        dX[:, 1] = (-P[:, 1] * X[:, 0] - P[:, 2] * X[:, 1] + u[0]) / P[:, 0]
        return dX


def derived_geometry(corner_mass_kg: np.ndarray, wheelbase_m: float, track_m: float) -> dict[str, float]:
    """Total sprung mass and CG position from the four corner masses [124]-[125].

    ``a = (m_rl + m_rr) L / m`` (front axle to CG), ``l = (m_fr + m_rr) B / m``
    (left track line to CG); ``b = L - a``, ``r = B - l``.
    """
    m_fl, m_fr, m_rl, m_rr = (float(v) for v in corner_mass_kg[:4])
    m = m_fl + m_fr + m_rl + m_rr
    if not m > 0:
        nan = float("nan")
        return {"sprung_mass_kg": m, "a_m": nan, "b_m": nan, "l_m": nan, "r_m": nan}
    a = (m_rl + m_rr) * wheelbase_m / m
    l = (m_fr + m_rr) * track_m / m
    return {"sprung_mass_kg": m, "a_m": a, "b_m": wheelbase_m - a, "l_m": l, "r_m": track_m - l}
