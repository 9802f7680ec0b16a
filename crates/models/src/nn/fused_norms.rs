//! RMSNorm, LayerNorm and rotate-half RoPE for training on the CPU in f32: one op forward and
//! one or two backward, each a row-parallel pass. candle's fused kernels for these record no
//! backward, and the composed forms ([`super::rms_norm`] and its siblings off the CPU) cost
//! five to seven ops forward, each a fresh buffer, and about twice that backward, with
//! single-threaded reductions for the weight gradients. The formulas are the usual ones; the
//! tests in `nn/mod.rs` check them against the composed f64 forms, whose gradients are checked by
//! finite differences.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::kernels::{f32_slice, MAP_CHUNK};

/// Rows of `dim` per parallel task: about [`MAP_CHUNK`] elements.
fn rows_per_task(dim: usize) -> usize {
    (MAP_CHUNK / dim.max(1)).max(1)
}

/// A fresh `[rows, dim]` buffer filled row by row by `f(row index, out row)`, rows in parallel.
fn map_rows(rows: usize, dim: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = vec![0f32; rows * dim];
    if dim > 0 {
        let per = rows_per_task(dim);
        out.par_chunks_mut(per * dim)
            .enumerate()
            .for_each(|(task, block)| {
                for (i, row) in block.chunks_exact_mut(dim).enumerate() {
                    f(task * per + i, row);
                }
            });
    }
    out
}

