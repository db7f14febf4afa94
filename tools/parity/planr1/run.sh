#!/usr/bin/env bash
# Plan-R1 parity: the original class and nuTruck's network on the same inputs (tools/parity/planr1/README.md).
#   tools/parity/planr1/run.sh WORK ORIGINAL_TREE ORIGINAL_VENV_PYTHON [full|fixture]
# full (default): the original's configuration (hidden 128, 8 heads, 6 layers) and vocabulary (tokens_1024.pt from
# the original's tree), two random scenes; fixture: hidden 16, 2 heads, 2 layers, a random 64-token vocabulary,
# written to tests/data/planr1/ for tests/test_planr1_model.py.
set -euo pipefail
W=${1:?work dir}; REPO=${2:?original source tree}; OPY=${3:?python of the original venv}; WHAT=${4:-full}
HERE=$(cd "$(dirname "$0")" && pwd); ROOT=$(cd "$HERE/../../.." && pwd)
NPY=${NPY:-$ROOT/.venv/bin/python}
mkdir -p "$W"
if [ "$WHAT" = fixture ]; then
  "$NPY" "$HERE/nutruck_side.py" inputs --out "$W" --batch 2 --agents 8 --lanes 9 --other-polygons 6 --tokens 64 --seed 0
  "$OPY" "$HERE/original_side.py" --repo "$REPO" --inputs "$W/inputs.pt" --vocab "$W/vocab.pt" --out "$W/original" \
    --hidden-dim 16 --num-heads 2 --num-attn-layers 2 --seed 0
  "$NPY" "$HERE/nutruck_side.py" compare --work "$W" --fixture "$ROOT/tests/data/planr1"
else
  "$NPY" "$HERE/nutruck_side.py" inputs --out "$W" --batch 2 --agents 12 --vocab "$REPO/tokens/tokens_1024.pt" --seed 1
  "$OPY" "$HERE/original_side.py" --repo "$REPO" --inputs "$W/inputs.pt" --vocab "$W/vocab.pt" --out "$W/original" --seed 0
  "$NPY" "$HERE/nutruck_side.py" compare --work "$W"
fi
