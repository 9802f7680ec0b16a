//! `StrataPolicy`: observation → action chunk, with geometry where the router asks for it.
//!
//! Per step: embed the prefix (SigLIP + language) → the router's gate α from the prefix
//! embedding and the views' quality → below τ_route the step *is* plain π0 (no geometry expert
//! call, no adapter) → otherwise the views' dHash key looks up the geometry cache, the geometry
//! expert (VGGT) runs only on a miss, and the adapters inject the memory into the prefix through
//! π0's one [`PrefixHook`] during the prefix pass. The denoising steps reuse the prefix KV cache,
//! so they never see VGGT or the adapters.

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use strata_models::checkpoint::{record_params, ParamSpec};
use strata_models::image::to_float_chw;
use strata_models::pi0::{Pi0, Pi0Inputs, PrefixHook};
use strata_models::{Error, Result};

use crate::adapter::{injection_ratio, GeometryAdapter, GeometryAdapterConfig};
use crate::cache::{dhash, CacheEvent, CacheKeyConfig, CacheStats, GeometryCache};
use crate::depth::{DepthGeometry, DepthGeometryConfig, DepthView};
use crate::geometry::GeometryEncoder;
use crate::router::{quality_score, GeometryRouter, RouterConfig};

/// Where geometry comes from. VGGT ([`GeometryEncoder`]) reads the camera frames; the
/// privileged depth expert ([`DepthGeometry`], issue 15 §2) reads the simulator's depth render
/// of the same cameras instead. Either way the frames also give the router's image-quality
/// score and the cache key.
pub trait GeometryExpert {
    /// The geometry memory `[1, S·n, dim]` of one observation's views (uint8 HWC `[H, W, 3]`
    /// or float CHW `[3, H, W]` in [0, 1], any sizes).
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor>;
    /// Memory width.
    fn dim(&self) -> usize;
    /// Whether the memory comes from the views' metric depth ([`Self::encode_depth`]) rather
    /// than their pixels.
    fn reads_depth(&self) -> bool {
        false
    }
    /// The memory from the same views' metric depth; for an expert that [`Self::reads_depth`].
    fn encode_depth(&self, _depth: &[DepthView]) -> Result<Tensor> {
        Err(Error::Input(
            "this geometry expert reads camera frames, not depth".into(),
        ))
    }
}

impl GeometryExpert for DepthGeometry {
    fn encode_views(&self, _views: &[Tensor]) -> Result<Tensor> {
        Err(Error::Input(
            "the depth geometry expert reads the cameras' metric depth: send the depth views \
             (the robot profile's depth keys)"
                .into(),
        ))
    }

    fn dim(&self) -> usize {
        DepthGeometry::dim(self)
    }

    fn reads_depth(&self) -> bool {
        true
    }

    fn encode_depth(&self, depth: &[DepthView]) -> Result<Tensor> {
        self.memory(depth, &Device::Cpu)
    }
}

impl GeometryExpert for GeometryEncoder {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        let prepared = views
            .iter()
            .map(|v| self.prepare(&v.unsqueeze(0)?))
            .collect::<Result<Vec<_>>>()?;
        GeometryEncoder::memory(self, &Tensor::cat(&prepared, 1)?)
    }

    fn dim(&self) -> usize {
        GeometryEncoder::dim(self)
    }
}

/// The geometry expert a checkpoint loads: VGGT from its own checkpoint, or the privileged
/// depth expert its `strata_config.json` describes (see [`StrataPolicy::open`]).
#[derive(Debug, Clone)]
pub enum Expert {
    Vggt(Box<GeometryEncoder>),
    Depth(DepthGeometry),
}

impl GeometryExpert for Expert {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        match self {
            Expert::Vggt(e) => e.encode_views(views),
            Expert::Depth(e) => GeometryExpert::encode_views(e, views),
        }
    }

    fn dim(&self) -> usize {
        match self {
            Expert::Vggt(e) => GeometryExpert::dim(e.as_ref()),
            Expert::Depth(e) => GeometryExpert::dim(e),
        }
    }

    fn reads_depth(&self) -> bool {
        matches!(self, Expert::Depth(_))
    }

    fn encode_depth(&self, depth: &[DepthView]) -> Result<Tensor> {
        match self {
            Expert::Vggt(e) => e.encode_depth(depth),
            Expert::Depth(e) => e.encode_depth(depth),
        }
    }
}

