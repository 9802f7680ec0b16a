//! [`StrataConfig`]: what StrataVLA adds to π0 (adapter layers, adapter and router sizes, cache,
//! geometry cameras and expert), its file beside a checkpoint, and the adapter / router modules
//! under their checkpoint names.

use std::collections::BTreeMap;

use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use strata_models::checkpoint::{record_params, ParamSpec};
use strata_models::Result;

use crate::adapter::{GeometryAdapter, GeometryAdapterConfig};
use crate::cache::{CacheKeyConfig, GeometryCache};
use crate::expert::ExpertConfig;
use crate::router::{GeometryRouter, RouterConfig};

/// What StrataVLA adds to a base policy (π0 or OpenVLA-OFT), with the paper's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrataConfig {
    /// Prefix layers (0-based) followed by an adapter.
    pub layers: Vec<usize>,
    pub adapter: GeometryAdapterConfig,
    pub router: RouterConfig,
    pub cache_capacity: usize,
    /// Cameras (indices into the observation) whose views feed the geometry expert; `None` =
    /// every valid camera.
    pub geometry_cameras: Option<Vec<usize>>,
    /// Which geometry views key the cache and how close a hit must be (default: all views,
    /// exact; see `crate::cache`).
    #[serde(default, skip_serializing_if = "is_default_key")]
    pub cache_key: CacheKeyConfig,
    /// Where the geometry memory comes from (default VGGT).
    #[serde(default, skip_serializing_if = "ExpertConfig::is_vggt")]
    pub geometry_expert: ExpertConfig,
}

fn is_default_key(k: &CacheKeyConfig) -> bool {
    *k == CacheKeyConfig::default()
}

impl StrataConfig {
    /// Defaults for a π0 with backbone width `hidden` and `depth` layers and a geometry memory of
    /// width `geometry_dim`: adapters after layers {2, 8, 13} (those that exist), D_s = 512,
    /// 8 heads, router hidden 256, τ_q = 0.25, τ_route = 0.10, cache capacity 8.
    pub fn new(hidden: usize, depth: usize, geometry_dim: usize) -> Self {
        Self {
            layers: [2, 8, 13].into_iter().filter(|&l| l < depth).collect(),
            adapter: GeometryAdapterConfig::new(hidden, geometry_dim),
            router: RouterConfig::new(hidden),
            cache_capacity: GeometryCache::DEFAULT_CAPACITY,
            geometry_cameras: None,
            cache_key: CacheKeyConfig::default(),
            geometry_expert: ExpertConfig::Vggt,
        }
    }

    /// Defaults for OpenVLA-OFT with a Llama of width `hidden` and `depth` layers: adapters
    /// after decoder layers {4, 15, 24} (those that exist; paper, "Model and implementation
    /// details"), the rest as [`Self::new`].
    pub fn openvla_oft(hidden: usize, depth: usize, geometry_dim: usize) -> Self {
        Self {
            layers: [4, 15, 24].into_iter().filter(|&l| l < depth).collect(),
            ..Self::new(hidden, depth, geometry_dim)
        }
    }

    /// Adapters after every layer (the injection-ratio analysis).
    pub fn every_layer(mut self, depth: usize) -> Self {
        self.layers = (0..depth).collect();
        self
    }

    /// Parameters StrataVLA adds to π0 (adapters + router).
    pub fn num_params(&self) -> usize {
        self.layers.len() * GeometryAdapter::num_params(&self.adapter)
            + GeometryRouter::num_params(&self.router)
    }

    /// The adapter and router tensors (`geometry_adapters.L.*`, `geometry_router.*`).
    pub fn param_spec(&self) -> Result<ParamSpec> {
        record_params(|vb| {
            build_modules(self, vb).map_err(|e| candle_core::Error::Msg(e.to_string()))
        })
    }
}

impl StrataConfig {
    /// Checks this config against its base policy (`base`: its name in errors, with `depth`
    /// layers of width `width`) and the geometry expert's memory width: every adapter layer
    /// exists, the adapter and router widths are the base's, the memory width is the expert's,
    /// and the cache key is valid.
    pub fn check_fits(
        &self,
        base: &str,
        depth: usize,
        width: usize,
        expert_dim: usize,
    ) -> Result<()> {
        use strata_models::Error;
        if let Some(&l) = self.layers.iter().find(|&&l| l >= depth) {
            return Err(Error::Config(format!(
                "adapter layer {l} does not exist ({base} has {depth} layers)"
            )));
        }
        if self.adapter.hidden_size != width || self.router.hidden_size != width {
            return Err(Error::Config(format!(
                "adapter/router width {}/{} differs from {base}'s {width}",
                self.adapter.hidden_size, self.router.hidden_size
            )));
        }
        if self.adapter.geometry_dim != expert_dim {
            return Err(Error::Config(format!(
                "adapters expect geometry width {}, the expert gives {expert_dim}",
                self.adapter.geometry_dim
            )));
        }
        self.cache_key.validate()
    }

    /// Checks that `ckpt`'s `geometry_adapters.*` / `geometry_router.*` tensors are exactly
    /// this config's (each missing, unexpected or mis-shaped one named); the rest of the file is
    /// π0's business.
    pub fn check_checkpoint(&self, ckpt: &strata_models::checkpoint::Checkpoint) -> Result<()> {
        let ours = [format!("{ADAPTERS_PREFIX}."), format!("{ROUTER_PREFIX}.")];
        let stored = ckpt
            .infos()
            .iter()
            .filter(|(k, _)| ours.iter().any(|p| k.starts_with(p.as_str())))
            .map(|(k, v)| (k.as_str(), v.clone()));
        strata_models::checkpoint::check_tensors(
            &ckpt.path().display().to_string(),
            stored,
            &self.param_spec()?,
            "",
            &[],
        )?;
        Ok(())
    }
}

/// Checkpoint prefixes of the StrataVLA modules.
pub const ADAPTERS_PREFIX: &str = "geometry_adapters";
pub const ROUTER_PREFIX: &str = "geometry_router";

/// Builds the adapters and the router from `vb` (rooted where `geometry_adapters.*` live).
pub fn build_modules(
    cfg: &StrataConfig,
    vb: VarBuilder,
) -> Result<(BTreeMap<usize, GeometryAdapter>, GeometryRouter)> {
    let mut adapters = BTreeMap::new();
    for &l in &cfg.layers {
        let ga = GeometryAdapter::new(&cfg.adapter, vb.pp(format!("{ADAPTERS_PREFIX}.{l}")))?;
        adapters.insert(l, ga);
    }
    let router = GeometryRouter::new(&cfg.router, vb.pp(ROUTER_PREFIX))?;
    Ok((adapters, router))
}

/// The file beside a StrataVLA checkpoint's weights that holds its [`StrataConfig`].
pub const STRATA_CONFIG_FILE: &str = "strata_config.json";
