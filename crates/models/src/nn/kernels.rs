//! The building blocks of the hand-written CPU kernels of `nn`: reading a custom op's f32
//! input (`f32_slice`), element-wise maps over it in parallel pieces (`elementwise`,
//! `par_map`), the run-time SIMD dispatch (`simd_dispatch!`, `madd`) and the branch-free
//! `exp` / `tanh` that let the kernels' loops vectorise. Shared by the GELU, softmax,
//! attention, linear and fused norm kernels, so they live apart from each of them.

use candle_core::Result;

/// The contiguous f32 slice of a custom op's CPU input.
pub(super) fn f32_slice<'a>(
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

/// A custom op's element-wise forward: `f` over the contiguous f32 input, in parallel pieces.
pub(super) fn elementwise(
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

/// Elements per task of [`par_map`]: large enough that a task outweighs rayon's hand-off.
pub(super) const MAP_CHUNK: usize = 1 << 14;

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
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),*) => $body:ident) => {
        simd_dispatch!($(#[$m])* $vis fn $name($($a: $t),*) -> () => $body);
    };
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),*) -> $r:ty => $body:ident) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) -> $r {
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

pub(super) use simd_dispatch;

/// `a·b + c`: one rounding (an FMA instruction) in the vector builds of [`simd_dispatch!`],
/// two in the baseline build, where `mul_add` would be a slow software routine.
#[inline(always)]
pub(super) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `exp(x)` for f32 (Cephes `expf`: range reduction by ln 2 and a degree-6 polynomial, about
/// 1 ulp); branch-free so that loops over it vectorise.
#[inline(always)]
pub(super) fn exp_f32<const FMA: bool>(x: f32) -> f32 {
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

/// `tanh(u) = 1 − 2 / (exp(2u) + 1)` on [`exp_f32`]: branch-free, so the GELU loops vectorise
/// (libm's `tanhf` was a tenth of a training update). Absolute error ~1e-7, which is what GELU's
/// `1 + t` and `1 − t²` see; exactly ±1 in the tails.
#[inline(always)]
pub(super) fn tanh_f32<const FMA: bool>(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32::<FMA>(2.0 * u) + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
