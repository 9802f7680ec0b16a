//! `strata eval …`: LIBERO in the loop.
//!
//! - `strata eval libero` starts `strata serve` (this same binary) on a free port, runs the
//!   Python LIBERO client (`tools/libero/eval_libero.py`, openpi's LIBERO protocol; compiled into
//!   this binary) against it, prints the suite table and always stops the server, also on errors
//!   and Ctrl-C.
//! - `strata eval cache-stats` replays frames recorded with `--record` through the real
//!   geometry cache (dHash keys, LRU, and with a checkpoint the full StrataVLA step, so router
//!   skips are real) and prints hits / writes / skips / peak entries per episode and overall.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{json, Value as Json};
use strata_serve::msgpack::{NdArray, Value};
use strata_serve::server::{RobotProfile, Runner};
use strata_vla::{dhash, CacheStats, GeometryCache, Route, RouteCounts};

/// The Python side, compiled in so the binary does not depend on where the repository is.
const CLIENT_FILES: [(&str, &str); 4] = [
    ("sim.py", include_str!("../../../tools/libero/sim.py")),
    // The episode's pick-and-place milestones read the scene as the oracle does.
    (
        "progress.py",
        include_str!("../../../tools/libero/progress.py"),
    ),
    ("oracle.py", include_str!("../../../tools/libero/oracle.py")),
    (
        "eval_libero.py",
        include_str!("../../../tools/libero/eval_libero.py"),
    ),
];

/// `tools/libero/make_venv.sh` and its pinned requirements, for `strata eval libero-venv`.
const VENV_FILES: [(&str, &str); 2] = [
    (
        "make_venv.sh",
        include_str!("../../../tools/libero/make_venv.sh"),
    ),
    (
        "requirements.txt",
        include_str!("../../../tools/libero/requirements.txt"),
    ),
];

/// Where a strata checkout keeps its LIBERO venv (`tools/libero/make_venv.sh target/libero-venv`),
/// relative to the checkout's root.
const REPO_VENV: &str = "target/libero-venv";

/// LIBERO benchmark suites (LIBERO's `benchmark.get_benchmark_dict()` names).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
#[value(rename_all = "snake_case")]
pub enum Suite {
    LiberoSpatial,
    LiberoObject,
    LiberoGoal,
    #[value(name = "libero_10")]
    Libero10,
    #[value(name = "libero_90")]
    Libero90,
}

impl Suite {
    fn name(self) -> &'static str {
        match self {
            Suite::LiberoSpatial => "libero_spatial",
            Suite::LiberoObject => "libero_object",
            Suite::LiberoGoal => "libero_goal",
            Suite::Libero10 => "libero_10",
            Suite::Libero90 => "libero_90",
        }
    }
}

/// Which evaluation protocol the LIBERO client follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    /// openpi's examples/libero/main.py: render 256, resize-with-pad 224, success = done.
    Openpi,
    /// lerobot's LIBERO env: render 360, spatial max steps 280, success = done or
    /// check_success().
    Lerobot,
}

impl Protocol {
    fn name(self) -> &'static str {
        match self {
            Protocol::Openpi => "openpi",
            Protocol::Lerobot => "lerobot",
        }
    }
}

