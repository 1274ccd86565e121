#!/usr/bin/env bash
# Scaling study (walkthrough chapter 9): l2_moved on the same held-out clips against
#   (a) training-set size: SIZES clips (16x range) of the seed-1 training run, preset DATA_PRESET, STEPS steps each;
#   (b) model size: PRESETS (nano 0.22 M, micro 1.0 M, tiny 2.3 M parameters: 10x) on MODEL_CLIPS clips, STEPS steps each;
# then a log-linear fit (l2_moved = a + b log10 x, slope b and R^2) and the PNG plot (recipes/scaling_fit.py).
#
#   bash recipes/scaling.sh [WORK_DIR]          (default runs/scaling; every step resumes when rerun)
#
# Environment overrides: STEPS (default 300), SIZES ("16 32 64 128 256"), PRESETS ("nano micro tiny"),
# DATA_PRESET (nano), MODEL_CLIPS (256), TRAIN (a seed-1 shard folder with >= 256 clips; default: generated),
# EVAL (held-out shard folder; default: 64 clips of seed 2 generated here), EVAL_CLIPS (64).
# Budget: one training per point, one thread each; on the project's shared 2-core CPU a nano step takes
# ~0.3-0.6 s and a tiny step ~1-1.5 s, so the default 300-step budget is ~25-40 min for all seven runs.
# At 300 steps every model is far from converged: the study measures the trend at a tiny budget, not the
# paper's regime (2M trajectories, 411M-1B parameters, 100k+ steps).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/scaling}
PW=.venv/bin/pointworld
PY=.venv/bin/python
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0 OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} OMP_WAIT_POLICY=PASSIVE
STEPS=${STEPS:-300}
SIZES=${SIZES:-"16 32 64 128 256"}
PRESETS=${PRESETS:-"nano micro tiny"}
DATA_PRESET=${DATA_PRESET:-nano}
MODEL_CLIPS=${MODEL_CLIPS:-256}
EVAL_CLIPS=${EVAL_CLIPS:-64}
mkdir -p "$WORK/data"
TRAIN=${TRAIN:-$WORK/data/train_s1}
EVAL=${EVAL:-$WORK/data/test_s2}
[ "$TRAIN" != "$WORK/data/train_s1" ] || \
    $PW sim generate --out "$TRAIN" --num-clips 256 --seed 1 --workers 1 --no-progress --json > "$WORK/gen_train.json"
[ "$EVAL" != "$WORK/data/test_s2" ] || \
    $PW sim generate --out "$EVAL" --num-clips $EVAL_CLIPS --seed 2 --workers 1 --no-progress --json > "$WORK/gen_eval.json"

common=(--steps "$STEPS" --batch-size 2 --lr 5e-4 --warmup-steps 20 --checkpoint-every 50 --log-every 10
        --no-progress --json)
point() {  # preset clips; the run is named <preset>_<clips>, so a point on both axes trains once
    local preset=$1 clips=$2 name=$1_$2
    $PY recipes/subset_shards.py "$TRAIN" "$WORK/data/train_$clips" "$clips" > /dev/null
    $PW train --preset "$preset" --out "$WORK/$name" --data "$WORK/data/train_$clips" "${common[@]}" \
        > "$WORK/$name.train.json" 2>> "$WORK/$name.log"
    $PW eval --checkpoint "$WORK/$name" --data "$EVAL" --max-clips "$EVAL_CLIPS" --baselines zero_motion --json \
        > "$WORK/$name.eval.json"
}
for n in $SIZES; do point "$DATA_PRESET" "$n"; done
for p in $PRESETS; do point "$p" "$MODEL_CLIPS"; done

$PY recipes/scaling_fit.py --work "$WORK" --sizes $SIZES --presets $PRESETS --data-preset "$DATA_PRESET" \
    --model-clips "$MODEL_CLIPS" --steps "$STEPS" --png "$WORK/scaling.png" > "$WORK/scaling.json"
cat "$WORK/scaling.json"
