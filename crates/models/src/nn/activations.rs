//! GELU, tanh-approximated ([`gelu_tanh`]) and exact ([`gelu_erf`]): vectorised, parallel f32
//! CPU kernels built on the branch-free `exp` / `tanh` of `kernels`, and the tanh form's
//! hand-written backward (`GeluTanhGrad`); other dtypes and devices keep candle's ops.

use candle_core::{Result, Tensor};

use super::is_cpu_f32;
use super::kernels::{elementwise, exp_f32, f32_slice, madd, simd_dispatch, tanh_f32, MAP_CHUNK};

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

const SQRT_2_OVER_PI: f32 = 0.797_884_6;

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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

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
}
