//! bf16 matrix products on the CPU (issue 16 §2): `y = x·Wᵀ + b` with x and W rounded to bf16
//! and every product summed in f32, through AVX512-BF16's `vdpbf16ps` (two bf16 products added
//! to an f32 lane per instruction: twice the multiply-adds of an f32 FMA of the same width).
//! candle 0.11's CPU matmul has no bf16 kernel (it widens to f32), and this CPU kind has
//! AVX512-BF16 but no AMX, so the kernel is written here: no library, run-time detection.
//!
//! [`PackedBf16`] rounds a weight to bf16 once, at load, into panels of [`NR`] output columns
//! laid out as the kernel reads them (pairs of consecutive k in one 32-bit lane). Each call rounds
//! the f32 activations to bf16 (round to nearest even, the instruction's own conversion, which
//! also flushes subnormals), then runs an `MR × NR` micro-kernel over the whole K per tile,
//! tiles spread over rayon's threads. Only the products are bf16 (the dense layers' and
//! attention's): the result, norms, softmax, RoPE and attention's scores stay f32 (what
//! `torch.autocast("cpu", torch.bfloat16)` rounds too).

use rayon::prelude::*;

/// Output columns per packed panel: two 16-lane f32 accumulators per row.
const NR: usize = 32;
/// Rows per micro-kernel call (2·MR accumulators of the 32 vector registers).
const MR: usize = 8;
/// Rows per parallel tile: a tile reuses its panel (≤ NR·K·2 bytes) from L2 for MT rows.
const MT: usize = 64;

/// Whether this CPU runs the kernel: AVX-512F with AVX512-BF16.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A weight `W [n, k]` (PyTorch `nn.Linear` layout) and its optional bias, rounded to bf16 once
/// and packed for [`PackedBf16::matmul`]: panel `p` holds columns `NR·p ..`, as `kp = ⌈k/2⌉`
/// rows of `NR` lanes, each lane the pair `(W[n, 2q], W[n, 2q+1])` (low, high half; zero past
/// `k` and past `n`). The bias stays f32.
#[derive(Debug)]
pub struct PackedBf16 {
    n: usize,
    k: usize,
    kp: usize,
    panels: Vec<u32>,
    bias: Option<Vec<f32>>,
}

impl PackedBf16 {
    /// Packs row-major `w [n, k]`; `None` where this CPU lacks the kernel ([`available`]).
    pub fn pack(w: &[f32], n: usize, k: usize, bias: Option<&[f32]>) -> Option<Self> {
        assert_eq!(w.len(), n * k, "PackedBf16::pack: weight is not n·k");
        assert!(
            bias.is_none_or(|b| b.len() == n),
            "PackedBf16::pack: bias is not n"
        );
        if !available() {
            return None;
        }
        let kp = k.div_ceil(2);
        let npanels = n.div_ceil(NR);
        let mut panels = vec![0u32; npanels * kp * NR];
        panels
            .par_chunks_mut(kp * NR)
            .enumerate()
            .for_each(|(p, panel)| {
                let mut row = vec![0u32; kp];
                for j in 0..NR.min(n - p * NR) {
                    let col = p * NR + j;
                    to_bf16_pairs(&w[col * k..(col + 1) * k], &mut row);
                    for (q, pair) in row.iter().enumerate() {
                        panel[q * NR + j] = *pair;
                    }
                }
            });
        Some(Self {
            n,
            k,
            kp,
            panels,
            bias: bias.map(<[f32]>::to_vec),
        })
    }

    /// Output columns (the weight's rows).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input columns.
    pub fn k(&self) -> usize {
        self.k
    }

