"""The wheel a gateway gets: built from this tree, installed into an empty venv, run without the tree.

Slow (about a minute: build, then pip pulls the core dependencies, from the pip cache when
warm), and it needs the package index, as the README's install does.
"""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OFFLINE_DISTS = ("pandas", "matplotlib", "tqdm", "msgpack")


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    b = subprocess.run([sys.executable, "-m", "build", "--wheel", "--outdir", str(tmp / "dist"), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert b.returncode == 0, b.stdout[-3000:] + b.stderr[-3000:]
    (whl,) = (tmp / "dist").glob("rt-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = subprocess.run([str(venv / "bin/python"), "-m", "pip", "install", "-q", str(whl)], capture_output=True,
                         text=True, timeout=900)
    assert pip.returncode == 0, pip.stdout[-3000:] + pip.stderr[-3000:]
    work = tmp / "elsewhere"              # not the source tree: nothing can come from it
    work.mkdir()
    return whl, venv, work


def test_wheel_has_only_project_import_names_and_carries_its_files(wheel_venv):
    whl, _, _ = wheel_venv
    names = zipfile.ZipFile(whl).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"rt"}, top
    for f in ("rt/dbc/rt.dbc", "rt/dbc/README.md", "rt/examples/defender110.toml", "rt/deploy/rt.service",
              "rt/deploy/80-rt-can.network", "rt/deploy/sysctl-rt.conf", "rt/tools/replay/cli.py"):
        assert f in names, f
    assert any(n.startswith("rt/_kernel.") and n.endswith(".so") for n in names), "compiled step not in the wheel"


def test_core_install_pulls_none_of_the_offline_dependencies(wheel_venv):
    _, venv, _ = wheel_venv
    r = subprocess.run([str(venv / "bin/python"), "-m", "pip", "list", "--format", "json"], capture_output=True,
                       text=True, check=True)
    dists = {d["name"].lower() for d in json.loads(r.stdout)}
    assert not [d for d in OFFLINE_DISTS if d in dists], dists
    assert {"numpy", "scipy", "python-can", "cantools", "eclipse-zenoh", "cysystemd"} <= dists


def test_installed_rt_run_uses_the_packaged_dbc_and_config(wheel_venv):
    _, venv, work = wheel_venv
    py = str(venv / "bin/python")
    cfg = subprocess.run([py, "-c", "from rt.resources import example_config; print(example_config('defender110'))"],
                         capture_output=True, text=True, cwd=work, check=True).stdout.strip()
    assert "site-packages/rt/examples" in cfg
    r = subprocess.run([str(venv / "bin/rt"), "run", "--config", cfg, "--interface", "virtual", "--channel", "w",
                        "--no-diag", "--duration", "1.5", "--summary-json", "s.json"], capture_output=True, text=True,
                       cwd=work, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "site-packages/rt/dbc/rt.dbc" in r.stderr
    s = json.loads((work / "s.json").read_text())
    assert s["ticks"] > 1000 and s["pipeline_backend"] == "compiled"
    # the shipped config has diagnostics on: zenoh is part of the core install
    r = subprocess.run([str(venv / "bin/rt"), "run", "--config", cfg, "--interface", "virtual", "--channel", "w",
                        "--diag-listen", "tcp/127.0.0.1:0", "--duration", "1.5"], capture_output=True, text=True,
                       cwd=work, timeout=120)
    assert r.returncode == 0 and "diagnostics" in r.stderr.lower(), r.stderr[-3000:]


def test_installed_gateway_commands_import_nothing_offline(wheel_venv):
    _, venv, work = wheel_venv
    r = subprocess.run([str(venv / "bin/python"), "-X", "importtime", "-m", "rt", "run", "--help"],
                       capture_output=True, text=True, cwd=work)
    assert r.returncode == 0
    mods = {ln.rsplit("|", 1)[1].strip() for ln in r.stderr.splitlines() if ln.startswith("import time:")}
    assert "rt.run" in mods
    assert not [m for m in mods if m.split(".")[0] in OFFLINE_DISTS or m.startswith(("rt.tools", "scipy.stats"))]
    for args in (["doctor", "--interface", "virtual"], ["service", "install", "--root", "stage", "--dry-run"]):
        d = subprocess.run([str(venv / "bin/rt"), *args], capture_output=True, text=True, cwd=work)
        assert d.returncode == 0, (args, d.stdout, d.stderr)


def test_installed_offline_command_names_the_extra(wheel_venv):
    _, venv, work = wheel_venv
    r = subprocess.run([str(venv / "bin/rt"), "sim", "dynamic-lap", "-o", "x.csv.gz", "--duration", "1"],
                       capture_output=True, text=True, cwd=work)
    assert r.returncode == 2 and "pip install 'rt[offline]'" in r.stderr and "Traceback" not in r.stderr, r.stderr
