#!/usr/bin/env bash
# The unmodified nuplan-devkit runs what `nutruck convert` writes: every shipped scene (16) converted with the
# CLI, then the devkit's scenario builder, its IDM planner with the two-stage controller (the planner that needs
# the route and the map's lane graph), in the non-reactive and the reactive challenge, and every closed-loop
# metric with the aggregator, with no runtime patch.  Exits non-zero on any failure (devkit_side.py checks one
# scenario per log, each of the length its log's window says).  The scenes without recorded history (the
# CommonRoad ones and the AV2 forecasting scenario start with their window; the writer flags them as short
# logs) are left out of the simulation, by name: the devkit builds its history buffer from the samples before
# the window and stops on an empty one.  So are the scenes whose maps have overlapping lanes (the AV2 sensor
# logs: lanes that split or merge, which nuPlan's maps model as connectors): the devkit's metrics stop on a
# pose in two lanes.
#
#   tools/parity/devkit_check.sh DEVKIT_PYTHON OUT_DIR
set -euo pipefail
DEVKIT_PY=${1:?usage: devkit_check.sh DEVKIT_PYTHON OUT_DIR}
OUT=${2:?usage: devkit_check.sh DEVKIT_PYTHON OUT_DIR}
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
NUTRUCK=${NUTRUCK:-$ROOT/.venv/bin/nutruck}
NUTRUCK_PY=${NUTRUCK_PY:-$ROOT/.venv/bin/python}

rm -rf "$OUT/logs"
mkdir -p "$OUT"
IDS=$("$NUTRUCK_PY" -c "from nutruck.scenario.io import load_scenarios; print(' '.join(s.id for s in load_scenarios()))")
# shellcheck disable=SC2086
"$NUTRUCK" convert $IDS --to nuplan --out "$OUT/logs" 2> "$OUT/convert_warnings.txt" > "$OUT/convert.txt"
echo "converted $(ls "$OUT"/logs/*.db | wc -l) scenes"
for obs in tracks idm_agents; do
  "$DEVKIT_PY" "$HERE/devkit_side.py" "$OUT/logs" "$OUT/idm_two_stage_$obs.json" --planner idm \
    --controller two_stage --observation "$obs" --work "$OUT/work_$obs" --skip-without-history --skip-overlapping-lanes
done
echo "devkit check passed: the unmodified devkit ran every converted scene it can (IDM + two-stage, both challenges; the left-out ones are named above)"
