# The stages of tools/libero/spatial.sh as functions, shared with tools/libero/task0_branches.sh.
# Sourced, not run, from the repository root, after the caller has set WORK (and, if it trains
# branches, MORE and STAGE1, checked here before anything runs): the
# settings both scripts share get their defaults here (spatial.sh documents them).
EPISODES=${EPISODES:-20}
NOISE=${NOISE:-0.1}
RENDER=${RENDER:-128}
BATCH=${BATCH:-8}
LR=${LR:-1e-3}
TRIALS=${TRIALS:-10}
VIDEO_TASKS=${VIDEO_TASKS:-0}
RECORDERS=${RECORDERS:-2}
MAX_STEPS=${MAX_STEPS:-}
REPORT=${REPORT:-bench/results/libero_spatial}
KEEP=${KEEP:-bench/runs/libero_spatial}
STRATA=${STRATA:-target/release/strata}
PY=${PY:-target/libero-venv/bin/python}
[ -x "$STRATA" ] || { echo "no strata binary at $STRATA (cargo build --release -p strata-cli)" >&2; exit 1; }
[ -x "$PY" ] || { echo "no LIBERO venv at $PY (tools/libero/make_venv.sh target/libero-venv)" >&2; exit 1; }
[ -z "${MORE:-}" ] || [ "$STAGE1" -lt "$MORE" ] || { echo "STAGE1 ($STAGE1) must be below MORE ($MORE)" >&2; exit 1; }
root=$(pwd)
step() { echo "== $(date +%T) $*" >&2; }
# The stages run inside `a && b &&` chains (the side-by-side jobs), where bash ignores errexit,
# so every function below returns its own failure (`|| return 1`) instead of carrying on.
# Scripts that run jobs side by side call this first: one thread per job, one core each. The tiny
# π0's update at batch 8 takes 0.27–0.30 s on one thread and 0.355 s on two (AVX-512 EPYC,
# 2026-12-25; the same losses bit for bit), ~0.37 s of wall time either way with data loading, so
# a second thread buys nothing and a second job doubles the work done.
# RAYON_NUM_THREADS also sizes candle's own pool; one set by the caller wins.
one_thread_per_job() { export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}; }

