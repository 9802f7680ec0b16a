//! `StrataPolicy`: observation → action chunk, with geometry where the router asks for it.
//!
//! Per step: embed the prefix (SigLIP + language) → the router's gate α from the prefix
//! embedding and the views' quality → below τ_route the step *is* plain π0 (no geometry expert
//! call, no adapter) → otherwise the views' dHash key looks up the geometry cache, the geometry
//! expert (VGGT) runs only on a miss, and the adapters inject the memory into the prefix through
//! π0's one [`PrefixHook`](strata_models::pi0::PrefixHook) during the prefix pass. The denoising steps reuse the prefix KV cache,
//! so they never see VGGT or the adapters.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use serde::Serialize;
use strata_models::image::to_float_chw;
use strata_models::pi0::{Pi0, Pi0Inputs};
use strata_models::{Error, Result};

use crate::adapter::{GeometryAdapter, GeometryInjection};
use crate::cache::{dhash, CacheEvent, CacheStats, GeometryCache};
use crate::depth::DepthView;
use crate::router::{quality_score, GeometryRouter, PrefixTokens};

use crate::config::StrataConfig;
use crate::expert::GeometryExpert;

/// How a step got its geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Route {
    /// α below τ_route: plain π0.
    Bypass,
    Hit,
    Miss,
}

impl Route {
    /// Every route, in the order counts are reported.
    pub const ALL: [Route; 3] = [Route::Bypass, Route::Hit, Route::Miss];

    /// The route's name in replies, JSON and metrics (its `Serialize` form).
    pub fn name(self) -> &'static str {
        match self {
            Route::Bypass => "bypass",
            Route::Hit => "hit",
            Route::Miss => "miss",
        }
    }

    /// The route a reply's `strata.route` names.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// A cache lookup is the route of a step that used geometry.
impl From<CacheEvent> for Route {
    fn from(event: CacheEvent) -> Self {
        match event {
            CacheEvent::Hit => Route::Hit,
            CacheEvent::Miss => Route::Miss,
        }
    }
}

/// Steps counted per route; serialises as `{"bypass": n, "hit": n, "miss": n}`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct RouteCounts {
    pub bypass: u64,
    pub hit: u64,
    pub miss: u64,
}

impl RouteCounts {
    pub fn add(&mut self, route: Route) {
        *self.get_mut(route) += 1;
    }

    pub fn get(&self, route: Route) -> u64 {
        match route {
            Route::Bypass => self.bypass,
            Route::Hit => self.hit,
            Route::Miss => self.miss,
        }
    }

    fn get_mut(&mut self, route: Route) -> &mut u64 {
        match route {
            Route::Bypass => &mut self.bypass,
            Route::Hit => &mut self.hit,
            Route::Miss => &mut self.miss,
        }
    }

    /// Adds `other`'s counts to these.
    pub fn merge(&mut self, other: &RouteCounts) {
        for r in Route::ALL {
            *self.get_mut(r) += other.get(r);
        }
    }

    pub fn total(&self) -> u64 {
        self.bypass + self.hit + self.miss
    }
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
        let p = &pi0.config().paligemma;
        cfg.check_fits("π0", p.depth, p.width, expert.dim())?;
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
        let tokens = PrefixTokens::split(&self.pi0, inputs, &prefix)?;
        let geo_cameras = self.geometry_cameras(inputs, views.len())?;
        let geo_views: Vec<Tensor> = geo_cameras.iter().map(|&i| views[i].clone()).collect();
        let quality = views_quality(&geo_views)?;
        let routed = self.router.forward(
            &tokens.lang,
            &inputs.lang_masks.to_device(&dev)?,
            &tokens.visual,
            &tokens.visual_mask,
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
            let (memory, event) = lookup_memory(
                cache,
                Geometry {
                    cfg: &self.cfg,
                    expert: &self.expert,
                    calls: &self.expert_calls,
                },
                &geo_views,
                depth,
                &geo_cameras,
                views.len(),
            )?;
            ms.geometry = lap(&dev, t)?;
            let t = Instant::now();
            let image_mask = tokens.image_mask(1)?;
            let hook = GeometryInjection::new(&self.adapters, image_mask, memory, alpha.clone());
            let kv = self.pi0.prefix_cache_with(&prefix, Some(&hook))?;
            ms.prefix = lap(&dev, t)?;
            (Route::from(event), kv, hook.ratios())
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
        choose_cameras(&self.cfg, &valid[..cameras.min(valid.len())])
    }
}

/// The cameras the geometry expert reads among those whose `valid` flags are given:
/// [`StrataConfig::geometry_cameras`], else the valid ones.
pub fn choose_cameras(cfg: &StrataConfig, valid: &[bool]) -> Result<Vec<usize>> {
    match &cfg.geometry_cameras {
        Some(list) => {
            if let Some(&bad) = list.iter().find(|&&i| i >= valid.len()) {
                return Err(Error::Config(format!(
                    "geometry camera {bad} does not exist ({} cameras)",
                    valid.len()
                )));
            }
            Ok(list.clone())
        }
        None => Ok((0..valid.len()).filter(|&i| valid[i]).collect()),
    }
}

/// What a step needs to produce geometry: the config (cache key), the expert and its call
/// counter.
pub(crate) struct Geometry<'a, E: GeometryExpert> {
    pub(crate) cfg: &'a StrataConfig,
    pub(crate) expert: &'a E,
    pub(crate) calls: &'a AtomicU64,
}

/// The geometry memory of one observation: the cache's entry for the views' dHash key, or the
/// expert's encoding of `geo_views` (or of their depth, for an expert that reads depth) on a
/// miss; `n_views` is the observation's camera count (for error messages). The key is hashed from the host frames; the memory stays on the expert's device (a
/// hit hands back the cached tensor, never a host copy).
pub(crate) fn lookup_memory<E: GeometryExpert>(
    cache: &mut GeometryCache,
    g: Geometry<'_, E>,
    geo_views: &[Tensor],
    depth: &[Option<DepthView>],
    geo_cameras: &[usize],
    n_views: usize,
) -> Result<(Tensor, CacheEvent)> {
    let mut key = Vec::with_capacity(geo_views.len());
    for i in g.cfg.cache_key.key_views(geo_views.len())? {
        key.extend(dhash(&geo_views[i].unsqueeze(0)?)?);
    }
    cache.get_or_compute(key, || {
        g.calls.fetch_add(1, Ordering::Relaxed);
        if g.expert.reads_depth() {
            g.expert
                .encode_depth(&camera_depth(depth, geo_cameras, n_views)?)
        } else {
            g.expert.encode_views(geo_views)
        }
    })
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
