#!/usr/bin/env bash
# Training recipe of the shipped checkpoint (pointworld/checkpoints/tiny): CPU-only, 2 cores; several hours (stages 3 and 4 take ~1 and ~1.7 hours of training).
#
#   bash recipes/train_tiny.sh [WORK_DIR]        (default WORK_DIR: runs/tiny; everything it writes goes there)
#
# Every step resumes when rerun (generation and training both pick up where they stopped). Wall times of
# the run that produced the shipped checkpoint are in recipes/RESULTS.md (2 shared CPU cores, other jobs
# running beside it). Steps:
#   1. simulated data with `pointworld sim generate` from three disjoint seeds: training (seed 1), test
#      (seed 2, only for the reported numbers) and validation (seed 3, for choices such as how many cycles
#      to train); the demo's scene uses seed 7, so no split contains it;
#   2. the PointWorld model, preset tiny (the paper's architecture: PTv3 backbone over scene + robot points
#      of all steps, per-point head with H = 10 displacements and log-variances), trained with the paper's
#      loss, AdamW + warm-up/cosine; the trainer fits the input normalisation on the first 64 training
#      clips before step 0;
#   3. the GBND baseline with the same data, loss, steps, batch size and learning rate (`pointworld train`),
#      both evaluated on the validation clips at the end of every cosine cycle;
#   4. `pointworld eval --json` of the model and the baselines on the held-out test clips;
#   5. the final weights converted to the inference format (safetensors + config.json + statistics) and
#      copied into src/pointworld/checkpoints/tiny.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/tiny}
PW=.venv/bin/pointworld
PY=.venv/bin/python
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0
# One thread per training process: the two trainings share the 2 cores (oversubscribing only slows both).
export OMP_NUM_THREADS=1
# Each `train` command takes one DataLoader worker by default (on 2+ CPUs): it reads and decodes the clips and
# computes their robot distances, and the model is the same step for step. The distances are computed once per clip
# and read back at every later visit (the run's <out>/cache/robot_distance, ~100 MB for the 320 clips). A lone
# stage-5 training took 1.2-1.3x less wall time per step; the two trainings side by side here lost nothing to their
# workers (measured).
# The trainings that run alone (stages 4 and 5) run as PROCS DDP processes (`train --processes`), one core each:
# the same run to float rounding, 1.1-1.4x less wall time per step than one process on 2 cores (four rounds of
# benchmarks/train_step.py; README, "Both cores for one job"). The shipped model's stages 4 and 5 ran as one process; PROCS=1 reruns them that way,
# and a run folder resumes only with the process count that started it.
PROCS=${PROCS:-2}

CYCLES="2400 4400 6000"  # the run is resumed to each total in turn: three warm-restarted cosine cycles
BATCH=2           # clips per step
LR=5e-4           # peak AdamW learning rate (the paper's 1e-4 is for large models and long runs)
WARMUP=50
TRAIN_CLIPS=320   # ~11 min at ~29 clips/min with 2 workers
TEST_CLIPS=96
VAL_CLIPS=32

mkdir -p "$WORK"
# 1. data (measured: 291 s + 93 s + 746 s)
$PW sim generate --out "$WORK/data/test_s2" --num-clips $TEST_CLIPS --seed 2 --workers 2 --json \
    > "$WORK/gen_test.json"
$PW sim generate --out "$WORK/data/val_s3" --num-clips $VAL_CLIPS --seed 3 --workers 2 --json \
    > "$WORK/gen_val.json"
$PW sim generate --out "$WORK/data/train_s1" --num-clips $TRAIN_CLIPS --seed 1 --workers 2 --json \
    > "$WORK/gen_train.json"

