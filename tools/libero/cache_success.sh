#!/usr/bin/env bash
# Issue 15 §4: success with and without the geometry cache, and with each cache key option, on
# a trained StrataVLA's own evaluation episodes (by default the single-task models with the
# privileged depth expert: tools/libero/task0_branches.sh and task0_oft_branches.sh must have run
# in WORK; MODELS=strata-depth TASKS=0,...,9 for the 10-task one of spatial.sh).
#
# For each model in MODELS and each variant below, the model's last checkpoint is evaluated on
# TASKS from the held-out init states 0 .. TRIALS-1, as the model itself was:
#   no-cache        `--no-cache`: the expert runs on every geometry-active query (paper's SR−C)
#   exact-all       the default key (both cameras, exact): the model's own evaluation, reused
#   fixed-r0        the fixed camera's dHash only, exact
#   fixed-r4 / r8   the fixed camera's dHash only, within 4 / 8 bits
# A variant is a folder WORK/cache/MODEL/VARIANT/checkpoints/step_N whose files link to the
# checkpoint's, with `cache_key` set in its own strata_config.json. Each variant's eval file is
# kept, so a stopped run resumes; the report is OUT. Each variant is compared with no-cache on
# the same (task, init state) pairs (spatial_report.compare: McNemar, Fisher, Newcombe).
#
# Usage: tools/libero/cache_success.sh [WORK_DIR]   (default target/spatial)
#   MODELS ("oft-single-task-depth single-task-depth")  VARIANTS (all five)  TRIALS (10)
#   TASKS (0)  OUT (bench/results/libero_cache_success_task0.json)
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${1:-target/spatial}
MODELS=${MODELS:-oft-single-task-depth single-task-depth}
VARIANTS=${VARIANTS:-no-cache exact-all fixed-r0 fixed-r4 fixed-r8}
VIDEO_TASKS=${VIDEO_TASKS:-none} # no videos unless asked for
TASKS=${TASKS:-0}
OUT=${OUT:-bench/results/libero_cache_success_task0.json}
. tools/libero/spatial_lib.sh

key_of() {  # key_of VARIANT -> the cache_key JSON (empty: the default key)
  case "$1" in
    no-cache | exact-all) echo "" ;;
    fixed-r*) echo "{\"views\": [0], \"hamming_radius\": ${1#fixed-r}}" ;;
    *) echo "unknown variant $1" >&2; exit 1 ;;
  esac
}

variant_run() {  # variant_run MODEL VARIANT -> a run folder whose latest checkpoint is the variant
  local model=$1 variant=$2 src rel run
  src=$(latest "$WORK/$model")
  rel=${src#"$WORK/$model/"}
  run="$WORK/cache/$model/$variant"
  mkdir -p "$run/$rel"
  for f in "$src"/*; do
    [ "$(basename "$f")" = strata_config.json ] || ln -sfn "$root/$f" "$run/$rel/$(basename "$f")"
  done
  KEY=$(key_of "$variant") "$PY" - "$src/strata_config.json" "$run/$rel/strata_config.json" <<'PY'
import json, os, sys
c = json.load(open(sys.argv[1]))
key = os.environ["KEY"]
if key:
    c["cache_key"] = json.loads(key)
json.dump(c, open(sys.argv[2], "w"), indent=2)
PY
  printf '{"path": "%s"}\n' "$rel" > "$run/latest.json"
  echo "$run"
}

for model in $MODELS; do
  [ -f "$WORK/$model/latest.json" ] || { echo "no $model run in $WORK" >&2; exit 1; }
  for variant in $VARIANTS; do
    name="cache/$model/$variant"
    todo=()
    for t in ${TASKS//,/ }; do
      out="$WORK/eval/$name/task$t.json"
      [ -f "$out" ] && continue
      # The default key is the model's own evaluation: reused, not run again.
      if [ "$variant" = exact-all ] && [ -f "$WORK/eval/$model/task$t.json" ]; then
        mkdir -p "$(dirname "$out")"
        cp "$WORK/eval/$model/task$t.json" "$out"
      else
        todo+=("$t")
      fi
    done
    [ ${#todo[@]} -gt 0 ] || continue
    variant_run "$model" "$variant" > /dev/null
    flags=()
    [ "$variant" = no-cache ] && flags=(--no-cache)
    EVAL_FLAGS="${flags[*]:-}" evaluate "$name" "${todo[@]}"
  done
done

step "report"
MODELS="$MODELS" VARIANTS="$VARIANTS" TASKS="$TASKS" TRIALS="$TRIALS" "$PY" - "$WORK" "$OUT" <<'PY'
import json, os, pathlib, sys
sys.path.insert(0, "tools/libero")
# success with its Wilson interval, routes, cache counts; paired comparisons
from spatial_report import compare, model_result
work = pathlib.Path(sys.argv[1])
out = {"what": f"success and geometry-cache use of the StrataVLA models {os.environ['MODELS']} (depth expert) "
               f"on tasks {os.environ['TASKS']}, init states 0..{int(os.environ['TRIALS']) - 1}, per cache key "
               "option (tools/libero/cache_success.sh)",
       "models": {}}
for model in os.environ["MODELS"].split():
    rows = {}
    for variant in os.environ["VARIANTS"].split():
        r = model_result(work, f"cache/{model}/{variant}")
        if r is None:
            continue
        c, routes, queries = r["cache"], r["routes"], r["overall"]["queries"]
        # Expert calls: every query routed to geometry that the cache did not answer.
        active = queries - routes.get("bypass", 0)
        calls = routes.get("miss", 0)
        rows[variant] = {
            **r["overall"],
            "hit_rate": c["hits"] / queries if queries else None,
            "write_rate": c["writes"] / queries if queries else None,
            "skip_rate": c["router_skips"] / queries if queries else None,
            "peak_entries": c["peak_entries"],
            "expert_calls": calls,
            "expert_call_reduction": 1 - calls / active if active else None,
            "failures_furthest_milestone": r["failures_furthest_milestone"],
            "routes": routes,
        }
        if variant != "no-cache" and "no-cache" in os.environ["VARIANTS"].split():
            rows[variant]["against_no_cache"] = compare(work, f"cache/{model}/{variant}", f"cache/{model}/no-cache")
    out["models"][model] = rows
path = pathlib.Path(sys.argv[2])
path.write_text(json.dumps(out, indent=1) + "\n")
for model, rows in out["models"].items():
    print(model)
    for v, r in rows.items():
        print(f"  {v:10s} {r['successes']}/{r['trials']}  hits {100 * r['hit_rate']:.1f} %  expert calls "
              f"{r['expert_calls']} (-{100 * r['expert_call_reduction']:.1f} %)  peak entries {r['peak_entries']}  "
              f"{r['policy_ms_per_query']:.0f} ms/query")
print(path)
PY
