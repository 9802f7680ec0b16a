//! OpenVLA-OFT (moojink/openvla-oft, `prismatic/extern/hf/modeling_prismatic.py`
//! `OpenVLAForActionPrediction` with the L1-regression head, as finetune.py's
//! `run_forward_pass` and `predict_action` run it for LIBERO). The policy in one reading:
//!
//! 1. [`Oft::vision_features`]: each image's 6 channels go DINOv2 (0..3) and SigLIP (3..6)
//!    (`vit.rs`); their patch tokens are concatenated channel-wise, images on the token axis.
//! 2. [`Oft::embed`]: `[embed(BOS), projector(patches), proprio token, embed(ids[1:])]`, with
//!    the action slots' embeddings multiplied by 0 (`heads.rs`).
//! 3. The bidirectional Llama (`llama.rs`) over that sequence, one pass for the whole chunk
//!    (parallel decoding).
//! 4. The hidden states one position before each action slot → the L1 action head →
//!    normalized actions `[B, chunk, ACTION_DIM]`; `stats.rs` un-normalizes them.
//!
//! StrataVLA's Geometry Adapters enter through the Llama's layer hook (decoder layers
//! {4, 15, 24} in the paper), with the image-patch rows ([`Oft::image_token_mask`]) as queries.

mod config;
mod heads;
mod images;
mod llama;
mod loading;
mod prompt;
mod stats;
mod vit;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::VarBuilder;

pub use config::{tokens, LlamaConfig, OftActionConfig, OftConfig, VitConfig};
pub use heads::{ActionHead, Projector, ProprioProjector};
pub use images::{center_crop, policy_image};
pub use llama::Llama;
pub use loading::{
    is_oft_folder, OftCheckpointFiles, OpenVlaConfig, ACTION_HEAD, PROPRIO_PROJECTOR,
};
pub use prompt::OftPromptTokenizer;
pub use stats::{Bounds, OftNormStats};
pub use vit::Vit;

use crate::error::bail_input;
use crate::pi0::PrefixHook;
use crate::Result;

/// One batch for the VLA: `pixel_values` `[B, 6 · num_images, H, W]` (per image the
/// DINO-normalized then the SigLIP-normalized RGB, [`pixel_values`]), token ids `[B, L]`, their
/// attention mask `[B, L]` (1 = token, 0 = right padding) and the normalized proprio
/// `[B, PROPRIO_DIM]` when the config uses it.
#[derive(Debug, Clone)]
pub struct OftInputs {
    pub pixel_values: Tensor,
    pub input_ids: Tensor,
    pub attention_mask: Tensor,
    pub proprio: Option<Tensor>,
}

/// Both backbones' patch tokens `[B, num_images, P, D_·]` and their fusion `[B, num_images·P,
/// D_dino + D_siglip]` (`PrismaticVisionBackbone.forward`).
#[derive(Debug, Clone)]
pub struct VisionFeatures {
    pub dino: Tensor,
    pub siglip: Tensor,
    pub fused: Tensor,
}

/// What the Llama gets: embeddings `[B, S, D]`, attention mask `[B, S]`, and the projected
/// patches `[B, num_images·P, D]` and proprio token `[B, D]` inside them.
#[derive(Debug, Clone)]
pub struct Embedded {
    pub embeds: Tensor,
    pub attention_mask: Tensor,
    pub projected_patches: Tensor,
    pub proprio_token: Option<Tensor>,
}

/// One forward pass (training or inference) with its intermediates.
#[derive(Debug, Clone)]
pub struct OftForward {
    pub vision: VisionFeatures,
    pub embedded: Embedded,
    /// `hidden_states[-1]` `[B, S, D]` (after the final norm).
    pub last_hidden: Tensor,
    /// finetune.py's `all_actions_mask` over `labels[:, 1:]`, `[B, L − 1]` u8.
    pub action_positions: Tensor,
    /// The action head's input `[B, chunk · ACTION_DIM, D]`.
    pub actions_hidden: Tensor,
    /// `[B, chunk, ACTION_DIM]`, normalized.
    pub normalized_actions: Tensor,
}

/// finetune.py's L1 losses: the whole chunk, its first step and the rest.
#[derive(Debug, Clone)]
pub struct L1Losses {
    pub loss: Tensor,
    pub curr_action: Tensor,
    pub next_actions: Tensor,
}

