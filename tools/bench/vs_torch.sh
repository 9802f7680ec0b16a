#!/usr/bin/env bash
# Issue 16's side-by-side CPU benchmark: the official PyTorch code and strata on the same configs,
# in one sitting, alternating runs (the VM drifts 20-50 % between minutes, so only ratios taken
# this way mean anything). Writes one JSON with every run, the medians and the ratios.
#
#   tools/bench/vs_torch.sh TORCH_DIR [ROUNDS] [OUT]
#
# TORCH_DIR is the official code's environment (venv/ with torch, lerobot_src/, vggt_src/), made
# by the baselines' setup script; BASELINES (required for the vggt, pi0 and train rows) is the
# folder of those baseline scripts (pi0_build.py and the inference timing scripts), which are not
# part of this repository; STRATA (default target/release/strata) is the binary; ROWS picks rows
# (default "vggt pi0 train"; also "oft", and "vggt_bf16 pi0_bf16": PyTorch under
# torch_autocast.py's bf16 autocast beside `strata bench … --dtype bf16`). Each round runs every row once per side, PyTorch first
# in odd rounds and strata first in even ones. Peak RSS is each process's maximum resident set
# (GNU time %M). Both sides use 2 threads, f32, random weights.
#
# The oft row (issue 18: one OpenVLA-OFT chunk at OftConfig::mid(), `strata bench oft` beside
# tools/bench/torch_oft.py) runs in OFT_TORCH_DIR (default TORCH_DIR), the environment made by
# tools/bench/setup_oft_torch.sh (venv/ with the transformers fork, openvla-oft/); it needs no
# BASELINES. Both sides build the config `strata bench oft --print-config` writes (torch_oft.py
# stops if its modules differ from it). Before the rounds, once and untimed, torch_oft.py --save
# stores its weights, inputs and actions and `strata bench oft --weights` recomputes the actions
# from them (OFT_CHECK=0 skips this): the row's numeric_check.
#
# The oft_trim row is the same strata side beside torch_oft.py --drop-unused: the official modules
# without the work whose results predict_action drops (each ViT's last block, lm_head's logits
# over every position), which strata never computes; it tells how much of the oft ratio that is.
#
#   ROWS="oft oft_trim" tools/bench/vs_torch.sh OFT_DIR 3 bench/results/oft_cpu_vs_torch.json
set -euo pipefail
torch_dir=${1:?usage: vs_torch.sh TORCH_DIR [ROUNDS] [OUT]}
rounds=${2:-3}
out=${3:-bench/results/cpu_vs_torch.json}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
strata=${STRATA:-$repo/target/release/strata}
rows=${ROWS:-vggt pi0 train}
py="$torch_dir/venv/bin/python"
need=("$py" "$strata")
if [[ " $rows " =~ \ (vggt|pi0|train)(_bf16)?\  ]]; then
    baselines=${BASELINES:?set BASELINES to the folder holding the baseline scripts (pi0_build.py, torch_baseline_*.py)}
    need+=("$baselines/pi0_build.py")
fi
oft_dir=${OFT_TORCH_DIR:-$torch_dir}
oft_py="$oft_dir/venv/bin/python"
[[ " $rows " =~ \ oft(_trim)?\  ]] && need+=("$oft_py" "$oft_dir/openvla-oft/prismatic/extern/hf/modeling_prismatic.py")
for f in "${need[@]}"; do
    [ -e "$f" ] || { echo "vs_torch.sh: missing $f" >&2; exit 2; }
done
export LEROBOT_SRC="$torch_dir/lerobot_src" OMP_NUM_THREADS=2 RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=2
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
runs=$work/runs.jsonl
: > "$runs"
echo '{"cameras": 2, "masked_cameras": 0}' > "$work/pi0.json"
echo '{"cameras": 2, "batch_size": 4}' > "$work/train.json"

# run ROW SIDE CMD...: one timed process; its JSON line (stdout's last) goes to runs.jsonl with
# the row, side, round and peak RSS.
run() {
    local row=$1 side=$2; shift 2
    echo "== $(date +%T) round $round $row $side" >&2
    /usr/bin/time -f '%M' -o "$work/rss" "$@" > "$work/stdout" 2> "$work/stderr" || {
        echo "vs_torch.sh: $row $side failed:" >&2; tail -20 "$work/stderr" >&2; exit 1; }
    local json
    if [ "$side" = strata ] || [ "$side" = check ]; then json=$(cat "$work/strata.json"); else json=$(tail -1 "$work/stdout"); fi
    "$py" - "$row" "$side" "$round" "$(cat "$work/rss")" "$json" >> "$runs" <<'PY'
import json, sys
row, side, rnd, rss_kib, result = sys.argv[1:6]
print(json.dumps({"row": row, "side": side, "round": int(rnd), "peak_rss_bytes": int(rss_kib) * 1024,
                  "result": json.loads(result)}))
PY
}

