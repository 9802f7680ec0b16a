//! pi0 pre/post-processing: prompt tokens, padded views, state/action normalization.
//!
//! Expected geometry numbers are openpi's `_resize_with_pad_pil` formula evaluated in Python; the
//! bilinear reference below is an independent port of Pillow's 8-bit resampler
//! (`libImaging/Resample.c`: f64 taps, 22-bit fixed point, round half up, per pass).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use strata_models::processing::{
    clean_prompt, pad_to_dim, preprocess_cameras, resize_with_pad, resize_with_pad_geometry,
    CameraFrames, NormMode, NormStatsFile, PadGeometry, PromptTokenizer, StateActionProcessor,
    StatsFormat, DEFAULT_MAX_TOKEN_LEN, IMAGE_KEYS, IMAGE_RESOLUTION,
};
use strata_models::Error;
use tokenizers::models::wordlevel::WordLevel;
use tokenizers::pre_tokenizers::split::Split;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{SplitDelimiterBehavior, Tokenizer};

// ---------------------------------------------------------------------------------------------
// Prompt
// ---------------------------------------------------------------------------------------------

const VOCAB: &[(&str, u32)] = &[
    ("<pad>", 0),
    ("<eos>", 1),
    ("<bos>", 2),
    ("\n", 3),
    ("<unk>", 4),
    ("pick", 5),
    ("up", 6),
    ("the", 7),
    ("red", 8),
    ("cube", 9),
];

/// A word-level tokenizer.json split on spaces, with a post-processor that adds `<bos>` the way
/// PaliGemma's does (so a tokenizer that also added it would show a doubled BOS).
fn write_tokenizer(dir: &Path, with_bos: bool) -> std::path::PathBuf {
    let vocab: serde_json::Map<String, serde_json::Value> = VOCAB
        .iter()
        .filter(|(t, _)| with_bos || *t != "<bos>")
        .map(|(t, i)| (t.to_string(), (*i).into()))
        .collect();
    let vocab_path = dir.join("vocab.json");
    std::fs::write(&vocab_path, serde_json::to_string(&vocab).unwrap()).unwrap();
    let model = WordLevel::builder()
        .files(vocab_path.to_str().unwrap().to_string())
        .unk_token("<unk>".into())
        .build()
        .unwrap();
    let mut tok = Tokenizer::new(model);
    tok.with_pre_tokenizer(Some(
        Split::new(" ", SplitDelimiterBehavior::Removed, false).unwrap(),
    ));
    if with_bos {
        tok.with_post_processor(Some(
            TemplateProcessing::builder()
                .try_single("<bos> $A")
                .unwrap()
                .special_tokens(vec![("<bos>", 2)])
                .build()
                .unwrap(),
        ));
    }
    let path = dir.join("tokenizer.json");
    tok.save(&path, false).unwrap();
    path
}

#[test]
fn prompt_cleaning_matches_openpi() {
    assert_eq!(
        clean_prompt("  pick_up the\nred cube \n"),
        "pick up the red cube"
    );
    // Python's str.strip() also strips the information separators U+001C..U+001F.
    assert_eq!(clean_prompt("\u{1c}\t put_it_down\u{1f}"), "put it down");
    // Inner newlines become spaces after stripping, not before.
    assert_eq!(clean_prompt("a\n\nb"), "a  b");
}

#[test]
fn tokenize_prepends_bos_appends_newline_and_pads() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tokenizer(dir.path(), true);
    let tok = PromptTokenizer::from_file(&path, DEFAULT_MAX_TOKEN_LEN).unwrap();
    assert_eq!(tok.bos_id(), 2);
    assert_eq!(tok.max_len(), 48);

    let t = tok.tokenize("  pick_up the\nred cube \n").unwrap();
    let mut want = vec![2, 5, 6, 7, 8, 9, 3];
    want.resize(48, 0);
    assert_eq!(t.tokens, want);
    assert_eq!(t.mask.len(), 48);
    assert!(t.mask[..7].iter().all(|&m| m));
    assert!(t.mask[7..].iter().all(|&m| !m));
    assert_eq!(t.num_tokens, 7);
    assert!(!t.truncated);

    // Out-of-vocabulary words go through the tokenizer's own unknown handling.
    let t = tok.tokenize("pick the blue cube").unwrap();
    assert_eq!(&t.tokens[..6], &[2, 5, 7, 4, 9, 3]);

    let (ids, mask) = t.to_tensors(&Device::Cpu).unwrap();
    assert_eq!(ids.dims(), &[48]);
    assert_eq!(ids.dtype(), DType::U32);
    assert_eq!(mask.dtype(), DType::U8);
    assert_eq!(
        mask.sum_all()
            .unwrap()
            .to_dtype(DType::U32)
            .unwrap()
            .to_scalar::<u32>()
            .unwrap(),
        6
    );
}