/// Which geometry expert a StrataVLA was trained with (`strata_config.json`
/// `"geometry_expert"`; absent means VGGT, the paper's expert, loaded from the `vggt` folder).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ExpertConfig {
    #[default]
    Vggt,
    /// The privileged depth expert of the simulator ([`DepthGeometry`]): parameter-free, so its
    /// settings are all it needs.
    Depth(DepthGeometryConfig),
}

impl ExpertConfig {
    fn is_vggt(&self) -> bool {
        *self == ExpertConfig::Vggt
    }
}

/// What StrataVLA adds to π0, with the paper's defaults.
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

/// The prefix hook that runs the adapters: after each adapted layer, image tokens attend to the
/// geometry memory; the injection ratio ‖ΔH‖/‖H‖ of each layer is recorded.
pub struct GeometryInjection<'a> {
    adapters: &'a BTreeMap<usize, GeometryAdapter>,
    image_mask: Tensor,
    memory: Tensor,
    alpha: Tensor,
    ratios: RefCell<Vec<(usize, f64)>>,
}

impl<'a> GeometryInjection<'a> {
    /// `image_mask` `[B, Lp]` marks image-token positions of the prefix; `alpha` `[B]`.
    pub fn new(
        adapters: &'a BTreeMap<usize, GeometryAdapter>,
        image_mask: Tensor,
        memory: Tensor,
        alpha: Tensor,
    ) -> Self {
        Self {
            adapters,
            image_mask,
            memory,
            alpha,
            ratios: RefCell::new(Vec::new()),
        }
    }

    /// (layer, ‖ΔH_l‖₂ / ‖H_l‖₂) of every adapter that ran.
    pub fn ratios(&self) -> Vec<(usize, f64)> {
        self.ratios.borrow().clone()
    }
}

impl PrefixHook for GeometryInjection<'_> {
    fn after_prefix_layer(&self, layer: usize, hidden: &Tensor) -> Result<Option<Tensor>> {
        let Some(ga) = self.adapters.get(&layer) else {
            return Ok(None);
        };
        let (out, delta) = ga.forward(hidden, &self.image_mask, &self.memory, &self.alpha)?;
        self.ratios
            .borrow_mut()
            .push((layer, injection_ratio(&delta, hidden)?));
        Ok(Some(out))
    }
}

/// How a step got its geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Route {
    /// α below τ_route: plain π0.
    Bypass,
    Hit,
    Miss,
}

/// Wall-clock per stage, in milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageMs {
    /// SigLIP + language embedding.
    pub vision: f64,
    pub router: f64,
    /// Cache lookup and, on a miss, the geometry expert.
    pub geometry: f64,
    /// Prefix pass including the adapters.
    pub prefix: f64,
    pub denoise: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepTelemetry {
    pub alpha: f32,
    pub route: Route,
    pub latency_ms: StageMs,
    /// (layer, injection ratio) per adapter that ran.
    pub injection_ratios: Vec<(usize, f64)>,
}

#[derive(Debug, Clone)]
pub struct StepOutput {
    /// `[1, chunk, max_action_dim]` (normalized; see `strata_models::processing` for the rest).
    pub actions: Tensor,
    pub telemetry: StepTelemetry,
}

/// π0 + router + geometry cache + adapters around a geometry expert.
pub struct StrataPolicy<E: GeometryExpert> {
    pi0: Pi0,
    adapters: BTreeMap<usize, GeometryAdapter>,
    router: GeometryRouter,
    expert: E,
    cache: GeometryCache,
    cfg: StrataConfig,
    expert_calls: AtomicU64,
}