#[derive(Subcommand)]
pub enum EvalCommand {
    /// Evaluate a checkpoint in the LIBERO simulator (openpi's LIBERO protocol, or lerobot's):
    /// serves it with `strata serve`, runs the Python LIBERO client against it and prints the
    /// suite table.
    ///
    /// Needs the LIBERO venv: `strata eval libero-venv DIR` (or, in a checkout,
    /// `tools/libero/make_venv.sh target/libero-venv`) and `apt-get install -y libosmesa6`.
    Libero(LiberoArgs),
    /// Replay frames recorded by `strata eval libero --record DIR` through the geometry cache
    /// and print hits / writes / router skips / peak entries per episode and overall.
    ///
    /// With --checkpoint every frame pair runs the checkpoint's full StrataVLA step (router,
    /// dHash cache, VGGT on misses), so skips and hits are the policy's own; without it only the
    /// dHash keys and the LRU cache run and every step counts as geometry-active.
    CacheStats(CacheStatsArgs),
    /// Compare a checkpoint's action chunks with a LeRobot dataset's recorded ones, frame by
    /// frame, through the serving path (the frames sent as the LIBERO client sends them), and
    /// print the mean absolute error per action dim.
    OpenLoop(crate::open_loop::OpenLoopArgs),
    /// Make the Python venv `strata eval libero` needs (LIBERO, MuJoCo 2.3.7, openpi-client;
    /// PyPI, ~2 GB) with the pinned tools/libero/make_venv.sh compiled into this binary, then
    /// pass `--python DIR/bin/python` or set STRATA_LIBERO_PYTHON.
    LiberoVenv(VenvArgs),
}

#[derive(Args)]
pub struct VenvArgs {
    /// Folder of the new venv (re-running on a finished one does nothing).
    dir: PathBuf,
}