#[test]
fn tokenize_truncates_long_prompts() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tokenizer(dir.path(), true);

    let tok = PromptTokenizer::from_file(&path, 4).unwrap();
    let t = tok.tokenize("pick up the red cube").unwrap();
    assert_eq!(t.tokens, vec![2, 5, 6, 7]);
    assert_eq!(t.mask, vec![true; 4]);
    assert_eq!(t.num_tokens, 7);
    assert!(t.truncated);

    // Exactly max_len: kept whole, all real, not truncated.
    let tok = PromptTokenizer::from_file(&path, 7).unwrap();
    let t = tok.tokenize("pick up the red cube").unwrap();
    assert_eq!(t.tokens, vec![2, 5, 6, 7, 8, 9, 3]);
    assert_eq!(t.mask, vec![true; 7]);
    assert!(!t.truncated);
}

#[test]
fn tokenizer_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tokenizer(dir.path(), false);
    let err = PromptTokenizer::from_file(&path, 48).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("<bos>") && m.contains("tokenizer.json")),
        "{err}"
    );

    let err = PromptTokenizer::from_file(dir.path().join("missing.json"), 48).unwrap_err();
    assert!(
        matches!(&err, Error::Io { path, .. } if path.contains("missing.json")),
        "{err}"
    );

    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"not\": \"a tokenizer\"}").unwrap();
    let err = PromptTokenizer::from_file(&bad, 48).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("bad.json")),
        "{err}"
    );
}

/// With the real PaliGemma tokenizer.json (set STRATA_PALIGEMMA_TOKENIZER to its path).
#[test]
#[ignore = "needs a real PaliGemma tokenizer.json in $STRATA_PALIGEMMA_TOKENIZER"]
fn real_paligemma_tokenizer() {
    let path = std::env::var("STRATA_PALIGEMMA_TOKENIZER")
        .expect("set STRATA_PALIGEMMA_TOKENIZER to a PaliGemma tokenizer.json");
    let tok = PromptTokenizer::from_file(path, 48).unwrap();
    assert_eq!(tok.bos_id(), 2);
    let t = tok.tokenize("pick up the black bowl").unwrap();
    assert_eq!(t.tokens[0], 2);
    assert_ne!(t.tokens[1], 2, "BOS doubled");
    let newline = tok.inner().token_to_id("\n").unwrap();
    assert_eq!(t.tokens[t.num_tokens - 1], newline);
}

// ---------------------------------------------------------------------------------------------
// Images
// ---------------------------------------------------------------------------------------------

/// Deterministic bytes (an LCG), so no RNG crate is needed.
fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 56) as u8
        })
        .collect()
}

fn frame(h: usize, w: usize, seed: u64) -> Tensor {
    Tensor::from_vec(noise(h * w * 3, seed), (h, w, 3), &Device::Cpu).unwrap()
}

