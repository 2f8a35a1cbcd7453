"""Stability indices, time to wheel lift and the warning state machine [151]-[164].

Indices, from the mapped normal forces ``F`` (low-passed at ``force_filter_hz``):

* load transfer ratio (rollover coefficient) ``LTR = (W_l - W_r) / W`` overall and
  per axle [158] (positive when the right side carries more, i.e. ``ay > 0``);
* static stability factor ``SSF = B / (2 h)`` [152] with the vehicle's total CG height
  ``[vehicle] cg_height_m`` (:data:`DEFAULT_CG_HEIGHT_M` when not given, and the
  output says so: ``STABILITY.CG_HEIGHT_DEFAULTED``);
* lateral-acceleration threshold [162]-[163]: a left turn (``ay > 0``) lifts the left
  wheels when ``Ay = r / h - phi``, a right turn when ``Ay = l / h + phi`` (``phi``
  body roll, ISO: left side up positive); the margin is ``|Ay| / threshold``; the
  conservative threshold uses ``r - 2 sigma_r`` (``l - 2 sigma_l``) from the
  estimator's CG uncertainty;
* time to wheel lift, by ``ttl_model``: ``auto`` (the default) takes ``trend`` when the
  mapped load transfer has its scale (a calibrated map, or a description that leaves no
  key at its default) and ``linear`` otherwise (:func:`resolve_ttl_model`):

  ``trend``: where the load is going.  With the steering held, the
  lateral acceleration settles within ``ttl_tau_s``: ``ay(t) = ay + ay' tau (1 -
  exp(-t / tau))``, and it can never pass the tyres' limit ``tyre_mu g``.  The LTR
  follows ``ay`` with the gain ``LTR / ay`` measured online (the static ``2 h / (B g)``
  until cornering has shown it).  The lift comes when that predicted LTR reaches 1;
  if its asymptote stays below 1 (the driver has stopped winding on, or the tyres
  would slide first) no lift is predicted.  The wheels of the unloading side get it.
  (Each axle's own gain and lift instead, ``tools/experiments/ttl_per_axle.py``: it meets
  the leads of the 80 km/h lane changes but goes critical in the van's 70 km/h one, which
  lifts nothing.  The steering held, Chen & Peng's way, ``tools/experiments/ttl_steering.py``:
  it meets them too, by warning from every fast lane change's first swing on: held, a 70 km/h
  one's largest swing would saturate the tyres as well.)
  The prediction comes from the lateral acceleration, not from one wheel's load, so it
  counts toward rollover at any LTR (``ltr_context`` gates only the wheel-load
  conditions): in a fishhook's reversal |LTR| passes through 0 while the lift ahead
  is 0.3 s away.

  ``linear``: the smoothed wheel force over its smoothed rate of fall, counted once
  the wheel is below ``ttl_load_frac`` of its static share and |LTR| >=
  ``ltr_context``.  It cries wolf when a fast load swing stops by itself (lane
  changes, laps).

  Measured against each other on the same 60 drives, three vehicles unloaded and
  +250 kg, uncalibrated (``tools/experiments/ttl_candidates.py``, README), scored by
  issue 12's rule (a lift from a true |LTR| of 0.75): ``linear`` fails it on 22 (14 of
  them false warnings on drives that lift nothing), ``trend`` on 12 (one false, a lane
  change peaking at |LTR| 0.743 that the map reads 0.753; the rest: j-turns and a
  first-swing fishhook lift too fast to warn from motion, the Defender's 80 km/h lane
  changes, the van's front-axle lift on a slow ramp, the Defender's fishhook, a run that
  never converges); on seeds that set nothing, 23 (15) and 12 (1) (seed 7; 11 (0) until the
  lane change's |LTR| stayed over 0.75 for 58 ms instead of 47, against a 50 ms debounce),
  23 (15) and 12 (1) (seed 11): the same 12 on each.  Five of those lifts per seed set no
  monotone rule on the monitor's signals can warn of 0.75 s ahead without warning on a drive
  that must not warn (``tools/experiments/ttl_separability.py``): the j-turns and the van's
  loaded fishhook, which lift 0.34-0.57 s after the steering first moves
  (``tools/experiments/ttl_steering.py``), so no warning can come 0.75 s ahead of them.  So ``auto`` takes ``trend`` where it can: the issue's first complaint
  was false criticals in an ordinary lane change.  Its price is one drive ``linear`` meets: on the
  Defender's fishhook ``trend`` warns 0.27 s before the lift, where ``linear`` warns
  0.95 s ahead on the first swing, the same cry it gives in every lane change.

  ``trend`` needs the LTR's scale: it predicts when the LTR reaches 1.  A map whose
  description leaves keys at their defaults reads it with an unknown scale: the
  Defender's fishhook described by its wheelbase, track and unsprung masses alone
  (``tests/data/fishhook.csv.gz``: independent suspension and 0.1 m roll centres
  assumed for its beam axles) maps |LTR| 0.64 at the lift, and ``trend`` neither warns
  nor goes critical before it; ``linear`` extrapolates each wheel's own load to zero
  and warns 0.84 s ahead (critical 0.08 s).  So there ``auto`` keeps ``linear``.

Defaults are the issue's (caution at |LTR| >= 0.6 or lift predicted within 1.5 s,
warning at 0.75 or 0.75 s, critical at 0.9 or any wheel below 5 % of its static
load) plus one of ours: critical also when a lift is predicted within ``critical_ttl_s``,
because the force filter and the entry debounce would otherwise make ``critical``
arrive with the lift rather than before it.  Left out, it is the model's
(:data:`CRITICAL_TTL_S`): 0.6 s for ``trend``, 0.3 s for ``linear`` (0.3 s for both
until stop 35).  Below ``warning_ttl_s`` it only chooses which level a predicted lift
raises, so it cannot add an entry on a drive that had none; it decides how many
warnings are criticals.  On the study's 60 drives (both seed sets) ``trend`` at 0.6 s
gives the 80 km/h lane changes their 0.2 s critical lead (the van's came 0.01 s before
or 0.02 s after the lift at 0.3 s) and the fishhooks a larger one (0.20 -> 0.26 s),
and enters ``critical`` on no drive more that lifts nothing; ``linear`` at 0.6 s meets
no lead more and turns its false warnings into criticals on 14 drives instead of 5-8.

Warnings: a rollover level ``none < caution < warning < critical`` and per-wheel
traction flags, with a debounce to enter a level (``enter_s``, so a pothole's
momentary unloading is not a rollover), hysteresis on LTR and a minimum hold time
before stepping down; and ``invalid`` whenever the inputs are stale or the
estimator has not converged: a warning system must say when it cannot judge.

The debounce times each level separately: a level is entered once the conditions
have asked for it *or a higher one* for ``enter_s`` without a break, so a target
moving between warning and critical still completes warning.  Leaving ``invalid``
goes to ``none`` at once (it can judge again) but to a warning level only through
the same debounce.
"""
from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from ..estimation.models import G_MPS2


