#!/usr/bin/env python3
"""Figure (issue 12, README "Time to lift"): the two time-to-lift models on a drive that lifts a
wheel and one that must not warn.

Simulates the default Defender's fishhook and 70 km/h double lane change (seed 1), analyses
each with the shipped calibrated ``config/defender110.toml`` twice, ``ttl_model = "trend"``
(what ``auto`` runs on that map) and ``"linear"``, and draws the mapped |LTR| and the rollover
level of each against the true wheel lift.

    python tools/experiments/ttl_figure.py -o docs/fig_ttl_models.png
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", default="docs/fig_ttl_models.png")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rt.config import load_config
    from rt.logio import DriveLog
    from rt.resources import example_config
    from rt.stability.warnings import Level
    from rt.tools.analysis.analyze import run_pipeline
    from rt.tools.sim.maneuvers import MANEUVERS
    from rt.tools.sim.simulator import simulate
    from rt.tools.sim.vehicle import load_vehicle

    cal = load_config(example_config("defender110"))
    drives = (("fishhook", "fishhook (a wheel lifts)"), ("double-lane-change-70", "70 km/h double lane change (no lift)"))
    fig, axes = plt.subplots(2, 2, figsize=(11, 5.5), sharex="col", gridspec_kw={"height_ratios": [2, 1]})
    for col, (man, title) in enumerate(drives):
        print(f"simulating {man} ...", flush=True)
        res = simulate(load_vehicle(), MANEUVERS[man](seed=a.seed), seed=a.seed)
        log = DriveLog(path=pathlib.Path(f"{man}-{a.seed}.csv.gz"), columns=res.columns, sidecar=res.sidecar)
        lifts = sorted(v for v in (log.truth().get("wheel_lift_s") or {}).values() if v is not None)
        ax1, ax2 = axes[0, col], axes[1, col]
        for i, model in enumerate(("trend", "linear")):
            cfg = dataclasses.replace(cal, stability=dataclasses.replace(cal.stability, ttl_model=model))
            run, _ = run_pipeline(log, cfg, every=1)
            t = run.t_s
            if i == 0:
                ax1.plot(t, np.abs(run.stability["ltr"]), color="k", lw=0.9, label="|LTR| (mapped)")
            lv = run.level.astype(float)
            lv[lv == int(Level.INVALID)] = -1
            ax2.step(t, lv + (0.06 if model == "linear" else -0.06), where="post", lw=1.1, color=f"C{i}",
                     label=f"{model}" + (" (auto on this map)" if model == "trend" else ""))
        for y in (cal.stability.caution_ltr, cal.stability.warning_ltr, cal.stability.critical_ltr):
            ax1.axhline(y, color="0.5", ls=":", lw=0.8)
        for tl in lifts[:1]:
            for ax in (ax1, ax2):
                ax.axvline(tl, color="C3", lw=1.0)
            ax1.text(tl, 1.02, "first lift", color="C3", fontsize=8, rotation=90, va="bottom", ha="right")
            ax2.axvspan(tl - 0.75, tl, color="C3", alpha=0.08, lw=0)
        t_on = t[np.argmax(np.abs(run.stability["ltr"]) > 0.05)]
        ax1.set_xlim(t_on - 0.5, (lifts[0] + 0.3) if lifts else t_on + 4.0)
        ax1.set_ylim(0, 1.15)
        ax1.set_title(title, fontsize=10)
        ax1.grid(alpha=0.3)
        ax2.set_yticks([-1, 0, 1, 2, 3], ["invalid", "none", "caution", "warning", "critical"])
        ax2.grid(alpha=0.3)
        ax2.set_xlabel("time (s)")
    axes[0, 0].set_ylabel("|LTR|")
    axes[0, 0].legend(fontsize=8, loc="upper left")
    axes[1, 0].legend(fontsize=8, loc="center left")
    fig.suptitle("Time to lift: trend and linear on the calibrated Defender (shaded: the 0.75 s before the lift)",
                 fontsize=11)
    fig.tight_layout()
    out = pathlib.Path(a.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