#[test]
fn pad_geometry_matches_openpi_formula() {
    let cases = [
        // (in_h, in_w) -> (resized_h, resized_w, pad_top, pad_left), from Python.
        ((480, 640), (168, 224, 28, 0)),
        ((720, 1280), (126, 224, 49, 0)),
        ((1080, 1920), (126, 224, 49, 0)),
        ((100, 300), (74, 224, 75, 0)),
        ((300, 100), (224, 74, 0, 75)),
        ((181, 97), (224, 120, 0, 52)),
        ((60, 90), (149, 224, 37, 0)),
        ((300, 500), (134, 224, 45, 0)),
        ((90, 40), (224, 99, 0, 62)),
        ((256, 256), (224, 224, 0, 0)),
        ((224, 224), (224, 224, 0, 0)),
    ];
    for ((h, w), (rh, rw, top, left)) in cases {
        let g = resize_with_pad_geometry(h, w, 224, 224).unwrap();
        assert_eq!(
            g,
            PadGeometry {
                resized_height: rh,
                resized_width: rw,
                pad_top: top,
                pad_left: left
            },
            "{h}x{w}"
        );
    }
    assert!(resize_with_pad_geometry(1, 1000, 224, 224).is_err());
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the bilinear (triangle) filter:
/// per output pixel, the first input index and its 22-bit fixed-point taps.
fn pillow_taps(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // bilinear support 1.0
    (0..out_size)
        .map(|o| {
            let center = (o as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (xmin..xmax)
                .map(|x| {
                    let t = ((x as f64 - center + 0.5) / filterscale).abs();
                    if t < 1.0 {
                        1.0 - t
                    } else {
                        0.0
                    }
                })
                .collect();
            let total: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|&k| {
                    let k = if total != 0.0 { k / total } else { 0.0 };
                    let v = k * (1 << 22) as f64;
                    (if k < 0.0 { v - 0.5 } else { v + 0.5 }) as i64
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(ss: i64) -> u8 {
    (ss >> 22).clamp(0, 255) as u8
}

/// Pillow's uint8 bilinear resize of an HWC RGB buffer: horizontal pass, then vertical.
fn pillow_resize_u8(img: &[u8], h: usize, w: usize, oh: usize, ow: usize) -> Vec<u8> {
    let mut tmp = img.to_vec();
    let mut tw = w;
    if ow != w {
        let taps = pillow_taps(w, ow);
        tmp = vec![0; h * ow * 3];
        for y in 0..h {
            for (x, (xmin, k)) in taps.iter().enumerate() {
                for c in 0..3 {
                    let mut ss = 1i64 << 21;
                    for (j, &kj) in k.iter().enumerate() {
                        ss += img[(y * w + xmin + j) * 3 + c] as i64 * kj;
                    }
                    tmp[(y * ow + x) * 3 + c] = clip8(ss);
                }
            }
        }
        tw = ow;
    }
    if oh == h {
        return tmp;
    }
    let taps = pillow_taps(h, oh);
    let mut out = vec![0; oh * tw * 3];
    for (y, (ymin, k)) in taps.iter().enumerate() {
        for x in 0..tw {
            for c in 0..3 {
                let mut ss = 1i64 << 21;
                for (j, &kj) in k.iter().enumerate() {
                    ss += tmp[((ymin + j) * tw + x) * 3 + c] as i64 * kj;
                }
                out[(y * tw + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// The reference above is Pillow: it reproduces Pillow's own uint8 bilinear output exactly
/// (tests/fixtures/pil_resize.json, written by tools/make_pil_resize_fixture.py).
#[test]
fn pillow_reference_matches_the_pillow_fixture() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/pil_resize.json"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let get = |c: &serde_json::Value, k: &str| -> Vec<usize> {
        serde_json::from_value(c[k].clone()).unwrap()
    };
    let mut n = 0;
    for case in v["cases"].as_array().unwrap() {
        if case["filter"] != "bilinear" {
            continue;
        }
        let (ih, iw) = (get(case, "in_hw")[0], get(case, "in_hw")[1]);
        let (oh, ow) = (get(case, "out_hw")[0], get(case, "out_hw")[1]);
        let input: Vec<u8> = get(case, "input_u8_hwc").iter().map(|&b| b as u8).collect();
        let want: Vec<u8> = get(case, "pil_u8_hwc").iter().map(|&b| b as u8).collect();
        assert_eq!(
            pillow_resize_u8(&input, ih, iw, oh, ow),
            want,
            "{ih}x{iw} -> {oh}x{ow}"
        );
        n += 1;
    }
    assert_eq!(n, 4);
}

/// f32 [3, H, W] in [-1, 1] -> 8-bit levels, HWC.
fn signed_to_levels_hwc(x: &Tensor) -> Vec<i32> {
    let x = x.affine(127.5, 127.5).unwrap().round().unwrap();
    let v: Vec<f32> = x
        .permute((1, 2, 0))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    v.into_iter().map(|v| v as i32).collect()
}

#[test]
fn resize_with_pad_is_pillow_bilinear_centred_on_black() {
    // Landscape (padding above and below) up- and downscaled, and portrait (left and right).
    for (h, w, seed) in [(60, 90, 1), (300, 500, 2), (90, 40, 3)] {
        let img = frame(h, w, seed);
        let g = resize_with_pad_geometry(h, w, 224, 224).unwrap();
        let frames = CameraFrames {
            base_0_rgb: Some(img.clone()),
            ..Default::default()
        };
        let out = preprocess_cameras(&frames, IMAGE_RESOLUTION).unwrap();
        let view = out.images.get(0).unwrap();
        assert_eq!(view.dims(), &[3, 224, 224]);

        // Outside the pasted rectangle: exactly -1 (black after x/255*2-1).
        let levels = signed_to_levels_hwc(&view);
        let vals: Vec<f32> = view
            .permute((1, 2, 0))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (top, left) = (g.pad_top, g.pad_left);
        let (rh, rw) = (g.resized_height, g.resized_width);
        let mut content = Vec::with_capacity(rh * rw * 3);
        for y in 0..224 {
            for x in 0..224 {
                let inside = (top..top + rh).contains(&y) && (left..left + rw).contains(&x);
                for c in 0..3 {
                    let i = (y * 224 + x) * 3 + c;
                    if inside {
                        content.push(levels[i]);
                    } else {
                        assert_eq!(vals[i], -1.0, "{h}x{w}: pad pixel ({y},{x},{c})");
                    }
                }
            }
        }
        // Symmetric padding: the odd row/column, if any, goes to the bottom/right.
        assert!(224 - rh - top == top || 224 - rh - top == top + 1);
        assert!(224 - rw - left == left || 224 - rw - left == left + 1);

        // Inside: Pillow's uint8 bilinear, within one level. Bilinear taps are rationals with
        // small denominators, so ~1% of sums are exact ties; Pillow's 22-bit fixed-point taps
        // and image.rs's f32 GEMM settle them on different sides.
        let bytes: Vec<u8> = img.flatten_all().unwrap().to_vec1().unwrap();
        let want = pillow_resize_u8(&bytes, h, w, rh, rw);
        let mut off = 0;
        for (got, want) in content.iter().zip(&want) {
            let d = (got - *want as i32).abs();
            assert!(d <= 1, "{h}x{w}: {got} vs Pillow {want}");
            off += (d != 0) as usize;
        }
        assert!(
            off * 50 < content.len(),
            "{h}x{w}: {off} of {} off by one",
            content.len()
        );
    }
}

#[test]
fn already_224_frames_are_only_rescaled() {
    let img = frame(224, 224, 7);
    let x = resize_with_pad(&img, 224, 224).unwrap();
    assert_eq!(x.dims(), &[3, 224, 224]);
    let frames = CameraFrames {
        left_wrist_0_rgb: Some(img.clone()),
        ..Default::default()
    };
    let out = preprocess_cameras(&frames, IMAGE_RESOLUTION).unwrap();
    let got: Vec<f32> = out
        .images
        .get(1)
        .unwrap()
        .permute((1, 2, 0))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let bytes: Vec<u8> = img.flatten_all().unwrap().to_vec1().unwrap();
    for (g, b) in got.iter().zip(&bytes) {
        assert_eq!(*g, *b as f32 / 255.0 * 2.0 - 1.0);
    }
}

#[test]
fn camera_slots_masks_and_missing_views() {
    let frames = CameraFrames {
        base_0_rgb: Some(frame(480, 640, 11)),
        left_wrist_0_rgb: Some(frame(224, 224, 12)),
        right_wrist_0_rgb: None,
    };
    let out = preprocess_cameras(&frames, IMAGE_RESOLUTION).unwrap();
    assert_eq!(out.images.dims(), &[3, 3, 224, 224]);
    assert_eq!(out.images.dtype(), DType::F32);
    assert_eq!(out.masks, [true, true, false]);
    let m: Vec<u8> = out.mask_tensor(&Device::Cpu).unwrap().to_vec1().unwrap();
    assert_eq!(m, vec![1, 1, 0]);

    // Missing view: openpi's zeros_like uint8 image, i.e. -1 everywhere.
    let missing: Vec<f32> = out
        .images
        .get(2)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(missing.iter().all(|&v| v == -1.0));
    // Every value in [-1, 1].
    let all: Vec<f32> = out.images.flatten_all().unwrap().to_vec1().unwrap();
    assert!(all.iter().all(|v| (-1.0..=1.0).contains(v)));
    assert_eq!(
        IMAGE_KEYS,
        ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
    );
}

fn input_err(frames: CameraFrames) -> String {
    match preprocess_cameras(&frames, IMAGE_RESOLUTION) {
        Err(Error::Input(m)) => m,
        other => panic!("expected an input error, got {other:?}"),
    }
}

#[test]
fn bad_frames_name_their_slot() {
    let f32_frame = Tensor::zeros((100, 100, 3), DType::F32, &Device::Cpu).unwrap();
    let m = input_err(CameraFrames {
        base_0_rgb: Some(frame(100, 100, 1)),
        left_wrist_0_rgb: Some(f32_frame),
        ..Default::default()
    });
    assert!(m.contains("left_wrist_0_rgb") && m.contains("uint8"), "{m}");

    let rgba = Tensor::zeros((100, 100, 4), DType::U8, &Device::Cpu).unwrap();
    let m = input_err(CameraFrames {
        right_wrist_0_rgb: Some(rgba),
        ..Default::default()
    });
    assert!(
        m.contains("right_wrist_0_rgb") && m.contains("[100, 100, 4]"),
        "{m}"
    );

    let chw = Tensor::zeros((3, 100, 120), DType::U8, &Device::Cpu).unwrap();
    let m = input_err(CameraFrames {
        base_0_rgb: Some(chw),
        ..Default::default()
    });
    assert!(m.contains("base_0_rgb") && m.contains("HWC"), "{m}");

    let sliver = Tensor::zeros((1, 1000, 3), DType::U8, &Device::Cpu).unwrap();
    let m = input_err(CameraFrames {
        base_0_rgb: Some(sliver),
        ..Default::default()
    });
    assert!(m.contains("base_0_rgb") && m.contains("1x1000"), "{m}");

    let m = input_err(CameraFrames::default());
    assert!(m.contains("no camera frame"), "{m}");
}

// ---------------------------------------------------------------------------------------------
// Normalization
// ---------------------------------------------------------------------------------------------

const STATE: [f32; 8] = [0.1, -0.3, 1.2, 0.0, 2.5, -1.7, 0.04, -0.04];
const ACTION: [f32; 7] = [0.02, -0.01, 0.3, -0.2, 0.05, 0.0, -1.0];

fn openpi_json(with_quantiles: bool, with_actions: bool) -> String {
    let q = |v: Vec<f64>| {
        if with_quantiles {
            serde_json::json!(v)
        } else {
            serde_json::Value::Null
        }
    };
    let mut stats = serde_json::json!({
        "state": {
            "mean": [0.0, -0.2, 1.0, 0.1, 2.0, -1.5, 0.03, -0.03],
            "std": [0.5, 0.1, 0.4, 0.2, 1.0, 0.3, 0.01, 0.01],
            "q01": q(vec![-1.0, -0.5, 0.2, -0.3, 0.5, -2.5, 0.0, -0.05]),
            "q99": q(vec![1.0, 0.1, 1.8, 0.5, 3.5, -0.5, 0.05, 0.0]),
        },
    });
    if with_actions {
        stats["actions"] = serde_json::json!({
            "mean": [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.2],
            "std": [0.1, 0.1, 0.2, 0.3, 0.1, 0.1, 0.9],
            "q01": q(vec![-0.3, -0.3, -0.4, -0.8, -0.2, -0.2, -1.0]),
            "q99": q(vec![0.3, 0.3, 0.6, 0.8, 0.2, 0.2, 1.0]),
        });
    }
    serde_json::json!({ "norm_stats": stats }).to_string()
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn assert_close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol, "{a:?} vs {b:?}");
    }
}

/// Model-side actions `[2, 4, 32]`: the robot actions normalized, then padded with noise.
fn model_actions(norm: impl Fn(&[f32]) -> Vec<f32>) -> Tensor {
    let mut v = Vec::new();
    for r in 0..8 {
        let a: Vec<f32> = ACTION.iter().map(|x| x * (1.0 + r as f32 * 0.1)).collect();
        v.extend(norm(&a));
        v.extend((7..32).map(|i| (i as f32 * 0.37).sin()));
    }
    Tensor::from_vec(v, (2, 4, 32), &Device::Cpu).unwrap()
}

fn robot_actions() -> Vec<f32> {
    (0..8)
        .flat_map(|r| ACTION.iter().map(move |x| x * (1.0 + r as f32 * 0.1)))
        .collect()
}

#[test]
fn openpi_zscore_and_quantiles_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "norm_stats.json", &openpi_json(true, true));
    let stats = NormStatsFile::from_openpi_json(&path).unwrap();
    assert_eq!(stats.format(), StatsFormat::OpenPi);

    // The formulas of openpi's transforms.py, written out.
    let z = stats.normalizer("state", NormMode::MeanStd).unwrap();
    let n = z.normalize(&STATE).unwrap();
    let mean = stats.stat("state", "mean").unwrap();
    let std = stats.stat("state", "std").unwrap();
    for i in 0..8 {
        let want = ((STATE[i] as f64 - mean[i]) / (std[i] + 1e-6)) as f32;
        assert!((n[i] - want).abs() < 1e-6);
    }
    assert_close(&z.unnormalize(&n).unwrap(), &STATE, 1e-5);

    let q = stats.normalizer("state", NormMode::Quantiles).unwrap();
    let n = q.normalize(&STATE).unwrap();
    let (q01, q99) = (
        stats.stat("state", "q01").unwrap(),
        stats.stat("state", "q99").unwrap(),
    );
    for i in 0..8 {
        let want = ((STATE[i] as f64 - q01[i]) / (q99[i] - q01[i] + 1e-6) * 2.0 - 1.0) as f32;
        assert!((n[i] - want).abs() < 1e-6);
    }
    assert_close(&q.unnormalize(&n).unwrap(), &STATE, 1e-5);

    // openpi slices the stats for a shorter input.
    assert_eq!(
        z.normalize(&STATE[..5]).unwrap(),
        n_z(&z, &STATE)[..5].to_vec()
    );

    for mode in [NormMode::MeanStd, NormMode::Quantiles] {
        let p = StateActionProcessor::from_stats(&stats, mode, 32, 7).unwrap();
        let s = p.prepare_state(&STATE).unwrap();
        assert_eq!(s.len(), 32);
        assert!(s[8..].iter().all(|&v| v == 0.0));
        let an = stats.normalizer("actions", mode).unwrap();
        let out = p
            .postprocess_actions(&model_actions(|a| an.normalize(a).unwrap()))
            .unwrap();
        assert_eq!(out.dims(), &[2, 4, 7]);
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        assert_close(&got, &robot_actions(), 1e-5);
    }
}

fn n_z(z: &strata_models::processing::Normalizer, x: &[f32]) -> Vec<f32> {
    z.normalize(x).unwrap()
}

#[test]
fn openpi_missing_stats_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "norm_stats.json", &openpi_json(false, false));
    let stats = NormStatsFile::from_openpi_json(&path).unwrap();

    let err = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 32, 7).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("`actions.mean`") && m.contains("norm_stats.json")),
        "{err}"
    );
    // The quantiles were written as null (not computed).
    let err = stats.normalizer("state", NormMode::Quantiles).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("`state.q01`") && m.contains("norm_stats.json")),
        "{err}"
    );
    let err = stats.normalizer("state", NormMode::MinMax).unwrap_err();
    assert!(matches!(err, Error::Config(_)));

    let bad = write(dir.path(), "other.json", "{\"state\": {}}");
    let err = NormStatsFile::from_openpi_json(&bad).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("norm_stats") && m.contains("other.json")),
        "{err}"
    );
}

