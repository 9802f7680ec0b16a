//! `strata eval cache-stats`: replays frames recorded with `--record` through the real geometry
//! cache (dHash keys, LRU, and with a checkpoint the full StrataVLA step, so router skips are
//! real); hits / writes / skips / peak entries per episode and overall.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;
use serde_json::{json, Value as Json};
use strata_serve::msgpack::{NdArray, Value};
use strata_serve::server::{RobotProfile, Runner};
use strata_vla::{dhash, CacheStats, GeometryCache, Route, RouteCounts};

#[derive(Args)]
pub struct CacheStatsArgs {
    /// Folder written by `strata eval libero --record` (searched recursively for episode.json).
    #[arg(long)]
    frames: PathBuf,
    /// Run the checkpoint's StrataVLA step on every frame pair (real router and cache).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// VGGT checkpoint (folder or file); default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// Cache capacity without --checkpoint (with one, the checkpoint's own).
    #[arg(long, default_value_t = GeometryCache::DEFAULT_CAPACITY)]
    capacity: usize,
    /// Without --checkpoint: the recorded cameras whose dHashes form the key, comma-separated
    /// (default: all of them, in order, as StrataVLA keys its cache by default).
    #[arg(long, value_delimiter = ',')]
    views: Vec<String>,
    /// Without --checkpoint: a hit also when every key view's dHash is within this many bits
    /// of a stored one (0: exact). With a checkpoint its `strata_config.json` `cache_key` rules.
    #[arg(long, default_value_t = 0)]
    hamming_radius: u32,
    /// Without --checkpoint: a VGGT checkpoint (folder or file) that computes the cached
    /// memories from every recorded camera; each hit also computes a fresh one, and the
    /// relative error of the reused memory (‖reused − fresh‖ / ‖fresh‖) is reported.
    #[arg(long, conflicts_with = "checkpoint")]
    expert: Option<PathBuf>,
    /// Without --checkpoint: the privileged depth expert (issue 15 §2, at `strata train
    /// --geometry-expert depth`'s width) computes the memories from the recorded depth
    /// (`--record` with `--depth`), with the reuse error as for --expert.
    #[arg(long, conflicts_with_all = ["checkpoint", "expert"])]
    depth_expert: bool,
    /// Also write the table as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Where the checkpoint's StrataVLA step runs (with --checkpoint).
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

/// One recorded episode: `episode.json` (prompt, steps, states) and its PNG frames.
struct Recorded {
    name: String,
    dir: PathBuf,
    prompt: String,
    steps: Vec<u64>,
    states: Vec<Vec<f32>>,
    cameras: Vec<String>,
    /// Per camera, its intrinsics when the depth was recorded (`<step>_<camera>_depth.png`).
    depth_intrinsics: Option<Vec<[[f64; 3]; 3]>>,
}

impl Recorded {
    /// Camera `c`'s depth at `step` (millimetres in a 16-bit PNG), or an error saying the
    /// episode was recorded without depth.
    fn depth(&self, step: u64, c: usize) -> anyhow::Result<strata_vla::depth::DepthView> {
        let Some(k) = &self.depth_intrinsics else {
            bail!(
                "{}: recorded without depth (episode.json has no depth_intrinsics; record with \
                 --depth)",
                self.name
            );
        };
        let path = self
            .dir
            .join(format!("{step:04}_{}_depth.png", self.cameras[c]));
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let map =
            strata_data::lerobot::DepthMap::decode_png(&bytes, 1e-3, &path.display().to_string())?;
        Ok(strata_vla::depth::DepthView {
            depth: map.metres,
            height: map.height,
            width: map.width,
            intrinsics: k[c],
        })
    }
}

fn find_episodes(root: &Path) -> anyhow::Result<Vec<Recorded>> {
    let mut dirs = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).with_context(|| format!("reading {}", d.display()))? {
            let p = entry?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n == "episode.json") {
                dirs.push(d.clone());
            }
        }
    }
    dirs.sort();
    dirs.into_iter()
        .map(|dir| {
            let path = dir.join("episode.json");
            let meta: Json = serde_json::from_str(&std::fs::read_to_string(&path)?)
                .with_context(|| format!("parsing {}", path.display()))?;
            let steps: Vec<u64> = meta["steps"]
                .as_array()
                .context("episode.json without steps")?
                .iter()
                .filter_map(Json::as_u64)
                .collect();
            let states: Vec<Vec<f32>> = meta["states"]
                .as_array()
                .context("episode.json without states")?
                .iter()
                .map(|s| {
                    s.as_array()
                        .map(|v| {
                            v.iter()
                                .filter_map(|x| x.as_f64())
                                .map(|x| x as f32)
                                .collect()
                        })
                        .unwrap_or_default()
                })
                .collect();
            if states.len() != steps.len() {
                bail!(
                    "{}: {} steps but {} states",
                    path.display(),
                    steps.len(),
                    states.len()
                );
            }
            let cameras = meta["cameras"]
                .as_array()
                .map(|c| {
                    c.iter()
                        .filter_map(|x| x.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_else(|| vec!["image".to_string(), "wrist_image".to_string()]);
            let depth_intrinsics = match meta.get("depth_intrinsics") {
                None => None,
                Some(k) => Some(
                    cameras
                        .iter()
                        .map(|c| {
                            serde_json::from_value::<[[f64; 3]; 3]>(k[c.as_str()].clone())
                                .with_context(|| {
                                    format!(
                                        "{}: depth_intrinsics.{c} is not a 3×3 matrix",
                                        path.display()
                                    )
                                })
                        })
                        .collect::<anyhow::Result<Vec<_>>>()?,
                ),
            };
            let name = dir.strip_prefix(root).unwrap_or(&dir).display().to_string();
            Ok(Recorded {
                name: if name.is_empty() { ".".into() } else { name },
                dir,
                prompt: meta["prompt"].as_str().unwrap_or("").to_string(),
                steps,
                states,
                cameras,
                depth_intrinsics,
            })
        })
        .collect()
}

fn load_png(path: &Path) -> anyhow::Result<(Vec<u8>, usize, usize)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let img = strata_data::Image::decode(&bytes, &path.display())?;
    Ok((img.data, img.height, img.width))
}

#[derive(Default)]
struct EpisodeStats {
    stats: CacheStats,
    routes: RouteCounts,
    policy_ms: f64,
    /// Per recorded camera: Hamming distances between the dHashes of consecutive steps.
    distances: Vec<Vec<u32>>,
    /// With `--expert`: ‖reused − fresh‖ / ‖fresh‖ of every hit.
    reuse_errors: Vec<f64>,
    /// With `--expert`: per recorded camera, the same error over that view's memory tokens
    /// alone (the memory holds each view's tokens in turn).
    view_reuse_errors: Vec<Vec<f64>>,
}

/// `‖reused − fresh‖ / ‖fresh‖` (Frobenius).
fn relative_error(reused: &Tensor, fresh: &Tensor) -> anyhow::Result<f64> {
    let f = fresh.to_dtype(candle_core::DType::F32)?;
    let d = (reused.to_dtype(candle_core::DType::F32)? - &f)?;
    let norm = |t: &Tensor| -> anyhow::Result<f64> {
        Ok((t.sqr()?.sum_all()?.to_scalar::<f32>()? as f64).sqrt())
    };
    Ok(norm(&d)? / norm(&f)?.max(f64::MIN_POSITIVE))
}

/// (mean, max) of the reuse errors, `None` without any.
fn error_summary(e: &[f64]) -> Option<(f64, f64)> {
    (!e.is_empty()).then(|| {
        (
            e.iter().sum::<f64>() / e.len() as f64,
            e.iter().copied().fold(0.0, f64::max),
        )
    })
}

/// (mean, min, share of zeros) of consecutive-step Hamming distances.
fn distance_summary(d: &[u32]) -> (f64, u32, f64) {
    if d.is_empty() {
        return (0.0, 0, 0.0);
    }
    let mean = d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
    let zeros = d.iter().filter(|&&x| x == 0).count() as f64 / d.len() as f64;
    (mean, *d.iter().min().expect("non-empty"), zeros)
}

pub(super) fn run(a: CacheStatsArgs) -> anyhow::Result<()> {
    let episodes = find_episodes(&a.frames)?;
    if episodes.is_empty() {
        bail!(
            "no episode.json under {} (record frames with `strata eval libero --record DIR`)",
            a.frames.display()
        );
    }
    let mut runner = match &a.checkpoint {
        Some(dir) => Some(Runner::from_checkpoint_on(
            dir,
            a.vggt.as_deref(),
            RobotProfile::libero(),
            a.device.dtype,
            &a.device.open()?,
        )?),
        None => None,
    };
    if runner.is_some() && (a.hamming_radius > 0 || !a.views.is_empty()) {
        bail!(
            "--hamming-radius and --views apply without --checkpoint; a checkpoint's cache key is \
             its strata_config.json `cache_key`"
        );
    }
    let expert: Option<Box<dyn strata_vla::GeometryExpert>> = match (&a.expert, a.depth_expert) {
        (Some(path), _) => {
            let dev = a.device.open()?;
            let agg = strata_models::vggt::Aggregator::from_pretrained(path, a.device.dtype, &dev)
                .with_context(|| {
                    format!("loading the --expert VGGT checkpoint {}", path.display())
                })?;
            Some(Box::new(strata_vla::GeometryEncoder::new(agg)))
        }
        (None, true) => Some(Box::new(strata_vla::depth::DepthGeometry::new(
            strata_vla::depth::DepthGeometryConfig::new(crate::train::DEPTH_DEFAULT_DIM),
        )?)),
        (None, false) => None,
    };
    let mode = match (&runner, &expert) {
        (Some(_), _) => "StrataVLA step (router + dHash cache + geometry expert on misses)",
        (None, Some(e)) if e.reads_depth() => {
            "dHash keys + LRU cache with depth-expert memories (no router: every step geometry-active)"
        }
        (None, Some(_)) => {
            "dHash keys + LRU cache with VGGT memories (no router: every step geometry-active)"
        }
        (None, None) => "dHash keys + LRU cache only (no router: every step geometry-active)",
    };
    let keys = ["observation/image", "observation/wrist_image"];
    let libero = RobotProfile::libero();
    let mut rows = Vec::new();
    for ep in &episodes {
        let mut cache = match &runner {
            Some(r) => r.new_cache(),
            None => GeometryCache::new(a.capacity).with_hamming_radius(a.hamming_radius),
        };
        let mut out = EpisodeStats {
            distances: vec![Vec::new(); ep.cameras.len()],
            view_reuse_errors: vec![Vec::new(); ep.cameras.len()],
            ..EpisodeStats::default()
        };
        let chosen: Vec<usize> = if a.views.is_empty() {
            (0..ep.cameras.len()).collect()
        } else {
            a.views
                .iter()
                .map(|v| {
                    ep.cameras.iter().position(|c| c == v).with_context(|| {
                        format!("--views {v}: {} recorded {:?}", ep.name, ep.cameras)
                    })
                })
                .collect::<anyhow::Result<_>>()?
        };
        let mut prev: Vec<Option<u64>> = vec![None; ep.cameras.len()];
        for (i, step) in ep.steps.iter().enumerate() {
            let frames = ep
                .cameras
                .iter()
                .map(|c| load_png(&ep.dir.join(format!("{step:04}_{c}.png"))))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let mut hashes = Vec::with_capacity(frames.len());
            for (c, (data, h, w)) in frames.iter().enumerate() {
                let view = Tensor::from_slice(data.as_slice(), (1, *h, *w, 3), &Device::Cpu)?;
                let hash = dhash(&view)?[0];
                if let Some(p) = prev[c] {
                    out.distances[c].push((p ^ hash).count_ones());
                }
                prev[c] = Some(hash);
                hashes.push(hash);
            }
            match runner.as_mut() {
                Some(r) => {
                    let mut obs: Vec<(String, Value)> = Vec::new();
                    for (key, (data, h, w)) in keys.iter().zip(&frames) {
                        obs.push((
                            key.to_string(),
                            Value::NdArray(NdArray::from_u8(&[*h, *w, 3], data)?),
                        ));
                    }
                    if ep.depth_intrinsics.is_some() {
                        // Under the libero profile's depth keys: a depth-expert checkpoint
                        // reads them, any other ignores them.
                        for (c, image_key) in keys.iter().enumerate().take(ep.cameras.len()) {
                            let Some(route) = libero.depth.iter().find(|d| d.image == *image_key)
                            else {
                                continue;
                            };
                            let d = ep.depth(*step, c)?;
                            obs.push((
                                route.depth.clone(),
                                Value::NdArray(NdArray::from_f32(&[d.height, d.width], &d.depth)?),
                            ));
                            let k: Vec<f64> = d.intrinsics.iter().flatten().copied().collect();
                            obs.push((
                                route.intrinsics.clone(),
                                Value::NdArray(NdArray::from_slice(&[3, 3], &k)?),
                            ));
                        }
                    }
                    let state = &ep.states[i];
                    obs.push((
                        "observation/state".into(),
                        Value::NdArray(NdArray::from_f32(&[state.len()], state)?),
                    ));
                    obs.push(("prompt".into(), Value::String(ep.prompt.clone())));
                    let t = Instant::now();
                    let reply = r
                        .infer(&mut cache, &Value::Map(obs))
                        .map_err(|e| anyhow::anyhow!("{}: step {step}: {e}", ep.name))?;
                    out.policy_ms += t.elapsed().as_secs_f64() * 1e3;
                    if let Some(r) = reply
                        .get("strata")
                        .and_then(|s| s.get("route"))
                        .and_then(Value::as_str)
                        .and_then(Route::from_name)
                    {
                        out.routes.add(r);
                    }
                }
                None => {
                    let key: Vec<u64> = chosen.iter().map(|&c| hashes[c]).collect();
                    // The expert's memory of this step from every camera (only on a miss, or
                    // for a hit's fresh memory): frames for VGGT, recorded depth for depth.
                    let fresh = |e: &dyn strata_vla::GeometryExpert| -> anyhow::Result<Tensor> {
                        if e.reads_depth() {
                            let depth = (0..ep.cameras.len())
                                .map(|c| ep.depth(*step, c))
                                .collect::<anyhow::Result<Vec<_>>>()?;
                            return Ok(e.encode_depth(&depth)?);
                        }
                        let views = frames
                            .iter()
                            .map(|(data, h, w)| {
                                Tensor::from_slice(data.as_slice(), (*h, *w, 3), &Device::Cpu)
                            })
                            .collect::<candle_core::Result<Vec<_>>>()?;
                        Ok(e.encode_views(&views)?)
                    };
                    let (memory, event) = cache.get_or_compute(key, || match &expert {
                        Some(e) => fresh(e.as_ref())
                            .map_err(|err| strata_models::Error::Input(format!("{err:#}"))),
                        None => Ok(Tensor::zeros(1, candle_core::DType::U8, &Device::Cpu)?),
                    })?;
                    if let (Some(e), strata_vla::CacheEvent::Hit) = (&expert, event) {
                        let now = fresh(e.as_ref())?;
                        out.reuse_errors.push(relative_error(&memory, &now)?);
                        let per_view = memory.dim(1)? / ep.cameras.len();
                        for (c, errs) in out.view_reuse_errors.iter_mut().enumerate() {
                            let part = |m: &Tensor| m.narrow(1, c * per_view, per_view);
                            errs.push(relative_error(&part(&memory)?, &part(&now)?)?);
                        }
                    }
                }
            }
        }
        out.stats = cache.stats().clone();
        rows.push((ep, out));
    }

    let mut total = CacheStats::default();
    let mut routes = RouteCounts::default();
    let mut policy_ms = 0.0;
    let mut table = String::new();
    table.push_str(&format!("cache statistics: {mode}\n"));
    table.push_str(
        "| episode | steps | hits | writes | skips | peak entries | hit % | write % | skip % |\n",
    );
    table.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    let line = |name: &str, s: &CacheStats| {
        format!(
            "| {name} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.1} |\n",
            s.steps,
            s.hits,
            s.writes,
            s.router_skips,
            s.peak_entries,
            100.0 * s.hit_rate(),
            100.0 * s.write_rate(),
            100.0 * s.skip_rate()
        )
    };
    let mut json_rows = Vec::new();
    for (ep, out) in &rows {
        let s = &out.stats;
        table.push_str(&line(&ep.name, s));
        total.steps += s.steps;
        total.active_steps += s.active_steps;
        total.hits += s.hits;
        total.writes += s.writes;
        total.router_skips += s.router_skips;
        total.peak_entries = total.peak_entries.max(s.peak_entries);
        routes.merge(&out.routes);
        policy_ms += out.policy_ms;
        json_rows.push(json!({
            "episode": ep.name,
            "stats": s,
            "hit_rate": s.hit_rate(),
            "write_rate": s.write_rate(),
            "skip_rate": s.skip_rate(),
            "routes": out.routes,
            "policy_ms_per_step": if s.steps > 0 { out.policy_ms / s.steps as f64 } else { 0.0 },
            "hamming_to_previous": out.distances,
            "reuse_relative_error": error_summary(&out.reuse_errors)
                .map(|(mean, max)| json!({"hits": out.reuse_errors.len(), "mean": mean, "max": max})),
        }));
    }
    table.push_str(&line("**all**", &total));
    let all_errors: Vec<f64> = rows
        .iter()
        .flat_map(|(_, o)| o.reuse_errors.clone())
        .collect();
    if let Some((mean, max)) = error_summary(&all_errors) {
        table.push_str(&format!(
            "reused memory vs a fresh one over {} hits: relative error mean {mean:.4}, max {max:.4}\n",
            all_errors.len()
        ));
    }
    let cameras = rows
        .first()
        .map(|(ep, _)| ep.cameras.clone())
        .unwrap_or_default();
    let mut view_error_json = serde_json::Map::new();
    for (c, camera) in cameras.iter().enumerate() {
        let errs: Vec<f64> = rows
            .iter()
            .flat_map(|(_, o)| o.view_reuse_errors.get(c).into_iter().flatten().copied())
            .collect();
        if let Some((mean, max)) = error_summary(&errs) {
            table.push_str(&format!(
                "  over the {camera} view's tokens alone: mean {mean:.4}, max {max:.4}\n"
            ));
            view_error_json.insert(camera.clone(), json!({"mean": mean, "max": max}));
        }
    }
    table.push_str("(skips: steps that did not run the geometry expert, hits + router bypasses; peak entries: the largest of the episodes)\n");
    // How far consecutive observations are from hitting: dHash Hamming distance per camera.
    table.push_str(
        "\n| episode | camera | mean Hamming distance to the previous step | min | identical % |\n",
    );
    table.push_str("|---|---|---:|---:|---:|\n");
    let mut all_d: Vec<Vec<u32>> = vec![Vec::new(); cameras.len()];
    for (ep, out) in &rows {
        for (c, d) in out.distances.iter().enumerate() {
            let (mean, min, zeros) = distance_summary(d);
            table.push_str(&format!(
                "| {} | {} | {mean:.1} | {min} | {:.1} |\n",
                ep.name,
                ep.cameras[c],
                100.0 * zeros
            ));
            if let Some(acc) = all_d.get_mut(c) {
                acc.extend(d);
            }
        }
    }
    let mut distance_json = serde_json::Map::new();
    for (c, d) in all_d.iter().enumerate() {
        let (mean, min, zeros) = distance_summary(d);
        table.push_str(&format!(
            "| **all** | {} | {mean:.1} | {min} | {:.1} |\n",
            cameras[c],
            100.0 * zeros
        ));
        distance_json.insert(
            cameras[c].clone(),
            json!({"pairs": d.len(), "mean": mean, "min": min, "identical_rate": zeros}),
        );
    }
    print!("{table}");
    if let Some(path) = &a.out {
        let doc = json!({
            "frames": a.frames.display().to_string(),
            "checkpoint": a.checkpoint.as_ref().map(|p| p.display().to_string()),
            "mode": mode,
            "capacity": if a.checkpoint.is_some() { Json::Null } else { json!(a.capacity) },
            "episodes": json_rows,
            "overall": {
                "episodes": rows.len(),
                "stats": total,
                "hit_rate": total.hit_rate(),
                "write_rate": total.write_rate(),
                "skip_rate": total.skip_rate(),
                "routes": routes,
                "policy_ms_per_step": if total.steps > 0 { policy_ms / total.steps as f64 } else { 0.0 },
                "hamming_to_previous": distance_json,
                "reuse_relative_error": error_summary(&all_errors)
                    .map(|(mean, max)| json!({"hits": all_errors.len(), "mean": mean, "max": max})),
                "reuse_relative_error_per_view": view_error_json,
            },
            "hamming_radius": if a.checkpoint.is_some() { Json::Null } else { json!(a.hamming_radius) },
            "expert": match (&a.expert, a.depth_expert) {
                (Some(p), _) => json!(p.display().to_string()),
                (None, true) => json!(format!("depth (DepthGeometryConfig::new({}))", crate::train::DEPTH_DEFAULT_DIM)),
                (None, false) => Json::Null,
            },
            "views": if a.checkpoint.is_some() { Json::Null } else { json!(if a.views.is_empty() { cameras.clone() } else { a.views.clone() }) },
            "table": table,
        });
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
