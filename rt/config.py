"""Controller configuration: one TOML file, validated once at start.

Every error names the key, the bad value and what is allowed.  Sections:

``[vehicle]``    geometry the user knows before driving (wheelbase, track, unsprung masses, the
                 drag's ``aero_cda_m2``/``aero_pitch_arm_m``, the struts' friction asymmetry
                 ``strut_friction_asym``, the chassis description);
``[estimator]``  HFLTM gPC-EKF tuning: ``mode``, ``body_inertia`` (the 12-parameter model with
                 body-inertia terms), ``strut_friction`` (16 parameters: and per-corner strut
                 friction), ``aero_pitch`` (17: and the speed's pitch load transfer, from
                 VEHICLE_SPEED; its k_aero is [vehicle]'s, whatever the 17th prior_mean says),
                 ``warp_std_N`` (the strut forces' warp mode in R, its direction from
                 [vehicle]'s strut spacing; defaults per mode in :data:`MODEL_TERMS`),
                 ``accel_noise_mps2`` (the corner accelerometers' noise, added to R through
                 the model; 0.05 in sqrt mode) and any :class:`GpcEkfConfig` field (per-parameter
                 vectors then have 17 values, or 9, 12 or 16 for the smaller models);
                 unset fields take :func:`rt.estimation.hfltm_config`'s defaults.
``[stability]``  warning thresholds (:class:`StabilityConfig`).
``[calibration.fl|fr|rl|rr]`` the normal-force mapping (``rt calibrate`` writes it).
``[bus]``        the CAN interface (:class:`BusConfig`).
``[loop]``       the fixed-rate loop and its real-time setup (:class:`LoopConfig`).
``[diagnostics]`` the Zenoh publisher (:class:`DiagConfig`).

The shipped default estimator mode is ``sqrt``: on the simulator's drives it is
the one that meets the accuracy targets (see README); ``mode = "seed"`` gives the
dissertation's update unchanged.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .estimation import GpcEkfConfig, hfltm_config
from .stability.mapping import CHASSIS_KEYS, FEATURES, Chassis, MappingConfig
from .stability.warnings import DEFAULT_CG_HEIGHT_M, StabilityConfig

CORNERS = ("fl", "fr", "rl", "rr")
#: ``[estimator]`` model keys when unset, per mode: the shipped ``sqrt`` filter estimates the
#: body-inertia terms, the strut friction and the speed's pitch load transfer and leaves the strut
#: forces' warp to the suspension (issue 17; README "Body inertia", "Strut friction", "Speed", "The
#: warp mode"); the dissertation's ``seed`` update has none of them
MODEL_TERMS = {"sqrt": {"body_inertia": True, "strut_friction": True, "warp_std_N": 1000.0, "aero_pitch": True},
               "seed": {"body_inertia": False, "strut_friction": False, "warp_std_N": 0.0, "aero_pitch": False}}


#: air density for the drag's load transfer (kg/m^3; sea level, 15 C: 1.225)
AIR_DENSITY_KGPM3 = 1.2


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class VehicleConfig:
    wheelbase_m: float = 2.794          # Defender 110 (the simulator's default vehicle)
    track_m: float = 1.486
    unsprung_mass_kg: tuple[float, float, float, float] = (125.0, 125.0, 125.0, 125.0)
    #: the drag's pitch load transfer, the estimator's speed term (README "Speed"): the drag area
    #: Cd A (m^2) and the height of the drag's centre of pressure above where the drive force that
    #: balances it reaches the body (m); 0: no such term
    aero_cda_m2: float = 0.0
    aero_pitch_arm_m: float = 0.0
    #: the struts' friction asymmetry, the estimator's friction sign (README "Strut friction"):
    #: compression friction = (1 + strut_friction_asym) x rebound friction; 0: symmetric
    strut_friction_asym: float = 0.0
    #: the total CG height above the ground, laden as driven (m): the static stability factor,
    #: the rollover threshold and MARGIN, and the trend's starting LTR/ay gain.  Measure it by
    #: weighing one axle with the other raised (the axle-lift method, SAE J874) or take it from a
    #: tilt-table test; not given: rt.stability.warnings.DEFAULT_CG_HEIGHT_M (a Defender 110's),
    #: and STABILITY.CG_HEIGHT_DEFAULTED says so
    cg_height_m: float | None = None
    #: the suspension's description for the normal-force mapping: [vehicle] keys of
    #: rt.stability.mapping.CHASSIS_KEYS (each key's unit, default and how to measure it there)
    chassis: Chassis = field(default_factory=Chassis)

    def mapping(self) -> MappingConfig:
        """The uncalibrated mapping that follows from this description."""
        return MappingConfig.physical(self.chassis, self.wheelbase_m, self.track_m, self.unsprung_mass_kg)

    @property
    def cg_height(self) -> float:
        """The total CG height the stability monitor uses (m): the given one, or the default."""
        return DEFAULT_CG_HEIGHT_M if self.cg_height_m is None else self.cg_height_m

    @property
    def cg_height_defaulted(self) -> bool:
        return self.cg_height_m is None

    def aero_pitch_k(self) -> float:
        """The estimator's ``k_aero`` (N s^2/m^2): the load one axle gains (rear) or loses (front)
        per (m/s)^2 of speed at a steady speed, ``rho/2 Cd A arm / L`` with air at 1.2 kg/m^3."""
        return 0.5 * AIR_DENSITY_KGPM3 * self.aero_cda_m2 * self.aero_pitch_arm_m / self.wheelbase_m

    def validate(self, where: str = "vehicle") -> "VehicleConfig":
        _range(f"{where}.wheelbase_m", self.wheelbase_m, 1.0, 6.0)
        _range(f"{where}.track_m", self.track_m, 0.8, 3.0)
        _range(f"{where}.aero_cda_m2", self.aero_cda_m2, 0.0, 20.0)
        _range(f"{where}.aero_pitch_arm_m", self.aero_pitch_arm_m, -3.0, 5.0)
        _range(f"{where}.strut_friction_asym", self.strut_friction_asym, 0.0, 3.0)
        if self.cg_height_m is not None:
            _range(f"{where}.cg_height_m", self.cg_height_m, 0.2, 3.0)
        for c, m in zip(CORNERS, self.unsprung_mass_kg):
            _range(f"{where}.unsprung_mass_kg.{c}", m, 1.0, 2000.0)
        return self


INTERFACES = ("socketcan", "virtual", "udp_multicast")


@dataclass(frozen=True)
class BusConfig:
    interface: str = "virtual"            # socketcan | virtual | udp_multicast
    channel: str = "rt"                   # can0 / vcan0 / a virtual channel / a multicast group ("rt": default group)
    dbc: str = ""                         # empty: the shipped dbc/rt.dbc
    receive_buffer_bytes: int = 1 << 20   # SO_RCVBUF on socketcan; ~1 s of full sensor traffic (5 kframes/s)
    tx_retries: int = 2                   # immediate retries of a send that found no buffer space
    reconnect_min_s: float = 0.1          # backoff after the interface went down: doubles up to max
    reconnect_max_s: float = 5.0
    kernel_filters: bool = True           # socketcan: only the IDs the controller reads reach user space

    def validate(self, where: str = "bus") -> "BusConfig":
        if self.interface not in INTERFACES:
            raise ConfigError(f"{where}.interface = {self.interface!r}: must be one of {', '.join(INTERFACES)}")
        if not isinstance(self.channel, str) or not self.channel:
            raise ConfigError(f"{where}.channel = {self.channel!r}: must be a non-empty string")
        _range(f"{where}.tx_retries", self.tx_retries, 0, 10)
        _range(f"{where}.reconnect_min_s", self.reconnect_min_s, 0.001, 600)
        _range(f"{where}.reconnect_max_s", self.reconnect_max_s, self.reconnect_min_s, 600)
        _range(f"{where}.receive_buffer_bytes", self.receive_buffer_bytes, 0, 1 << 28)
        return self


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 1000.0               # the method's 1 ms step (docs/METHOD.md)
    time_scale: float = 1.0               # drive seconds per wall second: < 1 slows everything (HIL in a VM)
    spin_us: float = 200.0                # sleep until this long before the deadline, then spin
    stale_factor: float = 10.0            # an input group is stale after this many of its cycle times
    sched_fifo_priority: int = 0          # 1..99 asks for SCHED_FIFO; 0 leaves the scheduler alone
    cpu_affinity: tuple[int, ...] = ()    # CPUs to pin the loop to; empty leaves it
    gc_freeze: bool = True                # gc.collect + gc.freeze + gc.disable at start (openpilot does)
    # how long another Python thread may hold the interpreter lock while the loop waits for
    # it (sys.setswitchinterval); Python's 5000 us let 10 Hz status lines on a helper thread
    # take the loop's lateness p99 from 19 to 40 us, 100 us keeps it at the noise (bench_status)
    gil_switch_us: float = 100.0

    def validate(self, where: str = "loop") -> "LoopConfig":
        _range(f"{where}.rate_hz", self.rate_hz, 1.0, 5000.0)
        _range(f"{where}.time_scale", self.time_scale, 0.001, 100.0)
        _range(f"{where}.spin_us", self.spin_us, 0.0, 5000.0)
        _range(f"{where}.stale_factor", self.stale_factor, 2.0, 1000.0)
        _range(f"{where}.sched_fifo_priority", self.sched_fifo_priority, 0, 99)
        _range(f"{where}.gil_switch_us", self.gil_switch_us, 10.0, 100000.0)
        for c in self.cpu_affinity:
            _range(f"{where}.cpu_affinity[]", c, 0, 4095)
        return self

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|unixsock-stream)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):\d{1,5}([?#].*)?$")


@dataclass(frozen=True)
class DiagConfig:
    enabled: bool = False                 # rt run --diag turns it on; config/defender110.toml has it on
    vehicle_id: str = "sim-defender-1"    # keys are <prefix>/<vehicle_id>/...
    prefix: str = "rt"
    mode: str = "peer"                    # peer | client (client needs a router in connect)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)   # loopback only unless you say otherwise
    connect: tuple[str, ...] = ()
    estimates_hz: float = 50.0            # estimates and normal forces
    stability_hz: float = 50.0
    timing_hz: float = 1.0
    health_hz: float = 1.0
    open_timeout_ms: float = 500.0        # zenoh open/handshake bound (issue 7: close took 9.5 s without)
    retry_s: float = 5.0                  # client mode: retry a missing router this often
    tls_root_ca_certificate: str = ""     # passed through to zenoh transport/link/tls/*
    tls_listen_certificate: str = ""
    tls_listen_private_key: str = ""
    tls_connect_certificate: str = ""
    tls_connect_private_key: str = ""
    tls_enable_mtls: bool = False
    auth_user: str = ""                   # zenoh transport/auth/usrpwd
    auth_password: str = ""
    auth_dictionary_file: str = ""

    def validate(self, where: str = "diagnostics") -> "DiagConfig":
        if self.mode not in ("peer", "client"):
            raise ConfigError(f"{where}.mode = {self.mode!r}: must be 'peer' or 'client'")
        key = re.compile(r"[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
        if not key.match(self.prefix):
            raise ConfigError(f"{where}.prefix = {self.prefix!r}: must be key chunks of letters, digits, _ and -")
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", self.vehicle_id):
            raise ConfigError(f"{where}.vehicle_id = {self.vehicle_id!r}: letters, digits, _ and - only")
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    raise ConfigError(f"{where}.{name} = {ep!r}: not a zenoh endpoint (e.g. tcp/127.0.0.1:7447)")
        if self.mode == "client" and not self.connect:
            raise ConfigError(f"{where}.connect = []: client mode needs a router endpoint")
        for name in ("estimates_hz", "stability_hz", "timing_hz", "health_hz"):
            _range(f"{where}.{name}", getattr(self, name), 0.01, 1000.0)
        _range(f"{where}.open_timeout_ms", self.open_timeout_ms, 10.0, 60000.0)
        _range(f"{where}.retry_s", self.retry_s, 0.1, 3600.0)
        if bool(self.auth_user) != bool(self.auth_password):
            raise ConfigError(f"{where}.auth_user/auth_password: give both or neither")
        return self

    #: stream kind -> the rate key that sets it (estimates and normal forces share one)
    STREAM_RATES = {1: "estimates_hz", 2: "estimates_hz", 3: "stability_hz", 4: "timing_hz", 5: "health_hz"}

    def periods(self, rate_hz: float) -> dict[int, int]:
        """Each stream's period in loop ticks (kind -> ticks, at least 1)."""
        return {k: max(1, int(round(rate_hz / getattr(self, key)))) for k, key in self.STREAM_RATES.items()}

    def check_rates(self, rate_hz: float, where: str = "diagnostics") -> None:
        """At most one put per tick can carry every stream only if their rates fit in the loop's."""
        load = sum(1.0 / p for p in self.periods(rate_hz).values())
        if load > 1.0 + 1e-9:
            raise ConfigError(f"{where}: estimates_hz x 2 (estimates and normal forces) + stability_hz + timing_hz "
                              f"+ health_hz need {load * rate_hz:.0f} puts/s, more than the loop's {rate_hz:g} ticks/s "
                              "(one put per tick): lower a rate")


