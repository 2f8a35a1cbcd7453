#!/usr/bin/env bash
# The demo (README: "Try it"): set up the environment, simulate a dynamic-handling lap,
# start the controller on a bus, replay the lap onto it at real time, watch its
# estimates and warnings live, and end with a scoring summary against the truth.
#
# The bus is python-can's udp_multicast inside a private network namespace (unshare -n:
# no frame can leave the machine); without the rights for that, the in-process virtual
# bus.  About 2.5 minutes after installation.
#
#   bash tools/demo.sh [OUT_DIR] [demo options: --duration S, --log LOG, --config TOML]
#   RT_VENV=DIR bash tools/demo.sh     # use (and set up) another virtual environment
#
# The environment is (re)installed whenever it was not set up by this script for the
# current pyproject.toml (a stamp in the venv): a venv left by another command that lacks
# a dependency of the demo is never trusted.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${RT_VENV:-.venv}"
stamp="$VENV/.rt-demo-$(sha256sum pyproject.toml setup.py | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
    echo "setting up $VENV for the demo (pip install -e '.[offline]') ..."
    mkdir -p out
    [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
    if ! { "$VENV/bin/python" -m pip install -q --upgrade pip && "$VENV/bin/python" -m pip install -q -e '.[offline]'; } \
            > out/demo-install.log 2>&1; then
        cat out/demo-install.log >&2
        echo "installation failed (log above, and in out/demo-install.log)" >&2
        exit 1
    fi
    rm -f "$VENV"/.rt-demo-*
    touch "$stamp"
fi
export OPENBLAS_NUM_THREADS=1
out="out/demo"
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then out="$1"; shift; fi
PY="$(cd "$VENV/bin" && pwd)/python"
if unshare -n true 2>/dev/null; then
    exec unshare -n sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && \
        exec "$0" -m rt.tools.demo.demo --bus udp_multicast --out "$@"' "$PY" "$out" "$@"
else
    exec "$PY" -m rt.tools.demo.demo --out "$out" --bus virtual "$@"
fi
