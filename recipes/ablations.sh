#!/usr/bin/env bash
# Train-time ablations of supplementary A.2 (training rollout) and A.3 (cameras per clip), at a reduced budget.
#
#   bash recipes/ablations.sh [WORK_DIR]     (default runs/tiny; needs the data that recipes/train_tiny.sh made)
#
# Every model is trained from scratch with the shipped recipe's data, batch size and learning rate, but for
# fewer steps (the CPU budget of this machine), so compare the models with each other, not with the shipped
# model. Rollout models see at most 3000 scene points: teacher forcing and self-feeding run the model once per
# step (10 forward passes per clip), ~6x the cost of a chunked step. Rerunning resumes every run.
# Results: recipes/ablation_table.py prints the README tables from the eval JSON files written here.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/tiny}
PW=.venv/bin/pointworld
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0 OMP_NUM_THREADS=1
OUT="$WORK/ablations"
TEST="$WORK/data/test_s2"
mkdir -p "$OUT"
COMMON=(--preset tiny --data "$WORK/data/train_s1" --batch-size 2 --lr 5e-4 --warmup-steps 50
        --checkpoint-every 50 --log-every 10 --no-progress --json)
train() { local name=$1; shift; $PW train --out "$OUT/$name" "${COMMON[@]}" "$@" > "$OUT/$name.json"; }

# 1. training, all seven side by side (one thread each; measured: camera models ~40 min, rollout models
#    ~80 min wall on 2 shared cores)
train rollout_chunked --steps 500 --max-scene-points 3000 &
train rollout_teacher_forcing --steps 500 --max-scene-points 3000 --rollout teacher_forcing &
train rollout_self_feeding --steps 500 --max-scene-points 3000 --rollout self_feeding --self-feeding-warmup 150 &
for cams in 1 2 3 random; do train "cams_$cams" --steps 600 --num-cameras "$cams" & done
wait

# 2. evaluation on the held-out clips; each run is evaluated with the preprocessing it was trained with
for mode in chunked teacher_forcing self_feeding; do
    $PW eval --checkpoint "$OUT/rollout_$mode" --data "$TEST" --baselines zero_motion --json \
        > "$OUT/eval_rollout_$mode.json"
done
for cams in 1 2 3 random; do
    for test_cams in 1 2 3; do
        $PW eval --checkpoint "$OUT/cams_$cams" --data "$TEST" --num-cameras "$test_cams" --baselines zero_motion \
            --json > "$OUT/eval_cams_${cams}_test_${test_cams}.json"
    done
done
.venv/bin/python recipes/ablation_table.py "$OUT"
