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

    sf_own, sf_partner         strut force of this corner and of the other corner of its axle (N)
    az_unsprung(_partner)      unsprung vertical specific force, this corner and its partner (m/s^2)
    roll                       s_y share/(L B) m_s ay: the sprung mass's lateral force on this axle / B (N/m)
    pitch                      s_x share/(L B) m_s ax: the same for the longitudinal force (N/m)
    eta_height, eta_roll       roll x sign(ay) sum(D)/h_s and roll x sign(ay) (D_rl - D_rr)/B [149]
    friction                   tanh(v / 0.02 m/s) of the strut compression velocity
    yaw_acc                    yaw acceleration (rad/s^2)
    body_roll                  s_y share/(L B) m_s g phi: the gravity share of the measured ay (phi from
                               the displacements over each axle's strut spacing, body_roll_rad)
    arb                        D_i - D_partner, the anti-roll bar's twist at this axle (m)
    unsprung_lat               s_y (m_u,i + m_u,partner) ay / B: the unsprung masses' lateral force / B (N/m)
    const                      1 (N)

**Physics first.** Every coefficient is a quantity of the vehicle: without a
calibration they come from the ``[vehicle]`` description (:class:`Chassis`, each key
with units, default and how to measure it) through :func:`physical_coefficients`:

* a beam axle whose springs sit at ``s`` inside the track ``B`` passes ``(1 + s/B)/2`` of
  its own strut to the tyre and ``(1 - s/B)/2`` of the other; its roll inertia ``I``
  couples the wheels' accelerations: ``m_ax/4 + I/B^2`` own, ``m_ax/4 - I/B^2`` partner;
  an independent wheel passes its own strut (1) and its own unsprung mass;
* the lateral force that the links carry to the body at the roll centre transfers
  ``F_y h_rc / B`` between the tyres without passing the springs: ``roll`` = ``h_rc``
  of the axle (m), ``body_roll`` = ``-h_rc``; ``pitch`` = the axle's pitch-centre
  (anti-dive / anti-squat) height; ``yaw_acc`` = ``-+h_rc I_z/(L B)`` from the yaw
  inertia's share of the axle forces; a beam axle's own mass adds ``unsprung_lat`` =
  wheel-centre height;
* the anti-roll bar acts beside the strut, where its load cell cannot see it: ``arb`` =
  the bar's rate at the wheel (times ``s/B`` on a beam axle);
* the strut's Coulomb friction, which a pressure transducer does not see: ``friction``.

``rt calibrate`` fits the same coefficients, pulled toward these values
(tools/calibrate), so the static load always goes through the strut and unsprung
terms and a calibration made empty still holds loaded.  The dissertation's Table 9.1
form (``h_rc`` 0.57, ``h_pc`` 0.96 for the Defender) is :meth:`MappingConfig.dissertation`,
kept for comparison only.

Pure numpy; ``map`` allocates nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..estimation.models import G_MPS2

FEATURES = ("sf_own", "sf_partner", "az_unsprung", "az_unsprung_partner", "roll", "pitch", "eta_height",
            "eta_roll", "friction", "yaw_acc", "body_roll", "arb", "unsprung_lat", "const")
N_FEATURES = len(FEATURES)
# a calibration whose validation RMS on any wheel is above this share of the static load
# is refused (rt calibrate --max-error, its validate(), rt fleet analyze, the hold-out tool)
VALIDATION_MAX_ERROR_PCT = 3.0
FRICTION_VEL_MPS = 0.02          # tanh scale of the strut-velocity friction feature
#: beyond its training drives' lateral range (MappingConfig.ay_range_mps2) a calibration hands
#: over to the description: fully at (1 + CAL_BLEND_SPAN) x the range (calibration_weight)
CAL_BLEND_SPAN = 0.5
# the strut-velocity filter (NormalForceMapping.strut_velocity): the complementary filter's time
# constant with both accelerometers, and the displacement rate's low-pass without them
STRUT_VEL_TAU_S = 0.13
STRUT_VEL_LOWPASS_S = 0.005
# the complementary filter's integral term: the relative acceleration's bias (the two
# accelerometers' offsets) is learned on this time scale, so a constant one leaves no steady
# velocity; without it the velocity sits at bias x STRUT_VEL_TAU_S (the simulated Defender's
# rear-right strut: 7 mm/s in a steady turn, its friction feature at 0.34 of the friction)
STRUT_VEL_BIAS_S = 2.0
PARTNER = (1, 0, 3, 2)
SIGN_Y = np.array([-1.0, 1.0, -1.0, 1.0])
SIGN_X = np.array([-1.0, -1.0, 1.0, 1.0])


#: The ``[vehicle]`` keys of the mapping's physics: name -> (unit, default, how to find it).
#: A key left out takes its default, is listed in the mapping's ``defaulted`` and keeps
#: the output marked uncalibrated (it is so until ``rt calibrate`` has validated a fit).
CHASSIS_KEYS: dict[str, tuple[str, Any, str]] = {
    "suspension_front": ("", "independent", "'beam' (a rigid axle) or 'independent'"),
    "suspension_rear": ("", "independent", "'beam' (a rigid axle) or 'independent'"),
    "spring_track_front_m": ("m", None, "lateral distance between the strut axes at the axle (beam axles; "
                             "default the track: tape measure between the strut mounts)"),
    "spring_track_rear_m": ("m", None, "as spring_track_front_m"),
    "roll_centre_front_m": ("m", 0.10, "roll-centre height above ground: the manufacturer's kinematics sheet, or "
                            "the Panhard rod / Watt link / A-frame joint height on a beam axle"),
    "roll_centre_rear_m": ("m", 0.10, "as roll_centre_front_m"),
    "pitch_centre_front_m": ("m", 0.0, "anti-dive: h for which braking moves m_s a_x h / L onto the front tyres "
                             "past the springs; L tan(anti-dive angle) x brake share x m / m_s"),
    "pitch_centre_rear_m": ("m", 0.0, "anti-lift/anti-squat, as pitch_centre_front_m for the rear axle"),
    "anti_roll_bar_front_Npm": ("N/m", 0.0, "bar rate at the wheel: force per metre of left-right travel "
                                "difference (bar torsion rate / motion ratio^2 / half lever^2); 0 = no bar"),
    "anti_roll_bar_rear_Npm": ("N/m", 0.0, "as anti_roll_bar_front_Npm"),
    "axle_roll_inertia_front_kgm2": ("kg m^2", None, "beam axle's roll inertia about its centre (default "
                                     "0.55 m_axle (B/2)^2: wheels and hubs near the ends)"),
    "axle_roll_inertia_rear_kgm2": ("kg m^2", None, "as axle_roll_inertia_front_kgm2"),
    "panhard_slope_front": ("", 0.0, "beam axle located by a Panhard rod: rise of the rod toward its body end "
                            "over its length (tan of its inclination); 0 for a Watt link, A-frame or none"),
    "panhard_slope_rear": ("", 0.0, "as panhard_slope_front"),
    "panhard_axle_end_front_m": ("m", 0.0, "lateral position of the rod's axle end from the axle centre, + left"),
    "panhard_axle_end_rear_m": ("m", 0.0, "as panhard_axle_end_front_m"),
    "wheel_radius_m": ("m", 0.35, "loaded tyre radius: height of the wheel centre"),
    "tyre_rate_Npm": ("N/m", 250000.0, "tyre vertical stiffness at its working pressure: the tyre maker's load/"
                      "deflection data, or the change of a wheel-scale reading per metre the wheel centre sinks "
                      "(passenger and light-truck tyres 180 000-320 000); the tyres' own roll adds to what the "
                      "struts show, so the gravity share of ay is the body's whole roll; 0 leaves it out"),
    "strut_friction_front_N": ("N", 0.0, "Coulomb friction of one strut that its load cell does not see "
                               "(seal and bushing): half the force hysteresis of a slow cycle on a test rig"),
    "strut_friction_rear_N": ("N", 0.0, "as strut_friction_front_N"),
    "yaw_inertia_kgm2": ("kg m^2", 0.0, "sprung body's yaw inertia about its CG (roughly 0.3 m_s (L^2 + B^2) / 2); "
                         "0 leaves the yaw-acceleration term out"),
    "imu_x_m": ("m", None, "IMU (the ax/ay accelerometer) behind the front axle centre line, measured along the "
                "body: with imu_y_m and imu_z_m its lever arm from the CG; not given = the IMU is taken to "
                "be at the CG and its ax/ay are used as they are"),
    "imu_y_m": ("m", 0.0, "IMU left of the vehicle's centre line (right is negative)"),
    "imu_z_m": ("m", 0.0, "IMU above the sprung CG (below is negative): its height above the ground minus "
                "the CG height of the vehicle described"),
}


@dataclass(frozen=True)
class Chassis:
    """The vehicle description the physical mapping needs; ``given`` names the keys set."""

    values: tuple[tuple[str, Any], ...] = ()

    def get(self, key: str) -> Any:
        return dict(self.values).get(key, CHASSIS_KEYS[key][1])

    @property
    def given(self) -> frozenset[str]:
        return frozenset(k for k, _ in self.values)

    @property
    def defaulted(self) -> tuple[str, ...]:
        return tuple(k for k in CHASSIS_KEYS if k not in self.given and not self._irrelevant(k))

    def _irrelevant(self, key: str) -> bool:
        if key in ("imu_y_m", "imu_z_m"):
            return self.get("imu_x_m") is None      # no lever arm without the IMU's position
        # spring track and axle inertia describe beam axles only
        for axle in ("front", "rear"):
            if key in (f"spring_track_{axle}_m", f"axle_roll_inertia_{axle}_kgm2", f"panhard_slope_{axle}",
                       f"panhard_axle_end_{axle}_m"):
                return self.get(f"suspension_{axle}") != "beam"
        return False


@dataclass(frozen=True)
class ImuLever:
    """Where the IMU sits, for moving its ax/ay to the sprung CG (:func:`acc_at_cg`).

    ``x_m`` behind the front axle, ``y_m`` left of the centre line, ``z_m`` above the CG;
    ``track_front_m``/``track_rear_m`` the lateral spacing of the strut-top accelerometers
    (the spring track of a beam axle, the track otherwise) that give the body's roll
    acceleration.  ``on`` False: the IMU is taken to be at the CG.
    """

    on: bool = False
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    track_front_m: float = 1.0
    track_rear_m: float = 1.0

    @staticmethod
    def of(chassis: Chassis, track_m: float) -> "ImuLever":
        x = chassis.get("imu_x_m")
        spacing = []
        for axle in ("front", "rear"):
            s = chassis.get(f"spring_track_{axle}_m") if chassis.get(f"suspension_{axle}") == "beam" else None
            spacing.append(track_m if s is None else float(s))
        if x is None:
            return ImuLever(track_front_m=spacing[0], track_rear_m=spacing[1])
        return ImuLever(True, float(x), float(chassis.get("imu_y_m")), float(chassis.get("imu_z_m")), *spacing)

    def as_array(self) -> np.ndarray:
        """The kernel's ``imu_lever`` spec: on, x, y, z, front and rear accelerometer spacing."""
        return np.array([float(self.on), self.x_m, self.y_m, self.z_m, self.track_front_m, self.track_rear_m])


def body_roll_rad(disp_m, strut_track_front_m: float, strut_track_rear_m: float) -> float:
    """The body's roll relative to the axles from the strut displacements (rad, left up +):
    each axle's right-minus-left compression over the spacing of its struts, averaged."""
    return 0.5 * ((disp_m[1] - disp_m[0]) / strut_track_front_m + (disp_m[3] - disp_m[2]) / strut_track_rear_m)


def tyre_roll_rad(force_N, sprung_mass_kg: float, a_m: float, l_m: float, wheelbase_m: float,
                  track_m: float, unsprung_mass_kg, tyre_rate_Npm: float) -> float:
    """The axles' roll on their tyres (rad, left up +) from the tyre normal forces: each axle's
    right-minus-left load beyond its static difference, over the tyre rate and the track,
    averaged.  The struts' displacements (:func:`body_roll_rad`) show only the body's roll
    relative to the axles; the accelerometer reads gravity through both."""
    if not tyre_rate_Npm > 0:
        return 0.0
    L, B = wheelbase_m, track_m
    k = G_MPS2 * sprung_mass_kg * (2.0 * l_m - B) / (L * B)     # static right-minus-left per metre of share
    ds_f = k * (L - a_m) + G_MPS2 * (unsprung_mass_kg[1] - unsprung_mass_kg[0])
    ds_r = k * a_m + G_MPS2 * (unsprung_mass_kg[3] - unsprung_mass_kg[2])
    return 0.5 * ((force_N[1] - force_N[0] - ds_f) + (force_N[3] - force_N[2] - ds_r)) / (B * tyre_rate_Npm)


def calibration_weight(ay_mps2, ay_range_mps2: float):
    """The calibration's share of the mapping's coefficients at this lateral acceleration (at the
    CG), the description's the rest: 1 within the training drives' range, falling linearly to 0
    at (1 + CAL_BLEND_SPAN) x the range (a fit has no evidence beyond what it was fitted on);
    1 everywhere for a range of 0 (none recorded).  Scalars or arrays."""
    if not ay_range_mps2 > 0:
        return np.ones_like(ay_mps2, dtype=float) if np.ndim(ay_mps2) else 1.0
    return np.clip(1.0 - (np.abs(ay_mps2) - ay_range_mps2) / (CAL_BLEND_SPAN * ay_range_mps2), 0.0, 1.0)


def bar_rates(chassis: Chassis) -> tuple[float, float, float, float]:
    """Each corner's anti-roll-bar rate (N/m, fl fr rl rr): the bar pushes the body up at a
    corner by ``rate (D_i - D_partner)`` (and the wheel down), beside the strut, so its load
    cell does not see it.  The mapping's ``arb`` feature is the same force at the tyre; the
    estimator adds it to the strut force (:class:`rt.pipeline.Pipeline`)."""
    f, r = float(chassis.get("anti_roll_bar_front_Npm")), float(chassis.get("anti_roll_bar_rear_Npm"))
    return (f, f, r, r)


def acc_at_cg(ax_mps2: float, ay_mps2: float, yaw_rate_radps: float, yaw_acc_radps2: float,
              az_body_mps2, a_m: float, l_m: float, wheelbase_m: float, track_m: float,
              lever: ImuLever) -> tuple[float, float]:
    """The IMU's ax, ay moved to the sprung CG (rigid body, small angles).

    An accelerometer ``r = (r_x, r_y, r_z)`` from the CG reads, besides the CG's own
    acceleration, ``-r_x r^2 - r_y r'`` + ``r_z theta''`` (ax) and ``-r_y r^2 + r_x r'``
    ``- r_z phi''`` (ay): yaw rate ``r`` and its rate ``r'`` from the gyro, the roll and pitch
    accelerations ``phi''``, ``theta''`` from the strut-top accelerometers (their
    left-right and front-rear differences).  ``r_x = a - x``, ``r_y = y - (B/2 - l)`` follow
    the estimated CG, so the lever arm moves with a payload.  The line of reasoning is
    the simulator's sensor model turned round; ``yaw_rate`` NaN leaves out the yaw terms.
    """
    if not lever.on:
        return ax_mps2, ay_mps2
    rx = a_m - lever.x_m
    ry = lever.y_m - (0.5 * track_m - l_m)
    rz = lever.z_m
    az = az_body_mps2
    phidd = 0.5 * ((az[0] - az[1]) / lever.track_front_m + (az[2] - az[3]) / lever.track_rear_m)
    thdd = ((az[2] + az[3]) - (az[0] + az[1])) / (2.0 * wheelbase_m)
    ax = ax_mps2 - thdd * rz
    ay = ay_mps2 + phidd * rz
    if yaw_rate_radps == yaw_rate_radps:
        r2 = yaw_rate_radps * yaw_rate_radps
        ax += r2 * rx + yaw_acc_radps2 * ry
        ay += r2 * ry - yaw_acc_radps2 * rx
    return ax, ay


def physical_coefficients(chassis: Chassis, wheelbase_m: float, track_m: float,
                          unsprung_mass_kg: tuple[float, float, float, float]) -> tuple[tuple[float, ...], ...]:
    """The mapping coefficients (4 x N_FEATURES) that follow from the vehicle description."""
    L, B = wheelbase_m, track_m
    fi = {f: i for i, f in enumerate(FEATURES)}
    iz = float(chassis.get("yaw_inertia_kgm2"))
    rows = []
    for i in range(4):
        axle = "front" if i < 2 else "rear"
        c = [0.0] * N_FEATURES
        m_i, m_j = unsprung_mass_kg[i], unsprung_mass_kg[PARTNER[i]]
        h_rc = float(chassis.get(f"roll_centre_{axle}_m"))
        arb = float(chassis.get(f"anti_roll_bar_{axle}_Npm"))
        fric = float(chassis.get(f"strut_friction_{axle}_N"))
        if chassis.get(f"suspension_{axle}") == "beam":
            s_tr = chassis.get(f"spring_track_{axle}_m")
            s_tr = B if s_tr is None else float(s_tr)
            m_ax = m_i + m_j
            inertia = chassis.get(f"axle_roll_inertia_{axle}_kgm2")
            inertia = 0.55 * m_ax * (B / 2) ** 2 if inertia is None else float(inertia)
            c[fi["sf_own"]], c[fi["sf_partner"]] = (1 + s_tr / B) / 2, (1 - s_tr / B) / 2
            c[fi["az_unsprung"]] = m_ax / 4 + inertia / B ** 2
            c[fi["az_unsprung_partner"]] = m_ax / 4 - inertia / B ** 2
            c[fi["arb"]] = arb * s_tr / B
            c[fi["friction"]] = fric * (1 + s_tr / B) / 2
            c[fi["unsprung_lat"]] = float(chassis.get("wheel_radius_m"))
            # an inclined Panhard rod's vertical force on the axle, tan F_y, lands mostly on the
            # wheel near its axle end: (1/2 + side y/B) of it, a per-wheel change of the roll term
            tan_p, y_p = float(chassis.get(f"panhard_slope_{axle}")), float(chassis.get(f"panhard_axle_end_{axle}_m"))
            c[fi["roll"]] += tan_p * (SIGN_Y[i] * B / 2 - y_p)
        else:
            c[fi["sf_own"]] = 1.0
            c[fi["az_unsprung"]] = m_i
            c[fi["arb"]] = arb
            c[fi["friction"]] = fric
        c[fi["roll"]] += h_rc
        c[fi["body_roll"]] = -h_rc
        c[fi["pitch"]] = float(chassis.get(f"pitch_centre_{axle}_m"))
        # yaw acceleration: the axle's link force carries I_z r' / L of the body's turning, and
        # reaches the wheels as its ay share does (the roll coefficient, a Panhard rod's vertical
        # part included); a beam axle's own mass, L/2 from the CG, is turned by its tyres, whose
        # force acts the wheel radius below the axle (as unsprung_lat carries its ay)
        yaw = c[fi["roll"]] * iz
        if chassis.get(f"suspension_{axle}") == "beam":
            yaw += float(chassis.get("wheel_radius_m")) * (m_i + m_j) * L * L / 2
        c[fi["yaw_acc"]] = -SIGN_Y[i] * SIGN_X[i] * yaw / (L * B)
        rows.append(tuple(float(v) for v in c))
    return tuple(rows)


@dataclass(frozen=True)
class MappingConfig:
    """Mapping coefficients, one row of ``N_FEATURES`` per wheel (fl fr rl rr)."""

    coef: tuple[tuple[float, ...], ...] = ()
    h_s_m: float = 0.21                    # Table 9.1: suspension height for eta
    source: str = "vehicle description (uncalibrated)"
    calibrated: bool = False               # a validated rt calibrate fit; False sets MAP_UNCALIBRATED
    defaulted: tuple[str, ...] = ()        # [vehicle] keys of the description left at their defaults
    #: per wheel, the share of the estimator's strut-friction force (HfltmFriction: f_c s_c) the
    #: wheel's normal force takes; nonzero on an axle whose friction the description does not
    #: give (the uncalibrated mapping then uses the estimate); () or zeros: none
    friction_gain: tuple[float, ...] = ()
    #: a calibration's lateral range: the |ay| (m/s^2, at the CG) its training drives reached
    #: (rt calibrate: their 99th percentile); beyond it the coefficients return to ``prior_coef``,
    #: the description's, by calibration_weight.  0: the coefficients everywhere
    ay_range_mps2: float = 0.0
    prior_coef: tuple[tuple[float, ...], ...] = ()

    @property
    def scaled(self) -> bool:
        """The mapped load transfer has its scale: a validated calibration, or a description
        that leaves no key at its default (the time to lift's ``auto``)."""
        return self.calibrated or not self.defaulted

    @staticmethod
    def physical(chassis: Chassis, wheelbase_m: float, track_m: float,
                 unsprung_mass_kg: tuple[float, float, float, float]) -> "MappingConfig":
        missing = chassis.defaulted
        src = "vehicle description (uncalibrated" + (f"; defaulted: {', '.join(missing)})" if missing else ")")
        # an axle without a described friction takes the estimator's, with the share a described
        # one would have (the friction coefficient per newton of strut friction)
        per_newton = physical_coefficients(Chassis(tuple(kv for kv in chassis.values if not kv[0].startswith(
            "strut_friction_")) + (("strut_friction_front_N", 1.0), ("strut_friction_rear_N", 1.0))),
            wheelbase_m, track_m, unsprung_mass_kg)
        fi = FEATURES.index("friction")
        gain = tuple(0.0 if f"strut_friction_{'front' if i < 2 else 'rear'}_N" in chassis.given else per_newton[i][fi]
                     for i in range(4))
        return MappingConfig(coef=physical_coefficients(chassis, wheelbase_m, track_m, unsprung_mass_kg),
                             source=src, defaulted=missing, friction_gain=gain)

    @staticmethod
    def dissertation(unsprung_mass_kg: tuple[float, float, float, float], h_rc_m: float = 0.57,
                     h_pc_m: float = 0.96, h_s_m: float = 0.21) -> "MappingConfig":
        """Table 9.1's coefficients, fitted to the Defender: for comparison, never a default."""
        rows = tuple((1.0, 0.0, float(m_u), 0.0, h_rc_m, h_pc_m) + (0.0,) * (N_FEATURES - 6)
                     for m_u in unsprung_mass_kg)
        return MappingConfig(coef=rows, h_s_m=h_s_m, source="dissertation Table 9.1 (another vehicle's fit)")

    def validate(self) -> "MappingConfig":
        arr = np.asarray(self.coef, dtype=float)
        if arr.shape != (4, N_FEATURES) or not np.all(np.isfinite(arr)):
            raise ValueError(f"mapping coef must be 4 rows of {N_FEATURES} finite numbers "
                             f"({', '.join(FEATURES)}), got shape {arr.shape}")
        if not 0.01 < self.h_s_m < 2.0:
            raise ValueError(f"mapping h_s_m = {self.h_s_m}: must be in (0.01, 2) m")
        if len(self.friction_gain) not in (0, 4) or not all(map(math.isfinite, self.friction_gain)):
            raise ValueError(f"mapping friction_gain must be empty or 4 finite numbers, got {self.friction_gain!r}")
        if not (math.isfinite(self.ay_range_mps2) and 0.0 <= self.ay_range_mps2 <= 100.0):
            raise ValueError(f"mapping ay_range_mps2 = {self.ay_range_mps2}: must be in [0, 100] m/s^2")
        pc = np.asarray(self.prior_coef, dtype=float)
        if self.prior_coef and (pc.shape != (4, N_FEATURES) or not np.all(np.isfinite(pc))):
            raise ValueError(f"mapping prior_coef must be empty or 4 rows of {N_FEATURES} finite numbers")
        if self.ay_range_mps2 > 0 and not self.prior_coef:
            raise ValueError("mapping ay_range_mps2 needs prior_coef: the coefficients beyond the range")
        return self


def features(sf_N: np.ndarray, az_unsprung_mps2: np.ndarray, disp_m: np.ndarray, ax_mps2: float,
             ay_mps2: float, sprung_mass_kg: float, a_m: float, l_m: float, wheelbase_m: float,
             track_m: float, h_s_m: float, out: np.ndarray, strut_vel_mps: np.ndarray | None = None,
             yaw_acc_radps2: float = 0.0,
             unsprung_mass_kg: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
             strut_track_m: tuple[float, float] | None = None, tyre_roll: float = 0.0) -> np.ndarray:
    """Feature matrix (4 x N_FEATURES) for the current sample, written into ``out``;
    ``strut_track_m`` (front, rear) is the struts' spacing (default the track); ``tyre_roll``
    the axles' roll on their tyres (:func:`tyre_roll_rad`), added to the struts' body roll."""
    L, B = wheelbase_m, track_m
    b, r = L - a_m, B - l_m
    m = sprung_mass_kg
    roll_share = (b, b, a_m, a_m)
    pitch_share = (r, l_m, r, l_m)
    sgn = 1.0 if ay_mps2 > 0 else (-1.0 if ay_mps2 < 0 else 0.0)
    d_sum = float(disp_m[0] + disp_m[1] + disp_m[2] + disp_m[3]) if disp_m is not None else 0.0
    d_roll = float(disp_m[2] - disp_m[3]) if disp_m is not None else 0.0
    s_f, s_r = (track_m, track_m) if strut_track_m is None else strut_track_m
    phi_d = (float(body_roll_rad(disp_m, s_f, s_r)) if disp_m is not None else 0.0) + tyre_roll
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
        # body roll (from the displacements, and the tyres' from the loads): the share of the
        # measured ay that is gravity (g sin phi) rather than lateral acceleration
        row[10] = SIGN_Y[i] * roll_share[i] / (L * B) * m * G_MPS2 * phi_d
        row[11] = float(disp_m[i] - disp_m[PARTNER[i]]) if disp_m is not None else 0.0
        row[12] = SIGN_Y[i] * (unsprung_mass_kg[i] + unsprung_mass_kg[PARTNER[i]]) * ay_mps2 / B
        row[13] = 1.0
    return out


@dataclass
class MappingResult:
    force_N: np.ndarray = field(default_factory=lambda: np.zeros(4))
    std_N: np.ndarray = field(default_factory=lambda: np.zeros(4))
    nonfinite: int = 0               # filter state gone non-finite and started again (strut velocity, yaw acc)


class NormalForceMapping:
    """``map(...)`` -> per-wheel normal force; ``band(samples)`` -> its spread over gPC samples."""

    def __init__(self, config: MappingConfig, wheelbase_m: float, track_m: float,
                 unsprung_mass_kg: tuple[float, float, float, float], lever: ImuLever | None = None,
                 tyre_rate_Npm: float = 0.0) -> None:
        self.config = config.validate()
        #: the tyres' roll per newton of right-minus-left load (tyre_roll_rad): 1 / (2 B k_t) per axle
        self.tyre_roll_gain = 0.5 / (track_m * tyre_rate_Npm) if tyre_rate_Npm > 0 else 0.0
        self.tyre_rate_Npm = float(tyre_rate_Npm)
        self.lever = ImuLever(track_front_m=track_m, track_rear_m=track_m) if lever is None else lever
        #: the struts' (and strut-top accelerometers') spacing per axle: body roll from the displacements
        self.strut_track = (self.lever.track_front_m, self.lever.track_rear_m)
        #: the unsprung accelerometers sit at the wheels; a beam axle's struts sit at its spring
        #: track ``s`` inside them, where the axle moves by (1 + s/B)/2 of its own wheel's and
        #: (1 - s/B)/2 of the other's (it rolls): per corner (own, partner) weights (1, 0 independent)
        self.unsprung_at_strut = tuple(((1 + s / track_m) / 2, (1 - s / track_m) / 2)
                                       for s in (self.strut_track[0],) * 2 + (self.strut_track[1],) * 2)
        self.acc_cg = (0.0, 0.0)       # the last step's ax, ay at the CG (acc_at_cg)
        self.coef = np.asarray(config.coef, dtype=float)
        self.L, self.B = wheelbase_m, track_m
        self.unsprung = tuple(float(m) for m in unsprung_mass_kg)
        # the unsprung_lat feature's s_y (m_u,i + m_u,partner) / B
        self._ulat = tuple(SIGN_Y[i] * (self.unsprung[i] + self.unsprung[PARTNER[i]]) / track_m for i in range(4))
        self._phi = np.zeros((4, N_FEATURES))
        self.result = MappingResult()
        self._tmp = np.zeros((4, N_FEATURES))
        self._ones = np.ones(N_FEATURES)
        self._coef_rows = [list(map(float, row)) for row in self.coef]
        self._ay_range = float(config.ay_range_mps2)
        self._prior_rows = [list(map(float, row)) for row in config.prior_coef] if self._ay_range > 0 else None
        self.friction_gain = tuple(float(g) for g in (config.friction_gain or (0.0,) * 4))
        self._prev_d = [0.0, 0.0, 0.0, 0.0]
        self._vel = np.zeros(4)
        self._acc_bias = [0.0, 0.0, 0.0, 0.0]   # the strut-velocity filter's relative-acceleration bias
        self._have_prev = False
        self._prev_r: float | None = None
        self._racc = 0.0

    def state(self) -> dict:
        """The filter states the next step starts from (the numpy path's)."""
        return {"strut_vel_mps": tuple(float(v) for v in self._vel),
                "strut_acc_bias_mps2": tuple(float(v) for v in self._acc_bias), "yaw_acc": float(self._racc),
                "acc_cg": tuple(float(v) for v in self.acc_cg)}

    def strut_velocity(self, disp_m: np.ndarray | None, dt_s: float,
                       az_body_mps2: np.ndarray | None = None,
                       az_unsprung_mps2: np.ndarray | None = None) -> np.ndarray | None:
        """Strut compression velocity for the friction feature.

        With both accelerometers, a complementary filter: the relative acceleration
        ``az_unsprung - az_body`` integrated (fast, but drifts) and pulled toward the
        differentiated displacement (slow, noisy) with the time constant
        :data:`STRUT_VEL_TAU_S`, less the relative acceleration's bias, which the pull's
        error integrates on the time scale :data:`STRUT_VEL_BIAS_S` (a PI filter: a constant
        accelerometer offset then leaves no steady velocity, and the two paths still sum to
        one: ``H_rate = (s/tau + 1/(tau T)) / (s^2 + s/tau + 1/(tau T))``, ``H_acc = 1 - H_rate``);
        without them, the displacement difference low-passed at
        :data:`STRUT_VEL_LOWPASS_S`.  On a beam axle the unsprung acceleration is taken where
        the strut meets the axle (:attr:`unsprung_at_strut`), not at the wheel: when the axle
        rolls (one wheel over a bump) the two differ by ``(B - s)/2`` times its roll acceleration.
        """
        if disp_m is None or dt_s <= 0:
            return None
        # Python floats, in the order of the C step's operations (tested equal): for four
        # struts at 1 kHz that is several times faster than a dozen numpy calls
        d = disp_m.tolist() if isinstance(disp_m, np.ndarray) else [float(x) for x in disp_m]
        if not self._have_prev:
            self._prev_d = list(d)
            self._have_prev = True
        p, inv_dt = self._prev_d, 1.0 / dt_s
        v = self._vel.tolist()
        if az_body_mps2 is not None and az_unsprung_mps2 is not None:
            k = dt_s / STRUT_VEL_TAU_S
            ki = dt_s / (STRUT_VEL_TAU_S * STRUT_VEL_BIAS_S)
            w = self.unsprung_at_strut
            bias = self._acc_bias
            au = az_unsprung_mps2.tolist() if isinstance(az_unsprung_mps2, np.ndarray) else list(az_unsprung_mps2)
            ab = az_body_mps2.tolist() if isinstance(az_body_mps2, np.ndarray) else list(az_body_mps2)
            for i in range(4):
                e = (d[i] - p[i]) * inv_dt - v[i]                            # the rate less the velocity
                bias[i] -= e * ki                                            # running above the rate: a bias
                vi = v[i] + e * k                                            # pull toward the rate
                wo, wp = w[i]         # as the C step: the partner's share only where there is one
                azs = wo * au[i] + wp * au[PARTNER[i]] if wp != 0.0 else au[i]
                v[i] = vi + (azs - ab[i] - bias[i]) * dt_s                   # integrate the relative accel
        else:
            alpha = 1.0 - math.exp(-dt_s / STRUT_VEL_LOWPASS_S)
            for i in range(4):
                v[i] = v[i] * (1.0 - alpha) + (d[i] - p[i]) * inv_dt * alpha
        self._prev_d = d
        vel = self._vel
        sv = v[0] + v[1] + v[2] + v[3] + self._acc_bias[0] + self._acc_bias[1] + self._acc_bias[2] + self._acc_bias[3]
        if sv - sv != 0.0:             # a second line: the filter starts again from the next sample
            self.result.nonfinite += 1
            vel.fill(0.0)
            self._acc_bias = [0.0, 0.0, 0.0, 0.0]
            self._have_prev = False
        else:
            vel[0], vel[1], vel[2], vel[3] = v
        return vel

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
            az_body_mps2: np.ndarray | None = None, body_acc_mps2: np.ndarray | None = None,
            strut_vel_mps: np.ndarray | None = None, friction_force_N: list[float] | None = None) -> np.ndarray:
        """Normal forces (N, 4) into ``self.result.force_N``.

        The same sum as ``features(...) @ coef`` per wheel, with ax, ay moved to the CG by
        :func:`acc_at_cg` (tested equal), written with Python floats: for four wheels that
        is three times faster than numpy calls.  ``az_body_mps2`` selects the strut-velocity
        filter that uses both accelerometers; ``body_acc_mps2`` (the strut-top
        accelerometers, always read) gives the lever arm's roll and pitch accelerations.
        ``strut_vel_mps``: this step's :meth:`strut_velocity`, when the caller has already run it
        (the pipeline does, before the estimator, whose friction terms read it); else it runs here.
        ``friction_force_N``: the estimator's strut-friction force per strut (``f_c s_c``), which
        an axle with a ``friction_gain`` adds in that share (the uncalibrated mapping's friction
        where the description gives none); the pipeline gives 0 for a corner whose friction
        has not converged.
        """
        vel = strut_vel_mps if strut_vel_mps is not None else \
            self.strut_velocity(disp_m, dt_s, az_body_mps2, az_unsprung_mps2)
        racc = self.yaw_acceleration(yaw_rate_radps, dt_s)
        if self.lever.on and body_acc_mps2 is not None:
            ax_mps2, ay_mps2 = acc_at_cg(ax_mps2, ay_mps2, math.nan if yaw_rate_radps is None else yaw_rate_radps,
                                         racc, body_acc_mps2.tolist(), a_m, l_m, self.L, self.B, self.lever)
        self.acc_cg = (ax_mps2, ay_mps2)
        sf = sf_N.tolist()
        azu = az_unsprung_mps2.tolist()
        L, B = self.L, self.B
        m = sprung_mass_kg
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
            v0, v1, v2, v3 = vel.tolist()
            th = math.tanh
            fr = (th(v0 / FRICTION_VEL_MPS), th(v1 / FRICTION_VEL_MPS), th(v2 / FRICTION_VEL_MPS),
                  th(v3 / FRICTION_VEL_MPS))
            phi_g = G_MPS2 * body_roll_rad(d, *self.strut_track)
            tw = (d[0] - d[1], d[1] - d[0], d[2] - d[3], d[3] - d[2])
        else:
            eh = er = phi_g = 0.0
            fr = [0.0, 0.0, 0.0, 0.0]
            tw = (0.0, 0.0, 0.0, 0.0)
        out = self.result.force_N
        C = self._coef_rows
        R = self._ay_range
        if R > 0.0 and abs(ay_mps2) > R:     # beyond the calibration's range: toward the description
            w = float(calibration_weight(ay_mps2, R))
            C = [[p + w * (c - p) for c, p in zip(rc, rp)] for rc, rp in zip(C, self._prior_rows)]
        ul = self._ulat
        fg = self.friction_gain
        ff = friction_force_N if friction_force_N is not None else (0.0, 0.0, 0.0, 0.0)
        for i in range(4):
            c = C[i]
            j = PARTNER[i]
            ro = roll[i]
            out[i] = (c[0] * sf[i] + c[1] * sf[j] + c[2] * azu[i] + c[3] * azu[j] + c[4] * ro
                      + c[5] * pitch[i] + c[6] * ro * eh + c[7] * ro * er + c[8] * fr[i] + c[9] * racc
                      + c[10] * share[i] * phi_g + c[11] * tw[i] + c[12] * ul[i] * ay_mps2 + c[13]
                      + fg[i] * ff[i])
        tg = self.tyre_roll_gain
        if tg:
            # the tyres' roll from these forces adds to the body roll of the gravity term, whose
            # force moves the roll in turn: phi_t = phi_0 + kappa phi_t, solved (kappa ~ -0.02)
            phi0 = tyre_roll_rad(out, m, a_m, l_m, L, B, self.unsprung, self.tyre_rate_Npm)
            gk = [C[i][10] * share[i] * G_MPS2 for i in range(4)]
            den = 1.0 - tg * (gk[1] - gk[0] + gk[3] - gk[2])
            if den > 0.5:              # always, for a tyre rate in its range; else no term
                phi_t = phi0 / den
                for i in range(4):
                    out[i] += gk[i] * phi_t
        return out

    def band(self, sf_N, az_unsprung_mps2, disp_m, ax_mps2, ay_mps2, sprung_kg: np.ndarray,
             a_m: np.ndarray, l_m: np.ndarray, A_pinv: np.ndarray) -> np.ndarray:
        """Per-wheel standard deviation from the estimator's collocation samples of (m, a, l).

        Only the roll and pitch features depend on (m, a, l), so the mapped force of every
        sample is the current force plus those terms' change, vectorised over samples.
        """
        L, B = self.L, self.B
        m = sprung_kg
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
            phi_g = G_MPS2 * float(body_roll_rad(disp_m, *self.strut_track))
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