# Demonstrations, kept attempt by attempt in WORK/parts; the dataset is written once all are done.
# RECORDERS recorders (one core each) share the tasks round robin and fill the parts side by side;
# every attempt seeds itself, so the parts are those one recorder would keep.
record() {  # record OUT TASKS
  [ -f "$1/meta/info.json" ] && return
  local ids=(${2//,/ }) r i group pids=()
  local args=(--episodes-per-task "$EPISODES" --render-size "$RENDER" --action-noise "$NOISE" --depth
    --parts "$root/$WORK/parts")
  if [ "$RECORDERS" -gt 1 ] && [ "${#ids[@]}" -gt 1 ]; then
    step "recording tasks $2 with $RECORDERS recorders (logs: $WORK/recorder*.log)"
    for ((r = 0; r < RECORDERS; r++)); do
      group=
      for ((i = r; i < ${#ids[@]}; i += RECORDERS)); do group+=${group:+,}${ids[i]}; done
      [ -n "$group" ] || continue
      (cd tools/libero && "$root/$PY" lerobot_dataset.py --parts-only --tasks "$group" "${args[@]}") \
        >> "$WORK/recorder$r.log" 2>&1 &
      pids+=($!)
    done
    for i in "${pids[@]}"; do
      wait "$i" || { echo "a recorder failed: see $WORK/recorder*.log" >&2; exit 1; }
    done
  fi
  (cd tools/libero && "$root/$PY" lerobot_dataset.py --out "$root/$1" --tasks "$2" "${args[@]}" \
     --report "$root/$1.report.json")
}

# Training configs: the tiny preset (of base policy BASE, π0 by default), from-scratch rates for
# the backbone and the expert.
config() {  # config OUT STAGE1_STEPS STAGE2_STEPS
  "$STRATA" train --print-config --base "${BASE:-pi0}" --preset tiny --stage1-steps "$2" --stage2-steps "$3" --batch-size "$BATCH" \
    | LR="$LR" "$PY" -c '
import json, os, sys
c = json.load(sys.stdin)
lr = float(os.environ["LR"])
for name in ("stage1", "stage2"):
    s = c[name]
    s["warmup"] = min(500, s["steps"] // 10)
c["stage2"]["lr"].update(backbone=lr, action_expert=lr)
c.update(eval_every=500, save_every=500, log_every=10)
json.dump(c, sys.stdout, indent=1)' > "$1"
}

latest_field() {  # latest_field RUN KEY -> KEY of RUN/latest.json (path, step)
  "$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])' "$1/latest.json" "$2"
}
latest() {  # latest RUN -> its newest checkpoint folder
  echo "$1/$(latest_field "$1" path)"
}

train() {  # train NAME INIT DATASET STAGE1 STAGE2 FLAGS...
  local name=$1 init=$2 data=$3 s1=$4 s2=$5
  shift 5
  local run="$WORK/$name"
  config "$WORK/$name.config.json" "$s1" "$s2" || return 1
  local resume=()
  [ -f "$run/latest.json" ] && resume=(--resume)
  step "training $name: $s1 + $s2 updates from $init ${resume[*]:-}"
  "$STRATA" train --init "$init" --dataset "$data" --out "$run" --config "$WORK/$name.config.json" \
    "$@" "${resume[@]}"
}

# Every session here starts from a fresh checkout, so a trained run outlives its machine only as
# a commit. `keep` copies a finished run into KEEP/RUN: its final checkpoint (the weights and
# configs; a stage's last save holds no optimizer moments), latest.json, split, config, summary,
# metrics and loss curve, and its evaluation files (WORK/eval/RUN/*.json) as they are written.
# `restore` copies a kept run back into WORK where WORK lacks it, so a later session evaluates
# the models without recording the demonstrations or training again.
keep() {  # keep RUN
  local run="$WORK/$1" dest="$KEEP/$1" ckpt rel f
  ckpt=$(latest "$run")
  rel=${ckpt#"$run"/}
  rm -rf "$dest.tmp"
  mkdir -p "$dest.tmp/$rel" || return 1
  for f in latest.json split.json config.json summary.json metrics.jsonl loss.svg; do
    cp "$run/$f" "$dest.tmp/" || return 1
  done
  for f in "$ckpt"/*; do
    case $(basename "$f") in
      optimizer.safetensors) ;;
      *) if [ -L "$f" ]; then
           echo "keep: $f is a link (to $(readlink "$f")), which would not outlive this machine" >&2
           return 1
         fi
         cp "$f" "$dest.tmp/$rel/" || return 1 ;;
    esac
  done
  rm -rf "$dest" && mv "$dest.tmp" "$dest" && keep_eval "$1"
}
keep_eval() {  # keep_eval RUN: the run's evaluation files so far, into its kept copy
  [ -d "$KEEP/$1" ] && [ -d "$WORK/eval/$1" ] || return 0
  mkdir -p "$KEEP/$1/eval"
  cp "$WORK/eval/$1"/*.json "$KEEP/$1/eval/" 2>/dev/null || true
}
restore() {  # restore RUN
  local dest="$KEEP/$1"
  if [ -f "$WORK/$1/latest.json" ] || [ ! -f "$dest/latest.json" ]; then return 0; fi
  step "restoring $1 from $dest (trained in an earlier session)"
  mkdir -p "$WORK/$1"
  cp -r "$dest"/. "$WORK/$1/"
  rm -rf "$WORK/$1/eval"
  if [ -d "$dest/eval" ]; then
    mkdir -p "$WORK/eval/$1"
    cp -n "$dest/eval"/*.json "$WORK/eval/$1/" 2>/dev/null || true
  fi
}
trained() {  # trained RUN UPDATES: whether the run's newest checkpoint is its last
  [ -f "$WORK/$1/latest.json" ] && [ "$(latest_field "$WORK/$1" step)" = "$2" ]
}

# Evaluation, one file per model and task, so a stopped evaluation resumes. EVAL_FLAGS: more
# `strata eval libero` flags (e.g. --no-cache).
evaluate() {  # evaluate MODEL TASKS...
  local model=$1
  shift
  local ckpt
  ckpt=$(latest "$WORK/$model")
  mkdir -p "$WORK/eval/$model"
  for t in "$@"; do
    local out="$WORK/eval/$model/task$t.json"
    [ -f "$out" ] && continue
    local extra=()
    [[ ",$VIDEO_TASKS," == *",$t,"* ]] && extra+=(--video-dir "$WORK/videos/$model")
    [ -n "$MAX_STEPS" ] && extra+=(--max-steps "$MAX_STEPS")
    [ -n "${EVAL_FLAGS:-}" ] && read -ra more <<< "$EVAL_FLAGS" && extra+=("${more[@]}")
    step "evaluating $model on task $t ($TRIALS trials)"
    "$STRATA" eval libero --checkpoint "$ckpt" --suite libero_spatial --tasks "$t" --trials "$TRIALS" \
      --render-size "$RENDER" "${extra[@]}" --out "$out.tmp" || return 1
    mv "$out.tmp" "$out" && keep_eval "$model" || return 1
  done
}
open_loop() {  # open_loop MODEL DATASET
  local out="$WORK/eval/$1/open_loop.json"
  [ -f "$out" ] && return
  if [ "$("$PY" -c 'import json,sys; print(len(json.load(open(sys.argv[1]))["dev"]))' "$WORK/$1/split.json")" = 0 ]; then
    step "open loop: $1 held out no demonstrations (too few episodes), so it has no open-loop numbers"
    return
  fi
  step "open loop: $1 on the demonstrations its run held out"
  mkdir -p "$WORK/eval/$1"
  "$STRATA" eval open-loop --checkpoint "$(latest "$WORK/$1")" --dataset "$2" --dev-of "$WORK/$1" \
    --out "$out.tmp" > /dev/null || return 1
  mv "$out.tmp" "$out" && keep_eval "$1" || return 1
}
