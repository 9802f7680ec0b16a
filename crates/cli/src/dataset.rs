//! `strata norm-stats` (openpi's `scripts/compute_norm_stats.py`) and `strata dataset info |
//! validate | frame`: the dataset commands a LeRobot / openpi user reaches for. The work is in
//! `strata_data::{norm_stats, inspect, validate}`; this file parses arguments and prints.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use strata_data::inspect::{frame_at, locate_frame, DatasetInfo};
use strata_data::norm_stats::{compute_norm_stats, NormStatsOptions, QuantileMethod};
use strata_data::validate::{validate_dataset, ValidateOptions};
use strata_data::LeRobotDataset;

#[derive(Args)]
pub struct NormStatsArgs {
    /// LeRobot dataset folder (v3.0 or v2.1: the folder holding meta/info.json).
    #[arg(long)]
    dataset: PathBuf,
    /// Where to write: a file, or an existing folder (or one ending in '/') to write
    /// norm_stats.json into, as openpi's normalize.save(directory). Default:
    /// DATASET/norm_stats.json.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Action rows counted per frame. openpi's compute_norm_stats counts each frame's action
    /// chunk of the model's action_horizon (50 for pi0), the last action repeated past an
    /// episode's end; 1 counts every action once.
    #[arg(long, default_value_t = 1)]
    action_horizon: usize,
    /// How q01 / q99 are computed.
    #[arg(long, value_enum, default_value_t = Quantiles::Exact)]
    quantiles: Quantiles,
    /// Stats of delta actions in the first N dims, as openpi's DeltaActions transform gives
    /// them (pi0_libero: 6, the gripper absolute): each chunk row minus the frame's state. With
    /// exact quantiles every chunk row is kept (frames × horizon × dims values); use
    /// --quantiles binned on large datasets.
    #[arg(long, default_value_t = 0)]
    delta_action_dims: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Quantiles {
    /// np.quantile (linear interpolation) over every row.
    Exact,
    /// openpi's RunningStats estimate: 5000-bin histograms re-binned as the range grows.
    Binned,
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Summarize a dataset: version, episodes, frames, fps, features (shape, dtype), cameras
    /// (codec, resolution), tasks and which statistics are present.
    Info(InfoArgs),
    /// Check every file of a dataset and list every problem (file and row or frame); exits 1
    /// when anything is wrong.
    Validate(ValidateArgs),
    /// Write the decoded RGB frame at a global frame index as PNG (every camera side by side
    /// unless --camera), i.e. what a policy is fed.
    Frame(FrameArgs),
}

#[derive(Args)]
pub struct InfoArgs {
    /// LeRobot dataset folder (the folder holding meta/info.json).
    dataset: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct ValidateArgs {
    /// LeRobot dataset folder (the folder holding meta/info.json).
    dataset: PathBuf,
    /// Print the report as JSON instead of text.
    #[arg(long)]
    json: bool,
    /// Only probe the videos (declared frame counts) instead of decoding every frame and image.
    #[arg(long)]
    no_decode: bool,
    /// Allowed deviation of a timestamp step from 1/fps, in seconds (lerobot's
    /// check_timestamps_sync uses 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    timestamp_tolerance: f64,
}

#[derive(Args)]
pub struct FrameArgs {
    /// LeRobot dataset folder (the folder holding meta/info.json).
    dataset: PathBuf,
    /// Global frame index (the dataset's `index` column, 0..total frames).
    #[arg(long)]
    index: usize,
    /// Only this camera (a feature key such as observation.images.image); default: all cameras
    /// side by side in meta/info.json order.
    #[arg(long)]
    camera: Option<String>,
    /// PNG file to write.
    #[arg(long)]
    out: PathBuf,
}

fn open(path: &Path) -> anyhow::Result<LeRobotDataset> {
    LeRobotDataset::open(path).with_context(|| {
        format!(
            "cannot open the dataset {} (`strata dataset validate {}` lists every problem)",
            path.display(),
            path.display()
        )
    })
}

fn bar(message: &'static str) -> ProgressBar {
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{msg:>14} [{bar:30}] {pos}/{len} ({eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(message);
    bar
}

/// openpi's `normalize.save(directory)` writes `directory/norm_stats.json`.
fn stats_path(args: &NormStatsArgs) -> PathBuf {
    match &args.out {
        None => args.dataset.join("norm_stats.json"),
        Some(p) if p.is_dir() || p.as_os_str().to_string_lossy().ends_with('/') => {
            p.join("norm_stats.json")
        }
        Some(p) => p.clone(),
    }
}

pub fn run_norm_stats(args: NormStatsArgs) -> anyhow::Result<()> {
    let ds = open(&args.dataset)?;
    let options = NormStatsOptions {
        action_horizon: args.action_horizon,
        quantiles: match args.quantiles {
            Quantiles::Exact => QuantileMethod::Exact,
            Quantiles::Binned => QuantileMethod::Binned,
        },
        delta_action_dims: args.delta_action_dims,
    };
    let progress = bar("Computing stats");
    progress.set_length(ds.num_frames() as u64);
    let stats = compute_norm_stats(&ds, options, &mut |done, _| {
        progress.set_position(done as u64)
    })?;
    progress.finish_and_clear();
    let path = stats_path(&args);
    println!("Writing stats to: {}", path.display());
    stats.write(&path)?;
    println!(
        "state: {} dims over {} frames; actions: {} dims over {} rows (action horizon {}); quantiles {}",
        stats.state.dim(),
        stats.frames,
        stats.actions.dim(),
        stats.action_rows,
        args.action_horizon,
        match args.quantiles {
            Quantiles::Exact => "exact (np.quantile, linear)",
            Quantiles::Binned => "binned (openpi RunningStats, 5000 bins)",
        }
    );
    for (key, s) in [("state", &stats.state), ("actions", &stats.actions)] {
        for d in 0..s.dim() {
            println!(
                "  {key:7} [{d:2}] mean {:>11.5} std {:>10.5} q01 {:>11.5} q99 {:>11.5}",
                s.mean[d], s.std[d], s.q01[d], s.q99[d]
            );
        }
    }
    Ok(())
}

pub fn run_dataset(cmd: DatasetCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        DatasetCommand::Info(a) => info(a).map(|()| ExitCode::SUCCESS),
        DatasetCommand::Validate(a) => validate(a),
        DatasetCommand::Frame(a) => frame(a).map(|()| ExitCode::SUCCESS),
    }
}

fn info(args: InfoArgs) -> anyhow::Result<()> {
    let ds = open(&args.dataset)?;
    let info = DatasetInfo::of(&ds);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        print!("{info}");
    }
    Ok(())
}

fn validate(args: ValidateArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        args.timestamp_tolerance >= 0.0,
        "--timestamp-tolerance must be >= 0, got {}",
        args.timestamp_tolerance
    );
    let options = ValidateOptions {
        decode: !args.no_decode,
        timestamp_tolerance_s: args.timestamp_tolerance,
    };
    let progress = bar("validating");
    let report = validate_dataset(&args.dataset, &options, &mut |stage, done, total| {
        progress.set_message(stage.to_string());
        progress.set_length(total as u64);
        progress.set_position(done as u64);
    });
    progress.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for p in &report.problems {
            println!("{p}");
        }
        let c = &report.checked;
        println!(
            "checked {} ({}): {} files, {} episodes, {} frames, {} video frames and {} images decoded{}",
            report.root.display(),
            report.codebase_version.as_deref().unwrap_or("unknown version"),
            c.files,
            c.episodes,
            c.frames,
            c.video_frames_decoded,
            c.images_decoded,
            if options.decode { "" } else { " (--no-decode)" }
        );
        match report.problems.len() {
            0 => println!("OK: no problems found"),
            n => println!("{n} problem(s) found"),
        }
    }
    Ok(if report.is_ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn frame(args: FrameArgs) -> anyhow::Result<()> {
    let ds = open(&args.dataset)?;
    let (episode, t) = locate_frame(&ds, args.index)?;
    let img = frame_at(&ds, args.index, args.camera.as_deref())?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, img.to_png()?)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let cameras = match &args.camera {
        Some(c) => c.clone(),
        None => ds.camera_keys().join(" | "),
    };
    println!(
        "wrote {}: {}x{} RGB (W×H), frame {} = episode {} frame {t}, task {:?}, cameras: {cameras}",
        args.out.display(),
        img.width,
        img.height,
        args.index,
        ds.episodes()[episode].index,
        ds.task(episode, t)?
    );
    Ok(())
}
