"""``rt fleet``: many vehicles' diagnostics at once (issue 16).

    rt fleet router [--listen tcp/0.0.0.0:7447] [--connect tcp/cloud:7447] [--users FILE --readers eng,rec]
    rt fleet watch [--connect tcp/router:7447] [--json] [--silent-s 3] [--interval 1]
    rt fleet record DATASET [--connect ...] [--batch-s 2] [--batch-rows 5000]
    rt fleet analyze LOGS_OR_GLOB ... [--scheduler tcp://host:8786 | --workers 2] [-o fleet_report]

``record`` writes every vehicle's streams to a Parquet dataset partitioned by vehicle and
day, in bounded batches (``tools/fleet/store.py``: layout, schema, what a crash loses).
``watch`` subscribes to every vehicle's streams (``rt/*/estimates``, ``stability``,
``health``) and liveliness tokens (``rt/*/alive``) through a router or a peer, and shows
one row per vehicle seen: mass, ``a``, ``l``, rollover level, stale inputs, estimator
resets, the NIS health, diagnostics drops and the age of its last sample.  A vehicle that
goes silent (token gone, or no sample for ``--silent-s``) is marked, not dropped (rules:
``tools/fleet/view.py``).  ``--json``: one JSON object per refresh, ``{"t_s": ..,
"vehicles": [rows]}``, for scripts.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s = p.add_subparsers(dest="fleet_command", metavar="{router,watch,record,analyze}")
    from rt.kernel import BACKENDS
    from rt.stability.mapping import VALIDATION_MAX_ERROR_PCT

    from ..diag.cli import auth_args

    ro = s.add_parser("router", help="Zenoh's router for the fleet: chaining, user/password, access control")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="repeatable; default tcp/127.0.0.1:7447 (give tcp/0.0.0.0:7447 for a depot's network)")
    ro.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="an upstream router (vehicle -> depot -> cloud), repeatable")
    ro.add_argument("--users", metavar="FILE", help="Zenoh's user:password dictionary: turns on access control "
                    "(vehicles publish only under their own prefix, readers only read)")
    ro.add_argument("--readers", default="", help="comma-separated users that may only read (engineers, recorders)")
    ro.add_argument("--relays", default="", help="comma-separated users that may publish for any vehicle "
                    "(downstream routers)")
    ro.add_argument("--uplinks", default="", help="comma-separated Zenoh IDs of upstream routers that may read "
                    "through this one (each started with --id)")
    ro.add_argument("--id", default="", help="this router's Zenoh ID (hex), fixed so that downstream routers can "
                    "name it in --uplinks")
    ro.add_argument("--prefix", default="rt")
    auth_args(ro)
    ro.add_argument("--print-config", action="store_true", help="print the Zenoh configuration (JSON, for "
                    "zenohd -c) and exit")
    ro.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C/SIGTERM)")
    ro.set_defaults(func=_router)
    w = s.add_parser("watch", help="a live table of every vehicle seen (or --json snapshots)")
    w.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="a router's (or a controller's) endpoint, repeatable; default tcp/127.0.0.1:7447")
    w.add_argument("--prefix", default="rt")
    w.add_argument("--open-timeout-ms", type=float, default=500.0)
    auth_args(w)
    w.add_argument("--json", action="store_true", help="one JSON snapshot of the table per refresh on stdout")
    w.add_argument("--interval", type=float, default=1.0, help="seconds between refreshes")
    w.add_argument("--silent-s", type=float, default=3.0,
                   help="a vehicle with no sample for this long is marked silent")
    w.add_argument("--count", type=int, help="stop after this many refreshes")
    w.add_argument("--duration", type=float, help="stop after this many seconds")
    w.set_defaults(func=_watch)
    r = s.add_parser("record", help="every vehicle's streams into a Parquet dataset (vehicle= / date= partitions)")
    r.add_argument("dataset", help="the dataset's folder (created; a restart continues it)")
    r.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="a router's (or a controller's) endpoint, repeatable; default tcp/127.0.0.1:7447")
    r.add_argument("--prefix", default="rt")
    r.add_argument("--open-timeout-ms", type=float, default=500.0)
    auth_args(r)
    r.add_argument("--stream", action="append", choices=("estimates", "normal_forces", "stability", "timing", "health"),
                   help="record only these streams (repeatable; default all)")
    r.add_argument("--batch-rows", type=int, default=5000, help="rows per file, at most")
    r.add_argument("--batch-s", type=float, default=2.0,
                   help="a buffer is written at this age: what a crash can lose, at most")
    r.add_argument("--count", type=int, help="stop after this many samples")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.set_defaults(func=_record)
    an = s.add_parser("analyze", help="rt analyze over many drive logs as Dask tasks, with a fleet report",
                      description=_ANALYZE_DOC, formatter_class=argparse.RawDescriptionHelpFormatter)
    an.add_argument("logs", nargs="+", metavar="LOGS_OR_GLOB",
                    help="drive logs, folders (every .csv/.csv.gz below) or glob patterns ('fleet/**/*.csv.gz')")
    an.add_argument("--scheduler", metavar="ADDRESS", help="a dask.distributed scheduler (tcp://host:8786); its "
                    "workers must see the logs at the same paths. Default: a LocalCluster on this machine")
    an.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="LocalCluster worker processes, one thread each (default: the cores, %(default)s)")
    an.add_argument("--config", help="controller TOML for every drive (a calibration from rt calibrate: its "
                    "residuals are checked); default: each log's sidecar vehicle, as rt analyze")
    an.add_argument("--calibration", action="append", default=[], metavar="[VEHICLE=]TOML",
                    help="a calibration from rt calibrate for one vehicle's drives (VEHICLE=TOML) or for all "
                         "(TOML); those drives are analysed with it and rt calibrate's validation runs on each "
                         "(repeatable)")
    an.add_argument("--backend", choices=BACKENDS, default=None, help="Pipeline backend, as rt analyze")
    an.add_argument("--retries", type=int, default=2, help="times Dask retries a task that raised for a reason "
                    "outside the drive (memory, the worker's environment); a task lost with its worker is run "
                    "again anyway; default 2")
    an.add_argument("--max-error", type=float, default=VALIDATION_MAX_ERROR_PCT, metavar="PCT",
                    help="largest normal-force RMS, %% of static, before a drive's residual is flagged (default "
                         "%(default)g, rt calibrate's)")
    an.add_argument("-o", "--out-dir", default="fleet_report", help="report folder (default %(default)s)")
    an.add_argument("--no-plots", action="store_true", help="no figures")
    an.add_argument("--no-progress", action="store_true", help="no progress bar")
    an.set_defaults(func=_analyze)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


_ANALYZE_DOC = """Run rt analyze on every drive log as a Dask task and write a fleet report.

