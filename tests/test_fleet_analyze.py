"""``rt fleet analyze`` (issue 16): rt analyze over a fleet's drives as Dask tasks.

Given 50 simulated drives of five vehicles (three kinds) over five days, each day loaded
differently, a ``dask scheduler`` and two ``dask worker`` processes started separately on
loopback, ``rt fleet analyze --scheduler`` must give every drive's summary exactly as
``rt analyze LOG --summary-json`` gives it one by one (wall-clock fields aside), use both
workers, and write a table that pandas and DuckDB read with a row per drive.  A drive
that cannot be read is a row saying why, never a crash or a missing row.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="rt fleet analyze needs dask.distributed: pip install 'rt[fleet]'")

from rt.cli import main as rt_main                                        # noqa: E402
from rt.tools.fleet.analysis import WALL_FIELDS                           # noqa: E402
from rt.tools.fleet.simfleet import plan, simulate_one                    # noqa: E402
from rt.tools.ports import free_tcp_port                                  # noqa: E402

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    from concurrent.futures import ProcessPoolExecutor

    out = tmp_path_factory.mktemp("fleet")
    drives = plan(vehicles=5, days=5, per_day=2, duration_s=8.0, seed=16)
    assert len(drives) == 50
    with ProcessPoolExecutor(2) as ex:
        list(ex.map(simulate_one, [str(out)] * len(drives), drives))
    return out


def _strip(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL_FIELDS}


def test_a_scheduler_and_two_workers_give_what_rt_analyze_gives_one_by_one(fleet, tmp_path):
    port = free_tcp_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--nworkers", "1",
                                           "--no-dashboard", "--name", f"w{i}"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client
        out = tmp_path / "report"
        with Client(addr, timeout="60s") as c:
            c.wait_for_workers(2, timeout=120)
            pids = c.run(os.getpid)                      # {worker address: its process}
            fa = subprocess.Popen([str(BIN / "rt"), "fleet", "analyze", str(fleet), "--scheduler", addr, "-o",
                                   str(out), "--no-progress"], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
            # a worker lost mid-run (SIGKILL while it holds a drive): its tasks go to the
            # other worker (and to the one its nanny starts again); no drive is lost
            t_end = time.monotonic() + 120
            victim = None

            def finished(dask_scheduler) -> int:        # runs on the scheduler (pickled by value)
                return sum(ts.state == "memory" for ts in dask_scheduler.tasks.values())

            while victim is None and time.monotonic() < t_end and fa.poll() is None:
                done = c.run_on_scheduler(finished)
                busy = [w for w, keys in c.processing().items() if keys]
                victim = busy[0] if done >= 10 and busy else None
                time.sleep(0.05)
            assert victim is not None and fa.poll() is None, "the fleet run ended before a worker could be killed"
            os.kill(pids[victim], signal.SIGKILL)
            f_out, f_err = fa.communicate(timeout=900)
        assert fa.returncode == 0, f_err[-3000:]
        assert "50 drive(s) on 2 worker(s)" in f_err
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    results = [json.loads(ln) for ln in (out / "summaries.jsonl").read_text().splitlines()]
    assert len(results) == 50 and all(x["status"] == "ok" for x in results)
    done_by = {x["worker"] for x in results}
    assert victim in done_by and len(done_by) >= 2, "both workers should have analysed drives"
    # one by one, through rt analyze's own command line
    for x in results:
        js = tmp_path / "one.json"
        assert rt_main(["analyze", x["path"], "--summary-json", str(js), "--no-plots", "--no-progress",
                        "-o", str(tmp_path / "one")]) == 0
        assert _strip(x["summary"]) == _strip(json.loads(js.read_text())), x["path"]
    import duckdb
    import pandas as pd
    df = pd.read_parquet(out / "drives.parquet")
    assert len(df) == 50 and df["vehicle_id"].nunique() == 5 and df["drive_type"].nunique() >= 5
    assert sorted(df["path"]) == sorted(x["path"] for x in results)
    mass = {x["path"]: x["summary"]["estimates"]["sprung_mass_kg"] for x in results}
    assert all(df["sprung_mass_kg"][i] == mass[df["path"][i]] for i in df.index)
    n = duckdb.sql(f"SELECT count(*), count(DISTINCT vehicle_id) FROM read_parquet('{out / 'drives.parquet'}')"
                   ).fetchall()[0]
    assert n == (50, 5)
    # the payload changes day to day: the fleet table shows each vehicle's truth moving with it
    assert (df.groupby("vehicle_id")["true_sprung_mass_kg"].nunique() > 1).any()
    for f in ("fig_mass_cg.png", "fig_warning_rates.png", "fig_calibration_residuals.png"):
        assert (out / f).stat().st_size > 10_000


def test_a_drive_that_cannot_be_read_is_a_row_that_says_why(fleet, tmp_path):
    logs = sorted(fleet.rglob("*.csv.gz"))[:2]
    bad = tmp_path / "vehicle=broken" / "cut.csv.gz"
    bad.parent.mkdir()
    bad.write_bytes(logs[0].read_bytes()[:5000])                 # a gzip stream cut short
    out = tmp_path / "report"
    r = subprocess.run([str(BIN / "rt"), "fleet", "analyze", *map(str, logs), str(bad), "--workers", "1",
                        "-o", str(out), "--no-progress", "--no-plots"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr[-2000:]
    import pandas as pd
    df = pd.read_parquet(out / "drives.parquet").set_index("drive")
    assert len(df) == 3
    assert df.loc["cut.csv.gz", "status"] == "error" and df.loc["cut.csv.gz", "error"]
    assert df.loc["cut.csv.gz", "vehicle_id"] == "broken"             # from its vehicle= folder
    assert (df.drop(index="cut.csv.gz")["status"] == "ok").all()
    assert "ERROR: " in r.stderr and "cut.csv.gz" in r.stderr


@pytest.mark.parametrize("args, says", [
    (["/nonexistent/*.csv.gz"], "no drive log"),
    (["{fleet}", "--max-error", "0"], "--max-error"),
    (["{fleet}", "--workers", "0"], "--workers"),
    (["{fleet}", "--config", "/nonexistent.toml"], "nonexistent.toml"),
])
def test_usage_errors_are_one_line_and_exit_2(fleet, args, says, capsys):
    rc = rt_main(["fleet", "analyze", *[a.format(fleet=fleet) for a in args]])
    err = capsys.readouterr().err
    assert rc == 2 and says in err and "Traceback" not in err and len(err.strip().splitlines()) == 1



def test_a_calibration_is_validated_on_each_drive_as_rt_calibrate_validates_it(tmp_path, capsys):
    """--calibration VEHICLE=TOML: that vehicle's drives are analysed with the calibration (as
    rt analyze --config) and rt calibrate's own validation runs on each, with its numbers
    and its refusal rules; a drive too short to validate on keeps its analysis."""
    import re

    import pandas as pd
    data = Path(__file__).parent / "data"
    cal = tmp_path / "cal.toml"
    assert rt_main(["calibrate", str(data / "lap_30s.csv.gz"), "--validate", str(data / "urban_20s_200hz.csv.gz"),
                    "-o", str(cal), "--force"]) == 0
    text = capsys.readouterr().out
    table = text[text.index("validation: urban_20s_200hz.csv.gz"):]
    printed = {m[0]: float(m[1]) for m in re.findall(r"^  (fl|fr|rl|rr) +\d+ +\d+ +([\d.]+)$", table, re.M)[:4]}
    assert len(printed) == 4
    logs = [str(data / "urban_20s_200hz.csv.gz"), str(data / "fishhook.csv.gz")]
    for max_error, refused in ((3.0, False), (1.0, True)):
        out = tmp_path / f"rep{max_error:g}"
        rc = rt_main(["fleet", "analyze", *logs, "--calibration", f"data={cal}", "--workers", "1", "--no-progress",
                      "--no-plots", "--max-error", str(max_error), "-o", str(out)])
        assert rc == 0
        df = pd.read_parquet(out / "drives.parquet").set_index("drive")
        u = df.loc["urban_20s_200hz.csv.gz"]
        assert {c: round(u[f"cal_val_pct_static_{c}"], 2) for c in printed} == printed
        assert bool(u["cal_refused"]) is refused
        if refused:
            worst = max(printed, key=printed.get)
            assert f"{worst} validation RMS {printed[worst]:.2f} % of static > 1 %" in u["cal_reasons"]
        f = df.loc["fishhook.csv.gz"]
        assert f["status"] == "ok" and pd.isna(f["cal_val_pct_static_max"]) and "warm-up" in f["cal_reasons"]
    # the analysis itself ran with the calibration
    js = tmp_path / "one.json"
    assert rt_main(["analyze", logs[0], "--config", str(cal), "--summary-json", str(js), "--no-plots",
                    "--no-progress", "-o", str(tmp_path / "one")]) == 0
    fleet = next(json.loads(ln) for ln in (tmp_path / "rep3" / "summaries.jsonl").read_text().splitlines()
                 if ln and json.loads(ln)["drive"] == "urban_20s_200hz.csv.gz")
    assert _strip(fleet["summary"]) == _strip(json.loads(js.read_text()))
    assert rt_main(["fleet", "analyze", logs[0], "--calibration", str(data / "lap_30s.json")]) == 2
    assert rt_main(["fleet", "analyze", logs[0], "--calibration", str(cal), "--calibration", str(cal)]) == 2