# 2 + 3. the two trainings run side by side, one core each (measured: 41 min for cycle 1, 32 and 31 min for
#        the resumed cycles 2 and 3, on the shared 2 cores). Rerunning a `train` command with a larger
#        --steps resumes its run exactly from the newest checkpoint; the cosine schedule is then that of the
#        new total, so the learning rate restarts (at 2.2e-4 at step 2400, 8.7e-5 at step 4400).
train_both() {
    local steps=$1
    local common=(--data "$WORK/data/train_s1" --steps "$steps" --batch-size $BATCH --lr $LR
                  --warmup-steps $WARMUP --checkpoint-every 50 --log-every 10 --no-progress --json)
    $PW train --preset tiny --out "$WORK/pointworld_tiny" "${common[@]}" \
        > "$WORK/train_pointworld_$steps.json" 2>> "$WORK/train_pointworld.log" &
    local pid_pw=$!
    $PW train --model gbnd --out "$WORK/gbnd" "${common[@]}" \
        > "$WORK/train_gbnd_$steps.json" 2>> "$WORK/train_gbnd.log" &
    local pid_gbnd=$!
    wait $pid_pw
    wait $pid_gbnd
}
for steps in $CYCLES; do
    train_both "$steps"
    $PW eval --checkpoint "$WORK/pointworld_tiny" --data "$WORK/data/val_s3" \
        --baselines zero_motion,gripper_follow,gbnd --gbnd-checkpoint "$WORK/gbnd" --json > "$WORK/val_$steps.json"
done

# 4. evaluation on the held-out test clips (seed 2), model + all three baselines (~40 s)
$PW eval --checkpoint "$WORK/pointworld_tiny" --data "$WORK/data/test_s2" \
    --baselines zero_motion,gripper_follow,gbnd --gbnd-checkpoint "$WORK/gbnd" --json > "$WORK/eval.json"
$PY recipes/results_table.py "$WORK/eval.json"

# 5. ship: inference-format checkpoint + statistics + training/evaluation record
$PY recipes/ship_checkpoint.py --run "$WORK/pointworld_tiny" --eval "$WORK/eval.json" \
    --out src/pointworld/checkpoints/tiny

# ------------------------------------------------------------------------------------------------------------
# Stage 2 (issue 11): the grasp/contact signal. Steps 1-5 above made the stage-1 model (the one shipped before);
# these warm-start it. Measured wall times are on the shared 2-core CPU at load averages 7-14 (recipes/RESULTS.md).
#   6. more training data (seed 4) and a larger validation split (seed 3, extended to 128 clips: clip i depends
#      only on (seed, i), so the first 32 are the ones above) and a new held-out test split (seed 11);
#   7a. `--robot-follow-features --init-from` the stage-1 model: 400 steps. The run was started with --steps 2000,
#      stopped after its step-200 checkpoint and resumed with --steps 900 (a shorter cosine: the CPU was slower
#      than planned), then stopped after step 400. train_until reproduces exactly that sequence (resume is exact);
#   7b. `--robot-follow-gate` added, warm-started from 7a's step-400 checkpoint (the gate head starts nearly
#      closed): 600 steps;
#   8. the GBND baseline on the same data, from scratch: 300 steps, then resumed to 600 (all the CPU time there was);
#   9. evaluation on validation and test, shipping of both checkpoints.
train_until() {  # CHECKPOINT_FILE COMMAND...: run COMMAND until CHECKPOINT_FILE exists, then stop it
    local stop=$1
    shift
    [ -e "$stop" ] && return 0
    "$@" &
    local pid=$!
    while [ ! -e "$stop" ] && kill -0 $pid 2>/dev/null; do sleep 5; done
    kill $pid 2>/dev/null || true
    wait $pid 2>/dev/null || true
}
$PW sim generate --out "$WORK/data/train_s4" --num-clips 192 --seed 4 --workers 2 --json > "$WORK/gen_train_s4.json"
$PW sim generate --out "$WORK/data/val_s3" --num-clips 128 --seed 3 --workers 2 --json > "$WORK/gen_val128.json"
$PW sim generate --out "$WORK/data/test_s11" --num-clips 96 --seed 11 --workers 2 --json > "$WORK/gen_test_s11.json"
two=(--data "$WORK/data/train_s1" "$WORK/data/train_s4" --batch-size $BATCH --checkpoint-every 50 --log-every 10
     --no-progress --json)
