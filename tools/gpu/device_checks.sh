#!/usr/bin/env bash
# The GPU checks in one call, on the GPU machine, from the repository root (the working tree with
# .gpu/ carried: run tools/gpu/build_cuda.sh first, then `bash tools/gpu/device_checks.sh`):
#   1. nvidia-smi
#   2. strata golden --device cuda            (f32, the fixtures' tolerances)
#   3. strata golden --device cuda --dtype bf16 (16 unit roundoffs = 6.25e-2, see README "GPU")
#   4. strata demo on the CPU and on CUDA       (same seeded weights: routes, α and cache must agree)
#   5. the full-size efficiency table: π0 + VGGT-1B + 3 GAs + router, random weights on the
#      device, bf16, 20 timed runs per row after 3 warm-ups
# Every log and JSON goes to $OUT (default bench/results/gpu); a failed step does not stop the
# others, and the exit status is the number of failed steps.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-bench/results/gpu}
mkdir -p "$OUT"
BIN=${STRATA_GPU_BIN:-.gpu/strata.xz}
RUNNER=${STRATA_GPU_RUNNER:-.gpu/run_on_gpu.sh}
[[ -f $RUNNER ]] || RUNNER=tools/gpu/run_on_gpu.sh
log=$OUT/device_checks.log
failed=0
step() { # name, then the strata arguments
  local name=$1; shift
  echo "=== $name: strata $* ($(date -u +%H:%M:%S))" | tee -a "$log"
  local t0=$SECONDS
  bash "$RUNNER" "$BIN" "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  echo "=== $name: exit $rc, $((SECONDS - t0)) s" | tee -a "$log"
  [[ $rc == 0 ]] || failed=$((failed + 1))
}
{ nvidia-smi; nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv; } 2>&1 | tee "$OUT/nvidia-smi.txt"
step golden_cuda_f32 golden --device cuda
step golden_cuda_bf16 golden --device cuda --dtype bf16
step demo_cpu demo --out "$OUT/demo_cpu.json"
step demo_cuda demo --device cuda --out "$OUT/demo_cuda.json"
step bench_full_bf16 bench strata --preset full --random-weights --device cuda --dtype bf16 \
  --runs 20 --warmup 3 --out "$OUT/strata_cuda_full_bf16.json"
python3 - "$OUT" <<'PY' 2>&1 | tee -a "$log"
import json, sys, os
out = sys.argv[1]
try:
    a, b = (json.load(open(os.path.join(out, f))) for f in ("demo_cpu.json", "demo_cuda.json"))
    routes = lambda d: [s["route"] for s in d["steps"]]
    da = max(abs(x["alpha"] - y["alpha"]) for x, y in zip(a["steps"], b["steps"]))
    print(f"demo cpu vs cuda: routes {'equal' if routes(a) == routes(b) else 'DIFFER'}, max |alpha diff| {da:.2e}, vggt calls {a['vggt_calls']} / {b['vggt_calls']}")
except Exception as e:
    print(f"demo comparison unavailable: {e}")
PY
echo "=== failed steps: $failed (logs and JSON in $OUT)" | tee -a "$log"
exit "$failed"
