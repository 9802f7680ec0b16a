//! Serving OpenVLA-OFT: a released-layout folder answers openpi observations with what OFT's
//! LIBERO evaluation would send the arm, and bad requests get named errors.

use candle_core::{DType, Device, Tensor};
use strata_models::oft::{pixel_values, Oft, OftPromptTokenizer};
use strata_serve::msgpack::{NdArray, Value};
use strata_serve::oft::{center_crop, policy_image};
use strata_serve::server::{CheckpointOptions, EpisodeKey, RobotProfile, Runner};

#[path = "../../../tests/support/oft_folder.rs"]
mod oft_folder;

const WORDS: &str = "pick up the black bowl and place it on plate in: what action should robot \
                     take to ?\nout:";

fn folder() -> tempfile::TempDir {
    let (weights, _) = oft_folder::fixture();
    let dir = oft_folder::released_folder(&weights);
    let tok = strata_vla::random::word_level_tokenizer_json(WORDS, 32_064).unwrap();
    std::fs::write(dir.path().join("tokenizer.json"), tok).unwrap();
    dir
}

/// A deterministic `h × w` frame.
fn frame(h: usize, w: usize, seed: u8) -> Vec<u8> {
    (0..h * w * 3)
        .map(|i| ((i * 37 + seed as usize * 101) % 251) as u8)
        .collect()
}

fn observation(state: &[f32], prompt: &str) -> Value {
    Value::Map(vec![
        (
            "observation/image".into(),
            Value::NdArray(NdArray::from_u8(&[64, 64, 3], &frame(64, 64, 1)).unwrap()),
        ),
        (
            "observation/wrist_image".into(),
            Value::NdArray(NdArray::from_u8(&[64, 64, 3], &frame(64, 64, 2)).unwrap()),
        ),
        (
            "observation/state".into(),
            Value::NdArray(NdArray::from_f32(&[state.len()], state).unwrap()),
        ),
        ("prompt".into(), Value::String(prompt.into())),
    ])
}

const STATE: [f32; 8] = [0.1, -0.2, 0.3, 0.0, 0.5, -0.4, 0.02, -0.02];

/// The test request by hand: its frames, the backbones' images and pixel values, the
/// normalized proprio and the prompt ids, in OFT's order.
struct ByHand {
    frames: Vec<Tensor>,
    views: Vec<Tensor>,
    px: Tensor,
    proprio: Tensor,
    ids: Vec<u32>,
}

fn by_hand(dir: &std::path::Path, stats: &strata_models::oft::OftNormStats) -> ByHand {
    let frames: Vec<Tensor> = [1u8, 2]
        .iter()
        .map(|&s| Tensor::from_vec(frame(64, 64, s), (64, 64, 3), &Device::Cpu).unwrap())
        .collect();
    let views: Vec<Tensor> = frames
        .iter()
        .map(|f| policy_image(f, 42).unwrap())
        .collect();
    let px = pixel_values(&Tensor::stack(&views, 0).unwrap().unsqueeze(0).unwrap()).unwrap();
    let raw: Vec<f64> = STATE.iter().map(|&x| x as f64).collect();
    let proprio: Vec<f32> = stats
        .normalize_proprio(&raw)
        .unwrap()
        .into_iter()
        .map(|x| x as f32)
        .collect();
    let proprio = Tensor::from_vec(proprio, (1, 8), &Device::Cpu).unwrap();
    let tok = OftPromptTokenizer::from_file(&dir.join("tokenizer.json")).unwrap();
    let ids = tok.ids("Pick up the black bowl").unwrap();
    ByHand {
        frames,
        views,
        px,
        proprio,
        ids,
    }
}

