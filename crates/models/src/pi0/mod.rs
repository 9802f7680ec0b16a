//! π0 (Physical Intelligence; lerobot `policies/pi0/modeling_pi0.py` `PI0Pytorch`, openpi
//! `models/pi0.py`), inference kernels.
//!
//! The prefix — SigLIP image tokens per camera (projected, unscaled), then language embeddings
//! × √width — runs through the PaliGemma Gemma stack; the suffix — one state token, then one
//! token per action step carrying the noisy action and the flow-matching time — runs through a
//! smaller Gemma "action expert". The two streams keep their own weights but share one attention
//! per layer: their q/k/v are concatenated along the sequence (8 query heads on 1 kv head, RoPE
//! on `cumsum(pad_mask) − 1`) under a block mask where the prefix is bidirectional and the
//! suffix blocks `[state] | [actions…]` see everything before them.
//!
//! Flow matching: training regresses the velocity `noise − actions` at
//! `x_t = t·noise + (1−t)·actions`; sampling runs the prefix once into a per-layer KV cache, then
//! integrates from t = 1 to 0 with Euler steps that run only the expert against the cache.
//!
//! The files: `config.rs` (the sizes and the three `config.json` dialects), `loading.rs`
//! (checkpoint names, the legacy renames, loading by name), `gemma.rs` (the two-stream Gemma
//! layers with their shared attention and the prefix hook), `masks.rs` (the block attention
//! masks), `flow.rs` (flow matching's training draws); this file is the policy: embedding,
//! the training forward and sampling.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;

use crate::error::bail_input;
use crate::nn::Linear;
use crate::siglip::SiglipVision;
use crate::Result;

mod config;
mod flow;
mod gemma;
mod loading;
mod masks;

pub use config::{prompt_max_len_from_config_json, GemmaConfig, Pi0Config};
pub use flow::FlowMatchingSampler;
pub(crate) use gemma::grouped_attention;
pub use gemma::{KvCache, PrefixHook};
pub use loading::{canonical_name, LEGACY_RENAMES};
pub use masks::{additive_mask, att_2d, ATTENTION_MASK_VALUE};

use gemma::{GemmaRmsNorm, LayerContext, PassInputs, StreamLayer};
use loading::{EXPERT, PALIGEMMA};

/// π0's training forward exposed layer by layer: `train_stack` → `layer` 0‥L−1 → `head`. The
/// trainer's gradient checkpointing (paper appendix, "gradient checkpointing over the 18
/// joint-attention layers") runs the layers one at a time, keeps only their inputs and
/// recomputes each in the backward pass; [`Pi0::forward_train_with`] runs them straight.
pub struct TrainStack<'a> {
    pi0: &'a Pi0,
    ctx: LayerContext,
    u_t: Tensor,
    chunk: usize,
    /// The noised actions `[B, chunk, max_action_dim]`.
    pub x_t: Tensor,
    /// The embedded suffix (state, noised actions with time): the suffix stream's input.
    pub suffix: Embedded,
}

impl TrainStack<'_> {
    /// The number of joint-attention layers.
    pub fn num_layers(&self) -> usize {
        self.pi0.prefix_layers.len()
    }

    /// Layer `l` over the prefix and suffix streams `[B, L, width]`, the hook applied to the
    /// prefix output.
    pub fn layer(
        &self,
        l: usize,
        prefix: &Tensor,
        suffix: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<(Tensor, Tensor)> {
        if l >= self.num_layers() {
            bail_input!("layer {l} of a {}-layer π0", self.num_layers());
        }
        let out = self
            .pi0
            .joint_layer(l, Some(prefix), Some(suffix), &self.ctx, None, hook)?;
        Ok((
            out.prefix.expect("prefix stream present"),
            out.suffix.expect("suffix stream present"),
        ))
    }

    /// The expert's final norm and `action_out_proj` on the last layer's suffix output: the
    /// velocity `v_t` and the per-element squared error `(u_t − v_t)²`, both
    /// `[B, chunk, max_action_dim]` f32.
    pub fn head(&self, suffix: &Tensor) -> Result<(Tensor, Tensor)> {
        let pi0 = self.pi0;
        let out = pi0.expert_norm.forward(suffix)?;
        let last = out.narrow(1, out.dim(1)? - self.chunk, self.chunk)?;
        let v_t = pi0
            .action_out_proj
            .forward(&last.to_dtype(pi0.head_dtype())?)?;
        let loss = (&self.u_t.to_dtype(DType::F32)? - &v_t)?.sqr()?;
        Ok((v_t, loss))
    }
}

