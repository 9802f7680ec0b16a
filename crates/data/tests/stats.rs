//! Percentile clipping + z-score statistics and openpi's `norm_stats.json`.

use strata_data::stats::{read_openpi_norm_stats, write_openpi_norm_stats, ClipNorm};
use strata_data::Error;
use strata_models::processing::{NormMode, NormStatsFile, OPENPI_EPS};

/// Six rows, three dims (the third constant).
const ROWS: [[f32; 3]; 6] = [
    [1.0, -3.0, 0.5],
    [2.0, -1.0, 0.5],
    [3.0, 0.0, 0.5],
    [4.0, 2.0, 0.5],
    [100.0, 5.0, 0.5],
    [-7.0, 40.0, 0.5],
];

fn rows() -> Vec<&'static [f32]> {
    ROWS.iter().map(|r| r.as_slice()).collect()
}

fn close(a: f32, b: f64, what: &str) {
    let tol = 1e-6 * b.abs().max(1.0);
    assert!((a as f64 - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn percentiles_match_numpy_linear_quantiles() {
    let s = ClipNorm::fit(&rows()).unwrap();
    // np.quantile(x, q) (linear): virtual index (n - 1)·q = 0.05 and 4.95 for n = 6.
    // dim 0 sorted [-7, 1, 2, 3, 4, 100]: -7 + 0.05·8 = -6.6; 4 + 0.95·96 = 95.2.
    // dim 1 sorted [-3, -1, 0, 2, 5, 40]: -3 + 0.05·2 = -2.9; 5 + 0.95·35 = 38.25.
    // (numpy 2.4: np.quantile(rows, [0.01, 0.99], axis=0) gives the same.)
    let q01 = [-6.6, -2.9, 0.5];
    let q99 = [95.2, 38.25, 0.5];
    // Clipped dim 0: [1, 2, 3, 4, 95.2, -6.6]; dim 1: [-2.9, -1, 0, 2, 5, 38.25].
    // np.mean / np.std (ddof 0) of those, in float64:
    let mean = [16.433333333333337, 6.891666666666668, 0.5];
    let std = [35.39367489004529, 14.23904305851423, 0.0];
    for d in 0..3 {
        close(s.q01[d], q01[d], &format!("q01[{d}]"));
        close(s.q99[d], q99[d], &format!("q99[{d}]"));
        close(s.mean[d], mean[d], &format!("mean[{d}]"));
        close(s.std[d], std[d], &format!("std[{d}]"));
    }

    // 0..=100: the 1st/99th percentiles are 1 and 99 exactly.
    let column: Vec<[f32; 1]> = (0..=100).map(|v| [v as f32]).collect();
    let refs: Vec<&[f32]> = column.iter().map(|r| r.as_slice()).collect();
    let s = ClipNorm::fit(&refs).unwrap();
    assert_eq!((s.q01[0], s.q99[0]), (1.0, 99.0));
    assert_eq!(s.mean[0], 50.0);

    // Three values: virtual indices 0.02 and 1.98 (numpy's γ ≥ 0.5 branch): 0.2 and 19.8.
    let three = [[0.0f32], [20.0], [10.0]];
    let refs: Vec<&[f32]> = three.iter().map(|r| r.as_slice()).collect();
    let s = ClipNorm::fit(&refs).unwrap();
    close(s.q01[0], 0.2, "q01 of 3");
    close(s.q99[0], 19.8, "q99 of 3");
}

#[test]
fn apply_clips_then_normalizes_and_invert_round_trips() {
    let s = ClipNorm::fit(&rows()).unwrap();
    let z = |v: f64, d: usize| (v - s.mean[d] as f64) / (s.std[d] as f64 + 1e-6);

    // Out of range: clipped to q99 / q01 first.
    let y = s.apply(&[200.0, -100.0, 0.5]).unwrap();
    close(y[0], z(s.q99[0] as f64, 0), "clipped high");
    close(y[1], z(s.q01[1] as f64, 1), "clipped low");
    assert_eq!(y[2], 0.0); // constant dim: (0.5 - 0.5) / (0 + 1e-6)
    assert!(y[0] > 0.0 && y[1] < 0.0);
    // Clipping changes the result: without it the first value would be far larger.
    assert!((y[0] as f64) < z(200.0, 0) / 2.0);

    // In range: plain z-score, and invert gives the input back.
    let x = [3.5f32, 1.25, 0.5];
    let y = s.apply(&x).unwrap();
    for d in 0..3 {
        close(y[d], z(x[d] as f64, d), &format!("z[{d}]"));
    }
    let back = s.invert(&y).unwrap();
    for d in 0..3 {
        close(back[d], x[d] as f64, &format!("round trip [{d}]"));
    }
    // Out of range, invert gives the clipped value.
    let back = s.invert(&s.apply(&[200.0, -100.0, 0.5]).unwrap()).unwrap();
    close(back[0], s.q99[0] as f64, "inverted clip high");
    close(back[1], s.q01[1] as f64, "inverted clip low");

    assert!(matches!(s.apply(&[1.0, 2.0]), Err(Error::Input(_))));
    assert!(matches!(
        s.invert(&[1.0, 2.0, 3.0, 4.0]),
        Err(Error::Input(_))
    ));
}

#[test]
fn fit_errors_name_the_row() {
    assert!(matches!(ClipNorm::fit(&[]), Err(Error::Input(_))));
    let ragged: Vec<&[f32]> = vec![&[1.0, 2.0], &[3.0, 4.0], &[5.0]];
    let Err(Error::Input(m)) = ClipNorm::fit(&ragged) else {
        panic!("ragged rows accepted")
    };
    assert!(m.contains("row 2"), "{m}");
    let nan: Vec<&[f32]> = vec![&[1.0, 2.0], &[f32::NAN, 4.0]];
    let Err(Error::Input(m)) = ClipNorm::fit(&nan) else {
        panic!("NaN accepted")
    };
    assert!(m.contains("row 1"), "{m}");
    let empty: Vec<&[f32]> = vec![&[]];
    assert!(matches!(ClipNorm::fit(&empty), Err(Error::Input(_))));
}

/// Distance in f64 ulps (same sign).
fn ulps(a: f64, b: f64) -> u64 {
    assert_eq!(a.is_sign_negative(), b.is_sign_negative(), "{a} vs {b}");
    a.to_bits().abs_diff(b.to_bits())
}

/// Equal up to one f32 ulp (the stats may be read an f64 ulp or two off).
fn assert_all_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= y.abs() * f32::EPSILON,
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

#[test]
fn openpi_norm_stats_round_trip_through_norm_stats_file() {
    let state = ClipNorm::fit(&rows()).unwrap();
    let action_rows: Vec<[f32; 2]> = (0..50)
        .map(|i| [i as f32 * 0.1, (i * i) as f32 - 3.0])
        .collect();
    let refs: Vec<&[f32]> = action_rows.iter().map(|r| r.as_slice()).collect();
    let actions = ClipNorm::fit(&refs).unwrap();

    let dir = std::env::temp_dir().join(format!("strata-data-stats-{}", std::process::id()));
    let path = dir.join("assets").join("norm_stats.json");
    write_openpi_norm_stats(&path, &state, &actions).unwrap();

    let text = std::fs::read_to_string(&path).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in ["state", "actions"] {
        for stat in ["mean", "std", "q01", "q99"] {
            assert!(
                json["norm_stats"][key][stat].is_array(),
                "{key}.{stat} in {text}"
            );
        }
    }

    let file = NormStatsFile::from_openpi_json(&path).unwrap();
    for (key, s) in [("state", &state), ("actions", &actions)] {
        for (stat, values) in [
            ("mean", &s.mean),
            ("std", &s.std),
            ("q01", &s.q01),
            ("q99", &s.q99),
        ] {
            let read = file.stat(key, stat).unwrap();
            assert_eq!(read.len(), values.len());
            for (&r, &v) in read.iter().zip(values) {
                // serde_json's default parser may be an f64 ulp or two off; as f32 it is exact.
                assert!(ulps(r, v as f64) <= 2, "{key}.{stat}: {r} vs {v}");
                assert_eq!(r as f32, v, "{key}.{stat}");
            }
        }

        // openpi's z-score (processing::Normalizer) equals apply/invert on in-range values.
        let z = file.normalizer(key, NormMode::MeanStd).unwrap();
        let x: Vec<f32> = s
            .q01
            .iter()
            .zip(&s.q99)
            .map(|(a, b)| a + 0.37 * (b - a))
            .collect();
        assert_all_close(&z.normalize(&x).unwrap(), &s.apply(&x).unwrap(), key);
        let y: Vec<f32> = (0..s.dim()).map(|d| d as f32 * 0.5 - 0.7).collect();
        assert_all_close(&z.unnormalize(&y).unwrap(), &s.invert(&y).unwrap(), key);
        assert!(file.normalizer(key, NormMode::Quantiles).is_ok());
    }
    assert_eq!(OPENPI_EPS, 1e-6);

    let (state_back, actions_back) = read_openpi_norm_stats(&path).unwrap();
    assert_eq!(state_back, state);
    assert_eq!(actions_back, actions);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn many_values_round_trip() {
    let mut rng = strata_base::rng::SplitMix64::new(17);
    let mut values = |scale: f64| -> Vec<f32> {
        (0..2000)
            .map(|i| (rng.normal() * scale * 10f64.powi(i % 13 - 6)) as f32)
            .collect()
    };
    let stats = ClipNorm {
        q01: values(1.0),
        q99: values(3.0),
        mean: values(0.1),
        std: values(7.0).into_iter().map(f32::abs).collect(),
    };
    let dir = std::env::temp_dir().join(format!("strata-data-many-{}", std::process::id()));
    let path = dir.join("norm_stats.json");
    write_openpi_norm_stats(&path, &stats, &stats).unwrap();
    let file = NormStatsFile::from_openpi_json(&path).unwrap();
    let (state, actions) = read_openpi_norm_stats(&path).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(state, stats);
    assert_eq!(actions, stats);
    for (stat, values) in [
        ("mean", &stats.mean),
        ("std", &stats.std),
        ("q01", &stats.q01),
        ("q99", &stats.q99),
    ] {
        for (&r, &v) in file.stat("state", stat).unwrap().iter().zip(values) {
            assert!(ulps(r, v as f64) <= 2, "{stat}: {r:e} vs {:e}", v as f64);
        }
    }
}
