//! Scaled dot-product attention: [`sdpa`] (unmasked, PyTorch's
//! `F.scaled_dot_product_attention`; composed products in bounded query chunks, or on the CPU
//! in f32 for inference the blocked kernel) and [`attention_cpu`] (that blocked inference
//! kernel, optionally with an additive [`CpuMask`]: GEMMs per block of query rows on one thread
//! each, the unnormalised softmax in place between them).

use candle_core::{DType, Result, Tensor};

use super::bf16_gemm::PackedBf16;
use super::gemm::{gemm_f32, Mat};
use super::kernels::f32_slice;
use super::softmax::{
    masked_softmax_row_exp_simd, normalize_row, softmax_last_dim, softmax_last_dim_inplace,
    softmax_row_exp_simd,
};
use super::{is_cpu_f32, tracked};

/// Largest score block (elements) one attention step materialises on the CPU: query rows are
/// processed in chunks whose `[B, H, rows, Nk]` scores stay small enough (16 MiB in f32) for the
/// allocator to reuse, instead of faulting in fresh pages for a full `N×N` matrix per head every
/// call.
const MAX_SCORE_ELEMS: usize = 4 << 20;

/// The same bound on an accelerator (256 MiB of f32 scores): there every chunk costs kernel
/// launches and memory is plentiful, so VGGT-1B's global attention over two views takes 2 chunks.
const MAX_SCORE_ELEMS_ACCEL: usize = 64 << 20;

