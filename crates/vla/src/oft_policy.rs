//! `StrataOft`: StrataVLA on OpenVLA-OFT (paper, appendix "Additional OpenVLA-OFT Results"):
//! Geometry Adapters after decoder layers {4, 15, 24} (zero-based), the image-patch rows of the
//! Llama sequence as queries, the same router, cache and geometry expert as on π0.
//!
//! Per step: OFT's vision features and input embeddings (`Oft::prepare`) → the router's gate α
//! → below τ_route the step *is* plain OFT → otherwise the cache or the expert gives the
//! geometry memory and the adapters run inside the one bidirectional Llama pass
//! (`Oft::decode`). OFT has no KV cache to reuse: the whole chunk is that one pass.
//!
//! The paper does not say what OFT's router reads. Here, as on π0, the text head reads the
//! language embeddings (the Llama input embeddings of the prompt: BOS through the empty token
//! before the action slots, [`prompt_mask`]) and the visual head the projected image patches
//! (before the proprio token). Training (`strata_train::oft`) reads the same.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use candle_core::{DType, Tensor};
use serde::Serialize;
use strata_models::oft::{Oft, OftInputs};
use strata_models::{Error, Result};

use crate::adapter::{GeometryAdapter, GeometryInjection};
use crate::cache::{CacheStats, GeometryCache};
use crate::config::StrataConfig;
use crate::depth::DepthView;
use crate::expert::GeometryExpert;
use crate::policy::{choose_cameras, lookup_memory, views_quality, Geometry, Route};
use crate::router::{GeometryRouter, HeadDropout, RouterOutput};

/// Wall-clock per stage of an OFT step, in milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct OftStageMs {
    /// Both ViTs, the projector and the input embeddings.
    pub vision: f64,
    pub router: f64,
    /// Cache lookup and, on a miss, the geometry expert.
    pub geometry: f64,
    /// The Llama pass (with the adapters) and the action head.
    pub decode: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct OftStepTelemetry {
    pub alpha: f32,
    pub route: Route,
    pub latency_ms: OftStageMs,
    /// (layer, injection ratio) per adapter that ran.
    pub injection_ratios: Vec<(usize, f64)>,
}

#[derive(Debug, Clone)]
pub struct OftStepOutput {
    /// `[1, chunk, ACTION_DIM]`, normalized (`OftNormStats::unnormalize_actions` gives the
    /// robot's units).
    pub actions: Tensor,
    pub telemetry: OftStepTelemetry,
}

/// One OFT observation: the prompt ids (BOS through `Out:`), `pixel_values` `[1, 12, H, W]`,
/// the normalized proprio `[1, PROPRIO_DIM]`, and the raw frames of each image for the
/// geometry expert and the quality score (uint8 HWC or float CHW in [0, 1]).
pub struct OftObservation<'a> {
    pub prompt: &'a [u32],
    pub pixel_values: &'a Tensor,
    pub proprio: Option<&'a Tensor>,
    pub views: &'a [Tensor],
    /// Metric depth per view, for an expert that reads depth (else empty).
    pub depth: &'a [Option<DepthView>],
}

/// OFT + router + geometry cache + adapters around a geometry expert.
pub struct StrataOft<E: GeometryExpert> {
    oft: Oft,
    adapters: BTreeMap<usize, GeometryAdapter>,
    router: GeometryRouter,
    expert: E,
    cache: GeometryCache,
    cfg: StrataConfig,
    expert_calls: AtomicU64,
}

impl<E: GeometryExpert> StrataOft<E> {
    pub fn new(
        oft: Oft,
        adapters: BTreeMap<usize, GeometryAdapter>,
        router: GeometryRouter,
        expert: E,
        cfg: StrataConfig,
    ) -> Result<Self> {
        let text = &oft.config().text_config;
        cfg.check_fits(
            "OFT's Llama",
            text.num_hidden_layers,
            text.hidden_size,
            expert.dim(),
        )?;
        Ok(Self {
            cache: GeometryCache::new(cfg.cache_capacity)
                .with_hamming_radius(cfg.cache_key.hamming_radius),
            oft,
            adapters,
            router,
            expert,
            cfg,
            expert_calls: AtomicU64::new(0),
        })
    }

    pub fn oft(&self) -> &Oft {
        &self.oft
    }

    pub fn config(&self) -> &StrataConfig {
        &self.cfg
    }

    /// The geometry expert.
    pub fn expert(&self) -> &E {
        &self.expert
    }

    pub fn cache_stats(&self) -> &CacheStats {
        self.cache.stats()
    }

    /// Geometry-expert invocations since construction.
    pub fn expert_calls(&self) -> u64 {
        self.expert_calls.load(Ordering::Relaxed)
    }

    /// New episode: clears the geometry cache and its statistics.
    pub fn reset(&mut self) {
        self.cache.reset();
    }

