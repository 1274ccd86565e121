#!/usr/bin/env bash
# The README's screenshots of the browser viewer (docs/img/view_*.png) and offline HTML exports of each view.
#
#   bash recipes/viewer_screenshots.sh [WORK_DIR]     (default outputs/viewer; needs Chromium: `make browser`)
#
# 1. view data: a simulated clip (seed 7, clip 2: the first deformable interaction) at its last step;
# 2. view rollout --demo: the shipped model on the demo scene, per-point error at t = 1.0 s;
# 3. view task: recipes/viewer_task.json (the box pushed 8 cm), planned with the oracle and executed.
# Each view also goes to WORK_DIR/*.html: a single file that opens in any browser without Python.
# Measured on the 2-core CPU machine: about 2 minutes in all (the task plan is ~15 s of it).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-outputs/viewer}
PW=.venv/bin/pointworld
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0 OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
mkdir -p "$WORK" docs/img
SHOT=(--port 0 --screenshot-size 1280x800)

$PW sim generate --out "$WORK/data" --num-clips 3 --seed 7 --workers 0 --no-progress
$PW view data "$WORK/data" --clip 2 --step 10 "${SHOT[@]}" --screenshot docs/img/view_data.png \
    --export "$WORK/view_data.html"
$PW view rollout --demo --step 10 "${SHOT[@]}" --screenshot docs/img/view_rollout.png \
    --export "$WORK/view_rollout.html"
$PW view task --task recipes/viewer_task.json --plan --out "$WORK/task.json" "${SHOT[@]}" \
    --screenshot docs/img/view_task.png --export "$WORK/view_task.html" > "$WORK/task_plan.json"
ls -la docs/img/view_*.png "$WORK"/*.html
