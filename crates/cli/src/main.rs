//! `strata`: the StrataVLA command-line tool.

mod bench;
mod checkpoint_init;
mod dataset;
mod demo;
mod device;
mod eval;
mod geometry;
mod open_loop;
mod serve;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{ArgAction, Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "strata",
    version,
    about = "StrataVLA: hierarchical 3D geometric grounding for VLA policies"
)]
struct Cli {
    /// More log output on stderr: -v debug, -vv trace (default: info).
    #[arg(short, long, action = ArgAction::Count, global = true)]
    verbose: u8,
    /// Less log output: -q warnings and errors only, -qq errors only. RUST_LOG directives
    /// (tracing-subscriber EnvFilter syntax, e.g. `strata_serve=debug`) apply on top; a bare
    /// level in RUST_LOG replaces this one.
    #[arg(short, long, action = ArgAction::Count, global = true, conflicts_with = "verbose")]
    quiet: u8,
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

/// The level `-v` / `-q` choose.
fn log_level(verbose: u8, quiet: u8) -> &'static str {
    match (verbose, quiet) {
        (0, 0) => "info",
        (1, _) => "debug",
        (_, 0) => "trace",
        (_, 1) => "warn",
        _ => "error",
    }
}

/// The filter of every command: the flags' level for everything, then RUST_LOG's directives
/// (a target-less level in RUST_LOG replaces the flags' one, as with env_logger).
fn log_filter(level: &str, rust_log: &str) -> tracing_subscriber::EnvFilter {
    use tracing_subscriber::filter::LevelFilter;
    let bare_level = rust_log.split(',').map(str::trim).any(|d| {
        // (an empty string parses as a level too)
        !d.is_empty() && !d.contains('=') && !d.contains('[') && d.parse::<LevelFilter>().is_ok()
    });
    let directives = if bare_level {
        rust_log.to_string()
    } else {
        format!("{level},{rust_log}")
    };
    tracing_subscriber::EnvFilter::builder().parse_lossy(directives)
}

/// One tracing setup for every command: to stderr, ANSI colours only on a terminal. The `log`
/// records of library crates (e.g. strata-models' truncated-prompt warning) reach it through
/// tracing-subscriber's `tracing-log` bridge.
fn init_logging(verbose: u8, quiet: u8) {
    use std::io::IsTerminal;
    let rust_log = std::env::var("RUST_LOG").unwrap_or_default();
    tracing_subscriber::fmt()
        .with_env_filter(log_filter(log_level(verbose, quiet), &rust_log))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(verbose > 0)
        .init();
}

/// Rust ignores SIGPIPE, so `println!` into a closed pipe (`strata train --print-config | head`)
/// panics. Commands that only print get the default back and end quietly, as Unix tools do;
/// `serve`, `eval` and `bench` keep ignoring it: they own sockets, child processes and cleanup,
/// and handle a closed peer as an error.
fn default_sigpipe_unless_serving(command: &Command) {
    #[cfg(unix)]
    if !matches!(
        command,
        Command::Serve(_) | Command::Eval(_) | Command::Bench(_)
    ) {
        // SAFETY: before any thread is started; SIG_DFL is a valid disposition.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
}

/// Keeps freed tensor buffers in the process instead of handing them back to the kernel.
/// candle allocates a fresh buffer for every op's output; glibc serves buffers above its mmap
/// threshold (128 KiB to 32 MiB, adaptive) with `mmap` and unmaps them on free, so every op paid
/// page faults and zeroing for new pages: about a quarter of a tiny π0 training update in
/// `perf`. With both thresholds at 1 GiB the heap reuses the memory. Measured on the 2-core VM,
/// 12 updates of the overfit check's π0 (batch 8, one thread, alternating runs): median
/// 1.97 / 1.99 s per update without, 1.69 / 1.40 s with; peak RSS 787 / 794 MiB.
/// `GLIBC_TUNABLES` set by the user wins.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        const GIB: libc::c_int = 1 << 30;
        // SAFETY: mallopt only changes allocator parameters; called before any thread starts.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, GIB);
            libc::mallopt(libc::M_TRIM_THRESHOLD, GIB);
        }
    }
}

/// candle 0.11 runs its element-wise ops on its own thread pool, beside the rayon pool the GEMM
/// and our kernels use; after each op its idle workers spin 25,000 rounds before parking. On a
/// machine with as many cores as threads those spins take the cores from the rayon workers of
/// the next GEMM. Issue 16's side-by-side runs on the 2-core VM (π0 mid chunk, 5 alternating
/// rounds each): median 764 ms at candle's default, 536 ms at 100 rounds. Set before any
/// thread starts; `CANDLE_BARRIER_POOL_SPIN_LIMIT` set by the user wins.
fn short_candle_spin() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "100");
    }
}

