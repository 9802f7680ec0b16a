//! Tensor comparisons shared by the test crates (included with `#[path]`).

use candle_core::Tensor;

/// max |a − b| over all elements (f32 tensors of one shape).
#[allow(dead_code)]
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap();
    d.max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// max |a − b| / max |b|: the error relative to the reference `b`'s scale.
#[allow(dead_code)]
pub fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let s = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
    max_abs(a, b) / s.to_scalar::<f32>().unwrap()
}
