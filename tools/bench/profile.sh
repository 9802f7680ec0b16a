#!/usr/bin/env bash
# Where a strata benchmark's CPU time goes, per op class: perf samples (cpu-clock, 999 Hz, every
# thread) grouped by the symbol they land in. Setup (random weights) is sampled too and shown
# as its own class.
#
#   tools/bench/profile.sh OUT.json -- STRATA_ARGS...
#   e.g. tools/bench/profile.sh bench/results/profile_pi0.json -- bench pi0 --vocab-size 1024
#
# STRATA (default target/release/strata) is the binary; RAYON_NUM_THREADS defaults to 2.
set -euo pipefail
out=${1:?usage: profile.sh OUT.json -- STRATA_ARGS...}
shift
[ "${1:-}" = "--" ] && shift
here=$(cd "$(dirname "$0")" && pwd)
strata=${STRATA:-$here/../../target/release/strata}
command -v perf > /dev/null || { echo "profile.sh: perf is not installed (Debian: linux-perf)" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2} perf record -q -e cpu-clock -F 999 -o "$work/perf.data" \
    "$strata" -q "$@" --out "$work/bench.json" > /dev/null
perf report -i "$work/perf.data" --no-children --sort symbol --stdio 2> /dev/null \
    | grep -E '^ +[0-9.]+%' > "$work/symbols.txt"
python3 "$here/classify_profile.py" "$work/symbols.txt" "$work/bench.json" "$*" > "$out"
python3 -c 'import json,sys; [print("%-34s %6.1f %%" % (c["class"], c["percent"])) for c in json.load(open(sys.argv[1]))["classes"]]' "$out"
