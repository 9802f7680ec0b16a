"""Summarizes vs_torch.sh's runs (JSONL) into one JSON: per row, each side's per-run times, the
median over rounds, peak RSS, the ratio strata / PyTorch (< 1: strata is faster) of the medians
and the median of the per-round ratios, the row's matrix-product FLOPs and the fraction of the
machine's GEMM roof each side reaches (f32; the *_bf16 rows: strata's bf16 kernel's).
Usage: python summarize_vs_torch.py RUNS_JSONL CPU_MODEL GIT_REV [GEMM_JSON...] > OUT.json"""
import json, statistics, sys

runs = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
WHAT = {
    "vggt": "VGGT aggregator forward: embed 384, 6 heads, DINO depth 4 + trunk depth 4, 518², 2 views "
            "(per run: median of 3 after 1 warm-up)",
    "pi0": "π0 mid chunk: SigLIP 384×6, Gemma 512×6, expert 256×6, 2 cameras, 48 tokens, chunk 50, "
           "prefix + 10 Euler steps (per run: median of 5 after 1 warm-up)",
    "train": "π0 mid full fine-tuning step, batch 4: forward + backward + clip + AdamW "
             "(per run: median of 5 after 1 warm-up)",
    "oft": "OpenVLA-OFT mid chunk (predict_action, B=1): DINOv2 + SigLIP 384×6, 6 heads, 224 px, 2 images, "
           "Llama 512×6, 8 heads (mlp 1376, vocab 32064), 32-token prompt + 56 action slots + proprio "
           "token, L1 head (per run: median of 5 after 1 warm-up)",
    "oft_trim": "the oft row with PyTorch's side run by torch_oft.py --drop-unused: the official modules "
                "without each ViT's last block and lm_head (work predict_action drops, which strata skips)",
    "vggt_bf16": "the vggt row in bf16: PyTorch under torch.autocast('cpu', torch.bfloat16), strata "
                 "--dtype bf16 (bf16 products with f32 sums in every Linear, f32 elsewhere)",
    "pi0_bf16": "the pi0 row in bf16: PyTorch under torch.autocast('cpu', torch.bfloat16), strata "
                "--dtype bf16 (bf16 products with f32 sums in every Linear, f32 elsewhere)",
}


def mm(m, k, n, count=1):
    return 2.0 * m * k * n * count


def vit_block(tokens, width, mlp, heads, head_dim, keys=None):
    keys = tokens if keys is None else keys
    return (mm(tokens, width, width, 4) + mm(tokens, width, mlp, 2)
            + mm(tokens, head_dim, keys, heads) + mm(tokens, keys, head_dim, heads))


def gemma_layer(tokens, keys, width, mlp, heads, kv_heads, head_dim):
    return (mm(tokens, width, heads * head_dim, 2) + mm(tokens, width, kv_heads * head_dim, 2)
            + mm(tokens, width, mlp, 3) + mm(tokens, head_dim, keys, heads) + mm(tokens, keys, head_dim, heads))


def pi0_flops(cameras=2, lang=48, chunk=50, steps=10, batch=1, train=False):
    """Matrix-product FLOPs of the π0 mid config (`strata bench pi0`): SigLIP (patch embedding,
    6 blocks, projector), the Gemma prefix, the expert; training counts the backward as twice the
    forward (input and weight gradients)."""
    patches = 256
    siglip = mm(patches, 588, 384) + 6 * vit_block(patches, 384, 1536, 6, 64) + mm(patches, 384, 512)
    lp, ls = cameras * patches + lang, chunk + 1
    suffix_embed = mm(1, 32, 256) + mm(chunk, 32, 256) + mm(chunk, 512, 256) + mm(chunk, 256, 256) + mm(chunk, 256, 32)
    if train:
        layers = 6 * (gemma_layer(lp, lp + ls, 512, 2048, 8, 1, 64) + gemma_layer(ls, lp + ls, 256, 1024, 8, 1, 64))
        return 3 * batch * (cameras * siglip + layers + suffix_embed)
    prefix = cameras * siglip + 6 * gemma_layer(lp, lp, 512, 2048, 8, 1, 64)
    denoise = steps * (suffix_embed + 6 * gemma_layer(ls, lp + ls, 256, 1024, 8, 1, 64))
    return batch * (prefix + denoise)


