#!/usr/bin/env python3
"""Benchmark: microseconds per step for mapping + indices + warnings, and bytes per step.

Replays the checked-in dynamic-lap log's sensor rows through the normal-force mapping
and the stability monitor, with the mass and CG held at the sidecar's values (the
estimator is timed by bench_estimation.py), and prints p50/p99/max per step against a
baseline measured in the same run (the mapping alone), plus tracemalloc figures.

    python tools/bench/bench_stability.py
"""
from __future__ import annotations

import gc
import os
import pathlib
import platform
import sys
import time
import tracemalloc

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rt.config import ControllerConfig, vehicle_from_sidecar  # noqa: E402
from rt.logio import read_log  # noqa: E402
from rt.stability.mapping import NormalForceMapping, body_roll_rad, static_loads  # noqa: E402
from rt.stability.warnings import StabilityMonitor  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[2] / "tests" / "data" / "lap_30s.csv.gz"
C = ("fl", "fr", "rl", "rr")


def main() -> int:
    log = read_log(DATA)
    cfg = ControllerConfig(vehicle=vehicle_from_sidecar(log.sidecar))
    veh = cfg.vehicle
    c = log.columns
    SF = list(np.column_stack([c[f"strut_force_{x}_N"] for x in C]))
    AZU = list(np.column_stack([c[f"az_unsprung_{x}_mps2"] for x in C]))
    D = list(np.column_stack([c[f"strut_disp_{x}_m"] for x in C]))
    AX, AY, YR = c["ax_mps2"].tolist(), c["ay_mps2"].tolist(), c["yaw_rate_radps"].tolist()
    ms, a, l_ = 1900.0, 1.35, 0.74
    static = static_loads(ms, a, l_, veh.wheelbase_m, veh.track_m, veh.unsprung_mass_kg)
    n = len(SF)
    # the body roll the monitor is given, as the Pipeline computes it (an input, not timed)
    ROLL = [body_roll_rad(D[k].tolist(), veh.track_m, veh.track_m) for k in range(n)]

    def run(with_monitor: bool):
        mp = NormalForceMapping(cfg.mapping, veh.wheelbase_m, veh.track_m, veh.unsprung_mass_kg)
        mon = StabilityMonitor(cfg.stability, veh.track_m, veh.cg_height, cfg.mapping.scaled)   # as the Pipeline
        dt = np.empty(n)
        clock = time.perf_counter_ns
        gc.collect()
        gc.disable()
        for k in range(n):
            t0 = clock()
            f = mp.map(SF[k], AZU[k], D[k], AX[k], AY[k], ms, a, l_, 0.001, YR[k])
            if with_monitor:
                mon.step(0.001, f, static, AY[k], ROLL[k], l_, veh.track_m - l_, 0.01, True)
            dt[k] = clock() - t0
        gc.enable()
        return dt[1000:] / 1000.0, (mp, mon)

    base, _ = run(False)
    full, (mp, mon) = run(True)
    for k in range(200):
        mon.step(0.001, mp.map(SF[k], AZU[k], D[k], AX[k], AY[k], ms, a, l_, 0.001, YR[k]), static, AY[k], 0.0,
                 l_, veh.track_m - l_, 0.01, True)
    tracemalloc.start()
    s0, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    for k in range(200, 10200):
        f = mp.map(SF[k], AZU[k], D[k], AX[k], AY[k], ms, a, l_, 0.001, YR[k])
        mon.step(0.001, f, static, AY[k], 0.0, l_, veh.track_m - l_, 0.01, True)
    s1, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"Python {platform.python_version()}, NumPy {np.__version__}; time to lift {mon.config.ttl_model} "
          f"({mon.ttl_reason})")
    for name, d in (("mapping only (baseline)", base), ("mapping + indices + warnings", full)):
        print(f"{name:30s} p50 {np.percentile(d, 50):6.1f} us  p99 {np.percentile(d, 99):6.1f} us  "
              f"max {d.max():8.1f} us  x baseline {np.percentile(d, 50) / np.percentile(base, 50):.2f}")
    print(f"retained {(s1 - s0) / 10000:.3f} B/step over 10 000 steps, transient peak {peak - s0} B")
    print("target (issue 4): p50 <= 15 us, 0 bytes allocated per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
