//! Softmax over the last dim: the differentiable [`softmax_last_dim`] (a fused f32 CPU op with
//! its own backward when tracked), [`masked_softmax`] (scale, additive mask and softmax as one
//! op, for training), the in-place inference kernel [`softmax_last_dim_inplace`], and the
//! vectorised row kernels they share with the blocked CPU attention (`softmax_row_exp` and its
//! masked form leave the normalisation to the caller).

use candle_core::{DType, Result, Tensor, D};

use super::is_cpu_f32;
use super::kernels::{exp_f32, f32_slice, simd_dispatch};

/// Softmax over the last dim. A tracked f32 CPU tensor goes through one fused op that records
/// its own backward (`dx = y ⊙ (g − Σ g ⊙ y)`): the composed form costs five ops forward and
/// their backward, each a fresh score-sized buffer, the largest tensors of a training step. The
/// composed form (elsewhere) subtracts a detached row max (a constant shift: the gradient is
/// unchanged).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if !x.track_op() {
        return candle_nn::ops::softmax_last_dim(x);
    }
    if is_cpu_f32(x) {
        return x.contiguous()?.apply_op1(SoftmaxLastDim);
    }
    let e = x
        .broadcast_sub(&x.max_keepdim(D::Minus1)?.detach())?
        .exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// Forward of the fused differentiable [`softmax_last_dim`] (the rows of [`softmax_rows`]).
struct SoftmaxLastDim;

impl candle_core::CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let mut y = f32_slice(s, l, self.name())?.to_vec();
        softmax_rows(&mut y, *l.dims().last().unwrap_or(&1));
        Ok((candle_core::CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &SoftmaxGrad { scale: None },
        )?))
    }
}

/// `dx = y ⊙ (g − Σ_row g ⊙ y)` per row of the last dim.
/// With `scale`, `dx · scale` (the backward of [`masked_softmax`]).
struct SoftmaxGrad {
    scale: Option<f32>,
}

impl candle_core::CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "softmax-last-dim-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let y = f32_slice(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        let dim = *l1.dims().last().unwrap_or(&1);
        let mut dx = vec![0f32; y.len()];
        if dim > 0 {
            dx.par_chunks_mut(dim)
                .zip(y.par_chunks(dim).zip(g.par_chunks(dim)))
                .for_each(|(dx, (y, g))| {
                    let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
                    for ((d, &y), &g) in dx.iter_mut().zip(y).zip(g) {
                        *d = y * (g - dot);
                    }
                    if let Some(k) = self.scale {
                        // candle's backward of `affine(k, 0)`: g·k + 0.
                        dx.iter_mut().for_each(|d| *d = *d * k + 0.0);
                    }
                });
        }
        Ok((candle_core::CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `softmax(scores · scale + mask)` over the last dim for training on the CPU (f32): scores
/// `[B, H, Lq, Lk]`, the additive mask `[B, 1, Lq, Lk]` (no gradient) broadcast over the heads.
/// One fused op with its own backward instead of four (scale, broadcast add, softmax, and the
/// backward of each, every one a fresh score-sized buffer); per element the same f32 operations
/// as that composition, so the same bits forward and backward. Elsewhere the composition runs.
pub fn masked_softmax(scores: &Tensor, mask: &Tensor, scale: f64) -> Result<Tensor> {
    if is_cpu_f32(scores) && is_cpu_f32(mask) {
        let (b, h, lq, lk) = scores.dims4()?;
        if mask.dims() == [b, 1, lq, lk] {
            let op = MaskedSoftmax {
                heads: h,
                scale: scale as f32,
            };
            return scores.contiguous()?.apply_op2(&mask.contiguous()?, op);
        }
    }
    softmax_last_dim(&(scores * scale)?.broadcast_add(mask)?)
}

struct MaskedSoftmax {
    heads: usize,
    scale: f32,
}

impl candle_core::CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "masked-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let mut y = f32_slice(s1, l1, self.name())?.to_vec();
        let mask = f32_slice(s2, l2, self.name())?;
        let dims = l1.dims();
        let (lq, lk) = (dims[2], dims[3]);
        if lk > 0 {
            let (heads, scale) = (self.heads, self.scale);
            y.par_chunks_mut(lk).enumerate().for_each(|(row, s)| {
                // Row `row` is (batch, head, query); its mask row is (batch, query).
                let (bi, qi) = (row / (heads * lq), row % lq);
                masked_softmax_row_simd(s, &mask[(bi * lq + qi) * lk..][..lk], scale);
            });
        }
        Ok((candle_core::CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _scores: &Tensor,
        _mask: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = SoftmaxGrad {
            scale: Some(self.scale),
        };
        Ok((
            Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &op)?),
            None,
        ))
    }
}

/// Softmax over the last dim of a contiguous f32 CPU tensor, in place (the score blocks of
/// [`super::sdpa`] are fresh, so no second buffer is needed), with a vectorised `exp`. Other
/// dtypes and devices fall back to candle's kernel. Inference only (no backward).
pub fn softmax_last_dim_inplace(x: Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || !x.device().is_cpu() || !x.is_contiguous() {
        return candle_nn::ops::softmax_last_dim(&x);
    }
    x.inplace_op1(&SoftmaxInplace)?;
    Ok(x)
}

struct SoftmaxInplace;

impl candle_core::InplaceOp1 for SoftmaxInplace {
    fn name(&self) -> &'static str {
        "softmax-last-dim-inplace"
    }

    fn cpu_fwd(
        &self,
        storage: &mut candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<()> {
        let candle_core::CpuStorage::F32(data) = storage else {
            candle_core::bail!("softmax-last-dim-inplace: f32 only");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("softmax-last-dim-inplace: input must be contiguous");
        };
        softmax_rows(&mut data[start..end], *layout.dims().last().unwrap_or(&1));
        Ok(())
    }
}

