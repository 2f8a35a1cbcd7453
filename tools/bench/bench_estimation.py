#!/usr/bin/env python3
"""Benchmark: microseconds per HFLTM estimator step and bytes allocated per step.

Replays a fixed seeded synthetic drive (band-limited ax/ay, road-excited az,
30 N strut noise) through the gPC-EKF in both update modes and through the RLS
baseline, in the same run, and prints p50/p99/max per step, the ratio to RLS,
and tracemalloc figures: bytes retained over 10 000 steps (a leak) and the
transient peak within them.  Timing is reported, never asserted.

    python tools/bench/bench_estimation.py [--steps 20000] [--json out.json]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
import tracemalloc

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rt.estimation import Hfltm, RegressionGpcEkf, hfltm_config  # noqa: E402
from rt.estimation.rls import HfltmRls  # noqa: E402
from rt.estimation.synthetic import hfltm_drive  # noqa: E402


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def make_estimators():
    return {
        "gpc-ekf seed": RegressionGpcEkf(Hfltm(), hfltm_config("seed")),
        "gpc-ekf sqrt": RegressionGpcEkf(Hfltm(), hfltm_config("sqrt")),
        "rls (baseline)": HfltmRls(),
    }


def time_steps(est, rows_u, rows_z, warm: int) -> np.ndarray:
    step = est.step
    for k in range(warm):
        step(rows_u[k], rows_z[k])
    n = len(rows_u) - warm
    dt = np.empty(n)
    clock = time.perf_counter_ns
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for i in range(n):
            t0 = clock()
            step(rows_u[warm + i], rows_z[warm + i])
            dt[i] = clock() - t0
    finally:
        gc.enable()
        gc.unfreeze()
    return dt / 1000.0


def alloc_per_step(est, rows_u, rows_z, warm: int, n: int = 10000) -> tuple[float, float]:
    for k in range(warm):
        est.step(rows_u[k], rows_z[k])
    tracemalloc.start()
    start, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    for k in range(warm, warm + n):
        est.step(rows_u[k], rows_z[k])
    end, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return (end - start) / n, float(peak - start)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per estimator (default 20000)")
    ap.add_argument("--warm", type=int, default=5000, help="warm-up steps before timing (default 5000)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    total = args.warm + max(args.steps, 10000)
    drive = hfltm_drive(seed=1, duration_s=total * 0.001)
    rows_u = [drive.u[k] for k in range(total)]
    rows_z = [drive.z[k] for k in range(total)]
    print(f"CPU: {cpu_name()} ({os.cpu_count()} cores)")
    print(f"Python {platform.python_version()}, NumPy {np.__version__}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    print(f"{args.steps} timed steps after {args.warm} warm-up steps, 1 kHz synthetic HFLTM drive\n")
    results = {}
    for name in make_estimators():
        est = make_estimators()[name]
        dt = time_steps(est, rows_u[:args.warm + args.steps], rows_z[:args.warm + args.steps], args.warm)
        leak, peak = alloc_per_step(make_estimators()[name], rows_u, rows_z, args.warm)
        results[name] = {"p50_us": float(np.percentile(dt, 50)), "p99_us": float(np.percentile(dt, 99)),
                         "max_us": float(dt.max()), "mean_us": float(dt.mean()),
                         "retained_bytes_per_step": leak, "transient_peak_bytes": peak}
    base = results["rls (baseline)"]["p50_us"]
    print(f"{'estimator':16s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>9s} {'x RLS p50':>9s} "
          f"{'B/step kept':>11s} {'peak B':>7s}")
    for name, r in results.items():
        print(f"{name:16s} {r['p50_us']:8.1f} {r['p99_us']:8.1f} {r['max_us']:9.1f} {r['p50_us'] / base:9.2f} "
              f"{r['retained_bytes_per_step']:11.3f} {r['transient_peak_bytes']:7.0f}")
    print("\ntargets (issue 2): p50 <= 30 us, p99 <= 60 us, 0 bytes allocated per step")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cpu": cpu_name(), "python": platform.python_version(), "numpy": np.__version__,
                       "results": results}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
