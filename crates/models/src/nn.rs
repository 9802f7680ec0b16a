//! Inference layers shared by the models. These use candle's fused kernels (layer norm, softmax),
//! which record no backward pass in candle 0.11: they are for frozen / inference paths only.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// `y = x·Wᵀ + b` as one 2-D GEMM over all leading dims (candle's `Linear` would run one GEMM per
/// batch entry against a broadcast weight).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// Loads `weight` [out, in] and, if `bias`, `bias` [out] (PyTorch `nn.Linear` names).
    pub fn load(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = if bias {
            Some(vb.get(out_dim, "bias")?)
        } else {
            None
        };
        Ok(Self::new(weight, bias))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        let y = x.reshape((rows, in_dim))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims.to_vec();
        *out.last_mut().unwrap() = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// PyTorch `nn.LayerNorm` over the last dim, computed in f32 whatever the model dtype (as the
/// official code does under autocast).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?.to_dtype(DType::F32)?,
            bias: vb.get(dim, "bias")?.to_dtype(DType::F32)?,
            eps: eps as f32,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let y = candle_nn::ops::layer_norm(
            &x.to_dtype(DType::F32)?.contiguous()?,
            &self.weight,
            &self.bias,
            self.eps,
        )?;
        y.to_dtype(dtype)
    }
}

/// Largest score block (elements) one attention step materialises: query rows are processed in
/// chunks whose `[B, H, rows, Nk]` scores stay small enough (8 MiB in f32) for the allocator to
/// reuse, instead of faulting in fresh pages for a full `N×N` matrix per head every call.
const MAX_SCORE_ELEMS: usize = 2 << 20;

/// `softmax(q·kᵀ·scale)·v` without a mask (PyTorch `F.scaled_dot_product_attention`), for
/// q [B,H,Nq,D], k/v [B,H,Nk,D]. The scale is folded into q; softmax is taken in f32.
pub fn sdpa(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<Tensor> {
    let (b, h, nq, _) = q.dims4()?;
    let nk = k.dim(2)?;
    let q = (q * scale)?;
    let kt = k.t()?;
    let rows_per_chunk = (MAX_SCORE_ELEMS / (b * h * nk).max(1)).max(1);
    let attend = |q: &Tensor| -> Result<Tensor> {
        let scores = q.matmul(&kt)?;
        let p = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?;
        p.to_dtype(v.dtype())?.matmul(v)
    };
    if nq <= rows_per_chunk {
        return attend(&q);
    }
    let mut chunks = Vec::with_capacity(nq.div_ceil(rows_per_chunk));
    let mut start = 0;
    while start < nq {
        let len = rows_per_chunk.min(nq - start);
        chunks.push(attend(&q.narrow(2, start, len)?)?);
        start += len;
    }
    Tensor::cat(&chunks, 2)
}