/// Softmax of every `dim`-long row of `data`, in place, rows in parallel.
fn softmax_rows(data: &mut [f32], dim: usize) {
    use rayon::prelude::*;
    if dim == 0 {
        return;
    }
    data.par_chunks_mut(dim).for_each(softmax_row_simd);
}

/// `row ← softmax(row · scale + mask)`.
#[inline(always)]
fn masked_softmax_row<const FMA: bool>(row: &mut [f32], mask: &[f32], scale: f32) {
    let inv = masked_softmax_row_exp::<FMA>(row, mask, scale);
    normalize_row(row, inv)
}

/// [`softmax_row_exp`] of `row · scale + mask`.
#[inline(always)]
fn masked_softmax_row_exp<const FMA: bool>(row: &mut [f32], mask: &[f32], scale: f32) -> f32 {
    for (s, &m) in row.iter_mut().zip(mask) {
        *s = *s * scale + m;
    }
    softmax_row_exp::<FMA>(row)
}

/// `row ← softmax(row)`.
#[inline(always)]
fn softmax_row<const FMA: bool>(row: &mut [f32]) {
    let inv = softmax_row_exp::<FMA>(row);
    normalize_row(row, inv)
}

#[inline(always)]
pub(super) fn normalize_row(row: &mut [f32], inv: f32) {
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Lanes of the reductions below: independent accumulators let the compiler vectorise them.
const LANES: usize = 16;

/// The unnormalised half of a softmax: `row ← exp(row − max)`, returning `1 / Σ row`, so
/// that a caller can apply the normalisation to something smaller than the row (attention
/// scales its output rows). A row with every score masked (-inf) becomes NaN, as PyTorch's
/// softmax gives.
#[inline(always)]
fn softmax_row_exp<const FMA: bool>(row: &mut [f32]) -> f32 {
    let mut maxes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (m, &v) in maxes.iter_mut().zip(c) {
            *m = if v > *m { v } else { *m };
        }
    }
    let mut max = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    max = maxes.iter().fold(max, |a, &b| a.max(b));
    if max == f32::NEG_INFINITY {
        // Every score masked: PyTorch returns NaN here; keep that behaviour visible.
        row.fill(f32::NAN);
        return 1.0;
    }
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (s, v) in sums.iter_mut().zip(c.iter_mut()) {
            *v = exp_f32::<FMA>(*v - max);
            *s += *v;
        }
    }
    let mut sum = 0f32;
    for v in chunks.into_remainder() {
        *v = exp_f32::<FMA>(*v - max);
        sum += *v;
    }
    sum += sums.iter().sum::<f32>();
    1.0 / sum
}

simd_dispatch!(
    /// [`softmax_row`] at the CPU's vector width.
    fn softmax_row_simd(row: &mut [f32]) => softmax_row
);
simd_dispatch!(
    /// [`softmax_row_exp`] at the CPU's vector width.
    pub(super) fn softmax_row_exp_simd(row: &mut [f32]) -> f32 => softmax_row_exp
);
simd_dispatch!(
    /// [`masked_softmax_row`] at the CPU's vector width.
    fn masked_softmax_row_simd(row: &mut [f32], mask: &[f32], scale: f32) => masked_softmax_row
);
simd_dispatch!(
    /// [`masked_softmax_row_exp`] at the CPU's vector width.
    pub(super) fn masked_softmax_row_exp_simd(row: &mut [f32], mask: &[f32], scale: f32) -> f32
        => masked_softmax_row_exp
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::test_mask;
    use candle_core::Device;

    #[test]
    fn masked_softmax_gives_the_bits_of_its_composition() {
        let dev = Device::Cpu;
        let s0 = Tensor::randn(0f32, 3f32, (2, 4, 3, 19), &dev).unwrap();
        let one = test_mask(19, DType::F32).unwrap();
        let mask = Tensor::cat(&[&one, &one], 0).unwrap();
        let r = Tensor::randn(0f32, 1f32, (2, 4, 3, 19), &dev).unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        let run = |fused: bool| {
            let s = candle_core::Var::from_tensor(&s0).unwrap();
            let y = if fused {
                masked_softmax(s.as_tensor(), &mask, 0.125).unwrap()
            } else {
                let scaled = (s.as_tensor() * 0.125).unwrap();
                softmax_last_dim(&scaled.broadcast_add(&mask).unwrap()).unwrap()
            };
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            (bits(&y), bits(g.get(&s).unwrap()))
        };
        let (y, dy) = run(true);
        let (y_ref, dy_ref) = run(false);
        assert_eq!(y, y_ref, "forward");
        assert_eq!(dy, dy_ref, "backward");
    }

    #[test]
    fn inplace_softmax_matches_candle() {
        // Row lengths around the lane width, plus -inf entries.
        for n in [1usize, 15, 16, 17, 100] {
            let x = Tensor::randn(0f32, 3f32, (3, 5, n), &Device::Cpu).unwrap();
            let want = candle_nn::ops::softmax_last_dim(&x).unwrap();
            let got = softmax_last_dim_inplace(x.copy().unwrap()).unwrap();
            let diff = (got - want).unwrap().abs().unwrap().flatten_all().unwrap();
            let diff = diff.max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-6, "n={n}: {diff}");
        }
        let x = Tensor::new(&[[0f32, f32::NEG_INFINITY, 1.0]], &Device::Cpu).unwrap();
        let got: Vec<f32> = softmax_last_dim_inplace(x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let e = 1f32.exp();
        assert!((got[0] - 1.0 / (1.0 + e)).abs() < 1e-6 && got[1] == 0.0);
    }
}