/// `Σ_rows f(row)` for a `width`-wide accumulator: partial sums over blocks of rows in
/// parallel, added in block order.
pub(super) fn sum_rows(
    rows: usize,
    dim: usize,
    width: usize,
    f: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let per = rows_per_task(dim);
    let partial: Vec<Vec<f32>> = (0..rows.div_ceil(per))
        .into_par_iter()
        .map(|task| {
            let mut acc = vec![0f32; width];
            for row in task * per..((task + 1) * per).min(rows) {
                f(row, &mut acc);
            }
            acc
        })
        .collect();
    let mut total = vec![0f32; width];
    for p in &partial {
        for (t, &v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 8;
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn sum(a: &[f32]) -> f32 {
    const LANES: usize = 8;
    let mut acc = [0f32; LANES];
    let c = a.chunks_exact(LANES);
    let tail: f32 = c.remainder().iter().sum();
    for x in c {
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `1 / sqrt(mean(x²) + eps)`.
fn rms_inv(x: &[f32], eps: f32) -> f32 {
    1.0 / (dot(x, x) / x.len() as f32 + eps).sqrt()
}

/// `(mean, 1 / sqrt(var + eps))` with the population variance.
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = sum(x) / n;
    let var = x.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// The last dim and the number of rows of a contiguous input.
fn rows_of(l: &Layout) -> (usize, usize) {
    let dim = *l.dims().last().unwrap_or(&1);
    (l.shape().elem_count() / dim.max(1), dim)
}

fn check_width(op: &str, what: &str, got: usize, dim: usize) -> Result<()> {
    if got != dim {
        candle_core::bail!("{op}: {what} of {got} for rows of {dim}");
    }
    Ok(())
}

/// `x · rsqrt(mean(x²) + eps) · scale` with its backward (x and scale).
pub(super) fn rms_norm(x: &Tensor, scale: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&scale.contiguous()?, RmsNorm { eps })
}

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let s = f32_slice(s2, l2, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "scale", s.len(), dim)?;
        let y = map_rows(rows, dim, |r, out| {
            let x = &x[r * dim..][..dim];
            let inv = rms_inv(x, self.eps);
            for ((o, &v), &w) in out.iter_mut().zip(x).zip(s) {
                *o = v * inv * w;
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = if x.track_op() {
            Some(x.apply_op3_no_bwd(scale, &g, &RmsNormGradInput { eps: self.eps })?)
        } else {
            None
        };
        let ds = if scale.track_op() {
            Some(x.apply_op2_no_bwd(&g, &RmsNormGradScale { eps: self.eps })?)
        } else {
            None
        };
        Ok((dx, ds))
    }
}

/// `dx = r·s⊙g − x·r³·(Σ g⊙s⊙x)/D` with `r = rsqrt(mean(x²) + eps)`.
struct RmsNormGradInput {
    eps: f32,
}

impl CustomOp3 for RmsNormGradInput {
    fn name(&self) -> &'static str {
        "rms-norm-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let s = f32_slice(s2, l2, self.name())?;
        let g = f32_slice(s3, l3, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "scale", s.len(), dim)?;
        check_width(self.name(), "gradient", g.len(), x.len())?;
        let dx = map_rows(rows, dim, |r, out| {
            let (x, g) = (&x[r * dim..][..dim], &g[r * dim..][..dim]);
            let inv = rms_inv(x, self.eps);
            let gs: f32 = g.iter().zip(s).zip(x).map(|((&g, &s), &x)| g * s * x).sum();
            let k = inv * inv * inv * gs / dim as f32;
            for (((o, &x), &g), &s) in out.iter_mut().zip(x).zip(g).zip(s) {
                *o = inv * s * g - x * k;
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `ds = Σ_rows g⊙x·r`.
struct RmsNormGradScale {
    eps: f32,
}

impl CustomOp2 for RmsNormGradScale {
    fn name(&self) -> &'static str {
        "rms-norm-grad-scale"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "gradient", g.len(), x.len())?;
        let ds = sum_rows(rows, dim, dim, |r, acc| {
            let (x, g) = (&x[r * dim..][..dim], &g[r * dim..][..dim]);
            let inv = rms_inv(x, self.eps);
            for ((a, &x), &g) in acc.iter_mut().zip(x).zip(g) {
                *a += g * x * inv;
            }
        });
        Ok((CpuStorage::F32(ds), dim.into()))
    }
}

/// `(x − mean) · rsqrt(var + eps) · w + b` with its backward (x, w and b).
pub(super) fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNorm { eps },
    )
}

struct LayerNorm {
    eps: f32,
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let b = f32_slice(s3, l3, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "weight", w.len(), dim)?;
        check_width(self.name(), "bias", b.len(), dim)?;
        let y = map_rows(rows, dim, |r, out| {
            let x = &x[r * dim..][..dim];
            let (mean, inv) = moments(x, self.eps);
            for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(w).zip(b) {
                *o = (v - mean) * inv * w + b;
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = if x.track_op() {
            Some(x.apply_op3_no_bwd(w, &g, &LayerNormGradInput { eps: self.eps })?)
        } else {
            None
        };
        let (dw, db) = if w.track_op() || b.track_op() {
            // Rows 0 and 1 of one [2, D] pass: Σ g⊙x̂ and Σ g.
            let both = x.apply_op2_no_bwd(&g, &LayerNormGradAffine { eps: self.eps })?;
            (
                w.track_op().then(|| both.get(0)).transpose()?,
                b.track_op().then(|| both.get(1)).transpose()?,
            )
        } else {
            (None, None)
        };
        Ok((dx, dw, db))
    }
}

/// `dx = r·(u − mean(u) − x̂·mean(u⊙x̂))` with `u = g⊙w`, `x̂ = (x − mean)·r`.
struct LayerNormGradInput {
    eps: f32,
}

impl CustomOp3 for LayerNormGradInput {
    fn name(&self) -> &'static str {
        "layer-norm-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let w = f32_slice(s2, l2, self.name())?;
        let g = f32_slice(s3, l3, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "weight", w.len(), dim)?;
        check_width(self.name(), "gradient", g.len(), x.len())?;
        let n = dim as f32;
        let dx = map_rows(rows, dim, |r, out| {
            let (x, g) = (&x[r * dim..][..dim], &g[r * dim..][..dim]);
            let (mean, inv) = moments(x, self.eps);
            let (mut su, mut sux) = (0f32, 0f32);
            for ((&x, &g), &w) in x.iter().zip(g).zip(w) {
                let u = g * w;
                su += u;
                sux += u * (x - mean) * inv;
            }
            let (mu, mux) = (su / n, sux / n);
            for (((o, &x), &g), &w) in out.iter_mut().zip(x).zip(g).zip(w) {
                *o = inv * (g * w - mu - (x - mean) * inv * mux);
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// `[Σ_rows g⊙x̂, Σ_rows g]` as one `[2, D]` tensor.
struct LayerNormGradAffine {
    eps: f32,
}

impl CustomOp2 for LayerNormGradAffine {
    fn name(&self) -> &'static str {
        "layer-norm-grad-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        let (rows, dim) = rows_of(l1);
        check_width(self.name(), "gradient", g.len(), x.len())?;
        let both = sum_rows(rows, dim, 2 * dim, |r, acc| {
            let (x, g) = (&x[r * dim..][..dim], &g[r * dim..][..dim]);
            let (mean, inv) = moments(x, self.eps);
            let (dw, db) = acc.split_at_mut(dim);
            for (((dw, db), &x), &g) in dw.iter_mut().zip(db.iter_mut()).zip(x).zip(g) {
                *dw += g * (x - mean) * inv;
                *db += g;
            }
        });
        Ok((CpuStorage::F32(both), (2, dim).into()))
    }
}

/// Rotate-half RoPE `x·cos + rotate_half(x)·sin` with its backward: the rotation's transpose
/// is the rotation by the opposite angle, so `dx = rope(g, cos, −sin)`. x `[B, H, L, D]`,
/// cos/sin `[L, D/2]` or `[B, L, D/2]` (not differentiated: they come from positions).
pub(super) fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&cos.contiguous()?, &sin.contiguous()?, Rope)
}

struct Rope;

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        "rope"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, self.name())?;
        let cos = f32_slice(s2, l2, self.name())?;
        let sin = f32_slice(s3, l3, self.name())?;
        let (b, h, l, d) = l1.shape().dims4()?;
        let half = d / 2;
        let per_batch = match l2.dims() {
            [tl, th] if *tl == l && *th == half => false,
            [tb, tl, th] if *tb == b && *tl == l && *th == half => true,
            other => candle_core::bail!(
                "rope: cos {other:?} does not fit x [{b}, {h}, {l}, {d}] ([L, D/2] or [B, L, D/2])"
            ),
        };
        if l3.dims() != l2.dims() || d % 2 != 0 {
            candle_core::bail!(
                "rope: sin {:?} against cos {:?}, D = {d}",
                l3.dims(),
                l2.dims()
            );
        }
        let y = map_rows(b * h * l, d, |r, out| {
            let pos = r % l;
            let t = if per_batch {
                (r / (h * l)) * l + pos
            } else {
                pos
            };
            let (c, s) = (&cos[t * half..][..half], &sin[t * half..][..half]);
            let x = &x[r * d..][..d];
            let (x1, x2) = x.split_at(half);
            let (o1, o2) = out.split_at_mut(half);
            for i in 0..half {
                o1[i] = x1[i] * c[i] - x2[i] * s[i];
                o2[i] = x2[i] * c[i] + x1[i] * s[i];
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() {
            Some(g.contiguous()?.apply_op3_no_bwd(cos, &sin.neg()?, &Rope)?)
        } else {
            None
        };
        Ok((dx, None, None))
    }
}
