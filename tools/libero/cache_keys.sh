#!/usr/bin/env bash
# Issue 15 §4: geometry-cache key options on purposeful trajectories, with real geometry.
#
#   1. frames: the scripted oracle on all 10 LIBERO-Spatial tasks, 1 trial each (init state 0),
#      the observations a policy replanning every 5 steps gets (RENDER px, resize_with_pad 224),
#      with each camera's depth (16-bit mm PNG) and intrinsics (oracle.py survey --record --depth).
#   2. for each key (both cameras; the fixed camera alone) and Hamming radius: the dHash LRU
#      cache (capacity CAPACITY) over every episode, memories from the privileged depth expert
#      (the simulator's depth, `strata eval cache-stats --depth-expert`): hit rate and the
#      relative error ‖reused − fresh‖ / ‖fresh‖ of every hit, whole and per view.
#   3. OUT: the rows as JSON.
#
# With POLICY_RUN=RUN (a `strata train` run with the depth expert, e.g. target/spatial/
# oft-single-task-depth) step 1 records a trained policy's own evaluation episodes instead: its
# latest checkpoint served without the cache (`strata eval libero --no-cache --record`) on
# POLICY_TASKS x POLICY_TRIALS from the held-out init states, so the frames are the trajectories
# that policy takes, failures included.
#
# Usage: tools/libero/cache_keys.sh [FRAMES_DIR]   (default target/cache_frames_depth)
# Settings: RENDER (128)  CAPACITY (8)  RADII ("0 4 8 12")  OUT
#   (bench/results/libero_cache_keys_oracle_depth.json; with POLICY_RUN
#   bench/results/libero_cache_keys_policy_depth.json)  POLICY_TASKS (0)  POLICY_TRIALS (10)
#   STRATA (target/release/strata)  PY (target/libero-venv/bin/python)
# Wall time on the 2-core development VM: ~5 min to record, ~1.5 min for the rows (both measured
# with two background trainings on the same cores).
set -euo pipefail
cd "$(dirname "$0")/../.."
FRAMES=${1:-target/cache_frames_depth}
RENDER=${RENDER:-128}
CAPACITY=${CAPACITY:-8}
RADII=${RADII:-0 4 8 12}
POLICY_RUN=${POLICY_RUN:-}
POLICY_TASKS=${POLICY_TASKS:-0}
POLICY_TRIALS=${POLICY_TRIALS:-10}
if [ -n "$POLICY_RUN" ]; then
  OUT=${OUT:-bench/results/libero_cache_keys_policy_depth.json}
else
  OUT=${OUT:-bench/results/libero_cache_keys_oracle_depth.json}
fi
STRATA=${STRATA:-target/release/strata}
PY=${PY:-target/libero-venv/bin/python}
[ -x "$STRATA" ] || { echo "no strata binary at $STRATA (cargo build --release -p strata-cli)" >&2; exit 1; }
[ -x "$PY" ] || { echo "no LIBERO venv at $PY (tools/libero/make_venv.sh target/libero-venv)" >&2; exit 1; }
root=$(pwd)

if [ -n "$POLICY_RUN" ]; then
  if [ ! -f "$FRAMES/eval.json" ]; then
    rm -rf "$FRAMES/libero_spatial"
    ckpt="$POLICY_RUN/$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["path"])' "$POLICY_RUN/latest.json")"
    "$STRATA" eval libero --checkpoint "$ckpt" --suite libero_spatial --tasks "$POLICY_TASKS" \
      --trials "$POLICY_TRIALS" --render-size "$RENDER" --no-cache --record "$FRAMES" --out "$FRAMES/eval.json.tmp"
    mv "$FRAMES/eval.json.tmp" "$FRAMES/eval.json"
  fi
elif [ ! -f "$FRAMES/survey.json" ]; then
  rm -rf "$FRAMES/libero_spatial"  # a stopped recording's partial episodes
  (cd tools/libero && "$root/$PY" oracle.py survey --trials 1 --render-size "$RENDER" \
     --record "$root/$FRAMES" --depth --out "$root/$FRAMES/survey.json.tmp")
  mv "$FRAMES/survey.json.tmp" "$FRAMES/survey.json"
fi

rows="$FRAMES/rows"
mkdir -p "$rows"
for views in image,wrist_image image; do
  for r in $RADII; do
    "$STRATA" eval cache-stats --frames "$FRAMES" --depth-expert --views "$views" \
      --hamming-radius "$r" --capacity "$CAPACITY" --out "$rows/${views//,/+}_r$r.json" > /dev/null
    echo "key $views, radius $r: $rows/${views//,/+}_r$r.json" >&2
  done