#: the total CG height (m) SSF, the threshold and the trend's starting gain use when
#: ``[vehicle] cg_height_m`` is not given: the simulator's Defender 110, laden as driven
DEFAULT_CG_HEIGHT_M = 0.84


class Level(enum.IntEnum):
    NONE = 0
    CAUTION = 1
    WARNING = 2
    CRITICAL = 3
    INVALID = 7


# the levels as plain ints for the step (an IntEnum member's lookup costs a method call, and
# the step compares levels a dozen times at 1 kHz)
_NONE, _CAUTION, _WARNING, _CRITICAL, _INVALID = (int(v) for v in (Level.NONE, Level.CAUTION, Level.WARNING,
                                                                   Level.CRITICAL, Level.INVALID))


@dataclass(frozen=True)
class StabilityConfig:
    caution_ltr: float = 0.60
    warning_ltr: float = 0.75
    critical_ltr: float = 0.90
    caution_ttl_s: float = 1.5
    warning_ttl_s: float = 0.75
    critical_load_frac: float = 0.05       # any wheel below 5 % of its static load
    critical_ttl_s: float | None = None    # or a lift predicted within this (ours: the filters lag); None: by
    #                                        the model, CRITICAL_TTL_S (trend 0.6 s, linear 0.3 s)
    ltr_context: float = 0.5               # load/lift conditions raise the rollover level only above this |LTR|
    traction_load_frac: float = 0.30       # traction warning below 30 % of the static share
    ttl_load_frac: float = 0.50            # time to lift counted below 50 % of the static share
    ltr_hysteresis: float = 0.05
    hold_s: float = 0.5                    # minimum time at a level before stepping down
    enter_s: float = 0.05                  # a condition must hold this long to raise the level
    force_filter_hz: float = 15.0
    rate_filter_hz: float = 3.0
    ttl_model: str = "auto"                # "trend" (ay settling, tyre limit), "linear" (wheel-load slope) or
    #                                        "auto": trend on a map with its scale, linear otherwise (resolve_ttl_model)
    ttl_tau_s: float = 0.25                # trend: time constant of ay settling with the steering held
    tyre_mu: float = 1.0                   # trend: the lateral acceleration cannot pass tyre_mu g

    def validate(self) -> "StabilityConfig":
        if not 0 < self.ltr_context <= self.caution_ltr < self.warning_ltr < self.critical_ltr <= 1.0:
            raise ValueError("stability: need 0 < caution_ltr < warning_ltr < critical_ltr <= 1, got "
                             f"{self.caution_ltr}, {self.warning_ltr}, {self.critical_ltr}")
        crit = (self.critical_ttl_s,) if self.critical_ttl_s is not None else tuple(CRITICAL_TTL_S.values())
        for c in crit:
            if not 0 < c < self.warning_ttl_s < self.caution_ttl_s <= 10:
                raise ValueError("stability: need 0 < critical_ttl_s < warning_ttl_s < caution_ttl_s <= 10 s, got "
                                 f"{c}{'' if self.critical_ttl_s is not None else ' (the default)'}, "
                                 f"{self.warning_ttl_s}, {self.caution_ttl_s}")
        for key in ("critical_load_frac", "traction_load_frac", "ttl_load_frac"):
            v = getattr(self, key)
            if not 0 < v < 1:
                raise ValueError(f"stability.{key} = {v}: must be in (0, 1)")
        for key in ("hold_s", "enter_s", "ltr_hysteresis"):
            v = getattr(self, key)
            if not 0 <= v <= 5:
                raise ValueError(f"stability.{key} = {v}: must be in [0, 5]")
        for key in ("force_filter_hz", "rate_filter_hz"):
            v = getattr(self, key)
            if not 0.1 <= v <= 200:
                raise ValueError(f"stability.{key} = {v}: must be in [0.1, 200] Hz")
        if self.ttl_model not in TTL_CHOICES:
            raise ValueError(f"stability.ttl_model = {self.ttl_model!r}: must be one of {', '.join(TTL_CHOICES)}")
        if not 0.02 <= self.ttl_tau_s <= 2.0:
            raise ValueError(f"stability.ttl_tau_s = {self.ttl_tau_s}: must be in [0.02, 2] s")
        if not 0.1 <= self.tyre_mu <= 2.0:
            raise ValueError(f"stability.tyre_mu = {self.tyre_mu}: must be in [0.1, 2]")
        return self


