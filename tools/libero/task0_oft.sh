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
open_loop oft-single-task "$WORK/demos_task0"
step "report"
"$PY" - "$WORK" <<'PY'
import json, pathlib, shutil, sys
sys.path.insert(0, "tools/libero")
from spatial_report import model_result  # success with Wilson interval, milestones, open loop
work = pathlib.Path(sys.argv[1])
model = "oft-single-task"
cfg = json.loads((work / f"{model}.config.json").read_text())
lines = [json.loads(l) for l in (work / model / "metrics.jsonl").read_text().splitlines()]
train = [r for r in lines if r["kind"] == "train"]
out = {
    "what": "OpenVLA-OFT small (random init) trained by strata on 20 oracle demonstrations of "
            "LIBERO-Spatial task 0, evaluated from held-out init states (tools/libero/task0_oft.sh)",
    "batch_size": cfg["batch_size"],
    # Compute time per update from the run's own lines (summary.json times one invocation).
    "seconds_per_update": sum(r["seconds"] for r in train) / len(train),
    **model_result(work, model),
}
json.dump(out, open("bench/results/libero_oft_task0.json", "w"), indent=1)
shutil.copy(work / model / "loss.svg", "bench/results/libero_oft_task0_loss.svg")
# One success and one failure beside the numbers.
eps = json.loads((work / "eval" / model / "task0.json").read_text())["episodes"]
for want, tag in ((True, "success"), (False, "failure")):
    e = next((e for e in eps if bool(e.get("success")) == want), None)
    if e is not None:
        src = work / "videos" / model / f"libero_spatial_task00_trial{e['trial']:03d}.mp4"
        shutil.copy(src, f"bench/results/videos/libero_oft_task0_{tag}_trial{e['trial']:03d}.mp4")
print(json.dumps(out["overall"], indent=1))
PY
