#!/usr/bin/env bash
# Trains the four CaRL policies shipped in checkpoints/ (vectorised observation, static challenge, the shipped scenes
# and their ego-reassigned scenarios) and copies each run's policy.pt to
# checkpoints/carl-<pattern>.pt; all four at once (one torch thread each).  Usage: tools/train_shipped_carl.sh [RUNS_DIR] [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/carl}
STEPS=${2:-500000}
train() {
  local p=$1
  /usr/bin/time -f "$p: %e s wall, %U s user" .venv/bin/nutruck train carl --pattern "$p" --obs vector --steps "$STEPS" \
    --num-envs 256 --hidden 64 --lr 1e-3 --eval-interval 20 --seed 1 --out "$RUNS/$p" > "$RUNS/$p.log" 2>&1
  cp "$RUNS/$p/policy.pt" "checkpoints/carl-$p.pt"
}
mkdir -p "$RUNS" checkpoints
train a2-fro & train a2-rwl & train a4 & train a12 & wait
.venv/bin/nutruck train-curves "$RUNS"/a12 "$RUNS"/a4 "$RUNS"/a2-fro "$RUNS"/a2-rwl --out "$RUNS/curves.png"
tail -n 3 "$RUNS"/*.log
