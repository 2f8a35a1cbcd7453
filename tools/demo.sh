#!/usr/bin/env bash
# The demo (README: "Try it"): set up the environment, simulate a dynamic-handling lap,
# start the controller on a bus, replay the lap onto it at real time, watch its
# estimates and warnings live, and end with a scoring summary against the truth.
#
# The bus is python-can's udp_multicast inside a private network namespace (unshare -n:
# no frame can leave the machine); without the rights for that, the in-process virtual
# bus.  About 2.5 minutes after installation.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/rt ] || ! .venv/bin/python -c "import can, cantools, msgpack" 2>/dev/null; then
    echo "setting up .venv (first run only) ..."
    mkdir -p out
    python3 -m venv .venv
    if ! { .venv/bin/python -m pip install -q --upgrade pip && .venv/bin/python -m pip install -q -e '.[test]'; } \
            > out/demo-install.log 2>&1; then
        cat out/demo-install.log >&2
        echo "installation failed (log above, and in out/demo-install.log)" >&2
        exit 1
    fi
fi
export OPENBLAS_NUM_THREADS=1
out="${1:-out/demo}"
if unshare -n true 2>/dev/null; then
    exec unshare -n sh -c "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && \
        exec .venv/bin/python -m tools.demo.demo --out '$out' --bus udp_multicast"
else
    exec .venv/bin/python -m tools.demo.demo --out "$out" --bus virtual
fi
