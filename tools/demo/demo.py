"""The demo: a simulated lap replayed onto a bus through the controller, watched live, then scored.

Three processes on python-can's ``udp_multicast`` bus inside a private network
namespace (``tools/demo.sh`` starts this module under ``unshare -n``): ``rt run`` (the
controller, with the shipped config/defender110.toml), ``rt replay`` (the lap at real
time) and this one, which watches the bus: a live view of the controller's STABILITY,
ESTIMATES_* and NORMAL_FORCES frames, and at the end a scoring summary against the
simulator's truth, beside what ``rt analyze`` finds offline on the same log.

Without a private namespace (no root) it falls back to python-can's in-process
``virtual`` bus with the replay in a thread; the loop's timing is then worse (the GIL),
which the summary shows.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from rt.resources import example_config

LEVELS = {0: "none", 1: "CAUTION", 2: "WARNING", 3: "CRITICAL", 7: "invalid"}


class View:
    """Decodes the controller's outputs off the bus; renders a terminal view."""

    def __init__(self, tty: bool) -> None:
        from rt.drivers.codec import Codec
        from rt.runtime import OUTPUT_PHASE_S

        self._outputs = frozenset(OUTPUT_PHASE_S)      # the controller's output frames
        self.codec = Codec()
        self.tty = tty
        self.n_imu = 0
        self.last: dict[str, dict] = {}
        self.frames = 0
        self.level_t: list[tuple[float, int]] = []
        self.forces: list[tuple[float, list, list]] = []
        self._vals = {mc.frame_id: [0.0] * len(mc.signals) for mc in self.codec.by_id.values()}
        self._printed = 0

    @property
    def t_s(self) -> float:
        return self.n_imu * 0.001

    def feed(self, fid: int, data: bytes) -> None:
        self.frames += 1
        mc = self.codec.by_id.get(fid)
        if mc is None:
            return
        if mc.name == "IMU_MOTION":
            self.n_imu += 1
            return
        if mc.name not in self._outputs:
            return
        v = self._vals[fid]
        mc.decode_into(data, v)
        d = dict(zip(mc.names, v))
        self.last[mc.name] = d
        if mc.name == "STABILITY":
            lv = int(d["ROLLOVER_LEVEL"])
            if not self.level_t or self.level_t[-1][1] != lv:
                self.level_t.append((self.t_s, lv))
        elif mc.name == "NORMAL_FORCES":
            self.forces.append((self.t_s, [d[f"FZ_{c}"] for c in ("FL", "FR", "RL", "RR")],
                                [d[f"FZ_VALID_{c}"] for c in ("FL", "FR", "RL", "RR")]))

    def render(self, total_s: float) -> None:
        m = self.last.get("ESTIMATES_MASS", {})
        g = self.last.get("ESTIMATES_GEOMETRY", {})
        s = self.last.get("STABILITY", {})
        f = self.last.get("NORMAL_FORCES", {})
        st = self.last.get("CONTROLLER_STATUS", {})
        fmt = lambda x, p=3: "  --  " if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{p}f}"  # noqa: E731
        lv = LEVELS.get(int(s.get("ROLLOVER_LEVEL", 7)), "?")
        trac = "".join(c if s.get(f"TRACTION_{c.upper()}") else "." for c in ("fl", "fr", "rl", "rr")) if s else "...."
        lines = [
            f"drive time {self.t_s:6.1f} / {total_s:.0f} s   frames on the bus {self.frames:7d}   "
            f"stale inputs 0x{int(st.get('STALE_INPUTS', 0)):02x}   loop overruns {int(st.get('LOOP_OVERRUNS', 0))}",
            f"  sprung mass {fmt(m.get('SPRUNG_MASS'), 1):>7} kg (σ {fmt(m.get('SPRUNG_MASS_STD'), 0)})   "
            f"CG a {fmt(m.get('CG_A'))} m  l {fmt(m.get('CG_L'))} m   "
            f"{'valid' if m.get('ESTIMATES_VALID') else 'converging'}",
            f"  roll centres fl {fmt(g.get('ROLL_CENTRE_FL'), 2)} fr {fmt(g.get('ROLL_CENTRE_FR'), 2)} "
            f"r {fmt(g.get('ROLL_CENTRE_R'), 2)} m   pitch centres f {fmt(g.get('PITCH_CENTRE_F'), 2)} "
            f"r {fmt(g.get('PITCH_CENTRE_R'), 2)} m",
            f"  normal forces fl {fmt(f.get('FZ_FL'), 0):>6} fr {fmt(f.get('FZ_FR'), 0):>6} "
            f"rl {fmt(f.get('FZ_RL'), 0):>6} rr {fmt(f.get('FZ_RR'), 0):>6} N",
            f"  rollover {lv:<9} LTR {fmt(s.get('LTR'), 2):>5} (front {fmt(s.get('LTR_FRONT'), 2)}, "
            f"rear {fmt(s.get('LTR_REAR'), 2)})  margin {fmt(s.get('MARGIN'), 2)}  "
            f"time to lift {fmt(s.get('TIME_TO_LIFT'), 2)} s  traction {trac}",
        ]
        if self.tty:
            if self._printed:
                sys.stdout.write(f"\x1b[{self._printed}F")
            sys.stdout.write("".join(ln + "\x1b[K\n" for ln in lines))
            self._printed = len(lines)
        else:
            sys.stdout.write(lines[0] + "\n" + "\n".join(lines[1:]) + "\n")
        sys.stdout.flush()