@dataclass(frozen=True)
class ControllerConfig:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    estimator: GpcEkfConfig = field(default_factory=lambda: hfltm_config("sqrt", **MODEL_TERMS["sqrt"]))
    mapping: MappingConfig = field(default_factory=MappingConfig)      # empty: Table 9.1 defaults
    stability: StabilityConfig = field(default_factory=StabilityConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    diagnostics: DiagConfig = field(default_factory=DiagConfig)
    source: str = "built-in defaults"

    def __post_init__(self) -> None:
        if not self.mapping.coef:
            object.__setattr__(self, "mapping", self.vehicle.mapping())
        self.mapping.validate()
        self.stability.validate()
        self.bus.validate()
        self.loop.validate()
        self.diagnostics.validate()
        if self.diagnostics.enabled:
            self.diagnostics.check_rates(self.loop.rate_hz)


def _near(key: str, known) -> str | None:
    """The known name closest to a misspelt one, if any is close."""
    import difflib

    near = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    return near[0] if near else None


def _unknown(where: str, key: str, known) -> ConfigError:
    """An unknown key: named with its section and the nearest known key."""
    near = _near(key, known)
    hint = f"did you mean '{near}'? " if near else ""
    return ConfigError(f"{where}.{key}: unknown key ({hint}known: {', '.join(sorted(known))})")


def _range(key: str, val: Any, lo: float, hi: float) -> None:
    if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val) or not lo <= val <= hi:
        raise ConfigError(f"{key} = {val!r}: must be a number in [{lo:g}, {hi:g}]")