TTL_MODELS = ("trend", "linear")            # index = the kernel's ttl_model code
#: ``critical_ttl_s`` when the config leaves it out, by the model that runs: ``trend``'s
#: predicted lift is where the lateral acceleration is going, and 0.6 s gives the 80 km/h
#: lane changes their critical lead; ``linear`` extrapolates each wheel's load, cries wolf
#: in fast swings, and at 0.6 s would turn more of those cries into criticals (module docstring)
CRITICAL_TTL_S = {"trend": 0.6, "linear": 0.3}
TTL_CHOICES = ("auto",) + TTL_MODELS          # what [stability] ttl_model accepts


def resolve_ttl_model(choice: str, map_scaled: bool) -> tuple[str, str]:
    """The time-to-lift model ``[stability] ttl_model`` asks for, and why, as ``(model, reason)``.

    ``map_scaled``: the mapped load transfer has its scale (the map is calibrated, or its
    description leaves no key at its default).  ``auto`` takes ``trend`` then and
    ``linear`` otherwise: ``trend`` predicts when the LTR reaches 1, so a map that reads
    the LTR low (0.64 at a lift) keeps it silent through the lift.
    """
    if choice != "auto":
        return choice, "[stability] ttl_model"
    if map_scaled:
        return "trend", "auto: the map is calibrated or fully described"
    return "linear", "auto: the map leaves description keys at their defaults, so its LTR's scale is unknown"


