#!/usr/bin/env bash
# Issue 15 §3 on task 0 alone, sized for one ~3 h session on the 2-core VM: the single-task model
# (tools/libero/spatial.sh with ONLY_SINGLE_TASK=1) branched as spatial.sh branches the 10-task
# base. From its last checkpoint, MORE updates each, same seed and data, side by side (one core
# each):
#   single-task-continued: Stage II without geometry;
#   single-task-depth: StrataVLA with the privileged depth expert, Stage I STAGE1 updates
#     (adapters and router only), then Stage II for MORE - STAGE1.
# Then each is evaluated on task 0 from the held-out init states 0 .. TRIALS-1, open loop on the
# demonstrations its run held out, and spatial_report.py rewrites the tables.
#
# Usage: tools/libero/task0_branches.sh [WORK_DIR]   (default target/spatial; the single-task
# model must have finished training there). Settings as spatial.sh's, but MORE (1200) and
# STAGE1 (300). Wall time here: ~35 min of training and ~20 min of evaluation (both at once).
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/spatial}
MORE=${MORE:-1200}
STAGE1=${STAGE1:-300}
[ -f "$WORK/single-task/latest.json" ] || { echo "no single-task run in $WORK (tools/libero/spatial.sh with ONLY_SINGLE_TASK=1 first)" >&2; exit 1; }
. tools/libero/spatial_lib.sh
one_thread_per_job

base=$(latest "$WORK/single-task")
step "branches of $base: $MORE updates each, side by side"
train single-task-continued "$base" "$WORK/demos_task0" 0 "$MORE" --no-geometry \
  >> "$WORK/single-task-continued.log" 2>&1 &
continued=$!
train single-task-depth "$base" "$WORK/demos_task0" "$STAGE1" $((MORE - STAGE1)) --geometry-expert depth \
  >> "$WORK/single-task-depth.log" 2>&1 &
depth=$!
wait "$continued" || { echo "single-task-continued failed: see $WORK/single-task-continued.log" >&2; exit 1; }
wait "$depth" || { echo "single-task-depth failed: see $WORK/single-task-depth.log" >&2; exit 1; }

# The two evaluations side by side too (each: a server and a simulator, about one core).
for model in single-task-continued single-task-depth; do
  (evaluate "$model" 0 && open_loop "$model" "$WORK/demos_task0") >> "$WORK/$model.log" 2>&1 &
done
wait

step "report"
"$PY" tools/libero/spatial_report.py --work "$WORK" --out-prefix "$REPORT"