fn main() -> ExitCode {
    keep_freed_memory();
    short_candle_spin();
    let cli = Cli::parse();
    default_sigpipe_unless_serving(&cli.command);
    init_logging(cli.verbose, cli.quiet);
    let result = match cli.command {
        Command::Demo(args) => demo::run(args).map(|()| ExitCode::SUCCESS),
        Command::Golden {
            dirs,
            device,
            tolerance,
        } => golden(dirs, device, tolerance),
        Command::Geometry(args) => geometry::run(args).map(|()| ExitCode::SUCCESS),
        Command::Bench(cmd) => bench::run(cmd).map(|()| ExitCode::SUCCESS),
        Command::Serve(args) => serve::run(args),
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
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

fn golden(
    dirs: Vec<PathBuf>,
    device: device::DeviceArgs,
    tolerance: Option<f64>,
) -> anyhow::Result<ExitCode> {
    // bf16 on the CPU loads f32 tensors and rounds the matrix products to bf16: held
    // to bf16's low-precision tolerance, which a f32 model dtype would not raise to.
    let cpu_bf16 = device.model_dtype() != device.dtype;
    let bf16_default = cpu_bf16 && tolerance.is_none();
    let tolerance = match tolerance {
        None if cpu_bf16 => strata_golden::low_precision_tolerance(device.dtype),
        t => t,
    };
    let opts = strata_golden::RunOptions {
        device: device.open()?,
        dtype: device.model_dtype(),
        tolerance,
    };
    let env_dirs = strata_golden::env_fixture_dirs();
    let mut dirs = if dirs.is_empty() {
        match strata_golden::repo_fixture_dir() {
            Ok(repo) => vec![repo],
            // Outside a checkout, $STRATA_GOLDEN_DIR alone names what to run.
            Err(e) if !env_dirs.is_empty() => {
                tracing::info!("{e:#}; running $STRATA_GOLDEN_DIR only");
                Vec::new()
            }
            Err(e) => return Err(e),
        }
    } else {
        dirs
    };
    dirs.extend(env_dirs);
    if opts.device.is_cuda() || device.dtype != candle_core::DType::F32 || tolerance.is_some() {
        println!(
            "# device {}, dtype {}, float tolerance {}",
            device.device,
            device.dtype_name(),
            match (
                tolerance,
                strata_golden::low_precision_tolerance(opts.dtype)
            ) {
                (Some(t), _) if bf16_default => format!(
                    "{t:.2e} = {} unit roundoffs of bf16 (bf16 products, f32 tensors)",
                    strata_golden::LOW_PRECISION_ROUNDINGS
                ),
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

/// `{e:#}` without repeats: many errors already quote their source in their own message
/// (`path: io error`), which anyhow's chain would print a second time.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.is_empty() {
            out = text;
        } else if !out.ends_with(&text) {
            out = format!("{out}: {text}");
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every argument of every (sub)command, with the path of commands leading to it.
    fn all_args(cmd: &clap::Command, path: &str, out: &mut Vec<(String, clap::Arg)>) {
        for a in cmd.get_arguments() {
            out.push((path.to_string(), a.clone()));
        }
        for sub in cmd.get_subcommands() {
            all_args(sub, &format!("{path} {}", sub.get_name()), out);
        }
    }

    #[test]
    fn every_argument_has_a_help_line() {
        let mut cmd = Cli::command();
        cmd.build();
        let mut args = Vec::new();
        all_args(&cmd, "strata", &mut args);
        assert!(args.len() > 100, "walked only {} arguments", args.len());
        let missing: Vec<String> = args
            .iter()
            .filter(|(_, a)| a.get_help().is_none() && a.get_long_help().is_none())
            .map(|(path, a)| format!("{path} {}", a.get_id()))
            .collect();
        assert!(missing.is_empty(), "arguments without help: {missing:#?}");
        // Every subcommand says what it does, too.
        fn undocumented(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
            for sub in cmd.get_subcommands() {
                let p = format!("{path} {}", sub.get_name());
                if sub.get_name() != "help" && sub.get_about().is_none() {
                    out.push(p.clone());
                }
                undocumented(sub, &p, out);
            }
        }
        let mut subs = Vec::new();
        undocumented(&cmd, "strata", &mut subs);
        assert!(subs.is_empty(), "subcommands without help: {subs:#?}");
    }

    #[test]
    fn the_walk_sees_an_argument_without_help() {
        let cmd = clap::Command::new("t")
            .subcommand(clap::Command::new("s").arg(clap::Arg::new("bare").long("bare")));
        let mut args = Vec::new();
        all_args(&cmd, "t", &mut args);
        assert!(args
            .iter()
            .any(|(p, a)| p == "t s" && a.get_id() == "bare" && a.get_help().is_none()));
    }

    #[test]
    fn verbosity_flags_choose_the_level() {
        assert_eq!(log_level(0, 0), "info");
        assert_eq!(log_level(1, 0), "debug");
        assert_eq!(log_level(2, 0), "trace");
        assert_eq!(log_level(0, 1), "warn");
        assert_eq!(log_level(0, 2), "error");
    }

    /// Whether (info in strata_serve, warn in strata_models, debug in strata_serve) pass.
    fn passes(filter: tracing_subscriber::EnvFilter) -> (bool, bool, bool) {
        use tracing::Level;
        use tracing_subscriber::prelude::*;
        let sub = tracing_subscriber::registry().with(filter);
        tracing::subscriber::with_default(sub, || {
            (
                tracing::enabled!(target: "strata_serve", Level::INFO),
                tracing::enabled!(target: "strata_models", Level::WARN),
                tracing::enabled!(target: "strata_serve", Level::DEBUG),
            )
        })
    }

    #[test]
    fn rust_log_adds_to_the_flags_level() {
        assert_eq!(passes(log_filter("info", "")), (true, true, false));
        assert_eq!(passes(log_filter("warn", "")), (false, true, false));
        // A targeted directive adds to the flags' level ...
        assert_eq!(
            passes(log_filter("warn", "strata_serve=debug")),
            (true, true, true)
        );
        // ... a bare level replaces it.
        assert_eq!(passes(log_filter("info", "error")), (false, false, false));
        assert_eq!(passes(log_filter("warn", "debug")), (true, true, true));
        assert_eq!(passes(log_filter("info", "off")), (false, false, false));
    }
}
