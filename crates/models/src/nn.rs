//! Layers shared by the models.
//!
//! candle 0.11's fused kernels (softmax, layer norm, RMS norm, RoPE) record no backward pass: a
//! gradient through them is silently lost. So every norm / softmax / RoPE here dispatches on
//! [`Tensor::track_op`]: inputs that take part in a backward pass (a variable, or computed from
//! one) go through ops that record one — on the CPU in f32 our own fused ops with hand-written
//! backward passes (`fused_norms`, the softmax and GELU ops below), elsewhere a differentiable
//! composition of primitive ops; everything else (inference, frozen towers such as VGGT) keeps
//! the fused inference kernels. All agree to float rounding (tested).

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

mod fused_norms;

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
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let y = if self.cpu_f32(x) {
            let train =
                tracked(&[x, &self.weight]) || self.bias.as_ref().is_some_and(|b| b.track_op());
            match (&self.bias, train) {
                (Some(b), false) => x2.apply_op3_no_bwd(&self.weight, b, &LinearCpu)?,
                (None, false) => x2.apply_op2_no_bwd(&self.weight, &LinearCpu)?,
                (Some(b), true) => x2.apply_op3(&self.weight, b, LinearCpu)?,
                (None, true) => x2.apply_op2(&self.weight, LinearCpu)?,
            }
        } else {
            let y = x2.matmul(&self.weight.t()?)?;
            match &self.bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        };
        let mut out = dims.to_vec();
        *out.last_mut().unwrap() = self.weight.dim(0)?;
        y.reshape(out)
    }
}

impl Linear {
    /// Whether [`LinearCpu`] applies: f32 on the CPU with a contiguous weight and bias. It
    /// replaces a zero-filled matmul output and a second pass adding the bias, and in training
    /// its backward writes `dW` in the weight's layout (candle's matmul backward produces `dWᵀ`,
    /// added to the gradient through a strided copy) and sums `db` in parallel.
    fn cpu_f32(&self, x: &Tensor) -> bool {
        is_cpu_f32(x)
            && is_cpu_f32(&self.weight)
            && self.weight.is_contiguous()
            && self
                .bias
                .as_ref()
                .is_none_or(|b| is_cpu_f32(b) && b.is_contiguous())
    }
}

/// `x[M, K] · W[N, K]ᵀ (+ b[N])` on the CPU in f32, with its backward: the output starts as the
/// bias rows (or is left for the GEMM to write, unread) and the GEMM adds the product to it, so
/// there is no zero fill and no bias pass. The bias joins the sum before the GEMM's K blocks
/// after the first rather than after the last: a reassociation for K above the GEMM's K block
/// (a few hundred). Backward: `dx = g·W`, `dW = gᵀ·x`, `db = Σ_rows g`, each only for an input
/// that takes part in the backward pass.
struct LinearCpu;

/// `Parallelism` for a GEMM over the whole machine, as candle's matmul picks it.
fn gemm_parallelism() -> gemm::Parallelism {
    let threads = candle_core::utils::get_num_threads();
    if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    }
}

/// A row-major `[rows, cols]` view of a slice by its (row, column) strides, for [`gemm_into`].
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` over the machine's threads into a fresh (or, with
/// `init`, pre-filled) m·n buffer; nothing is zero-filled first.
fn gemm_into(m: usize, n: usize, k: usize, lhs: Mat, rhs: Mat, init: Option<Vec<f32>>) -> Vec<f32> {
    let read_dst = init.is_some();
    let mut y = init.unwrap_or_default();
    assert!(!read_dst || y.len() == m * n, "gemm_into: init is not m·n");
    if k == 0 || m == 0 || n == 0 {
        // Nothing for the GEMM to sum: the product is zero.
        y.resize(m * n, 0.0);
        return y;
    }
    y.reserve_exact(m * n - y.len());
    // SAFETY: y's buffer holds m·n elements of capacity, initialised when read_dst; the GEMM
    // writes all of them (m, n, k > 0) before the length is set.
    unsafe {
        gemm_raw(
            (m, n, k),
            (y.as_mut_ptr(), m * n, n),
            read_dst,
            lhs,
            rhs,
            gemm_parallelism(),
        );
        y.set_len(m * n);
    }
    y
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` (added to dst's contents with `read_dst`), dst
/// rows `dst_rs` apart with unit column stride. Checks that the operands and dst cover their
/// strided extents.
///
/// # Safety
/// `dst` must be valid for writes of `dst_len` f32s (and reads, initialised, with `read_dst`)
/// and alias neither operand.
unsafe fn gemm_raw(
    (m, n, k): (usize, usize, usize),
    (dst, dst_len, dst_rs): (*mut f32, usize, usize),
    read_dst: bool,
    lhs: Mat,
    rhs: Mat,
    parallelism: gemm::Parallelism,
) {
    if m == 0 || n == 0 || k == 0 {
        // Empty product: gemm would not touch dst, or (k = 0) would scale it by alpha.
        assert!(m == 0 || n == 0, "gemm_raw: k = 0 with a non-empty output");
        return;
    }
    let extent =
        |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    assert!(
        dst_len >= extent(m, n, dst_rs, 1),
        "gemm_raw: dst too short"
    );
    assert!(
        lhs.data.len() >= extent(m, k, lhs.rs, lhs.cs),
        "gemm_raw: lhs too short"
    );
    assert!(
        rhs.data.len() >= extent(k, n, rhs.rs, rhs.cs),
        "gemm_raw: rhs too short"
    );
    // SAFETY: every strided element read or written lies inside the checked extents; dst's
    // validity and non-aliasing are the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            read_dst,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1f32,
            1f32,
            false,
            false,
            false,
            parallelism,
        )
    }
}

