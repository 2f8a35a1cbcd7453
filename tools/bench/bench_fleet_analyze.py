#!/usr/bin/env python3
"""Benchmark (issue 16): ``rt fleet analyze`` on 1 and on 2 Dask workers, same drives, same run.

Simulates a fleet (``rt.tools.fleet.simfleet``) unless ``--fleet DIR`` is given, then
analyses every drive three ways: one by one in this process (the tasks' own function, no
Dask), on a LocalCluster of 1 worker and on one of 2 workers.  Printed: wall time of each
(the cluster's start-up apart), the speed-up of 2 workers over 1, and whether every drive's
summary is identical across the three (wall-clock fields aside).

    python tools/bench/bench_fleet_analyze.py [--vehicles 6 --days 3 --duration 30] [--fleet DIR]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fleet", help="a folder of drive logs (default: simulate one)")
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--days", type=int, default=3)
    ap.add_argument("--drives-per-day", type=int, default=2)
    ap.add_argument("--duration", type=float, default=30.0)
    a = ap.parse_args(argv)
    from rt.tools.fleet import analysis as fa
    from rt.tools.fleet import simfleet

    tmp = None
    if a.fleet:
        root = Path(a.fleet)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="rt-fleet-bench-")
        root = Path(tmp.name)
        t0 = time.perf_counter()
        simfleet.main([str(root), "--vehicles", str(a.vehicles), "--days", str(a.days), "--drives-per-day",
                       str(a.drives_per_day), "--duration", str(a.duration), "--no-progress"])
        print(f"simulated in {time.perf_counter() - t0:.0f} s")
    paths = fa.expand([str(root)])
    strip = lambda r: {k: ({kk: vv for kk, vv in v.items() if kk not in fa.WALL_FIELDS} if k == "summary" else v)  # noqa: E731
                       for k, v in r.items() if k != "worker"}
    t0 = time.perf_counter()
    serial = [fa.analyze_drive(str(p)) for p in paths]
    t_serial = time.perf_counter() - t0
    runs = {}
    for n in (1, 2):
        t0 = time.perf_counter()
        client, cluster = fa.client_for(None, n)
        t_up = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = fa.run(paths, client, progress=False)
        runs[n] = (time.perf_counter() - t0, t_up, res)
        client.close()
        cluster.close()
    same = all(strip(x) == strip(y) == strip(z) for x, y, z in zip(serial, runs[1][2], runs[2][2]))
    dur = sum(r["summary"]["duration_s"] for r in serial if r["status"] == "ok")
    print(f"Python {sys.version.split()[0]}, {os.cpu_count()} cores; {len(paths)} drives, {dur / 60:.0f} min of "
          f"driving at 1 kHz")
    print(f"   one by one, no Dask:  {t_serial:6.1f} s")
    for n in (1, 2):
        print(f"   LocalCluster {n} worker{'s' if n > 1 else ' '}: {runs[n][0]:6.1f} s (+{runs[n][1]:.1f} s start-up)")
    print(f"   speed-up 2 workers / 1: {runs[1][0] / runs[2][0]:.2f}x; summaries identical in all three: {same}; "
          f"not ok: {sum(r['status'] != 'ok' for r in runs[2][2])}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
