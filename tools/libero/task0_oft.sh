#!/usr/bin/env bash
# Issue 18: an OpenVLA-OFT trained by strata acting in LIBERO — π0's single-task experiment of
# tools/libero/spatial.sh with OFT as the base. A small OFT (`strata checkpoint init --base oft
# --preset small`: 112 px, DINOv2 + SigLIP 64 × 3, Llama 128 × 4, random weights) is trained from
# scratch with OFT's L1 objective on the same oracle demonstrations of LIBERO-Spatial task 0
# (init states 49…30, 128 px; recorded by spatial.sh's `record`), with the same recipe as π0's
# single-task model (no geometry, tiny preset, batch 8, LR 1e-3, UPDATES updates), then served by
# `strata serve` and evaluated from the held-out init states 0–9 through openpi's LIBERO client.
#
#   tools/libero/task0_oft.sh [WORK]     (default target/spatial; resumable: rerun to continue)
#
# Writes WORK/oft-single-task (the run), WORK/eval/oft-single-task/task0.json and the report
# bench/results/libero_oft_task0.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/spatial}
UPDATES=${UPDATES:-6000}
MORE=1 STAGE1=0
mkdir -p "$WORK"
. tools/libero/spatial_lib.sh

step "demonstrations of task 0"
record "$WORK/demos_task0" 0
[ -f "$WORK/oft/model.safetensors" ] ||
  "$STRATA" checkpoint init --base oft --preset small --base-only --seed 0 "$WORK/oft"
BASE=oft train oft-single-task "$WORK/oft" "$WORK/demos_task0" 0 "$UPDATES" --no-geometry
VIDEO_TASKS=0 evaluate oft-single-task 0
step "report"
"$PY" - "$WORK" <<'PY'
import json, sys, math
work = sys.argv[1]
ev = json.load(open(f"{work}/eval/oft-single-task/task0.json"))
summary = json.load(open(f"{work}/oft-single-task/summary.json"))
cfg = json.load(open(f"{work}/oft-single-task.config.json"))
out = {
    "what": "OpenVLA-OFT small (random init) trained by strata on 20 oracle demonstrations of "
            "LIBERO-Spatial task 0, evaluated from held-out init states (tools/libero/task0_oft.sh)",
    "train": {"updates": summary["steps"], "batch_size": cfg["batch_size"],
              "objective": summary["objective"], "first_losses": summary["first_losses"],
              "last_losses": summary["last_losses"], "dev_losses": summary["dev_losses"],
              "seconds_per_update": summary["seconds_per_update"]},
    "eval": ev,
}
json.dump(out, open("bench/results/libero_oft_task0.json", "w"), indent=1)
print(json.dumps({k: v for k, v in ev.items() if k != "episodes"}, indent=1)[:2000])
PY