def _score(view: View, log, run_summary: dict | None, analysis, ttl_model: str) -> None:
    from rt.stability.warnings import Level

    truth = log.truth()
    print("\n=== scoring summary (truth from the simulator) ===")
    m = view.last.get("ESTIMATES_MASS", {})
    rows = [("", "controller on the bus", "rt analyze offline", "truth")]
    if analysis is not None:
        est = analysis["estimates"]
    else:
        est = {}
    for key, sig, unit, scale in (("sprung_mass_kg", "SPRUNG_MASS", "kg", 1.0), ("a_m", "CG_A", "m", 1.0),
                                  ("l_m", "CG_L", "m", 1.0)):
        tv = truth.get(key)
        rows.append((f"{key}", f"{m.get(sig, float('nan')):.3f}", f"{est.get(key, float('nan')):.3f}",
                     f"{tv:.3f}" if tv is not None else "-"))
    w = max(len(r[0]) for r in rows)
    for r in rows:
        print(f"  {r[0]:<{w}}  {r[1]:>22}  {r[2]:>18}  {r[3]:>8}")
    if m and truth.get("sprung_mass_kg"):
        print(f"  sprung mass error {100 * (m['SPRUNG_MASS'] / truth['sprung_mass_kg'] - 1):+.2f} %, "
              f"a error {100 * (m['CG_A'] - truth['a_m']):+.1f} cm, l error {100 * (m['CG_L'] - truth['l_m']):+.1f} cm")
    # normal forces on the bus against the wheel-force truth at the same drive time
    tcols = [f"true_tire_fz_{c}_N" for c in ("fl", "fr", "rl", "rr")]
    if view.forces and all(c in log.columns for c in tcols):
        T = np.column_stack([log.columns[c] for c in tcols])
        t_log = log.t_s - log.t_s[0]
        err = [[], [], [], []]
        for t, fz, ok in view.forces:
            k = min(int(np.searchsorted(t_log, t)), len(t_log) - 1)
            for i in range(4):
                if ok[i] and math.isfinite(fz[i]):
                    err[i].append(fz[i] - T[k, i])
        rms = [float(np.sqrt(np.mean(np.square(e)))) if e else float("nan") for e in err]
        print("  normal-force RMS error on the bus (20 Hz frames, 15 Hz filtered): "
              + "  ".join(f"{c} {r:.0f} N" for c, r in zip(("fl", "fr", "rl", "rr"), rms)))
    lifts = [v for v in (truth.get("wheel_lift_s") or {}).values() if v is not None]
    episodes = [(t, lv) for t, lv in view.level_t if lv in (int(Level.WARNING), int(Level.CRITICAL))]
    print(f"  wheel lifts in the drive: {len(lifts)}; warning/critical entries on the bus: {len(episodes)}"
          + (f" (first at {episodes[0][0]:.1f} s)" if episodes else ""))
    if episodes and not lifts:
        print(f"  no wheel lifted, so these are false warnings (time to lift: {ttl_model}); README, "
              "'Time to lift', compares the two models on 60 drives")
    if run_summary:
        s = run_summary
        print(f"  controller loop: {s['ticks']} ticks, compute p50 {s.get('compute_p50_us', 0):.0f} us "
              f"p99 {s.get('compute_p99_us', 0):.0f} us, lateness p99 {s.get('lateness_p99_us', 0):.0f} us, "
              f"overruns {s['overruns']}, CPU {s.get('cpu_percent', 0):.0f} %, frames received "
              f"{s['bus']['rx_frames'] - s.get('own_echo', 0)}, rejected {s['rejected_frames']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--log", help="replay this drive log instead of simulating a lap")
    ap.add_argument("--config", default=str(example_config("defender110")))
    ap.add_argument("--bus", choices=("udp_multicast", "virtual"), default="udp_multicast")
    ap.add_argument("--duration", type=float, help="simulate and replay only the first S seconds of the lap")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    log_path = pathlib.Path(a.log) if a.log else out / "lap.csv.gz"
    if not a.log:
        span = f"its first {a.duration:g} s" if a.duration else "110 s"
        print(f"1/4 simulating a dynamic-handling lap (seed 2, {span} at 1 kHz) ...", flush=True)
        subprocess.run([py, "-m", "rt.cli", "sim", "dynamic-lap", "--seed", "2", "-o", str(log_path)]
                       + (["--duration", str(a.duration)] if a.duration else []), check=True, env=env)
    from rt.logio import read_log

    log = read_log(log_path)
    total = log.duration_s if a.duration is None else min(a.duration, log.duration_s)
    print(f"2/4 starting the controller (rt run, {a.config}) on {a.bus} ...", flush=True)
    import can

    if a.bus == "udp_multicast":
        ctrl = subprocess.Popen([py, "-m", "rt.cli", "run", "--config", a.config, "--interface", "udp_multicast",
                                 "--status-every", "0", "--summary-json", str(out / "run.json")], env=env,
                                stderr=open(out / "run.err", "w"))
        view_bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", receive_own_messages=False)
        time.sleep(2.5)
        if ctrl.poll() is not None:
            print((out / "run.err").read_text(), file=sys.stderr)
            return 1
        print(f"3/4 replaying {log_path.name} at real time (rt replay); live view of the controller's frames:",
              flush=True)
        rep_cmd = [py, "-m", "rt.cli", "replay", str(log_path), "--interface", "udp_multicast", "--no-progress",
                   "--report-json", str(out / "replay.json")] + (["--end", str(a.duration)] if a.duration else [])
        replay = subprocess.Popen(rep_cmd, env=env, stderr=open(out / "replay.err", "w"))
        view = View(sys.stdout.isatty())
        next_draw = time.monotonic()
        try:
            while replay.poll() is None:
                while True:
                    msg = view_bus.recv(0.02)
                    if msg is None:
                        break
                    view.feed(msg.arbitration_id, bytes(msg.data))
                    if time.monotonic() >= next_draw:
                        break
                if time.monotonic() >= next_draw:
                    view.render(total)
                    next_draw += 0.25 if view.tty else 10.0
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                msg = view_bus.recv(0.02)
                if msg is not None:
                    view.feed(msg.arbitration_id, bytes(msg.data))
            view.render(total)
        finally:
            ctrl.terminate()
            ctrl.wait(timeout=30)
            view_bus.shutdown()
        run_summary = json.loads((out / "run.json").read_text()) if (out / "run.json").exists() else None
    else:
        run_summary, view = _in_process(a, log_path, total)
    print("4/4 rt analyze on the same log, offline, for comparison ...", flush=True)
    from rt.config import load_config
    from rt.tools.analysis.analyze import analyze, summary_json

    cfg = load_config(a.config)
    an = summary_json(analyze(log, cfg))
    (out / "summary.json").write_text(json.dumps(an, indent=1, default=float))
    _score(view, log, run_summary, an, f"{an['stability']['ttl_model']}, {an['stability']['ttl_reason']}")
    print(f"\nfiles: {out}/ (lap log, controller and replay reports, rt analyze summary)")
    return 0


