"""The fleet table behind ``rt fleet watch``: every vehicle seen, never dropped (issue 16).

Rules:

* a vehicle appears when its first diagnostics sample or its liveliness token
  (``rt/<id>/alive``) arrives, and stays in the table for the whole watch;
* its row holds the latest estimates (sprung mass, ``a``, ``l``, valid), stability
  (rollover level, LTR) and health (stale-input mask, estimator resets, the NIS health,
  the diagnostics' own drops), and the age of its last sample of any kind;
* it is **silent** when its token is gone (the controller stopped, or the link broke)
  or when no sample came for ``silent_s`` (3 s: the 1 Hz streams missed three times);
  a sample brings it back;
* times are the watcher's clock (``now``), so a vehicle's own clock, time-scaled or not,
  does not matter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["FleetView", "Vehicle", "LEVELS"]

LEVELS = {0: "none", 1: "caution", 2: "warning", 3: "critical", 7: "invalid"}


@dataclass
class Vehicle:
    vehicle_id: str
    first_seen: float
    last_sample: float = -math.inf
    alive: bool | None = None              # None: no token seen either way
    samples: int = 0
    latest: dict = field(default_factory=dict)     # kind -> the last decoded sample

    def row(self, now: float, silent_s: float) -> dict:
        e, s, h = (self.latest.get(k, {}) for k in ("estimates", "stability", "health"))
        age = now - self.last_sample if self.samples else math.inf
        silent = self.alive is False or age > silent_s
        num = lambda d, k: (d[k] if isinstance(d.get(k), (int, float)) and math.isfinite(d[k]) else None)  # noqa: E731
        return {
            "vehicle": self.vehicle_id, "state": "silent" if silent else "live",
            "alive_token": self.alive, "age_s": None if not math.isfinite(age) else round(age, 3),
            "samples": self.samples,
            "sprung_mass_kg": num(e, "sprung_mass_kg"), "a_m": num(e, "a_m"), "l_m": num(e, "l_m"),
            "valid": bool(e["valid"]) if "valid" in e else None,
            "level": LEVELS.get(s.get("level"), None) if "level" in s else None, "ltr": num(s, "ltr"),
            "stale_mask": h.get("stale_mask"), "estimator_resets": h.get("estimator_resets"),
            "nis_gated_frac": num(h, "nis_gated_frac"),
            "model_inadequate": bool(h["model_inadequate"]) if "model_inadequate" in h else None,
            "diag_put_errors": h.get("diag_put_errors"),
        }


class FleetView:
    def __init__(self, silent_s: float = 3.0) -> None:
        if not silent_s > 0:
            raise ValueError(f"silent_s {silent_s}: must be > 0")
        self.silent_s = silent_s
        self.vehicles: dict[str, Vehicle] = {}

    def _get(self, vid: str, now: float) -> Vehicle:
        v = self.vehicles.get(vid)
        if v is None:
            v = self.vehicles[vid] = Vehicle(vid, now)
        return v

    def sample(self, vid: str, kind: str, decoded: dict, now: float) -> None:
        v = self._get(vid, now)
        v.latest[kind] = decoded
        v.last_sample = now
        v.samples += 1
        if v.alive is False:
            v.alive = None                  # it speaks again; its token, if any, follows

    def token(self, vid: str, alive: bool, now: float) -> None:
        self._get(vid, now).alive = alive

    def rows(self, now: float) -> list[dict]:
        return [self.vehicles[k].row(now, self.silent_s) for k in sorted(self.vehicles)]
