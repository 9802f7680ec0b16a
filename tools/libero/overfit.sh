#!/usr/bin/env bash
# The overfit check of issue 15: every convention on the path from a recorded LIBERO
# demonstration to a served policy acting in the simulator (dataset layout, normalization,
# action chunking, image orientation, state layout, gripper convention, checkpoint, serving).
#
#   1. oracle demonstrations of LIBERO-Spatial task 0, all from init state 0: the first clean,
#      the others with DART noise on the executed motion (the recorded action stays the
#      oracle's), so the policy sees how to return to the path;
#   2. a small pi0 without geometry trained from scratch on them until its flow loss is small;
#   3. that checkpoint served by `strata serve` and run by `strata eval libero` from the same init
#      state, at the demonstrations' render size;
#   4. overfit_report.py: success, and the end effector's distance to the clean demonstration and
#      to the nearest demonstration along the trajectory, written to bench/results.
#
# Usage: tools/libero/overfit.sh [WORK_DIR]   (default target/overfit)
# Every stage is resumable: an existing dataset or checkpoint is kept, a stopped training run
# continues with --resume (a finished one too when UPDATES grew: a warm restart), and the
# evaluation reruns. Settings (environment variables):
#   EPISODES (3)  NOISE (0.2)  RENDER (128)  UPDATES (2000)  BATCH (8)  LR (3e-4)  TRIALS (1)
#   STRATA (target/release/strata)  PY (target/libero-venv/bin/python)  RESULT (name of the result)
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/overfit}
EPISODES=${EPISODES:-3}
NOISE=${NOISE:-0.2}
RENDER=${RENDER:-128}
UPDATES=${UPDATES:-2000}
BATCH=${BATCH:-8}
LR=${LR:-3e-4}
TRIALS=${TRIALS:-1}
STRATA=${STRATA:-target/release/strata}
PY=${PY:-target/libero-venv/bin/python}
RESULT=${RESULT:-bench/results/libero_overfit_tiny_3ep.json}
mkdir -p "$WORK"
[ -x "$STRATA" ] || { echo "no strata binary at $STRATA (cargo build --release -p strata-cli)" >&2; exit 1; }
[ -x "$PY" ] || { echo "no LIBERO venv at $PY (tools/libero/make_venv.sh target/libero-venv)" >&2; exit 1; }
step() { echo "== $(date +%T) $*" >&2; }

if [ ! -f "$WORK/demos/meta/info.json" ]; then
  step "recording $EPISODES demonstrations of task 0 from init state 0 (noise $NOISE)"
  (cd tools/libero && "../../$PY" lerobot_dataset.py --out "../../$WORK/demos" --tasks 0 --init-state 0 \
     --episodes-per-task "$EPISODES" --render-size "$RENDER" --action-noise "$NOISE" \
     --report "../../$WORK/demos_report.json")
fi

if [ ! -f "$WORK/pi0/model.safetensors" ]; then
  step "random-weight pi0 (tiny: Gemma 128x4, expert 64x4, SigLIP 64x2 at 112 px, chunk 10)"
  "$STRATA" checkpoint init --preset tiny --pi0-only --seed 0 "$WORK/pi0"
fi

step "training config"
"$STRATA" train --print-config --preset tiny --no-geometry --stage2-steps "$UPDATES" --batch-size "$BATCH" \
  | LR="$LR" "$PY" -c '
import json, os, sys
c = json.load(sys.stdin)
s = c["stage2"]
s["warmup"] = 200
# From scratch: the backbone learns its features here, so it gets the expert'"'"'s rate.
lr = float(os.environ["LR"])
s["lr"].update(backbone=lr, action_expert=lr)
c["data"]["sampler"] = {"kind": "uniform", "dev_fraction": 0.0, "split_seed": 0}
# The one instruction is 17 words: 24 tokens hold it with room (48 would be padding).
c["data"]["max_token_len"] = 24
c.update(best_window=1, eval_every=500, save_every=500, log_every=10)
json.dump(c, sys.stdout, indent=1)' > "$WORK/train_config.json"

resume=()
[ -f "$WORK/run/latest.json" ] && resume=(--resume)
step "training ($UPDATES updates, batch $BATCH) ${resume[*]:-}"
"$STRATA" train --init "$WORK/pi0" --dataset "$WORK/demos" --out "$WORK/run" \
  --config "$WORK/train_config.json" --no-geometry "${resume[@]}"

ckpt="$WORK/run/$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["path"])' "$WORK/run/latest.json")"
step "evaluating $ckpt in the simulator ($TRIALS trial(s) from init state 0, render $RENDER)"
rm -rf "$WORK/eval_frames"
"$STRATA" eval libero --checkpoint "$ckpt" --suite libero_spatial --tasks 0 --trials "$TRIALS" \
  --render-size "$RENDER" --record "$WORK/eval_frames" --video-dir "$WORK/videos" --out "$WORK/eval.json"

step "report"
"$PY" tools/libero/overfit_report.py --demos "$WORK/demos" --demos-report "$WORK/demos_report.json" \
  --eval "$WORK/eval.json" --frames "$WORK/eval_frames" --run "$WORK/run" --out "$RESULT"