def _vehicle_from(table: dict[str, Any], where: str, strict: bool = True) -> VehicleConfig:
    """``strict``: a controller config, where an unknown key is an error; a drive log's
    sidecar (``strict=False``) also describes the vehicle for the simulator, whose keys
    the controller does not read."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    known = {f.name for f in dataclasses.fields(VehicleConfig)} - {"chassis"} | set(CHASSIS_KEYS)
    kw: dict[str, Any] = {}
    chassis: list[tuple[str, Any]] = []
    for k, v in table.items():
        if k in CHASSIS_KEYS:
            chassis.append((k, _chassis_value(f"{where}.{k}", k, v)))
            continue
        if k == "track_front_m" or k == "track_rear_m":
            kw.setdefault("track_m", 0.0)
            continue
        if k not in known:
            if strict:
                raise _unknown(where, k, known | {"track_front_m", "track_rear_m"})
            continue
        if k == "unsprung_mass_kg":
            if isinstance(v, dict):
                missing = [c for c in CORNERS if c not in v]
                if missing:
                    raise ConfigError(f"{where}.unsprung_mass_kg: missing corner(s) {', '.join(missing)}")
                v = tuple(v[c] for c in CORNERS)
            elif isinstance(v, (list, tuple)) and len(v) == 4:
                v = tuple(v)
            else:
                raise ConfigError(f"{where}.unsprung_mass_kg = {v!r}: give {{fl=, fr=, rl=, rr=}} in kg")
            for c, m in zip(CORNERS, v):
                _range(f"{where}.unsprung_mass_kg.{c}", m, 1.0, 2000.0)
            v = tuple(float(m) for m in v)
        else:
            _range(f"{where}.{k}", v, -1e9, 1e9)
            v = float(v)
        kw[k] = v
    if "track_front_m" in table or "track_rear_m" in table:
        tf = table.get("track_front_m", table.get("track_rear_m"))
        tr = table.get("track_rear_m", tf)
        _range(f"{where}.track_front_m", tf, 0.8, 3.0)
        _range(f"{where}.track_rear_m", tr, 0.8, 3.0)
        kw["track_m"] = 0.5 * (float(tf) + float(tr))   # the HFLTM has one track width
    return VehicleConfig(**kw, chassis=Chassis(tuple(chassis))).validate(where)


#: allowed range of each numeric description key, by unit
_CHASSIS_RANGE = {"": (-1.0, 1.0), "m": (-1.0, 3.0), "N/m": (0.0, 1e7), "kg m^2": (0.0, 1e5), "N": (0.0, 1e4)}


def _chassis_value(key: str, name: str, v: Any) -> Any:
    unit = CHASSIS_KEYS[name][0]
    if name.startswith("suspension_"):
        if v not in ("beam", "independent"):
            raise ConfigError(f"{key} = {v!r}: must be 'beam' or 'independent'")
        return v
    lo, hi = _CHASSIS_RANGE[unit]
    if name.startswith(("spring_track", "wheel_radius")):
        lo = 0.1
    _range(key, v, lo, hi)
    return float(v)


def _estimator_from(table: dict[str, Any], where: str) -> GpcEkfConfig:
    table = dict(table)
    mode = table.pop("mode", "sqrt")
    if mode not in ("seed", "sqrt"):
        raise ConfigError(f"{where}.mode = {mode!r}: must be 'seed' or 'sqrt'")
    if "warp_std_N" in table and "meas_mode" in table:
        raise ConfigError(f"{where}: warp_std_N and meas_mode both set R's extra direction: give one "
                          "(warp_std_N for the strut forces' warp mode)")
    terms = dict(MODEL_TERMS[mode])
    # each model has the one before it: the friction model the inertia terms, the speed's term the
    # friction; turning one off turns off those that need it, unless the table sets them itself
    if table.get("body_inertia") is False:
        terms["strut_friction"] = False
    if table.get("strut_friction", terms["strut_friction"]) is False:
        terms["aero_pitch"] = False
    for key, dflt in MODEL_TERMS[mode].items():
        v = table.pop(key, terms[key])
        if isinstance(dflt, bool) and not isinstance(v, bool):
            raise ConfigError(f"{where}.{key} = {v!r}: must be true or false")
        if not isinstance(dflt, bool):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{where}.{key} = {v!r}: must be a number >= 0 (N)")
            v = float(v)
        terms[key] = v
    if terms["strut_friction"] and not terms["body_inertia"]:
        raise ConfigError(f"{where}.strut_friction = true needs body_inertia = true (the 16-parameter model "
                          "has both)")
    if terms["aero_pitch"] and not terms["strut_friction"]:
        raise ConfigError(f"{where}.aero_pitch = true needs strut_friction = true (the 17-parameter model "
                          "has both)")
    known = {f.name for f in dataclasses.fields(GpcEkfConfig)}
    for k in table:
        if k not in known:
            raise _unknown(where, k, known | {"mode"} | set(MODEL_TERMS[mode]))
    try:
        return hfltm_config(mode, **terms, **table)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None


def vehicle_from_sidecar(side: dict[str, Any]) -> VehicleConfig | None:
    veh = side.get("vehicle")
    if not isinstance(veh, dict):
        return None
    return _vehicle_from(veh, "sidecar vehicle", strict=False)


def load_config(path: str | Path | None = None) -> ControllerConfig:
    if path is None:
        return ControllerConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    for section in data:
        if section not in _SECTIONS:
            near = _near(section, _SECTIONS)
            raise ConfigError(f"{p}: unknown section [{section}] ("
                              + (f"did you mean [{near}]? " if near else "") + f"known: {', '.join(_SECTIONS)})")
    veh = _vehicle_from(data.get("vehicle", {}), f"{p}: vehicle")
    est = _estimator_from(data.get("estimator", {}), f"{p}: estimator")
    if isinstance(data.get("stability"), dict) and "cg_height_m" in data["stability"]:
        raise ConfigError(f"{p}: stability.cg_height_m has moved to [vehicle] cg_height_m (the vehicle's total "
                          "CG height, which SSF, the threshold and MARGIN use)")
    stab = _dataclass_from(StabilityConfig, data.get("stability", {}), f"{p}: stability")
    mapping = _mapping_from(data.get("calibration"), veh, f"{p}: calibration")
    bus = _typed_from(BusConfig, data.get("bus", {}), f"{p}: bus")
    loop = _typed_from(LoopConfig, data.get("loop", {}), f"{p}: loop")
    diag = _typed_from(DiagConfig, data.get("diagnostics", {}), f"{p}: diagnostics")
    if abs(est.dt_s * loop.rate_hz - 1.0) > 1e-9:
        # the filter's random walk and windows are in drive time: one loop tick is one step
        est = dataclasses.replace(est, dt_s=1.0 / loop.rate_hz)
    try:
        return ControllerConfig(vehicle=veh, estimator=est, mapping=mapping, stability=stab, bus=bus, loop=loop,
                                diagnostics=diag, source=str(p))
    except ValueError as e:
        raise ConfigError(f"{p}: {e}") from None


_SECTIONS = ("vehicle", "estimator", "stability", "calibration", "bus", "loop", "diagnostics")


_STRING_LISTS = ("listen", "connect")


def _typed_from(cls, table: dict[str, Any], where: str):
    """A frozen dataclass from a TOML table, each value checked against its field's type."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw: dict[str, Any] = {}
    for k, v in table.items():
        if k not in fields:
            raise _unknown(where, k, fields)
        default = fields[k].default if fields[k].default is not dataclasses.MISSING else fields[k].default_factory()
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"{where}.{k} = {v!r}: must be true or false")
        elif isinstance(default, str):
            if not isinstance(v, str):
                raise ConfigError(f"{where}.{k} = {v!r}: must be a string")
        elif isinstance(default, tuple) and k in _STRING_LISTS:
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise ConfigError(f"{where}.{k} = {v!r}: must be a list of strings")
            v = tuple(v)
        elif isinstance(default, tuple):
            if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ConfigError(f"{where}.{k} = {v!r}: must be a list of integers")
            v = tuple(v)
        elif isinstance(default, int):
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{where}.{k} = {v!r}: must be an integer")
        else:
            _range(f"{where}.{k}", v, -1e12, 1e12)
            v = float(v)
        kw[k] = v
    try:
        return cls(**kw).validate(where)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None


