//! `strata eval open-loop`: a checkpoint's action chunks against a dataset's recorded ones,
//! frame by frame, through the same request path `strata serve` answers (issue 15 §3: when
//! success in the simulator stays near zero, how far off are the actions, and in which dims?).
//!
//! Each sampled frame becomes the observation the LIBERO client would send — both cameras
//! resized with padding to 224 as openpi's client does, the state, the episode's instruction and,
//! when the dataset has them, the cameras' depth and intrinsics — and goes through
//! [`Runner::infer`]. The reply's chunk is compared with the recorded actions `a[t .. t+H]` (the
//! steps inside the episode), in the robot's units.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{Device, Tensor};
use clap::Args;
use serde_json::{json, Value as Json};
use strata_data::lerobot::{depth_key_of, LeRobotDataset};
use strata_models::processing::resize_with_pad_u8;
use strata_serve::msgpack::{NdArray, Value};
use strata_serve::server::{EpisodeKey, RobotProfile, Runner};

#[derive(Args)]
pub struct OpenLoopArgs {
    /// Checkpoint folder (as for `strata serve`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// VGGT checkpoint (folder or file); default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// LeRobot dataset whose recorded actions are the reference.
    #[arg(long)]
    dataset: PathBuf,
    /// Episode indices, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    episodes: Vec<usize>,
    /// The episodes training run RUN held out of training (its `split.json` `dev` list): the
    /// held-out demonstrations of the dataset it trained on.
    #[arg(long, value_name = "RUN", conflicts_with = "episodes")]
    dev_of: Option<PathBuf>,
    /// Every N-th frame of an episode is queried (5: openpi's replanning interval).
    #[arg(long, default_value_t = 5)]
    stride: usize,
    /// Frames are resized with padding to this square size before they are sent, as the LIBERO
    /// client does (0: as recorded).
    #[arg(long, default_value_t = 224)]
    resize: usize,
    /// Robot profile (`libero` or a JSON file): the observation keys.
    #[arg(long, default_value = "libero")]
    profile: String,
    /// Also write the result JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The dev episodes of training run `run` (`RUN/split.json`).
fn held_out_episodes(run: &std::path::Path) -> anyhow::Result<Vec<usize>> {
    let path = run.join(strata_train::trainer::SPLIT_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "--dev-of: reading {} (a `strata train` run folder)",
            path.display()
        )
    })?;
    let split: Json =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let dev: Vec<usize> = serde_json::from_value(split["dev"].clone())
        .with_context(|| format!("{}: `dev` is not a list of episode indices", path.display()))?;
    anyhow::ensure!(
        !dev.is_empty(),
        "{}: the run held out no episodes",
        path.display()
    );
    Ok(dev)
}

/// Absolute errors of one query, per action dim, over the chunk's in-episode steps.
struct QueryError {
    first: Vec<f64>,
    chunk: Vec<f64>,
    steps: usize,
}

pub fn run(a: OpenLoopArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.stride > 0, "--stride must be at least 1");
    let profile = RobotProfile::load(&a.profile)?;
    let mut runner = Runner::from_checkpoint(&a.checkpoint, a.vggt.as_deref(), profile.clone())?;
    let ds = LeRobotDataset::open(&a.dataset)
        .with_context(|| format!("opening {}", a.dataset.display()))?;
    anyhow::ensure!(
        ds.camera_keys().len() <= profile.images.len(),
        "{}: {} cameras {:?}, the profile {} maps {}",
        a.dataset.display(),
        ds.camera_keys().len(),
        ds.camera_keys(),
        profile.name,
        profile.images.len()
    );
    let episodes: Vec<usize> = match &a.dev_of {
        Some(run) => held_out_episodes(run)?,
        None if a.episodes.is_empty() => (0..ds.num_episodes()).collect(),
        None => a.episodes.clone(),
    };
    let ad = ds.action_dim();
    let mut rows = Vec::new();
    let mut all = Vec::new();
    for &ep in &episodes {
        anyhow::ensure!(
            ep < ds.num_episodes(),
            "--episodes {ep}: the dataset has {}",
            ds.num_episodes()
        );
        // One served episode per recorded one: a fresh cache, and noise of its own.
        let mut episode = runner.new_episode(EpisodeKey::Unnamed(ep as u64));
        let len = ds.episodes()[ep].length;
        let mut errs = Vec::new();
        for t in (0..len).step_by(a.stride) {
            let obs = observation(&ds, &profile, ep, t, a.resize)?;
            let reply = runner
                .infer(&mut episode, &obs)
                .map_err(|e| anyhow::anyhow!("episode {ep} frame {t}: {e}"))?;
            let actions = reply
                .get("actions")
                .and_then(Value::as_ndarray)
                .context("reply without actions")?;
            let (chunk, dim) = (actions.shape()[0], actions.shape()[1]);
            anyhow::ensure!(
                dim == ad,
                "the policy gives {dim} action dims, the dataset {ad}"
            );
            let got = actions.to_f32_vec();
            let (want, pad) = ds.action_chunk(ep, t, chunk)?;
            errs.push(query_error(&got, &want, &pad, ad));
        }
        rows.push(json!({"episode": ep, "queries": errs.len(), "errors": summarize(&errs, ad)}));
        all.extend(errs);
        eprintln!("episode {ep}: {} queries", rows.last().unwrap()["queries"]);
    }
    let result = json!({
        "checkpoint": a.checkpoint.display().to_string(),
        "dataset": a.dataset.display().to_string(),
        "held_out_of": a.dev_of.as_ref().map(|r| r.display().to_string()),
        "stride": a.stride,
        "resize": a.resize,
        "action_names": ds.info()["features"]["action"]["names"].clone(),
        "overall": summarize(&all, ad),
        "episodes": rows,
    });
    print_table(&result, ad);
    if let Some(out) = &a.out {
        std::fs::write(out, serde_json::to_string_pretty(&result)?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("results: {}", out.display());
    }
    Ok(())
}

