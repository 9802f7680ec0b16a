"""Summarizes vs_torch.sh's runs (JSONL) into one JSON: per row, each side's per-run times, the
median over rounds, peak RSS, and the ratio strata / PyTorch (< 1: strata is faster).
Usage: python summarize_vs_torch.py RUNS_JSONL CPU_MODEL GIT_REV > OUT.json"""
import json, statistics, sys

runs = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
WHAT = {
    "vggt": "VGGT aggregator forward: embed 384, 6 heads, DINO depth 4 + trunk depth 4, 518², 2 views "
            "(per run: median of 3 after 1 warm-up)",
    "pi0": "π0 mid chunk: SigLIP 384×6, Gemma 512×6, expert 256×6, 2 cameras, 48 tokens, chunk 50, "
           "prefix + 10 Euler steps (per run: median of 5 after 1 warm-up)",
    "train": "π0 mid full fine-tuning step, batch 4: forward + backward + clip + AdamW "
             "(per run: median of 5 after 1 warm-up)",
}


def run_ms(r):
    res = r["result"]
    if r["side"] == "pytorch":
        return res["median_ms"]
    return res[{"vggt": "median_ms", "pi0": "chunk_median_ms", "train": "step_median_ms"}[r["row"]]]


rows = []
for row in [r for r in WHAT if any(x["row"] == r for x in runs)]:
    sides = {}
    for side in ("pytorch", "strata"):
        rs = [x for x in runs if x["row"] == row and x["side"] == side]
        sides[side] = {
            "runs_ms": [run_ms(x) for x in rs],
            "median_ms": statistics.median(run_ms(x) for x in rs),
            "peak_rss_bytes": max(x["peak_rss_bytes"] for x in rs),
            "details": [x["result"] for x in rs],
        }
    p, s = sides["pytorch"]["median_ms"], sides["strata"]["median_ms"]
    rows.append({"row": row, "what": WHAT[row], "pytorch_median_ms": p, "strata_median_ms": s,
                 "ratio": s / p, "pytorch_peak_rss_bytes": sides["pytorch"]["peak_rss_bytes"],
                 "strata_peak_rss_bytes": sides["strata"]["peak_rss_bytes"], "sides": sides})
print(json.dumps({"benchmark": "cpu_vs_pytorch", "cpu": sys.argv[2], "git": sys.argv[3], "threads": 2,
                  "dtype": "f32", "rounds": max(x["round"] for x in runs), "rows": rows}, indent=1))
