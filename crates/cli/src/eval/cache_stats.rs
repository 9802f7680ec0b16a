//! `strata eval cache-stats`: replays frames recorded with `--record` through the real geometry
//! cache (dHash keys, LRU, and with a checkpoint the full StrataVLA step, so router skips are
//! real); hits / writes / skips / peak entries per episode and overall.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;
use serde_json::{json, Value as Json};
use strata_models::pi0::FlowMatchingSampler;
use strata_serve::msgpack::{NdArray, Value};
use strata_serve::server::{Episode, EpisodeKey, RobotProfile, Runner};
use strata_vla::{dhash, CacheStats, GeometryCache, GeometryExpert, Route, RouteCounts};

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

/// The observation keys of the recorded cameras, in order (the libero profile's).
const IMAGE_KEYS: [&str; 2] = ["observation/image", "observation/wrist_image"];

pub(super) fn run(a: CacheStatsArgs) -> anyhow::Result<()> {
    let episodes = find_episodes(&a.frames)?;
    if episodes.is_empty() {
        bail!(
            "no episode.json under {} (record frames with `strata eval libero --record DIR`)",
            a.frames.display()
        );
    }
    let mut runner = open_runner(&a)?;
    let expert = open_expert(&a)?;
    let mode = mode_line(runner.is_some(), expert.as_deref());
    let libero = RobotProfile::libero();
    let mut rows = Vec::new();
    for ep in &episodes {
        let out = replay_episode(&a, ep, runner.as_mut(), expert.as_deref(), &libero)?;
        rows.push((ep, out));
    }
    let report = Report::of(mode, &rows);
    print!("{}", report.table);
    if let Some(path) = &a.out {
        write_report(&a, mode, rows.len(), &report, path)?;
    }
    Ok(())
}

