#!/usr/bin/env bash
# tools/libero/task0_branches.sh for OpenVLA-OFT (issue 18): the small OFT single-task model of
# tools/libero/task0_oft.sh branched from its last checkpoint, MORE updates each, same seed and
# data, side by side (one core each):
#   oft-single-task-continued: Stage II without geometry;
#   oft-single-task-depth: StrataVLA with the privileged depth expert, adapters after Llama
#     layer ADAPTER_LAYERS (the 4-layer Llama has none of the paper's {4, 15, 24}), Stage I
#     STAGE1 updates (adapters and router only), then Stage II for MORE - STAGE1.
# Then both are evaluated on task 0 from the held-out init states 0 .. TRIALS-1 and the report
# bench/results/libero_oft_task0_branches.json is written.
#
# Usage: tools/libero/task0_oft_branches.sh [WORK_DIR]   (default target/spatial; task0_oft.sh
# must have finished there). MORE 1200, STAGE1 300, ADAPTER_LAYERS 2 by default.
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/spatial}
MORE=${MORE:-1200}
STAGE1=${STAGE1:-300}
ADAPTER_LAYERS=${ADAPTER_LAYERS:-2}
[ -f "$WORK/oft-single-task/latest.json" ] || { echo "no oft-single-task run in $WORK (tools/libero/task0_oft.sh first)" >&2; exit 1; }
. tools/libero/spatial_lib.sh
one_thread_per_job
export BASE=oft

base=$(latest "$WORK/oft-single-task")
step "branches of $base: $MORE updates each, side by side"
train oft-single-task-continued "$base" "$WORK/demos_task0" 0 "$MORE" --no-geometry \
  >> "$WORK/oft-single-task-continued.log" 2>&1 &
continued=$!
train oft-single-task-depth "$base" "$WORK/demos_task0" "$STAGE1" $((MORE - STAGE1)) \
  --geometry-expert depth --adapter-layers "$ADAPTER_LAYERS" \
  >> "$WORK/oft-single-task-depth.log" 2>&1 &
depth=$!
wait "$continued" || { echo "oft-single-task-continued failed: see $WORK/oft-single-task-continued.log" >&2; exit 1; }
wait "$depth" || { echo "oft-single-task-depth failed: see $WORK/oft-single-task-depth.log" >&2; exit 1; }

for model in oft-single-task-continued oft-single-task-depth; do
  (VIDEO_TASKS=0 evaluate "$model" 0 && open_loop "$model" "$WORK/demos_task0") >> "$WORK/$model.log" 2>&1 &
done
wait
open_loop oft-single-task "$WORK/demos_task0"

step "report"
"$PY" - "$WORK" <<'PY'
import json, pathlib, sys
sys.path.insert(0, "tools/libero")
from spatial_report import model_result  # success with Wilson interval, milestones, open loop
work = pathlib.Path(sys.argv[1])
models = ("oft-single-task", "oft-single-task-continued", "oft-single-task-depth")
out = {"what": "the small OFT single-task model branched (tools/libero/task0_oft_branches.sh)",
       "models": {m: model_result(work, m) for m in models}}
json.dump(out, open("bench/results/libero_oft_task0_branches.json", "w"), indent=1)
for m, r in out["models"].items():
    print(m, json.dumps(r["overall"]), r["failures_furthest_milestone"], r["routes"])
PY