/// The OFT policy: Prismatic VLA (`vision_backbone`, `projector`, `language_model`) plus the
/// separately stored `action_head` and `proprio_projector`.
#[derive(Debug, Clone)]
pub struct Oft {
    featurizer: Vit,
    fused_featurizer: Vit,
    projector: Projector,
    llm: Llama,
    proprio_projector: Option<ProprioProjector>,
    action_head: ActionHead,
    cfg: OftConfig,
}

impl Oft {
    /// `vb` is scoped at the root of the official names (`vision_backbone.…`,
    /// `action_head.model.…`, `proprio_projector.…`).
    pub fn new(cfg: &OftConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Self::build(cfg, vb)
    }

    fn build(cfg: &OftConfig, vb: VarBuilder) -> Result<Self> {
        Self::build_split(cfg, vb.clone(), vb)
    }

    /// The VLA's modules from `vla`, the two heads from `heads` (the released checkpoints keep
    /// them in separate files).
    fn build_split(cfg: &OftConfig, vb: VarBuilder, heads: VarBuilder) -> Result<Self> {
        let d = cfg.text_config.hidden_size;
        let a = &cfg.action;
        let vision = vb.pp("vision_backbone");
        Ok(Self {
            featurizer: Vit::load(&cfg.featurizer, vision.pp("featurizer"))?,
            fused_featurizer: Vit::load(&cfg.fused_featurizer, vision.pp("fused_featurizer"))?,
            projector: Projector::load(cfg.vision_dim(), d, vb.pp("projector"))?,
            llm: Llama::load(&cfg.text_config, vb.pp("language_model.model"))?,
            proprio_projector: a
                .use_proprio
                .then(|| ProprioProjector::load(a.proprio_dim, d, heads.pp(PROPRIO_PROJECTOR)))
                .transpose()?,
            action_head: ActionHead::load(
                d,
                a.action_dim,
                a.num_actions_chunk,
                a.num_head_blocks,
                heads.pp(ACTION_HEAD),
            )?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &OftConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        self.llm.device()
    }

    pub fn dtype(&self) -> DType {
        self.llm.dtype()
    }

    /// Step 1: both backbones on every image (`PrismaticVisionBackbone.forward`).
    pub fn vision_features(&self, pixel_values: &Tensor) -> Result<VisionFeatures> {
        let n = self.cfg.action.num_images_in_input;
        let (b, c, h, w) = pixel_values.dims4()?;
        if c != 6 * n {
            bail_input!(
                "pixel_values have {c} channels; {n} images need {} (DINO + SigLIP RGB each)",
                6 * n
            );
        }
        let size = self.cfg.featurizer.img_size;
        if (h, w) != (size, size) {
            bail_input!("pixel_values are {h}x{w}; the backbones take {size}x{size}");
        }
        let x = pixel_values
            .to_dtype(self.dtype())?
            .reshape((b * n, 6, h, w))?;
        let run = |vit: &Vit, start: usize| -> Result<Tensor> {
            let out = vit.forward(&x.narrow(1, start, 3)?.contiguous()?)?;
            let (_, p, d) = out.dims3()?;
            Ok(out.reshape((b, n, p, d))?)
        };
        let dino = run(&self.featurizer, 0)?;
        let siglip = run(&self.fused_featurizer, 3)?;
        let p = dino.dim(2)?;
        let fused = Tensor::cat(&[&dino, &siglip], D::Minus1)?.reshape((b, n * p, ()))?;
        Ok(VisionFeatures {
            dino,
            siglip,
            fused,
        })
    }

    /// Step 2: the Llama's input (`_process_action_masks`, `_process_proprio_features`,
    /// `_build_multimodal_attention`): action slots (`action_slots` `[B, L]`, 1 = action
    /// token) get zero embeddings; BOS, then the projected patches and the proprio token, then
    /// the rest of the ids.
    pub fn embed(
        &self,
        inputs: &OftInputs,
        vision: &VisionFeatures,
        action_slots: &Tensor,
    ) -> Result<Embedded> {
        let (b, l) = inputs.input_ids.dims2()?;
        if inputs.attention_mask.dims() != [b, l] || action_slots.dims() != [b, l] {
            bail_input!(
                "input_ids {:?}, attention_mask {:?} and the action slots {:?} differ in shape",
                inputs.input_ids.dims(),
                inputs.attention_mask.dims(),
                action_slots.dims()
            );
        }
        if l < 2 {
            bail_input!("input_ids hold {l} token(s); OFT needs BOS and a prompt");
        }
        let projected = self.projector.forward(&vision.fused)?;
        let proprio_token = self.proprio_token(inputs.proprio.as_ref(), b)?;
        let patches = match &proprio_token {
            Some(t) => Tensor::cat(&[&projected, &t.unsqueeze(1)?], 1)?,
            None => projected.clone(),
        };
        let ids = inputs.input_ids.to_dtype(DType::U32)?;
        let keep = (1.0 - action_slots.to_dtype(self.dtype())?)?.unsqueeze(D::Minus1)?;
        let tokens = self.llm.embed(&ids)?.broadcast_mul(&keep)?;
        let embeds = Tensor::cat(
            &[
                &tokens.narrow(1, 0, 1)?,
                &patches,
                &tokens.narrow(1, 1, l - 1)?,
            ],
            1,
        )?;
        let mask = inputs.attention_mask.to_dtype(DType::U8)?;
        let ones = Tensor::ones((b, patches.dim(1)?), DType::U8, mask.device())?;
        let attention_mask = Tensor::cat(
            &[&mask.narrow(1, 0, 1)?, &ones, &mask.narrow(1, 1, l - 1)?],
            1,
        )?;
        Ok(Embedded {
            embeds,
            attention_mask,
            projected_patches: projected,
            proprio_token,
        })
    }

    fn proprio_token(&self, proprio: Option<&Tensor>, b: usize) -> Result<Option<Tensor>> {
        match (&self.proprio_projector, proprio) {
            (Some(pp), Some(x)) => {
                let want = self.cfg.action.proprio_dim;
                if x.dims() != [b, want] {
                    bail_input!("proprio {:?}, expected [{b}, {want}]", x.dims());
                }
                Ok(Some(pp.forward(&x.to_dtype(self.dtype())?)?))
            }
            (Some(_), None) => bail_input!("this OFT model uses proprio, and none was given"),
            (None, Some(_)) => bail_input!("proprio given to an OFT model without use_proprio"),
            (None, None) => Ok(None),
        }
    }

    /// `[B, S]` u8 marking the image-patch rows of the Llama sequence (positions
    /// `1 .. 1 + num_images · P`; not BOS, not the proprio token): the rows StrataVLA's
    /// adapters may change.
    pub fn image_token_mask(&self, b: usize, s: usize) -> Result<Tensor> {
        let n = self.cfg.action.num_images_in_input * self.cfg.patches_per_image();
        if s < 1 + n {
            bail_input!("a sequence of {s} positions cannot hold {n} image patches");
        }
        let row: Vec<u8> = (0..s).map(|i| u8::from(i >= 1 && i <= n)).collect();
        let row = Tensor::from_vec(row, (1, s), self.device())?;
        Ok(row.broadcast_as((b, s))?.contiguous()?)
    }

    /// Steps 1–4 on `inputs` whose `labels` `[B, L]` (i64) mark the action slots (labels
    /// above `ACTION_TOKEN_BEGIN_IDX` among the first `chunk · ACTION_DIM` non-ignored ones):
    /// finetune.py's `run_forward_pass` without the loss. `hook` sees every decoder layer's
    /// output.
    pub fn forward(
        &self,
        inputs: &OftInputs,
        labels: &Tensor,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<OftForward> {
        self.decode(self.prepare(inputs, labels)?, hook)
    }

    /// Steps 1–2: the action slots, the vision features and the Llama's input. StrataVLA's
    /// router reads the embeddings before [`Self::decode`] runs.
    pub fn prepare(&self, inputs: &OftInputs, labels: &Tensor) -> Result<Prepared> {
        let slots = self.action_slots(labels)?;
        let vision = self.vision_features(&inputs.pixel_values)?;
        let embedded = self.embed(inputs, &vision, &slots.mask)?;
        Ok(Prepared {
            slots,
            vision,
            embedded,
        })
    }

    /// Steps 3–4: the bidirectional Llama (with `hook` after each layer) and the action head.
    pub fn decode(&self, prepared: Prepared, hook: Option<&dyn PrefixHook>) -> Result<OftForward> {
        let Prepared {
            slots,
            vision,
            embedded,
        } = prepared;
        let last_hidden = self
            .llm
            .forward(&embedded.embeds, &embedded.attention_mask, hook)?;
        let actions_hidden = self.gather_action_hidden(&last_hidden, &slots.positions)?;
        let normalized_actions = self.action_head.forward(&actions_hidden)?;
        let (b, l) = slots.mask.dims2()?;
        Ok(OftForward {
            vision,
            embedded,
            last_hidden,
            action_positions: slots.mask.narrow(1, 1, l - 1)?.reshape((b, l - 1))?,
            actions_hidden,
            normalized_actions,
        })
    }

    /// The Llama's input embeddings of `ids` `[B, L]` (StrataVLA's router reads the prompt's).
    pub fn embed_tokens(&self, ids: &Tensor) -> Result<Tensor> {
        Ok(self.llm.embed(&ids.to_dtype(DType::U32)?)?)
    }

    /// `predict_action` for a batch of prompts (ids from BOS through `Out:`, each with its own
    /// length; the empty token 29871 is appended when absent): the action slots and STOP are
    /// appended, prompts are right padded, and [`Self::forward`] runs. Returns the normalized
    /// actions; [`OftNormStats::unnormalize_actions`] maps them to the robot's units.
    pub fn predict_action(
        &self,
        prompts: &[Vec<u32>],
        pixel_values: &Tensor,
        proprio: Option<&Tensor>,
        hook: Option<&dyn PrefixHook>,
    ) -> Result<OftForward> {
        let (inputs, labels) = self.action_prompt(prompts, pixel_values, proprio)?;
        self.forward(&inputs, &labels, hook)
    }

    /// `_prepare_input_for_action_prediction` + `_prepare_labels_for_action_prediction`, batched
    /// with right padding (`pad_token_id`).
    pub fn action_prompt(
        &self,
        prompts: &[Vec<u32>],
        pixel_values: &Tensor,
        proprio: Option<&Tensor>,
    ) -> Result<(OftInputs, Tensor)> {
        use config::tokens::*;
        if prompts.is_empty() {
            bail_input!("no prompts");
        }
        let pad = self.cfg.pad_token_id();
        let vocab = self.cfg.text_config.vocab_size;
        let n_act = self.cfg.action.num_action_tokens();
        let mut rows = Vec::with_capacity(prompts.len());
        for (i, p) in prompts.iter().enumerate() {
            if p.is_empty() {
                bail_input!("prompt {i} is empty (it must start with BOS)");
            }
            if let Some(t) = p.iter().find(|&&t| t as usize >= vocab) {
                bail_input!("prompt {i} holds token id {t}, outside the vocabulary of {vocab}");
            }
            rows.push(action_sequence(
                p,
                std::iter::repeat_n(ACTION_PLACEHOLDER, n_act).collect(),
                vec![ACTION_LABEL; n_act],
            ));
        }
        let (input_ids, attention_mask, labels) = right_pad(&rows, pad, self.device())?;
        let inputs = OftInputs {
            pixel_values: pixel_values.clone(),
            input_ids,
            attention_mask,
            proprio: proprio.cloned(),
        };
        Ok((inputs, labels))
    }

    /// finetune.py's L1 losses against ground-truth normalized actions `[B, chunk, ACTION_DIM]`.
    pub fn l1_losses(&self, predicted: &Tensor, actions: &Tensor) -> Result<L1Losses> {
        if predicted.dims() != actions.dims() {
            bail_input!(
                "actions {:?} do not match the predicted chunk {:?}",
                actions.dims(),
                predicted.dims()
            );
        }
        let actions = actions.to_dtype(predicted.dtype())?;
        let err = (predicted - actions)?.abs()?;
        let chunk = err.dim(1)?;
        let next = if chunk > 1 {
            err.narrow(1, 1, chunk - 1)?.mean_all()?
        } else {
            Tensor::zeros((), err.dtype(), err.device())?
        };
        Ok(L1Losses {
            loss: err.mean_all()?,
            curr_action: err.narrow(1, 0, 1)?.mean_all()?,
            next_actions: next,
        })
    }

    /// The action slots of `labels` (`get_current_action_mask | get_next_actions_mask`): per
    /// row, among the first `chunk · ACTION_DIM` labels that are not ignored, those above
    /// `ACTION_TOKEN_BEGIN_IDX`. Every row must have exactly `chunk · ACTION_DIM`.
    fn action_slots(&self, labels: &Tensor) -> Result<ActionSlots> {
        use config::tokens::{ACTION_TOKEN_BEGIN_IDX, IGNORE_INDEX};
        let (b, l) = labels.dims2()?;
        let want = self.cfg.action.num_action_tokens();
        let rows = labels.to_dtype(DType::I64)?.to_vec2::<i64>()?;
        let mut mask = vec![0u8; b * l];
        let mut positions = Vec::with_capacity(b * want);
        for (r, row) in rows.iter().enumerate() {
            let mut counted = 0;
            let mut found = 0;
            for (k, &label) in row.iter().enumerate() {
                if label != IGNORE_INDEX {
                    counted += 1;
                }
                if (1..=want).contains(&counted) && label > ACTION_TOKEN_BEGIN_IDX {
                    mask[r * l + k] = 1;
                    found += 1;
                    positions.push(k);
                }
            }
            if found != want {
                bail_input!(
                    "labels row {r} marks {found} action slots; this OFT model decodes {want} \
                     ({} steps × {} dims)",
                    self.cfg.action.num_actions_chunk,
                    self.cfg.action.action_dim
                );
            }
            if positions[r * want] == 0 {
                bail_input!("labels row {r} marks position 0 (BOS) as an action slot");
            }
        }
        Ok(ActionSlots {
            mask: Tensor::from_vec(mask, (b, l), self.device())?,
            positions,
        })
    }

    /// `last_hidden_states[:, NUM_PATCHES:-1][mask]`: for label index `k` of an action slot,
    /// the hidden state at sequence position `NUM_PATCHES + k − 1` (one before the slot's own).
    fn gather_action_hidden(&self, last: &Tensor, positions: &[usize]) -> Result<Tensor> {
        let (b, s, d) = last.dims3()?;
        let np = self.cfg.num_patches();
        let want = self.cfg.action.num_action_tokens();
        let index: Vec<u32> = positions
            .iter()
            .enumerate()
            .map(|(j, &k)| ((j / want) * s + np + k - 1) as u32)
            .collect();
        let index = Tensor::from_vec(index, b * want, last.device())?;
        Ok(last
            .reshape((b * s, d))?
            .index_select(&index, 0)?
            .reshape((b, want, d))?)
    }
}

/// finetune.py's training sequence for one sample (`RLDSBatchTransform` + the collator): the
/// prompt ids (BOS through `Out:`), then the empty token 29871, the `chunk · ACTION_DIM` action
/// tokens of the normalized actions (step-major; [`action_token_ids`]) and STOP; labels are
/// `IGNORE_INDEX` on the prompt and the empty token, the action ids on the slots, STOP on STOP.
pub fn training_tokens(prompt: &[u32], normalized_actions: &[f32]) -> (Vec<u32>, Vec<i64>) {
    let actions = action_token_ids(normalized_actions);
    let labels = actions.iter().map(|&t| t as i64).collect();
    action_sequence(prompt, actions, labels)
}

/// OFT's sequence around the action slots: the prompt, the empty token 29871 (unless the
/// prompt ends with it), the slots' ids and labels, STOP; labels `IGNORE_INDEX` before the
/// slots and STOP on STOP.
fn action_sequence(prompt: &[u32], slots: Vec<u32>, slot_labels: Vec<i64>) -> (Vec<u32>, Vec<i64>) {
    use config::tokens::*;
    let mut ids = prompt.to_vec();
    if ids.last() != Some(&EMPTY) {
        ids.push(EMPTY);
    }
    let mut labels = vec![IGNORE_INDEX; ids.len()];
    ids.extend(slots);
    labels.extend(slot_labels);
    ids.push(STOP);
    labels.push(STOP as i64);
    (ids, labels)
}

/// Rows of `(ids, labels)` right padded to one length, as finetune.py's collator does: ids with
/// `pad`, labels with `IGNORE_INDEX`, attention mask 0 on padding. Returns `input_ids` `[B, L]`
/// u32, `attention_mask` `[B, L]` u8 and `labels` `[B, L]` i64.
pub fn right_pad(
    rows: &[(Vec<u32>, Vec<i64>)],
    pad: u32,
    dev: &Device,
) -> Result<(Tensor, Tensor, Tensor)> {
    use config::tokens::IGNORE_INDEX;
    let Some(l) = rows.iter().map(|(ids, _)| ids.len()).max() else {
        bail_input!("no sequences to pad");
    };
    let b = rows.len();
    let (mut ids, mut labels, mut mask) = (Vec::new(), Vec::new(), Vec::new());
    for (i, lab) in rows {
        let fill = l - i.len();
        ids.extend(i.iter().copied().chain(std::iter::repeat_n(pad, fill)));
        labels.extend(
            lab.iter()
                .copied()
                .chain(std::iter::repeat_n(IGNORE_INDEX, fill)),
        );
        mask.extend(std::iter::repeat_n(1u8, i.len()).chain(std::iter::repeat_n(0, fill)));
    }
    Ok((
        Tensor::from_vec(ids, (b, l), dev)?,
        Tensor::from_vec(mask, (b, l), dev)?,
        Tensor::from_vec(labels, (b, l), dev)?,
    ))
}

/// `ActionTokenizer.__call__` (`prismatic/vla/action_tokenizer.py`, 256 bins): the token of
/// each normalized action value, `32000 − digitize(clip(a, −1, 1), linspace(−1, 1, 256))`
/// (ids 31744..=31999; `32000` is the Llama-2 vocabulary before padding).
pub fn action_token_ids(normalized_actions: &[f32]) -> Vec<u32> {
    const BINS: usize = 256;
    const VOCAB: u32 = 32_000;
    let edges: Vec<f64> = (0..BINS)
        .map(|i| -1.0 + 2.0 * i as f64 / (BINS - 1) as f64)
        .collect();
    normalized_actions
        .iter()
        .map(|&a| {
            let a = (a as f64).clamp(-1.0, 1.0);
            // np.digitize(right=False): the number of edges <= a.
            let bin = edges.partition_point(|&e| e <= a) as u32;
            VOCAB - bin
        })
        .collect()
}

/// What [`Oft::prepare`] hands to [`Oft::decode`].
#[derive(Debug, Clone)]
pub struct Prepared {
    slots: ActionSlots,
    pub vision: VisionFeatures,
    pub embedded: Embedded,
}

/// Action slots of a label batch: the `[B, L]` u8 mask and, row by row, the label indices.
#[derive(Debug, Clone)]
struct ActionSlots {
    mask: Tensor,
    positions: Vec<usize>,
}

/// Prismatic's image processor for one backbone pair at native size (`resize-naive` is the
/// identity there): uint8 RGB images `[B, num_images, H, W, 3]` → `pixel_values`
/// `[B, 6 · num_images, H, W]`, per image `(x/255 − mean)/std` with ImageNet statistics for
/// DINOv2 and 0.5/0.5 for SigLIP.
pub fn pixel_values(images: &Tensor) -> Result<Tensor> {
    const DINO: ([f32; 3], [f32; 3]) = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]);
    const SIGLIP: ([f32; 3], [f32; 3]) = ([0.5; 3], [0.5; 3]);
    let (b, n, h, w, c) = images.dims5()?;
    if c != 3 || images.dtype() != DType::U8 {
        bail_input!(
            "images must be uint8 [B, num_images, H, W, 3], got {:?} {:?}",
            images.dtype(),
            images.dims()
        );
    }
    let x = (images.to_dtype(DType::F32)? / 255.0)?.permute((0, 1, 4, 2, 3))?;
    let norm = |(mean, std): ([f32; 3], [f32; 3])| -> Result<Tensor> {
        let dev = images.device();
        let m = Tensor::from_vec(mean.to_vec(), (1, 1, 3, 1, 1), dev)?;
        let s = Tensor::from_vec(std.to_vec(), (1, 1, 3, 1, 1), dev)?;
        Ok(x.broadcast_sub(&m)?.broadcast_div(&s)?)
    };
    Ok(Tensor::cat(&[norm(DINO)?, norm(SIGLIP)?], 2)?.reshape((b, 6 * n, h, w))?)
}