follow=(--preset tiny --robot-follow-features --init-from "$WORK/pointworld_tiny" --out "$WORK/pw_follow"
        --lr 3e-4 --warmup-steps 50 "${two[@]}")
train_until "$WORK/pw_follow/checkpoints/step_00000200.safetensors" $PW train "${follow[@]}" --steps 2000 \
    > /dev/null 2>> "$WORK/train_pw_follow.log"
train_until "$WORK/pw_follow/checkpoints/step_00000400.safetensors" $PW train "${follow[@]}" --steps 900 \
    > /dev/null 2>> "$WORK/train_pw_follow.log"
$PW train --preset tiny --robot-follow-features --robot-follow-gate \
    --init-from "$WORK/pw_follow/checkpoints/step_00000400.safetensors" --out "$WORK/pw_gate" \
    --steps 600 --lr 3e-4 --warmup-steps 20 "${two[@]}" > "$WORK/train_pw_gate.json" 2>> "$WORK/train_pw_gate.log"
for steps in 300 600; do  # two cosine cycles, as stage 1 trains (the second resumes the first exactly)
    $PW train --model gbnd --out "$WORK/gbnd_s14" --steps $steps --lr 5e-4 --warmup-steps 50 "${two[@]}" \
        > "$WORK/train_gbnd_s14_$steps.json" 2>> "$WORK/train_gbnd_s14.log"
done
for split in val_s3 test_s11; do
    $PW eval --checkpoint "$WORK/pw_gate" --data "$WORK/data/$split" \
        --baselines zero_motion,gripper_follow,gbnd --gbnd-checkpoint "$WORK/gbnd_s14" --json > "$WORK/eval2_$split.json"
    $PY recipes/results_table.py "$WORK/eval2_$split.json"
done
$PY recipes/ship_checkpoint.py --run "$WORK/pw_gate" --eval "$WORK/eval2_test_s11.json" --work "$WORK" \
    --recipe recipes/train_tiny.sh --data "$WORK/data/train_s1" "$WORK/data/train_s4" --out src/pointworld/checkpoints/tiny
$PY recipes/ship_checkpoint.py --run "$WORK/gbnd_s14" --eval "$WORK/eval2_test_s11.json" --work "$WORK" \
    --recipe recipes/train_tiny.sh --data "$WORK/data/train_s1" "$WORK/data/train_s4" --out src/pointworld/checkpoints/gbnd

# ------------------------------------------------------------------------------------------------------------
# Stage 3 (issue 11, the model shipped now): the gates made explicit and supervised. Stage 2's follow gate opened
# to only ~0.2 on grasped points (the ground truth's share of the robot's motion there is ~0.97), and the model
# moved points ~1-2 mm before they start moving (step-1 error above zero_motion's). Three changes, all warm-started
# so that step 0 computes stage 2's function (to within 0.25 %):
#   --robot-follow-gate-inputs   the follow gate also reads the raw scene features (robot distance per step,
#                                openness, the follow motion) through a small MLP;
#   --gate-loss-weight 1.0       an auxiliary BCE of that gate against the share of the nearest robot point's
#                                motion the ground truth follows (train.loss.gate_loss);
#   --motion-gate --motion-loss-weight 0.2
#                                a second gate on the head's displacement, trained by a class-balanced BCE on
#                                "has the point moved > 1 mm by this step" (train.loss.motion_gate_loss).
#  10. 512 more training clips (seed 5); the three training folders are sampled in proportion to their size;
#  11. 2000 steps from stage 2. The run that produced the shipped model changed its total twice as the CPU turned
#      out faster, then slower, than planned: started with --steps 1500, stopped after its step-50 checkpoint,
#      resumed with --steps 2500, stopped after step 1100, resumed with --steps 2000 (each resume is exact; the
#      cosine schedule follows the new total, so the learning rate stepped from 1.8e-4 to 1.3e-4 at step 1100).
#      train_until reproduces that sequence; then evaluation and shipping as in step 9.
$PW sim generate --out "$WORK/data/train_s5" --num-clips 512 --seed 5 --workers 2 --json > "$WORK/gen_train_s5.json"
stage3=(--preset tiny --robot-follow-features --robot-follow-gate --robot-follow-gate-inputs --gate-loss-weight 1.0
        --motion-gate --motion-loss-weight 0.2 --init-from "$WORK/pw_gate"
        --data "$WORK/data/train_s1" "$WORK/data/train_s4" "$WORK/data/train_s5" --domain-weights 320 192 512
        --out "$WORK/pw_stage3" --lr 3e-4 --warmup-steps 30 --batch-size $BATCH --checkpoint-every 50 --log-every 10
        --no-progress --json)
