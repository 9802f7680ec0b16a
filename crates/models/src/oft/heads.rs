//! The small modules around OFT's Llama: Prismatic's projector from fused patch features to the
//! LLM width (`PrismaticProjector`, `no-align+fused-gelu-mlp`), the proprio projector
//! (`prismatic/models/projectors.py` `ProprioProjector`) and the continuous action head
//! (`prismatic/models/action_heads.py` `L1RegressionActionHead` → `MLPResNet`). GELU is the
//! exact erf form throughout; the head's LayerNorms use eps 1e-5 (PyTorch's default).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use crate::nn::{gelu_erf, LayerNorm, Linear};

/// `projector`: `fc3(GELU(fc2(GELU(fc1(x)))))`, `fc1` 4× the vision width.
#[derive(Debug, Clone)]
pub struct Projector {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Projector {
    pub fn load(vision_dim: usize, llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let mid = 4 * vision_dim;
        Ok(Self {
            fc1: Linear::load(vision_dim, mid, true, vb.pp("fc1"))?,
            fc2: Linear::load(mid, llm_dim, true, vb.pp("fc2"))?,
            fc3: Linear::load(llm_dim, llm_dim, true, vb.pp("fc3"))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = gelu_erf(&self.fc1.forward(x)?)?;
        let x = gelu_erf(&self.fc2.forward(&x)?)?;
        self.fc3.forward(&x)
    }
}

/// `proprio_projector`: `fc2(GELU(fc1(proprio)))`, one LLM token.
#[derive(Debug, Clone)]
pub struct ProprioProjector {
    fc1: Linear,
    fc2: Linear,
}

impl ProprioProjector {
    pub fn load(proprio_dim: usize, llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            fc1: Linear::load(proprio_dim, llm_dim, true, vb.pp("fc1"))?,
            fc2: Linear::load(llm_dim, llm_dim, true, vb.pp("fc2"))?,
        })
    }

    /// `[B, proprio_dim]` → `[B, D]`.
    pub fn forward(&self, proprio: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2.forward(&gelu_erf(&self.fc1.forward(proprio)?)?)
    }
}

/// PyTorch `nn.LayerNorm`'s default eps, used by `MLPResNet`.
const HEAD_LAYER_NORM_EPS: f64 = 1e-5;

/// `MLPResNetBlock`: `x + ReLU(Linear(LayerNorm(x)))` (`ffn.0`, `ffn.1`).
#[derive(Debug, Clone)]
struct ResBlock {
    norm: LayerNorm,
    fc: Linear,
}

/// `action_head` (`L1RegressionActionHead.model`, an `MLPResNet`): the hidden states of one
/// chunk step's `ACTION_DIM` action slots, concatenated (`[B, chunk, ACTION_DIM · D]`) →
/// `fc1` → ReLU → residual blocks → `fc2` → normalized actions `[B, chunk, ACTION_DIM]`.
#[derive(Debug, Clone)]
pub struct ActionHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<ResBlock>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    action_dim: usize,
    chunk: usize,
}

impl ActionHead {
    /// `vb` is scoped at `action_head` (the keys below it are `model.*`); the hidden width is
    /// the LLM width (`L1RegressionActionHead(input_dim=llm_dim, hidden_dim=llm_dim, …)`).
    pub fn load(
        llm_dim: usize,
        action_dim: usize,
        chunk: usize,
        num_blocks: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let vb = vb.pp("model");
        let input = llm_dim * action_dim;
        let blocks = (0..num_blocks)
            .map(|i| {
                let b = vb.pp(format!("mlp_resnet_blocks.{i}.ffn"));
                Ok(ResBlock {
                    norm: LayerNorm::load(llm_dim, HEAD_LAYER_NORM_EPS, b.pp("0"))?,
                    fc: Linear::load(llm_dim, llm_dim, true, b.pp("1"))?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            layer_norm1: LayerNorm::load(input, HEAD_LAYER_NORM_EPS, vb.pp("layer_norm1"))?,
            fc1: Linear::load(input, llm_dim, true, vb.pp("fc1"))?,
            blocks,
            layer_norm2: LayerNorm::load(llm_dim, HEAD_LAYER_NORM_EPS, vb.pp("layer_norm2"))?,
            fc2: Linear::load(llm_dim, action_dim, true, vb.pp("fc2"))?,
            action_dim,
            chunk,
        })
    }

    /// `predict_action`: action-slot hidden states `[B, chunk · ACTION_DIM, D]` (step-major)
    /// → normalized actions `[B, chunk, ACTION_DIM]`.
    pub fn forward(&self, hidden: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, d) = hidden.dims3()?;
        if n != self.chunk * self.action_dim {
            candle_core::bail!(
                "action head: {n} action hidden states, expected {} × {}",
                self.chunk,
                self.action_dim
            );
        }
        let x = hidden.reshape((b, self.chunk, self.action_dim * d))?;
        let mut x = self.fc1.forward(&self.layer_norm1.forward(&x)?)?.relu()?;
        for block in &self.blocks {
            let y = block.fc.forward(&block.norm.forward(&x)?)?.relu()?;
            x = (x + y)?;
        }
        self.fc2.forward(&self.layer_norm2.forward(&x)?)
    }
}