The per-drive work is rt analyze's own code; a drive's summary equals rt analyze LOG
--summary-json's but for wall-clock fields.  Dask: a LocalCluster of --workers processes
here, or any dask.distributed scheduler given by --scheduler (start one with
'dask scheduler' and workers with 'dask worker ADDRESS --nthreads 1').

Report (in --out-dir): drives.parquet and drives.csv (one row per drive: vehicle, start,
drive type, estimates and errors, warning entries and lead times, NIS health, normal-force
residuals as %% of static), summaries.jsonl (each drive's whole summary), fig_mass_cg.png,
fig_warning_rates.png, fig_calibration_residuals.png.  Vehicle and start time come from
the sidecar's vehicle_id and start_time, else a vehicle=<id> folder (or the log's folder)
and the file's time.  Exit 0 when every drive was analysed, 1 when any was not (its row
says why; nothing is dropped), 2 on a usage error.""".replace("%%", "%")


def _analyze(a) -> int:
    import importlib.util
    import tomllib
    from pathlib import Path

    what = "rt fleet analyze"
    missing = [m for m in ("dask", "distributed", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"{what}: needs {', '.join(missing)}: pip install 'rt[fleet]'", file=sys.stderr)
        return 2
    from .analysis import client_for, expand, run, write_report

    try:
        if a.workers < 1 or a.retries < 0:
            raise ValueError("--workers must be >= 1 and --retries >= 0")
        if not 0 < a.max_error <= 100:
            raise ValueError(f"--max-error {a.max_error:g}: a share of the static load in (0, 100] %")
        from rt.config import load_config
        if a.config:
            load_config(a.config)                 # a bad TOML is one error, not one per drive
        cals: dict[str, str] = {}
        for item in a.calibration:
            vid, _, toml = item.rpartition("=") if "=" in item else ("*", "", item)
            vid = vid or "*"
            if vid in cals:
                raise ValueError(f"--calibration {item}: {'all drives' if vid == '*' else vid} has one already")
            load_config(toml)
            if "calibration" not in tomllib.loads(Path(toml).read_text()):
                raise ValueError(f"--calibration {toml}: has no [calibration] (write one with rt calibrate)")
            cals[vid] = str(Path(toml).resolve())
        paths = expand(a.logs)
    except Exception as e:                        # noqa: BLE001 - ConfigError, ValueError: one line
        print(f"{what}: {e}", file=sys.stderr)
        return 2
    backend = None if a.backend in (None, "auto") else a.backend
    t0 = time.perf_counter()
    try:
        client, cluster = client_for(a.scheduler, a.workers)
    except (OSError, TimeoutError) as e:
        print(f"{what}: cannot reach the scheduler {a.scheduler}: {e}", file=sys.stderr)
        return 2
    try:
        nw = len(client.scheduler_info().get("workers", {}))
        print(f"{what}: {len(paths)} drive(s) on {nw} worker(s) "
              f"({'scheduler ' + a.scheduler if a.scheduler else 'LocalCluster'})", file=sys.stderr, flush=True)
        results = run(paths, client, a.config and str(Path(a.config).resolve()), backend, a.retries,
                      progress=not a.no_progress, calibrations=cals or None, max_error_pct=a.max_error)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    wall = time.perf_counter() - t0
    out = Path(a.out_dir)
    files = write_report(results, out, a.max_error, plots=not a.no_plots)
    _print_fleet(results, a.max_error)
    print(f"\n{len(results)} drive(s) in {wall:.1f} s")
    for f in files:
        print(f"wrote {f}")
    return 0 if all(r["status"] == "ok" for r in results) else 1


def _print_fleet(results, max_error: float) -> None:
    import statistics

    bad = [r for r in results if r["status"] != "ok"]
    per: dict[str, list] = {}
    for r in results:
        if r["status"] == "ok":
            per.setdefault(r["vehicle_id"], []).append(r)
    print(f"{'vehicle':16s} {'drives':>6s} {'mass kg (median)':>17s} {'mass err % (max |.|)':>21s} "
          f"{'warn+crit':>9s} {'false':>5s} {'residual % (max)':>16s}")
    for v in sorted(per):
        rs = per[v]
        m = [r["summary"]["estimates"]["sprung_mass_kg"] for r in rs]
        me = [abs(r["summary"]["sprung_mass_err_pct"]) for r in rs if r["summary"].get("sprung_mass_err_pct") is not None]
        wc = sum((r["summary"]["warnings"]["counts"].get("warning", 0) + r["summary"]["warnings"]["counts"].get("critical", 0))
                 for r in rs)
        fw = sum(r["summary"]["warnings"].get("false_warnings", 0) for r in rs)
        res = [max(r["nf_rms_pct_static"].values()) for r in rs if r.get("nf_rms_pct_static")]
        rtxt = "--" if not res else f"{max(res):.2f}{' > ' + format(max_error, 'g') if max(res) > max_error else ''}"
        print(f"{v[:16]:16s} {len(rs):6d} {statistics.median(m):17.1f} {(max(me) if me else float('nan')):21.2f} "
              f"{wc:9d} {fw:5d} {rtxt:>16s}")
    cal = [r for r in results if r.get("calibration")]
    if cal:
        refused = [r for r in cal if r["calibration"]["refused"]]
        held = sum(1 for r in cal if r["calibration"]["rms_pct_static"] and not r["calibration"]["refused"])
        print(f"calibration validation (rt calibrate's rules, --max-error {max_error:g} %): {held} of {len(cal)} "
              f"drive(s) hold it, {len(refused)} refuse it, {len(cal) - held - len(refused)} could not validate it")
        for r in refused:
            print(f"  {r['vehicle_id']}: " + "; ".join(r["calibration"]["refused"]))
    for r in bad:
        print(f"{r['status'].upper()}: {r['path']}: {r['error']}", file=sys.stderr)


def _router(a) -> int:
    import signal

    from ..diag.cli import _password
    from .router import open_router, router_config

    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]           # noqa: E731
    try:
        if (a.readers or a.relays) and not a.users:
            raise ValueError("--readers/--relays need --users FILE")
        cfg = router_config(a.listen or ["tcp/127.0.0.1:7447"], a.connect, a.users, split(a.readers),
                            split(a.relays), a.prefix, a.user or "", _password(a) if a.user else "", a.id,
                            split(a.uplinks))
    except (OSError, ValueError) as e:
        print(f"rt fleet router: {e}", file=sys.stderr)
        return 2
    if a.print_config:
        try:
            print(json.dumps(cfg, indent=1))
        except BrokenPipeError:                   # piped into head
            pass
        return 0
    try:
        session = open_router(cfg)
    except Exception as e:                        # noqa: BLE001 - zenoh's errors are one exception type
        print(f"rt fleet router: cannot start: {str(e).split(' at /')[0]}", file=sys.stderr)
        return 2
    acl = cfg.get("access_control")
    who = (f"access control on: {len(acl['subjects'])} users ({len(split(a.readers))} readers, "
           f"{len(split(a.relays))} relays)" if acl else "no access control")
    print(f"rt fleet router: listening on {', '.join(cfg['listen']['endpoints'])}"
          f"{' -> ' + ', '.join(a.connect) if a.connect else ''}; {who}", file=sys.stderr, flush=True)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    t_end = time.monotonic() + a.duration if a.duration else math.inf
    try:
        while not stop and time.monotonic() < t_end:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def _listen(a, streams, on_sample, on_token, on_tick, what: str) -> int:
    """Subscribe to ``rt/*/<stream>`` and the liveliness tokens; call ``on_sample(vehicle, decoded)``,
    ``on_token(vehicle, alive)`` and ``on_tick(now)`` (every pass) until the duration or count is
    reached or Ctrl-C/SIGTERM.  Returns 0, or 2 when Zenoh cannot be opened."""
    import signal

    import zenoh

    from rt.diag_schema import decode

    from ..diag.cli import _session

    if not a.connect:
        a.connect = ["tcp/127.0.0.1:7447"]
    try:
        session = _session(a, mode="client")       # a router (or a peer): a refused login fails at once
    except ValueError as e:
        print(f"rt fleet {what}: {e}", file=sys.stderr)
        return 2
    except Exception as e:                        # noqa: BLE001 - zenoh's errors are one exception type
        print(f"rt fleet {what}: cannot open zenoh to {a.connect}: {str(e).split(' at /')[0]}", file=sys.stderr)
        return 2
    subs = [session.declare_subscriber(f"{a.prefix}/*/{k}", zenoh.handlers.FifoChannel(16384)) for k in streams]
    alive = session.liveliness().declare_subscriber(f"{a.prefix}/*/alive", history=True,
                                                    handler=zenoh.handlers.FifoChannel(1024))
    print(f"rt fleet {what}: listening on {a.prefix}/*/{{{','.join(streams)},alive}} via {', '.join(a.connect)}",
          file=sys.stderr, flush=True)
    stop = []
    old = signal.signal(signal.SIGTERM, lambda *_: stop.append(1))       # systemd's stop: flush, then exit
    t_end = time.monotonic() + a.duration if a.duration else math.inf
    bad = 0
    try:
        while not stop and time.monotonic() < t_end:
            got = False
            for sub in subs:
                while (smp := sub.try_recv()) is not None:
                    got = True
                    key = str(smp.key_expr)
                    try:
                        d = decode(smp.payload.to_bytes())
                    except ValueError as e:
                        bad += 1
                        if bad <= 3:
                            print(f"rt fleet {what}: {key}: {e}", file=sys.stderr)
                        continue
                    on_sample(key.split("/")[-2], d)
            while (tok := alive.try_recv()) is not None:
                got = True
                on_token(str(tok.key_expr).split("/")[-2], tok.kind == zenoh.SampleKind.PUT)
            if on_tick(time.monotonic()):
                break
            if not got:
                time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        for sub in subs:
            sub.undeclare()
        alive.undeclare()
        session.close()
    if bad:
        print(f"rt fleet {what}: {bad} sample(s) not decodable", file=sys.stderr)
    return 0


