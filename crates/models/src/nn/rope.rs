//! Rotate-half rotary position embedding ([`rope`]), dispatched like the norms: candle's fused
//! kernel for inference, `fused_norms`' f32 CPU op (with its backward) for training, else a
//! differentiable composition; half-precision inputs are rotated in f32.

use candle_core::{Result, Tensor, D};

use super::{compute_dtype, fused_norms, is_cpu_f32, tracked};

/// Rotate-half RoPE (`candle_nn::rotary_emb::rope`): x `[B, H, L, D]`, cos/sin `[B, L, D/2]` or
/// `[L, D/2]`. Half-precision `x` is rotated in f32 and cast back, as openpi's `_apply_rope` does
/// (and VGGT under autocast, whose q/k come out of the f32 q/k LayerNorm): rounding the tables
/// and the products to bf16 would blur positions.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let up = compute_dtype(x.dtype());
    if up != x.dtype() {
        let (cos, sin) = (cos.to_dtype(up)?, sin.to_dtype(up)?);
        return rope(&x.to_dtype(up)?, &cos, &sin)?.to_dtype(x.dtype());
    }
    if !tracked(&[x, cos, sin]) {
        return candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin);
    }
    if [x, cos, sin].into_iter().all(is_cpu_f32) && !tracked(&[cos, sin]) {
        return fused_norms::rope(x, cos, sin);
    }
    let full = |t: &Tensor| -> Result<Tensor> {
        let t = Tensor::cat(&[t, t], D::Minus1)?;
        match t.rank() {
            2 => t.unsqueeze(0)?.unsqueeze(0),
            _ => t.unsqueeze(1),
        }
    };
    let half = x.dim(D::Minus1)? / 2;
    let rotated = Tensor::cat(
        &[
            &x.narrow(D::Minus1, half, half)?.neg()?,
            &x.narrow(D::Minus1, 0, half)?,
        ],
        D::Minus1,
    )?;
    x.broadcast_mul(&full(cos)?)? + rotated.broadcast_mul(&full(sin)?)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::max_abs;
    use candle_core::{DType, Device};

    #[test]
    fn half_precision_rope_rotates_in_f32() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1f32, (1, 2, 5, 8), &dev).unwrap();
        let angles = Tensor::randn(0f32, 3f32, (5, 4), &dev).unwrap();
        let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
        for dt in [DType::F16, DType::BF16] {
            let xh = x.to_dtype(dt).unwrap();
            let got = rope(&xh, &cos, &sin).unwrap();
            assert_eq!(got.dtype(), dt);
            let want = rope(&xh.to_dtype(DType::F32).unwrap(), &cos, &sin)
                .unwrap()
                .to_dtype(dt)
                .unwrap();
            let err = max_abs(
                &got.to_dtype(DType::F32).unwrap(),
                &want.to_dtype(DType::F32).unwrap(),
            );
            assert_eq!(err, 0.0, "{dt:?}");
        }
    }
}