impl<E: GeometryExpert> StrataPolicy<E> {
    pub fn new(
        pi0: Pi0,
        adapters: BTreeMap<usize, GeometryAdapter>,
        router: GeometryRouter,
        expert: E,
        cfg: StrataConfig,
    ) -> Result<Self> {
        let depth = pi0.config().paligemma.depth;
        if let Some(&l) = cfg.layers.iter().find(|&&l| l >= depth) {
            return Err(Error::Config(format!(
                "adapter layer {l} does not exist (π0 has {depth} layers)"
            )));
        }
        if cfg.adapter.hidden_size != pi0.config().paligemma.width
            || cfg.router.hidden_size != pi0.config().paligemma.width
        {
            return Err(Error::Config(format!(
                "adapter/router width {}/{} differs from π0's {}",
                cfg.adapter.hidden_size,
                cfg.router.hidden_size,
                pi0.config().paligemma.width
            )));
        }
        if cfg.adapter.geometry_dim != expert.dim() {
            return Err(Error::Config(format!(
                "adapters expect geometry width {}, the expert gives {}",
                cfg.adapter.geometry_dim,
                expert.dim()
            )));
        }
        cfg.cache_key.validate()?;
        Ok(Self {
            cache: GeometryCache::new(cfg.cache_capacity)
                .with_hamming_radius(cfg.cache_key.hamming_radius),
            pi0,
            adapters,
            router,
            expert,
            cfg,
            expert_calls: AtomicU64::new(0),
        })
    }

    pub fn pi0(&self) -> &Pi0 {
        &self.pi0
    }

    /// The geometry expert (benchmarks time it alone).
    pub fn expert(&self) -> &E {
        &self.expert
    }

    pub fn config(&self) -> &StrataConfig {
        &self.cfg
    }

    pub fn cache_stats(&self) -> &CacheStats {
        self.cache.stats()
    }

    /// A fresh geometry cache with this policy's capacity and Hamming radius.
    pub fn new_cache(&self) -> GeometryCache {
        GeometryCache::new(self.cfg.cache_capacity)
            .with_hamming_radius(self.cfg.cache_key.hamming_radius)
    }

    /// Memories held by the geometry cache now.
    pub fn cache_entries(&self) -> usize {
        self.cache.len()
    }

    /// Geometry-expert invocations since construction.
    pub fn expert_calls(&self) -> u64 {
        self.expert_calls.load(Ordering::Relaxed)
    }

    /// New episode: clears the geometry cache and its statistics.
    pub fn reset(&mut self) {
        self.cache.reset();
    }

    /// One policy step for a single observation (batch 1). `views` are the raw camera frames
    /// in the order of `inputs.images` (uint8 HWC or float CHW in [0, 1]); the geometry expert
    /// sees those of [`StrataConfig::geometry_cameras`] (default: the valid ones).
    pub fn step(
        &mut self,
        inputs: &Pi0Inputs,
        views: &[Tensor],
        noise: &Tensor,
    ) -> Result<StepOutput> {
        let mut cache = std::mem::replace(&mut self.cache, GeometryCache::new(1));
        let out = self.step_with(&mut cache, inputs, views, noise);
        self.cache = cache;
        out
    }

    /// [`Self::step`] against a caller-owned geometry cache (a server keeps one per client
    /// connection, so episodes of different clients never share entries).
    pub fn step_with(
        &self,
        cache: &mut GeometryCache,
        inputs: &Pi0Inputs,
        views: &[Tensor],
        noise: &Tensor,
    ) -> Result<StepOutput> {
        self.step_with_depth(cache, inputs, views, &[], noise)
    }