def _watch(a) -> int:
    from ..diag.cli import _clean
    from .view import FleetView

    if not (a.interval > 0 and math.isfinite(a.interval)):
        print(f"rt fleet watch: --interval {a.interval}: seconds > 0", file=sys.stderr)
        return 2
    try:
        view = FleetView(a.silent_s)
    except ValueError as e:
        print(f"rt fleet watch: --silent-s: {e}", file=sys.stderr)
        return 2
    tty = sys.stdout.isatty() and not a.json
    t0 = time.monotonic()
    st = {"next": t0 + a.interval, "shown": 0, "lines": 0}

    def tick(now: float) -> bool:
        if now < st["next"]:
            return False
        st["next"] += a.interval
        rows = view.rows(now)
        st["shown"] += 1
        try:
            if a.json:
                sys.stdout.write(json.dumps({"t_s": round(now - t0, 3), "vehicles": [_clean(r) for r in rows]}) + "\n")
            else:
                text = _table(rows)
                if tty and st["lines"]:
                    sys.stdout.write(f"\x1b[{st['lines']}F")
                sys.stdout.write("".join(ln + ("\x1b[K" if tty else "") + "\n" for ln in text))
                st["lines"] = len(text)
            sys.stdout.flush()
        except BrokenPipeError:
            return True
        return a.count is not None and st["shown"] >= a.count

    rc = _listen(a, ("estimates", "stability", "health"),
                 lambda v, d: view.sample(v, d["kind"], d, time.monotonic()),
                 lambda v, alive: view.token(v, alive, time.monotonic()), tick, "watch")
    if rc:
        return rc
    return 0 if view.vehicles else 1


