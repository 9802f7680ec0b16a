"""Groups `perf report --sort symbol` lines into op classes for tools/bench/profile.sh.
Usage: python classify_profile.py SYMBOLS_TXT BENCH_JSON COMMAND > OUT.json"""
import json, re, sys

# First match wins; patterns are searched in the symbol name.
CLASSES = [
    ("GEMM micro-kernels", r"gemm_f32::microkernel|gemm_f32::gemm"),
    ("bf16 GEMM micro-kernel (strata)", r"bf16_gemm::x86::kernel|bf16_gemm::micro_kernel"),
    ("bf16 rounding and packing (strata)", r"bf16_gemm"),
    ("GEMM packing and dispatch", r"gemm_common"),
    ("softmax", r"softmax"),
    ("exp, tanh, erf (GELU, softmax)", r"gelu|tanhf|expm1f|erff|__expf|floorf"),
    ("element-wise maps (candle)", r"binary_map|unary_map|Map1|Map2|FnMut<A> for &F|Iterator>::fold|affine"),
    ("allocation, zeroing, copies", r"memset|memmove|memcpy|clear_page|page_fault|malloc|_int_free|SpecFromIter"),
    ("thread pools: wake, spin, yield", r"sched|yield|Barrier|backtrace|trampoline|rayon|crossbeam|futex|switch|spin_unlock|LocalKey|syscall"),
    ("setup: random weights (untimed)", r"__cos|__ieee754_log|__log|random_tensors|log@@"),
]


def classify(sym):
    for name, pat in CLASSES:
        if re.search(pat, sym):
            return name
    return "other"


rows = []
for line in open(sys.argv[1]):
    m = re.match(r"\s*([0-9.]+)%\s+\[[.k]\]\s+(.*?)\s+-\s+-\s*$", line) or re.match(r"\s*([0-9.]+)%\s+\[[.k]\]\s+(.*)$", line)
    if m:
        rows.append((float(m.group(1)), m.group(2).strip()))
totals = {}
for pct, sym in rows:
    totals[classify(sym)] = totals.get(classify(sym), 0.0) + pct
bench = json.load(open(sys.argv[2]))
print(json.dumps({
    "command": sys.argv[3],
    "method": "perf record -e cpu-clock -F 999 (all threads), perf report --sort symbol, grouped by symbol name",
    "bench": {k: v for k, v in bench.items() if k.endswith("_ms") and not isinstance(v, list)},
    "classes": [{"class": c, "percent": round(p, 2)} for c, p in sorted(totals.items(), key=lambda kv: -kv[1])],
    "top_symbols": [{"percent": p, "symbol": s[:160]} for p, s in rows[:25]],
}, indent=1))