#[test]
fn an_oft_folder_answers_as_the_libero_eval_would() {
    let dir = folder();
    let mut runner = Runner::open(
        dir.path(),
        RobotProfile::libero(),
        &CheckpointOptions::default(),
    )
    .unwrap();
    let meta = runner.metadata();
    assert_eq!(
        meta.get("policy").and_then(Value::as_str),
        Some("openvla-oft")
    );
    assert_eq!(
        meta.get("unnorm_key").and_then(Value::as_str),
        Some("tiny_libero_synthetic")
    );
    let mut episode = runner.new_episode(EpisodeKey::Unnamed(0));
    let reply = runner
        .infer(&mut episode, &observation(&STATE, "Pick up the black bowl"))
        .unwrap();
    let actions = reply.get("actions").and_then(Value::as_ndarray).unwrap();
    assert_eq!(actions.shape(), [8, 7]);
    let got = actions.to_f32_vec();

    // The same request by hand: the library's steps in OFT's order.
    let (oft, stats) = Oft::from_pretrained(dir.path(), None, DType::F32, &Device::Cpu).unwrap();
    let ByHand {
        px, proprio, ids, ..
    } = by_hand(dir.path(), &stats);
    assert_eq!(ids[0], 1, "BOS first");
    let norm = oft
        .predict_action(&[ids], &px, Some(&proprio), None)
        .unwrap()
        .normalized_actions
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let norm: Vec<f64> = norm.iter().map(|&x| x as f64).collect();
    let want = stats.unnormalize_actions(&norm).unwrap();
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        if i % 7 == 6 {
            // normalize_gripper_action(binarize=True) then invert_gripper_action.
            let expect = if 2.0 * w - 1.0 > 0.0 { -1.0 } else { 1.0 };
            assert_eq!(*g, expect, "gripper of step {}", i / 7);
        } else {
            assert!((*g as f64 - w).abs() < 1e-6, "action {i}: {g} vs {w}");
        }
    }
}