/// With `--checkpoint`, the StrataVLA step that replays the frames (refusing the key options
/// that only the bare cache takes).
fn open_runner(a: &CacheStatsArgs) -> anyhow::Result<Option<Runner>> {
    let runner = match &a.checkpoint {
        Some(dir) => Some(Runner::from_checkpoint_on(
            dir,
            a.vggt.as_deref(),
            RobotProfile::libero(),
            a.device.model_dtype(),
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
    Ok(runner)
}

/// The geometry expert that computes the bare cache's memories (`--expert` VGGT or
/// `--depth-expert`), if any.
fn open_expert(a: &CacheStatsArgs) -> anyhow::Result<Option<Box<dyn GeometryExpert>>> {
    Ok(match (&a.expert, a.depth_expert) {
        (Some(path), _) => {
            let dev = a.device.open()?;
            let agg = strata_models::vggt::Aggregator::from_pretrained(
                path,
                a.device.model_dtype(),
                &dev,
            )
            .with_context(|| format!("loading the --expert VGGT checkpoint {}", path.display()))?;
            Some(Box::new(strata_vla::GeometryEncoder::new(agg)))
        }
        (None, true) => Some(Box::new(strata_vla::depth::DepthGeometry::new(
            strata_vla::depth::DepthGeometryConfig::new(crate::train::DEPTH_DEFAULT_DIM),
        )?)),
        (None, false) => None,
    })
}

/// The table's first line: what replays the frames.
fn mode_line(checkpoint: bool, expert: Option<&dyn GeometryExpert>) -> &'static str {
    match (checkpoint, expert) {
        (true, _) => "StrataVLA step (router + dHash cache + geometry expert on misses)",
        (false, Some(e)) if e.reads_depth() => {
            "dHash keys + LRU cache with depth-expert memories (no router: every step geometry-active)"
        }
        (false, Some(_)) => {
            "dHash keys + LRU cache with VGGT memories (no router: every step geometry-active)"
        }
        (false, None) => "dHash keys + LRU cache only (no router: every step geometry-active)",
    }
}

/// Replays one episode through a fresh cache: per step, the dHashes (and their distances to
/// the previous step's), then the checkpoint's StrataVLA step or the bare cache.
fn replay_episode(
    a: &CacheStatsArgs,
    ep: &Recorded,
    mut runner: Option<&mut Runner>,
    expert: Option<&dyn GeometryExpert>,
    libero: &RobotProfile,
) -> anyhow::Result<EpisodeStats> {
    // The checkpoint's own cache, or the bare one the flags describe (its noise is unused).
    let mut episode = match &runner {
        Some(r) => r.new_episode(EpisodeKey::Unnamed(0)),
        None => Episode {
            cache: GeometryCache::new(a.capacity).with_hamming_radius(a.hamming_radius),
            noise: FlowMatchingSampler::new(0),
        },
    };
    let mut out = EpisodeStats {
        distances: vec![Vec::new(); ep.cameras.len()],
        view_reuse_errors: vec![Vec::new(); ep.cameras.len()],
        ..EpisodeStats::default()
    };
    let chosen = key_views(a, ep)?;
    let mut prev: Vec<Option<u64>> = vec![None; ep.cameras.len()];
    for (i, step) in ep.steps.iter().enumerate() {
        let s = RecordedStep::load(ep, i, *step)?;
        let hashes = s.hashes(&mut prev, &mut out.distances)?;
        match runner.as_deref_mut() {
            Some(r) => policy_step(r, &mut episode, &s, libero, &mut out)?,
            None => {
                let key: Vec<u64> = chosen.iter().map(|&c| hashes[c]).collect();
                cache_step(&mut episode.cache, &s, key, expert, &mut out)?;
            }
        }
    }
    out.stats = episode.cache.stats().clone();
    Ok(out)
}

/// The recorded cameras whose dHashes key the bare cache (`--views`, default all).
fn key_views(a: &CacheStatsArgs, ep: &Recorded) -> anyhow::Result<Vec<usize>> {
    if a.views.is_empty() {
        return Ok((0..ep.cameras.len()).collect());
    }
    a.views
        .iter()
        .map(|v| {
            ep.cameras
                .iter()
                .position(|c| c == v)
                .with_context(|| format!("--views {v}: {} recorded {:?}", ep.name, ep.cameras))
        })
        .collect()
}

/// One recorded step of an episode and its PNG frames (RGB bytes, height, width per camera).
struct RecordedStep<'a> {
    ep: &'a Recorded,
    index: usize,
    step: u64,
    frames: Vec<(Vec<u8>, usize, usize)>,
}

impl<'a> RecordedStep<'a> {
    /// Reads step `step` (the `index`-th recorded) of `ep`: one `<step>_<camera>.png` per camera.
    fn load(ep: &'a Recorded, index: usize, step: u64) -> anyhow::Result<Self> {
        let frames = ep
            .cameras
            .iter()
            .map(|c| load_png(&ep.dir.join(format!("{step:04}_{c}.png"))))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(RecordedStep {
            ep,
            index,
            step,
            frames,
        })
    }

    /// Each camera's dHash; the Hamming distance to the previous step's (`prev`, then
    /// updated) is appended to `distances`.
    fn hashes(
        &self,
        prev: &mut [Option<u64>],
        distances: &mut [Vec<u32>],
    ) -> anyhow::Result<Vec<u64>> {
        let mut hashes = Vec::with_capacity(self.frames.len());
        for (c, (data, h, w)) in self.frames.iter().enumerate() {
            let view = Tensor::from_slice(data.as_slice(), (1, *h, *w, 3), &Device::Cpu)?;
            let hash = dhash(&view)?[0];
            if let Some(p) = prev[c] {
                distances[c].push((p ^ hash).count_ones());
            }
            prev[c] = Some(hash);
            hashes.push(hash);
        }
        Ok(hashes)
    }

    /// The observation `strata serve` received at this step: frames, depth (when recorded),
    /// state and prompt.
    fn observation(&self, libero: &RobotProfile) -> anyhow::Result<Value> {
        let ep = self.ep;
        let mut obs: Vec<(String, Value)> = Vec::new();
        for (key, (data, h, w)) in IMAGE_KEYS.iter().zip(&self.frames) {
            obs.push((
                key.to_string(),
                Value::NdArray(NdArray::from_u8(&[*h, *w, 3], data)?),
            ));
        }
        if ep.depth_intrinsics.is_some() {
            // Under the libero profile's depth keys: a depth-expert checkpoint
            // reads them, any other ignores them.
            for (c, image_key) in IMAGE_KEYS.iter().enumerate().take(ep.cameras.len()) {
                let Some(route) = libero.depth.iter().find(|d| d.image == *image_key) else {
                    continue;
                };
                let d = ep.depth(self.step, c)?;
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
        let state = &ep.states[self.index];
        obs.push((
            "observation/state".into(),
            Value::NdArray(NdArray::from_f32(&[state.len()], state)?),
        ));
        obs.push(("prompt".into(), Value::String(ep.prompt.clone())));
        Ok(Value::Map(obs))
    }

    /// The expert's memory of this step from every camera: frames for VGGT, recorded depth
    /// for the depth expert.
    fn fresh_memory(&self, e: &dyn GeometryExpert) -> anyhow::Result<Tensor> {
        if e.reads_depth() {
            let depth = (0..self.ep.cameras.len())
                .map(|c| self.ep.depth(self.step, c))
                .collect::<anyhow::Result<Vec<_>>>()?;
            return Ok(e.encode_depth(&depth)?);
        }
        let views = self
            .frames
            .iter()
            .map(|(data, h, w)| Tensor::from_slice(data.as_slice(), (*h, *w, 3), &Device::Cpu))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(e.encode_views(&views)?)
    }
}

/// Runs the checkpoint's StrataVLA step on this step's observation in `episode`, counting its
/// route and time.
fn policy_step(
    r: &mut Runner,
    episode: &mut Episode,
    s: &RecordedStep,
    libero: &RobotProfile,
    out: &mut EpisodeStats,
) -> anyhow::Result<()> {
    let obs = s.observation(libero)?;
    let t = Instant::now();
    let reply = r
        .infer(episode, &obs)
        .map_err(|e| anyhow::anyhow!("{}: step {}: {e}", s.ep.name, s.step))?;
    out.policy_ms += t.elapsed().as_secs_f64() * 1e3;
    if let Some(route) = reply
        .get("strata")
        .and_then(|strata| strata.get("route"))
        .and_then(Value::as_str)
        .and_then(Route::from_name)
    {
        out.routes.add(route);
    }
    Ok(())
}

/// Looks `key` up in the bare cache (the expert's memory, or a placeholder, written on a
/// miss); with an expert, a hit's reused memory is compared with a fresh one, overall and per
/// view.
fn cache_step(
    cache: &mut GeometryCache,
    s: &RecordedStep,
    key: Vec<u64>,
    expert: Option<&dyn GeometryExpert>,
    out: &mut EpisodeStats,
) -> anyhow::Result<()> {
    let (memory, event) = cache.get_or_compute(key, || match expert {
        Some(e) => s
            .fresh_memory(e)
            .map_err(|err| strata_models::Error::Input(format!("{err:#}"))),
        None => Ok(Tensor::zeros(1, candle_core::DType::U8, &Device::Cpu)?),
    })?;
    if let (Some(e), strata_vla::CacheEvent::Hit) = (expert, event) {
        let now = s.fresh_memory(e)?;
        out.reuse_errors.push(relative_error(&memory, &now)?);
        let per_view = memory.dim(1)? / s.ep.cameras.len();
        for (c, errs) in out.view_reuse_errors.iter_mut().enumerate() {
            let part = |m: &Tensor| m.narrow(1, c * per_view, per_view);
            errs.push(relative_error(&part(&memory)?, &part(&now)?)?);
        }
    }
    Ok(())
}

/// The printed table and the totals the JSON report adds to it.
#[derive(Default)]
struct Report {
    table: String,
    total: CacheStats,
    routes: RouteCounts,
    policy_ms: f64,
    json_rows: Vec<Json>,
    all_errors: Vec<f64>,
    view_error_json: serde_json::Map<String, Json>,
    distance_json: serde_json::Map<String, Json>,
    /// The first episode's cameras.
    cameras: Vec<String>,
}

impl Report {
    /// The cache table, the reuse errors and the Hamming-distance table, in that order.
    fn of(mode: &str, rows: &[(&Recorded, EpisodeStats)]) -> Report {
        let mut r = Report {
            table: format!("cache statistics: {mode}\n"),
            cameras: rows
                .first()
                .map(|(ep, _)| ep.cameras.clone())
                .unwrap_or_default(),
            ..Report::default()
        };
        r.cache_rows(rows);
        r.reuse_error_lines(rows);
        r.table.push_str("(skips: steps that did not run the geometry expert, hits + router bypasses; peak entries: the largest of the episodes)\n");
        r.distance_rows(rows);
        r
    }

    /// Hits / writes / skips per episode and overall, summed into the totals; the per-episode
    /// JSON rows.
    fn cache_rows(&mut self, rows: &[(&Recorded, EpisodeStats)]) {
        self.table.push_str(
            "| episode | steps | hits | writes | skips | peak entries | hit % | write % | skip % |\n",
        );
        self.table
            .push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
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
        for (ep, out) in rows {
            let s = &out.stats;
            self.table.push_str(&line(&ep.name, s));
            let total = &mut self.total;
            total.steps += s.steps;
            total.active_steps += s.active_steps;
            total.hits += s.hits;
            total.writes += s.writes;
            total.router_skips += s.router_skips;
            total.peak_entries = total.peak_entries.max(s.peak_entries);
            self.routes.merge(&out.routes);
            self.policy_ms += out.policy_ms;
            let mut row = stats_json(
                s,
                &out.routes,
                out.policy_ms,
                json!(out.distances),
                &out.reuse_errors,
            );
            row["episode"] = json!(ep.name);
            self.json_rows.push(row);
        }
        self.table.push_str(&line("**all**", &self.total));
    }

    /// The reused memories' relative error over every hit, then over each camera's tokens.
    fn reuse_error_lines(&mut self, rows: &[(&Recorded, EpisodeStats)]) {
        self.all_errors = rows
            .iter()
            .flat_map(|(_, o)| o.reuse_errors.clone())
            .collect();
        if let Some((mean, max)) = error_summary(&self.all_errors) {
            self.table.push_str(&format!(
                "reused memory vs a fresh one over {} hits: relative error mean {mean:.4}, max {max:.4}\n",
                self.all_errors.len()
            ));
        }
        for (c, camera) in self.cameras.iter().enumerate() {
            let errs: Vec<f64> = rows
                .iter()
                .flat_map(|(_, o)| o.view_reuse_errors.get(c).into_iter().flatten().copied())
                .collect();
            if let Some((mean, max)) = error_summary(&errs) {
                self.table.push_str(&format!(
                    "  over the {camera} view's tokens alone: mean {mean:.4}, max {max:.4}\n"
                ));
                self.view_error_json
                    .insert(camera.clone(), json!({"mean": mean, "max": max}));
            }
        }
    }

    /// How far consecutive observations are from hitting: dHash Hamming distance per camera,
    /// per episode and overall.
    fn distance_rows(&mut self, rows: &[(&Recorded, EpisodeStats)]) {
        self.table.push_str(
            "\n| episode | camera | mean Hamming distance to the previous step | min | identical % |\n",
        );
        self.table.push_str("|---|---|---:|---:|---:|\n");
        let mut all_d: Vec<Vec<u32>> = vec![Vec::new(); self.cameras.len()];
        for (ep, out) in rows {
            for (c, d) in out.distances.iter().enumerate() {
                let (mean, min, zeros) = distance_summary(d);
                self.table.push_str(&format!(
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
        for (c, d) in all_d.iter().enumerate() {
            let (mean, min, zeros) = distance_summary(d);
            self.table.push_str(&format!(
                "| **all** | {} | {mean:.1} | {min} | {:.1} |\n",
                self.cameras[c],
                100.0 * zeros
            ));
            self.distance_json.insert(
                self.cameras[c].clone(),
                json!({"pairs": d.len(), "mean": mean, "min": min, "identical_rate": zeros}),
            );
        }
    }
}

/// The keys an episode's JSON row and the overall summary share: the cache counts and rates,
/// routes, policy time per step, dHash distances (`hamming`) and the reuse error of `errors`
/// (serde_json's maps are sorted, so where the other keys go is the same either way).
fn stats_json(
    s: &CacheStats,
    routes: &RouteCounts,
    policy_ms: f64,
    hamming: Json,
    errors: &[f64],
) -> Json {
    json!({
        "stats": s,
        "hit_rate": s.hit_rate(),
        "write_rate": s.write_rate(),
        "skip_rate": s.skip_rate(),
        "routes": routes,
        "policy_ms_per_step": if s.steps > 0 { policy_ms / s.steps as f64 } else { 0.0 },
        "hamming_to_previous": hamming,
        "reuse_relative_error": error_summary(errors)
            .map(|(mean, max)| json!({"hits": errors.len(), "mean": mean, "max": max})),
    })
}

/// Writes the `--out` JSON: the options, every episode's row, the overall totals and the table.
fn write_report(
    a: &CacheStatsArgs,
    mode: &str,
    episodes: usize,
    r: &Report,
    path: &Path,
) -> anyhow::Result<()> {
    let mut overall = stats_json(
        &r.total,
        &r.routes,
        r.policy_ms,
        json!(r.distance_json),
        &r.all_errors,
    );
    overall["episodes"] = json!(episodes);
    overall["reuse_relative_error_per_view"] = json!(r.view_error_json);
    let doc = json!({
        "frames": a.frames.display().to_string(),
        "checkpoint": a.checkpoint.as_ref().map(|p| p.display().to_string()),
        "mode": mode,
        "capacity": if a.checkpoint.is_some() { Json::Null } else { json!(a.capacity) },
        "episodes": r.json_rows,
        "overall": overall,
        "hamming_radius": if a.checkpoint.is_some() { Json::Null } else { json!(a.hamming_radius) },
        "expert": match (&a.expert, a.depth_expert) {
            (Some(p), _) => json!(p.display().to_string()),
            (None, true) => json!(format!("depth (DepthGeometryConfig::new({}))", crate::train::DEPTH_DEFAULT_DIM)),
            (None, false) => Json::Null,
        },
        "views": if a.checkpoint.is_some() { Json::Null } else { json!(if a.views.is_empty() { r.cameras.clone() } else { a.views.clone() }) },
        "table": r.table,
    });
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    std::fs::write(path, serde_json::to_string_pretty(&doc)?)?;
    println!("wrote {}", path.display());
    Ok(())
}
