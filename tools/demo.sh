#!/usr/bin/env bash
# The demo: set up the environment, simulate a dynamic-handling lap with ground truth,
# calibrate the normal-force mapping on a second lap, run the controller's pipeline over
# the first lap and show estimates, normal forces, warnings and scores.
#
# (The CAN runtime and replay onto a virtual bus arrive with the CAN and replay issues;
#  until then the controller's pipeline runs offline, exactly as it will run in the loop.)
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/rt ]; then
    python3 -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e '.[test]'
fi
export OPENBLAS_NUM_THREADS=1
out=${1:-out/demo}
mkdir -p "$out"
.venv/bin/rt sim dynamic-lap --seed 2 -o "$out/calibration_lap.csv.gz"
.venv/bin/rt calibrate "$out/calibration_lap.csv.gz" -o "$out/vehicle.toml"
.venv/bin/rt sim dynamic-lap --seed 1 -o "$out/lap.csv.gz"
.venv/bin/rt analyze "$out/lap.csv.gz" --config "$out/vehicle.toml" --compare rls \
    --summary-json "$out/summary.json" -o "$out/lap_analysis"
echo
echo "figures and estimates: $out/lap_analysis/   summary: $out/summary.json"
