#!/usr/bin/env bash
# Issue 15 §3 from nothing: a small π0 trained on LIBERO-Spatial (the base), then from the same
# base checkpoint (a) more base training and (b) StrataVLA with the privileged depth expert, for
# the same number of updates and seed; plus a single-task model; all evaluated in the simulator
# from held-out init states, and reported (bench/results/libero_spatial_*.json).
#
#   1. demos: EPISODES oracle demonstrations per task of all 10 tasks, with depth, at RENDER px.
#      Init states are taken from the last backwards (49, 48, ...); evaluation uses 0 .. TRIALS-1,
#      so the two stay apart. Every attempt after each task's first runs with DART noise NOISE.
#      Attempts are kept one by one in WORK/parts, so a stopped recording resumes where it was;
#      RECORDERS recorders fill it side by side. The 10-task dataset and the task-0 dataset are
#      then written from the parts.
#   2. base: tiny π0 (Gemma 128x4, expert 64x4, SigLIP 64x2 at 112 px, chunk 10) from scratch,
#      without geometry, BASE_UPDATES updates at batch BATCH.
#   3. from the base checkpoint, MORE updates each, same seed and data, side by side:
#      (a) base-continued: Stage II without geometry;
#      (b) strata-depth: StrataVLA with the depth expert, Stage I STAGE1 updates (adapters and
#          router only), then Stage II for MORE - STAGE1.
#   4. single-task: tiny π0 from scratch on task 0 only, BASE_UPDATES + MORE updates. It needs
#      only task 0's demonstrations, so it trains in the background (WORK/single-task.log) from
#      as soon as they are recorded, beside the recording and the 10-task models.
#   5. evaluation: each model on every task (single-task: task 0) x TRIALS, openpi protocol at
#      RENDER px, each branch as soon as it is trained and the base after base-continued. There
#      is one result file per model and task, so a stopped evaluation resumes.
#      Videos are written for the tasks in VIDEO_TASKS. Open loop, each model's action chunks
#      against the demonstrations its run held out of training (its split.json dev episodes).
#   6. report: spatial_report.py writes the tables and the JSON.
#
# Usage: tools/libero/spatial.sh [WORK_DIR]   (default target/spatial)
# Settings (environment variables), with their defaults:
#   EPISODES (20)  NOISE (0.1)  RENDER (128)  BATCH (8)  LR (1e-3)  BASE_UPDATES (6000)
#   MORE (1500)  STAGE1 (300)  TRIALS (10)  VIDEO_TASKS (0)  TASKS (0,...,9)  MAX_STEPS (the
#   protocol's: 220)   A quick check of the whole path: TASKS=0,1 EPISODES=1 BASE_UPDATES=4 MORE=4
#   STAGE1=2 TRIALS=1 MAX_STEPS=10 REPORT=target/spatial-smoke/report KEEP=target/spatial-smoke/keep
#   tools/libero/spatial.sh target/spatial-smoke
#   KEEP (bench/runs/libero_spatial: where trained 10-task runs and their evaluation files are
#   kept for the next session, committed; see `keep` in spatial_lib.sh)
#   REPORT (bench/results/libero_spatial: the prefix of the result files)
#   SINGLE_UPDATES (BASE_UPDATES + MORE: the single-task model's updates)
#   ONLY_SINGLE_TASK (0; 1: only the single-task model: its 20 demos, training, evaluation and
#   report fit one ~3 h session on one core at SINGLE_UPDATES=6000; tools/libero/task0_branches.sh
#   then branches it as the 10-task base is branched)
#   SINGLE_TASK (1; 0: no single-task model, e.g. when its result is already committed and
#   the cores are wanted for the 10-task models)
#   RECORDERS (2: recorders side by side)  RAYON_NUM_THREADS (1: threads per job, see
#   spatial_lib.sh)  STRATA (target/release/strata)  PY (target/libero-venv/bin/python)
# Wall time on the 2-core VM, one thread per job. On the AVX-512 EPYC of 2026-12-25: recording
# 75-79 min for the 200 demos on two recorders (26-75 s per attempt), writing the dataset
# 451-559 s, the base 0.37-0.39 s per update (39 min for 6,000), the branches side by side 0.46 s
# (base-continued) and 1.07 s (strata-depth) per update beside a test-suite run (12 and 27 min
# for 1,500), evaluation ~14 s per failed episode alone (~25 min per model on one core; 80-110 s
# on the video task beside the other jobs).
# That is two ~3 h sessions: one records, trains and keeps the three 10-task runs (KEEP, committed,
# since every session here starts on a fresh machine), the next restores them and evaluates.
# Rerun the same command and every stage continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/spatial}
BASE_UPDATES=${BASE_UPDATES:-6000}
MORE=${MORE:-1500}
STAGE1=${STAGE1:-300}
TASKS=${TASKS:-0,1,2,3,4,5,6,7,8,9}
SINGLE_UPDATES=${SINGLE_UPDATES:-$((BASE_UPDATES + MORE))}
ONLY_SINGLE_TASK=${ONLY_SINGLE_TASK:-0}
SINGLE_TASK=${SINGLE_TASK:-1}
mkdir -p "$WORK"
. tools/libero/spatial_lib.sh
one_thread_per_job