impl LinearCpu {
    fn run(
        &self,
        (xs, xl): (&candle_core::CpuStorage, &candle_core::Layout),
        (ws, wl): (&candle_core::CpuStorage, &candle_core::Layout),
        bias: Option<(&candle_core::CpuStorage, &candle_core::Layout)>,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let name = "linear";
        let (m, k) = xl.shape().dims2()?;
        let (n, wk) = wl.shape().dims2()?;
        if wk != k {
            candle_core::bail!("linear: input [{m}, {k}] against weight [{n}, {wk}]");
        }
        let x = f32_slice(xs, xl, name)?;
        let w = f32_slice(ws, wl, name)?;
        let init = match bias {
            Some((bs, bl)) => {
                let b = f32_slice(bs, bl, name)?;
                if b.len() != n {
                    candle_core::bail!("linear: bias of {} for {n} outputs", b.len());
                }
                let mut y = Vec::with_capacity(m * n);
                for _ in 0..m {
                    y.extend_from_slice(b);
                }
                Some(y)
            }
            None => None,
        };
        // y[m, n] = x[m, k] · wᵀ (w's rows as columns).
        let lhs = Mat {
            data: x,
            rs: k,
            cs: 1,
        };
        let rhs = Mat {
            data: w,
            rs: 1,
            cs: k,
        };
        let y = gemm_into(m, n, k, lhs, rhs, init);
        Ok((candle_core::CpuStorage::F32(y), (m, n).into()))
    }

    /// `(dx, dW)` of `y = x·Wᵀ` for output gradient `g`, each only where its input is tracked.
    fn grads(x: &Tensor, w: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = if x.track_op() {
            Some(g.apply_op2_no_bwd(w, &LinearGrad::Input)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(g.apply_op2_no_bwd(&x.contiguous()?, &LinearGrad::Weight)?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// The GEMMs of [`LinearCpu`]'s backward, on the output gradient `g [M, N]` (first operand).
enum LinearGrad {
    /// `dx[M, K] = g · W[N, K]`.
    Input,
    /// `dW[N, K] = gᵀ · x[M, K]`.
    Weight,
}

impl candle_core::CustomOp2 for LinearGrad {
    fn name(&self) -> &'static str {
        "linear-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let g = f32_slice(s1, l1, self.name())?;
        let other = f32_slice(s2, l2, self.name())?;
        let (m, n) = l1.shape().dims2()?;
        let (rows, k) = l2.shape().dims2()?;
        let (y, shape) = match self {
            LinearGrad::Input if rows == n => {
                let lhs = Mat {
                    data: g,
                    rs: n,
                    cs: 1,
                };
                let rhs = Mat {
                    data: other,
                    rs: k,
                    cs: 1,
                };
                (gemm_into(m, k, n, lhs, rhs, None), (m, k))
            }
            LinearGrad::Weight if rows == m => {
                // gᵀ: element (j, i) of the [N, M] lhs is g[i, j].
                let lhs = Mat {
                    data: g,
                    rs: 1,
                    cs: n,
                };
                let rhs = Mat {
                    data: other,
                    rs: k,
                    cs: 1,
                };
                (gemm_into(n, k, m, lhs, rhs, None), (n, k))
            }
            _ => candle_core::bail!(
                "linear-grad: gradient {:?} against {:?}",
                l1.dims(),
                l2.dims()
            ),
        };
        Ok((candle_core::CpuStorage::F32(y), shape.into()))
    }
}

/// `db[N] = Σ_rows g[M, N]`, rows summed in parallel blocks.
struct SumRows;

impl candle_core::CustomOp1 for SumRows {
    fn name(&self) -> &'static str {
        "sum-rows"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let g = f32_slice(s, l, self.name())?;
        let (m, n) = l.shape().dims2()?;
        let db = fused_norms::sum_rows(m, n, n, |r, acc| {
            for (a, &v) in acc.iter_mut().zip(&g[r * n..][..n]) {
                *a += v;
            }
        });
        Ok((candle_core::CpuStorage::F32(db), n.into()))
    }
}

impl candle_core::CustomOp2 for LinearCpu {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        LinearCpu::grads(x, w, g)
    }
}

impl candle_core::CustomOp3 for LinearCpu {
    fn name(&self) -> &'static str {
        "linear"
    }

    #[allow(clippy::too_many_arguments)]
    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = LinearCpu::grads(x, w, g)?;
        let db = if b.track_op() {
            Some(g.contiguous()?.apply_op1_no_bwd(&SumRows)?)
        } else {
            None
        };
        Ok((dx, dw, db))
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
        layer_norm(&x.to_dtype(DType::F32)?, &self.weight, &self.bias, self.eps)?.to_dtype(dtype)
    }
}

