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
use strata_models::pi0::{Pi0Config, Pi0Inputs};
use strata_models::vggt::Aggregator;
use strata_vla::expert::GeometryExpert;
use strata_vla::policy::{StageMs, StepTelemetry};
use strata_vla::random::{RandomStrata, WeightSource};
use strata_vla::{CacheStats, GeometryEncoder, Route, StrataPolicy};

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

/// The table: build the model, time each row, play the episode, write the JSON and Markdown.
pub(super) fn run(b: StrataBench) -> anyhow::Result<()> {
    let full = b.preset == SizePreset::Full;
    if full && !b.random_weights {
        anyhow::bail!(
            "--preset full needs --random-weights (π0 + VGGT-1B drawn on the device; this bench loads no checkpoint)"
        );
    }
    let dev = b.device.open()?;
    let cuda = !dev.is_cpu();
    let runs = b.runs.unwrap_or(if cuda { 20 } else { 3 }).max(1);
    let warmup = b.warmup.unwrap_or(if cuda { 3 } else { 1 });
    let out_path = b.out.clone().unwrap_or_else(|| default_out(&b, cuda));
    let mut memory = MemoryLog::default();
    let mut built = build(&b, full, &dev, &mut memory)?;
    eprintln!(
        "strata bench ({}, {}, {}): {:.2} B parameters built in {:.1} s; {warmup} warm-up + {runs} timed runs per row",
        b.preset,
        b.device.device,
        b.device.dtype_name(),
        built.params as f64 / 1e9,
        built.build_ms / 1e3
    );
    let scene = Scene::new(&built.spec)?;
    let episode_frames = crate::demo::episode();
    let mut timer = Timer {
        dev: &dev,
        warmup,
        runs,
        bar: progress(
            7 * (warmup + runs) + episode_frames.len(),
            "strata efficiency table",
        ),
        peaks: serde_json::Map::new(),
    };
    let rows = time_rows(&mut built.policy, &scene, &dev, &mut timer)?;
    let (episode_ms, routes) = play_episode(
        &mut built.policy,
        &built.spec.pi0,
        &scene,
        &episode_frames,
        &mut timer,
    )?;
    timer.bar.finish_and_clear();
    memory.snapshot(&dev, "after_bench");
    let st = built.policy.cache_stats().clone();
    let table = table_rows(&rows, &episode_ms);
    let md = markdown(&b, &built, &st, &table, cuda, runs, warmup);
    let result = json!({
        "benchmark": "strata_efficiency",
        "preset": b.preset,
        "device": b.device.device.to_string(),
        "gpu": if cuda { gpu_name() } else { None },
        "cpu": cpu_model(),
        "threads": candle_core::utils::get_num_threads(),
        "dtype": b.device.dtype_name(),
        "weights": if full { "random, drawn on the device" } else { "random (seeded, host)" },
        "parameters": built.params,
        "build_ms": built.build_ms,
        "pi0": built.spec.pi0,
        "vggt": built.spec.vggt,
        "strata": built.spec.strata,
        "warmup_runs": warmup,
        "runs": runs,
        "timing": "wall clock between device synchronisations (Device::synchronize before starting and before reading the clock); stage times of steps likewise",
        "base_pi0_ms": rows.base,
        "ga_precomputed_ms": rows.ga_only,
        "vggt_ms": rows.vggt,
        "vggt_aggregator_ms": rows.aggregator,
        "miss_ms": rows.miss,
        "hit_ms": rows.hit,
        "miss_stage_ms": stage_summaries(&rows.miss_steps, warmup),
        "hit_stage_ms": stage_summaries(&rows.hit_steps, warmup),
        "episode_step_ms": episode_ms,
        "episode_routes": routes,
        "summary_ms": {
            "base_pi0": summary(&rows.base), "ga_precomputed": summary(&rows.ga_only),
            "vggt": summary(&rows.vggt), "vggt_aggregator": summary(&rows.aggregator),
            "miss": summary(&rows.miss), "hit": summary(&rows.hit), "episode_step": summary(&episode_ms),
        },
        "medians_ms": table.iter().map(|(n, m, p)| json!({"row": n, "median_ms": m, "p90_ms": p})).collect::<Vec<_>>(),
        "amortized_ms": table[6].1,
        "cache": st,
        "hit_rate": st.hit_rate(),
        "write_rate": st.write_rate(),
        "skip_rate": st.skip_rate(),
        "memory": {
            "method": memory_method(&dev),
            "snapshots": memory.into_map(),
            "build_peak": built.build_peak,
            "row_peaks": timer.peaks,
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

/// `bench/results/strata_<cpu|cuda>_<preset>[_<dtype>].json`.
fn default_out(b: &StrataBench, cuda: bool) -> PathBuf {
    let suffix = if b.device.dtype == DType::F32 {
        String::new()
    } else {
        format!("_{}", b.device.dtype_name())
    };
    PathBuf::from(format!(
        "bench/results/strata_{}_{}{suffix}.json",
        if cuda { "cuda" } else { "cpu" },
        b.preset
    ))
}

/// The random-weight StrataVLA of the preset, and what building it took.
struct Built {
    spec: RandomStrata,
    policy: StrataPolicy<GeometryEncoder>,
    params: usize,
    build_ms: f64,
    build_peak: serde_json::Value,
}

fn build(
    b: &StrataBench,
    full: bool,
    dev: &Device,
    memory: &mut MemoryLog,
) -> anyhow::Result<Built> {
    let spec = if full {
        RandomStrata::full()
    } else {
        RandomStrata::mid()
    };
    memory.snapshot(dev, "before_build");
    MemoryLog::reset_peak(dev);
    let t0 = Instant::now();
    // Full size: drawn on the device in `dtype` (4.2 B numbers never pass through the host).
    // Mid: the seeded host weights of earlier runs, cast and moved.
    let source = if full {
        WeightSource::Device
    } else {
        WeightSource::Host
    };
    let policy = StrataPolicy::random_on(&spec, source, b.device.model_dtype(), dev)?;
    dev.synchronize()?;
    let build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let build_peak = MemoryLog::peak(dev);
    memory.snapshot(dev, "after_build");
    let params = num_params(&Pi0::used_params(&spec.pi0)?)
        + num_params(&Aggregator::param_spec(&spec.vggt)?)
        + spec.strata.num_params();
    Ok(Built {
        spec,
        policy,
        params,
        build_ms,
        build_peak,
    })
}

/// The observation every row sees, prepared on the host as a server receives it (the models
/// move it).
struct Scene {
    tokens: (Tensor, Tensor),
    state: Tensor,
    noise: Tensor,
    inputs: Pi0Inputs,
    views: Vec<Tensor>,
}

impl Scene {
    fn new(spec: &RandomStrata) -> anyhow::Result<Self> {
        use crate::demo::{demo_tokens, inputs_for, raw_views, scene};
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
        Ok(Self {
            tokens,
            state,
            noise,
            inputs,
            views,
        })
    }

    /// The two views the geometry expert reads.
    fn geo_views(&self) -> Vec<Tensor> {
        vec![self.views[0].clone(), self.views[1].clone()]
    }
}

/// Times a row: `warmup` untimed then `runs` timed calls, each between device
/// synchronisations (CUDA kernels run asynchronously; on the CPU both are no-ops), and the
/// row's peak memory.
struct Timer<'a> {
    dev: &'a Device,
    warmup: usize,
    runs: usize,
    bar: indicatif::ProgressBar,
    peaks: serde_json::Map<String, serde_json::Value>,
}

impl Timer<'_> {
    fn time(
        &mut self,
        row: &str,
        f: &mut dyn FnMut() -> anyhow::Result<()>,
    ) -> anyhow::Result<Vec<f64>> {
        MemoryLog::reset_peak(self.dev);
        let mut out = Vec::new();
        for i in 0..self.warmup + self.runs {
            self.dev.synchronize()?;
            let t = Instant::now();
            f()?;
            self.dev.synchronize()?;
            if i >= self.warmup {
                out.push(t.elapsed().as_secs_f64() * 1e3);
            }
            self.bar.inc(1);
        }
        self.peaks.insert(row.into(), MemoryLog::peak(self.dev));
        Ok(out)
    }
}

/// Milliseconds per timed run of each row, and the telemetry of the miss and hit steps.
struct Rows {
    base: Vec<f64>,
    ga_only: Vec<f64>,
    vggt: Vec<f64>,
    aggregator: Vec<f64>,
    miss: Vec<f64>,
    hit: Vec<f64>,
    miss_steps: Vec<StepTelemetry>,
    hit_steps: Vec<StepTelemetry>,
}

fn time_rows(
    policy: &mut StrataPolicy<GeometryEncoder>,
    scene: &Scene,
    dev: &Device,
    timer: &mut Timer,
) -> anyhow::Result<Rows> {
    let (inputs, noise) = (&scene.inputs, &scene.noise);
    let pi0 = policy.pi0().clone();
    let base = timer.time("base_pi0", &mut || {
        touch(&pi0.sample_actions(inputs, noise, None)?.actions)?;
        Ok(())
    })?;
    let expert = policy.expert().clone();
    let geo_views = scene.geo_views();
    let vggt = timer.time("vggt", &mut || {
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
        Tensor::cat(&p, 1)?.to_device(dev)?
    };
    let aggregator = timer.time("vggt_aggregator", &mut || {
        touch(&expert.memory(&prepared)?)?;
        Ok(())
    })?;
    let mut miss_steps = Vec::new();
    let miss = timer.time("miss", &mut || {
        policy.reset();
        miss_steps.push(policy.step(inputs, &scene.views, noise)?.telemetry);
        Ok(())
    })?;
    let mut hit_steps = Vec::new();
    let hit = timer.time("hit", &mut || {
        hit_steps.push(policy.step(inputs, &scene.views, noise)?.telemetry);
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
    let ga_only = hit_steps
        .iter()
        .skip(timer.warmup)
        .map(|t| t.latency_ms.vision + t.latency_ms.prefix + t.latency_ms.denoise)
        .collect();
    Ok(Rows {
        base,
        ga_only,
        vggt,
        aggregator,
        miss,
        hit,
        miss_steps,
        hit_steps,
    })
}

/// Summaries of each stage's milliseconds over the timed steps.
fn stage_summaries(steps: &[StepTelemetry], warmup: usize) -> serde_json::Value {
    let pick = |f: fn(&StageMs) -> f64| {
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
}

/// The demo episode from an empty cache: milliseconds and route of each step.
fn play_episode(
    policy: &mut StrataPolicy<GeometryEncoder>,
    pi0: &Pi0Config,
    scene: &Scene,
    frames: &[[Tensor; 2]],
    timer: &mut Timer,
) -> anyhow::Result<(Vec<f64>, Vec<Route>)> {
    use crate::demo::{inputs_for, raw_views};
    MemoryLog::reset_peak(timer.dev);
    policy.reset();
    let mut episode_ms = Vec::new();
    let mut routes = Vec::new();
    for f in frames {
        let inputs = inputs_for(f, pi0, &scene.tokens, &scene.state)?;
        timer.dev.synchronize()?;
        let t = Instant::now();
        let out = policy.step(&inputs, &raw_views(f), &scene.noise)?;
        timer.dev.synchronize()?;
        episode_ms.push(t.elapsed().as_secs_f64() * 1e3);
        routes.push(out.telemetry.route);
        timer.bar.inc(1);
    }
    timer
        .peaks
        .insert("episode".into(), MemoryLog::peak(timer.dev));
    Ok((episode_ms, routes))
}

/// (row, median ms, p90 ms) of the table, π0 first and the amortized episode last.
fn table_rows(rows: &Rows, episode_ms: &[f64]) -> Vec<(String, f64, f64)> {
    let p90 = |xs: &[f64]| summary(xs)["p90"].as_f64().unwrap_or(f64::NAN);
    let row = |name: &str, xs: &[f64]| (name.to_string(), median(xs), p90(xs));
    let amortized = episode_ms.iter().sum::<f64>() / episode_ms.len() as f64;
    vec![
        row("π0 per chunk (prefix + 10 Euler steps)", &rows.base),
        row("π0 + 3 GAs, precomputed geometry", &rows.ga_only),
        row("VGGT alone (2 views, 518²)", &rows.vggt),
        row(
            "VGGT aggregator only (views resized, on device)",
            &rows.aggregator,
        ),
        row("cache miss (router + VGGT + GAs + π0)", &rows.miss),
        row("cache hit (router + dHash + GAs + π0)", &rows.hit),
        (
            format!(
                "amortized over the {}-step episode (mean)",
                episode_ms.len()
            ),
            amortized,
            p90(episode_ms),
        ),
    ]
}

/// The Markdown table and its caption.
fn markdown(
    b: &StrataBench,
    built: &Built,
    st: &CacheStats,
    table: &[(String, f64, f64)],
    cuda: bool,
    runs: usize,
    warmup: usize,
) -> String {
    let base_med = table[0].1;
    let mut md =
        String::from("| configuration | median ms | p90 ms | vs π0 |\n|---|---:|---:|---:|\n");
    for (name, ms, p) in table {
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
        st.resident_bytes as f64 / (1 << 20) as f64, b.device.dtype_name(), b.preset, built.params as f64 / 1e9
    ));
    md
}