#[test]
fn bad_oft_requests_get_named_errors() {
    let dir = folder();
    let mut runner = Runner::open(
        dir.path(),
        RobotProfile::libero(),
        &CheckpointOptions::default(),
    )
    .unwrap();
    let mut episode = runner.new_episode(EpisodeKey::Unnamed(0));
    fn err(
        obs: &Value,
        runner: &mut Runner,
        episode: &mut strata_serve::server::Episode,
    ) -> String {
        runner.infer(episode, obs).unwrap_err().to_string()
    }
    let e = err(
        &observation(&STATE[..7], "pick up"),
        &mut runner,
        &mut episode,
    );
    assert!(
        e.contains("observation/state") && e.contains("8 values"),
        "{e}"
    );
    let mut nan = STATE;
    nan[2] = f32::NAN;
    let e = err(&observation(&nan, "pick up"), &mut runner, &mut episode);
    assert!(e.contains("observation/state") && e.contains("NaN"), "{e}");
    let e = err(&observation(&STATE, "  "), &mut runner, &mut episode);
    assert!(e.contains("empty"), "{e}");
    let Value::Map(mut entries) = observation(&STATE, "pick up") else {
        unreachable!()
    };
    entries.retain(|(k, _)| k != "observation/wrist_image");
    let e = err(&Value::Map(entries), &mut runner, &mut episode);
    assert!(e.contains("observation/wrist_image"), "{e}");
    // The server stays usable after errors.
    assert!(runner
        .infer(&mut episode, &observation(&STATE, "pick up"))
        .is_ok());

    // A profile with one image for a two-image model is refused at open.
    let mut one = RobotProfile::libero();
    one.images.truncate(1);
    let e = Runner::open(dir.path(), one, &CheckpointOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("1 image keys") && e.contains("2 images"), "{e}");
    // No tokenizer.
    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    let e = Runner::open(
        dir.path(),
        RobotProfile::libero(),
        &CheckpointOptions::default(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
}

/// `tf.image.crop_and_resize` samples a linear ramp exactly: output pixel `i` of `n` reads the
/// ramp at `lo·(n−1) + i·(hi−lo)·(n−1)/(n−1)` with `[lo, hi]` the central `sqrt(0.9)` box,
/// then `⌊v · 255.5⌋`.
#[test]
fn center_crop_is_tf_crop_and_resize_of_the_central_90_percent() {
    let n = 50;
    let ramp: Vec<u8> = (0..n * n * 3).map(|i| (((i / 3) % n) * 5) as u8).collect();
    let img = Tensor::from_vec(ramp, (n, n, 3), &Device::Cpu).unwrap();
    let out = center_crop(&img).unwrap().to_vec3::<u8>().unwrap();
    let side = 0.9f64.sqrt();
    let (lo, hi) = ((1.0 - side) / 2.0, (1.0 + side) / 2.0);
    for x in [0usize, 7, 25, 49] {
        let pos = lo * (n - 1) as f64 + x as f64 * (hi - lo);
        let v = pos * 5.0 / 255.0;
        let want = (v * 255.5).floor() as u8;
        assert_eq!(out[10][x][0], want, "x = {x}");
    }
    // A constant image stays constant.
    let flat = Tensor::full(77u8, (32, 32, 3), &Device::Cpu).unwrap();
    let c = center_crop(&flat)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<u8>()
        .unwrap();
    assert!(c.iter().all(|&v| v == 77));
}

/// A StrataVLA-on-OFT folder served: the reply is `StrataOft`'s step on the same request, with
/// the geometry expert given the frames as received (paper line 284) while the backbones see
/// their resized, center-cropped images.
#[test]
fn a_strata_oft_folder_gives_its_expert_the_received_frames() {
    use strata_models::vggt::{Aggregator, AggregatorConfig, AGGREGATOR_CONFIG_FILE};
    use strata_vla::oft_policy::{OftObservation, StrataOft};
    let dir = folder();
    // Adapters after Llama layer 0 with random up-projections (geometry moves the actions), the
    // router always on, a tiny random VGGT.
    let vggt_cfg = AggregatorConfig::tiny();
    let mut strata = strata_vla::StrataConfig::openvla_oft(64, 2, 2 * vggt_cfg.embed_dim);
    strata.layers = vec![0];
    strata.adapter.interaction_dim = 16;
    strata.adapter.num_heads = 2;
    strata.router.router_hidden = 8;
    strata.router.tau_route = 0.0;
    let weights = dir.path().join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    tensors.extend(strata_vla::random::init_strata_tensors(&strata, 5, false).unwrap());
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    std::fs::write(
        dir.path().join(strata_vla::config::STRATA_CONFIG_FILE),
        serde_json::to_string(&strata).unwrap(),
    )
    .unwrap();
    let spec = Aggregator::param_spec(&vggt_cfg).unwrap();
    let vggt: std::collections::HashMap<String, Tensor> =
        strata_models::checkpoint::random_tensors(&spec, 0.02, 1, DType::F32, &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, v)| (format!("aggregator.{k}"), v))
            .collect();
    let vggt_dir = dir.path().join("vggt");
    std::fs::create_dir(&vggt_dir).unwrap();
    candle_core::safetensors::save(&vggt, vggt_dir.join("model.safetensors")).unwrap();
    std::fs::write(
        vggt_dir.join(AGGREGATOR_CONFIG_FILE),
        serde_json::to_string(&vggt_cfg).unwrap(),
    )
    .unwrap();

    let mut runner = Runner::open(
        dir.path(),
        RobotProfile::libero(),
        &CheckpointOptions::default(),
    )
    .unwrap();
    let mut episode = runner.new_episode(EpisodeKey::Unnamed(0));
    let reply = runner
        .infer(&mut episode, &observation(&STATE, "Pick up the black bowl"))
        .unwrap();
    let served = reply
        .get("actions")
        .and_then(Value::as_ndarray)
        .unwrap()
        .to_f32_vec();
    let alpha = reply
        .get("strata")
        .and_then(|t| t.get("alpha"))
        .and_then(Value::as_f64)
        .unwrap();

    let (mut policy, stats) =
        StrataOft::open(dir.path(), &vggt_dir, None, DType::F32, &Device::Cpu).unwrap();
    let ByHand {
        frames,
        views,
        px,
        proprio,
        ids,
    } = by_hand(dir.path(), &stats);
    let out = policy
        .step(&OftObservation {
            prompt: &ids,
            pixel_values: &px,
            proprio: Some(&proprio),
            views: &frames,
            depth: &[],
        })
        .unwrap();
    assert_eq!(out.telemetry.alpha as f64, alpha);
    let norm: Vec<f64> = out
        .actions
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|&x| x as f64)
        .collect();
    let want = stats.unnormalize_actions(&norm).unwrap();
    for (i, (g, w)) in served.iter().zip(&want).enumerate() {
        if i % 7 != 6 {
            assert!((*g as f64 - w).abs() < 1e-6, "action {i}: {g} vs {w}");
        }
    }
    // Given the policy's crops instead, the expert's memory (and the actions) would differ.
    let mut policy2 = StrataOft::open(dir.path(), &vggt_dir, None, DType::F32, &Device::Cpu)
        .unwrap()
        .0;
    let cropped = policy2
        .step(&OftObservation {
            prompt: &ids,
            pixel_values: &px,
            proprio: Some(&proprio),
            views: &views,
            depth: &[],
        })
        .unwrap();
    assert_ne!(
        cropped
            .actions
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        out.actions.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
}