#[test]
fn state_longer_than_the_model_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "norm_stats.json", &openpi_json(true, true));
    let stats = NormStatsFile::from_openpi_json(&path).unwrap();
    let p = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 6, 7).unwrap();
    let err = p.prepare_state(&STATE).unwrap_err();
    assert!(
        matches!(&err, Error::Input(m) if m.contains("8 dims") && m.contains("at most 6")),
        "{err}"
    );

    // Longer than the stats, too.
    let p = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 32, 7).unwrap();
    let err = p.prepare_state(&[0.0; 9]).unwrap_err();
    assert!(
        matches!(&err, Error::Input(m) if m.contains("`state`")),
        "{err}"
    );

    assert_eq!(
        pad_to_dim(&[1.0, 2.0], 4).unwrap(),
        vec![1.0, 2.0, 0.0, 0.0]
    );
    assert!(matches!(pad_to_dim(&[1.0; 33], 32), Err(Error::Input(_))));

    // Model actions narrower than the robot's.
    let narrow = Tensor::zeros((1, 4, 5), DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(
        p.postprocess_actions(&narrow),
        Err(Error::Input(_))
    ));
}

fn write_lerobot(dir: &Path, with_action_std: bool) -> std::path::PathBuf {
    let dev = Device::Cpu;
    let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev).unwrap();
    let mut m: HashMap<String, Tensor> = HashMap::new();
    m.insert(
        "observation.state.mean".into(),
        t(&[0.0, -0.2, 1.0, 0.1, 2.0, -1.5, 0.03, -0.03]),
    );
    m.insert(
        "observation.state.std".into(),
        t(&[0.5, 0.1, 0.4, 0.2, 1.0, 0.3, 0.01, 0.01]),
    );
    m.insert(
        "action.mean".into(),
        t(&[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.2]),
    );
    if with_action_std {
        m.insert("action.std".into(), t(&[0.1, 0.1, 0.2, 0.3, 0.1, 0.1, 0.9]));
    }
    // min == max in dim 5: lerobot substitutes eps for the zero range.
    m.insert(
        "action.min".into(),
        t(&[-0.3, -0.3, -0.4, -0.8, -0.2, 0.0, -1.0]),
    );
    m.insert("action.max".into(), t(&[0.3, 0.3, 0.6, 0.8, 0.2, 0.0, 1.0]));
    m.insert(
        "observation.images.top.mean".into(),
        Tensor::zeros((3, 1, 1), DType::F32, &dev).unwrap(),
    );
    let path = dir.join("policy_preprocessor_step_3_normalizer_processor.safetensors");
    candle_core::safetensors::save(&m, &path).unwrap();
    path
}