/// Whether any of `ts` takes part in a backward pass.
pub(crate) fn tracked(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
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

/// GELU with the tanh approximation (PyTorch `gelu(approximate="tanh")`, `gelu_pytorch_tanh` of
/// Gemma and SigLIP), candle's `gelu`. A tracked f32 CPU tensor goes through one fused op with
/// its own backward; candle's backward of `gelu` composes about a dozen ops.
///
/// Untracked f32 CPU tensors (inference) take the same kernel without a backward: candle's
/// `gelu` calls libm's `tanhf` element by element on one thread, which was 15 % of a π0 chunk.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if is_cpu_f32(x) {
        let x = x.contiguous()?;
        return if x.track_op() {
            x.apply_op1(GeluTanh)
        } else {
            x.apply_op1_no_bwd(&GeluTanh)
        };
    }
    x.gelu()
}

/// Exact GELU, `x·Φ(x)` (PyTorch `gelu()`, VGGT's and DINOv2's MLP), candle's `gelu_erf`.
/// Untracked f32 CPU tensors (inference: VGGT is frozen) take a vectorised, parallel kernel
/// (`gelu_erf_slice`); candle's calls libm's `erff` element by element on one thread (3 % of
/// the VGGT mid row's samples, with the second core idle meanwhile). Tracked tensors keep
/// candle's op and its backward.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if is_cpu_f32(x) && !x.track_op() {
        return x.contiguous()?.apply_op1_no_bwd(&GeluErf);
    }
    x.gelu_erf()
}

/// Forward of [`gelu_erf`] (inference only).
struct GeluErf;

impl candle_core::CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "gelu-erf"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        elementwise(s, l, self.name(), gelu_erf_simd)
    }
}

/// `gelu(x) = ½·x·(1 + erf(x/√2))` with erf from Abramowitz & Stegun 7.1.26
/// (`1 − erf(z) = t·(a₁ + t·(a₂ + …))·e^{−z²}`, `t = 1/(1 + p·z)` for `z ≥ 0`, absolute error
/// ≤ 1.5e-7), the form PyTorch's vectorised CPU `erf` evaluates. For `x < 0` the product gives
/// `1 + erf` directly, so the negative tail has no cancellation against 1.
#[inline(always)]
fn gelu_erf_slice<const FMA: bool>(x: &[f32], y: &mut [f32]) {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [
        0.254_829_6,
        -0.284_496_74,
        1.421_413_8,
        -1.453_152,
        1.061_405_4,
    ];
    for (y, &v) in y.iter_mut().zip(x) {
        let z = (v * std::f32::consts::FRAC_1_SQRT_2).abs();
        let t = 1.0 / madd::<FMA>(P, z, 1.0);
        let poly = t * A[..4].iter().rev().fold(A[4], |p, &a| madd::<FMA>(p, t, a));
        let erfc = poly * exp_f32::<FMA>(-z * z);
        let one_plus_erf = if v < 0.0 { erfc } else { 2.0 - erfc };
        *y = 0.5 * v * one_plus_erf;
    }
}

/// A custom op's element-wise forward: `f` over the contiguous f32 input, in parallel pieces.
fn elementwise(
    s: &candle_core::CpuStorage,
    l: &candle_core::Layout,
    op: &str,
    f: fn(&[f32], &mut [f32]),
) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
    let x = f32_slice(s, l, op)?;
    let mut y = vec![0f32; x.len()];
    par_map(x, &mut y, f);
    Ok((candle_core::CpuStorage::F32(y), l.shape().clone()))
}

/// The contiguous f32 slice of a custom op's CPU input.
fn f32_slice<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
    op: &str,
) -> Result<&'a [f32]> {
    let candle_core::CpuStorage::F32(data) = s else {
        candle_core::bail!("{op}: f32 only");
    };
    let Some((start, end)) = l.contiguous_offsets() else {
        candle_core::bail!("{op}: input must be contiguous");
    };
    Ok(&data[start..end])
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;

/// `tanh(u) = 1 − 2 / (exp(2u) + 1)` on [`exp_f32`]: branch-free, so the GELU loops vectorise
/// (libm's `tanhf` was a tenth of a training update). Absolute error ~1e-7, which is what GELU's
/// `1 + t` and `1 − t²` see; exactly ±1 in the tails.
#[inline(always)]
fn tanh_f32<const FMA: bool>(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32::<FMA>(2.0 * u) + 1.0)
}

