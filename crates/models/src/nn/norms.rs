//! LayerNorm and RMSNorm over the last dim. Each dispatches on [`Tensor::track_op`]: candle's
//! fused inference kernel when nothing is tracked, the fused f32 CPU training ops of
//! `fused_norms` for tracked f32 CPU inputs, else a differentiable composition of primitive
//! ops. The tests in `nn/mod.rs` check all three against each other and by finite differences.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::{fused_norms, is_cpu_f32, tracked};

/// PyTorch `nn.LayerNorm` over the last dim, computed in f32 for f32 and half-precision models
/// (as the official code does under autocast); an f64 model keeps f64 (gradient checks).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?.to_dtype(norm_dtype(vb.dtype()))?,
            bias: vb.get(dim, "bias")?.to_dtype(norm_dtype(vb.dtype()))?,
            eps: eps as f32,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let up = self.weight.dtype();
        layer_norm(&x.to_dtype(up)?, &self.weight, &self.bias, self.eps)?.to_dtype(dtype)
    }
}

/// f32, or f64 for an f64 model.
fn norm_dtype(dtype: DType) -> DType {
    if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

/// `(x − mean) / sqrt(var + eps) · w + b` over the last dim (population variance, PyTorch
/// `F.layer_norm`).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    if !tracked(&[x, weight, bias]) {
        return candle_nn::ops::layer_norm(&x.contiguous()?, weight, bias, eps);
    }
    if [x, weight, bias].into_iter().all(is_cpu_f32) {
        return fused_norms::layer_norm(x, weight, bias, eps);
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let centered = x.broadcast_sub(&mean)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    centered
        .broadcast_div(&(var + eps as f64)?.sqrt()?)?
        .broadcast_mul(weight)?
        .broadcast_add(bias)
}

/// `x · rsqrt(mean(x²) + eps) · scale` over the last dim.
pub fn rms_norm(x: &Tensor, scale: &Tensor, eps: f32) -> Result<Tensor> {
    if !tracked(&[x, scale]) {
        return candle_nn::ops::rms_norm(&x.contiguous()?, scale, eps);
    }
    if is_cpu_f32(x) && is_cpu_f32(scale) {
        return fused_norms::rms_norm(x, scale, eps);
    }
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps as f64)?.sqrt()?)?
        .broadcast_mul(scale)
}