    /// [`Self::step_with`] for an expert that [`GeometryExpert::reads_depth`]: `depth` holds
    /// each camera's metric depth (if sent) in the order of `views`; an expert that reads
    /// pixels ignores it.
    pub fn step_with_depth(
        &self,
        cache: &mut GeometryCache,
        inputs: &Pi0Inputs,
        views: &[Tensor],
        depth: &[Option<DepthView>],
        noise: &Tensor,
    ) -> Result<StepOutput> {
        if inputs.state.dim(0)? != 1 {
            return Err(Error::Input(
                "StrataPolicy::step takes one observation (batch 1)".into(),
            ));
        }
        if views.len() != inputs.images.len() {
            return Err(Error::Input(format!(
                "{} raw views for {} cameras",
                views.len(),
                inputs.images.len()
            )));
        }
        let mut ms = StageMs::default();
        // Stage times are read after a device synchronisation: on an accelerator the kernels of a
        // stage may still be running when the host has queued them (a no-op on the CPU).
        let t = Instant::now();
        let prefix = self.pi0.embed_prefix(inputs)?;
        let dev = prefix.embs.device().clone();
        ms.vision = lap(&dev, t)?;

        // Router on the prefix embedding: image tokens of valid cameras, valid language tokens.
        let t = Instant::now();
        let n_img = inputs.images.len() * self.pi0.config().vision.num_patches();
        let lp = prefix.embs.dim(1)?;
        let visual = prefix.embs.narrow(1, 0, n_img)?;
        let visual_mask = prefix.pad_masks.narrow(1, 0, n_img)?.ne(0f32)?;
        let lang = prefix.embs.narrow(1, n_img, lp - n_img)?;
        let geo_cameras = self.geometry_cameras(inputs, views.len())?;
        let geo_views: Vec<Tensor> = geo_cameras.iter().map(|&i| views[i].clone()).collect();
        let quality = views_quality(&geo_views)?;
        let routed = self.router.forward(
            &lang,
            &inputs.lang_masks.to_device(&dev)?,
            &visual,
            &visual_mask,
            &quality.to_device(&dev)?,
        )?;
        let alpha = routed.alpha_inference;
        let alpha_value = alpha.to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        ms.router = lap(&dev, t)?;

        let (route, cache_kv, ratios) = if alpha_value == 0.0 {
            cache.record_bypass();
            let t = Instant::now();
            let kv = self.pi0.prefix_cache_with(&prefix, None)?;
            ms.prefix = lap(&dev, t)?;
            (Route::Bypass, kv, Vec::new())
        } else {
            let t = Instant::now();
            // The key is hashed from the host frames; the memory itself stays on the expert's
            // device (a hit hands back the cached tensor, never a host copy).
            let mut key = Vec::with_capacity(geo_views.len());
            for i in self.cfg.cache_key.key_views(geo_views.len())? {
                key.extend(dhash(&geo_views[i].unsqueeze(0)?)?);
            }
            let (expert, calls) = (&self.expert, &self.expert_calls);
            let (memory, event) = cache.get_or_compute(key, || {
                calls.fetch_add(1, Ordering::Relaxed);
                if expert.reads_depth() {
                    expert.encode_depth(&camera_depth(depth, &geo_cameras, views.len())?)
                } else {
                    expert.encode_views(&geo_views)
                }
            })?;
            ms.geometry = lap(&dev, t)?;
            let t = Instant::now();
            let mut mask = vec![0u8; lp];
            mask[..n_img].fill(1);
            let image_mask = Tensor::from_vec(mask, (1, lp), &dev)?;
            let hook = GeometryInjection::new(&self.adapters, image_mask, memory, alpha.clone());
            let kv = self.pi0.prefix_cache_with(&prefix, Some(&hook))?;
            ms.prefix = lap(&dev, t)?;
            let route = match event {
                CacheEvent::Hit => Route::Hit,
                CacheEvent::Miss => Route::Miss,
            };
            (route, kv, hook.ratios())
        };
        let t = Instant::now();
        let (kv, pad) = cache_kv;
        let actions = self
            .pi0
            .denoise(&kv, &pad, &inputs.state, noise, None)?
            .actions;
        ms.denoise = lap(&dev, t)?;
        Ok(StepOutput {
            actions,
            telemetry: StepTelemetry {
                alpha: alpha_value,
                route,
                latency_ms: ms,
                injection_ratios: ratios,
            },
        })
    }

