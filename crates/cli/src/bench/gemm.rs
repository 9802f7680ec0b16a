//! `strata bench gemm`: the f32 matrix-multiply roof of this machine as candle reaches it, on the
//! shapes the π0 and VGGT rows multiply (issue 16 reports every row as a fraction of it), and
//! beside it the bf16 roof of strata's own kernel where the CPU has AVX512-BF16
//! (`strata_models::nn::bf16_gemm`: bf16 products, f32 sums, the weight packed once).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{Device, Tensor};
use clap::Args;
use serde_json::json;
use strata_models::nn::bf16_gemm::PackedBf16;

#[derive(Args)]
pub struct GemmBench {
    /// Shapes `MxKxN` (an `[M, K]` activation times the transpose of an `[N, K]` weight, as
    /// `Linear` multiplies); default: π0 mid's prefix MLP and projections, its expert MLP, the
    /// SigLIP MLP and the 600×1024·1024×4096 reference shape of issue 16’s GEMM roof.
    #[arg(long, value_delimiter = ',')]
    shapes: Vec<String>,
    /// Timed calls per shape (the median is reported), after 3 untimed ones.
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Where to write the JSON result.
    #[arg(long, default_value = "bench/results/gemm_cpu.json")]
    out: PathBuf,
}

const DEFAULT_SHAPES: [&str; 5] = [
    "560x512x2048",
    "560x2048x512",
    "512x384x1536",
    "51x256x1024",
    "600x1024x4096",
];

/// Median milliseconds of `[m, k] · [n, k]ᵀ` through candle's matmul (random operands, the
/// transposed weight as `Linear` multiplies), over `runs` calls after `warmup` untimed ones.
pub(super) fn matmul_median_ms(
    m: usize,
    k: usize,
    n: usize,
    warmup: usize,
    runs: usize,
    dev: &Device,
) -> anyhow::Result<f64> {
    let a = Tensor::randn(0f32, 1f32, (m, k), dev)?;
    let wt = Tensor::randn(0f32, 1f32, (n, k), dev)?.t()?;
    let mut ms = Vec::with_capacity(runs);
    for i in 0..warmup + runs {
        dev.synchronize()?;
        let t = Instant::now();
        a.matmul(&wt)?;
        dev.synchronize()?;
        if i >= warmup {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(super::timing::median(&ms))
}

/// [`matmul_median_ms`] through the packed bf16 kernel (the weight packed once, untimed; each
/// call rounds the activation to bf16, as `Linear` does); `None` without AVX512-BF16.
pub(super) fn bf16_median_ms(
    m: usize,
    k: usize,
    n: usize,
    warmup: usize,
    runs: usize,
) -> anyhow::Result<Option<f64>> {
    let a = Tensor::randn(0f32, 1f32, (m, k), &Device::Cpu)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let w = Tensor::randn(0f32, 1f32, (n, k), &Device::Cpu)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let Some(packed) = PackedBf16::pack(&w, n, k, None) else {
        return Ok(None);
    };
    let mut ms = Vec::with_capacity(runs);
    for i in 0..warmup + runs {
        let t = Instant::now();
        std::hint::black_box(packed.matmul(&a, m));
        if i >= warmup {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(Some(super::timing::median(&ms)))
}

fn parse_shape(s: &str) -> anyhow::Result<(usize, usize, usize)> {
    let dims: Vec<usize> = s
        .split('x')
        .map(|d| d.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--shapes: {s:?} is not MxKxN (three positive integers)"))?;
    match dims[..] {
        [m, k, n] if m > 0 && k > 0 && n > 0 => Ok((m, k, n)),
        _ => anyhow::bail!("--shapes: {s:?} is not MxKxN (three positive integers)"),
    }
}

pub fn run(b: GemmBench) -> anyhow::Result<()> {
    let shapes: Vec<String> = if b.shapes.is_empty() {
        DEFAULT_SHAPES.iter().map(|s| s.to_string()).collect()
    } else {
        b.shapes.clone()
    };
    let dev = Device::Cpu;
    let mut rows = Vec::new();
    for s in &shapes {
        let (m, k, n) = parse_shape(s)?;
        let flop = 2.0 * (m * k * n) as f64;
        let median = matmul_median_ms(m, k, n, 3, b.runs.max(1), &dev)?;
        let gflops = flop / (median * 1e-3) / 1e9;
        let mut row = json!({"m": m, "k": k, "n": n, "median_ms": median, "gflop_per_s": gflops});
        let bf16 = bf16_median_ms(m, k, n, 3, b.runs.max(1))?;
        let bf16_line = match bf16 {
            Some(ms) => {
                let g = flop / (ms * 1e-3) / 1e9;
                row["bf16_median_ms"] = json!(ms);
                row["bf16_gflop_per_s"] = json!(g);
                format!("; bf16 {ms:.3} ms, {g:.0} GFLOP/s")
            }
            None => String::new(),
        };
        println!("{m}x{k}x{n}: f32 {median:.3} ms, {gflops:.0} GFLOP/s{bf16_line}");
        rows.push(row);
    }
    let result = json!({
        "benchmark": "gemm_f32",
        "cpu": super::timing::cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "bf16_kernel": strata_models::nn::bf16_gemm::available(),
        "runs": b.runs,
        "shapes": rows,
    });
    super::timing::write_json(&b.out, &result)
}
