"""The ``rt`` command line.

Each subcommand lives in its own module, and only the module of the command being run is
imported: ``rt run`` on a gateway loads the controller and nothing of the offline tools
(simulator, analyser, figures), which are an extra (``pip install 'rt[offline]'``).
The table below is the one list of commands and their one-line help.
"""
from __future__ import annotations

import argparse
import sys

from . import __version__

#: command -> (module that has ``add_parser(sub)``, one-line help, needs the offline extra)
COMMANDS: dict[str, tuple[str, str, bool]] = {
    "run": ("rt.run", "run the controller on a CAN bus (frames in, warnings out)", False),
    "doctor": ("rt.doctor", "check this machine before a run and say what to fix", False),
    "service": ("rt.service", "install the systemd unit, CAN link and sysctl files on a gateway", False),
    "sim": ("rt.tools.sim.cli", "simulate a drive with ground truth (a drive log for analyze/replay)", True),
    "analyze": ("rt.tools.analysis.analyze", "run the estimator over a drive log: estimates CSV, figures, scores",
                True),
    "calibrate": ("rt.tools.calibrate.calibrate", "fit the normal-force mapping from a wheel-force-transducer log",
                  True),
    "replay": ("rt.tools.replay.cli", "replay drive logs or CAN logs onto a bus; convert and decode logs", True),
    "diag": ("rt.tools.diag.cli", "watch, record or query a controller's live diagnostics over Zenoh", True),
    "fleet": ("rt.tools.fleet.cli", "many vehicles at once: a live fleet table over Zenoh (rt fleet watch)", True),
    "bench": ("rt.cli", "time the HFLTM estimator step (both update modes and RLS)", True),
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``rt bench`` (its code is the benchmark script in tools/bench)."""
    b = sub.add_parser("bench", description="Replay a fixed synthetic drive through the estimators and print "
                                            "us per step (p50, p99, max) and bytes allocated per step.")
    b.add_argument("--steps", type=int, default=20000, help="timed steps per estimator (default 20000)")
    b.add_argument("--json", help="also write the figures to this JSON file")
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from .tools.bench import bench_estimation

    argv = ["--steps", str(args.steps)] + (["--json", args.json] if args.json else [])
    return bench_estimation.main(argv)


class OfflineMissing(SystemExit):
    pass


def _register(sub: argparse._SubParsersAction, name: str) -> None:
    module, help_, offline = COMMANDS[name]
    try:
        # the import statement's machinery (not importlib.import_module), so -X importtime sees it
        mod = __import__(module, fromlist=["add_parser"])
    except ImportError as e:
        if not offline:
            raise
        print(f"rt {name}: needs the offline tools' dependencies ({e}); install them with "
              f"pip install 'rt[offline]' (in a checkout: pip install -e '.[offline]')", file=sys.stderr)
        raise OfflineMissing(2) from None
    before = set(sub.choices)
    mod.add_parser(sub)
    for added in set(sub.choices) - before:
        # the table's help is the one shown in listings
        for action in sub._choices_actions:
            if action.dest == added:
                action.help = help_


def _command_of(argv: list[str]) -> str | None:
    for tok in argv:
        if tok in COMMANDS:
            return tok
        if not tok.startswith("-"):
            return None          # an unknown command: argparse says so
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser, with the real sub-parser of the command named in ``argv`` (all, when None)."""
    ap = argparse.ArgumentParser(
        prog="rt",
        description="Real-time vehicle stability controller: online mass, CG and roll/pitch-centre "
                    "estimation (HFLTM gPC-EKF), tyre normal forces, rollover and traction warnings.",
        epilog="rt COMMAND --help explains each command. On a gateway only run, doctor and service are "
               "needed; the others are the offline tools (pip install 'rt[offline]').",
    )
    ap.add_argument("--version", action="version", version=f"rt {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    wanted = set(COMMANDS) if argv is None else {_command_of(argv)}
    for name, (_, help_, _) in COMMANDS.items():
        if name in wanted:
            _register(sub, name)
        else:
            sub.add_parser(name, help=help_, add_help=False)       # listed, not loaded
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if _command_of(argv) == "replay":
        try:
            from .tools.replay.cli import fix_argv
        except ImportError:
            pass                           # _register says what to install
        else:
            argv = fix_argv(argv)
    try:
        ap = build_parser(argv)
    except OfflineMissing as e:
        return int(e.code)
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ModuleNotFoundError as e:
        # the offline tools import pandas, matplotlib ... only when they need them
        if e.name and e.name.split(".")[0] in offline_modules():
            print(f"rt {args.command}: needs {e.name}, one of the offline tools' dependencies: "
                  f"pip install 'rt[offline]' (in a checkout: pip install -e '.[offline]')", file=sys.stderr)
            return 2
        raise


def offline_modules() -> set[str]:
    """Import names of the ``offline`` extra's requirements, from the installed metadata."""
    import re
    from importlib import metadata

    try:
        reqs = metadata.requires("rt") or []
    except metadata.PackageNotFoundError:
        return set()
    return {re.match(r"[A-Za-z0-9_.\-]+", r).group(0).lower().replace("-", "_")
            for r in reqs if re.search(r"extra\s*==\s*['\"]offline['\"]", r)}


if __name__ == "__main__":
    sys.exit(main())