def _dataclass_from(cls, table: dict[str, Any], where: str):
    known = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in table.items():
        if k not in known:
            raise _unknown(where, k, known)
        if isinstance(getattr(cls, k, None), str):       # a choice (stability.ttl_model): validate() names them
            if not isinstance(v, str):
                raise ConfigError(f"{where}.{k} = {v!r}: must be a string")
            kw[k] = v
            continue
        _range(f"{where}.{k}", v, -1e9, 1e9)
        kw[k] = float(v)
    try:
        return cls(**kw).validate()
    except ValueError as e:
        msg = str(e)
        head, _, section = where.rpartition(": ")
        if head and (msg.startswith(section + ":") or msg.startswith(section + ".")):
            where = head                                 # the message names its section already
        raise ConfigError(f"{where}: {msg}") from None


def _mapping_from(table: dict[str, Any] | None, veh: VehicleConfig, where: str) -> MappingConfig:
    if not table:
        return veh.mapping()
    top = set(CORNERS) | {"h_s_m", "source", "validated", "ay_range_mps2"}
    for k in table:
        if k not in top:
            raise _unknown(where, k, top)
    rows = []
    for c in CORNERS:
        row = table.get(c)
        if not isinstance(row, dict):
            raise ConfigError(f"{where}.{c}: missing table of coefficients ({', '.join(FEATURES)})")
        unknown = sorted(set(row) - set(FEATURES))
        if unknown:
            near = _near(unknown[0], FEATURES)
            raise ConfigError(f"{where}.{c}: unknown coefficient(s) {', '.join(unknown)}"
                              + (f" (did you mean '{near}'?)" if near else f" (known: {', '.join(FEATURES)})"))
        vals = []
        for f in FEATURES:
            v = row.get(f, 0.0)
            _range(f"{where}.{c}.{f}", v, -1e7, 1e7)
            vals.append(float(v))
        rows.append(tuple(vals))
    h_s = table.get("h_s_m", 0.21)
    _range(f"{where}.h_s_m", h_s, 0.01, 2.0)
    validated = table.get("validated", False)
    if not isinstance(validated, bool):
        raise ConfigError(f"{where}.validated = {validated!r}: must be true or false (rt calibrate writes it)")
    # the lateral range its training drives reached: beyond it the description's coefficients
    # take over (0 or absent, as before rt calibrate wrote it: the coefficients everywhere)
    ay_range = table.get("ay_range_mps2", 0.0)
    _range(f"{where}.ay_range_mps2", ay_range, 0.0, 100.0)
    return MappingConfig(coef=tuple(rows), h_s_m=float(h_s), source=str(table.get("source", where)),
                         calibrated=validated, ay_range_mps2=float(ay_range),
                         prior_coef=veh.mapping().coef if ay_range else ())
