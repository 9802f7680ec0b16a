//! `strata bench oft`: one OpenVLA-OFT action chunk (`Oft::predict_action`: both ViTs on both
//! images, projector, proprio token, one bidirectional Llama pass, L1 head) at the mid config,
//! beside the official code (`tools/bench/torch_oft.py`, the `oft` row of
//! `tools/bench/vs_torch.sh`). `--print-config` writes the config both sides build;
//! `--weights` loads the official modules' weights, inputs and actions saved by
//! `torch_oft.py --save` and reports how far strata's actions are from them.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use clap::{Args, ValueEnum};
use serde_json::json;
use strata_models::checkpoint::{num_params, random_tensors, Checkpoint};
use strata_models::oft::{tokens, Oft, OftConfig};
use strata_models::rng::SplitMix64;

use crate::device::DeviceArgs;

use super::timing::*;

/// The OFT bench's sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum OftPreset {
    /// `OftConfig::mid()`: DINOv2 / SigLIP 384 × 6 blocks × 6 heads at 224 px, Llama 512 × 6
    /// × 8 heads (mlp 1376, vocabulary 32,064), LIBERO's action part.
    Mid,
    /// `OftConfig::tiny()`: the `oft_tiny` golden fixture's sizes (42 px), for tests.
    Tiny,
}

#[derive(Args)]
pub struct OftBench {
    /// Model size.
    #[arg(long, value_enum, default_value_t = OftPreset::Mid)]
    preset: OftPreset,
    /// Print the config (OftConfig JSON, the input `torch_oft.py` builds the official modules
    /// from) and exit.
    #[arg(long)]
    print_config: bool,
    /// Prompt length in tokens: BOS, random ids in [3, 29000), then `:` (29901); `predict_action`
    /// appends 29871, the action slots and STOP.
    #[arg(long, default_value_t = 32)]
    prompt_tokens: usize,
    /// Timed runs (the median is reported).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Untimed warm-up runs.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// A safetensors file written by `torch_oft.py --save`: the official state dicts (VLA,
    /// `action_head.*`, `proprio_projector.*`), the inputs (`input.*`) and the official
    /// normalized actions (`output.normalized_actions`). The model and the timed inputs come
    /// from it, and the JSON gets the actions' error against the official ones.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Where to write the JSON result.
    #[arg(long, default_value = "bench/results/oft_cpu_mid.json")]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArgs,
}

fn preset_config(p: OftPreset) -> OftConfig {
    match p {
        OftPreset::Mid => OftConfig::mid(),
        OftPreset::Tiny => OftConfig::tiny(),
    }
}

/// `[m, k] · [k, n]`, `count` times.
type Product = (usize, usize, usize, usize);

fn flop(products: &[Product]) -> f64 {
    products
        .iter()
        .map(|&(m, k, n, c)| 2.0 * (m * k * n * c) as f64)
        .sum()
}

/// The matrix products of one chunk for a prompt of `prompt_len` ids (BOS … `:`), as strata
/// computes it: per image both ViTs' patch embedding and blocks up to the output block
/// (`depth - 1` blocks), the projector over every patch, the proprio projector, the Llama over
/// the whole sequence, the L1 head. `official_extra` adds what the official code also computes
/// and drops: each ViT's last block and `lm_head` over every position.
fn oft_products(cfg: &OftConfig, prompt_len: usize, official_extra: bool) -> Vec<Product> {
    let a = &cfg.action;
    let n_img = a.num_images_in_input;
    let mut out = Vec::new();
    for vit in [&cfg.featurizer, &cfg.fused_featurizer] {
        let (d, p) = (vit.embed_dim, vit.num_patches());
        let t = p + usize::from(vit.class_token) + vit.reg_tokens;
        let hd = d / vit.num_heads;
        let blocks = if official_extra {
            vit.depth
        } else {
            vit.depth - 1
        };
        let c = n_img * blocks;
        out.push((p, 3 * vit.patch_size * vit.patch_size, d, n_img));
        out.extend([
            (t, d, 3 * d, c),
            (t, d, d, c),
            (t, d, vit.mlp_hidden, c),
            (t, vit.mlp_hidden, d, c),
            (t, hd, t, c * vit.num_heads),
            (t, t, hd, c * vit.num_heads),
        ]);
    }
    let llm = &cfg.text_config;
    let (d, v) = (llm.hidden_size, cfg.vision_dim());
    let patches = n_img * cfg.patches_per_image();
    out.extend([
        (patches, v, 4 * v, 1),
        (patches, 4 * v, d, 1),
        (patches, d, d, 1),
    ]);
    if a.use_proprio {
        out.extend([(1, a.proprio_dim, d, 1), (1, d, d, 1)]);
    }
    // predict_action's ids: the prompt, 29871, the action slots, STOP; the patches and the
    // proprio token go in after BOS.
    let s = prompt_len + 1 + a.num_action_tokens() + 1 + cfg.num_patches();
    let (h, kv, hd, l) = (
        llm.num_attention_heads,
        llm.kv_heads(),
        llm.head_dim(),
        llm.num_hidden_layers,
    );
    out.extend([
        (s, d, h * hd, l),
        (s, d, kv * hd, 2 * l),
        (s, h * hd, d, l),
        (s, d, llm.intermediate_size, 2 * l),
        (s, llm.intermediate_size, d, l),
        (s, hd, s, h * l),
        (s, s, hd, h * l),
    ]);
    if official_extra {
        out.push((s, d, llm.vocab_size, 1));
    }
    let chunk = a.num_actions_chunk;
    out.extend([
        (chunk, a.action_dim * d, d, 1),
        (chunk, d, d, a.num_head_blocks),
        (chunk, d, a.action_dim, 1),
    ]);
    out
}

