"""``rt sim MANEUVER -o drive.csv.gz``: simulate a drive with ground truth."""
from __future__ import annotations

import argparse
import sys

from .maneuvers import MANEUVERS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", description="Simulate a drive of the default Defender 110-like vehicle (or --vehicle TOML) "
                    "with an independent multibody model, and write a drive log (docs/LOG_FORMAT.md) with "
                    "ground truth: wheel-force-transducer tyre loads, body angles, mass and CG.",
        epilog="maneuvers: " + ", ".join(MANEUVERS) + ".  Example: rt sim dynamic-lap -o lap.csv.gz",
    )
    p.add_argument("maneuver", choices=sorted(MANEUVERS), metavar="MANEUVER",
                   help="one of: " + ", ".join(MANEUVERS))
    p.add_argument("-o", "--output", required=True, help="output log (.csv or .csv.gz); the sidecar .json goes beside it")
    p.add_argument("--vehicle", help="a preset (defender, saloon, van) or a vehicle TOML overriding the default "
                                     "([vehicle] table)")
    p.add_argument("--load", type=float, default=0.0, metavar="KG",
                   help="payload carried from the start, 1 m behind the sprung CG and 0.15 m above it")
    p.add_argument("--suspension", choices=("soft", "hard"), help="suspension setting (default soft)")
    p.add_argument("--seed", type=int, default=1, help="seed for road, traffic and sensor noise (default 1)")
    p.add_argument("--duration", type=float, help="seconds (default: the maneuver's own)")
    p.add_argument("--payload", type=float, default=0.0, metavar="KG", help="payload added during the run (kg)")
    p.add_argument("--payload-time", type=float, default=None, metavar="S", help="when the payload is added (s)")
    p.add_argument("--rate", type=float, help="sensor sample rate in Hz (default 1000)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rt.logio import write_log

    from .simulator import simulate
    from .vehicle import load_vehicle

    try:
        veh = load_vehicle(args.vehicle, args.suspension)
        if args.load:
            if not 0 < args.load <= 0.5 * veh.sprung_mass_kg:
                raise ValueError(f"--load {args.load:g}: must be in (0, {0.5 * veh.sprung_mass_kg:g}] kg")
            veh = veh.loaded(args.load)
        if args.payload:
            if args.payload_time is None:
                raise ValueError("--payload needs --payload-time (when to add it)")
            veh = dataclasses.replace(veh, payload_kg=args.payload, payload_time_s=args.payload_time)
        if args.rate:
            veh = dataclasses.replace(veh, sensors=dataclasses.replace(veh.sensors, rate_hz=args.rate))
        veh.validate()
        if args.duration is not None and not 0.5 <= args.duration <= 7200:
            raise ValueError(f"--duration {args.duration}: must be between 0.5 and 7200 s")
    except ValueError as e:
        print(f"rt sim: {e}", file=sys.stderr)
        return 2
    man = MANEUVERS[args.maneuver](seed=args.seed, duration_s=args.duration)
    bar = None
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=round(man.duration_s), unit="s", desc=f"sim {man.name}", file=sys.stderr,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s simulated [{elapsed}<{remaining}]")

        def progress(t: float) -> None:
            bar.update(t - bar.n)

    res = simulate(veh, man, seed=args.seed, progress=progress)
    if bar is not None:
        bar.update(res.columns["t_s"][-1] - bar.n)
        bar.close()
    path = write_log(args.output, res.columns, res.sidecar)
    lifts = {c: t for c, t in res.lift_times_s.items() if t is not None}
    print(f"wrote {path} ({res.columns['t_s'].size} rows, {res.columns['t_s'][-1]:.1f} s"
          f"{', ended after wheel lift' if res.stopped_early else ''})")
    if lifts:
        print("wheel lift: " + ", ".join(f"{c} at {t:.2f} s" for c, t in lifts.items()))
    return 0
