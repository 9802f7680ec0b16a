//! `strata serve`: the openpi-compatible policy server (see `strata_serve::server`).

use std::path::PathBuf;

use clap::Args;
use strata_serve::server::{
    serve, shutdown_signal, CheckpointOptions, RobotProfile, Runner, ServeOptions,
};

#[derive(Args)]
pub struct ServeArgs {
    /// Checkpoint folder: strata's (from `strata train` or `strata checkpoint init`), openpi's
    /// PyTorch π0 (config.json, model.safetensors, norm_stats.json or assets/*/norm_stats.json)
    /// or lerobot's π0 (config.json, model.safetensors, policy_preprocessor.json +
    /// policy_postprocessor.json and their normalizer safetensors). StrataVLA when it holds
    /// strata_config.json, plain π0 otherwise.
    #[arg(long)]
    checkpoint: PathBuf,
    /// VGGT checkpoint (folder or file) for StrataVLA's geometry; default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// PaliGemma's tokenizer.json, when CHECKPOINT has none (lerobot folders name
    /// google/paligemma-3b-pt-224 instead of shipping it); default CHECKPOINT/tokenizer.json.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Prompt used for observations without one (openpi serve_policy.py --default-prompt);
    /// without it such observations get an error reply.
    #[arg(long)]
    default_prompt: Option<String>,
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
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let profile = RobotProfile::load(&a.profile)?;
    let dev = a.device.open()?;
    let runner = Runner::open(
        &a.checkpoint,
        profile,
        &CheckpointOptions {
            vggt: a.vggt.clone(),
            tokenizer: a.tokenizer.clone(),
            default_prompt: a.default_prompt.clone(),
            dtype: a.device.dtype,
            device: dev,
        },
    )?;
    let options = ServeOptions {
        host: a.host.clone(),
        port: a.port,
        api_key: a.api_key,
        max_frame_bytes: (a.max_frame_mb as usize) << 20,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind((options.host.as_str(), options.port)).await?;
        serve(runner, options, listener, shutdown_signal()).await
    })
}
