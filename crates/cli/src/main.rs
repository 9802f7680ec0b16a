//! `strata`: the StrataVLA command-line tool.

mod bench;
mod checkpoint_init;
mod demo;
mod geometry;
mod serve;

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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => demo::run(args).map(|()| ExitCode::SUCCESS),
        Command::Golden { dirs } => golden(dirs),
        Command::Geometry(args) => geometry::run(args).map(|()| ExitCode::SUCCESS),
        Command::Bench(cmd) => bench::run(cmd).map(|()| ExitCode::SUCCESS),
        Command::Serve(args) => serve::run(args).map(|()| ExitCode::SUCCESS),
        Command::Checkpoint(cmd) => checkpoint_init::run(cmd).map(|()| ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn golden(dirs: Vec<PathBuf>) -> anyhow::Result<ExitCode> {
    let mut dirs = if dirs.is_empty() {
        vec![strata_golden::repo_fixture_dir()]
    } else {
        dirs
    };
    dirs.extend(strata_golden::env_fixture_dirs());
    let report = strata_golden::run_dirs(&dirs)?;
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