def trend_time_to_lift(y: float, yd: float, ltr: float, gain: float, tau: float, cap: float) -> float:
    """``trend``'s time (s) until ``|LTR| = 1``; ``inf`` when its asymptote stays below 1.

    ``y`` = |ay| (m/s^2) and ``yd`` its rate away from zero, ``ltr`` = |LTR| now, ``gain``
    = LTR / ay, ``tau`` the settling time constant and ``cap`` = ``tyre_mu g``: with the
    steering held, ``ay(t) = y + yd tau (1 - exp(-t / tau))``, never past ``cap``.
    """
    lift_ay = 1.0 / gain if gain > 1e-3 else math.inf
    if ltr >= 1.0 or y >= lift_ay:
        return 0.0
    if yd > 0.0 and min(y + yd * tau, cap) > lift_ay:
        return -tau * math.log(1.0 - (lift_ay - y) / (yd * tau))
    return math.inf


@dataclass
class StabilityResult:
    level: int = int(Level.INVALID)
    ltr: float = 0.0
    ltr_front: float = 0.0
    ltr_rear: float = 0.0
    ssf: float = 0.0
    threshold_g: float = math.nan          # lateral threshold in the current turn direction
    threshold_low_g: float = math.nan      # conservative (2 sigma) threshold
    margin: float = 0.0                    # |Ay| / threshold_low
    ttl_s: np.ndarray = field(default_factory=lambda: np.full(4, np.inf))
    traction: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=bool))
    force_N: np.ndarray = field(default_factory=lambda: np.zeros(4))   # filtered normal forces
    min_load_frac: float = 1.0
    entries: dict = field(default_factory=lambda: {lv.name.lower(): 0 for lv in Level})
    nonfinite: int = 0                     # steps refused: a non-finite force in, or filter state gone non-finite


