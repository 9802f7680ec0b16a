//! `strata serve`: the openpi-compatible policy server (see `strata_serve::server`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Args;
use strata_serve::server::{
    serve, shutdown_signals, CheckpointOptions, RobotProfile, Runner, ServeOptions, Shutdown,
};

#[derive(Args)]
pub struct ServeArgs {
    /// Checkpoint folder: strata's (from `strata train` or `strata checkpoint init`), openpi's
    /// PyTorch π0 (config.json, model.safetensors, norm_stats.json or assets/*/norm_stats.json)
    /// or lerobot's π0 (config.json, model.safetensors, policy_preprocessor.json +
    /// policy_postprocessor.json and their normalizer safetensors), or an OpenVLA-OFT one
    /// (config.json an OpenVLAConfig, model-*.safetensors, action_head--*_checkpoint.pt,
    /// proprio_projector--*_checkpoint.pt, dataset_statistics.json, tokenizer.json). StrataVLA
    /// when it holds strata_config.json, the plain base policy otherwise.
    #[arg(long)]
    checkpoint: PathBuf,
    /// VGGT checkpoint (folder or file) for StrataVLA's geometry; default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// The tokenizer.json, when CHECKPOINT has none (PaliGemma's for π0: lerobot folders name
    /// google/paligemma-3b-pt-224 instead of shipping it; Llama-2's for OFT); default
    /// CHECKPOINT/tokenizer.json.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Prompt used for observations without one (openpi serve_policy.py --default-prompt);
    /// without it such observations get an error reply.
    #[arg(long)]
    default_prompt: Option<String>,
    /// OpenVLA-OFT checkpoints: the dataset in `dataset_statistics.json` whose statistics
    /// un-normalize the actions (e.g. `libero_spatial_no_noops`); needed when it holds several.
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Address to listen on (`0.0.0.0` for every interface).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// TCP port to listen on (openpi's default is 8000).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Robot profile: `libero` (built in), or a JSON file {name, images, state, prompt,
    /// action_dim, delta_action_dims} mapping observation keys to π0's camera slots.
    #[arg(long, default_value = "libero")]
    profile: String,
    /// Require `Authorization: Api-Key <KEY>` on every connection.
    #[arg(long, env = "STRATA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Largest request frame, in MiB, 1 to 4096 (larger requests get an error reply).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..=4096))]
    max_frame_mb: u64,
    /// TCP connections open at once (websocket and HTTP); more are answered HTTP 503.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=65536))]
    max_connections: u64,
    /// Request bytes held at once over all connections, in MiB, from the first byte read to
    /// the reply sent; reads wait beyond it. At least twice --max-frame-mb.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(2..=65536))]
    max_buffered_mb: u64,
    /// Requests waiting for the model behind the one running; more get a "server busy" error
    /// reply.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(0..=4096))]
    max_queued_requests: u64,
    /// Seconds a client has to send its HTTP headers (and so the websocket handshake).
    #[arg(long, default_value_t = 10.0, value_parser = positive_seconds)]
    header_timeout_s: f64,
    /// Seconds a websocket request may take to arrive once begun, and a reply to be written.
    #[arg(long, default_value_t = 30.0, value_parser = positive_seconds)]
    request_timeout_s: f64,
    /// Seconds a websocket peer may send nothing (no request, no pong to the server's pings,
    /// which go out every third of it) before it is closed.
    #[arg(long, default_value_t = 60.0, value_parser = positive_seconds)]
    idle_timeout_s: f64,
    /// Seconds SIGTERM / SIGINT waits for the requests being answered; a second signal exits
    /// at once.
    #[arg(long, default_value_t = 30.0, value_parser = non_negative_seconds)]
    shutdown_grace_s: f64,
    /// An `Origin` websocket handshakes may carry (repeatable; `*` for any). Browsers send one,
    /// robot clients do not, so by default handshakes with an Origin are refused: a web page
    /// cannot drive the robot.
    #[arg(long = "allow-origin")]
    allow_origin: Vec<String>,
    /// No geometry cache: VGGT runs on every geometry-active step (the paper's SR−C setting).
    #[arg(long)]
    no_cache: bool,
    /// Seed of π0's noise. Each episode (an `episode_id`, or a `{"reset": true}`) draws from its
    /// own generator seeded from this and the episode, so the same episode gets the same noise
    /// whatever else the server answers (openpi's server draws from one generator for all).
    #[arg(long, default_value_t = 0)]
    noise_seed: u64,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

fn seconds(s: &str, min_exclusive: bool) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if !v.is_finite() || v < 0.0 || (min_exclusive && v == 0.0) || v > 86_400.0 {
        let low = if min_exclusive {
            "above 0"
        } else {
            "0 or more"
        };
        return Err(format!("{s} s: must be {low} and at most 86400"));
    }
    Ok(v)
}

fn positive_seconds(s: &str) -> Result<f64, String> {
    seconds(s, true)
}

fn non_negative_seconds(s: &str) -> Result<f64, String> {
    seconds(s, false)
}

pub fn run(a: ServeArgs) -> anyhow::Result<ExitCode> {
    let profile = RobotProfile::load(&a.profile)?;
    let options = ServeOptions {
        host: a.host.clone(),
        port: a.port,
        api_key: a.api_key.clone(),
        max_frame_bytes: (a.max_frame_mb as usize) << 20,
        max_connections: a.max_connections as usize,
        max_buffered_bytes: (a.max_buffered_mb as usize) << 20,
        max_queued_requests: a.max_queued_requests as usize,
        header_timeout: Duration::from_secs_f64(a.header_timeout_s),
        request_timeout: Duration::from_secs_f64(a.request_timeout_s),
        idle_timeout: Duration::from_secs_f64(a.idle_timeout_s),
        shutdown_grace: Duration::from_secs_f64(a.shutdown_grace_s),
        allowed_origins: a.allow_origin.clone(),
    };
    // Before the weights load: a bad combination of limits is named at once.
    options.validate()?;
    let dev = a.device.open()?;
    let runner = Runner::open(
        &a.checkpoint,
        profile,
        &CheckpointOptions {
            vggt: a.vggt.clone(),
            tokenizer: a.tokenizer.clone(),
            default_prompt: a.default_prompt.clone(),
            unnorm_key: a.unnorm_key.clone(),
            dtype: a.device.model_dtype(),
            device: dev,
            seed: a.noise_seed,
        },
    )?;
    let runner = if a.no_cache {
        runner.without_geometry_cache()
    } else {
        runner
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let outcome = rt.block_on(async move {
        let signals = shutdown_signals();
        let listener = tokio::net::TcpListener::bind((options.host.as_str(), options.port)).await?;
        serve(runner, options, listener, signals).await
    })?;
    // Connections cut after the grace period or by a second signal must not keep the process:
    // the runtime would otherwise wait for their tasks and the inference thread.
    rt.shutdown_timeout(Duration::from_millis(100));
    Ok(match outcome {
        Shutdown::Drained | Shutdown::GraceExpired { .. } => ExitCode::SUCCESS,
        // 128 + SIGINT, as shells report an interrupted program.
        Shutdown::Forced { .. } => ExitCode::from(130),
    })
}
