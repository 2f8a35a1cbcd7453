#!/usr/bin/env python3
"""Benchmark: rt analyze speed on a 10-minute 1 kHz drive (target >= 50x real time, one core).

Simulates a 600 s rural drive (seeded) and writes it as a drive log, then measures, in
one run:

* the estimation pass (the real-time Pipeline, one step per row) with the compiled
  kernel and with the numpy reference path (the baseline), and their ratio;
* the whole ``analyze()`` call (log preparation, estimation, scoring);
* the whole ``rt analyze`` command on the file (read, estimate, score, estimates CSV,
  figures), run three times: median and spread.

    python tools/bench/bench_analyze.py [--duration 600] [--no-baseline]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rt.config import ControllerConfig, vehicle_from_sidecar  # noqa: E402
from rt.logio import DriveLog, write_log  # noqa: E402
from rt.tools.analysis.analyze import analyze, run_pipeline  # noqa: E402
from rt.tools.sim.maneuvers import MANEUVERS  # noqa: E402
from rt.tools.sim.simulator import simulate  # noqa: E402
from rt.tools.sim.vehicle import load_vehicle  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds (default 600)")
    ap.add_argument("--no-baseline", action="store_true", help="skip the numpy baseline (about 30 s)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = simulate(load_vehicle(), MANEUVERS["rural"](seed=1, duration_s=args.duration), seed=1)
    sim_wall = time.perf_counter() - t0
    log = DriveLog(path=pathlib.Path("rural.csv.gz"), columns=res.columns, sidecar=res.sidecar)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(res.sidecar))
    dur = log.duration_s
    print(f"Python {platform.python_version()}, NumPy {np.__version__}, {os.cpu_count()} cores")
    print(f"simulated {dur:.0f} s at 1 kHz in {sim_wall:.1f} s ({dur / sim_wall:.1f}x real time)")

    passes = {}
    for backend in ("compiled",) + (() if args.no_baseline else ("numpy",)):
        run, _ = run_pipeline(log, cfg, backend=backend)
        passes[backend] = run.wall_s
        print(f"estimation pass, {backend:8s}: {run.wall_s:6.2f} s -> {dur / run.wall_s:6.1f}x real time, "
              f"{1e6 * run.wall_s / log.n_rows:5.1f} us per row")
    if "numpy" in passes:
        print(f"compiled kernel against the numpy path: {passes['numpy'] / passes['compiled']:.1f}x faster")
    t0 = time.perf_counter()
    analyze(log, cfg)
    total = time.perf_counter() - t0
    print(f"whole analyze() (prepare, estimate, score): {total:.2f} s -> {dur / total:.1f}x real time")

    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "rural.csv.gz"
        write_log(path, res.columns, res.sidecar)
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "rt.cli", "analyze", str(path), "-o", str(pathlib.Path(tmp) / "out"),
                            "--no-progress"], check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        print(f"rt analyze command on the file (start-up, read, estimate, score, CSV, figures): "
              f"median {med:.2f} s of {', '.join(f'{w:.2f}' for w in walls)} -> {dur / med:.1f}x real time "
              f"(target >= 50x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