#[test]
fn lerobot_normalizer_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_lerobot(dir.path(), true);
    let stats = NormStatsFile::from_lerobot_safetensors(&path).unwrap();
    assert_eq!(stats.format(), StatsFormat::LeRobot);
    assert_eq!(
        stats.stat("observation.images.top", "mean").unwrap().len(),
        3
    );

    // normalize_processor.py MEAN_STD: (x - mean) / (std + 1e-8).
    let z = stats
        .normalizer("observation.state", NormMode::MeanStd)
        .unwrap();
    let n = z.normalize(&STATE).unwrap();
    let mean = stats.stat("observation.state", "mean").unwrap();
    let std = stats.stat("observation.state", "std").unwrap();
    for i in 0..8 {
        let want = ((STATE[i] as f64 - mean[i]) / (std[i] + 1e-8)) as f32;
        assert!((n[i] - want).abs() < 1e-6);
    }
    assert_close(&z.unnormalize(&n).unwrap(), &STATE, 1e-5);
    // lerobot stats must match the feature exactly.
    assert!(matches!(z.normalize(&STATE[..5]), Err(Error::Input(_))));

    // MIN_MAX: 2 (x - min) / (max - min) - 1, eps for a zero range.
    let mm = stats.normalizer("action", NormMode::MinMax).unwrap();
    let n = mm.normalize(&ACTION).unwrap();
    assert!((n[0] - (2.0 * (0.02 + 0.3) / 0.6 - 1.0)).abs() < 1e-5);
    assert_eq!(n[5], -1.0); // (0 - 0) / eps * 2 - 1
    assert_close(&mm.unnormalize(&n).unwrap(), &ACTION, 1e-5);

    let p = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 32, 7).unwrap();
    let s = p.prepare_state(&STATE).unwrap();
    assert_eq!(s.len(), 32);
    assert_close(&s[..8], &n_z(&z, &STATE), 0.0);
    let an = stats.normalizer("action", NormMode::MeanStd).unwrap();
    let out = p
        .postprocess_actions(&model_actions(|a| an.normalize(a).unwrap()))
        .unwrap();
    assert_eq!(out.dims(), &[2, 4, 7]);
    let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
    assert_close(&got, &robot_actions(), 1e-5);
}

