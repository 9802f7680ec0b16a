//! `Checkpoint::check_finite` reads the exponent bits of every stored float dtype (issue 13).

use candle_core::{DType, Device, Tensor};
use strata_models::checkpoint::Checkpoint;

#[test]
fn non_finite_values_are_found_in_every_float_dtype() {
    let dir = tempfile::tempdir().unwrap();
    for dtype in [DType::F32, DType::F64, DType::BF16, DType::F16] {
        for (bad, name) in [(f64::NAN, "nan"), (f64::INFINITY, "inf"), (1.5, "finite")] {
            let values = Tensor::new(&[0.25f64, -2.0, bad, 7.0], &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let path = dir.path().join(format!("{dtype:?}_{name}.safetensors"));
            let ok = Tensor::zeros((2, 2), dtype, &Device::Cpu).unwrap();
            candle_core::safetensors::save(
                &[("a.ok".to_string(), ok), ("b.values".to_string(), values)]
                    .into_iter()
                    .collect(),
                &path,
            )
            .unwrap();
            let result = Checkpoint::open(&path).unwrap().check_finite();
            if name == "finite" {
                result.unwrap();
            } else {
                let e = result.unwrap_err().to_string();
                assert!(
                    e.contains("tensor `b.values`") && e.contains("1 non-finite"),
                    "{dtype:?} {name}: {e}"
                );
            }
        }
    }
}
