//! Random-weight StrataVLA models for the demo, tests and benchmarks: the paper's initialisation
//! of the adapters and router, seeded weights for π0 and VGGT, and the word-level tokenizer such
//! a checkpoint ships with. Never a trained model.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use strata_models::pi0::{Pi0, Pi0Config};
use strata_models::vggt::AggregatorConfig;
use strata_models::{Error, Result};

use crate::config::{build_modules, StrataConfig};
use crate::geometry::GeometryEncoder;
use crate::policy::StrataPolicy;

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

/// Named sizes: one home for the models the demo, the benchmarks and `strata checkpoint init`
/// share.
impl RandomStrata {
    /// The demo's tiny StrataVLA ([`Pi0Config::tiny`], [`AggregatorConfig::tiny`]): adapters
    /// after layers {2} (D_s 64, 4 heads), router hidden 32.
    pub fn tiny(seed: u64) -> Self {
        let pi0 = Pi0Config::tiny();
        let vggt = AggregatorConfig::tiny();
        let mut strata =
            StrataConfig::new(pi0.paligemma.width, pi0.paligemma.depth, 2 * vggt.embed_dim);
        strata.adapter.interaction_dim = 64;
        strata.adapter.num_heads = 4;
        strata.router.router_hidden = 32;
        Self {
            pi0,
            vggt,
            strata,
            seed,
        }
    }

    /// The mid StrataVLA ([`Pi0Config::mid`], [`AggregatorConfig::mid`]): three adapters after
    /// layers {1, 3, 5} (D_s 512, 8 heads), router hidden 256.
    pub fn mid() -> Self {
        let pi0 = Pi0Config::mid();
        let vggt = AggregatorConfig::mid();
        let mut strata =
            StrataConfig::new(pi0.paligemma.width, pi0.paligemma.depth, 2 * vggt.embed_dim);
        strata.layers = vec![1, 3, 5];
        Self {
            pi0,
            vggt,
            strata,
            seed: 0,
        }
    }

    /// Full StrataVLA: π0 with the official config (PaliGemma gemma_2b + SigLIP So400m/14 at
    /// 224, gemma_300m expert, chunk 50), the VGGT-1B aggregator, adapters after layers
    /// {2, 8, 13} (D_s 512, 8 heads) and the router (hidden 256): the paper's efficiency-table
    /// model.
    pub fn full() -> Self {
        let pi0 = Pi0Config::default();
        let vggt = AggregatorConfig::default();
        let strata =
            StrataConfig::new(pi0.paligemma.width, pi0.paligemma.depth, 2 * vggt.embed_dim);
        Self {
            pi0,
            vggt,
            strata,
            seed: 0,
        }
    }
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

/// A word-level Hugging Face `tokenizer.json` for random-weight checkpoints and tests:
/// `<pad>` 0, `<eos>` 1, `<bos>` 2, `\n` 3, `<unk>` 4 (PaliGemma's ids for the special tokens),
/// then the distinct words of `words`; text is split on spaces. Not PaliGemma's vocabulary.
pub fn word_level_tokenizer_json(words: &str, vocab_size: usize) -> Result<String> {
    let mut vocab: Vec<String> = ["<pad>", "<eos>", "<bos>", "\n", "<unk>"]
        .map(String::from)
        .to_vec();
    for w in words.split_whitespace() {
        if !vocab.iter().any(|v| v == w) {
            vocab.push(w.to_string());
        }
    }
    if vocab.len() > vocab_size {
        return Err(Error::Config(format!(
            "the word list ({} tokens) exceeds the model's vocabulary of {vocab_size}",
            vocab.len()
        )));
    }
    let map: serde_json::Map<String, serde_json::Value> = vocab
        .iter()
        .enumerate()
        .map(|(i, w)| (w.clone(), i.into()))
        .collect();
    let tokenizer = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [],
        "normalizer": null,
        // Split on spaces only: "\n" stays a token of its own (pi0 ends every prompt with it).
        "pre_tokenizer": {"type": "Split", "pattern": {"String": " "}, "behavior": "Removed", "invert": false},
        "post_processor": null,
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": map, "unk_token": "<unk>"}
    });
    Ok(serde_json::to_string_pretty(&tokenizer).expect("json serialises"))
}