    /// The cameras the geometry expert reads: [`StrataConfig::geometry_cameras`], else the valid
    /// ones.
    fn geometry_cameras(&self, inputs: &Pi0Inputs, cameras: usize) -> Result<Vec<usize>> {
        let valid: Vec<bool> = inputs
            .image_masks
            .iter()
            .map(|m| Ok(m.to_dtype(DType::F32)?.to_vec1::<f32>()?[0] != 0.0))
            .collect::<Result<_>>()?;
        let chosen: Vec<usize> = match &self.cfg.geometry_cameras {
            Some(list) => {
                if let Some(&bad) = list.iter().find(|&&i| i >= cameras) {
                    return Err(Error::Config(format!(
                        "geometry camera {bad} does not exist ({} cameras)",
                        cameras
                    )));
                }
                list.clone()
            }
            None => (0..cameras).filter(|&i| valid[i]).collect(),
        };
        Ok(chosen)
    }
}

/// The depth views of the geometry `cameras` (a named error for a camera sent without depth).
fn camera_depth(
    depth: &[Option<DepthView>],
    cameras: &[usize],
    n: usize,
) -> Result<Vec<DepthView>> {
    cameras
        .iter()
        .map(|&i| {
            depth.get(i).cloned().flatten().ok_or_else(|| {
                Error::Input(format!(
                    "the depth geometry expert needs the metric depth of camera {i} (of {n}); \
                     the request has none"
                ))
            })
        })
        .collect()
}

/// The router's quality score `[1]` of one observation's geometry views (uint8 HWC or float
/// CHW, any sizes): the mean of the per-view scores; 0 without views (geometry off).
pub fn views_quality(views: &[Tensor]) -> Result<Tensor> {
    if views.is_empty() {
        return Ok(Tensor::zeros(1, DType::F32, &Device::Cpu)?);
    }
    let qs = views
        .iter()
        .map(|v| quality_score(&to_float_chw(v)?.unsqueeze(0)?.unsqueeze(0)?))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&qs, 0)?.mean_keepdim(0)?)
}

/// Milliseconds since `t`, once `dev` has finished its queued work.
fn lap(dev: &Device, t: Instant) -> Result<f64> {
    dev.synchronize()?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// The file beside a StrataVLA checkpoint's weights that holds its [`StrataConfig`].
pub const STRATA_CONFIG_FILE: &str = "strata_config.json";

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
        let expert = match &cfg.geometry_expert {
            ExpertConfig::Vggt => Expert::Vggt(Box::new(GeometryEncoder::new(
                strata_models::vggt::Aggregator::from_pretrained(vggt, dtype, device)?,
            ))),
            ExpertConfig::Depth(d) => Expert::Depth(DepthGeometry::new(d.clone())?),
        };
        Self::new(pi0, adapters, router, expert, cfg)
    }
}

/// Fresh adapter and router tensors under their checkpoint names, as the paper initialises them:
/// N(0, 0.02²) with norm scales 1, adapter γ = 1, the router's w_text = w_vis = 1.5 and b = 1;
/// with `zero_up`, W_up = b_up = 0 (an exact no-op until trained). Training from a π0-only
/// checkpoint starts from these.
pub fn init_strata_tensors(
    cfg: &StrataConfig,
    seed: u64,
    zero_up: bool,
) -> Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let mut w = strata_models::checkpoint::random_tensors(
        &cfg.param_spec()?,
        0.02,
        seed,
        DType::F32,
        &dev,
    )?;
    for (name, t) in w.iter_mut() {
        let value = if name.ends_with(".gamma") {
            1.0
        } else if name.ends_with(".w_text") || name.ends_with(".w_vis") {
            1.5
        } else if name == "geometry_router.b" {
            1.0
        } else if zero_up && name.contains(".up_proj.") {
            0.0
        } else {
            continue;
        };
        *t = Tensor::full(value as f32, t.shape(), &dev)?;
    }
    Ok(w)
}

/// Where the random weights of a [`RandomStrata`] are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightSource {
    /// Seeded SplitMix64 on the host in f32, then cast and moved to the device: the same weights
    /// on every device and dtype (demo, tests, small models).
    Host,
    /// Drawn on the target device directly in the target dtype
    /// ([`strata_models::checkpoint::random_tensors_on_device`]): full-size models, which must
    /// not be built on the host first.
    Device,
}

/// Sizes of a random-weight StrataVLA (demo, benchmarks).
#[derive(Debug, Clone)]
pub struct RandomStrata {
    pub pi0: strata_models::pi0::Pi0Config,
    pub vggt: strata_models::vggt::AggregatorConfig,
    pub strata: StrataConfig,
    pub seed: u64,
}