    /// `y [m, n] = x [m, k] · Wᵀ (+ b)`, x row-major f32, over the machine's threads.
    pub fn matmul(&self, x: &[f32], m: usize) -> Vec<f32> {
        let mut a = Vec::new();
        self.round_input(x, m, &mut a, true);
        let mut y: Vec<f32> = Vec::with_capacity(m * self.n);
        // SAFETY: y has m·n elements of capacity, which the tiles write, each once.
        unsafe {
            self.tiles(&a, m, y.as_mut_ptr(), true);
            y.set_len(m * self.n);
        }
        y
    }

    /// [`Self::matmul`] into `dst [m, n]` on this thread (a caller that is already one of many
    /// parallel tasks: attention's blocks), rounding `x` into the caller's `scratch`.
    pub fn matmul_serial_into(&self, x: &[f32], m: usize, dst: &mut [f32], scratch: &mut Vec<u32>) {
        assert_eq!(
            dst.len(),
            m * self.n,
            "PackedBf16::matmul_serial_into: output is not m·n"
        );
        self.round_input(x, m, scratch, false);
        // SAFETY: dst holds the m·n elements the tiles write.
        unsafe { self.tiles(scratch, m, dst.as_mut_ptr(), false) }
    }

    /// `a` ← the rows of `x [m, k]` as bf16 pairs (`kp` per row).
    fn round_input(&self, x: &[f32], m: usize, a: &mut Vec<u32>, parallel: bool) {
        assert_eq!(x.len(), m * self.k, "PackedBf16: input is not m·k");
        let kp = self.kp;
        // Every lane is written below; only a grown buffer's new lanes are zero-filled.
        a.resize(m * kp, 0);
        if kp == 0 {
            return;
        }
        if parallel {
            a.par_chunks_mut(kp)
                .zip(x.par_chunks(self.k))
                .with_min_len(16)
                .for_each(|(dst, src)| to_bf16_pairs(src, dst));
        } else {
            for (dst, src) in a.chunks_mut(kp).zip(x.chunks(self.k)) {
                to_bf16_pairs(src, dst);
            }
        }
    }

    /// `out [m, n]` ← `a · Wᵀ (+ b)` by `MT × NR` tiles, over rayon's threads if `parallel`.
    ///
    /// # Safety
    /// `out` is valid for m·n elements; `a` holds m rows of `kp` pairs.
    unsafe fn tiles(&self, a: &[u32], m: usize, out: *mut f32, parallel: bool) {
        let (n, kp) = (self.n, self.kp);
        if m == 0 || n == 0 {
            return;
        }
        let out = SendPtr(out);
        let (npanels, mtiles) = (n.div_ceil(NR), m.div_ceil(MT));
        let tile = |t: usize| {
            let (p, mt) = (t / mtiles, t % mtiles);
            let cols = NR.min(n - p * NR);
            let panel = &self.panels[p * kp * NR..(p + 1) * kp * NR];
            let bias = self.bias.as_ref().map(|b| &b[p * NR..p * NR + cols]);
            let rows = mt * MT..(mt * MT + MT).min(m);
            let mut r0 = rows.start;
            while r0 < rows.end {
                let r = MR.min(rows.end - r0);
                // SAFETY: tiles write disjoint blocks (rows × this panel's columns) of out's
                // m·n elements, every element once; available() held when the weight was packed.
                unsafe {
                    let tile = Tile {
                        kp,
                        a: &a[r0 * kp..(r0 + r) * kp],
                        panel,
                        bias,
                        dst: out.get().add(r0 * n + p * NR),
                        ldc: n,
                        cols,
                    };
                    micro_kernel(r, &tile);
                }
                r0 += r;
            }
        };
        // Panel-major tile order: rayon hands each thread a contiguous range, so consecutive
        // tiles of one thread share their panel.
        if parallel {
            (0..npanels * mtiles).into_par_iter().for_each(tile);
        } else {
            (0..npanels * mtiles).for_each(tile);
        }
    }
}

