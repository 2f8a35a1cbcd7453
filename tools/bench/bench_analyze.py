#!/usr/bin/env python3
"""Benchmark: rt analyze speed on a 10-minute 1 kHz drive (target >= 50x real time, one core).

Simulates a 600 s rural drive (seeded), then times the estimation pass of the
analyser (the real-time Pipeline, one step per row) and the whole ``analyze`` call
(with log preparation and scoring), and prints the ratio log duration / wall time.

    python tools/bench/bench_analyze.py [--duration 600]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rt.config import ControllerConfig, vehicle_from_sidecar  # noqa: E402
from rt.logio import DriveLog  # noqa: E402
from tools.analysis.analyze import analyze  # noqa: E402
from tools.sim.maneuvers import MANEUVERS  # noqa: E402
from tools.sim.simulator import simulate  # noqa: E402
from tools.sim.vehicle import load_vehicle  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds (default 600)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = simulate(load_vehicle(), MANEUVERS["rural"](seed=1, duration_s=args.duration), seed=1)
    sim_wall = time.perf_counter() - t0
    log = DriveLog(path=pathlib.Path("rural.csv.gz"), columns=res.columns, sidecar=res.sidecar)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(res.sidecar))
    t0 = time.perf_counter()
    a = analyze(log, cfg)
    total = time.perf_counter() - t0
    run = next(iter(a.runs.values()))
    dur = log.duration_s
    print(f"Python {platform.python_version()}, NumPy {np.__version__}, {os.cpu_count()} cores")
    print(f"simulated {dur:.0f} s at 1 kHz in {sim_wall:.1f} s ({dur / sim_wall:.1f}x real time)")
    print(f"estimation pass: {run.wall_s:.2f} s -> {dur / run.wall_s:.1f}x real time, "
          f"{1e6 * run.wall_s / log.n_rows:.1f} us per row")
    print(f"whole analyze(): {total:.2f} s -> {dur / total:.1f}x real time (target >= 50x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
