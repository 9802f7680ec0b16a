//! `strata bench strata`: the paper's efficiency table — base π0, π0 + adapters with precomputed
//! geometry, VGGT, cache miss, cache hit, amortized over an episode.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use clap::Args;
use serde_json::json;
use strata_models::checkpoint::num_params;
use strata_models::pi0::Pi0;
use strata_models::vggt::Aggregator;
use strata_vla::random::{RandomStrata, WeightSource};
use strata_vla::{Route, StrataPolicy};

use crate::device::DeviceArgs;

use super::timing::*;
use super::SizePreset;

#[derive(Args)]
pub struct StrataBench {
    /// `mid` (the π0 bench's mid π0, VGGT embed 384 × depth 4, adapters after {1, 3, 5}) or
    /// `full` (π0 = SigLIP So400m + gemma_2b + gemma_300m expert, official config; VGGT-1B
    /// aggregator; three adapters after {2, 8, 13} with D_s 512; router).
    #[arg(long, value_enum, default_value_t = SizePreset::Mid)]
    preset: SizePreset,
    /// Random weights (N(0, 0.02²)): the only source here, so no checkpoint is needed. With
    /// `--preset full` (required there) they are drawn on the device, in the model dtype.
    #[arg(long)]
    random_weights: bool,
    /// Timed runs per row (median and p90 are reported); default 3 on the CPU, 20 on CUDA.
    #[arg(long)]
    runs: Option<usize>,
    /// Untimed warm-up runs per row; default 1 on the CPU, 3 on CUDA.
    #[arg(long)]
    warmup: Option<usize>,
    /// Where to write the JSON result (a markdown table is written beside it, `.md`); default
    /// `bench/results/strata_<cpu|cuda>_<preset>[_<dtype>].json`.
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArgs,
}