class StabilityMonitor:
    """``step(dt_s, force_N, static_N, ay_mps2, roll_rad, l_m, r_m, sigma_l_m, valid)``.

    ``track_m`` and ``cg_height_m`` (the total CG height above the ground) are the vehicle's;
    ``map_scaled`` resolves ``ttl_model = "auto"`` (:func:`resolve_ttl_model`).  ``config``
    is then the one the monitor runs: its ``ttl_model`` is ``trend`` or ``linear``, and
    ``ttl_reason`` says why; its ``critical_ttl_s`` is the model's (:data:`CRITICAL_TTL_S`)
    unless the config gave one.
    """

    def __init__(self, config: StabilityConfig, track_m: float, cg_height_m: float = DEFAULT_CG_HEIGHT_M,
                 map_scaled: bool = True) -> None:
        config = config.validate()
        model, self.ttl_reason = resolve_ttl_model(config.ttl_model, map_scaled)
        crit = CRITICAL_TTL_S[model] if config.critical_ttl_s is None else config.critical_ttl_s
        self.config = dataclasses.replace(config, ttl_model=model, critical_ttl_s=crit)
        if not 0.2 <= cg_height_m <= 3.0:
            raise ValueError(f"vehicle.cg_height_m = {cg_height_m}: must be in [0.2, 3] m")
        self.B = track_m
        self.h = float(cg_height_m)
        self.result = StabilityResult()
        self.reset()

    def reset(self) -> None:
        r = self.result
        self._init = False
        self._level = _INVALID
        self._since = 0.0                   # time at the current level
        self._above = [0.0, 0.0, 0.0, 0.0]  # per level 1..3: time the target has been at or above it
        self._traction_t = [0.0, 0.0, 0.0, 0.0]
        self._dt_cached = -1.0
        r.level = _INVALID

    def state(self) -> dict:
        """The level and how long it has been held (the numpy path's)."""
        return {"level": int(self._level), "since_s": float(self._since)}

    def _lowpass(self, dt: float, hz: float) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * hz * dt)

    def step(self, dt_s: float, force_N: np.ndarray, static_N: np.ndarray, ay_mps2: float, roll_rad: float,
             l_m: float, r_m: float, sigma_l_m: float, valid: bool) -> StabilityResult:
        cfg, r = self.config, self.result
        fin = force_N.tolist()
        sf = fin[0] + fin[1] + fin[2] + fin[3]
        if sf - sf != 0.0:                               # a force not finite: not judged, filters untouched
            return self._refuse()
        if not self._init:
            self._fl = list(fin)
            self._prevl = list(fin)
            self._dfl = [0.0, 0.0, 0.0, 0.0]
            self._ayf = self._prev_ay = ay_mps2
            self._day = 0.0
            self._gain = 2.0 * self.h / (self.B * G_MPS2)
            self._init = True
        if dt_s != self._dt_cached:                      # filter gains depend only on dt
            self._dt_cached = dt_s
            self._a_f = self._lowpass(dt_s, cfg.force_filter_hz)
            self._a_d = self._lowpass(dt_s, cfg.rate_filter_hz)
        a_f, a_d = self._a_f, self._a_d
        f, df, prev = self._fl, self._dfl, self._prevl
        inv_dt = 1.0 / dt_s if dt_s > 0 else 0.0
        for i in range(4):
            fi = f[i] + a_f * (fin[i] - f[i])
            df[i] += a_d * ((fi - prev[i]) * inv_dt - df[i])
            prev[i] = fi
            f[i] = fi
        ayf = self._ayf + a_f * (ay_mps2 - self._ayf)
        self._day += a_d * ((ayf - self._prev_ay) * inv_dt - self._day)
        self._prev_ay = self._ayf = ayf
        sf = f[0] + f[1] + f[2] + f[3] + df[0] + df[1] + df[2] + df[3] + ayf + self._day
        if sf - sf != 0.0:                               # the filters went non-finite: start them again
            self._init = False
            return self._refuse()
        fo = r.force_N
        fo[0], fo[1], fo[2], fo[3] = f
        fl, fr, rl, rr = f
        w = fl + fr + rl + rr
        r.ltr = (fr + rr - fl - rl) / w if w > 0 else 0.0
        wf, wr = fl + fr, rl + rr
        r.ltr_front = (fr - fl) / wf if wf > 0 else 0.0
        r.ltr_rear = (rr - rl) / wr if wr > 0 else 0.0
        h = self.h
        r.ssf = self.B / (2.0 * h)
        Ay = ay_mps2 / G_MPS2
        if Ay >= 0:
            r.threshold_g = r_m / h - roll_rad
            r.threshold_low_g = (r_m - 2.0 * sigma_l_m) / h - roll_rad
        else:
            r.threshold_g = l_m / h + roll_rad
            r.threshold_low_g = (l_m - 2.0 * sigma_l_m) / h + roll_rad
        r.margin = abs(Ay) / r.threshold_low_g if r.threshold_low_g > 0 else math.inf
        trend = cfg.ttl_model == "trend"
        ttr_f = ttr_r = math.inf
        if trend:
            ttr_f, ttr_r = self._trend_lift(dt_s, ayf, r)
        unloading = (0, 2) if ayf >= 0 else (1, 3)
        min_frac = 1.0
        ttl_min = math.inf
        st = static_N.tolist()
        tt = self._traction_t
        for i in range(4):
            s = st[i]
            frac = f[i] / s if s > 0 else 1.0
            if frac < min_frac:
                min_frac = frac
            ttl = math.inf
            if trend:
                if i in unloading:
                    ttl = ttr_f if i < 2 else ttr_r
            elif frac < cfg.ttl_load_frac and df[i] < 0.0:
                ttl = (f[i] if f[i] > 0 else 0.0) / -df[i]
            r.ttl_s[i] = ttl
            if ttl < ttl_min:
                ttl_min = ttl
            low = frac < cfg.traction_load_frac or ttl < cfg.caution_ttl_s
            # the traction flag needs its condition for enter_s, like the levels
            tt[i] = tt[i] + dt_s if low else 0.0
            r.traction[i] = valid and tt[i] >= cfg.enter_s
        r.min_load_frac = min_frac
        # --- level from the conditions --------------------------------------------------
        a = abs(r.ltr)
        # A wheel unloading counts toward rollover only together with a lateral load
        # transfer: a wheel hopping over a pothole is a traction event, not a rollover.
        # The trend's lift comes from the lateral acceleration, not from one wheel's load,
        # so it counts at any LTR: in a fishhook's reversal |LTR| passes through 0 while
        # the lift it predicts is 0.3 s away.
        if a < cfg.ltr_context:
            min_frac_r, ttl_r = 1.0, (ttl_min if trend else math.inf)
        else:
            min_frac_r, ttl_r = min_frac, ttl_min
        if not valid:
            target = _INVALID
        elif a >= cfg.critical_ltr or min_frac_r < cfg.critical_load_frac or ttl_r <= cfg.critical_ttl_s:
            target = _CRITICAL
        elif a >= cfg.warning_ltr or ttl_r <= cfg.warning_ttl_s:
            target = _WARNING
        elif a >= cfg.caution_ltr or ttl_r <= cfg.caution_ttl_s:
            target = _CAUTION
        else:
            target = _NONE
        self._since += dt_s
        cur = self._level
        above = self._above
        debounced = 0                                      # highest level asked for, without a break, for enter_s
        for lv in (1, 2, 3):
            above[lv] = above[lv] + dt_s if (target != _INVALID and target >= lv) else 0.0
            if above[lv] >= cfg.enter_s:
                debounced = lv
        if target == _INVALID:
            new = target                                   # say at once that we cannot judge
        elif cur == _INVALID:
            new = debounced                                # judge again: none at once, a warning debounced
        elif debounced > cur:
            new = debounced
        elif target < cur:
            # step down only after the hold time and with hysteresis on LTR
            hyst_ok = a < self._ltr_floor(cur) - cfg.ltr_hysteresis
            new = target if (self._since >= cfg.hold_s and hyst_ok) else cur
        else:
            new = cur
        if new != cur:
            self._level = new
            self._since = 0.0
            r.entries[Level(new).name.lower()] += 1
        r.level = self._level
        return r

    def _trend_lift(self, dt_s: float, ayf: float, r: StabilityResult) -> tuple[float, float]:
        """``trend``: the time (s) until the front and the rear axle's unloading wheel lifts.

        One prediction for both: the overall LTR reaching 1 (the module's docstring).
        ``tools/experiments/ttl_per_axle.py`` overrides this with each axle's own LTR.
        """
        # the LTR / ay gain, measured while cornering (|ay| > 2 m/s^2, toward the turn; 0.5 Hz)
        if abs(ayf) > 2.0 and r.ltr * ayf > 0:
            g = r.ltr / ayf
            self._gain += (1.0 - math.exp(-math.pi * dt_s)) * (g - self._gain)
        ttr = trend_time_to_lift(abs(ayf), self._day if ayf >= 0 else -self._day, abs(r.ltr), self._gain,
                                 self.config.ttl_tau_s, self.config.tyre_mu * G_MPS2)
        return ttr, ttr

    def _refuse(self) -> StabilityResult:
        """A step that cannot be judged: counted, and INVALID at once (a second line behind the input edge)."""
        r = self.result
        r.nonfinite += 1
        if self._level != _INVALID:
            self._level = _INVALID
            self._since = 0.0
            r.entries["invalid"] += 1
        self._above[1] = self._above[2] = self._above[3] = 0.0
        r.level = self._level
        for i in range(4):
            self._traction_t[i] = 0.0
            r.traction[i] = False
        return r

    def _ltr_floor(self, level: int) -> float:
        cfg = self.config
        return {_CRITICAL: cfg.critical_ltr, _WARNING: cfg.warning_ltr,
                _CAUTION: cfg.caution_ltr}.get(level, 0.0)