def _record(a) -> int:
    import importlib.util

    from .store import STREAMS, Recorder

    if importlib.util.find_spec("pyarrow") is None:
        print("rt fleet record: writing Parquet needs pyarrow: pip install 'rt[fleet]' (or pip install pyarrow)",
              file=sys.stderr)
        return 2
    try:
        rec = Recorder(a.dataset, a.batch_rows, a.batch_s)
    except ValueError as e:
        print(f"rt fleet record: {e}", file=sys.stderr)
        return 2
    streams = tuple(a.stream) if a.stream else STREAMS
    st = {"next": time.monotonic() + 5.0, "vehicles": set()}

    def sample(v, d) -> None:
        st["vehicles"].add(v)
        rec.add(v, d, time.time())

    def tick(now: float) -> bool:
        rec.tick(now)
        if now >= st["next"]:
            st["next"] += 5.0
            print(f"rt fleet record: {len(st['vehicles'])} vehicle(s), {rec.rows_received} samples received, "
                  f"{rec.rows_written} written in {rec.files_written} file(s)", file=sys.stderr, flush=True)
        return a.count is not None and rec.rows_received >= a.count

    try:
        rc = _listen(a, streams, sample, lambda v, alive: None, tick, "record")
    finally:
        rec.close()
    print(f"rt fleet record: {len(st['vehicles'])} vehicle(s), {rec.rows_written} samples written to {a.dataset} "
          f"in {rec.files_written} file(s)", file=sys.stderr)
    if rc:
        return rc
    return 0 if rec.rows_written else 1