pub(super) fn run(b: StrataBench) -> anyhow::Result<()> {
    use crate::demo::{demo_tokens, episode, inputs_for, raw_views, scene};
    use strata_vla::expert::GeometryExpert;
    let full = b.preset == SizePreset::Full;
    if full && !b.random_weights {
        anyhow::bail!(
            "--preset full needs --random-weights (π0 + VGGT-1B drawn on the device; this bench loads no checkpoint)"
        );
    }
    let dev = b.device.open()?;
    let dtype = b.device.dtype;
    let cuda = !dev.is_cpu();
    let runs = b.runs.unwrap_or(if cuda { 20 } else { 3 }).max(1);
    let warmup = b.warmup.unwrap_or(if cuda { 3 } else { 1 });
    let out_path = b.out.clone().unwrap_or_else(|| {
        let suffix = if dtype == DType::F32 {
            String::new()
        } else {
            format!("_{}", b.device.dtype_name())
        };
        PathBuf::from(format!(
            "bench/results/strata_{}_{}{suffix}.json",
            if cuda { "cuda" } else { "cpu" },
            b.preset
        ))
    });
    let spec = if full {
        RandomStrata::full()
    } else {
        RandomStrata::mid()
    };
    let mut memory = MemoryLog::default();
    memory.snapshot(&dev, "before_build");
    MemoryLog::reset_peak(&dev);
    let t0 = Instant::now();
    // Full size: drawn on the device in `dtype` (4.2 B numbers never pass through the host).
    // Mid: the seeded host weights of earlier runs, cast and moved.
    let source = if full {
        WeightSource::Device
    } else {
        WeightSource::Host
    };
    let mut policy = StrataPolicy::random_on(&spec, source, dtype, &dev)?;
    dev.synchronize()?;
    let build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let build_peak = MemoryLog::peak(&dev);
    memory.snapshot(&dev, "after_build");
    let params = num_params(&Pi0::used_params(&spec.pi0)?)
        + num_params(&Aggregator::param_spec(&spec.vggt)?)
        + spec.strata.num_params();
    eprintln!(
        "strata bench ({}, {}, {}): {:.2} B parameters built in {:.1} s; {warmup} warm-up + {runs} timed runs per row",
        b.preset,
        b.device.device,
        b.device.dtype_name(),
        params as f64 / 1e9,
        build_ms / 1e3
    );

    // Inputs are prepared on the host, as a server receives them; the models move them.
    let host = Device::Cpu;
    let tokens = demo_tokens(spec.pi0.vocab_size);
    let state = Tensor::zeros((1, spec.pi0.max_state_dim), DType::F32, &host)?;
    let noise = Tensor::randn(
        0f32,
        1f32,
        (1, spec.pi0.chunk_size, spec.pi0.max_action_dim),
        &host,
    )?;
    let frames = scene((60, 60), false);
    let inputs = inputs_for(&frames, &spec.pi0, &tokens, &state)?;
    let views = raw_views(&frames);
    let geo_views = vec![views[0].clone(), views[1].clone()];
    let episode_frames = episode();
    let bar = progress(
        7 * (warmup + runs) + episode_frames.len(),
        "strata efficiency table",
    );
    let mut peaks = serde_json::Map::new();
    // Each row: synchronise, time, synchronise again before reading the clock (CUDA kernels run
    // asynchronously; on the CPU both are no-ops), peak memory of the row.
    let mut timed =
        |row: &str, f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<Vec<f64>> {
            MemoryLog::reset_peak(&dev);
            let mut out = Vec::new();
            for i in 0..warmup + runs {
                dev.synchronize()?;
                let t = Instant::now();
                f()?;
                dev.synchronize()?;
                if i >= warmup {
                    out.push(t.elapsed().as_secs_f64() * 1e3);
                }
                bar.inc(1);
            }
            peaks.insert(row.into(), MemoryLog::peak(&dev));
            Ok(out)
        };
    let pi0 = policy.pi0().clone();
    let base = timed("base_pi0", &mut || {
        touch(&pi0.sample_actions(&inputs, &noise, None)?.actions)?;
        Ok(())
    })?;
    let expert = policy.expert().clone();
    let vggt_ms = timed("vggt", &mut || {
        touch(&expert.encode_views(&geo_views)?)?;
        Ok(())
    })?;
    // The aggregator alone, on views already resized to 518² and moved to the device (the
    // row above includes the host-side Pillow-bicubic resize, as a cache miss does).
    let prepared = {
        let p = geo_views
            .iter()
            .map(|v| expert.prepare(&v.unsqueeze(0)?))
            .collect::<strata_models::Result<Vec<_>>>()?;
        Tensor::cat(&p, 1)?.to_device(&dev)?
    };
    let aggregator_ms = timed("vggt_aggregator", &mut || {
        touch(&expert.memory(&prepared)?)?;
        Ok(())
    })?;
    let mut miss_steps = Vec::new();
    let miss = timed("miss", &mut || {
        policy.reset();
        miss_steps.push(policy.step(&inputs, &views, &noise)?.telemetry);
        Ok(())
    })?;
    let mut hit_steps = Vec::new();
    let hit = timed("hit", &mut || {
        hit_steps.push(policy.step(&inputs, &views, &noise)?.telemetry);
        Ok(())
    })?;
    if hit_steps.iter().any(|t| t.route != Route::Hit)
        || miss_steps.iter().any(|t| t.route != Route::Miss)
    {
        anyhow::bail!(
            "the benchmark frames did not route as planned (router gate below tau_route?)"
        );
    }
    // Adapters with precomputed geometry = a timed hit step without router and cache lookup
    // (its stage times are read after device synchronisation).
    let ga_only: Vec<f64> = hit_steps
        .iter()
        .skip(warmup)
        .map(|t| t.latency_ms.vision + t.latency_ms.prefix + t.latency_ms.denoise)
        .collect();
    let stage = |steps: &[strata_vla::policy::StepTelemetry]| {
        let pick = |f: fn(&strata_vla::policy::StageMs) -> f64| {
            summary(
                &steps
                    .iter()
                    .skip(warmup)
                    .map(|t| f(&t.latency_ms))
                    .collect::<Vec<_>>(),
            )
        };
        json!({
            "vision": pick(|l| l.vision), "router": pick(|l| l.router),
            "geometry": pick(|l| l.geometry), "prefix": pick(|l| l.prefix),
            "denoise": pick(|l| l.denoise),
        })
    };
    let (miss_stages, hit_stages) = (stage(&miss_steps), stage(&hit_steps));
    MemoryLog::reset_peak(&dev);
    policy.reset();
    let mut episode_ms = Vec::new();
    let mut routes = Vec::new();
    for frames in &episode_frames {
        let inputs = inputs_for(frames, &spec.pi0, &tokens, &state)?;
        dev.synchronize()?;
        let t = Instant::now();
        let out = policy.step(&inputs, &raw_views(frames), &noise)?;
        dev.synchronize()?;
        episode_ms.push(t.elapsed().as_secs_f64() * 1e3);
        routes.push(out.telemetry.route);
        bar.inc(1);
    }
    peaks.insert("episode".into(), MemoryLog::peak(&dev));
    bar.finish_and_clear();
    memory.snapshot(&dev, "after_bench");
    let st = policy.cache_stats().clone();
    let base_med = median(&base);
    let amortized = episode_ms.iter().sum::<f64>() / episode_ms.len() as f64;
    let p90 = |xs: &[f64]| summary(xs)["p90"].as_f64().unwrap_or(f64::NAN);
    let n_ep = episode_frames.len();
    let rows = [
        (
            "π0 per chunk (prefix + 10 Euler steps)",
            median(&base),
            p90(&base),
        ),
        (
            "π0 + 3 GAs, precomputed geometry",
            median(&ga_only),
            p90(&ga_only),
        ),
        (
            "VGGT alone (2 views, 518²)",
            median(&vggt_ms),
            p90(&vggt_ms),
        ),
        (
            "VGGT aggregator only (views resized, on device)",
            median(&aggregator_ms),
            p90(&aggregator_ms),
        ),
        (
            "cache miss (router + VGGT + GAs + π0)",
            median(&miss),
            p90(&miss),
        ),
        (
            "cache hit (router + dHash + GAs + π0)",
            median(&hit),
            p90(&hit),
        ),
        (
            &*format!("amortized over the {n_ep}-step episode (mean)"),
            amortized,
            p90(&episode_ms),
        ),
    ];
    let mut md =
        String::from("| configuration | median ms | p90 ms | vs π0 |\n|---|---:|---:|---:|\n");
    for (name, ms, p) in &rows {
        md.push_str(&format!(
            "| {name} | {ms:.1} | {p:.1} | {:+.1}% |\n",
            100.0 * (ms / base_med - 1.0)
        ));
    }
    let where_ = if cuda {
        format!(
            "{} ({})",
            b.device.device,
            gpu_name().unwrap_or_else(|| "CUDA".into())
        )
    } else {
        format!("CPU, {} threads", candle_core::utils::get_num_threads())
    };
    md.push_str(&format!(
        "\nEpisode: {} steps, hit rate {:.0}%, write rate {:.0}% (of {} geometry-active steps), skip rate {:.0}%, peak entries {}, resident {:.1} MiB. {where_}, {}, {} preset ({:.2} B parameters), random weights; {runs} timed runs per row after {warmup} warm-up, p90 of the episode row over its steps.\n",
        st.steps, 100.0 * st.hit_rate(), 100.0 * st.write_rate(), st.active_steps, 100.0 * st.skip_rate(), st.peak_entries,
        st.resident_bytes as f64 / (1 << 20) as f64, b.device.dtype_name(), b.preset, params as f64 / 1e9
    ));
    let memory_json = memory.into_map();
    let result = json!({
        "benchmark": "strata_efficiency",
        "preset": b.preset,
        "device": b.device.device.to_string(),
        "gpu": if cuda { gpu_name() } else { None },
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "weights": if full { "random, drawn on the device" } else { "random (seeded, host)" },
        "parameters": params,
        "build_ms": build_ms,
        "pi0": spec.pi0,
        "vggt": spec.vggt,
        "strata": spec.strata,
        "warmup_runs": warmup,
        "runs": runs,
        "timing": "wall clock between device synchronisations (Device::synchronize before starting and before reading the clock); stage times of steps likewise",
        "base_pi0_ms": base,
        "ga_precomputed_ms": ga_only,
        "vggt_ms": vggt_ms,
        "vggt_aggregator_ms": aggregator_ms,
        "miss_ms": miss,
        "hit_ms": hit,
        "miss_stage_ms": miss_stages,
        "hit_stage_ms": hit_stages,
        "episode_step_ms": episode_ms,
        "episode_routes": routes,
        "summary_ms": {
            "base_pi0": summary(&base), "ga_precomputed": summary(&ga_only),
            "vggt": summary(&vggt_ms), "vggt_aggregator": summary(&aggregator_ms),
            "miss": summary(&miss), "hit": summary(&hit), "episode_step": summary(&episode_ms),
        },
        "medians_ms": rows.iter().map(|(n, m, p)| json!({"row": n, "median_ms": m, "p90_ms": p})).collect::<Vec<_>>(),
        "amortized_ms": amortized,
        "cache": st,
        "hit_rate": st.hit_rate(),
        "write_rate": st.write_rate(),
        "skip_rate": st.skip_rate(),
        "memory": {
            "method": memory_method(&dev),
            "snapshots": memory_json,
            "build_peak": build_peak,
            "row_peaks": peaks,
        },
        "peak_rss_bytes": peak_rss_bytes(),
    });
    write_json(&out_path, &result)?;
    let md_path = out_path.with_extension("md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    print!("{md}");
    println!("-> {} and {}", out_path.display(), md_path.display());
    Ok(())
}