impl RandomStrata {
    /// Seeded random tensors under their checkpoint names: (π0 + adapters + router, VGGT
    /// aggregator without the `aggregator.` prefix). N(0, 0.02²) with norm scales 1; adapter
    /// γ = 1 and the router's w_text = w_vis = 1.5, b = 1 as the paper initialises them; with
    /// `zero_up`, W_up = b_up = 0 (the paper's adapter init: an exact no-op until trained).
    pub fn tensors(
        &self,
        zero_up: bool,
    ) -> Result<(HashMap<String, Tensor>, HashMap<String, Tensor>)> {
        use strata_models::checkpoint::random_tensors;
        use strata_models::vggt::Aggregator;
        let dev = Device::Cpu;
        let mut main = random_tensors(
            &Pi0::used_params(&self.pi0)?,
            0.02,
            self.seed,
            DType::F32,
            &dev,
        )?;
        let w = init_strata_tensors(&self.strata, self.seed + 2, zero_up)?;
        main.extend(w);
        let vggt = random_tensors(
            &Aggregator::param_spec(&self.vggt)?,
            0.02,
            self.seed + 1,
            DType::F32,
            &dev,
        )?;
        Ok((main, vggt))
    }

    /// [`Self::tensors`] drawn as `source` says. [`WeightSource::Host`] is [`Self::tensors`]
    /// itself (host f32, whatever `dtype`/`device`); [`WeightSource::Device`] creates π0 and VGGT
    /// on `device` in `dtype` and moves the small adapter/router init there.
    pub fn tensors_in(
        &self,
        zero_up: bool,
        source: WeightSource,
        dtype: DType,
        device: &Device,
    ) -> Result<(HashMap<String, Tensor>, HashMap<String, Tensor>)> {
        use strata_models::checkpoint::random_tensors_on_device;
        use strata_models::vggt::Aggregator;
        if source == WeightSource::Host {
            return self.tensors(zero_up);
        }
        let mut main = random_tensors_on_device(
            &Pi0::used_params(&self.pi0)?,
            0.02,
            self.seed,
            dtype,
            device,
        )?;
        // 14 M numbers at full size: the host init (the paper's γ, w, b), moved.
        for (name, t) in init_strata_tensors(&self.strata, self.seed + 2, zero_up)? {
            main.insert(name, t.to_device(device)?.to_dtype(dtype)?);
        }
        let vggt = random_tensors_on_device(
            &Aggregator::param_spec(&self.vggt)?,
            0.02,
            self.seed + 1,
            dtype,
            device,
        )?;
        Ok((main, vggt))
    }
}

impl StrataPolicy<GeometryEncoder> {
    /// A StrataVLA with seeded random weights (N(0, 0.02²), norm scales 1) for π0, VGGT, the
    /// adapters and the router; adapter γ = 1 and the router's w_text = w_vis = 1.5, b = 1 as
    /// the paper initialises them. Never a trained model: for trying the pipeline and timing it.
    pub fn random(spec: &RandomStrata) -> Result<Self> {
        Self::random_on(spec, WeightSource::Host, DType::F32, &Device::Cpu)
    }

    /// [`Self::random`] with its weights in `dtype` on `device`, drawn as `source` says
    /// ([`WeightSource::Device`] for full-size models).
    pub fn random_on(
        spec: &RandomStrata,
        source: WeightSource,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        use strata_models::vggt::Aggregator;
        let (main, vggt_w) = spec.tensors_in(false, source, dtype, device)?;
        let vb = VarBuilder::from_tensors(main, dtype, device);
        let pi0 = Pi0::new(&spec.pi0, vb.clone())?;
        let (adapters, router) = build_modules(&spec.strata, vb)?;
        let vggt = Aggregator::new(&spec.vggt, VarBuilder::from_tensors(vggt_w, dtype, device))?;
        Self::new(
            pi0,
            adapters,
            router,
            GeometryEncoder::new(vggt),
            spec.strata.clone(),
        )
    }
}
