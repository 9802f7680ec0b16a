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
import json, math, shutil, sys
work = sys.argv[1]
ev = json.load(open(f"{work}/eval/oft-single-task/task0.json"))
summary = json.load(open(f"{work}/oft-single-task/summary.json"))
cfg = json.load(open(f"{work}/oft-single-task.config.json"))
lines = [json.loads(l) for l in open(f"{work}/oft-single-task/metrics.jsonl")]
train = [r for r in lines if r["kind"] == "train"]
out = {
    "what": "OpenVLA-OFT small (random init) trained by strata on 20 oracle demonstrations of "
            "LIBERO-Spatial task 0, evaluated from held-out init states (tools/libero/task0_oft.sh)",
    "train": {"updates": summary["steps"], "batch_size": cfg["batch_size"],
              "objective": summary["objective"], "first_losses": summary["first_losses"],
              "last_losses": summary["last_losses"], "dev_losses": summary["dev_losses"],
              # Compute time per update from the run's own lines (summary.json times only
              # the last invocation).
              "seconds_per_update": sum(r["seconds"] for r in train) / len(train)},
    "eval": ev,
}
k, n, z = ev["suite_summary"]["successes"], ev["suite_summary"]["trials"], 1.959964
p = k / n
centre = (p + z * z / (2 * n)) / (1 + z * z / n)
half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
out["success_wilson_95"] = [round(centre - half, 3), round(centre + half, 3)]
# Where the failures stopped (tools/libero/progress.py's milestones).
stopped = {}
for e in ev["episodes"]:
    if not e["success"]:
        m = e["progress"]["furthest"]
        stopped[m] = stopped.get(m, 0) + 1
out["failures_furthest_milestone"] = stopped
# Open loop on the demonstration the run held out (`strata eval open-loop --dev-of`).
ol = json.load(open(f"{work}/eval/oft-single-task/open_loop.json"))["overall"]
out["open_loop"] = {k: ol[k] for k in ("first_action_mae", "chunk_mae", "queries")}
json.dump(out, open("bench/results/libero_oft_task0.json", "w"), indent=1)
shutil.copy(f"{work}/oft-single-task/loss.svg", "bench/results/libero_oft_task0_loss.svg")
# One success and one failure beside the numbers.
eps = ev["episodes"]
for want, tag in ((True, "success"), (False, "failure")):
    e = next((e for e in eps if bool(e.get("success")) == want), None)
    if e is not None:
        src = f"{work}/videos/oft-single-task/libero_spatial_task00_trial{e['trial']:03d}.mp4"
        shutil.copy(src, f"bench/results/videos/libero_oft_task0_{tag}_trial{e['trial']:03d}.mp4")
print(json.dumps({k: v for k, v in ev.items() if k != "episodes"}, indent=1)[:2000])
PY
