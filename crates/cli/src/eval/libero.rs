//! `strata eval libero`: starts `strata serve` (this same binary) on a free port, runs the Python
//! LIBERO client (`tools/libero/eval_libero.py`, openpi's LIBERO protocol; compiled in) against it,
//! prints the suite table and always stops the server, also on errors and Ctrl-C.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use serde_json::Value as Json;

/// The Python side, compiled in so the binary does not depend on where the repository is.
const CLIENT_FILES: [(&str, &str); 4] = [
    ("sim.py", include_str!("../../../../tools/libero/sim.py")),
    // The episode's pick-and-place milestones read the scene as the oracle does.
    (
        "progress.py",
        include_str!("../../../../tools/libero/progress.py"),
    ),
    (
        "oracle.py",
        include_str!("../../../../tools/libero/oracle.py"),
    ),
    (
        "eval_libero.py",
        include_str!("../../../../tools/libero/eval_libero.py"),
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
    /// Seed of π0's noise (`strata serve --noise-seed`; each episode's noise comes from it and
    /// the episode's `suite/task/trial`); the results JSON records `settings.noise_seed`.
    #[arg(long, default_value_t = 0)]
    noise_seed: u64,
    /// Where the server runs the policy (passed on to `strata serve`).
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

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

pub(super) fn run(a: LiberoArgs) -> anyhow::Result<()> {
    let python = python_for(a.python.clone())?;
    let interrupted = interrupt_flag()?;
    let work = tempfile::tempdir()?;
    for (name, text) in CLIENT_FILES {
        std::fs::write(work.path().join(name), text)?;
    }
    let mut server = Server::start(&a, work.path())?;
    server.wait_healthy(&a, &interrupted)?;
    tracing::info!(
        "strata serve: {} on 127.0.0.1:{} ({}, {})",
        a.checkpoint.display(),
        server.port,
        a.device.device,
        a.device.dtype_name()
    );
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| work.path().join("results.json"));
    let mut client = start_client(&a, &python, work.path(), server.port, &out)?;
    let status = server.wait_for(&mut client, &interrupted)?;
    let log_path = server.log.clone();
    drop(server);
    if !status.success() {
        bail!(
            "the {} failed ({status}); server log:\n{}",
            client.name,
            tail(&log_path, 10)
        );
    }
    let results = complete_results(&a, &out)?;
    print!("{}", results_table(&results)?);
    if a.out.is_some() {
        println!("results: {}", out.display());
    }
    Ok(())
}

/// The `strata serve` child, its port and the log file shown on failure.
struct Server {
    child: ChildGuard,
    port: u16,
    log: PathBuf,
}

impl Server {
    /// Starts this binary's `strata serve` on a free port, logging to `work`/serve.log.
    fn start(a: &LiberoArgs, work: &Path) -> anyhow::Result<Server> {
        let port = free_port()?;
        let log_path = work.join("serve.log");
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
        serve.args(["--noise-seed", &a.noise_seed.to_string()]);
        serve.args(a.device.to_args());
        let child = ChildGuard {
            child: serve
                .stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log)
                .spawn()
                .with_context(|| format!("starting {} serve", exe.display()))?,
            name: "strata serve",
        };
        Ok(Server {
            child,
            port,
            log: log_path,
        })
    }

    /// Waits until the server answers /healthz: an error if it exits first, the run is
    /// interrupted or `--server-timeout-s` passes.
    fn wait_healthy(&mut self, a: &LiberoArgs, interrupted: &AtomicBool) -> anyhow::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(a.server_timeout_s);
        while !healthy(self.port) {
            if let Some(status) = self.child.child.try_wait()? {
                bail!(
                    "{} exited ({status}) before answering /healthz:\n{}",
                    self.child.name,
                    self.log_tail(20)
                );
            }
            if interrupted.load(Ordering::SeqCst) {
                bail!("interrupted");
            }
            if Instant::now() > deadline {
                bail!(
                    "{} did not answer /healthz within {} s:\n{}",
                    self.child.name,
                    a.server_timeout_s,
                    self.log_tail(20)
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    }

    /// Waits for the LIBERO client to exit: an error if the run is interrupted or the server
    /// exits first.
    fn wait_for(
        &mut self,
        client: &mut ChildGuard,
        interrupted: &AtomicBool,
    ) -> anyhow::Result<std::process::ExitStatus> {
        loop {
            if let Some(status) = client.child.try_wait()? {
                return Ok(status);
            }
            if interrupted.load(Ordering::SeqCst) {
                bail!("interrupted: stopped the LIBERO client and the server");
            }
            if let Some(s) = self.child.child.try_wait()? {
                bail!(
                    "{} exited ({s}) during the evaluation:\n{}",
                    self.child.name,
                    self.log_tail(20)
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The last `lines` lines of the server's log.
    fn log_tail(&self, lines: usize) -> String {
        tail(&self.log, lines)
    }
}

/// Starts the Python LIBERO client against the server on `port`, writing its results to
/// `out` (removed first).
fn start_client(
    a: &LiberoArgs,
    python: &Path,
    work: &Path,
    port: u16,
    out: &Path,
) -> anyhow::Result<ChildGuard> {
    let mut client = Command::new(python);
    client
        .arg(work.join("eval_libero.py"))
        .args(["--port", &port.to_string()])
        .args(["--suite", a.suite.name(), "--protocol", a.protocol.name()])
        .arg("--out")
        .arg(out);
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
        render_size(a)?.map(|v| v.to_string()),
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
    let _ = std::fs::remove_file(out);
    Ok(ChildGuard {
        child: client
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the LIBERO client with {}", python.display()))?,
        name: "LIBERO client",
    })
}

/// Reads the client's results and rewrites them with what the server did with geometry
/// memories (`settings.geometry_cache`) and its noise seed beside the client's own settings.
fn complete_results(a: &LiberoArgs, out: &Path) -> anyhow::Result<Json> {
    let text = std::fs::read_to_string(out)
        .with_context(|| format!("reading the client's results {}", out.display()))?;
    let mut results: Json = serde_json::from_str(&text)
        .with_context(|| format!("parsing the client's results {}", out.display()))?;
    results["settings"]["geometry_cache"] = Json::Bool(!a.no_cache);
    results["settings"]["noise_seed"] = Json::from(a.noise_seed);
    std::fs::write(out, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(results)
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
fn results_table(r: &Json) -> anyhow::Result<String> {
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