def _table(rows: list[dict]) -> list[str]:
    f = lambda v, p: "--" if v is None else f"{v:.{p}f}"                       # noqa: E731
    out = [f"{'vehicle':16s} {'state':6s} {'age s':>6s} {'mass kg':>8s} {'a m':>6s} {'l m':>6s} {'level':8s} "
           f"{'LTR':>5s} {'stale':>5s} {'resets':>6s} {'NIS %':>6s} {'model':8s} {'drops':>5s}"]
    for r in rows:
        nis = None if r["nis_gated_frac"] is None else 100.0 * r["nis_gated_frac"]
        model = "--" if r["model_inadequate"] is None else ("INADEQ." if r["model_inadequate"] else "ok")
        stale = "--" if r["stale_mask"] is None else f"0x{r['stale_mask']:02x}"
        out.append(f"{r['vehicle'][:16]:16s} {r['state'].upper() if r['state'] == 'silent' else r['state']:6s} "
                   f"{f(r['age_s'], 1):>6s} {f(r['sprung_mass_kg'], 0):>8s} {f(r['a_m'], 3):>6s} "
                   f"{f(r['l_m'], 3):>6s} {(r['level'] or '--'):8s} {f(r['ltr'], 2):>5s} {stale:>5s} "
                   f"{str(r['estimator_resets'] if r['estimator_resets'] is not None else '--'):>6s} "
                   f"{f(nis, 1):>6s} {model:8s} {str(r['diag_put_errors'] if r['diag_put_errors'] is not None else '--'):>5s}")
    return out
