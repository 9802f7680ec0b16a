//! `strata geometry`: images → geometry memory with a real VGGT checkpoint.

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::Tensor;
use clap::Args;
use strata_models::checkpoint::Checkpoint;
use strata_models::image::rgb_u8;
use strata_models::vggt::{Aggregator, AggregatorConfig};
use strata_vla::GeometryEncoder;

#[derive(Args)]
pub struct GeometryArgs {
    /// VGGT checkpoint: a folder (model.safetensors or a shard index, optional VGGT config.json),
    /// a .safetensors file or a shard index.
    #[arg(long)]
    vggt: PathBuf,
    /// A strata AggregatorConfig JSON to use instead of VGGT's config.json (reduced models).
    #[arg(long)]
    aggregator_config: Option<PathBuf>,
    /// Where to write the memory (safetensors, key `geometry_memory`, shape [1, S·n, 2C]).
    #[arg(long)]
    out: PathBuf,
    /// The views of one observation (PNG or JPEG), in camera order.
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Where VGGT runs and in which precision (the memory is saved in that dtype).
    #[command(flatten)]
    device: crate::device::DeviceArgs,
}

pub fn run(args: GeometryArgs) -> anyhow::Result<()> {
    let dev = args.device.open()?;
    let dtype = args.device.model_dtype();
    let t0 = Instant::now();
    let aggregator = match &args.aggregator_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let cfg: AggregatorConfig = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            let ckpt = Checkpoint::open(&args.vggt)?;
            Aggregator::from_checkpoint(&cfg, &ckpt, dtype, &dev)?
        }
        None => Aggregator::from_pretrained(&args.vggt, dtype, &dev)?,
    };
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let encoder = GeometryEncoder::new(aggregator);

    // Views may differ in size: each is resized to the model size on its own.
    let mut views = Vec::with_capacity(args.images.len());
    for path in &args.images {
        let img = image::open(path)
            .with_context(|| format!("decoding {}", path.display()))?
            .to_rgb8();
        let (w, h) = img.dimensions();
        if w == 0 || h == 0 {
            bail!("{} is empty", path.display());
        }
        let frame = rgb_u8(img.into_raw(), h as usize, w as usize, &dev)?;
        views.push(encoder.prepare(&frame.unsqueeze(0)?)?);
    }
    let images = Tensor::cat(&views, 1)?;
    let t1 = Instant::now();
    let memory = encoder.memory(&images)?;
    let encode_ms = t1.elapsed().as_secs_f64() * 1e3;

    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tensors = HashMap::from([("geometry_memory".to_string(), memory.clone())]);
    candle_core::safetensors::save(&tensors, &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "geometry memory {:?} from {} view(s) ({} tokens per view): load {:.0} ms, encode {:.0} ms -> {}",
        memory.dims(),
        args.images.len(),
        encoder.tokens_per_view(),
        load_ms,
        encode_ms,
        args.out.display()
    );
    Ok(())
}