torch_side() {
    case $1 in
    vggt) run vggt pytorch "$py" "$baselines/torch_baseline_vggt.py" "$torch_dir/vggt_src" 384 6 4 4 518 2 3 ;;
    pi0) run pi0 pytorch "$py" "$baselines/torch_baseline_pi0.py" "$baselines" "$work/pi0.json" ;;
    train) run train pytorch "$py" "$here/torch_train_pi0.py" "$baselines" "$work/train.json" ;;
    oft) run oft pytorch "$oft_py" "$here/torch_oft.py" "$oft_dir/openvla-oft" "$work/oft.json" --runs 5 \
             --warmup 1 ;;
    vggt_bf16) run vggt_bf16 pytorch "$py" "$here/torch_autocast.py" "$baselines/torch_baseline_vggt.py" \
                   "$torch_dir/vggt_src" 384 6 4 4 518 2 3 ;;
    pi0_bf16) run pi0_bf16 pytorch "$py" "$here/torch_autocast.py" "$baselines/torch_baseline_pi0.py" \
                  "$baselines" "$work/pi0.json" ;;
    oft_trim) run oft_trim pytorch "$oft_py" "$here/torch_oft.py" "$oft_dir/openvla-oft" "$work/oft.json" \
                  --runs 5 --warmup 1 --drop-unused ;;
    esac
}
strata_side() {
    case $1 in
    vggt) run vggt strata "$strata" -q bench vggt --embed-dim 384 --heads 6 --dino-depth 4 --depth 4 \
              --img-size 518 --views 2 --runs 3 --warmup 1 --out "$work/strata.json" ;;
    pi0) run pi0 strata "$strata" -q bench pi0 --cameras 2 --tokens 48 --vocab-size 1024 --runs 5 \
             --warmup 1 --out "$work/strata.json" ;;
    train) run train strata "$strata" -q bench pi0 --train --batch-size 4 --cameras 2 --tokens 48 \
               --vocab-size 1024 --runs 5 --warmup 1 --out "$work/strata.json" ;;
    vggt_bf16) run vggt_bf16 strata "$strata" -q bench vggt --dtype bf16 --embed-dim 384 --heads 6 \
                   --dino-depth 4 --depth 4 --img-size 518 --views 2 --runs 3 --warmup 1 --out "$work/strata.json" ;;
    pi0_bf16) run pi0_bf16 strata "$strata" -q bench pi0 --dtype bf16 --cameras 2 --tokens 48 --vocab-size 1024 \
                  --runs 5 --warmup 1 --out "$work/strata.json" ;;
    oft | oft_trim) run "$1" strata "$strata" -q bench oft --runs 5 --warmup 1 --out "$work/strata.json" ;;
    esac
}

# The f32 GEMM roof (strata bench gemm) before and after the rounds: every row is also reported
# as the fraction of it that its matrix products reach.
roof() { "$strata" -q bench gemm --out "$work/gemm_$1.json" > /dev/null; }
if [[ " $rows " =~ \ oft(_trim)?\  ]]; then
    "$strata" -q bench oft --print-config > "$work/oft.json"
    if [ "${OFT_CHECK:-1}" != 0 ]; then
        # Same weights and inputs on both sides, once, untimed: strata's actions against the official ones.
        round=0
        run oft check-pytorch "$oft_py" "$here/torch_oft.py" "$oft_dir/openvla-oft" "$work/oft.json" --runs 1 \
            --warmup 0 --save "$work/oft_check.safetensors"
        run oft check "$strata" -q bench oft --weights "$work/oft_check.safetensors" --runs 1 --warmup 0 \
            --out "$work/strata.json"
        rm -f "$work/oft_check.safetensors"
    fi
fi
roof before
for round in $(seq 1 "$rounds"); do
    for row in $rows; do
        if [ $((round % 2)) -eq 1 ]; then torch_side "$row"; strata_side "$row"
        else strata_side "$row"; torch_side "$row"; fi
    done
done
roof after
mkdir -p "$(dirname "$out")"
"$py" "$here/summarize_vs_torch.py" "$runs" "$(lscpu | sed -n 's/^Model name: *//p' | head -1)" \
    "$(git -C "$repo" rev-parse --short HEAD)" "$work/gemm_before.json" "$work/gemm_after.json" > "$out"
echo "wrote $out" >&2
"$py" -c 'import json,sys; [print("%-6s PyTorch %8.1f ms  strata %8.1f ms  ratio %.2f  per-round median %.2f" % (r["row"], r["pytorch_median_ms"], r["strata_median_ms"], r["ratio"], r["paired_ratio_median"])) for r in json.load(open(sys.argv[1]))["rows"]]' "$out"