/// Forward of [`gelu_tanh`]: the expression candle's `gelu` evaluates for f32, with
/// [`tanh_f32`].
struct GeluTanh;

impl candle_core::CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        elementwise(s, l, self.name(), gelu_tanh_simd)
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &GeluTanhGrad,
        )?))
    }
}

#[inline(always)]
fn gelu_tanh_slice<const FMA: bool>(x: &[f32], y: &mut [f32]) {
    for (y, &v) in y.iter_mut().zip(x) {
        *y = 0.5 * v * (1.0 + tanh_f32::<FMA>(SQRT_2_OVER_PI * v * (1.0 + 0.044715 * v * v)));
    }
}

/// Elements per task of [`par_map`]: large enough that a task outweighs rayon's hand-off.
const MAP_CHUNK: usize = 1 << 14;

/// `f(x, y)` over `MAP_CHUNK`-long pieces of `x` and `y` in parallel.
fn par_map(x: &[f32], y: &mut [f32], f: fn(&[f32], &mut [f32])) {
    use rayon::prelude::*;
    if x.len() <= MAP_CHUNK {
        return f(x, y);
    }
    x.par_chunks(MAP_CHUNK)
        .zip(y.par_chunks_mut(MAP_CHUNK))
        .for_each(|(x, y)| f(x, y));
}

/// `fn $name(args)` running the `#[inline(always)]` function `$body::<FMA>` compiled for
/// AVX-512F or AVX2 + FMA where the CPU has them (`FMA = true`: [`madd`] is one fused
/// multiply-add), else for the build's baseline (`FMA = false`; x86-64: SSE2, where even
/// `floor` is a libm call and `mul_add` a software routine). Rust never contracts `a * b + c`
/// on its own, so the two vector builds give the same bits, and the baseline build differs from
/// them only by [`madd`]'s extra rounding in the exp / tanh / erf polynomials (about an ulp).
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),*) => $body:ident) => {
        simd_dispatch!($(#[$m])* fn $name($($a: $t),*) -> () => $body);
    };
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),*) -> $r:ty => $body:ident) => {
        $(#[$m])*
        fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,fma")]
                unsafe fn avx512($($a: $t),*) -> $r {
                    $body::<true>($($a),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($a: $t),*) -> $r {
                    $body::<true>($($a),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F (checked).
                    return unsafe { avx512($($a),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU supports AVX2 and FMA (checked).
                    return unsafe { avx2($($a),*) };
                }
            }
            $body::<false>($($a),*)
        }
    };
}

/// `a·b + c`: one rounding (an FMA instruction) in the vector builds of [`simd_dispatch!`],
/// two in the baseline build, where `mul_add` would be a slow software routine.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

simd_dispatch!(
    /// [`gelu_tanh_slice`] at the CPU's vector width.
    fn gelu_tanh_simd(x: &[f32], y: &mut [f32]) => gelu_tanh_slice
);
simd_dispatch!(
    /// [`gelu_tanh_grad_slice`] at the CPU's vector width.
    fn gelu_tanh_grad_simd(x: &[f32], g: &[f32], dx: &mut [f32]) => gelu_tanh_grad_slice
);
simd_dispatch!(
    /// [`gelu_erf_slice`] at the CPU's vector width.
    fn gelu_erf_simd(x: &[f32], y: &mut [f32]) => gelu_erf_slice
);
simd_dispatch!(
    /// [`softmax_row`] at the CPU's vector width.
    fn softmax_row_simd(row: &mut [f32]) => softmax_row
);
simd_dispatch!(
    /// [`softmax_row_exp`] at the CPU's vector width.
    fn softmax_row_exp_simd(row: &mut [f32]) -> f32 => softmax_row_exp
);
simd_dispatch!(
    /// [`masked_softmax_row`] at the CPU's vector width.
    fn masked_softmax_row_simd(row: &mut [f32], mask: &[f32], scale: f32) => masked_softmax_row
);
simd_dispatch!(
    /// [`masked_softmax_row_exp`] at the CPU's vector width.
    fn masked_softmax_row_exp_simd(row: &mut [f32], mask: &[f32], scale: f32) -> f32
        => masked_softmax_row_exp
);

/// `g · gelu'(x)`: with `u = c·(x + 0.044715·x³)`, `t = tanh(u)`,
/// `gelu'(x) = ½(1 + t) + ½·x·(1 − t²)·c·(1 + 3·0.044715·x²)`.
struct GeluTanhGrad;

impl candle_core::CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "gelu-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let x = f32_slice(s1, l1, self.name())?;
        let g = f32_slice(s2, l2, self.name())?;
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(MAP_CHUNK)
            .zip(x.par_chunks(MAP_CHUNK).zip(g.par_chunks(MAP_CHUNK)))
            .for_each(|(dx, (x, g))| gelu_tanh_grad_simd(x, g, dx));
        Ok((candle_core::CpuStorage::F32(dx), l1.shape().clone()))
    }
}