#[derive(Args)]
pub struct LiberoArgs {
    /// Checkpoint folder to serve (as for `strata serve`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// VGGT checkpoint (folder or file); default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// LIBERO suite.
    #[arg(long, value_enum, default_value_t = Suite::LiberoSpatial)]
    suite: Suite,
    /// Task ids, comma-separated (default: every task of the suite).
    #[arg(long)]
    tasks: Option<String>,
    /// Episodes per task, from the task's init states in order (default: the protocol's, 50
    /// for openpi, 10 for lerobot).
    #[arg(long)]
    trials: Option<usize>,
    /// Step budget per episode, settle steps not counted (default: the protocol's per suite).
    #[arg(long)]
    max_steps: Option<usize>,
    /// Camera resolution (default: the protocol's, 256 for openpi, 360 for lerobot).
    #[arg(long)]
    render_size: Option<usize>,
    /// Evaluation protocol (camera size, preprocessing, step budget, success test).
    #[arg(long, value_enum, default_value_t = Protocol::Openpi)]
    protocol: Protocol,
    /// Actions executed per policy query (default 5).
    #[arg(long)]
    replan_steps: Option<usize>,
    /// Seed of the simulator (the client's default without it).
    #[arg(long)]
    seed: Option<u64>,
    /// Save every observation sent to the policy here (PNG frames, states and prompt per
    /// episode), for `strata eval cache-stats`.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Write one mp4 per episode here (renders every step: slower).
    #[arg(long)]
    video_dir: Option<PathBuf>,
    /// Python of the LIBERO venv. Default: $STRATA_LIBERO_PYTHON, else target/libero-venv of
    /// the strata checkout around the current folder (make one anywhere with `strata eval
    /// libero-venv DIR`).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Where to write the results JSON (episodes, tasks, suite); default: not kept.
    #[arg(long)]
    out: Option<PathBuf>,
    /// How long to wait for the server to load the checkpoint and answer /healthz.
    #[arg(long, default_value_t = 300)]
    server_timeout_s: u64,
    /// Serve without the geometry cache (`strata serve --no-cache`: VGGT on every
    /// geometry-active step), the paper's SR−C column; the results JSON records
    /// `settings.geometry_cache`.
    #[arg(long)]
    no_cache: bool,
    /// Where the server runs the policy (passed on to `strata serve`).
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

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

pub fn run(cmd: EvalCommand) -> anyhow::Result<()> {
    match cmd {
        EvalCommand::Libero(a) => libero(a),
        EvalCommand::CacheStats(a) => cache_stats(a),
        EvalCommand::OpenLoop(a) => crate::open_loop::run(a),
        EvalCommand::LiberoVenv(a) => libero_venv(a),
    }
}

/// Writes the compiled-in make_venv.sh + requirements.txt to a temporary folder and runs it.
fn libero_venv(a: VenvArgs) -> anyhow::Result<()> {
    let work = tempfile::tempdir()?;
    for (name, text) in VENV_FILES {
        std::fs::write(work.path().join(name), text)?;
    }
    let status = Command::new("bash")
        .arg(work.path().join("make_venv.sh"))
        .arg(&a.dir)
        .status()
        .context("running bash (needed to make the LIBERO venv)")?;
    if !status.success() {
        bail!(
            "making the LIBERO venv in {} failed ({status}; its output is above)",
            a.dir.display()
        );
    }
    println!(
        "LIBERO venv ready: pass --python {} (rendering also needs `apt-get install -y libosmesa6`)",
        a.dir.join("bin/python").display()
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// strata eval libero

/// Set by the first SIGINT / SIGTERM while an evaluation runs: the server's signal counter
/// ([`strata_serve::server::shutdown_signals`]) on a thread of its own, since the evaluation
/// loop is synchronous.
fn interrupt_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::spawn(move || {
        rt.block_on(async {
            let mut signals = strata_serve::server::shutdown_signals();
            // The counter's sender lives as long as the runtime, so this returns on a signal.
            let _ = signals.wait_for(|&n| n > 0).await;
        });
        f.store(true, Ordering::SeqCst);
    });
    Ok(flag)
}

/// A child process that is killed when this goes out of scope (error paths and interrupts
/// included).
struct ChildGuard {
    child: Child,
    name: &'static str,
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Whether `GET /healthz` answers 200.
fn healthy(port: u16) -> bool {
    let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    if s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .is_err()
    {
        return false;
    }
    let mut buf = [0u8; 64];
    let n = s.read(&mut buf).unwrap_or(0);
    buf[..n].starts_with(b"HTTP/1.1 200")
}

fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// The strata checkout holding `dir` (the first ancestor with tools/libero/make_venv.sh).
fn enclosing_checkout(dir: &Path) -> Option<PathBuf> {
    dir.ancestors()
        .find(|d| d.join("tools/libero/make_venv.sh").is_file())
        .map(Path::to_path_buf)
}

/// `--python`, else $STRATA_LIBERO_PYTHON, else the venv of the checkout around the current
/// folder: looked up at run time, so an installed binary works from any folder.
fn python_for(arg: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let py = match arg.or_else(|| std::env::var_os("STRATA_LIBERO_PYTHON").map(PathBuf::from)) {
        Some(p) => p,
        None => {
            let cwd = std::env::current_dir().context("reading the current folder")?;
            match enclosing_checkout(&cwd) {
                Some(repo) => repo.join(REPO_VENV).join("bin/python"),
                None => bail!(
                    "no LIBERO Python: pass --python PY or set STRATA_LIBERO_PYTHON ({} is not \
                     inside a strata checkout, whose {REPO_VENV} is the default); make a venv \
                     with `strata eval libero-venv DIR` (and `apt-get install -y libosmesa6`)",
                    cwd.display()
                ),
            }
        }
    };
    if !py.exists() {
        bail!(
            "no LIBERO Python at {}: make the venv with `strata eval libero-venv DIR` (or \
             `tools/libero/make_venv.sh {REPO_VENV}` in the checkout) and `apt-get install -y \
             libosmesa6 ffmpeg`, or pass --python / set STRATA_LIBERO_PYTHON",
            py.display()
        );
    }
    Ok(py)
}

fn libero(a: LiberoArgs) -> anyhow::Result<()> {
    let python = python_for(a.python.clone())?;
    let interrupted = interrupt_flag()?;
    let work = tempfile::tempdir()?;
    for (name, text) in CLIENT_FILES {
        std::fs::write(work.path().join(name), text)?;
    }

    // The server: this binary, on a free port, logging to a file shown on failure.
    let port = free_port()?;
    let log_path = work.path().join("serve.log");
    let log = std::fs::File::create(&log_path)?;
    let exe = std::env::current_exe().context("locating the strata binary")?;
    let mut serve = Command::new(&exe);
    serve
        .args(["serve", "--checkpoint"])
        .arg(&a.checkpoint)
        .args(["--port", &port.to_string()]);
    if let Some(v) = &a.vggt {
        serve.arg("--vggt").arg(v);
    }
    if a.no_cache {
        serve.arg("--no-cache");
    }
    serve.args(a.device.to_args());
    let mut server = ChildGuard {
        child: serve
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {} serve", exe.display()))?,
        name: "strata serve",
    };
    let deadline = Instant::now() + Duration::from_secs(a.server_timeout_s);
    while !healthy(port) {
        if let Some(status) = server.child.try_wait()? {
            bail!(
                "{} exited ({status}) before answering /healthz:\n{}",
                server.name,
                tail(&log_path, 20)
            );
        }
        if interrupted.load(Ordering::SeqCst) {
            bail!("interrupted");
        }
        if Instant::now() > deadline {
            bail!(
                "{} did not answer /healthz within {} s:\n{}",
                server.name,
                a.server_timeout_s,
                tail(&log_path, 20)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    tracing::info!(
        "strata serve: {} on 127.0.0.1:{port} ({}, {})",
        a.checkpoint.display(),
        a.device.device,
        a.device.dtype_name()
    );

    // The client.
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| work.path().join("results.json"));
    let mut client = Command::new(&python);
    client
        .arg(work.path().join("eval_libero.py"))
        .args(["--port", &port.to_string()])
        .args(["--suite", a.suite.name(), "--protocol", a.protocol.name()])
        .arg("--out")
        .arg(&out);
    let opt = |c: &mut Command, flag: &str, v: Option<String>| {
        if let Some(v) = v {
            c.arg(flag).arg(v);
        }
    };
    opt(&mut client, "--tasks", a.tasks.clone());
    opt(&mut client, "--trials", a.trials.map(|v| v.to_string()));
    opt(
        &mut client,
        "--max-steps",
        a.max_steps.map(|v| v.to_string()),
    );
    opt(
        &mut client,
        "--render-size",
        render_size(&a)?.map(|v| v.to_string()),
    );
    opt(
        &mut client,
        "--replan-steps",
        a.replan_steps.map(|v| v.to_string()),
    );
    opt(&mut client, "--seed", a.seed.map(|v| v.to_string()));
    opt(
        &mut client,
        "--record",
        a.record.as_ref().map(|p| p.display().to_string()),
    );
    opt(
        &mut client,
        "--video-dir",
        a.video_dir.as_ref().map(|p| p.display().to_string()),
    );
    if expert_reads_depth(&a.checkpoint)? {
        // The privileged depth expert: the client renders and sends the cameras' depth.
        client.arg("--depth");
    }
    let _ = std::fs::remove_file(&out);
    let mut client = ChildGuard {
        child: client
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the LIBERO client with {}", python.display()))?,
        name: "LIBERO client",
    };
    let status = loop {
        if let Some(status) = client.child.try_wait()? {
            break status;
        }
        if interrupted.load(Ordering::SeqCst) {
            bail!("interrupted: stopped the LIBERO client and the server");
        }
        if let Some(s) = server.child.try_wait()? {
            bail!(
                "{} exited ({s}) during the evaluation:\n{}",
                server.name,
                tail(&log_path, 20)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    drop(server);
    if !status.success() {
        bail!(
            "the {} failed ({status}); server log:\n{}",
            client.name,
            tail(&log_path, 10)
        );
    }
    let text = std::fs::read_to_string(&out)
        .with_context(|| format!("reading the client's results {}", out.display()))?;
    let mut results: Json = serde_json::from_str(&text)
        .with_context(|| format!("parsing the client's results {}", out.display()))?;
    // What the server did with geometry memories, beside the client's own settings.
    results["settings"]["geometry_cache"] = Json::Bool(!a.no_cache);
    std::fs::write(&out, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", out.display()))?;
    print!("{}", results_table(&results)?);
    if a.out.is_some() {
        println!("results: {}", out.display());
    }
    Ok(())
}

/// Whether the checkpoint's StrataVLA reads depth (`strata_config.json` names the depth
/// geometry expert).
fn expert_reads_depth(checkpoint: &Path) -> anyhow::Result<bool> {
    Ok(
        crate::train::strata_config_in(checkpoint)?.is_some_and(|c| {
            matches!(
                c.geometry_expert,
                strata_vla::expert::ExpertConfig::Depth(_)
            )
        }),
    )
}

/// The camera resolution to render at: `--render-size`, else the one a strata-trained
/// checkpoint records for its training data (`camera_resolution` in strata_processing.json),
/// else the protocol's default. A `--render-size` unlike the training frames gets a warning:
/// the policy then sees objects at a scale it never saw (issue 15).
fn render_size(a: &LiberoArgs) -> anyhow::Result<Option<usize>> {
    let trained = strata_models::processing::ProcessingRecord::read(&a.checkpoint)?
        .and_then(|r| r.camera_resolution);
    Ok(match (a.render_size, trained) {
        (None, Some([h, w])) if h == w => {
            tracing::info!(
                "rendering at {h} px, the resolution the checkpoint was trained on \
                 (strata_processing.json; --render-size overrides)"
            );
            Some(h)
        }
        (given, Some([h, w])) if given.is_none_or(|r| (r, r) != (h, w)) => {
            tracing::warn!(
                "the checkpoint was trained on {h}×{w} frames but LIBERO renders at {}: the \
                 policy sees the scene at a scale it was not trained on",
                given.map_or("the protocol's default".to_string(), |r| format!("{r}×{r}"))
            );
            given
        }
        (given, _) => given,
    })
}

fn num(v: &Json, key: &str) -> f64 {
    v.get(key).and_then(Json::as_f64).unwrap_or(0.0)
}

/// The per-task table and the suite table (suite, tasks, trials, success rate, mean steps,
/// policy ms per query, sim ms per env step) of a results JSON.
pub fn results_table(r: &Json) -> anyhow::Result<String> {
    let suite = r
        .get("suite_summary")
        .context("results without suite_summary")?;
    let mut s = String::new();
    s.push_str("| task | successes | success % | mean steps | policy ms/step | sim ms/step |\n");
    s.push_str("|---:|---:|---:|---:|---:|---:|\n");
    for t in r
        .get("tasks")
        .and_then(Json::as_array)
        .map(Vec::as_slice)
        .unwrap_or(&[])
    {
        s.push_str(&format!(
            "| {} | {}/{} | {:.1} | {:.1} | {:.0} | {:.0} |\n",
            num(t, "task_id"),
            num(t, "successes"),
            num(t, "trials"),
            100.0 * num(t, "success_rate"),
            num(t, "mean_steps"),
            num(t, "policy_ms_per_step"),
            num(t, "sim_ms_per_step"),
        ));
    }
    s.push('\n');
    s.push_str(
        "| suite | tasks | trials | success rate % | mean steps | policy ms/step | sim ms/step |\n",
    );
    s.push_str("|---|---:|---:|---:|---:|---:|---:|\n");
    s.push_str(&format!(
        "| {} | {} | {} | {:.1} | {:.1} | {:.0} | {:.0} |\n",
        suite.get("suite").and_then(Json::as_str).unwrap_or("?"),
        num(suite, "tasks"),
        num(suite, "trials"),
        100.0 * num(suite, "success_rate"),
        num(suite, "mean_steps"),
        num(suite, "policy_ms_per_step"),
        num(suite, "sim_ms_per_step"),
    ));
    if let Some(routes) = suite.get("routes").and_then(Json::as_object) {
        if !routes.is_empty() {
            let parts: Vec<String> = routes.iter().map(|(k, v)| format!("{k} {v}")).collect();
            s.push_str(&format!("routes: {}\n", parts.join(", ")));
        }
    }
    s.push_str(
        "(policy ms/step: round trip of one policy query; sim ms/step: one env step, rendering included)\n",
    );
    Ok(s)
}

// ---------------------------------------------------------------------------------------------
// strata eval cache-stats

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

fn cache_stats(a: CacheStatsArgs) -> anyhow::Result<()> {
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