def _in_process(a, log_path, total):
    """Fallback without a private network namespace: one process, virtual bus, replay in a thread."""
    import dataclasses
    import threading

    import can

    from rt.config import load_config
    from rt.runtime import Controller
    from rt.tools.replay.cli import load_source
    from rt.tools.replay.player import play

    print("   (no private network namespace: in-process virtual bus, replay in a thread; the GIL "
          "makes the loop's timing worse)", flush=True)
    cfg = load_config(a.config)
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface="virtual", channel="demo"))
    ctrl = Controller(cfg)
    src = load_source(log_path, end_s=a.duration)
    tx = can.Bus(interface="virtual", channel="demo")
    watch = can.Bus(interface="virtual", channel="demo")
    view = View(sys.stdout.isatty())
    th = threading.Thread(target=lambda: play(src.t_s, src.ids, src.payloads, tx), daemon=True)

    def on_second(c):
        while (m := watch.recv(0)) is not None:
            view.feed(m.arbitration_id, bytes(m.data))
        view.render(total)
        if not th.is_alive():
            c.stop()

    th.start()
    ctrl.run(None, on_second)
    summary = ctrl.summary()
    ctrl.close()
    tx.shutdown()
    watch.shutdown()
    return summary, view


if __name__ == "__main__":
    sys.exit(main())
