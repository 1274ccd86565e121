#!/usr/bin/env bash
# Scaling study (walkthrough chapter 9): l2_moved on the same held-out clips against
#   (a) training-set size: SIZES clips (16x range) of one nested pool, preset DATA_PRESET, STEPS steps each;
#   (b) model size: PRESETS (nano 0.22 M, micro 1.0 M, tiny 2.3 M parameters: 10x) on MODEL_CLIPS clips;
# then a log-linear fit (l2_moved = a + b log10 x, slope b and R^2) and the PNG plot (recipes/scaling_fit.py).
#
#   bash recipes/scaling.sh [WORK_DIR]          (default runs/scaling; every step resumes when rerun)
#
# Environment overrides: STEPS (default 600), SIZES ("32 64 128 256 512"), PRESETS ("nano micro tiny"),
# DATA_PRESET (nano), MODEL_CLIPS (512), BATCH (2), LR (5e-4), DISP_SCALE (0.032: the displacement head's
# fixed output scale in metres, about the RMS displacement of moving points; "fit" = the trainer's default,
# the RMS of all points, 4.2 mm, at which a 150-step study stayed within 1.5 % of zero_motion), NICE (10),
# TRAIN (space-separated shard folders pooled in order, >= max(SIZES, MODEL_CLIPS) clips; default: seed 4
# then seed 1, generated here), EVAL (held-out shard folder; default: 64 clips of seed 21 generated here, a
# seed no other recipe uses), EVAL_CLIPS (64), FIT (1; 0 trains and evaluates the points named without fitting,
# e.g. SIZES=32 PRESETS= FIT=0 for one point: an empty SIZES or PRESETS trains nothing on that axis).
# The pool's clip i is the same clip in every subset (recipes/subset_shards.py), so the data sizes nest.
# Budget: every point trains STEPS AdamW steps of BATCH clips from scratch on one thread; the trainer time,
# wall and CPU time of each are recorded (WORK/<run>.train.json, WORK/<run>.time.jsonl) and tabulated by
# scaling_fit.py. A longer budget: rerun with a larger STEPS; each run resumes from its newest checkpoint
# (the cosine schedule is then that of the new total, so the learning rate restarts: say so with the numbers).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/scaling}
PW=.venv/bin/pointworld
PY=.venv/bin/python
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0 OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} OMP_WAIT_POLICY=PASSIVE
STEPS=${STEPS:-600}
SIZES=${SIZES-"32 64 128 256 512"}  # set but empty: no point on that axis
PRESETS=${PRESETS-"nano micro tiny"}
DATA_PRESET=${DATA_PRESET:-nano}
MODEL_CLIPS=${MODEL_CLIPS:-512}
BATCH=${BATCH:-2}
LR=${LR:-5e-4}
DISP_SCALE=${DISP_SCALE:-0.032}
NICE=${NICE:-10}
EVAL_CLIPS=${EVAL_CLIPS:-64}
mkdir -p "$WORK/data"
RUN=(nice -n "$NICE")
if [ -z "${TRAIN:-}" ]; then  # 192 clips of seed 4, then 320 of seed 1 (the shipped model's training seeds)
    "${RUN[@]}" $PW sim generate --out "$WORK/data/train_s4" --num-clips 192 --seed 4 --workers 1 --no-progress \
        --json > "$WORK/gen_train_s4.json"
    "${RUN[@]}" $PW sim generate --out "$WORK/data/train_s1" --num-clips 320 --seed 1 --workers 1 --no-progress \
        --json > "$WORK/gen_train_s1.json"
    TRAIN="$WORK/data/train_s4 $WORK/data/train_s1"
fi
if [ -z "${EVAL:-}" ]; then
    EVAL=$WORK/data/eval_s21
    "${RUN[@]}" $PW sim generate --out "$EVAL" --num-clips "$EVAL_CLIPS" --seed 21 --workers 1 --no-progress \
        --json > "$WORK/gen_eval_s21.json"
fi
read -r -a POOL <<< "$TRAIN"

scale=()
[ "$DISP_SCALE" = fit ] || scale=(--displacement-scale "$DISP_SCALE")
common=(--steps "$STEPS" --batch-size "$BATCH" --lr "$LR" --warmup-steps 20 --checkpoint-every 50 --log-every 10
        "${scale[@]}" --no-progress --json)
point() {  # preset clips; the run is named <preset>_<clips>, so a point on both axes trains once
    local preset=$1 clips=$2 name=$1_$2
    "${RUN[@]}" $PY recipes/subset_shards.py "${POOL[@]}" "$WORK/data/train_$clips" "$clips" > /dev/null
    # one JSON line of CPU and wall seconds per invocation (a resumed run adds a line)
    /usr/bin/time -a -o "$WORK/$name.time.jsonl" -f '{"user_s": %U, "sys_s": %S, "wall_s": %e}' \
        "${RUN[@]}" $PW train --preset "$preset" --out "$WORK/$name" --data "$WORK/data/train_$clips" "${common[@]}" \
        > "$WORK/$name.train.json" 2>> "$WORK/$name.log"
    # evaluate only when the weights are newer than the last evaluation
    if [ ! -s "$WORK/$name.eval.json" ] || [ "$WORK/$name/model.safetensors" -nt "$WORK/$name.eval.json" ]; then
        "${RUN[@]}" $PW eval --checkpoint "$WORK/$name" --data "$EVAL" --max-clips "$EVAL_CLIPS" \
            --baselines zero_motion --json > "$WORK/$name.eval.json"
    fi
}
for n in $SIZES; do point "$DATA_PRESET" "$n"; done
for p in $PRESETS; do point "$p" "$MODEL_CLIPS"; done
[ "${FIT:-1}" = 1 ] || exit 0  # FIT=0: train and evaluate the points named, fit later

$PY recipes/scaling_fit.py --work "$WORK" --sizes $SIZES --presets $PRESETS --data-preset "$DATA_PRESET" \
    --model-clips "$MODEL_CLIPS" --steps "$STEPS" --png "$WORK/scaling.png" > "$WORK/scaling.json"
cat "$WORK/scaling.json"
