//! Geometry memory (Eq. 1): token selection, shapes at 518², and the camera-frame path.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use strata_models::vggt::{Aggregator, AggregatorConfig, DinoConfig};
use strata_vla::geometry::{geometry_memory, MEMORY_STRIDE};
use strata_vla::GeometryEncoder;

#[path = "../../../tests/support/compare.rs"]
mod compare;
use compare::max_abs;

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");

#[test]
fn memory_keeps_even_rows_and_cols_view_major() {
    // Token value = view * 1000 + token index, so the selection is visible in the output.
    let (s, psi, h, w) = (2usize, 5usize, 5usize, 4usize);
    let p = psi + h * w;
    let data: Vec<f32> = (0..s)
        .flat_map(|v| (0..p).flat_map(move |t| [(v * 1000 + t) as f32, -((v * 1000 + t) as f32)]))
        .collect();
    let layer = Tensor::from_vec(data, (1, s, p, 2), &Device::Cpu).unwrap();
    let mem = geometry_memory(&layer, psi, (h, w), 2).unwrap();
    assert_eq!(mem.dims(), &[1, s * 3 * 2, 2]);
    let got: Vec<f32> = mem
        .narrow(2, 0, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let mut want = Vec::new();
    for v in 0..s {
        for r in (0..h).step_by(2) {
            for c in (0..w).step_by(2) {
                want.push((v * 1000 + psi + r * w + c) as f32);
            }
        }
    }
    assert_eq!(got, want);
    assert!(geometry_memory(&layer, 4, (h, w), 2).is_err());
}

fn encoder_518() -> GeometryEncoder {
    // The vggt_518 fixture's sizes: 518², embed 32, DINO and trunk depth 1, 2 heads.
    let cfg = AggregatorConfig {
        embed_dim: 32,
        depth: 1,
        num_heads: 2,
        dino: Some(DinoConfig {
            embed_dim: 32,
            depth: 1,
            num_heads: 2,
            ..DinoConfig::default()
        }),
        ..AggregatorConfig::default()
    };
    let all =
        candle_core::safetensors::load(format!("{FIXTURES}/vggt_518.safetensors"), &Device::Cpu)
            .unwrap();
    let vb = VarBuilder::from_tensors(all, DType::F32, &Device::Cpu);
    GeometryEncoder::new(Aggregator::new(&cfg, vb.pp("aggregator")).unwrap())
}

#[test]
fn camera_frames_become_361_tokens_per_view() {
    let enc = encoder_518();
    assert_eq!(enc.tokens_per_view(), 361);
    assert_eq!(enc.dim(), 64);
    // Two 256×256 uint8 HWC views (LIBERO's camera size), one sequence.
    let frames = (Tensor::rand(0f32, 255f32, (2, 256, 256, 3), &Device::Cpu).unwrap())
        .to_dtype(DType::U8)
        .unwrap();
    let mem = enc.encode(&frames).unwrap();
    assert_eq!(mem.dims(), &[1, 722, 64]);

    // Same result as running the steps by hand.
    let images = enc.prepare(&frames).unwrap();
    assert_eq!(images.dims(), &[1, 2, 3, 518, 518]);
    let out = enc.aggregator().forward(&images).unwrap();
    let by_hand =
        geometry_memory(out.last(), out.patch_start_idx, out.grid, MEMORY_STRIDE).unwrap();
    assert_eq!(max_abs(&mem, &by_hand), 0.0);

    // Float CHW views in [0, 1] at the model size pass through unchanged.
    let f = Tensor::rand(0f32, 1f32, (1, 1, 3, 518, 518), &Device::Cpu).unwrap();
    let same = enc.prepare(&f).unwrap();
    assert_eq!(max_abs(&same, &f), 0.0);
}

#[test]
fn bad_views_are_refused() {
    let enc = encoder_518();
    let rgba = Tensor::zeros((1, 2, 64, 64, 4), DType::U8, &Device::Cpu).unwrap();
    assert!(enc
        .encode(&rgba)
        .unwrap_err()
        .to_string()
        .contains("got 4 channels"));
    let flat = Tensor::zeros((64, 64), DType::U8, &Device::Cpu).unwrap();
    assert!(enc
        .encode(&flat)
        .unwrap_err()
        .to_string()
        .contains("views must be"));
}