/// The dtype attention's softmax runs in: f32, or f64 for an f64 model.
pub(crate) fn softmax_dtype(dtype: DType) -> DType {
    if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

/// `softmax(q·kᵀ·scale)·v` without a mask (PyTorch `F.scaled_dot_product_attention`), for
/// q `[B, H, Nq, D]`, k/v `[B, H, Nk, D]`. The scale is folded into q; softmax is taken in f32.
pub fn sdpa(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<Tensor> {
    let (b, h, nq, _) = q.dims4()?;
    let nk = k.dim(2)?;
    let q = (q * scale)?;
    if !tracked(&[&q, k, v]) && [&q, k, v].into_iter().all(is_cpu_f32) {
        return attention_cpu(&q, k, v, None);
    }
    let kt = k.t()?;
    let max_elems = if q.device().is_cpu() {
        MAX_SCORE_ELEMS
    } else {
        MAX_SCORE_ELEMS_ACCEL
    };
    let rows_per_chunk = (max_elems / (b * h * nk).max(1)).max(1);
    let attend = |q: &Tensor| -> Result<Tensor> {
        // f32 softmax for f32 and the half types; an f64 model keeps f64 (gradient checks).
        let scores = q.matmul(&kt)?;
        let scores = scores.to_dtype(softmax_dtype(scores.dtype()))?;
        let p = if scores.track_op() {
            softmax_last_dim(&scores)?
        } else {
            softmax_last_dim_inplace(scores)?
        };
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

/// Bytes of scores one task of [`attention_cpu`] keeps: a block of query rows against every
/// key. Each block's two GEMM calls re-pack k and v into the GEMM's panels, so fewer, larger
/// blocks win until the block leaves the cache between the products. On the VGGT mid row
/// (2 views, 2,748 keys in global attention; whole aggregator, 2 interleaved runs each, median of
/// 3 calls) 1 MiB took 1,693–1,768 ms, 2 MiB 1,600–1,620 ms and 4 MiB 1,598–1,686 ms; in
/// global attention alone (6 heads × 2,748²) 256 KiB took 106–109 ms, 1 MiB 86–91 ms and 2 MiB
/// 82–88 ms, with PyTorch's SDPA at 83–85 ms.
const SCORE_BLOCK_BYTES: usize = 2 << 20;

/// The additive mask of [`attention_cpu`]: `[B, 1, Lq, Lk]` f32, broadcast over the heads, with
/// the scale applied to the scores before it is added (`softmax(s·scale + mask)`).
pub struct CpuMask<'a> {
    pub mask: &'a Tensor,
    pub scale: f32,
}

/// Attention's inference path on the CPU (f32): q `[B, KV, G·Lq, D]` (G query heads per kv head
/// stacked along the rows, as π0's grouped attention folds them; G = 1 for plain multi-head),
/// k/v `[B, KV, Lk, D]`; returns `[B, KV, G·Lq, Dv]`. Without a mask q comes already scaled
/// ([`sdpa`]). Per head and block of query rows: `S = q·kᵀ` into a per-thread buffer, the
/// unnormalised (masked) softmax `exp(S − max)` in place, `exp(S)·v` into the output, whose rows
/// are then divided by the softmax sums (dv multiplications per row instead of Lk). The blocks
/// are independent rayon tasks and each product runs on one thread, so both cores stay busy
/// without the GEMM's own fan-out, and
/// no score block larger than `SCORE_BLOCK_BYTES` is written (VGGT's global attention over two
/// views wrote 16 MiB chunks that left the cache between the products). The same products and
/// softmax as the composed path, reassociated in two places: the GEMM's blocking (its summation
/// order) and the normalisation applied after the sum `Σⱼ eⱼ·vⱼ` rather than to each `eⱼ`.
///
/// Under [`super::set_cpu_bf16_products`] both products round their operands to bf16 (f32 sums).
pub fn attention_cpu(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<CpuMask>) -> Result<Tensor> {
    attention_cpu_in(q, k, v, mask, super::cpu_bf16_products())
}

/// [`attention_cpu`] with its products in bf16 or f32 as `bf16` says.
fn attention_cpu_in(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<CpuMask>,
    bf16: bool,
) -> Result<Tensor> {
    use rayon::prelude::*;
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    let (b, h, nq, d) = q.dims4()?;
    let nk = k.dim(2)?;
    let dv = v.dim(3)?;
    if k.dims() != [b, h, nk, d] || v.dims() != [b, h, nk, dv] {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} do not fit [B, H, N, D]",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    let mask = match mask {
        Some(m) => {
            let (mb, one, lq, lk) = m.mask.dims4()?;
            if mb != b || one != 1 || lk != nk || lq == 0 || nq % lq != 0 {
                candle_core::bail!(
                    "attention: mask {:?} does not fit scores [{b}, {h}, {nq}, {nk}]",
                    m.mask.dims()
                );
            }
            Some((m.mask.contiguous()?, lq, m.scale))
        }
        None => None,
    };
    let mut out = vec![0f32; b * h * nq * dv];
    if nk == 0 || nq == 0 {
        return Tensor::from_vec(out, (b, h, nq, dv), q.device());
    }
    let rows = (SCORE_BLOCK_BYTES / 4 / nk).clamp(8, nq.max(8));
    {
        let (qs, ql) = q.storage_and_layout();
        let (ks, kl) = k.storage_and_layout();
        let (vs, vl) = v.storage_and_layout();
        let ms = mask.as_ref().map(|(t, _, _)| t.storage_and_layout());
        fn cpu(s: &candle_core::Storage) -> Result<&candle_core::CpuStorage> {
            match s {
                candle_core::Storage::Cpu(s) => Ok(s),
                _ => candle_core::bail!("attention: CPU tensors expected"),
            }
        }
        let (qd, kd, vd) = (
            f32_slice(cpu(&qs)?, ql, "attention")?,
            f32_slice(cpu(&ks)?, kl, "attention")?,
            f32_slice(cpu(&vs)?, vl, "attention")?,
        );
        let masked = match (&mask, &ms) {
            (Some((_, lq, scale)), Some((s, l))) => {
                Some((f32_slice(cpu(s)?, l, "attention")?, *lq, *scale))
            }
            _ => None,
        };
        out.par_chunks_mut(nq * dv)
            .enumerate()
            .for_each(|(head, out_head)| {
                let qh = &qd[head * nq * d..][..nq * d];
                let kh = &kd[head * nk * d..][..nk * d];
                let vh = &vd[head * nk * dv..][..nk * dv];
                let products = HeadProducts::new(kh, vh, (nk, d, dv), bf16);
                out_head
                    .par_chunks_mut(rows * dv)
                    .enumerate()
                    .for_each_init(
                        || (vec![0f32; rows * nk], vec![0f32; rows], Vec::new()),
                        |(scores, inv, scratch), (blk, out_blk)| {
                            let m = out_blk.len() / dv;
                            let r0 = blk * rows;
                            let s = &mut scores[..m * nk];
                            products.scores(&qh[r0 * d..][..m * d], m, s, scratch);
                            // exp(S - max) in place and 1/Σ per row, applied to the output
                            // rows (dv wide) instead of the score rows (nk wide).
                            let inv = &mut inv[..m];
                            match masked {
                                Some((md, lq, scale)) => {
                                    // Row r of this head is query r mod Lq of batch head / KV.
                                    let mb = &md[(head / h) * lq * nk..][..lq * nk];
                                    for (i, row) in s.chunks_exact_mut(nk).enumerate() {
                                        let qi = (r0 + i) % lq;
                                        inv[i] = masked_softmax_row_exp_simd(
                                            row,
                                            &mb[qi * nk..][..nk],
                                            scale,
                                        );
                                    }
                                }
                                None => {
                                    for (i, row) in s.chunks_exact_mut(nk).enumerate() {
                                        inv[i] = softmax_row_exp_simd(row);
                                    }
                                }
                            }
                            // out[m, dv] = exp(S)[m, nk] · vh[nk, dv], then row i × inv[i].
                            products.values(s, m, out_blk, scratch);
                            for (row, &inv) in out_blk.chunks_exact_mut(dv).zip(inv.iter()) {
                                normalize_row(row, inv);
                            }
                        },
                    );
            });
    }
    Tensor::from_vec(out, (b, h, nq, dv), q.device())
}

/// One head's operands of [`attention_cpu`]'s two products: k `[nk, d]` and v `[nk, dv]` as
/// they are (f32 GEMMs), or packed for bf16 products ([`super::set_cpu_bf16_products`]: k and
/// vᵀ rounded to bf16 once per head, for all its blocks, as `torch.autocast` rounds SDPA's
/// operands; the scores, softmax and normalisation stay f32).
enum HeadProducts<'a> {
    F32 {
        kh: &'a [f32],
        vh: &'a [f32],
        dims: (usize, usize, usize),
    },
    Bf16 {
        k: PackedBf16,
        vt: PackedBf16,
    },
}

impl<'a> HeadProducts<'a> {
    /// bf16 where asked and the CPU has the kernel, else f32; `dims` = (nk, d, dv).
    fn new(kh: &'a [f32], vh: &'a [f32], dims: (usize, usize, usize), bf16: bool) -> Self {
        let (nk, d, dv) = dims;
        if bf16 {
            let mut vt = vec![0f32; dv * nk];
            for (j, row) in vh.chunks_exact(dv).enumerate() {
                for (c, &x) in row.iter().enumerate() {
                    vt[c * nk + j] = x;
                }
            }
            if let (Some(k), Some(vt)) = (
                PackedBf16::pack(kh, nk, d, None),
                PackedBf16::pack(&vt, dv, nk, None),
            ) {
                return HeadProducts::Bf16 { k, vt };
            }
        }
        HeadProducts::F32 { kh, vh, dims }
    }

    /// `s [m, nk] = q [m, d] · kᵀ` on this thread.
    fn scores(&self, q: &[f32], m: usize, s: &mut [f32], scratch: &mut Vec<u32>) {
        match self {
            HeadProducts::Bf16 { k, .. } => k.matmul_serial_into(q, m, s, scratch),
            &HeadProducts::F32 {
                kh,
                dims: (nk, d, _),
                ..
            } => {
                // k's rows as the columns of the right operand.
                let (q, kt) = (Mat::new(q, d, 1), Mat::new(kh, 1, d));
                gemm_f32(m, nk, d, s, nk, q, kt);
            }
        }
    }

    /// `out [m, dv] = p [m, nk] · v` on this thread.
    fn values(&self, p: &[f32], m: usize, out: &mut [f32], scratch: &mut Vec<u32>) {
        match self {
            HeadProducts::Bf16 { vt, .. } => vt.matmul_serial_into(p, m, out, scratch),
            &HeadProducts::F32 {
                vh,
                dims: (nk, _, dv),
                ..
            } => {
                let (p, v) = (Mat::new(p, nk, 1), Mat::new(vh, dv, 1));
                gemm_f32(m, dv, nk, out, dv, p, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::max_abs;
    use candle_core::Device;

    /// The bf16 products (k and vᵀ packed per head) against the f32 composed products, unmasked
    /// over several blocks and grouped with a mask: within bf16 rounding, and really rounded.
    #[test]
    fn bf16_cpu_attention_stays_within_bf16_rounding() {
        if !crate::nn::bf16_gemm::available() {
            eprintln!("skipped: this CPU has no AVX512-BF16");
            return;
        }
        let dev = Device::Cpu;
        let q = (Tensor::randn(0f32, 1f32, (1, 2, 300, 16), &dev).unwrap() * 0.25).unwrap();
        let k = Tensor::randn(0f32, 1f32, (1, 2, 9000, 16), &dev).unwrap();
        let v = Tensor::randn(0f32, 1f32, (1, 2, 9000, 24), &dev).unwrap();
        let want = attention_cpu_in(&q, &k, &v, None, false).unwrap();
        let err = max_abs(&attention_cpu_in(&q, &k, &v, None, true).unwrap(), &want);
        assert!(err > 1e-6 && err < 2e-2, "unmasked: {err}");
        let q = Tensor::randn(0f32, 1f32, (2, 2, 15, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1f32, (2, 2, 7, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1f32, (2, 2, 7, 8), &dev).unwrap();
        let allowed = Tensor::randn(0f32, 1f32, (2, 1, 5, 7), &dev)
            .unwrap()
            .ge(-0.5)
            .unwrap();
        let mask = crate::pi0::additive_mask(&allowed.to_dtype(DType::F32).unwrap()).unwrap();
        let run = |bf16| {
            let m = CpuMask {
                mask: &mask,
                scale: 0.35,
            };
            attention_cpu_in(&q, &k, &v, Some(m), bf16).unwrap()
        };
        let err = max_abs(&run(true), &run(false));
        assert!(err > 1e-6 && err < 5e-2, "masked: {err}");
    }

    #[test]
    fn blocked_cpu_attention_matches_the_composed_products() {
        let dev = Device::Cpu;
        let composed = |q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<(&Tensor, usize, f64)>| {
            let s = q.matmul(&k.t().unwrap()).unwrap();
            let s = match mask {
                Some((m, g, scale)) => {
                    // Rows are G query heads of Lq rows each: repeat the mask G times.
                    let m = Tensor::cat(&vec![m; g], 2).unwrap();
                    (s * scale).unwrap().broadcast_add(&m).unwrap()
                }
                None => s,
            };
            candle_nn::ops::softmax_last_dim(&s)
                .unwrap()
                .matmul(v)
                .unwrap()
        };
        // Unmasked, several query blocks (9000 keys: 8 rows per block, the last one short).
        let q = Tensor::randn(0f32, 0.3f32, (1, 2, 20, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1f32, (1, 2, 9000, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1f32, (1, 2, 9000, 5), &dev).unwrap();
        let err = max_abs(
            &attention_cpu(&q, &k, &v, None).unwrap(),
            &composed(&q, &k, &v, None),
        );
        assert!(err < 1e-5, "unmasked: {err}");
        // Grouped (3 query heads per kv head, Lq 5) with a mask per batch entry.
        let q = Tensor::randn(0f32, 1f32, (2, 2, 15, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1f32, (2, 2, 7, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1f32, (2, 2, 7, 8), &dev).unwrap();
        let allowed = Tensor::randn(0f32, 1f32, (2, 1, 5, 7), &dev)
            .unwrap()
            .ge(-0.5)
            .unwrap();
        let mask = crate::pi0::additive_mask(&allowed.to_dtype(DType::F32).unwrap()).unwrap();
        let got = attention_cpu(
            &q,
            &k,
            &v,
            Some(CpuMask {
                mask: &mask,
                scale: 0.35,
            }),
        )
        .unwrap();
        let err = max_abs(
            &got,
            &composed(&q, &k, &v, Some((&mask, 3, 0.35f32 as f64))),
        );
        assert!(err < 1e-5, "masked: {err}");
        // A mask that does not fit is an error naming it.
        let bad = mask.narrow(2, 0, 4).unwrap();
        let e = attention_cpu(
            &q,
            &k,
            &v,
            Some(CpuMask {
                mask: &bad,
                scale: 1.0,
            }),
        )
        .unwrap_err();
        assert!(e.to_string().contains("mask [2, 1, 4, 7]"), "{e}");
    }
}