#[test]
fn lerobot_missing_stats_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_lerobot(dir.path(), false);
    let stats = NormStatsFile::from_lerobot_safetensors(&path).unwrap();
    let err = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 32, 7).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("`action.std`") && m.contains("normalizer_processor.safetensors")),
        "{err}"
    );
    let err = stats
        .normalizer("observation.environment_state", NormMode::MeanStd)
        .unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("observation.environment_state")),
        "{err}"
    );

    let err =
        NormStatsFile::from_lerobot_safetensors(dir.path().join("nope.safetensors")).unwrap_err();
    assert!(matches!(err, Error::Io { .. }));
}

// ---------------------------------------------------------------------------------------------
// lerobot processor files, delta actions, prompt limits
// ---------------------------------------------------------------------------------------------

/// `policy_preprocessor.json` / `policy_postprocessor.json` as lerobot's π0 factory saves them
/// (`make_pi0_pre_post_processors`, `DataProcessorPipeline.get_config`), with `state_mode` and
/// `action_mode` in `norm_map` and the relative-action steps `relative` (enabled or not).
fn write_lerobot_pipelines(
    dir: &Path,
    state_mode: &str,
    action_mode: &str,
    relative: bool,
    extra_pre_step: Option<&str>,
) {
    write_lerobot(dir, true);
    let norm = |features: serde_json::Value, name: &str| {
        serde_json::json!({
            "registry_name": name,
            "config": {
                "eps": 1e-5,
                "features": features,
                "norm_map": {"VISUAL": "IDENTITY", "STATE": state_mode, "ACTION": action_mode}
            },
            "state_file": if name == "normalizer_processor" {
                "policy_preprocessor_step_3_normalizer_processor.safetensors"
            } else {
                "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
            }
        })
    };
    let all = serde_json::json!({
        "observation.images.top": {"type": "VISUAL", "shape": [3, 256, 256]},
        "observation.state": {"type": "STATE", "shape": [8]},
        "action": {"type": "ACTION", "shape": [7]}
    });
    let mut pre_steps = vec![
        serde_json::json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
        serde_json::json!({"registry_name": "to_batch_processor", "config": {}}),
        serde_json::json!({"registry_name": "pi0_new_line_processor", "config": {}}),
        serde_json::json!({"registry_name": "tokenizer_processor", "config": {
            "max_length": 64, "task_key": "task", "padding_side": "right", "padding": "max_length",
            "truncation": true, "tokenizer_name": "google/paligemma-3b-pt-224"}}),
        serde_json::json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}}),
        serde_json::json!({"registry_name": "relative_actions_processor", "config": {
            "enabled": relative, "exclude_joints": ["gripper"],
            "action_names": ["x", "y", "z", "rx", "ry", "rz", "gripper"]}}),
        norm(all.clone(), "normalizer_processor"),
    ];
    if let Some(name) = extra_pre_step {
        pre_steps.push(serde_json::json!({"registry_name": name, "config": {}}));
    }
    let post_steps = vec![
        norm(
            serde_json::json!({"action": {"type": "ACTION", "shape": [7]}}),
            "unnormalizer_processor",
        ),
        serde_json::json!({"registry_name": "absolute_actions_processor", "config": {"enabled": relative}}),
        serde_json::json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}}),
    ];
    let write = |name: &str, pipeline: &str, steps: Vec<serde_json::Value>| {
        let v = serde_json::json!({"name": pipeline, "steps": steps});
        std::fs::write(dir.join(name), serde_json::to_string_pretty(&v).unwrap()).unwrap();
    };
    write("policy_preprocessor.json", "policy_preprocessor", pre_steps);
    write(
        "policy_postprocessor.json",
        "policy_postprocessor",
        post_steps,
    );
    std::fs::copy(
        dir.join("policy_preprocessor_step_3_normalizer_processor.safetensors"),
        dir.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors"),
    )
    .unwrap();
}