/// What π0 conditions on. Images are per camera `[B, 3, H, W]` in [-1, 1] with a `[B]` mask
/// (u8/bool: camera present); language tokens `[B, L]` with a `[B, L]` mask; state `[B, ≤ max_state_dim]`
/// (zero-padded to the max dim). They may live on any device (host frames, typically): the model
/// moves them to its own.
#[derive(Debug, Clone)]
pub struct Pi0Inputs {
    pub images: Vec<Tensor>,
    pub image_masks: Vec<Tensor>,
    pub lang_tokens: Tensor,
    pub lang_masks: Tensor,
    pub state: Tensor,
}

/// A token sequence with the official pad (`1` = real token) and attention-block (`1` = starts
/// a new causal block) masks, both `[B, L]` f32.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub embs: Tensor,
    pub pad_masks: Tensor,
    pub att_masks: Tensor,
}

/// Outputs of the training forward.
#[derive(Debug, Clone)]
pub struct TrainOutput {
    /// Per-element squared error `[B, chunk, max_action_dim]`.
    pub loss: Tensor,
    pub x_t: Tensor,
    pub v_t: Tensor,
    pub suffix: Embedded,
}

/// Outputs of sampling.
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// `[B, chunk, max_action_dim]` (normalized, padded actions).
    pub actions: Tensor,
    /// The velocity of every Euler step, `[steps, B, chunk, max_action_dim]`.
    pub velocities: Vec<Tensor>,
}

/// The π0 policy network.
#[derive(Debug, Clone)]
pub struct Pi0 {
    cfg: Pi0Config,
    vision: SiglipVision,
    projector: Linear,
    embed_tokens: Tensor,
    prefix_layers: Vec<StreamLayer>,
    expert_layers: Vec<StreamLayer>,
    prefix_norm: GemmaRmsNorm,
    expert_norm: GemmaRmsNorm,
    state_proj: Linear,
    action_in_proj: Linear,
    action_time_mlp_in: Linear,
    action_time_mlp_out: Linear,
    action_out_proj: Linear,
}

