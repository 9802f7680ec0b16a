//! `strata`: the StrataVLA command-line tool.

mod bench;
mod checkpoint_init;
mod dataset;
mod demo;
mod device;
mod eval;
mod geometry;
mod serve;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "strata",
    version,
    about = "StrataVLA: hierarchical 3D geometric grounding for VLA policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Play a short built-in episode with a small random-weight StrataVLA and show routing,
    /// cache and latency per step.
    Demo(demo::DemoArgs),
    /// Check strata's models against the golden fixtures made by the official PyTorch code.
    ///
    /// Without DIR, runs the repository's fixtures (tests/fixtures/golden). Every folder in
    /// $STRATA_GOLDEN_DIR (colon-separated) is always added. Prints one line per fixture output
    /// and exits non-zero on any FAIL.
    Golden {
        /// Fixture folders to run instead of the repository's own.
        dirs: Vec<PathBuf>,
        #[command(flatten)]
        device: device::DeviceArgs,
        /// Hold every float output to this tolerance instead (default: the fixture's own, raised
        /// to 16 unit roundoffs for bf16/f16: 6.25e-2 / 7.8e-3).
        #[arg(long)]
        tolerance: Option<f64>,
    },
    /// Compute the StrataVLA geometry memory (paper Eq. 1) of camera images with a VGGT checkpoint.
    Geometry(geometry::GeometryArgs),
    /// Serve a StrataVLA checkpoint over openpi's websocket policy protocol.
    Serve(serve::ServeArgs),
    /// Checkpoint tools.
    #[command(subcommand)]
    Checkpoint(checkpoint_init::CheckpointCommand),
    /// Benchmarks (write JSON results).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Two-stage StrataVLA training on a LeRobot dataset (paper Appendix "Two-Stage
    /// Optimization"): Stage I adapters + router, Stage II everything except VGGT.
    Train(train::TrainArgs),
    /// Per-task geometry gain g_k on the dev split (geometry disabled vs enabled): the weak
    /// router labels `strata train --gains` reads.
    Gain(train::GainArgs),
    /// Evaluation in the LIBERO simulator, and cache statistics of recorded frames.
    #[command(subcommand)]
    Eval(eval::EvalCommand),
    /// openpi's compute_norm_stats: per-dimension mean, std, q01, q99 of a LeRobot dataset's
    /// state and actions, written as openpi's norm_stats.json.
    NormStats(dataset::NormStatsArgs),
    /// LeRobot dataset tools: info, validate, frame.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => demo::run(args).map(|()| ExitCode::SUCCESS),
        Command::Golden {
            dirs,
            device,
            tolerance,
        } => golden(dirs, device, tolerance),
        Command::Geometry(args) => geometry::run(args).map(|()| ExitCode::SUCCESS),
        Command::Bench(cmd) => bench::run(cmd).map(|()| ExitCode::SUCCESS),
        Command::Serve(args) => serve::run(args).map(|()| ExitCode::SUCCESS),
        Command::Checkpoint(cmd) => checkpoint_init::run(cmd).map(|()| ExitCode::SUCCESS),
        Command::Eval(cmd) => eval::run(cmd).map(|()| ExitCode::SUCCESS),
        Command::Train(args) => train::run_train(args).map(|()| ExitCode::SUCCESS),
        Command::Gain(args) => train::run_gain(args).map(|()| ExitCode::SUCCESS),
        Command::NormStats(args) => dataset::run_norm_stats(args).map(|()| ExitCode::SUCCESS),
        Command::Dataset(cmd) => dataset::run_dataset(cmd),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn golden(
    dirs: Vec<PathBuf>,
    device: device::DeviceArgs,
    tolerance: Option<f64>,
) -> anyhow::Result<ExitCode> {
    let opts = strata_golden::RunOptions {
        device: device.open()?,
        dtype: device.dtype,
        tolerance,
    };
    let mut dirs = if dirs.is_empty() {
        vec![strata_golden::repo_fixture_dir()]
    } else {
        dirs
    };
    dirs.extend(strata_golden::env_fixture_dirs());
    if opts.device.is_cuda() || opts.dtype != candle_core::DType::F32 || tolerance.is_some() {
        println!(
            "# device {}, dtype {}, float tolerance {}",
            device.device,
            device.dtype_name(),
            match (
                tolerance,
                strata_golden::low_precision_tolerance(opts.dtype)
            ) {
                (Some(t), _) => format!("{t:.1e} (--tolerance)"),
                (None, Some(t)) => format!(
                    "max(fixture, {t:.2e} = {} unit roundoffs)",
                    strata_golden::LOW_PRECISION_ROUNDINGS
                ),
                (None, None) => "the fixtures'".into(),
            }
        );
    }
    let report = strata_golden::run_dirs_with(&dirs, &opts)?;
    let mut dir = None;
    for line in &report.lines {
        if dir != Some(&line.dir) {
            println!("# {}", line.dir.display());
            dir = Some(&line.dir);
        }
        println!("{line}");
    }
    println!(
        "golden: {} passed, {} failed, {} skipped",
        report.passed(),
        report.failed(),
        report.skipped()
    );
    if report.passed() + report.failed() == 0 {
        anyhow::bail!("no fixture output was compared in {dirs:?}");
    }
    Ok(if report.failed() > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
