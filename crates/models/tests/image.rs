//! The resampler against Pillow's own output (tests/fixtures/pil_resize.json, made by
//! tools/make_pil_resize_fixture.py), and the view-format checks.

use candle_core::{DType, Device, Tensor};
use strata_models::image::{resize, resize_u8_grid, to_float_chw, Filter};
use strata_models::Error;

fn cases() -> Vec<serde_json::Value> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/pil_resize.json"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v["cases"].as_array().unwrap().clone()
}

fn vec_of<T: serde::de::DeserializeOwned>(v: &serde_json::Value) -> Vec<T> {
    serde_json::from_value(v.clone()).unwrap()
}

#[test]
fn resize_matches_pillow() {
    let cases = cases();
    assert_eq!(cases.len(), 8);
    for case in cases {
        let filter = match case["filter"].as_str().unwrap() {
            "bicubic" => Filter::Bicubic,
            "bilinear" => Filter::Bilinear,
            f => panic!("unknown filter {f}"),
        };
        let [ih, iw]: [usize; 2] = vec_of::<usize>(&case["in_hw"]).try_into().unwrap();
        let [oh, ow]: [usize; 2] = vec_of::<usize>(&case["out_hw"]).try_into().unwrap();
        let input: Vec<u8> = vec_of(&case["input_u8_hwc"]);
        let img = Tensor::from_vec(input, (ih, iw, 3), &Device::Cpu).unwrap();
        let chw = to_float_chw(&img).unwrap();
        let out = resize(&chw, oh, ow, filter).unwrap();
        assert_eq!(out.dims(), &[3, oh, ow]);

        // Pillow's float mode: same math without rounding.
        let want: Vec<f32> = vec_of(&case["pil_float_chw"]);
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let max_diff = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max_diff < 1e-5, "{case:?}: float max diff {max_diff}");

        // Pillow's uint8 mode rounds and clips after each pass, with fixed-point taps: within
        // one level.
        let want_u8: Vec<u8> = vec_of(&case["pil_u8_hwc"]);
        let out = resize_u8_grid(&chw, oh, ow, filter).unwrap();
        let ours_u8: Vec<u8> = (out * 255.0)
            .unwrap()
            .round()
            .unwrap()
            .permute((1, 2, 0))
            .unwrap()
            .to_dtype(DType::U8)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let worst = ours_u8
            .iter()
            .zip(&want_u8)
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(worst <= 1, "uint8 differs from Pillow by {worst} levels");
    }
}

#[test]
fn view_format_errors_name_the_problem() {
    let dev = Device::Cpu;
    let rgba = Tensor::zeros((4, 4, 4), DType::U8, &dev).unwrap();
    let err = to_float_chw(&rgba).unwrap_err();
    assert!(matches!(err, Error::Input(_)));
    assert!(err.to_string().contains("got 4 channels"), "{err}");

    let gray = Tensor::zeros((1, 8, 8), DType::F32, &dev).unwrap();
    assert!(to_float_chw(&gray)
        .unwrap_err()
        .to_string()
        .contains("got 1 channels"));

    let too_bright = (Tensor::ones((3, 2, 2), DType::F32, &dev).unwrap() * 255.0).unwrap();
    let err = to_float_chw(&too_bright).unwrap_err().to_string();
    assert!(err.contains("must be in [0, 1]"), "{err}");

    let nan = Tensor::new(&[[[f32::NAN]], [[0.0]], [[0.0]]], &dev).unwrap();
    assert!(to_float_chw(&nan).unwrap_err().to_string().contains("NaN"));

    let ints = Tensor::zeros((3, 2, 2), DType::I64, &dev).unwrap();
    assert!(to_float_chw(&ints)
        .unwrap_err()
        .to_string()
        .contains("uint8 (HWC) or float (CHW)"));
}