#[test]
fn lerobot_processor_files_declare_modes_eps_tokens_and_relative_actions() {
    use strata_models::processing::LeRobotProcessors;
    let dir = tempfile::tempdir().unwrap();
    write_lerobot_pipelines(dir.path(), "MEAN_STD", "MIN_MAX", true, None);
    let p = LeRobotProcessors::from_dir(dir.path()).unwrap();
    assert_eq!(
        (p.state.mode(), p.actions.mode()),
        (NormMode::MeanStd, NormMode::MinMax)
    );
    assert_eq!(p.max_token_len, Some(64));
    assert_eq!(p.action_dim, Some(7));
    assert_eq!(
        p.tokenizer_name.as_deref(),
        Some("google/paligemma-3b-pt-224")
    );
    // exclude_joints ["gripper"] keeps the last dim absolute (`_build_mask`).
    assert_eq!(p.delta.as_ref().unwrap().indices(), vec![0, 1, 2, 3, 4, 5]);
    // The step's eps (1e-5), not lerobot's default: (x - mean) / (std + eps).
    let n = p.state.normalize(&STATE).unwrap();
    let want = ((STATE[0] as f64 - 0.0) / (0.5 + 1e-5)) as f32;
    assert_eq!(n[0], want);
    // MIN_MAX with the unnormalizer's stats.
    let a = p.actions.unnormalize(&[1.0; 7]).unwrap();
    assert_close(&a, &[0.3, 0.3, 0.6, 0.8, 0.2, 1e-5, 1.0], 1e-6);

    // IDENTITY passes values through; QUANTILES needs q01/q99, which these stats lack.
    write_lerobot_pipelines(dir.path(), "IDENTITY", "MEAN_STD", false, None);
    let p = LeRobotProcessors::from_dir(dir.path()).unwrap();
    assert_eq!(p.state.normalize(&STATE).unwrap(), STATE.to_vec());
    assert!(p.delta.is_none());
    write_lerobot_pipelines(dir.path(), "QUANTILES", "MEAN_STD", false, None);
    let err = LeRobotProcessors::from_dir(dir.path()).unwrap_err();
    assert!(err.to_string().contains("`observation.state.q01`"), "{err}");
    write_lerobot_pipelines(dir.path(), "ROBUST", "MEAN_STD", false, None);
    let err = LeRobotProcessors::from_dir(dir.path()).unwrap_err();
    assert!(err.to_string().contains("\"ROBUST\""), "{err}");
    // A step strata does not implement is named, never skipped.
    write_lerobot_pipelines(
        dir.path(),
        "MEAN_STD",
        "MEAN_STD",
        false,
        Some("image_crop"),
    );
    let err = LeRobotProcessors::from_dir(dir.path()).unwrap_err();
    assert!(
        err.to_string().contains("`image_crop`")
            && err.to_string().contains("policy_preprocessor.json"),
        "{err}"
    );
}

