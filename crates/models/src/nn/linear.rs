//! The models' dense projections, each one 2-D GEMM: [`Linear`] (`y = x·Wᵀ + b`, with an f32
//! CPU custom op, `LinearCpu`, that writes the bias and product in one pass and has its own
//! backward), its bf16 form for inference (`LinearBf16`, [`super::bf16_gemm`]) and
//! [`patch_embed`] (a stride-p `Conv2d` as a GEMM over the patches).

use std::sync::Arc;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::bf16_gemm::PackedBf16;
use super::gemm::{gemm_into, Mat};
use super::kernels::f32_slice;
use super::{cpu_bf16_products, fused_norms, is_cpu_f32, tracked};

/// `y = x·Wᵀ + b` as one 2-D GEMM over all leading dims (candle's `Linear` would run one GEMM per
/// batch entry against a broadcast weight).
#[derive(Debug, Clone)]
pub struct Linear {
    params: Params,
}

#[derive(Debug, Clone)]
enum Params {
    /// The weight `[out, in]` and bias `[out]` as loaded.
    Tensors {
        weight: Tensor,
        bias: Option<Tensor>,
    },
    /// Both rounded to bf16 and packed ([`Linear::with_bf16_products`]); the f32 tensors are
    /// dropped, so the layer holds half the weight bytes.
    Bf16(Arc<PackedBf16>),
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            params: Params::Tensors { weight, bias },
        }
    }

    /// Loads `weight` `[out, in]` and, if `bias`, `bias` `[out]` (PyTorch `nn.Linear` names);
    /// packed for bf16 products when [`super::set_cpu_bf16_products`] is on.
    pub fn load(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = if bias {
            Some(vb.get(out_dim, "bias")?)
        } else {
            None
        };
        let linear = Self::new(weight, bias);
        if cpu_bf16_products() {
            linear.with_bf16_products()
        } else {
            Ok(linear)
        }
    }

    /// This layer with its weight and bias rounded to bf16 and packed once, in place of the f32
    /// tensors: inference on f32 CPU inputs then multiplies in bf16 with f32 sums (`LinearBf16`),
    /// and any other input is an error naming why. Unchanged where that cannot apply: a trained
    /// weight (a variable: it changes every update), one off the CPU or not f32, or a CPU
    /// without AVX512-BF16.
    pub fn with_bf16_products(self) -> Result<Self> {
        let Params::Tensors { weight, bias } = &self.params else {
            return Ok(self);
        };
        let constant_f32 = |t: &Tensor| !t.track_op() && is_cpu_f32(t);
        if !constant_f32(weight) || !bias.as_ref().is_none_or(constant_f32) {
            return Ok(self);
        }
        let (n, k) = weight.dims2()?;
        let w = weight.flatten_all()?.to_vec1::<f32>()?;
        let b = bias.as_ref().map(Tensor::to_vec1::<f32>).transpose()?;
        Ok(match PackedBf16::pack(&w, n, k, b.as_deref()) {
            Some(packed) => Self {
                params: Params::Bf16(Arc::new(packed)),
            },
            None => self,
        })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let (y, out_dim) = match &self.params {
            Params::Bf16(packed) => {
                if !is_cpu_f32(x) || x.track_op() {
                    candle_core::bail!(
                        "linear: packed for bf16 products (--dtype bf16 on the CPU), which take \
                         f32 CPU inputs outside a backward pass; got {:?} on {:?}{}",
                        x.dtype(),
                        x.device().location(),
                        if x.track_op() { " with a gradient" } else { "" }
                    );
                }
                let y = x2
                    .contiguous()?
                    .apply_op1_no_bwd(&LinearBf16(Arc::clone(packed)))?;
                (y, packed.n())
            }
            Params::Tensors { weight, bias } => {
                (forward_tensors(&x2, weight, bias.as_ref())?, weight.dim(0)?)
            }
        };
        let mut out = dims.to_vec();
        *out.last_mut().unwrap() = out_dim;
        y.reshape(out)
    }
}