done
# The scale of a reuse error: every step reusing its episode's first memory (radius 64, one entry).
"$STRATA" eval cache-stats --frames "$FRAMES" --depth-expert --hamming-radius 64 --capacity 1 \
  --out "$rows/first_frame.json" > /dev/null

"$PY" - "$FRAMES" "$rows" "$OUT" "$RENDER" "$CAPACITY" "$RADII" "$POLICY_RUN" <<'EOF'
import json, pathlib, sys
frames, rows_dir, out, render, capacity, radii, policy_run = sys.argv[1:]
if policy_run:
    ev = json.loads((pathlib.Path(frames) / "eval.json").read_text())
    summary = ev["suite_summary"]
    what = (f"a trained policy's own evaluation episodes: {policy_run}'s latest checkpoint served without the cache on "
            f"LIBERO-Spatial tasks {ev['settings']['tasks']}, {ev['settings']['trials_per_task']} trials each from the "
            "held-out init states")
    source = (f"strata eval libero --checkpoint RUN/latest --tasks {ev['settings']['tasks']} --trials "
              f"{ev['settings']['trials_per_task']} --render-size {render} --no-cache --record FRAMES")
else:
    summary = json.loads((pathlib.Path(frames) / "survey.json").read_text())["summary"]
    what = "the scripted oracle on all 10 LIBERO-Spatial tasks, 1 trial each (init state 0)"
    source = f"python tools/libero/oracle.py survey --trials 1 --render-size {render} --record FRAMES --depth"
rows = []
for views in ("image,wrist_image", "image"):
    for r in radii.split():
        d = json.loads((pathlib.Path(rows_dir) / f"{views.replace(',', '+')}_r{r}.json").read_text())
        o = d["overall"]
        rows.append({
            "key_views": views.split(","), "hamming_radius": int(r),
            "steps": o["stats"]["steps"], "hits": o["stats"]["hits"], "writes": o["stats"]["writes"],
            "hit_rate": o["hit_rate"], "reuse_relative_error": o["reuse_relative_error"],
            "reuse_relative_error_per_view": o["reuse_relative_error_per_view"],
            "command": f"strata eval cache-stats --frames FRAMES --depth-expert --views {views} "
                       f"--hamming-radius {r} --capacity {capacity}",
        })
first = json.loads((pathlib.Path(rows_dir) / "first_frame.json").read_text())["overall"]
doc = {
    "what": f"geometry-cache key options (issue 15 §4) on purposeful trajectories: {what}, observations every 5 "
            f"steps as an openpi client sends them (rendered at {render}, resize_with_pad 224), memories from the "
            "privileged depth expert",
    "frames": f"{source} ({summary['successes']}/{summary['trials']} successes)",
    "expert": "the depth geometry expert (strata_vla::depth, DepthGeometryConfig::new(256)) on the simulator's "
              "metric depth: real scene geometry, so a reuse error is how far the reused memory's geometry is from "
              "the current scene's",
    "capacity": int(capacity),
    "command": f"POLICY_RUN={policy_run} tools/libero/cache_keys.sh" if policy_run else "tools/libero/cache_keys.sh",
    "rows": rows,
    "reference_first_frame": {
        "what": "every step of an episode reusing the episode's first memory: the error scale of a stale memory",
        "command": "strata eval cache-stats --frames FRAMES --depth-expert --hamming-radius 64 --capacity 1",
        "reuse_relative_error": first["reuse_relative_error"],
        "reuse_relative_error_per_view": first["reuse_relative_error_per_view"],
    },
}
pathlib.Path(out).write_text(json.dumps(doc, indent=1) + "\n")
print(f"| key views | radius | hit % | reuse error mean (max) | fixed view's tokens | wrist view's tokens |")
print("|---|---:|---:|---:|---:|---:|")
for row in rows:
    e, pv = row["reuse_relative_error"], row["reuse_relative_error_per_view"]
    cell = lambda x: f"{x['mean']:.2f} ({x['max']:.2f})" if x else "–"
    print(f"| {'+'.join(row['key_views'])} | {row['hamming_radius']} | {100 * row['hit_rate']:.1f} | {cell(e)} | "
          f"{cell(pv.get('image'))} | {cell(pv.get('wrist_image'))} |")
e, pv = first["reuse_relative_error"], first["reuse_relative_error_per_view"]
print(f"| (the episode's first memory throughout) | – | – | {cell(e)} | {cell(pv.get('image'))} | "
      f"{cell(pv.get('wrist_image'))} |")
print(f"wrote {out}")
EOF