#[test]
fn delta_actions_follow_openpi_and_serving_adds_the_state_back() {
    use strata_models::processing::DeltaActions;
    // openpi make_bool_mask(2, -2, 2): dims 0, 1, 4, 5 relative.
    let d = DeltaActions::from_mask(vec![true, true, false, false, true, true]);
    assert_eq!(d.indices(), vec![0, 1, 4, 5]);
    let state = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
    let mut chunk = vec![10.0f32; 14]; // two rows of 7
    d.to_delta(&mut chunk, 7, &state).unwrap();
    assert_eq!(
        &chunk[..7],
        &[9.0, 8.0, 10.0, 10.0, 5.0, 4.0, 10.0],
        "every row relative to the same state"
    );
    assert_eq!(chunk[..7], chunk[7..]);
    d.to_absolute(&mut chunk, 7, &state).unwrap();
    assert_eq!(chunk, vec![10.0; 14]);
    let err = DeltaActions::first(6)
        .to_absolute(&mut [0.0; 7], 7, &[0.0; 4])
        .unwrap_err();
    assert!(err.to_string().contains("only 4"), "{err}");

    // The processor: unnormalize, cut, then AbsoluteActions with the raw state.
    let stats =
        NormStatsFile::from_openpi_str(&openpi_json(true, true), "norm_stats.json").unwrap();
    let plain = StateActionProcessor::from_stats(&stats, NormMode::MeanStd, 32, 7).unwrap();
    let delta = plain
        .clone()
        .with_delta_actions(Some(DeltaActions::first(6)))
        .unwrap();
    let an = stats.normalizer("actions", NormMode::MeanStd).unwrap();
    let model = model_actions(|a| an.normalize(a).unwrap());
    let base: Vec<f32> = plain
        .robot_actions(&model, &STATE)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let got: Vec<f32> = delta
        .robot_actions(&model, &STATE)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (i, (g, b)) in got.iter().zip(&base).enumerate() {
        let d = i % 7;
        let want = if d < 6 { b + STATE[d] } else { *b };
        assert_eq!(*g, want, "value {i}");
    }
    assert!(plain
        .clone()
        .with_delta_actions(Some(DeltaActions::first(8)))
        .is_err());
}

#[test]
fn prompt_limits_come_from_config_json() {
    use strata_models::pi0::{prompt_max_len_from_config_json, Pi0Config};
    let lerobot = r#"{"type": "pi0", "chunk_size": 50, "tokenizer_max_length": 64}"#;
    assert_eq!(prompt_max_len_from_config_json(lerobot).unwrap(), Some(64));
    let openpi = r#"{"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b",
        "action_expert_variant": "gemma_300m", "precision": "bfloat16"}"#;
    assert_eq!(prompt_max_len_from_config_json(openpi).unwrap(), None);
    assert_eq!(
        prompt_max_len_from_config_json(r#"{"max_token_len": 180}"#).unwrap(),
        Some(180)
    );
    let err =
        prompt_max_len_from_config_json(r#"{"max_token_len": 40, "tokenizer_max_length": 64}"#)
            .unwrap_err();
    assert!(err.to_string().contains("disagree"), "{err}");
    assert!(prompt_max_len_from_config_json(r#"{"tokenizer_max_length": 0}"#).is_err());
    // strata's own config form may carry the limit too.
    let mut v = serde_json::to_value(Pi0Config::default()).unwrap();
    v["tokenizer_max_length"] = 64.into();
    let text = v.to_string();
    assert_eq!(
        Pi0Config::from_config_json(&text).unwrap(),
        Pi0Config::default()
    );
    assert_eq!(prompt_max_len_from_config_json(&text).unwrap(), Some(64));
}
