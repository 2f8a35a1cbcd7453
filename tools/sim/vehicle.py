"""Vehicle description for the simulator, loadable from TOML.

The default is a Land Rover Defender 110-like off-roader, the dissertation's test
vehicle [4.1].  Figures and their sources:

* wheelbase 2.794 m (110 in), track 1.486 m: Land Rover's published Defender 110
  dimensions (docs/METHOD.md rounds them to 2.79 / 1.49);
* 2400 kg total with about 500 kg unsprung: the issue's figures (beam axles with
  hubs, wheels and tyres, 125 kg per corner);
* sprung CG 1.35 m behind the front axle and 0.74 m from the left track line,
  0.95 m high: docs/LOG_FORMAT.md's example sidecar;
* coil-spring wheel rates, dampers, roll-centre heights (Panhard rod front, A-frame
  rear), anti-dive geometry, inertias: typical values for a beam-axle 4x4, our
  choice, stated here so that a reader can change them;
* soft and hard suspension settings, as on the dissertation's hydro-pneumatic
  struts: hard = 1.8x spring rate and 2x damping;
* strut Coulomb friction 120 N with 30 % more in compression than in rebound: the
  dissertation names friction as its main error source.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

G = 9.80665


@dataclass(frozen=True)
class Suspension:
    spring_front_Npm: float = 38000.0
    spring_rear_Npm: float = 48000.0
    damper_front_Nspm: float = 2600.0
    damper_rear_Nspm: float = 3000.0
    friction_N: float = 120.0
    friction_asym: float = 0.3          # compression friction = (1 + asym) x rebound friction
    friction_vel_mps: float = 0.01      # tanh smoothing of the Coulomb law
    spring_track_m: float = 1.20        # lateral spacing of the struts (inside the wheels)
    bump_travel_m: float = 0.12         # bump-stop contact, compression from static
    bump_rate_Npm: float = 400000.0


SOFT = Suspension()
HARD = dataclasses.replace(SOFT, spring_front_Npm=SOFT.spring_front_Npm * 1.8,
                           spring_rear_Npm=SOFT.spring_rear_Npm * 1.8,
                           damper_front_Nspm=SOFT.damper_front_Nspm * 2.0,
                           damper_rear_Nspm=SOFT.damper_rear_Nspm * 2.0)


@dataclass(frozen=True)
class Sensors:
    rate_hz: float = 1000.0             # all channels; multi-rate logs leave the other rows empty
    strut_force_noise_N: float = 20.0
    strut_force_quant_N: float = 1.0
    strut_disp_noise_m: float = 0.0005
    accel_noise_mps2: float = 0.05      # strut-top and unsprung accelerometers
    accel_bias_mps2: float = 0.02       # 1-sigma of a constant bias per accelerometer
    imu_noise_mps2: float = 0.03
    imu_bias_mps2: float = 0.01
    gyro_noise_radps: float = 0.002
    imu_offset_m: tuple[float, float, float] = (0.20, 0.05, -0.15)   # from the sprung CG, x y z


@dataclass(frozen=True)
class Vehicle:
    name: str = "Defender 110-like"
    wheelbase_m: float = 2.794
    track_m: float = 1.486
    sprung_mass_kg: float = 1900.0
    unsprung_mass_kg: tuple[float, float, float, float] = (125.0, 125.0, 125.0, 125.0)
    a_m: float = 1.35                   # sprung CG behind the front axle
    l_m: float = 0.74                   # sprung CG from the left track line
    cg_height_m: float = 0.95           # sprung CG above ground at static ride height
    roll_inertia_kgm2: float = 950.0    # sprung, about the CG
    pitch_inertia_kgm2: float = 3300.0
    yaw_inertia_kgm2: float = 4200.0    # whole vehicle
    axle_roll_inertia_kgm2: float = 80.0
    wheel_radius_m: float = 0.40
    tyre_rate_Npm: float = 260000.0
    tyre_damping_Nspm: float = 300.0
    tyre_mu: float = 0.95
    tyre_shape_c: float = 1.3
    tyre_cornering_per_rad: float = 7.0  # cornering stiffness / vertical load
    roll_centre_front_m: float = 0.42   # Panhard rod height at the axle
    panhard_angle_rad: float = math.radians(4.0)  # rod inclination: left/right asymmetry
    roll_centre_rear_m: float = 0.55    # A-frame ball joint
    pitch_centre_front_m: float = 0.35
    pitch_centre_rear_m: float = 0.45
    anti_dive_rad: float = math.radians(8.0)
    anti_squat_rad: float = math.radians(6.0)
    brake_front_share: float = 0.65
    drive_front_share: float = 0.5
    aero_cda_m2: float = 2.0
    aero_height_m: float = 1.0
    rolling_resistance: float = 0.015
    steer_ratio: float = 17.0
    suspension: Suspension = field(default_factory=Suspension)
    sensors: Sensors = field(default_factory=Sensors)
    payload_kg: float = 0.0             # added at payload_time_s at payload_pos_m
    payload_time_s: float = math.inf
    payload_pos_m: tuple[float, float, float] = (-0.6, 0.0, 1.0)   # from the sprung CG, x y z
    front_independent: bool = False     # False: a beam axle (the Defender's); True: each wheel on its own links
    rear_independent: bool = False
    arb_front_Npm: float = 0.0          # anti-roll bar, as a rate at the wheel (N/m of left-right difference)
    arb_rear_Npm: float = 0.0

    @property
    def b_m(self) -> float:
        return self.wheelbase_m - self.a_m

    @property
    def r_m(self) -> float:
        return self.track_m - self.l_m

    @property
    def total_mass_kg(self) -> float:
        return self.sprung_mass_kg + sum(self.unsprung_mass_kg)

    def description(self) -> dict[str, Any]:
        """The controller's ``[vehicle]`` description keys for this vehicle (see :func:`_description`)."""
        return _description(self)

    def loaded(self, payload_kg: float, pos_m: tuple[float, float, float] = (-1.0, 0.0, 0.15)) -> "Vehicle":
        """The same vehicle carrying ``payload_kg`` from the start, at ``pos_m`` from the sprung CG
        (x forward, y left, z up): mass, CG and inertias moved as a point mass moves them."""
        if payload_kg <= 0:
            return self
        m0, m = self.sprung_mass_kg, self.sprung_mass_kg + payload_kg
        xp, yp, zp = pos_m
        dx, dy, dz = payload_kg * xp / m, payload_kg * yp / m, payload_kg * zp / m
        # parallel-axis: the original body about the new CG plus the payload about it
        roll = self.roll_inertia_kgm2 + m0 * (dy ** 2 + dz ** 2) + payload_kg * ((yp - dy) ** 2 + (zp - dz) ** 2)
        pitch = self.pitch_inertia_kgm2 + m0 * (dx ** 2 + dz ** 2) + payload_kg * ((xp - dx) ** 2 + (zp - dz) ** 2)
        yaw = self.yaw_inertia_kgm2 + payload_kg * (xp ** 2 + yp ** 2)
        # the IMU stays where it is bolted: its offset from the moved CG changes
        ox, oy, oz = self.sensors.imu_offset_m
        sensors = dataclasses.replace(self.sensors, imu_offset_m=(ox - dx, oy - dy, oz - dz))
        return dataclasses.replace(
            self, name=f"{self.name} +{payload_kg:g} kg", sprung_mass_kg=m, a_m=self.a_m - dx, l_m=self.l_m - dy,
            cg_height_m=self.cg_height_m + dz, roll_inertia_kgm2=roll, pitch_inertia_kgm2=pitch,
            yaw_inertia_kgm2=yaw, sensors=sensors)

    def with_suspension(self, setting: str) -> "Vehicle":
        if setting not in ("soft", "hard"):
            raise ValueError(f"suspension setting must be 'soft' or 'hard', got {setting!r}")
        return dataclasses.replace(self, suspension=SOFT if setting == "soft" else HARD)

    def validate(self) -> "Vehicle":
        checks = [
            ("wheelbase_m", 1.0 < self.wheelbase_m < 6.0, "between 1 and 6 m"),
            ("track_m", 0.8 < self.track_m < 3.0, "between 0.8 and 3 m"),
            ("sprung_mass_kg", 100.0 < self.sprung_mass_kg < 40000.0, "between 100 and 40000 kg"),
            ("a_m", 0.0 < self.a_m < self.wheelbase_m, "between 0 and wheelbase_m"),
            ("l_m", 0.0 < self.l_m < self.track_m, "between 0 and track_m"),
            ("cg_height_m", 0.2 < self.cg_height_m < 3.0, "between 0.2 and 3 m"),
            ("tyre_mu", 0.05 < self.tyre_mu < 2.0, "between 0.05 and 2"),
            ("suspension.spring_track_m", 0.3 < self.suspension.spring_track_m <= self.track_m + 0.3,
             "between 0.3 m and track_m + 0.3 m"),
            ("sensors.rate_hz", 1.0 <= self.sensors.rate_hz <= 1000.0, "between 1 and 1000 Hz"),
        ]
        for key, ok, rule in checks:
            if not ok:
                obj: Any = self
                for part in key.split("."):
                    obj = getattr(obj, part)
                raise ValueError(f"vehicle: {key} = {obj!r} is out of range: must be {rule}")
        if len(self.unsprung_mass_kg) != 4 or min(self.unsprung_mass_kg) <= 0:
            raise ValueError(f"vehicle: unsprung_mass_kg = {self.unsprung_mass_kg!r}: need 4 positive values (fl fr rl rr)")
        return self

    def sidecar(self) -> dict[str, Any]:
        """The drive-log sidecar's ``vehicle`` and ``truth`` blocks (docs/LOG_FORMAT.md)."""
        return {
            "vehicle": {
                "wheelbase_m": self.wheelbase_m, "track_m": self.track_m,
                "unsprung_mass_kg": dict(zip(("fl", "fr", "rl", "rr"), self.unsprung_mass_kg)),
                "suspension_spring_track_m": self.suspension.spring_track_m,
                **self.description(),
            },
            "truth": {
                "sprung_mass_kg": self.sprung_mass_kg, "a_m": self.a_m, "l_m": self.l_m,
                "cg_height_m": self.cg_height_m,
                "roll_centre_front_m": self.roll_centre_front_m, "roll_centre_rear_m": self.roll_centre_rear_m,
                "payload_kg": self.payload_kg,
                "payload_time_s": None if math.isinf(self.payload_time_s) else self.payload_time_s,
            },
        }