impl Pi0 {
    /// Builds π0 from `vb` rooted at the `PI0Pytorch` state-dict names.
    pub fn new(cfg: &Pi0Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self::build(cfg, vb)?)
    }

    fn build(cfg: &Pi0Config, vb: VarBuilder) -> candle_core::Result<Self> {
        let (p, e) = (&cfg.paligemma, &cfg.action_expert);
        let pg = vb.pp(PALIGEMMA);
        let ex = vb.pp(EXPERT);
        let eps = cfg.rms_norm_eps;
        let lm = pg.pp("language_model");
        let prefix_layers = (0..p.depth)
            .map(|i| StreamLayer::load(p, eps, lm.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let expert_layers = (0..e.depth)
            .map(|i| StreamLayer::load(e, eps, ex.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        // The state/action/time projections live outside `paligemma_with_expert`, which openpi
        // keeps in f32 in a bf16 model (the suffix is embedded and the velocity read out in f32).
        let heads = vb.to_dtype(crate::nn::compute_dtype(vb.dtype()));
        Ok(Self {
            vision: SiglipVision::load(&cfg.vision, pg.pp("vision_tower.vision_model"))?,
            projector: Linear::load(
                cfg.vision.hidden_size,
                p.width,
                true,
                pg.pp("multi_modal_projector.linear"),
            )?,
            embed_tokens: lm.get((cfg.vocab_size, p.width), "embed_tokens.weight")?,
            prefix_layers,
            expert_layers,
            prefix_norm: GemmaRmsNorm::load(p.width, eps, lm.pp("norm"))?,
            expert_norm: GemmaRmsNorm::load(e.width, eps, ex.pp("norm"))?,
            state_proj: Linear::load(cfg.max_state_dim, e.width, true, heads.pp("state_proj"))?,
            action_in_proj: Linear::load(
                cfg.max_action_dim,
                e.width,
                true,
                heads.pp("action_in_proj"),
            )?,
            action_time_mlp_in: Linear::load(
                2 * e.width,
                e.width,
                true,
                heads.pp("action_time_mlp_in"),
            )?,
            action_time_mlp_out: Linear::load(
                e.width,
                e.width,
                true,
                heads.pp("action_time_mlp_out"),
            )?,
            action_out_proj: Linear::load(
                e.width,
                cfg.max_action_dim,
                true,
                heads.pp("action_out_proj"),
            )?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &Pi0Config {
        &self.cfg
    }

    fn device(&self) -> &Device {
        self.embed_tokens.device()
    }

    fn dtype(&self) -> DType {
        self.embed_tokens.dtype()
    }

    /// Dtype of the state/action/time projections and of the flow-matching arithmetic: the
    /// model dtype, or f32 for a half-precision model (as openpi computes them).
    fn head_dtype(&self) -> DType {
        crate::nn::compute_dtype(self.dtype())
    }

    /// Zero-pads the last dim to `max` (error if longer), on the model's device in
    /// [`Self::head_dtype`].
    fn pad_last(&self, x: &Tensor, max: usize, what: &str) -> Result<Tensor> {
        let x = &x.to_device(self.device())?;
        let dtype = self.head_dtype();
        let n = x.dim(D::Minus1)?;
        if n > max {
            bail_input!("{what} has {n} dims, more than the model's maximum {max}");
        }
        if n == max {
            return Ok(x.to_dtype(dtype)?);
        }
        let mut shape = x.dims().to_vec();
        *shape.last_mut().unwrap() = max - n;
        let zeros = Tensor::zeros(shape, dtype, x.device())?;
        Ok(Tensor::cat(&[&x.to_dtype(dtype)?, &zeros], D::Minus1)?)
    }

    fn check_inputs(&self, inp: &Pi0Inputs) -> Result<usize> {
        if inp.images.is_empty() || inp.images.len() != inp.image_masks.len() {
            bail_input!(
                "need at least one camera and one mask per camera, got {} images and {} masks",
                inp.images.len(),
                inp.image_masks.len()
            );
        }
        let b = inp.state.dim(0)?;
        let s = self.cfg.vision.image_size;
        for (i, (img, mask)) in inp.images.iter().zip(&inp.image_masks).enumerate() {
            if img.dims() != [b, 3, s, s] {
                bail_input!("camera {i}: image shape {:?}, expected [{b}, 3, {s}, {s}] (resize with padding to {s})", img.dims());
            }
            if !img.dtype().is_float() {
                bail_input!(
                    "camera {i}: images must be float in [-1, 1], got {:?}",
                    img.dtype()
                );
            }
            if mask.dims() != [b] {
                bail_input!("camera {i}: mask shape {:?}, expected [{b}]", mask.dims());
            }
        }
        let (lb, _) = inp.lang_tokens.dims2().map_err(|_| {
            crate::Error::Input(format!(
                "lang_tokens must be [B, L], got {:?}",
                inp.lang_tokens.dims()
            ))
        })?;
        if lb != b || inp.lang_masks.dims() != inp.lang_tokens.dims() {
            bail_input!(
                "lang_tokens {:?} / lang_masks {:?} do not match batch {b}",
                inp.lang_tokens.dims(),
                inp.lang_masks.dims()
            );
        }
        if inp.state.rank() != 2 {
            bail_input!("state must be [B, state_dim], got {:?}", inp.state.dims());
        }
        Ok(b)
    }

    /// `embed_prefix`: image tokens camera by camera, then language embeddings × √width.
    pub fn embed_prefix(&self, inp: &Pi0Inputs) -> Result<Embedded> {
        let b = self.check_inputs(inp)?;
        let np = self.cfg.vision.num_patches();
        let mut embs = Vec::new();
        let mut pads = Vec::new();
        let dev = self.device();
        for (img, mask) in inp.images.iter().zip(&inp.image_masks) {
            let feats = self
                .vision
                .forward(&img.to_device(dev)?.to_dtype(self.dtype())?)?;
            embs.push(self.projector.forward(&feats)?);
            let m = mask.to_device(dev)?.to_dtype(DType::F32)?.reshape((b, 1))?;
            pads.push(m.broadcast_as((b, np))?.contiguous()?);
        }
        let (_, l) = inp.lang_tokens.dims2()?;
        let ids = inp
            .lang_tokens
            .to_device(dev)?
            .to_dtype(DType::U32)?
            .flatten_all()?;
        let width = self.cfg.paligemma.width;
        // transformers' GemmaTextScaledWordEmbedding: scale = sqrt(width) as a float32 buffer.
        let scale = (width as f32).sqrt() as f64;
        let lang = (self
            .embed_tokens
            .index_select(&ids, 0)?
            .reshape((b, l, width))?
            * scale)?;
        embs.push(lang);
        pads.push(inp.lang_masks.to_device(dev)?.to_dtype(DType::F32)?);
        let embs = Tensor::cat(&embs, 1)?;
        let pad_masks = Tensor::cat(&pads, 1)?;
        let att_masks = pad_masks.zeros_like()?;
        Ok(Embedded {
            embs,
            pad_masks,
            att_masks,
        })
    }

    /// Sinusoidal time embedding (`create_sinusoidal_pos_embedding`): `[sin(2πt/p), cos(2πt/p)]`
    /// over periods geometric from `min_period` to `max_period`, in f64, cast to the model dtype.
    fn time_embedding(&self, time: &Tensor) -> Result<Tensor> {
        let dim = self.cfg.action_expert.width;
        let half = dim / 2;
        let t: Vec<f64> = time.to_dtype(DType::F64)?.to_vec1()?;
        let (lo, hi) = (self.cfg.min_period, self.cfg.max_period);
        let mut out = Vec::with_capacity(t.len() * dim);
        for &ti in &t {
            let args: Vec<f64> = (0..half)
                .map(|i| {
                    let frac = if half > 1 {
                        i as f64 / (half - 1) as f64
                    } else {
                        0.0
                    };
                    let period = lo * (hi / lo).powf(frac);
                    (1.0 / period) * 2.0 * std::f64::consts::PI * ti
                })
                .collect();
            out.extend(args.iter().map(|a| a.sin() as f32));
            out.extend(args.iter().map(|a| a.cos() as f32));
        }
        Ok(Tensor::from_vec(out, (t.len(), dim), self.device())?.to_dtype(self.head_dtype())?)
    }

    /// `embed_suffix`: the state token, then one token per action step from the noisy actions
    /// and the time. Att masks `[1, 1, 0, …]`: state and actions are two causal blocks.
    pub fn embed_suffix(&self, state: &Tensor, x_t: &Tensor, time: &Tensor) -> Result<Embedded> {
        let (b, chunk, _) = x_t.dims3()?;
        let state = self.pad_last(state, self.cfg.max_state_dim, "state")?;
        let state_emb = self.state_proj.forward(&state)?.unsqueeze(1)?;
        let x_t = x_t.to_device(self.device())?.to_dtype(self.head_dtype())?;
        let action_emb = self.action_in_proj.forward(&x_t)?;
        let w = self.cfg.action_expert.width;
        let time_emb = self
            .time_embedding(time)?
            .unsqueeze(1)?
            .broadcast_as((b, chunk, w))?;
        let at = Tensor::cat(&[&action_emb, &time_emb.contiguous()?], D::Minus1)?;
        let at = self.action_time_mlp_in.forward(&at)?;
        let at = self
            .action_time_mlp_out
            .forward(&candle_nn::ops::silu(&at)?)?;
        let embs = Tensor::cat(&[&state_emb, &at], 1)?.to_dtype(self.dtype())?;
        let dev = self.device();
        let pad_masks = Tensor::ones((b, 1 + chunk), DType::F32, dev)?;
        let mut att = vec![0f32; 1 + chunk];
        att[0] = 1.0;
        att[1] = 1.0;
        let att_masks = Tensor::from_vec(att, 1 + chunk, dev)?
            .broadcast_as((b, 1 + chunk))?
            .contiguous()?;
        Ok(Embedded {
            embs,
            pad_masks,
            att_masks,
        })
    }

    /// `PI0Pytorch.forward`: the per-element flow-matching loss for given noise and time `[B]`.
    pub fn forward_train(
        &self,
        inp: &Pi0Inputs,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<TrainOutput> {
        let prefix = self.embed_prefix(inp)?;
        self.forward_train_with(&prefix, &inp.state, actions, noise, time, None)
    }

    /// [`Self::forward_train`] from an embedded prefix, with an optional [`PrefixHook`]: the
    /// [`TrainStack`] run straight through.
    pub fn forward_train_with(
        &self,
        prefix: &Embedded,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<TrainOutput> {
        let stack = self.train_stack(prefix, state, actions, noise, time)?;
        let (mut p, mut s) = (prefix.embs.clone(), stack.suffix.embs.clone());
        for l in 0..stack.num_layers() {
            (p, s) = stack.layer(l, &p, &s, hook)?;
        }
        let (v_t, loss) = stack.head(&s)?;
        Ok(TrainOutput {
            loss,
            x_t: stack.x_t,
            v_t,
            suffix: stack.suffix,
        })
    }

    /// The training forward up to the layers: noised actions `x_t = t·ε + (1 − t)·a`, the target
    /// velocity `u_t = ε − a`, the embedded suffix and the joint mask and positions
    /// (`PI0Pytorch.forward`).
    pub fn train_stack(
        &self,
        prefix: &Embedded,
        state: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<TrainStack<'_>> {
        let actions = self.pad_last(actions, self.cfg.max_action_dim, "actions")?;
        let noise = self.pad_last(noise, self.cfg.max_action_dim, "noise")?;
        if actions.dims() != noise.dims() || actions.rank() != 3 {
            bail_input!(
                "actions {:?} and noise {:?} must both be [B, chunk, action_dim]",
                actions.dims(),
                noise.dims()
            );
        }
        let t = time
            .to_device(self.device())?
            .to_dtype(self.head_dtype())?
            .reshape((time.elem_count(), 1, 1))?;
        let x_t = (t.broadcast_mul(&noise)? + (1.0 - &t)?.broadcast_mul(&actions)?)?;
        let u_t = (&noise - &actions)?;
        let suffix = self.embed_suffix(state, &x_t, time)?;
        let pad = Tensor::cat(&[&prefix.pad_masks, &suffix.pad_masks], 1)?;
        let att = Tensor::cat(&[&prefix.att_masks, &suffix.att_masks], 1)?;
        let mask = additive_mask(&att_2d(&pad, &att)?)?;
        let positions = (pad.cumsum(1)? - 1.0)?;
        Ok(TrainStack {
            pi0: self,
            ctx: self.layer_context(&positions, &mask)?,
            u_t,
            chunk: actions.dim(1)?,
            x_t,
            suffix,
        })
    }

    /// The prefix pass: embeds the observation and fills the KV cache. Returns the cache and the
    /// prefix pad mask `[B, Lp]`.
    pub fn prefix_cache(&self, inp: &Pi0Inputs) -> Result<(KvCache, Tensor)> {
        self.prefix_cache_with(&self.embed_prefix(inp)?, None)
    }

    /// [`Self::prefix_cache`] from an embedded prefix, with an optional [`PrefixHook`].
    pub fn prefix_cache_with(
        &self,
        prefix: &Embedded,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<(KvCache, Tensor)> {
        let mask = additive_mask(&att_2d(&prefix.pad_masks, &prefix.att_masks)?)?;
        let positions = (prefix.pad_masks.cumsum(1)? - 1.0)?;
        let (_, _, cache) = self.run_layers(
            Some(prefix.embs.clone()),
            None,
            PassInputs {
                positions: &positions,
                mask: &mask,
                cache: None,
                record: true,
                hook,
            },
        )?;
        Ok((cache.expect("recorded"), prefix.pad_masks.clone()))
    }

    /// `denoise_step`: the velocity at `(x_t, t)` from an expert-only pass against the cache.
    pub fn denoise_step(
        &self,
        cache: &KvCache,
        prefix_pad: &Tensor,
        state: &Tensor,
        x_t: &Tensor,
        time: &Tensor,
    ) -> Result<Tensor> {
        let suffix = self.embed_suffix(state, x_t, time)?;
        let (b, ls) = suffix.pad_masks.dims2()?;
        let lp = prefix_pad.dim(1)?;
        let prefix_2d = prefix_pad
            .ne(0f32)?
            .unsqueeze(1)?
            .broadcast_as((b, ls, lp))?;
        let suffix_2d = att_2d(&suffix.pad_masks, &suffix.att_masks)?;
        let mask = additive_mask(&Tensor::cat(&[&prefix_2d.contiguous()?, &suffix_2d], 2)?)?;
        let offsets = prefix_pad.sum_keepdim(1)?;
        let positions = (suffix.pad_masks.cumsum(1)?.broadcast_add(&offsets)? - 1.0)?;
        let (_, out, _) = self.run_layers(
            None,
            Some(suffix.embs),
            PassInputs {
                positions: &positions,
                mask: &mask,
                cache: Some(cache),
                record: false,
                hook: None,
            },
        )?;
        let out = out.expect("suffix stream present");
        let chunk = x_t.dim(1)?;
        let last = out.narrow(1, ls - chunk, chunk)?;
        Ok(self
            .action_out_proj
            .forward(&last.to_dtype(self.head_dtype())?)?)
    }

    /// `sample_actions`: Euler integration from `noise` (x at t = 1) to t = 0 in `num_steps`
    /// steps (default: the config's), reusing one prefix KV cache.
    pub fn sample_actions(
        &self,
        inp: &Pi0Inputs,
        noise: &Tensor,
        num_steps: Option<usize>,
    ) -> Result<SampleOutput> {
        let (cache, prefix_pad) = self.prefix_cache(inp)?;
        self.denoise(&cache, &prefix_pad, &inp.state, noise, num_steps)
    }

    /// The Euler loop of [`Self::sample_actions`] against a filled prefix cache.
    pub fn denoise(
        &self,
        cache: &KvCache,
        prefix_pad: &Tensor,
        state: &Tensor,
        noise: &Tensor,
        num_steps: Option<usize>,
    ) -> Result<SampleOutput> {
        let steps = num_steps.unwrap_or(self.cfg.num_inference_steps);
        if steps == 0 {
            bail_input!("num_steps must be positive");
        }
        let noise = self.pad_last(noise, self.cfg.max_action_dim, "noise")?;
        let state = &state.to_device(self.device())?;
        let b = noise.dim(0)?;
        let dt = -1.0f64 / steps as f64;
        let mut x = noise.to_dtype(DType::F32)?;
        let mut velocities = Vec::with_capacity(steps);
        for k in 0..steps {
            // t_k is a float32 tensor in the official loop: 1 + k·dt rounded to f32.
            let t = (1.0 + k as f64 * dt) as f32;
            // On the host: the time embedding is computed there (in f64), so a device copy would
            // only cost a round trip and a synchronisation per step.
            let time = Tensor::from_vec(vec![t; b], b, &Device::Cpu)?;
            let v = self.denoise_step(
                cache,
                prefix_pad,
                state,
                &x.to_dtype(self.head_dtype())?,
                &time,
            )?;
            x = (x + (&v * dt)?)?;
            velocities.push(v);
        }
        Ok(SampleOutput {
            actions: x,
            velocities,
        })
    }
}
