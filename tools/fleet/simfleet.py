"""A simulated test fleet: drive logs of several vehicles over several days, each day loaded
differently, for ``rt fleet analyze`` (its test, its benchmark and the README's example).

    python -m rt.tools.fleet.simfleet OUT [--vehicles 6] [--days 3] [--drives-per-day 3]
                                          [--duration 20] [--jobs 2] [--seed 1]

Vehicle ``i`` is the ``defender``, ``saloon`` or ``van`` preset in turn (``<preset>-<i>``);
on each day it carries a payload drawn from 0, 100, 250 kg (placed 1 m behind the CG, as
``rt sim --load``); each drive is one of the non-lifting manoeuvres in turn, with its own
seed.  Logs go to ``OUT/vehicle=<id>/<date>_<n>_<manoeuvre>.csv.gz`` with ``vehicle_id``
and ``start_time`` in the sidecar, so the fleet tools know whose drive and when.
Everything follows from ``--seed``: the same command writes the same fleet.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

PRESETS = ("defender", "saloon", "van")
MANOEUVRES = ("urban", "double-lane-change", "sine-sweep", "dynamic-lap", "rural", "constant-radius-ccw")
PAYLOADS_KG = (0.0, 100.0, 250.0)
DAY0 = _dt.datetime(2026, 12, 1, 8, 0, tzinfo=_dt.timezone.utc)


def plan(vehicles: int, days: int, per_day: int, duration_s: float, seed: int) -> list[dict]:
    """Every drive of the fleet, as the arguments of :func:`simulate_one`."""
    import numpy as np

    rng = np.random.default_rng(seed)
    drives = []
    for i in range(vehicles):
        preset = PRESETS[i % len(PRESETS)]
        vid = f"{preset}-{i + 1:02d}"
        for d in range(days):
            load = float(rng.choice(PAYLOADS_KG))
            for k in range(per_day):
                man = MANOEUVRES[(i + d * per_day + k) % len(MANOEUVRES)]
                start = DAY0 + _dt.timedelta(days=d, hours=2 * k, minutes=7 * i)
                drives.append({"vehicle_id": vid, "preset": preset, "load_kg": load, "maneuver": man,
                               "seed": int(rng.integers(1, 2**31 - 1)), "duration_s": duration_s,
                               "start_time": start.isoformat(),
                               "name": f"vehicle={vid}/{start:%Y-%m-%d}_{k}_{man}.csv.gz"})
    return drives


def simulate_one(out: str, d: dict) -> str:
    from rt.logio import write_log
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    veh = load_vehicle(d["preset"])
    if d["load_kg"]:
        veh = veh.loaded(d["load_kg"])
    res = simulate(veh, MANEUVERS[d["maneuver"]](seed=d["seed"], duration_s=d["duration_s"]), seed=d["seed"])
    side = dict(res.sidecar, vehicle_id=d["vehicle_id"], start_time=d["start_time"],
                payload_kg=d["load_kg"])
    return str(write_log(Path(out) / d["name"], res.columns, side, compresslevel=1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rt.tools.fleet.simfleet", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="folder for the fleet's logs")
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--days", type=int, default=3)
    ap.add_argument("--drives-per-day", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per drive (default 20)")
    ap.add_argument("--jobs", type=int, default=2, help="simulations in parallel (processes)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if min(a.vehicles, a.days, a.drives_per_day, a.jobs) < 1 or not 0.5 <= a.duration <= 7200:
        ap.error("--vehicles, --days, --drives-per-day, --jobs >= 1; --duration in [0.5, 7200] s")
    drives = plan(a.vehicles, a.days, a.drives_per_day, a.duration, a.seed)
    bar = None
    if not a.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=len(drives), unit="drive", desc="simulating the fleet", file=sys.stderr)
    with ProcessPoolExecutor(a.jobs) as ex:
        for _ in ex.map(simulate_one, [a.out] * len(drives), drives):
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    print(f"wrote {len(drives)} drives of {a.vehicles} vehicles over {a.days} days to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