/// What one chunk is computed from.
struct Inputs {
    prompt: Vec<u32>,
    pixel_values: Tensor,
    proprio: Tensor,
}

/// Seeded random inputs: BOS + ids in [3, 29000) + `:`, N(0, 1) pixel values (both backbones'
/// normalized images), proprio in [-1, 1] (BOUNDS_Q99-normalized).
fn random_inputs(cfg: &OftConfig, prompt_len: usize, dev: &Device) -> anyhow::Result<Inputs> {
    anyhow::ensure!(
        prompt_len >= 2,
        "--prompt-tokens {prompt_len}: a prompt holds BOS and ':' at least"
    );
    let mut rng = SplitMix64::new(17);
    let mut prompt = vec![tokens::BOS];
    prompt.extend((0..prompt_len - 2).map(|_| 3 + (rng.next_u64() % (29_000 - 3)) as u32));
    prompt.push(29_901);
    let n = cfg.action.num_images_in_input;
    let s = cfg.featurizer.img_size;
    let numel = 6 * n * s * s;
    let pixels: Vec<f32> = (0..numel).map(|_| rng.normal() as f32).collect();
    let proprio: Vec<f32> = (0..cfg.action.proprio_dim)
        .map(|_| (2.0 * rng.uniform() - 1.0) as f32)
        .collect();
    Ok(Inputs {
        prompt,
        pixel_values: Tensor::from_vec(pixels, (1, 6 * n, s, s), dev)?,
        proprio: Tensor::from_vec(proprio, (1, cfg.action.proprio_dim), dev)?,
    })
}

/// The inputs `torch_oft.py --save` stored (`input.prompt_ids` `[1, L]` i64, `input.pixel_values`,
/// `input.proprio`).
fn saved_inputs(ckpt: &Checkpoint, dev: &Device) -> anyhow::Result<Inputs> {
    let get = |name: &str| -> anyhow::Result<Tensor> {
        ckpt.var_builder(DType::F32, dev)
            .get_unchecked(name)
            .with_context(|| format!("{}: no {name}", ckpt.path().display()))
    };
    let ids = get("input.prompt_ids")?.to_dtype(DType::F64)?;
    let prompt = ids
        .flatten_all()?
        .to_vec1::<f64>()?
        .into_iter()
        .map(|x| x as u32)
        .collect();
    Ok(Inputs {
        prompt,
        pixel_values: get("input.pixel_values")?,
        proprio: get("input.proprio")?,
    })
}

