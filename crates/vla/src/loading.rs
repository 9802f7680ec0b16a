//! Loading a StrataVLA checkpoint folder (on π0 or on OpenVLA-OFT): the base policy's config and weights, the adapters and router by
//! their checkpoint names, `strata_config.json`, and the geometry expert it names.

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use strata_models::oft::{Oft, OftNormStats};
use strata_models::pi0::Pi0;
use strata_models::{Error, Result};

use crate::adapter::GeometryAdapter;
use crate::config::{
    build_modules, StrataConfig, ADAPTERS_PREFIX, ROUTER_PREFIX, STRATA_CONFIG_FILE,
};
use crate::depth::DepthGeometry;
use crate::expert::{Expert, ExpertConfig};
use crate::geometry::GeometryEncoder;
use crate::oft_policy::StrataOft;
use crate::policy::StrataPolicy;
use crate::router::GeometryRouter;

impl StrataPolicy<GeometryEncoder> {
    /// Loads a StrataVLA checkpoint folder — π0's `config.json`, the weights (π0 tensors plus
    /// `geometry_adapters.L.*` and `geometry_router.*`, single or sharded) and
    /// `strata_config.json` — with VGGT from its own checkpoint (`vggt`: folder or file).
    /// Every missing, unexpected or mis-shaped tensor of either part is named.
    pub fn from_pretrained(
        dir: &std::path::Path,
        vggt: &std::path::Path,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let (pi0, adapters, router, cfg) = load_parts(dir, dtype, device)?;
        if !cfg.geometry_expert.is_vggt() {
            return Err(Error::Config(format!(
                "{}: this StrataVLA was trained with the {:?} geometry expert, not VGGT \
                 (load it with StrataPolicy::open)",
                dir.join(STRATA_CONFIG_FILE).display(),
                cfg.geometry_expert
            )));
        }
        let aggregator = strata_models::vggt::Aggregator::from_pretrained(vggt, dtype, device)?;
        Self::new(pi0, adapters, router, GeometryEncoder::new(aggregator), cfg)
    }
}

/// π0, the adapters and the router of a StrataVLA checkpoint folder, and its config.
fn load_parts(
    dir: &std::path::Path,
    dtype: DType,
    device: &Device,
) -> Result<(
    Pi0,
    BTreeMap<usize, GeometryAdapter>,
    GeometryRouter,
    StrataConfig,
)> {
    use strata_models::checkpoint::Checkpoint;
    use strata_models::pi0::Pi0Config;
    let read = |name: &str| -> Result<String> {
        let p = dir.join(name);
        std::fs::read_to_string(&p).map_err(|source| Error::Io {
            path: p.display().to_string(),
            source,
        })
    };
    let pi0_cfg = Pi0Config::from_config_json(&read("config.json")?)?;
    let cfg: StrataConfig = serde_json::from_str(&read(STRATA_CONFIG_FILE)?)
        .map_err(|e| Error::Config(format!("{}: {e}", dir.join(STRATA_CONFIG_FILE).display())))?;
    let ckpt = Checkpoint::open(dir)?;
    let ours = [format!("{ADAPTERS_PREFIX}."), format!("{ROUTER_PREFIX}.")];
    let pi0 = Pi0::from_checkpoint_sharing(&pi0_cfg, &ckpt, dtype, device, &[&ours[0], &ours[1]])?;
    cfg.check_checkpoint(&ckpt)?;
    let (adapters, router) = build_modules(&cfg, ckpt.var_builder(dtype, device))?;
    Ok((pi0, adapters, router, cfg))
}

impl StrataPolicy<Expert> {
    /// A StrataVLA checkpoint folder with the geometry expert its `strata_config.json` names:
    /// VGGT from `vggt` (folder or file, as [`StrataPolicy::from_pretrained`]) or the depth
    /// expert from its settings (then `vggt` is not read).
    pub fn open(
        dir: &std::path::Path,
        vggt: &std::path::Path,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let (pi0, adapters, router, cfg) = load_parts(dir, dtype, device)?;
        let expert = open_expert(&cfg.geometry_expert, vggt, dtype, device)?;
        Self::new(pi0, adapters, router, expert, cfg)
    }
}

impl StrataOft<Expert> {
    /// A StrataVLA-on-OFT checkpoint folder: the OFT folder ([`Oft::from_pretrained`]: VLA
    /// safetensors, heads, `dataset_statistics.json`) whose safetensors also hold
    /// `geometry_adapters.L.*` and `geometry_router.*`, plus `strata_config.json` and the
    /// geometry expert it names (VGGT from `vggt`, or the depth expert).
    pub fn open(
        dir: &std::path::Path,
        vggt: &std::path::Path,
        unnorm_key: Option<&str>,
        dtype: DType,
        device: &Device,
    ) -> Result<(Self, OftNormStats)> {
        use strata_models::checkpoint::Checkpoint;
        let path = dir.join(STRATA_CONFIG_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        let cfg: StrataConfig = serde_json::from_str(&text)
            .map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        let ours = [format!("{ADAPTERS_PREFIX}."), format!("{ROUTER_PREFIX}.")];
        let (oft, stats) =
            Oft::from_pretrained_sharing(dir, unnorm_key, dtype, device, &[&ours[0], &ours[1]])?;
        let ckpt = Checkpoint::open(dir)?;
        cfg.check_checkpoint(&ckpt)?;
        let (adapters, router) = build_modules(&cfg, ckpt.var_builder(dtype, device))?;
        let expert = open_expert(&cfg.geometry_expert, vggt, dtype, device)?;
        Ok((Self::new(oft, adapters, router, expert, cfg)?, stats))
    }
}

/// The geometry expert a `strata_config.json` names: VGGT from `vggt` (folder or file), or the
/// depth expert from its settings (then `vggt` is not read).
fn open_expert(
    cfg: &ExpertConfig,
    vggt: &std::path::Path,
    dtype: DType,
    device: &Device,
) -> Result<Expert> {
    Ok(match cfg {
        ExpertConfig::Vggt => Expert::Vggt(Box::new(GeometryEncoder::new(
            strata_models::vggt::Aggregator::from_pretrained(vggt, dtype, device)?,
        ))),
        ExpertConfig::Depth(d) => Expert::Depth(DepthGeometry::new(d.clone())?),
    })
}