/// A raw output pointer shared by the tiles, each writing its own block.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: the tiles write disjoint elements (see `PackedBf16::matmul`).
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// `dst` (pairs) ← `src` rounded to bf16, two consecutive values per lane, the last lane's high
/// half zero when `src` is odd. Rounds with the instruction the kernel family has
/// (`vcvtne2ps2bf16`: nearest even, subnormals to zero), the tail through a zero-padded block.
fn to_bf16_pairs(src: &[f32], dst: &mut [u32]) {
    debug_assert_eq!(dst.len(), src.len().div_ceil(2));
    #[cfg(target_arch = "x86_64")]
    // SAFETY: only called once available() held (PackedBf16 exists).
    unsafe {
        x86::to_bf16_pairs(src, dst)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("bf16 kernel on a CPU without AVX512-BF16")
}

/// One micro-kernel call: `rows` rows of `dst` (row stride `ldc`, first `cols` columns) ←
/// `a` (rows × `kp` pairs) · `panel` (+ `bias`).
#[derive(Clone, Copy)]
struct Tile<'a> {
    kp: usize,
    a: &'a [u32],
    panel: &'a [u32],
    bias: Option<&'a [f32]>,
    dst: *mut f32,
    ldc: usize,
    cols: usize,
}

/// Runs `t` with the kernel built for its row count.
///
/// # Safety
/// AVX512-BF16 is available; `t.dst` is valid for `rows` rows of `t.cols` elements at stride
/// `t.ldc`.
unsafe fn micro_kernel(rows: usize, t: &Tile) {
    #[cfg(target_arch = "x86_64")]
    {
        use x86::kernel;
        let f = match rows {
            1 => kernel::<1>,
            2 => kernel::<2>,
            3 => kernel::<3>,
            4 => kernel::<4>,
            5 => kernel::<5>,
            6 => kernel::<6>,
            7 => kernel::<7>,
            8 => kernel::<8>,
            _ => unreachable!("at most MR rows"),
        };
        f(t)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!(
        "bf16 kernel on a CPU without AVX512-BF16 ({rows} rows, {} pairs)",
        t.kp
    )
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Tile, NR};
    use std::arch::x86_64::*;

    /// See `super::to_bf16_pairs`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn to_bf16_pairs(src: &[f32], dst: &mut [u32]) {
        let mut chunks = src.chunks_exact(32);
        let mut out = dst.as_mut_ptr();
        for c in chunks.by_ref() {
            let lo = _mm512_loadu_ps(c.as_ptr());
            let hi = _mm512_loadu_ps(c.as_ptr().add(16));
            // Low half from the second operand: memory order [lo, hi].
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(out as *mut _, v);
            out = out.add(16);
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            let mut block = [0f32; 32];
            block[..rest.len()].copy_from_slice(rest);
            let lo = _mm512_loadu_ps(block.as_ptr());
            let hi = _mm512_loadu_ps(block.as_ptr().add(16));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            let mut pairs = [0u32; 16];
            _mm512_storeu_si512(pairs.as_mut_ptr() as *mut _, v);
            let n = rest.len().div_ceil(2);
            std::ptr::copy_nonoverlapping(pairs.as_ptr(), out, n);
        }
    }

    /// The `R × NR` micro-kernel: 2·R f32 accumulators over all `kp` pairs (the whole K, so the
    /// output is written once, bias added, masked to `cols` columns).
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn kernel<const R: usize>(t: &Tile) {
        let Tile {
            kp,
            a,
            panel,
            bias,
            dst,
            ldc,
            cols,
        } = *t;
        debug_assert!(a.len() >= R * kp && panel.len() >= kp * NR);
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        let (ap, bp) = (a.as_ptr(), panel.as_ptr());
        for q in 0..kp {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(q * NR) as *const _));
            let b1: __m512bh =
                std::mem::transmute(_mm512_loadu_si512(bp.add(q * NR + 16) as *const _));
            for (r, acc) in acc.iter_mut().enumerate() {
                let av: __m512bh =
                    std::mem::transmute(_mm512_set1_epi32(*ap.add(r * kp + q) as i32));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
        let m0: __mmask16 = if cols >= 16 {
            0xffff
        } else {
            (1u16 << cols) - 1
        };
        let m1: __mmask16 = if cols >= 32 {
            0xffff
        } else if cols > 16 {
            (1u16 << (cols - 16)) - 1
        } else {
            0
        };
        let (b0, b1) = match bias {
            Some(b) => (
                _mm512_maskz_loadu_ps(m0, b.as_ptr()),
                _mm512_maskz_loadu_ps(m1, b.as_ptr().add(16.min(b.len()))),
            ),
            None => (_mm512_setzero_ps(), _mm512_setzero_ps()),
        };
        for (r, acc) in acc.iter().enumerate() {
            let row = dst.add(r * ldc);
            _mm512_mask_storeu_ps(row, m0, _mm512_add_ps(acc[0], b0));
            if m1 != 0 {
                _mm512_mask_storeu_ps(row.add(16), m1, _mm512_add_ps(acc[1], b1));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f32 → bf16 → f32 with round to nearest even (normal numbers, as in the tests' data).
    fn round_bf16(x: f32) -> f32 {
        let b = x.to_bits();
        f32::from_bits(((b + 0x7fff + ((b >> 16) & 1)) >> 16) << 16)
    }

    fn data(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Every edge of the tiling (rows short of MR and MT, columns short of a panel, odd k)
    /// against the f64 product of the bf16-rounded operands: what remains is f32 summation.
    #[test]
    fn matches_the_product_of_the_rounded_operands() {
        if !available() {
            eprintln!("skipped: this CPU has no AVX512-BF16 (the kernel cannot run here)");
            return;
        }
        for &(m, n, k) in &[
            (1, 1, 1),
            (3, 5, 2),
            (8, 32, 64),
            (9, 33, 3),
            (65, 31, 17),
            (130, 70, 129),
            (7, 100, 1000),
        ] {
            let (x, w, b) = (data(m * k, 1), data(n * k, 2), data(n, 3));
            for bias in [None, Some(&b[..])] {
                let p = PackedBf16::pack(&w, n, k, bias).unwrap();
                let y = p.matmul(&x, m);
                assert_eq!(y.len(), m * n);
                for i in 0..m {
                    for j in 0..n {
                        let mut s = bias.map_or(0.0, |b| b[j] as f64);
                        let mut mag = s.abs();
                        for t in 0..k {
                            let v =
                                round_bf16(x[i * k + t]) as f64 * round_bf16(w[j * k + t]) as f64;
                            s += v;
                            mag += v.abs();
                        }
                        let err = (y[i * n + j] as f64 - s).abs();
                        assert!(
                            err <= 1e-6 * mag.max(1.0),
                            "m{m} n{n} k{k} bias {} at ({i}, {j}): {} against {s}",
                            bias.is_some(),
                            y[i * n + j]
                        );
                    }
                }
            }
        }
    }

    /// Against the f32 product: bf16's 8-bit mantissa bounds the relative error of each term by
    /// ~2⁻⁸, so of a sum of random-sign terms by about that over √k of them.
    #[test]
    fn is_within_bf16_rounding_of_the_f32_product() {
        if !available() {
            eprintln!("skipped: this CPU has no AVX512-BF16");
            return;
        }
        let (m, n, k) = (50, 96, 512);
        let (x, w) = (data(m * k, 4), data(n * k, 5));
        let y = PackedBf16::pack(&w, n, k, None).unwrap().matmul(&x, m);
        let (mut err, mut norm) = (0f64, 0f64);
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k)
                    .map(|t| x[i * k + t] as f64 * w[j * k + t] as f64)
                    .sum();
                err += (y[i * n + j] as f64 - s).powi(2);
                norm += s * s;
            }
        }
        let rel = (err / norm).sqrt();
        assert!(rel < 8e-3 && rel > 1e-5, "relative error {rel}");
    }
}
