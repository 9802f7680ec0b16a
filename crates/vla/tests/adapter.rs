//! Geometry Adapter properties beyond the golden fixture: zero init is exactly the identity, and
//! only image-token rows ever change.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use strata_vla::{GeometryAdapter, GeometryAdapterConfig};

fn cfg() -> GeometryAdapterConfig {
    GeometryAdapterConfig {
        hidden_size: 16,
        geometry_dim: 12,
        interaction_dim: 8,
        num_heads: 2,
        layer_norm_eps: 1e-5,
    }
}

fn weights(zero_up: bool) -> HashMap<String, Tensor> {
    let spec = strata_models::checkpoint::record_params(|vb| {
        GeometryAdapter::new(&cfg(), vb).map_err(|e| candle_core::Error::Msg(e.to_string()))
    })
    .unwrap();
    let mut w =
        strata_models::checkpoint::random_tensors(&spec, 0.3, 5, DType::F32, &Device::Cpu).unwrap();
    if zero_up {
        w.insert(
            "up_proj.weight".into(),
            Tensor::zeros((16, 8), DType::F32, &Device::Cpu).unwrap(),
        );
        w.insert(
            "up_proj.bias".into(),
            Tensor::zeros(16, DType::F32, &Device::Cpu).unwrap(),
        );
    }
    w.insert(
        "gamma".into(),
        Tensor::ones(1, DType::F32, &Device::Cpu).unwrap(),
    );
    w
}

fn run(zero_up: bool) -> (Tensor, Tensor, Tensor) {
    let ga = GeometryAdapter::new(
        &cfg(),
        VarBuilder::from_tensors(weights(zero_up), DType::F32, &Device::Cpu),
    )
    .unwrap();
    let x = Tensor::randn(0f32, 1f32, (2, 6, 16), &Device::Cpu).unwrap();
    let mask = Tensor::new(&[[1u8, 1, 1, 0, 0, 0], [1, 1, 1, 1, 0, 0]], &Device::Cpu).unwrap();
    let mem = Tensor::randn(0f32, 1f32, (2, 5, 12), &Device::Cpu).unwrap();
    let alpha = Tensor::new(&[1f32, 0.5], &Device::Cpu).unwrap();
    let (out, _) = ga.forward(&x, &mask, &mem, &alpha).unwrap();
    (x, out, mask)
}

#[test]
fn zero_initialised_adapter_is_the_identity() {
    let (x, out, _) = run(true);
    let same: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
    let orig: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(same, orig, "bit for bit");
}

#[test]
fn only_image_tokens_change() {
    let (x, out, mask) = run(false);
    let d = (out - &x)
        .unwrap()
        .abs()
        .unwrap()
        .sum(2)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let m = mask.to_vec2::<u8>().unwrap();
    for (row, mrow) in d.iter().zip(&m) {
        for (v, &is_img) in row.iter().zip(mrow) {
            if is_img == 1 {
                assert!(*v > 0.0);
            } else {
                assert_eq!(*v, 0.0);
            }
        }
    }
}

#[test]
fn parameter_count_matches_the_weights() {
    let n: usize = weights(false).values().map(|t| t.elem_count()).sum();
    assert_eq!(GeometryAdapter::num_params(&cfg()), n);
}