#[inline(always)]
fn gelu_tanh_grad_slice<const FMA: bool>(x: &[f32], g: &[f32], dx: &mut [f32]) {
    for ((d, &v), &g) in dx.iter_mut().zip(x).zip(g) {
        let t = tanh_f32::<FMA>(SQRT_2_OVER_PI * v * (1.0 + 0.044715 * v * v));
        let du = SQRT_2_OVER_PI * (1.0 + 3.0 * 0.044715 * v * v);
        *d = g * (0.5 * (1.0 + t) + 0.5 * v * (1.0 - t * t) * du);
    }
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

/// The dtype the precision-sensitive steps (norms, softmax, RoPE, the attention mask) run in for a
/// model of `dtype`: f32 for the half types, the model dtype itself otherwise (so f32 and f64
/// models compute exactly as before).
pub fn compute_dtype(dtype: DType) -> DType {
    match dtype {
        DType::F16 | DType::BF16 => DType::F32,
        other => other,
    }
}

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

/// A `Conv2d(C, O, kernel=p, stride=p)` patch embedding as one GEMM over the non-overlapping
/// patches (PyTorch weight order: out, channel, ky, kx): `x` [N, C, H, W] → [N, (H/p)·(W/p), O],
/// patches row-major.
pub fn patch_embed(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (n, c_in, h, w) = x.dims4()?;
    let (out, _, p, _) = weight.dims4()?;
    let (gh, gw) = (h / p, w / p);
    let patches = x
        .reshape((n, c_in, gh, p, gw, p))?
        .permute((0, 2, 4, 1, 3, 5))?
        .reshape((n * gh * gw, c_in * p * p))?;
    let w2 = weight.reshape((out, c_in * p * p))?;
    patches
        .matmul(&w2.t()?)?
        .broadcast_add(bias)?
        .reshape((n, gh * gw, out))
}

/// Largest score block (elements) one attention step materialises on the CPU: query rows are
/// processed in chunks whose `[B, H, rows, Nk]` scores stay small enough (16 MiB in f32) for the
/// allocator to reuse, instead of faulting in fresh pages for a full `N×N` matrix per head every
/// call.
const MAX_SCORE_ELEMS: usize = 4 << 20;

/// The same bound on an accelerator (256 MiB of f32 scores): there every chunk costs kernel
/// launches and memory is plentiful, so VGGT-1B's global attention over two views takes 2 chunks.
const MAX_SCORE_ELEMS_ACCEL: usize = 64 << 20;

/// `softmax(q·kᵀ·scale)·v` without a mask (PyTorch `F.scaled_dot_product_attention`), for
/// q [B,H,Nq,D], k/v [B,H,Nk,D]. The scale is folded into q; softmax is taken in f32.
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
        let scores = q.matmul(&kt)?.to_dtype(DType::F32)?;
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
/// no score block larger than [`SCORE_BLOCK_BYTES`] is written (VGGT's global attention over two
/// views wrote 16 MiB chunks that left the cache between the products). The same products and
/// softmax as the composed path, reassociated in two places: the GEMM's blocking (its summation
/// order) and the normalisation applied after the sum `Σⱼ eⱼ·vⱼ` rather than to each `eⱼ`.
pub fn attention_cpu(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<CpuMask>) -> Result<Tensor> {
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
                out_head
                    .par_chunks_mut(rows * dv)
                    .enumerate()
                    .for_each_init(
                        || (vec![0f32; rows * nk], vec![0f32; rows]),
                        |(scores, inv), (blk, out_blk)| {
                            let m = out_blk.len() / dv;
                            let r0 = blk * rows;
                            let s = &mut scores[..m * nk];
                            // S[m, nk] = q[r0.., d] · khᵀ (k's rows as columns).
                            let q_blk = Mat {
                                data: &qh[r0 * d..][..m * d],
                                rs: d,
                                cs: 1,
                            };
                            let k_t = Mat {
                                data: kh,
                                rs: 1,
                                cs: d,
                            };
                            gemm_f32(m, nk, d, s, nk, q_blk, k_t);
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
                            let p = Mat {
                                data: s,
                                rs: nk,
                                cs: 1,
                            };
                            let v_blk = Mat {
                                data: vh,
                                rs: dv,
                                cs: 1,
                            };
                            gemm_f32(m, dv, nk, out_blk, dv, p, v_blk);
                            for (row, &inv) in out_blk.chunks_exact_mut(dv).zip(inv.iter()) {
                                normalize_row(row, inv);
                            }
                        },
                    );
            });
    }
    Tensor::from_vec(out, (b, h, nq, dv), q.device())
}

/// `dst[m, n] = lhs[m, k] · rhs[k, n]` on this thread; dst rows are `dst_rs` apart.
fn gemm_f32(m: usize, n: usize, k: usize, dst: &mut [f32], dst_rs: usize, lhs: Mat, rhs: Mat) {
    if k == 0 {
        // An empty sum.
        dst.chunks_mut(dst_rs.max(1))
            .take(m)
            .for_each(|row| row[..n].fill(0.0));
        return;
    }
    // SAFETY: dst is a live, exclusive slice of dst.len() elements.
    unsafe {
        gemm_raw(
            (m, n, k),
            (dst.as_mut_ptr(), dst.len(), dst_rs),
            false,
            lhs,
            rhs,
            gemm::Parallelism::None,
        )
    }
}