train_until "$WORK/pw_stage3/checkpoints/step_00000050.safetensors" $PW train "${stage3[@]}" --steps 1500 \
    > /dev/null 2>> "$WORK/train_pw_stage3.log"
train_until "$WORK/pw_stage3/checkpoints/step_00001100.safetensors" $PW train "${stage3[@]}" --steps 2500 \
    > /dev/null 2>> "$WORK/train_pw_stage3.log"
$PW train "${stage3[@]}" --steps 2000 > "$WORK/train_pw_stage3.json" 2>> "$WORK/train_pw_stage3.log"
for split in val_s3 test_s11; do
    $PW eval --checkpoint "$WORK/pw_stage3" --data "$WORK/data/$split" --baselines zero_motion,gripper_follow,gbnd \
        --json > "$WORK/eval3_$split.json"
    $PY recipes/results_table.py "$WORK/eval3_$split.json"
done
$PY recipes/ship_checkpoint.py --run "$WORK/pw_stage3" --eval "$WORK/eval3_test_s11.json" --work "$WORK" \
    --recipe recipes/train_tiny.sh --data "$WORK/data/train_s1" "$WORK/data/train_s4" "$WORK/data/train_s5" \
    --out src/pointworld/checkpoints/tiny

# ------------------------------------------------------------------------------------------------------------
# Stage 4 (issues 10 and 11): fewer backbone tokens, more data, longer. Stage 3's recipe, warm-started from it, with
#   --robot-token-cell 0.03   the robot points of one step that share a 3 cm cell enter the backbone as one token
#                             (the mean of their raw features; model.robot_tokens). A clip's 5,500 robot tokens
#                             become ~600; the scene features (distances to the robot, the follow motion) still
#                             read every robot point. Untrained, stage 3 with pooling moved val l2_moved by +2.8 %.
#  12. 512 more training clips (seed 6), 1536 in all, sampled in proportion to their folders' sizes;
#  13. 5000 steps from stage 3 at lr 2e-4 (3633 s trainer time);
#  14. --gate-balanced: the gate loss's followed share and its complement each get half a clip's weight. Stage 3's
#      gate sat at ~0.8 on carried points where the truth follows ~0.97, because a grasp clip has ~300 carried
#      point-steps against ~30,000 still ones near the moving robot (on which the gate was ~0.001). Two warm-started
#      runs of 1500 steps at lr 1e-4 (4b, then 4c from 4b), each chosen on 64 validation clips over the one before;
#      then evaluation and shipping as in step 9.
$PW sim generate --out "$WORK/data/train_s6" --num-clips 512 --seed 6 --workers 2 --json > "$WORK/gen_train_s6.json"
data4=(--data "$WORK/data/train_s1" "$WORK/data/train_s4" "$WORK/data/train_s5" "$WORK/data/train_s6"
       --domain-weights 320 192 512 512)
stage4=(--preset tiny --robot-follow-features --robot-follow-gate --robot-follow-gate-inputs --gate-loss-weight 1.0
        --motion-gate --motion-loss-weight 0.2 --robot-token-cell 0.03 "${data4[@]}" --batch-size $BATCH
        --processes $PROCS --checkpoint-every 100 --log-every 10 --no-progress --json)
$PW train "${stage4[@]}" --init-from "$WORK/pw_stage3" --out "$WORK/pw_stage4" --lr 2e-4 --warmup-steps 30 \
    --steps 5000 > "$WORK/train_pw_stage4.json" 2>> "$WORK/train_pw_stage4.log"