/// `x2 [rows, in] · weightᵀ (+ bias)`: [`LinearCpu`] for f32 on the CPU with a contiguous
/// weight and bias (it replaces a zero-filled matmul output and a second pass adding the bias,
/// and in training its backward writes `dW` in the weight's layout — candle's matmul backward
/// produces `dWᵀ`, added to the gradient through a strided copy — and sums `db` in parallel),
/// candle's matmul elsewhere.
fn forward_tensors(x2: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let cpu_f32 = |t: &Tensor| is_cpu_f32(t) && t.is_contiguous();
    if is_cpu_f32(x2) && cpu_f32(weight) && bias.is_none_or(cpu_f32) {
        let train = tracked(&[x2, weight]) || bias.is_some_and(|b| b.track_op());
        return match (bias, train) {
            (Some(b), false) => x2.apply_op3_no_bwd(weight, b, &LinearCpu),
            (None, false) => x2.apply_op2_no_bwd(weight, &LinearCpu),
            (Some(b), true) => x2.apply_op3(weight, b, LinearCpu),
            (None, true) => x2.apply_op2(weight, LinearCpu),
        };
    }
    let y = x2.matmul(&weight.t()?)?;
    match bias {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// `x[M, K] · W[N, K]ᵀ (+ b[N])` on the CPU in f32, with its backward: the output starts as the
/// bias rows (or is left for the GEMM to write, unread) and the GEMM adds the product to it, so
/// there is no zero fill and no bias pass. The bias joins the sum before the GEMM's K blocks
/// after the first rather than after the last: a reassociation for K above the GEMM's K block
/// (a few hundred). Backward: `dx = g·W`, `dW = gᵀ·x`, `db = Σ_rows g`, each only for an input
/// that takes part in the backward pass.
struct LinearCpu;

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

/// `x[M, K] · W[N, K]ᵀ (+ b[N])` on the CPU with bf16 products and f32 sums, W and b packed
/// at load ([`PackedBf16`]); inference only (no backward).
struct LinearBf16(Arc<PackedBf16>);

impl candle_core::CustomOp1 for LinearBf16 {
    fn name(&self) -> &'static str {
        "linear-bf16"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let (m, k) = l.shape().dims2()?;
        if k != self.0.k() {
            candle_core::bail!(
                "linear-bf16: input [{m}, {k}] against weight [{}, {}]",
                self.0.n(),
                self.0.k()
            );
        }
        let y = self.0.matmul(x, m);
        Ok((candle_core::CpuStorage::F32(y), (m, self.0.n()).into()))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::max_abs;
    use candle_core::{DType, Device};

    /// The packed bf16 form against the f32 layer on a 3-D, strided input: within bf16
    /// rounding, and not the f32 result itself; variables (training) keep the f32 path.
    #[test]
    fn bf16_products_stay_within_bf16_rounding() {
        if !crate::nn::bf16_gemm::available() {
            eprintln!("skipped: this CPU has no AVX512-BF16");
            return;
        }
        let dev = &Device::Cpu;
        let (k, n) = (300, 45);
        let w = Tensor::randn(0f32, 1.0, (n, k), dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, k, 13), dev)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        let f32_layer = Linear::new(w.clone(), Some(b.clone()));
        let want = f32_layer.forward(&x).unwrap();
        let bf16_layer = f32_layer.clone().with_bf16_products().unwrap();
        assert!(matches!(bf16_layer.params, Params::Bf16(_)));
        let got = bf16_layer.forward(&x).unwrap();
        assert_eq!(got.dims(), [2, 13, n]);
        let rel = max_abs(&got, &want) / (k as f64).sqrt();
        assert!(rel < 2e-2 && rel > 1e-6, "bf16 against f32: {rel}");
        let var = candle_core::Var::from_tensor(&w).unwrap();
        let trained = Linear::new(var.as_tensor().clone(), Some(b))
            .with_bf16_products()
            .unwrap();
        assert!(
            matches!(trained.params, Params::Tensors { .. }),
            "a variable's weight must stay f32"
        );
        // A packed layer names what it cannot take.
        let e = bf16_layer
            .forward(&x.to_dtype(DType::F16).unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("packed for bf16 products"), "{e}");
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
}