/// Softmax over the last dim of a contiguous f32 CPU tensor, in place (the score blocks of
/// [`sdpa`] are fresh, so no second buffer is needed), with a vectorised `exp`. Other dtypes and
/// devices fall back to candle's kernel. Inference only (no backward).
pub fn softmax_last_dim_inplace(x: Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || !x.device().is_cpu() || !x.is_contiguous() {
        return candle_nn::ops::softmax_last_dim(&x);
    }
    x.inplace_op1(&SoftmaxInplace)?;
    Ok(x)
}

/// Whether `t` is an f32 tensor on the CPU: where the hand-written kernels here apply (fused
/// differentiable ops, blocked attention); elsewhere the composed forms run.
pub fn is_cpu_f32(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu()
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
fn normalize_row(row: &mut [f32], inv: f32) {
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

/// `exp(x)` for f32 (Cephes `expf`: range reduction by ln 2 and a degree-6 polynomial, about
/// 1 ulp); branch-free so that loops over it vectorise.
#[inline(always)]
fn exp_f32<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LO: f32 = -87.336_54;
    let underflow = x < LO;
    let x = x.clamp(LO, 88.722_83);
    let n = madd::<FMA>(x, LOG2E, 0.5).floor();
    let r = madd::<FMA>(n, 2.121_944_4e-4, madd::<FMA>(n, -0.693_359_4, x));
    let z = r * r;
    let horner = |p: f32, c: f32| madd::<FMA>(p, r, c);
    let p = [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        0.5,
    ]
    .into_iter()
    .fold(1.987_569_1e-4, horner);
    // 2^n from the exponent bits: adding 2^23 leaves the integer n + 127 (0..=255 after the
    // clamp) in the low mantissa bits, with no float-to-int conversion (which would not vectorise).
    let biased = (n + (127.0 + 8_388_608.0)).to_bits() & 0xff;
    let y = (madd::<FMA>(p, z, r) + 1.0) * f32::from_bits(biased << 23);
    // Below the smallest normal result (and for -inf, a masked score) the answer is 0.
    if underflow {
        0.0
    } else {
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// The ops under test, each as `f(x, p)` with a parameter-like second input.
    type Op = fn(&Tensor, &Tensor) -> Result<Tensor>;
    fn ops() -> Vec<(&'static str, Op)> {
        vec![
            ("layer_norm", |x, p| layer_norm(x, p, &(p * 0.5)?, 1e-5)),
            ("rms_norm", |x, p| rms_norm(x, p, 1e-6)),
            ("softmax", |x, p| softmax_last_dim(&x.broadcast_mul(p)?)),
            ("gelu_tanh", |x, p| gelu_tanh(&x.broadcast_mul(p)?)),
            ("masked_softmax", |x, p| {
                let s = x.broadcast_mul(p)?;
                let last = s.dim(D::Minus1)?;
                let s4 = s.reshape((1, s.elem_count() / (3 * last), 3, last))?;
                masked_softmax(&s4, &test_mask(last, s.dtype())?, 0.5)?.reshape(s.shape())
            }),
            ("linear", |x, p| {
                // W = p ⊗ p (so that dW reaches p), bias p; the f32 CPU path is LinearCpu.
                let w = p.unsqueeze(1)?.broadcast_mul(&p.unsqueeze(0)?)?;
                Linear::new(w, Some(p.clone())).forward(x)
            }),
            ("linear_no_bias", |x, p| {
                let w = p.unsqueeze(1)?.broadcast_mul(&p.unsqueeze(0)?)?;
                Linear::new((w * 0.5)?, None).forward(x)
            }),
            ("rope_fixed_angles", |x, p| {
                // RoPE of x·p with angles that do not depend on p (so the fused op's backward
                // is the one measured): x as [2, 1, rows/2, last], tables [2, rows/2, last/2].
                let x = x.broadcast_mul(p)?;
                let last = x.dim(D::Minus1)?;
                let rows = x.elem_count() / last;
                let pos = Tensor::arange(0f32, rows as f32, x.device())?.reshape((rows, 1))?;
                let freq = Tensor::arange(1f32, (last / 2 + 1) as f32, x.device())?;
                let a = pos
                    .broadcast_mul(&(freq.reshape((1, last / 2))? * 0.37)?)?
                    .to_dtype(x.dtype())?
                    .reshape((2, rows / 2, last / 2))?;
                rope(&x.reshape((2, 1, rows / 2, last))?, &a.cos()?, &a.sin()?)?.reshape(x.shape())
            }),
            ("rope", |x, p| {
                // x [1, 2, 3, 8] against angles [1, 3, 4] scaled by p's first four entries.
                let ang = p.narrow(0, 0, 4)?.reshape((1, 1, 4))?;
                let pos = Tensor::arange(0f32, 3f32, x.device())?
                    .to_dtype(x.dtype())?
                    .reshape((1, 3, 1))?;
                let a = pos.broadcast_mul(&ang)?;
                rope(&x.reshape((1, 2, 3, 8))?, &a.cos()?, &a.sin()?)
            }),
        ]
    }

    /// An additive mask `[1, 1, 3, last]` hiding key q + 1 from query q.
    fn test_mask(last: usize, dtype: DType) -> Result<Tensor> {
        let m: Vec<f64> = (0..3 * last)
            .map(|i| if i % last == i / last + 1 { -1e9 } else { 0.0 })
            .collect();
        Tensor::from_vec(m, (1, 1, 3, last), &Device::Cpu)?.to_dtype(dtype)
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
    fn differentiable_forms_match_fused_kernels() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 2f32, (6, 8), &dev).unwrap();
        let p = (Tensor::randn(0f32, 0.3f32, 8, &dev).unwrap() + 1.0).unwrap();
        for (name, f) in ops() {
            let fused = f(&x, &p).unwrap();
            let var = candle_core::Var::from_tensor(&x).unwrap();
            let diff = f(var.as_tensor(), &p).unwrap();
            assert!(diff.track_op(), "{name}: differentiable path not taken");
            let err = max_abs(&fused, &diff);
            assert!(err < 1e-5, "{name}: fused vs differentiable {err}");
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let x0 = Tensor::randn(0f64, 1.5f64, (6, 8), &dev).unwrap();
        let p0 = (Tensor::randn(0f64, 0.3f64, 8, &dev).unwrap() + 1.0).unwrap();
        let r = Tensor::randn(0f64, 1f64, 48, &dev).unwrap();
        for (name, f) in ops() {
            let loss = |x: &Tensor, p: &Tensor| -> Tensor {
                (f(x, p).unwrap().flatten_all().unwrap() * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
            };
            let (xv, pv) = (
                candle_core::Var::from_tensor(&x0).unwrap(),
                candle_core::Var::from_tensor(&p0).unwrap(),
            );
            let grads = loss(xv.as_tensor(), pv.as_tensor()).backward().unwrap();
            for (which, v, t0) in [("x", &xv, &x0), ("p", &pv, &p0)] {
                let g: Vec<f64> = grads
                    .get(v)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let base: Vec<f64> = t0.flatten_all().unwrap().to_vec1().unwrap();
                for i in (0..base.len()).step_by(3) {
                    let at = |d: f64| {
                        let mut b = base.clone();
                        b[i] += d;
                        // Variables, so that the f64 differentiable path is the one measured.
                        let var = |t: &Tensor| candle_core::Var::from_tensor(t).unwrap();
                        let t = var(&Tensor::from_vec(b, t0.shape(), &dev).unwrap());
                        let l = if which == "x" {
                            loss(t.as_tensor(), var(&p0).as_tensor())
                        } else {
                            loss(var(&x0).as_tensor(), t.as_tensor())
                        };
                        l.to_scalar::<f64>().unwrap()
                    };
                    let fd = (at(1e-6) - at(-1e-6)) / 2e-6;
                    assert!(
                        (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                        "{name} d/d{which}[{i}]: backward {} vs finite difference {fd}",
                        g[i]
                    );
                }
            }
        }
    }

    /// The fused f32 CPU training ops (softmax, GELU) against the f64 composed forms, whose
    /// gradients the finite differences above check: forward and both gradients.
    #[test]
    fn fused_f32_training_ops_match_the_composed_f64_gradients() {
        let dev = Device::Cpu;
        // Odd rows of 17 (lane remainders) for all but RoPE, which needs an even width.
        let cases = [
            (
                (5usize, 3usize, 17usize),
                &["softmax", "gelu_tanh", "masked_softmax"][..],
            ),
            (
                (5, 3, 17),
                &["linear", "linear_no_bias", "layer_norm", "rms_norm"][..],
            ),
            ((2, 3, 8), &["rope_fixed_angles"][..]),
        ];
        for (shape, names) in cases {
            let x64 = Tensor::randn(0f64, 2f64, shape, &dev).unwrap();
            let p64 = (Tensor::randn(0f64, 0.3f64, shape.2, &dev).unwrap() + 1.0).unwrap();
            let r64 = Tensor::randn(0f64, 1f64, shape, &dev).unwrap();
            fused_matches_composed(&x64, &p64, &r64, names);
        }
    }

    fn fused_matches_composed(x64: &Tensor, p64: &Tensor, r64: &Tensor, names: &[&str]) {
        let f32_ = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        for (name, f) in ops().into_iter().filter(|(n, _)| names.contains(n)) {
            let run = |x: &Tensor, p: &Tensor, r: &Tensor| {
                let (xv, pv) = (
                    candle_core::Var::from_tensor(x).unwrap(),
                    candle_core::Var::from_tensor(p).unwrap(),
                );
                let y = f(xv.as_tensor(), pv.as_tensor()).unwrap();
                let g = (&y * r).unwrap().sum_all().unwrap().backward().unwrap();
                let get = |v: &candle_core::Var| g.get(v).unwrap().to_dtype(DType::F64).unwrap();
                (y.to_dtype(DType::F64).unwrap(), get(&xv), get(&pv))
            };
            let (y, gx, gp) = run(&f32_(x64), &f32_(p64), &f32_(r64));
            let (y_ref, gx_ref, gp_ref) = run(x64, p64, r64);
            for (what, got, want) in [
                ("y", &y, &y_ref),
                ("dx", &gx, &gx_ref),
                ("dp", &gp, &gp_ref),
            ] {
                let scale = max_abs(want, &want.zeros_like().unwrap()).max(1e-12);
                let err = max_abs(got, want) / scale;
                assert!(
                    err < 1e-5,
                    "{name} {what}: fused f32 vs composed f64, {err} of the largest"
                );
            }
        }
    }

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

    #[test]
    fn exp_matches_std() {
        let mut worst = 0f32;
        for i in -8700..=0 {
            let x = i as f32 * 0.01;
            for got in [exp_f32::<false>(x), exp_f32::<true>(x)] {
                worst = worst.max((got - x.exp()).abs() / x.exp());
            }
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
    }

    #[test]
    fn tanh_matches_std_in_absolute_error() {
        let mut worst = 0f32;
        for i in -2000..=2000 {
            let u = i as f32 * 0.005;
            for got in [tanh_f32::<false>(u), tanh_f32::<true>(u)] {
                worst = worst.max((got - u.tanh()).abs());
            }
        }
        assert!(worst < 2e-7, "worst absolute error {worst}");
        assert_eq!(tanh_f32::<true>(100.0), 1.0);
        assert_eq!(tanh_f32::<false>(-100.0), -1.0);
    }

    #[test]
    fn fused_inference_linear_matches_the_matmul() {
        // K above the GEMM's K block (the bias then joins the sum early), a strided input,
        // no bias, and empty dims.
        let dev = &Device::Cpu;
        for (rows, k, n, bias) in [(37, 1100, 70, true), (5, 3, 4, false), (0, 8, 3, true)] {
            let w = Tensor::randn(0f32, 1.0, (n, k), dev).unwrap();
            let b = bias.then(|| Tensor::randn(0f32, 1.0, n, dev).unwrap());
            let x = Tensor::randn(0f32, 1.0, (2, k, rows), dev)
                .unwrap()
                .transpose(1, 2)
                .unwrap();
            let got = Linear::new(w.clone(), b.clone()).forward(&x).unwrap();
            let mut want = x.broadcast_matmul(&w.t().unwrap()).unwrap();
            if let Some(b) = &b {
                want = want.broadcast_add(b).unwrap();
            }
            assert_eq!(got.dims(), [2, rows, n]);
            if rows > 0 {
                let scale = (k as f64).sqrt();
                assert!(max_abs(&got, &want) < 1e-5 * scale, "{rows}x{k}x{n}");
            }
        }
        let zero_k = Linear::new(Tensor::zeros((3, 0), DType::F32, dev).unwrap(), None)
            .forward(&Tensor::zeros((2, 0), DType::F32, dev).unwrap())
            .unwrap();
        assert_eq!(zero_k.to_vec2::<f32>().unwrap(), [[0f32; 3]; 2]);
    }

    #[test]
    fn gelu_erf_matches_the_f64_definition() {
        // Against ½·x·(1 + erf(x/√2)) in f64 (candle's f64 gelu_erf): absolute error at most a
        // few 1e-7 relative to |x|, across the range and both tails.
        let xs: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.0025).collect();
        let x = Tensor::new(xs.as_slice(), &Device::Cpu).unwrap();
        let want: Vec<f64> = x
            .to_dtype(DType::F64)
            .unwrap()
            .gelu_erf()
            .unwrap()
            .to_vec1()
            .unwrap();
        // 100_000 elements: more than one parallel chunk.
        let many = x.repeat(13).unwrap();
        let got: Vec<f32> = gelu_erf(&many).unwrap().to_vec1().unwrap();
        for (i, (&g, &w)) in got.iter().zip(want.iter().cycle()).enumerate() {
            let err = (g as f64 - w).abs() / (xs[i % xs.len()].abs() as f64).max(1.0);
            assert!(err < 3e-7, "x = {}: {g} against {w}", xs[i % xs.len()]);
        }
        let tails: Vec<f32> = gelu_erf(&Tensor::new(&[-10f32, 10.0, 0.0], &Device::Cpu).unwrap())
            .unwrap()
            .to_vec1()
            .unwrap();
        // gelu(-10) = -10·Φ(-10) ≈ -7.6e-23.
        assert!(tails[0] <= 0.0 && tails[0] > -1e-21, "{}", tails[0]);
        assert_eq!(tails[1..], [10.0, 0.0]);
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
