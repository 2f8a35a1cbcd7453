"""The ``rt`` command line.  Each subcommand lives in its own module and registers here."""
from __future__ import annotations

import argparse
import sys

from . import __version__


def _bench(args: argparse.Namespace) -> int:
    from tools.bench import bench_estimation

    argv = ["--steps", str(args.steps)] + (["--json", args.json] if args.json else [])
    return bench_estimation.main(argv)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="rt",
        description="Real-time vehicle stability controller: online mass, CG and roll/pitch-centre "
                    "estimation (HFLTM gPC-EKF), tyre normal forces, rollover and traction warnings.",
    )
    ap.add_argument("--version", action="version", version=f"rt {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    b = sub.add_parser("bench", help="time the HFLTM estimator step (both update modes and RLS)",
                       description="Replay a fixed synthetic drive through the estimators and print "
                                   "us per step (p50, p99, max) and bytes allocated per step.")
    b.add_argument("--steps", type=int, default=20000, help="timed steps per estimator (default 20000)")
    b.add_argument("--json", help="also write the figures to this JSON file")
    b.set_defaults(func=_bench)
    from tools.sim.cli import add_parser as add_sim

    add_sim(sub)
    from tools.analysis.analyze import add_parser as add_analyze

    add_analyze(sub)
    from tools.calibrate.calibrate import add_parser as add_calibrate

    add_calibrate(sub)
    from .run import add_parser as add_run

    add_run(sub)
    from tools.replay.cli import add_parser as add_replay

    add_replay(sub)
    from tools.diag.cli import add_parser as add_diag

    add_diag(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from tools.replay.cli import fix_argv

    ap = build_parser()
    args = ap.parse_args(fix_argv(list(sys.argv[1:] if argv is None else argv)))
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