def _description(v: Vehicle) -> dict[str, Any]:
    """The controller's [vehicle] description of this vehicle (rt.stability.mapping.CHASSIS_KEYS, and
    the drag's aero_cda_m2, aero_pitch_arm_m): what an engineer would read off its drawings, in the
    terms the mapping and the estimator use."""
    sp = v.suspension
    M, ms = v.total_mass_kg, v.sprung_mass_kg
    d: dict[str, Any] = {"wheel_radius_m": v.wheel_radius_m, "tyre_rate_Npm": v.tyre_rate_Npm,
                         "yaw_inertia_kgm2": v.yaw_inertia_kgm2 * ms / M}     # the sprung body's share
    for axle, indep, hrc, arb, tan_pc, share in (
            ("front", v.front_independent, v.roll_centre_front_m, v.arb_front_Npm, math.tan(v.anti_dive_rad),
             v.brake_front_share),
            ("rear", v.rear_independent, v.roll_centre_rear_m, v.arb_rear_Npm, math.tan(v.anti_squat_rad),
             1.0 - v.brake_front_share)):
        d[f"suspension_{axle}"] = "independent" if indep else "beam"
        if not indep:
            d[f"spring_track_{axle}_m"] = sp.spring_track_m
            d[f"axle_roll_inertia_{axle}_kgm2"] = v.axle_roll_inertia_kgm2
            # the simulator locates a front beam axle by a Panhard rod (axle end 0.45 m left), a rear one by an A-frame
            d[f"panhard_slope_{axle}"] = math.tan(v.panhard_angle_rad) if axle == "front" else 0.0
            d[f"panhard_axle_end_{axle}_m"] = 0.45 if axle == "front" else 0.0
        d[f"roll_centre_{axle}_m"] = hrc
        d[f"pitch_centre_{axle}_m"] = v.wheelbase_m * tan_pc * share * M / ms      # anti-dive / anti-lift, braking
        d[f"anti_roll_bar_{axle}_Npm"] = arb
        d[f"strut_friction_{axle}_N"] = sp.friction_N * (1.0 + sp.friction_asym / 2)
    # the IMU's position, as its mounting drawing gives it: behind the front axle, left of centre, above the CG
    ox, oy, oz = v.sensors.imu_offset_m
    d["imu_x_m"] = v.a_m - ox
    d["imu_y_m"] = (v.track_m / 2 - v.l_m) + oy
    d["imu_z_m"] = oz
    # the drag's pitch load transfer (the estimator's speed term, rt.config.VehicleConfig): at a
    # steady speed the drive force that balances the drag D reaches the body at the axles' pitch
    # centres, shared as the drive is, with the anti-dive/anti-squat links' vertical part; the body
    # then carries D x aero_pitch_arm_m as a pitch moment, which the struts take as a front-to-rear shift
    sf = v.drive_front_share
    # the struts' compression/rebound friction asymmetry (the estimator's friction sign)
    d["strut_friction_asym"] = sp.friction_asym
    # the whole vehicle's CG height (the stability monitor's SSF and threshold): the sprung body's
    # and the wheels' at their centres
    d["cg_height_m"] = (ms * v.cg_height_m + sum(v.unsprung_mass_kg) * v.wheel_radius_m) / M
    d["aero_cda_m2"] = v.aero_cda_m2
    d["aero_pitch_arm_m"] = (v.aero_height_m - sf * v.pitch_centre_front_m - (1 - sf) * v.pitch_centre_rear_m
                             - v.a_m * sf * math.tan(v.anti_dive_rad)
                             - (v.wheelbase_m - v.a_m) * (1 - sf) * math.tan(v.anti_squat_rad))
    return d