if [ "$SINGLE_TASK" = 1 ]; then
  step "demonstrations of task 0 (the single-task model's data)"
  record "$WORK/demos_task0" 0
fi

# 2-4. Models; the single-task one in the background from here on.
[ -f "$WORK/pi0/model.safetensors" ] || "$STRATA" checkpoint init --preset tiny --pi0-only --seed 0 "$WORK/pi0"
single=
if [ "$SINGLE_TASK" = 1 ]; then
  step "single-task training in the background (log: $WORK/single-task.log)"
  train single-task "$WORK/pi0" "$WORK/demos_task0" 0 "$SINGLE_UPDATES" --no-geometry \
    >> "$WORK/single-task.log" 2>&1 &
  single=$!
fi
if [ "$ONLY_SINGLE_TASK" != 1 ]; then
  for run in base base-continued strata-depth; do restore "$run"; done
  if trained base "$BASE_UPDATES" && trained base-continued "$MORE" && trained strata-depth "$MORE"; then
    # All three were trained in an earlier session (kept in KEEP): only their evaluation is
    # left, and it needs no demonstrations.
    step "the 10-task runs are trained (kept in $KEEP): evaluation only"
    train() { :; }
    open_loop() { :; }
  else
    step "demonstrations: $EPISODES per task, tasks $TASKS, $RENDER px, depth, noise $NOISE"
    record "$WORK/demos" "$TASKS"
  fi
  train base "$WORK/pi0" "$WORK/demos" 0 "$BASE_UPDATES" --no-geometry
  keep base
  base=$(latest "$WORK/base")
  # 3 and 5: the two branches side by side, each kept, measured open loop (while the
  # demonstrations are here) and evaluated as soon as it is trained; the base is evaluated on
  # the core of the branch without geometry, which finishes first.
  step "branches of $base: $MORE updates each, side by side (logs: $WORK/base-continued.log, $WORK/strata-depth.log)"
  (train base-continued "$base" "$WORK/demos" 0 "$MORE" --no-geometry && keep base-continued \
    && open_loop base-continued "$WORK/demos" && open_loop base "$WORK/demos" \
    && evaluate base-continued ${TASKS//,/ } && evaluate base ${TASKS//,/ }) >> "$WORK/base-continued.log" 2>&1 &
  continued=$!
  (train strata-depth "$base" "$WORK/demos" "$STAGE1" $((MORE - STAGE1)) --geometry-expert depth \
    && keep strata-depth && open_loop strata-depth "$WORK/demos" \
    && evaluate strata-depth ${TASKS//,/ }) >> "$WORK/strata-depth.log" 2>&1 &
  depth=$!
  wait "$continued" || { echo "base-continued or the base's evaluation failed: see $WORK/base-continued.log" >&2; exit 1; }
  wait "$depth" || { echo "strata-depth failed: see $WORK/strata-depth.log" >&2; exit 1; }
fi
if [ -n "$single" ]; then
  wait "$single" || { echo "single-task training failed: see $WORK/single-task.log" >&2; exit 1; }
  evaluate single-task 0
  open_loop single-task "$WORK/demos_task0"
fi

# 6. Report.
step "report"
"$PY" tools/libero/spatial_report.py --work "$WORK" --out-prefix "$REPORT"