pub(super) fn run(b: OftBench) -> anyhow::Result<()> {
    let cfg = preset_config(b.preset);
    if b.print_config {
        println!("{}", serde_json::to_string_pretty(&cfg)?);
        return Ok(());
    }
    let dev = b.device.open()?;
    let spec = Oft::used_params(&cfg)?;
    let rss_before = status_bytes("VmRSS:");
    let t0 = Instant::now();
    let (model, inputs, expected, ckpt) = match &b.weights {
        Some(path) => {
            let ckpt = Checkpoint::open(path)?;
            let model = Oft::from_checkpoint(
                &cfg,
                &ckpt,
                Default::default(),
                b.device.model_dtype(),
                &dev,
                &["input.", "output."],
            )?;
            let inputs = saved_inputs(&ckpt, &dev)?;
            let expected = ckpt
                .var_builder(DType::F32, &dev)
                .get_unchecked("output.normalized_actions")?;
            (model, inputs, Some(expected), Some(ckpt))
        }
        None => {
            // Seeded host weights (the same model on every device), cast and moved.
            let weights = random_tensors(&spec, 0.02, 0, DType::F32, &Device::Cpu)?;
            let model = Oft::new(
                &cfg,
                VarBuilder::from_tensors(weights, b.device.model_dtype(), &dev),
            )?;
            let inputs = random_inputs(&cfg, b.prompt_tokens, &dev)?;
            (model, inputs, None, None)
        }
    };
    drop(ckpt);
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let prompts = [inputs.prompt.clone()];
    let chunk = || -> anyhow::Result<Tensor> {
        let out =
            model.predict_action(&prompts, &inputs.pixel_values, Some(&inputs.proprio), None)?;
        Ok(out.normalized_actions)
    };

    // The official actions, once and untimed.
    let check = match &expected {
        Some(want) => {
            let got = chunk()?.to_dtype(DType::F32)?;
            anyhow::ensure!(
                got.dims() == want.dims(),
                "actions {:?}, the saved ones {:?}",
                got.dims(),
                want.dims()
            );
            let max_abs = (&got - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
            let scale = want.abs()?.max_all()?.to_scalar::<f32>()?;
            Some(json!({
                "weights": b.weights.as_ref().map(|p| p.display().to_string()),
                "max_abs_err": max_abs,
                "max_abs_expected": scale,
                "max_rel_err": max_abs / scale,
                "strata_normalized_actions": got.flatten_all()?.to_vec1::<f32>()?,
            }))
        }
        None => None,
    };

    let total = b.warmup + b.runs;
    let bar = progress(total, "oft chunk");
    let mut chunk_ms = Vec::with_capacity(b.runs);
    for i in 0..total {
        dev.synchronize()?;
        let t0 = Instant::now();
        touch(&chunk()?)?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if i >= b.warmup {
            chunk_ms.push(ms);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let prompt_len = inputs.prompt.len();
    let gflop = flop(&oft_products(&cfg, prompt_len, false)) / 1e9;
    let official_gflop = flop(&oft_products(&cfg, prompt_len, true)) / 1e9;
    let med = median(&chunk_ms);
    let result = json!({
        "benchmark": "oft_predict_action",
        "device": b.device.device.to_string(),
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "preset": format!("{:?}", b.preset).to_lowercase(),
        "config": cfg,
        "parameters": num_params(&spec),
        "batch": 1,
        "prompt_tokens": prompt_len,
        "llm_sequence": prompt_len + 1 + cfg.action.num_action_tokens() + 1 + cfg.num_patches(),
        "weights": if b.weights.is_some() { "torch_oft.py --save" } else { "random (seed 0, std 0.02)" },
        "warmup_runs": b.warmup,
        "runs": b.runs,
        "chunk_median_ms": med,
        "chunk_ms": chunk_ms,
        "matmul_gflop": gflop,
        "official_matmul_gflop": official_gflop,
        "gflop_per_s": gflop / (med / 1e3),
        "load_ms": load_ms,
        "rss_before_load_bytes": rss_before,
        "peak_rss_bytes": peak_rss_bytes(),
        "check_against_official": check,
    });
    write_json(&b.out, &result)?;
    println!(
        "oft ({:?}): chunk {:.1} ms (median of {}) | {:.1} GFLOP, {:.1} GFLOP/s | peak RSS {:.0} MiB{} -> {}",
        b.preset,
        med,
        b.runs,
        gflop,
        gflop / (med / 1e3),
        peak_rss_bytes().unwrap_or(0) as f64 / (1 << 20) as f64,
        match &result["check_against_official"]["max_rel_err"] {
            serde_json::Value::Null => String::new(),
            e => format!(" | max rel err vs official {e}"),
        },
        b.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mid chunk's products: S = 32 + 1 + 56 + 1 + 513 = 603 Llama positions; the official
    /// code also runs each ViT's last block and `lm_head`.
    #[test]
    fn mid_products() {
        let cfg = OftConfig::mid();
        let ours = flop(&oft_products(&cfg, 32, false));
        let official = flop(&oft_products(&cfg, 32, true));
        let lm_head = 2.0 * 603.0 * 512.0 * 32_064.0;
        let last_blocks = 2.0
            * 2.0
            * (261.0 * 384.0 * (4.0 * 384.0 + 2.0 * 1536.0) + 2.0 * 261.0 * 261.0 * 384.0)
            + 2.0
                * 2.0
                * (256.0 * 384.0 * (4.0 * 384.0 + 2.0 * 1434.0) + 2.0 * 256.0 * 256.0 * 384.0);
        assert!(((official - ours) - lm_head - last_blocks).abs() < 1.0);
        assert!((45e9..60e9).contains(&ours), "{ours}");
    }
}