/// Frame `t` of episode `ep` as the LIBERO client sends it.
fn observation(
    ds: &LeRobotDataset,
    profile: &RobotProfile,
    ep: usize,
    t: usize,
    resize: usize,
) -> anyhow::Result<Value> {
    let mut entries: Vec<(String, Value)> = Vec::new();
    for (img, (key, _)) in ds.images(ep, t)?.iter().zip(&profile.images) {
        let frame = Tensor::from_slice(&img.data, (img.height, img.width, 3), &Device::Cpu)?;
        let sent = if resize > 0 {
            resize_with_pad_u8(&frame, resize)?
        } else {
            frame
        };
        let (h, w, _) = sent.dims3()?;
        let data = sent.flatten_all()?.to_vec1::<u8>()?;
        entries.push((
            key.clone(),
            Value::NdArray(NdArray::from_u8(&[h, w, 3], &data)?),
        ));
    }
    let state = ds.state(ep, t)?;
    entries.push((
        profile.state.clone(),
        Value::NdArray(NdArray::from_f32(&[state.len()], state)?),
    ));
    entries.push((
        profile.prompt.clone(),
        Value::String(ds.task(ep, t)?.to_string()),
    ));
    // The recorded depth, for a checkpoint whose geometry expert reads it.
    for (camera, keys) in ds.camera_keys().iter().zip(&profile.images) {
        let depth_key = depth_key_of(camera);
        let Some(route) = profile.depth.iter().find(|d| d.image == keys.0) else {
            continue;
        };
        if !ds.depth_keys().contains(&depth_key) {
            continue;
        }
        let d = ds.depth(ep, &depth_key, t)?;
        let k = ds
            .depth_intrinsics(&depth_key)?
            .with_context(|| format!("{depth_key}: no depth.intrinsics"))?;
        entries.push((
            route.depth.clone(),
            Value::NdArray(NdArray::from_f32(&[d.height, d.width], &d.metres)?),
        ));
        let flat: Vec<f64> = k.iter().flatten().copied().collect();
        entries.push((
            route.intrinsics.clone(),
            Value::NdArray(NdArray::from_slice(&[3, 3], &flat)?),
        ));
    }
    entries.push((
        "episode_id".into(),
        Value::String(format!("open-loop/{ep}")),
    ));
    Ok(Value::Map(entries))
}

fn query_error(got: &[f32], want: &[Vec<f32>], pad: &[bool], ad: usize) -> QueryError {
    let mut chunk = vec![0f64; ad];
    let mut steps = 0;
    for (k, (a, &p)) in want.iter().zip(pad).enumerate() {
        if p {
            continue;
        }
        steps += 1;
        for d in 0..ad {
            chunk[d] += (got[k * ad + d] as f64 - a[d] as f64).abs();
        }
    }
    let first = (0..ad)
        .map(|d| (got[d] as f64 - want[0][d] as f64).abs())
        .collect();
    QueryError {
        first,
        chunk: chunk.iter().map(|s| s / steps.max(1) as f64).collect(),
        steps,
    }
}

/// Mean absolute error per dim of the first action and over the whole chunk.
fn summarize(errs: &[QueryError], ad: usize) -> Json {
    let n = errs.len().max(1) as f64;
    let mean = |f: &dyn Fn(&QueryError) -> &Vec<f64>| -> Vec<f64> {
        (0..ad)
            .map(|d| errs.iter().map(|e| f(e)[d]).sum::<f64>() / n)
            .collect()
    };
    json!({
        "queries": errs.len(),
        "mean_chunk_steps": errs.iter().map(|e| e.steps).sum::<usize>() as f64 / n,
        "first_action_mae": mean(&|e| &e.first),
        "chunk_mae": mean(&|e| &e.chunk),
    })
}

fn print_table(result: &Json, ad: usize) {
    let names: Vec<String> = result["action_names"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|v| v.as_str().unwrap_or("?").to_string())
                .collect()
        })
        .unwrap_or_else(|| (0..ad).map(|d| format!("a{d}")).collect());
    println!("| episode | queries | {} |", names.join(" | "));
    println!("|---|---:|{}", "---:|".repeat(ad));
    let row = |label: String, e: &Json| {
        let cells: Vec<String> = (0..ad)
            .map(|d| format!("{:.3}", e["chunk_mae"][d].as_f64().unwrap_or(f64::NAN)))
            .collect();
        println!("| {label} | {} | {} |", e["queries"], cells.join(" | "));
    };
    for r in result["episodes"].as_array().into_iter().flatten() {
        row(r["episode"].to_string(), &r["errors"]);
    }
    row("all".into(), &result["overall"]);
    println!("(mean absolute error over each chunk's steps inside the episode, robot units)");
}
