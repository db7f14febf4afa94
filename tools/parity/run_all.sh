#!/usr/bin/env bash
# Every number of docs/parity.md, from a fresh machine: run_all.sh [WORK_DIR [DEVKIT_GIT_DIR]]
#
# 1. the devkit and its venv in WORK_DIR (setup_devkit.sh), 2. nuTruck's venv (make venv),
# 3. every parity run, the devkit check, the test data and the tables (run_all.py; about 25 minutes on 2 cores).
# The project's own tests never need any of this (tests/test_parity.py pins the devkit's numbers).
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
WORK=${1:-$ROOT/../parity-work}
GIT_DIR=${2:-}
mkdir -p "$WORK"
WORK=$(cd "$WORK" && pwd)
bash "$HERE/setup_devkit.sh" "$WORK" $GIT_DIR
make -C "$ROOT" venv
"$ROOT/.venv/bin/python" "$HERE/run_all.py" --devkit-python "$WORK/venv/bin/python" --out "$WORK/runs" "${@:3}"
