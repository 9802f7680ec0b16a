//! The routing heads' dropout (paper line 922) is active in training and off at inference.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;

use candle_nn::VarBuilder;
use strata_vla::router::{GeometryRouter, HeadDropout, RouterConfig};

fn inputs() -> [Tensor; 5] {
    let dev = Device::Cpu;
    let (b, l, nv, d) = (3, 5, 7, 32);
    [
        Tensor::randn(0f32, 1.0, (b, l, d), &dev).unwrap(),
        Tensor::ones((b, l), DType::U8, &dev).unwrap(),
        Tensor::randn(0f32, 1.0, (b, nv, d), &dev).unwrap(),
        Tensor::ones((b, nv), DType::U8, &dev).unwrap(),
        Tensor::new(&[0.9f32, 0.6, 0.8], &dev).unwrap(),
    ]
}

fn alpha(r: &GeometryRouter, x: &[Tensor; 5], d: Option<HeadDropout>) -> Vec<f32> {
    r.forward_t(&x[0], &x[1], &x[2], &x[3], &x[4], d)
        .unwrap()
        .alpha
        .to_vec1()
        .unwrap()
}

#[test]
fn dropout_changes_alpha_in_training_only() {
    let mut cfg = RouterConfig::new(32);
    cfg.router_hidden = 64;
    let (d, h) = (32, 64);
    let rand = |shape: &[usize]| Tensor::randn(0f32, 0.5, shape, &Device::Cpu).unwrap();
    let mut w = HashMap::new();
    for head in ["text_proj", "vis_proj"] {
        w.insert(format!("{head}.weight"), rand(&[h, d]));
        w.insert(format!("{head}.bias"), rand(&[h]));
    }
    for head in ["text_out", "occ_out", "crowd_out"] {
        w.insert(format!("{head}.weight"), rand(&[1, h]));
        w.insert(format!("{head}.bias"), rand(&[1]));
    }
    for scalar in ["w_text", "w_vis", "b"] {
        w.insert(scalar.to_string(), rand(&[1]));
    }
    let r =
        GeometryRouter::new(&cfg, VarBuilder::from_tensors(w, DType::F32, &Device::Cpu)).unwrap();
    let x = inputs();
    let inference = r
        .forward(&x[0], &x[1], &x[2], &x[3], &x[4])
        .unwrap()
        .alpha
        .to_vec1::<f32>()
        .unwrap();
    // Inference is deterministic and equals the no-dropout pass.
    for _ in 0..3 {
        assert_eq!(alpha(&r, &x, None), inference);
    }
    let train = |seed| alpha(&r, &x, Some(HeadDropout { p: 0.1, seed }));
    assert_ne!(train(1), inference, "dropout had no effect in training");
    assert_ne!(train(1), train(2), "different updates draw different masks");
    assert_eq!(
        train(7),
        train(7),
        "the masks are a function of the seed (exact resume)"
    );
    assert_eq!(
        alpha(&r, &x, Some(HeadDropout { p: 0.0, seed: 1 })),
        inference,
        "p = 0 is no dropout"
    );
}