    /// One step against the policy's own cache.
    pub fn step(&mut self, obs: &OftObservation) -> Result<OftStepOutput> {
        let mut cache = std::mem::replace(&mut self.cache, GeometryCache::new(1));
        let out = self.step_with(&mut cache, obs);
        self.cache = cache;
        out
    }

    /// One step (batch 1) against a caller-owned geometry cache.
    pub fn step_with(
        &self,
        cache: &mut GeometryCache,
        obs: &OftObservation,
    ) -> Result<OftStepOutput> {
        let n_images = self.oft.config().action.num_images_in_input;
        if obs.views.len() != n_images {
            return Err(Error::Input(format!(
                "{} raw views for an OFT model that takes {n_images} images",
                obs.views.len()
            )));
        }
        let mut ms = OftStageMs::default();
        let t = Instant::now();
        let prompts = [obs.prompt.to_vec()];
        let (inputs, labels) = self
            .oft
            .action_prompt(&prompts, obs.pixel_values, obs.proprio)?;
        let prepared = self.oft.prepare(&inputs, &labels)?;
        ms.vision = t.elapsed().as_secs_f64() * 1e3;

        let t = Instant::now();
        let geo_cameras = choose_cameras(&self.cfg, &vec![true; n_images])?;
        let geo_views: Vec<Tensor> = geo_cameras.iter().map(|&i| obs.views[i].clone()).collect();
        let quality = views_quality(&geo_views)?;
        let alpha = router_alpha(
            &self.oft,
            &self.router,
            &inputs,
            &labels,
            &prepared.embedded.projected_patches,
            &quality,
            None,
        )?
        .alpha_inference;
        let alpha_value = alpha.to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        ms.router = t.elapsed().as_secs_f64() * 1e3;

        let (route, out, ratios) = if alpha_value == 0.0 {
            cache.record_bypass();
            let t = Instant::now();
            let out = self.oft.decode(prepared, None)?;
            ms.decode = t.elapsed().as_secs_f64() * 1e3;
            (Route::Bypass, out, Vec::new())
        } else {
            let t = Instant::now();
            let geometry = Geometry {
                cfg: &self.cfg,
                expert: &self.expert,
                calls: &self.expert_calls,
            };
            let (memory, event) = lookup_memory(
                cache,
                geometry,
                &geo_views,
                obs.depth,
                &geo_cameras,
                n_images,
            )?;
            ms.geometry = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let s = prepared.embedded.embeds.dim(1)?;
            let image_mask = self.oft.image_token_mask(1, s)?;
            let hook = GeometryInjection::new(&self.adapters, image_mask, memory, alpha.clone());
            let out = self.oft.decode(prepared, Some(&hook))?;
            ms.decode = t.elapsed().as_secs_f64() * 1e3;
            (Route::from(event), out, hook.ratios())
        };
        Ok(OftStepOutput {
            actions: out.normalized_actions,
            telemetry: OftStepTelemetry {
                alpha: alpha_value,
                route,
                latency_ms: ms,
                injection_ratios: ratios,
            },
        })
    }
}

/// `[B, L]` u8: the prompt positions of OFT's `input_ids` — attended (`attention_mask` 1),
/// before the first labelled position (the first action slot), so BOS through the empty token.
pub fn prompt_mask(inputs: &OftInputs, labels: &Tensor) -> Result<Tensor> {
    use strata_models::oft::tokens::IGNORE_INDEX;
    let (b, l) = labels.dims2()?;
    let labels = labels.to_dtype(DType::I64)?.to_vec2::<i64>()?;
    let attend = inputs.attention_mask.to_dtype(DType::U8)?.to_vec2::<u8>()?;
    let mut m = vec![0u8; b * l];
    for r in 0..b {
        for k in 0..l {
            if labels[r][k] != IGNORE_INDEX {
                break;
            }
            m[r * l + k] = u8::from(attend[r][k] != 0);
        }
    }
    Ok(Tensor::from_vec(m, (b, l), inputs.input_ids.device())?)
}

/// The router on an OFT batch: text head on the prompt's input embeddings ([`prompt_mask`]),
/// visual head on the projected image patches `[B, N, D]` (all real), `quality` `[B]`;
/// `dropout` is the heads' in training (`None` at inference).
pub fn router_alpha(
    oft: &Oft,
    router: &GeometryRouter,
    inputs: &OftInputs,
    labels: &Tensor,
    patches: &Tensor,
    quality: &Tensor,
    dropout: Option<HeadDropout>,
) -> Result<RouterOutput> {
    let dev = patches.device();
    let lang = oft.embed_tokens(&inputs.input_ids)?;
    let lang_mask = prompt_mask(inputs, labels)?.to_device(dev)?;
    let (b, n, _) = patches.dims3()?;
    let visual_mask = Tensor::ones((b, n), DType::U8, dev)?;
    router.forward_t(
        &lang,
        &lang_mask,
        patches,
        &visual_mask,
        &quality.to_device(dev)?,
        dropout,
    )
}