def vggt_flops(views=2, img=518, embed=384, heads=6, dino=4, trunk=4):
    """Matrix-product FLOPs of the aggregator: DINO patch embed + blocks per view (1 cls + 4
    register tokens), then frame (per view) and global (all views) blocks over 5 special + patch
    tokens."""
    p = (img // 14) ** 2
    hd = embed // heads
    t = p + 5
    dino_f = views * (mm(p, 588, embed) + dino * vit_block(t, embed, 4 * embed, heads, hd))
    frame = views * trunk * vit_block(t, embed, 4 * embed, heads, hd)
    glob = trunk * vit_block(views * t, embed, 4 * embed, heads, hd)
    return dino_f + frame + glob


FLOPS = {"vggt": vggt_flops(), "pi0": pi0_flops(), "train": pi0_flops(batch=4, train=True)}
# oft: `strata bench oft` counts its own products (matmul_gflop: ViT blocks up to the output block,
# no lm_head; official_matmul_gflop adds what the official code also computes and drops).


def run_ms(r):
    res = r["result"]
    if r["side"] == "pytorch":
        return res["median_ms"]
    return res[{"vggt": "median_ms", "pi0": "chunk_median_ms", "train": "step_median_ms",
                "oft": "chunk_median_ms", "oft_trim": "chunk_median_ms"}[base_row(r["row"])]]


def base_row(row):
    """The row a bf16 row repeats (same work and FLOPs, another precision)."""
    return row.removesuffix("_bf16")


gemm = [json.load(open(p)) for p in sys.argv[4:]]
roof = max((s["gflop_per_s"] for g in gemm for s in g["shapes"]), default=None)
# strata's bf16 kernel on the same shapes, where the CPU has AVX512-BF16: the bf16 rows' roof.
roof_bf16 = max((s["bf16_gflop_per_s"] for g in gemm for s in g["shapes"] if "bf16_gflop_per_s" in s),
                default=None)
rows = []
for row in [r for r in WHAT if any(x["row"] == r for x in runs)]:
    sides, by_round = {}, {}
    for side in ("pytorch", "strata"):
        rs = [x for x in runs if x["row"] == row and x["side"] == side]
        by_round[side] = {x["round"]: run_ms(x) for x in rs}
        sides[side] = {
            "runs_ms": [run_ms(x) for x in rs],
            "median_ms": statistics.median(run_ms(x) for x in rs),
            "peak_rss_bytes": max(x["peak_rss_bytes"] for x in rs),
            "details": [x["result"] for x in rs],
        }
    p, s = sides["pytorch"]["median_ms"], sides["strata"]["median_ms"]
    # Both sides of a round run back to back, so their ratio sees the same machine speed: the
    # median of the per-round ratios is the less drift-prone summary on a VM whose speed wanders.
    paired = [by_round["strata"][k] / by_round["pytorch"][k]
              for k in sorted(by_round["pytorch"]) if k in by_round["strata"]]
    extra = {}
    if row.startswith("oft"):
        configs = [x["result"]["config"] for x in runs if x["row"].startswith("oft")]
        if any(c != configs[0] for c in configs):
            sys.exit("summarize_vs_torch.py: the oft runs were not all built at the same config")
        strata_res = sides["strata"]["details"][0]
        gf = strata_res["matmul_gflop"]
        extra = {"config": configs[0], "official_matmul_gflop": strata_res["official_matmul_gflop"],
                 "numeric_check": next((x["result"]["check_against_official"] for x in runs
                                        if x["row"] == "oft" and x["side"] == "check"), None)}
    else:
        gf = FLOPS[base_row(row)] / 1e9
    bf16 = row.endswith("_bf16")
    row_roof = roof_bf16 if bf16 else roof
    frac = (lambda ms: gf / (ms / 1e3) / row_roof) if row_roof else (lambda ms: None)
    rows.append({"row": row, "what": WHAT[row], "dtype": "bf16" if bf16 else "f32",
                 "roof_gflop_per_s": row_roof, "pytorch_median_ms": p, "strata_median_ms": s,
                 "ratio": s / p, "paired_ratios": paired, "paired_ratio_median": statistics.median(paired),
                 "pytorch_peak_rss_bytes": sides["pytorch"]["peak_rss_bytes"],
                 "strata_peak_rss_bytes": sides["strata"]["peak_rss_bytes"], "gemm_gflop": gf,
                 "pytorch_roof_fraction": frac(p), "strata_roof_fraction": frac(s), **extra, "sides": sides})
print(json.dumps({"benchmark": "cpu_vs_pytorch", "cpu": sys.argv[2], "git": sys.argv[3], "threads": 2,
                  "dtype": "f32, and bf16 in the *_bf16 rows", "rounds": max(x["round"] for x in runs),
                  "gemm_roof_gflop_per_s": roof, "bf16_gemm_roof_gflop_per_s": roof_bf16,
                  "gemm_roof_runs": gemm, "rows": rows}, indent=1))
