//! `strata serve`: the openpi-compatible policy server (see `strata_serve::server`).

use std::path::PathBuf;

use clap::Args;
use strata_serve::server::{serve, shutdown_signal, RobotProfile, Runner, ServeOptions};

#[derive(Args)]
pub struct ServeArgs {
    /// StrataVLA checkpoint folder (weights, config.json, strata_config.json, norm_stats.json,
    /// tokenizer.json), e.g. from `strata checkpoint init`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// VGGT checkpoint (folder or file); default CHECKPOINT/vggt.
    #[arg(long)]
    vggt: Option<PathBuf>,
    /// Address to listen on (`0.0.0.0` for every interface).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// TCP port to listen on (openpi's default is 8000).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Robot profile: `libero`, or a JSON file mapping observation keys to camera slots.
    #[arg(long, default_value = "libero")]
    profile: String,
    /// Require `Authorization: Api-Key <KEY>` on every connection.
    #[arg(long)]
    api_key: Option<String>,
    /// Largest request frame, in MiB (larger ones get an error reply).
    #[arg(long, default_value_t = 16)]
    max_frame_mb: usize,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let profile = RobotProfile::load(&a.profile)?;
    let dev = a.device.open()?;
    let runner = Runner::from_checkpoint_on(
        &a.checkpoint,
        a.vggt.as_deref(),
        profile,
        a.device.dtype,
        &dev,
    )?;
    let options = ServeOptions {
        host: a.host.clone(),
        port: a.port,
        api_key: a.api_key,
        max_frame_bytes: a.max_frame_mb << 20,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind((options.host.as_str(), options.port)).await?;
        serve(runner, options, listener, shutdown_signal()).await
    })
}
