//! The privileged depth geometry expert: back-projection, pooling and normals against
//! closed-form scenes, and the fixed lift to the memory width.

use candle_core::Device;
use strata_vla::depth::{DepthGeometry, DepthGeometryConfig, DepthView, CELL_FEATURES};

fn k(f: f64, cx: f64, cy: f64) -> [[f64; 3]; 3] {
    [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]
}

/// A `size`² view of the plane Z = z0 + a·X (pixel centres, exact).
fn tilted_plane(size: usize, f: f64, z0: f64, a: f64) -> DepthView {
    let c = size as f64 / 2.0;
    let depth = (0..size * size)
        .map(|i| {
            let u = (i % size) as f64 + 0.5;
            (z0 / (1.0 - a * (u - c) / f)) as f32
        })
        .collect();
    DepthView {
        depth,
        height: size,
        width: size,
        intrinsics: k(f, c, c),
    }
}

fn expert(grid: usize, dim: usize) -> DepthGeometry {
    let mut cfg = DepthGeometryConfig::new(dim);
    cfg.grid = grid;
    DepthGeometry::new(cfg).unwrap()
}

#[test]
fn pixels_back_project_with_the_intrinsics() {
    // 2×2 pixels at depth 1, f = 1, principal point at the centre: points (±0.5, ±0.5, 1).
    let v = DepthView {
        depth: vec![1.0, 1.0, 1.0, 3.0],
        height: 2,
        width: 2,
        intrinsics: k(1.0, 1.0, 1.0),
    };
    let f = expert(1, 8).cell_features(&v, 0).unwrap();
    assert_eq!(f.len(), 1);
    // Mean of (-0.5,-0.5,1), (0.5,-0.5,1), (-0.5,0.5,1), (1.5,1.5,3).
    let want = [0.25, 0.25, 1.5];
    for (got, w) in f[0][..3].iter().zip(want) {
        assert!((got - w).abs() < 1e-12, "{:?}", &f[0][..3]);
    }
    // Depth spread: std of {1, 1, 1, 3} = sqrt(0.75).
    assert!((f[0][3] - 0.75f64.sqrt()).abs() < 1e-12);
    assert_eq!(f[0][7], 1.0, "all pixels valid");
}

#[test]
fn plane_normals_and_depth_match_the_closed_form() {
    let e = expert(4, 8);
    // Facing the camera: normal (0, 0, −1), mean Z 2, no spread.
    for cell in e
        .cell_features(&tilted_plane(32, 40.0, 2.0, 0.0), 0)
        .unwrap()
    {
        assert!((cell[2] - 2.0).abs() < 1e-5 && cell[3] < 1e-5, "{cell:?}");
        assert!(
            (cell[6] + 1.0).abs() < 1e-9 && cell[4].abs() < 1e-9,
            "{cell:?}"
        );
    }
    // Z = 2 + 0.5·X: normal ∝ (0.5, 0, −1) towards the camera.
    let want = [0.5 / 1.25f64.sqrt(), 0.0, -1.0 / 1.25f64.sqrt()];
    for cell in e
        .cell_features(&tilted_plane(32, 40.0, 2.0, 0.5), 0)
        .unwrap()
    {
        for (got, w) in cell[4..7].iter().zip(want) {
            assert!(
                (got - w).abs() < 1e-4,
                "normal {:?} vs {want:?}",
                &cell[4..7]
            );
        }
        assert!((cell[2] - (2.0 + 0.5 * cell[0])).abs() < 1e-2, "{cell:?}");
    }
}

#[test]
fn missing_depth_counts_as_invalid() {
    let mut v = tilted_plane(8, 10.0, 1.0, 0.0);
    for z in v.depth.iter_mut().take(32) {
        *z = 0.0; // the top half
    }
    v.depth[40] = f32::NAN;
    let f = expert(2, 8).cell_features(&v, 1).unwrap();
    assert_eq!((f[0][7], f[1][7]), (0.0, 0.0), "top cells have no depth");
    assert_eq!(f[0][..7], [0.0; 7]);
    assert_eq!(f[2][7], 15.0 / 16.0);
    assert_eq!(f[3][10], 1.0, "view index");
    assert_eq!((f[0][8], f[0][9], f[3][8], f[3][9]), (-0.5, -0.5, 0.5, 0.5));
}

#[test]
fn the_memory_has_the_vggt_layout_and_keeps_near_scenes_near() {
    let e = expert(19, 64);
    let a = tilted_plane(64, 80.0, 1.0, 0.0);
    let m = e
        .memory(&[a.clone(), tilted_plane(64, 80.0, 1.5, 0.3)], &Device::Cpu)
        .unwrap();
    assert_eq!(m.dims(), [1, 2 * 361, 64]);
    // Deterministic, unit-norm tokens (random Fourier features: (2/D)·Σcos² ≈ 1).
    let again = e
        .memory(&[a.clone(), tilted_plane(64, 80.0, 1.5, 0.3)], &Device::Cpu)
        .unwrap();
    let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(flat(&m), flat(&again));
    let tok = &flat(&m)[..64];
    let norm = tok.iter().map(|x| x * x).sum::<f32>();
    assert!((0.5..1.5).contains(&norm), "token norm² {norm}");
    // 1 cm closer stays far nearer in memory than 50 cm closer.
    let dist = |x: &DepthView| {
        let (p, q) = (
            flat(&e.memory(std::slice::from_ref(&a), &Device::Cpu).unwrap()),
            flat(&e.memory(std::slice::from_ref(x), &Device::Cpu).unwrap()),
        );
        p.iter()
            .zip(&q)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt()
    };
    let (near, far) = (
        dist(&tilted_plane(64, 80.0, 1.01, 0.0)),
        dist(&tilted_plane(64, 80.0, 1.5, 0.0)),
    );
    assert!(near < 0.2 * far, "near {near} far {far}");
    assert_eq!(CELL_FEATURES, 11);
}

#[test]
fn bad_views_are_named() {
    let e = expert(2, 8);
    let mut v = tilted_plane(4, 2.0, 1.0, 0.0);
    v.depth.pop();
    let err = e
        .memory(&[tilted_plane(4, 2.0, 1.0, 0.0), v], &Device::Cpu)
        .unwrap_err();
    assert!(
        err.to_string().contains("depth view 1: 15 values for 4×4"),
        "{err}"
    );
    let mut v = tilted_plane(4, 2.0, 1.0, 0.0);
    v.intrinsics[0][0] = 0.0;
    assert!(e
        .cell_features(&v, 0)
        .unwrap_err()
        .to_string()
        .contains("fx 0"));
    assert!(e.memory(&[], &Device::Cpu).is_err());
}