$PW train "${stage4[@]}" --gate-balanced --init-from "$WORK/pw_stage4" --out "$WORK/pw_stage4b" --lr 1e-4 \
    --warmup-steps 20 --steps 1500 > "$WORK/train_pw_stage4b.json" 2>> "$WORK/train_pw_stage4b.log"
$PW train "${stage4[@]}" --gate-balanced --init-from "$WORK/pw_stage4b" --out "$WORK/pw_stage4c" --lr 1e-4 \
    --warmup-steps 20 --steps 1500 > "$WORK/train_pw_stage4c.json" 2>> "$WORK/train_pw_stage4c.log"
for run in pw_stage4 pw_stage4b pw_stage4c; do
    $PW eval --checkpoint "$WORK/$run" --data "$WORK/data/val_s3" --max-clips 64 --baselines zero_motion,gripper_follow \
        --json > "$WORK/eval_val64_$run.json"
done
$PW eval --checkpoint "$WORK/pw_stage4c" --data "$WORK/data/test_s11" --baselines zero_motion,gripper_follow,gbnd \
    --json > "$WORK/eval4_test_s11.json"
$PY recipes/results_table.py "$WORK/eval4_test_s11.json"
$PY recipes/ship_checkpoint.py --run "$WORK/pw_stage4c" --eval "$WORK/eval4_test_s11.json" --work "$WORK" \
    --recipe recipes/train_tiny.sh --data "$WORK/data/train_s1" "$WORK/data/train_s4" "$WORK/data/train_s5" \
    "$WORK/data/train_s6" --out src/pointworld/checkpoints/tiny

# ------------------------------------------------------------------------------------------------------------
# Stage 5 (issue 11, the model shipped now): the follow mixture. Reading stage 4c's outputs on validation grasp_lift
# clips: the follow gate sat at ~0.94 on carried points (truth ~0.99 after the first step) and the head made up the
# rest, with mm-level noise: the model's error there was 2.7 mm against 1.55 for copying the nearest robot point's
# motion outright, and 0.8 for copying the true share of it.
#   --robot-follow-mixture   displacement = g * follow + (1 - g) * head instead of head + g * follow, so a carried
#                            point (g ~ 1) copies its robot point's motion and the head is damped by 1 - g there.
#                            Same parameters as stage 4c (warm start copies them all; the function changes).
#  15. 2000 steps from stage 4c at lr 2e-4 on train_s6 alone (the only training folder this session had on disk:
#      an i.i.d. draw of the same generator, 512 clips), then evaluation and shipping as in step 9.
stage5=(--preset tiny --robot-follow-features --robot-follow-gate --robot-follow-gate-inputs --robot-follow-mixture
        --gate-loss-weight 1.0 --gate-balanced --motion-gate --motion-loss-weight 0.2 --robot-token-cell 0.03
        --data "$WORK/data/train_s6" --batch-size $BATCH --processes $PROCS --checkpoint-every 100 --log-every 10
        --no-progress --json)
$PW train "${stage5[@]}" --init-from "$WORK/pw_stage4c" --out "$WORK/pw_stage5" --lr 2e-4 --warmup-steps 50 \
    --steps 2000 > "$WORK/train_pw_stage5.json" 2>> "$WORK/train_pw_stage5.log"
$PW eval --checkpoint "$WORK/pw_stage5" --data "$WORK/data/val_s3" --max-clips 64 --baselines zero_motion,gripper_follow \
    --json > "$WORK/eval_val64_pw_stage5.json"
$PW eval --checkpoint "$WORK/pw_stage5" --data "$WORK/data/test_s11" --baselines zero_motion,gripper_follow,gbnd \
    --json > "$WORK/eval5_test_s11.json"
$PY recipes/results_table.py "$WORK/eval5_test_s11.json"
$PY recipes/ship_checkpoint.py --run "$WORK/pw_stage5" --eval "$WORK/eval5_test_s11.json" --work "$WORK" \
    --recipe recipes/train_tiny.sh --data "$WORK/data/train_s6" --out src/pointworld/checkpoints/tiny