def _merge(dc: Any, table: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(dc)}
    changes = {}
    for key, val in table.items():
        if key not in known:
            raise ValueError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
        cur = getattr(dc, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise ValueError(f"{where}.{key}: expected a table")
            changes[key] = _merge(cur, val, f"{where}.{key}")
        elif isinstance(cur, tuple):
            if not isinstance(val, (list, tuple)) or len(val) != len(cur):
                raise ValueError(f"{where}.{key} = {val!r}: expected {len(cur)} numbers")
            changes[key] = tuple(float(v) for v in val)
        elif isinstance(cur, bool):
            if not isinstance(val, bool):
                raise ValueError(f"{where}.{key} = {val!r}: expected true or false")
            changes[key] = val
        elif isinstance(cur, str):
            changes[key] = str(val)
        else:
            if not isinstance(val, (int, float)) or isinstance(val, bool):
                raise ValueError(f"{where}.{key} = {val!r}: expected a number")
            changes[key] = float(val)
    return dataclasses.replace(dc, **changes)


#: Vehicles unlike the Defender (the default), for transfer tests of the mapping and warnings.
#: Typical published-class figures, our choice, stated so that a reader can change them.
PRESETS: dict[str, Vehicle] = {
    "defender": Vehicle(),
    # D-segment saloon: MacPherson front, multi-link rear, both with anti-roll bars, roll axis
    # near the ground; SSF 1.4, so on a flat road it slides before it lifts a wheel
    "saloon": Vehicle(
        name="saloon (independent, anti-roll bars)", wheelbase_m=2.85, track_m=1.58, sprung_mass_kg=1420.0,
        unsprung_mass_kg=(45.0, 45.0, 40.0, 40.0), a_m=1.25, l_m=0.79, cg_height_m=0.56,
        roll_inertia_kgm2=520.0, pitch_inertia_kgm2=2300.0, yaw_inertia_kgm2=2600.0, axle_roll_inertia_kgm2=0.0,
        wheel_radius_m=0.32, tyre_rate_Npm=230000.0, tyre_mu=1.0, tyre_cornering_per_rad=9.0,
        roll_centre_front_m=0.06, roll_centre_rear_m=0.11, pitch_centre_front_m=0.10, pitch_centre_rear_m=0.15,
        anti_dive_rad=math.radians(4.0), anti_squat_rad=math.radians(3.0), brake_front_share=0.7,
        drive_front_share=1.0, aero_cda_m2=0.65, aero_height_m=0.55, steer_ratio=15.0,
        front_independent=True, rear_independent=True, arb_front_Npm=26000.0, arb_rear_Npm=11000.0,
        suspension=Suspension(spring_front_Npm=29000.0, spring_rear_Npm=26000.0, damper_front_Nspm=2300.0,
                              damper_rear_Nspm=2100.0, friction_N=60.0, friction_asym=0.3,
                              spring_track_m=1.58, bump_travel_m=0.08)),
    # high-roof panel van: MacPherson front with a bar, leaf-sprung beam rear axle; high CG
    "van": Vehicle(
        name="van (independent front, beam rear, high CG)", wheelbase_m=3.66, track_m=1.72, sprung_mass_kg=2350.0,
        unsprung_mass_kg=(55.0, 55.0, 110.0, 110.0), a_m=1.70, l_m=0.86, cg_height_m=1.02,
        roll_inertia_kgm2=1500.0, pitch_inertia_kgm2=6400.0, yaw_inertia_kgm2=7600.0, axle_roll_inertia_kgm2=55.0,
        wheel_radius_m=0.36, tyre_rate_Npm=300000.0, tyre_mu=0.95, tyre_cornering_per_rad=7.5,
        roll_centre_front_m=0.09, roll_centre_rear_m=0.48, pitch_centre_front_m=0.12, pitch_centre_rear_m=0.30,
        anti_dive_rad=math.radians(5.0), anti_squat_rad=math.radians(3.0), brake_front_share=0.68,
        drive_front_share=1.0, aero_cda_m2=1.9, aero_height_m=1.2, steer_ratio=17.0,
        front_independent=True, rear_independent=False, arb_front_Npm=30000.0, arb_rear_Npm=0.0,
        suspension=Suspension(spring_front_Npm=36000.0, spring_rear_Npm=52000.0, damper_front_Nspm=2800.0,
                              damper_rear_Nspm=3200.0, friction_N=110.0, friction_asym=0.3,
                              spring_track_m=1.10, bump_travel_m=0.10)),
}


def load_vehicle(path: str | Path | None = None, suspension: str | None = None) -> Vehicle:
    """The default vehicle, a preset (``defender``, ``saloon``, ``van``) or a TOML file's
    ``[vehicle]`` table (and sub-tables) over the default."""
    v = Vehicle()
    if path is not None and str(path) in PRESETS:
        v, path = PRESETS[str(path)], None
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ValueError(f"vehicle file not found: {path}") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML: {e}") from None
        table = data.get("vehicle", data)
        v = _merge(v, table, f"{path}: [vehicle]")
    if suspension is not None:
        v = v.with_suspension(suspension)
    return v.validate()
