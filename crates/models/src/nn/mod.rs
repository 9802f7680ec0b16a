//! Layers shared by the models.
//!
//! candle 0.11's fused kernels (softmax, layer norm, RMS norm, RoPE) record no backward pass: a
//! gradient through them is silently lost. So every norm / softmax / RoPE here dispatches on
//! [`Tensor::track_op`]: inputs that take part in a backward pass (a variable, or computed from
//! one) go through ops that record one — on the CPU in f32 our own fused ops with hand-written
//! backward passes (`fused_norms`, and the softmax and GELU ops of `softmax` and `activations`),
//! elsewhere a differentiable composition of primitive ops; everything else (inference, frozen
//! towers such as VGGT) keeps the fused inference kernels. All agree to float rounding (tested).
//!
//! One job per file:
//! - `linear`: [`Linear`] (one GEMM over all leading dims, with an f32 CPU op and its backward)
//!   and [`patch_embed`];
//! - `bf16_gemm`: bf16 products with f32 sums on AVX512-BF16 CPUs (`Linear`'s inference form
//!   under [`set_cpu_bf16_products`]);
//! - `gemm`: checked wrappers over the `gemm` crate for strided f32 operands (`Linear`,
//!   attention);
//! - `norms`: [`LayerNorm`], [`layer_norm`], [`rms_norm`]; `fused_norms`: their f32 CPU
//!   training ops, and RoPE's;
//! - `rope`: [`rope()`];
//! - `softmax`: [`softmax_last_dim`], [`masked_softmax`], [`softmax_last_dim_inplace`] and the
//!   vectorised row kernels;
//! - `activations`: [`gelu_tanh`], [`gelu_erf`] and the tanh form's backward;
//! - `attention`: [`sdpa`], [`attention_cpu`] with its [`CpuMask`];
//! - `kernels`: what the CPU kernels share (custom-op input slices, parallel maps, SIMD
//!   dispatch, branch-free `exp` / `tanh`);
//! - here: the dispatch predicates [`is_cpu_f32`] and `tracked`, and [`compute_dtype`].
//!
//! The tests here check the ops against each other (fused against composed, f32 against f64)
//! and their gradients by finite differences; each file's own tests check its kernels.

use candle_core::{DType, Tensor};

mod activations;
mod attention;
pub mod bf16_gemm;
mod fused_norms;
mod gemm;
mod kernels;
mod linear;
mod norms;
mod rope;
mod softmax;

pub use activations::{gelu_erf, gelu_tanh};
pub(crate) use attention::softmax_dtype;
pub use attention::{attention_cpu, sdpa, CpuMask};
pub use linear::{patch_embed, Linear};
pub use norms::{layer_norm, rms_norm, LayerNorm};
pub use rope::rope;
pub use softmax::{masked_softmax, softmax_last_dim, softmax_last_dim_inplace};

/// Whether [`Linear::load`] packs weights, and [`attention_cpu`] packs k and v, for bf16
/// products ([`set_cpu_bf16_products`]).
static CPU_BF16_PRODUCTS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes every [`Linear`] loaded from now on multiply in bf16 (f32 sums) on the CPU
/// ([`Linear::with_bf16_products`]), and [`attention_cpu`]'s two products too: the CPU's `--dtype
/// bf16` (issue 16 §2), where the model keeps f32 activations, norms, softmax, RoPE and attention
/// scores, and only the dense layers' and attention's products round their operands to bf16. A process-wide setting, like the thread count: the commands set it
/// once, before loading. Refused (naming why) on a CPU without AVX512-BF16.
pub fn set_cpu_bf16_products(on: bool) -> std::result::Result<(), String> {
    if on && !bf16_gemm::available() {
        return Err(
            "bf16 products on the CPU need AVX-512F with AVX512-BF16, which this CPU lacks \
             (candle's CPU matmul has no bf16 kernel); use f32 or f16"
                .into(),
        );
    }
    CPU_BF16_PRODUCTS.store(on, std::sync::atomic::Ordering::Relaxed);
    Ok(())
}

/// Whether [`set_cpu_bf16_products`] is on.
pub fn cpu_bf16_products() -> bool {
    CPU_BF16_PRODUCTS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Whether any of `ts` takes part in a backward pass.
pub(crate) fn tracked(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// Whether `t` is an f32 tensor on the CPU: where the hand-written kernels here apply (fused
/// differentiable ops, blocked attention); elsewhere the composed forms run.
pub fn is_cpu_f32(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu()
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module, Result, D};

    pub(super) fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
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
    pub(super) fn test_mask(last: usize, dtype: DType) -> Result<Tensor> {
        let m: Vec<f64> = (0..3 * last)
            .map(|i| if i % last == i / last + 1 { -1e9 } else { 0.0 })
            .collect();
        Tensor::from_vec(m, (1, 1, 3, last), &Device::Cpu)?.to_dtype(dtype)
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
}
