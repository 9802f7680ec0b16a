//! The `strata` binary end to end: golden exit codes and the bench JSON.

use std::process::Command;

fn strata() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_strata"));
    c.env_remove("STRATA_GOLDEN_DIR");
    c
}

/// Runs `strata ARGS --out PATH`, which must succeed, and reads the JSON it wrote.
fn bench_json(args: &[&str], path: &std::path::Path) -> serde_json::Value {
    let out = strata().args(args).arg("--out").arg(path).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn golden_passes_on_repo_fixtures() {
    let out = strata().arg("golden").output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("vggt_518") && stdout.contains("geometry_memory"),
        "{stdout}"
    );
    assert!(
        stdout.contains("pi0_tiny") && stdout.contains("sample_actions"),
        "{stdout}"
    );
    assert!(
        stdout.contains("oft_tiny") && stdout.contains("predict_actions"),
        "{stdout}"
    );
    assert!(
        stdout.contains("golden: 52 passed, 0 failed, 0 skipped"),
        "{stdout}"
    );
}

#[test]
fn golden_exits_nonzero_on_failure() {
    let dir = tempfile::tempdir().unwrap();
    let repo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");
    std::fs::copy(
        format!("{repo}/vggt_tiny.json"),
        dir.path().join("vggt_tiny.json"),
    )
    .unwrap();
    // Weights file of the other fixture: wrong shapes for this config.
    std::fs::copy(
        format!("{repo}/vggt_518.safetensors"),
        dir.path().join("vggt_tiny.safetensors"),
    )
    .unwrap();
    let out = strata().arg("golden").arg(dir.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("FAIL"), "{stdout}");
    // $STRATA_GOLDEN_DIR adds folders.
    let out = strata()
        .arg("golden")
        .env("STRATA_GOLDEN_DIR", dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("52 passed") && stdout.contains("FAIL"),
        "{stdout}"
    );
}

#[test]
fn bench_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("b.json");
    let args = [
        "bench",
        "vggt",
        "--embed-dim",
        "32",
        "--depth",
        "1",
        "--heads",
        "2",
        "--img-size",
        "56",
        "--runs",
        "3",
        "--warmup",
        "0",
    ];
    let v = bench_json(&args, &path);
    assert_eq!(v["runs"], 3);
    assert_eq!(v["times_ms"].as_array().unwrap().len(), 3);
    assert!(v["median_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(v["config"]["embed_dim"], 32);
    assert_eq!(v["tokens_per_view"], 5 + 16);
    assert!(v["peak_rss_bytes"].as_u64().unwrap() > 0);
}

#[test]
fn bench_gemm_reports_every_shape_and_names_a_bad_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.json");
    let v = bench_json(
        &["bench", "gemm", "--shapes", "8x16x24,3x5x7", "--runs", "2"],
        &path,
    );
    let shapes = v["shapes"].as_array().unwrap();
    assert_eq!(shapes.len(), 2);
    assert_eq!(
        (
            shapes[1]["m"].as_u64(),
            shapes[1]["k"].as_u64(),
            shapes[1]["n"].as_u64()
        ),
        (Some(3), Some(5), Some(7))
    );
    assert!(shapes
        .iter()
        .all(|s| s["gflop_per_s"].as_f64().unwrap() > 0.0));
    let out = strata()
        .args(["bench", "gemm", "--shapes", "8x16", "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"8x16\" is not MxKxN"), "{err}");
}

/// `strata bench pi0 --train` runs full fine-tuning steps of the mid π0 (the issue 16 training
/// row) and reports them; the loss is finite and every π0 tensor is counted.
#[test]
fn bench_pi0_train_times_full_fine_tuning_steps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.json");
    let args = [
        "bench",
        "pi0",
        "--train",
        "--vocab-size",
        "1024",
        "--batch-size",
        "1",
        "--cameras",
        "1",
        "--tokens",
        "8",
        "--runs",
        "2",
        "--warmup",
        "0",
    ];
    let v = bench_json(&args, &path);
    assert_eq!(v["benchmark"], "pi0_train_step");
    assert_eq!(v["step_ms"].as_array().unwrap().len(), 2);
    let losses = v["losses"].as_array().unwrap();
    assert!(losses
        .iter()
        .all(|l| l.as_f64().unwrap().is_finite() && l.as_f64().unwrap() > 0.0));
    assert_eq!(v["config"]["vocab_size"], 1024);
    // The mid π0 at vocabulary 1024 (lerobot's PI0Pytorch at this config: 41.6 M parameters).
    let params = v["params"].as_u64().unwrap();
    assert!((30_000_000..45_000_000).contains(&params), "{params}");
}

/// `strata bench oft` at the tiny preset: the JSON has every run, the config it prints with
/// `--print-config` (what tools/bench/torch_oft.py builds) and the FLOP counts.
#[test]
fn bench_oft_times_chunks_and_prints_its_config() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("o.json");
    let args = [
        "bench", "oft", "--preset", "tiny", "--runs", "2", "--warmup", "0",
    ];
    let v = bench_json(&args, &path);
    assert_eq!(v["benchmark"], "oft_predict_action");
    assert_eq!(v["chunk_ms"].as_array().unwrap().len(), 2);
    // 32 prompt ids + 29871 + 56 action slots + STOP, and 2 × 9 patches + the proprio token.
    assert_eq!(v["llm_sequence"], 32 + 1 + 56 + 1 + 19);
    assert!(v["official_matmul_gflop"].as_f64() > v["matmul_gflop"].as_f64());
    assert!(v["check_against_official"].is_null());
    let out = strata()
        .args(["bench", "oft", "--preset", "tiny", "--print-config"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed, v["config"]);
    let cfg: strata_models::oft::OftConfig = serde_json::from_value(printed).unwrap();
    assert_eq!(cfg, strata_models::oft::OftConfig::tiny());
}

/// `strata bench oft --weights` on a file in torch_oft.py --save's layout, made from the oft_tiny
/// golden fixture (the official code's weights, prompt, images, proprio and predict_action's
/// normalized actions): strata's actions are within the fixture's float32 tolerance.
#[test]
fn bench_oft_weights_reproduce_the_official_actions() {
    use candle_core::{DType, Device, Tensor};
    let repo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");
    let fixture =
        candle_core::safetensors::load(format!("{repo}/oft_tiny.safetensors"), &Device::Cpu)
            .unwrap();
    let mut file: std::collections::HashMap<String, Tensor> = fixture
        .iter()
        .filter(|(k, _)| !k.starts_with("input.") && !k.starts_with("output."))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect();
    let len = fixture["input.predict_prompt_len"]
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()[0] as usize;
    let prompt = fixture["input.predict_input_ids"]
        .narrow(1, 0, len)
        .unwrap();
    for (key, t) in [
        ("input.prompt_ids", prompt),
        ("input.pixel_values", fixture["input.pixel_values"].clone()),
        ("input.proprio", fixture["input.proprio"].clone()),
        (
            "output.normalized_actions",
            fixture["output.predict_normalized_actions"].clone(),
        ),
    ] {
        file.insert(key.into(), t);
    }
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("w.safetensors");
    candle_core::safetensors::save(&file, &weights).unwrap();
    let path = dir.path().join("o.json");
    let args = [
        "bench",
        "oft",
        "--preset",
        "tiny",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--weights",
        weights.to_str().unwrap(),
    ];
    let v = bench_json(&args, &path);
    let err = v["check_against_official"]["max_rel_err"].as_f64().unwrap();
    assert!(err < 1e-4, "{err}");
    assert_eq!(v["prompt_tokens"], len);
    // The mid preset refuses these weights, naming a mis-shaped tensor.
    let out = strata()
        .args([
            "bench",
            "oft",
            "--weights",
            weights.to_str().unwrap(),
            "--out",
        ])
        .arg(&path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("vision_backbone.featurizer"), "{stderr}");
}

#[test]
fn geometry_from_images_and_checkpoint() {
    use candle_core::{DType, Device, Tensor};
    use strata_models::vggt::{Aggregator, AggregatorConfig};

    let dir = tempfile::tempdir().unwrap();
    let repo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");
    let all = candle_core::safetensors::load(format!("{repo}/vggt_tiny.safetensors"), &Device::Cpu)
        .unwrap();
    let weights: std::collections::HashMap<_, _> = all
        .into_iter()
        .filter(|(k, _)| k.starts_with("aggregator."))
        .collect();
    candle_core::safetensors::save(&weights, dir.path().join("model.safetensors")).unwrap();
    let cfg = AggregatorConfig::reduced(98, 64, 4, 2, 3);
    let cfg_path = dir.path().join("aggregator.json");
    std::fs::write(&cfg_path, serde_json::to_string(&cfg).unwrap()).unwrap();

    // Two views of different sizes.
    let mut frames = Vec::new();
    for (i, (w, h)) in [(64u32, 48u32), (98, 98)].into_iter().enumerate() {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 5) as u8, (i * 90) as u8])
        });
        let path = dir.path().join(format!("view{i}.png"));
        img.save(&path).unwrap();
        frames.push(
            Tensor::from_vec(img.into_raw(), (h as usize, w as usize, 3), &Device::Cpu).unwrap(),
        );
    }
    let out_path = dir.path().join("memory.safetensors");
    let out = strata()
        .arg("geometry")
        .arg("--vggt")
        .arg(dir.path())
        .arg("--aggregator-config")
        .arg(&cfg_path)
        .arg("--out")
        .arg(&out_path)
        .arg(dir.path().join("view0.png"))
        .arg(dir.path().join("view1.png"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got =
        candle_core::safetensors::load(&out_path, &Device::Cpu).unwrap()["geometry_memory"].clone();
    assert_eq!(got.dims(), &[1, 32, 128]);

    // Same numbers as the library on the same frames.
    let vb = candle_nn::VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    let enc = strata_vla::GeometryEncoder::new(Aggregator::new(&cfg, vb.pp("aggregator")).unwrap());
    let prepared: Vec<Tensor> = frames
        .iter()
        .map(|f| enc.prepare(&f.unsqueeze(0).unwrap()).unwrap())
        .collect();
    let want = enc.memory(&Tensor::cat(&prepared, 1).unwrap()).unwrap();
    let diff = (got - want)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap();
    assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);

    // A missing image is a clear error.
    let out = strata()
        .args(["geometry", "--out"])
        .arg(&out_path)
        .arg("--vggt")
        .arg(dir.path())
        .arg("--aggregator-config")
        .arg(&cfg_path)
        .arg(dir.path().join("nope.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.png"));
}

#[test]
fn demo_plays_the_built_in_episode() {
    let dir = tempfile::tempdir().unwrap();
    let json_path = dir.path().join("demo.json");
    let out = strata()
        .args(["demo", "--out"])
        .arg(&json_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("| amortized | 16 |"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    let routes: Vec<&str> = v["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["route"].as_str().unwrap())
        .collect();
    // Three distinct scenes miss once each (the last one returns to the first, still cached);
    // the over-exposed frame is bypassed; everything else hits.
    assert_eq!(
        routes.iter().filter(|r| **r == "miss").count(),
        3,
        "{routes:?}"
    );
    assert_eq!(routes[7], "bypass");
    assert_eq!(routes.iter().filter(|r| **r == "hit").count(), 12);
    assert_eq!(v["vggt_calls"], 3);
    assert_eq!(v["cache"]["peak_entries"], 3);
}

#[test]
fn checkpoint_init_writes_a_loadable_strata_checkpoint() {
    use candle_core::{DType, Device, Tensor};
    use strata_models::processing::{NormMode, NormStatsFile, PromptTokenizer};
    use strata_vla::{Route, StrataPolicy};

    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny");
    let out = strata()
        .args(["checkpoint", "init", "--preset", "tiny"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A second init into the same folder is refused without --force.
    let again = strata()
        .args(["checkpoint", "init"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));

    let mut policy =
        StrataPolicy::from_pretrained(&ckpt, &ckpt.join("vggt"), DType::F32, &Device::Cpu).unwrap();
    let tok = PromptTokenizer::from_file(ckpt.join("tokenizer.json"), 48).unwrap();
    let prompt = tok
        .tokenize("pick up the black bowl next to the plate")
        .unwrap();
    assert_eq!(prompt.tokens[0], 2);
    assert!(
        prompt.tokens[1..prompt.num_tokens].iter().all(|&t| t != 4),
        "LIBERO words are in the vocabulary"
    );
    let stats = NormStatsFile::from_openpi_json(ckpt.join("norm_stats.json")).unwrap();
    assert_eq!(
        stats.normalizer("state", NormMode::MeanStd).unwrap().dim(),
        8
    );
    assert_eq!(
        stats
            .normalizer("actions", NormMode::MeanStd)
            .unwrap()
            .dim(),
        7
    );

    // One step through the whole pipeline.
    let (ids, mask) = prompt.to_tensors(&Device::Cpu).unwrap();
    let frames =
        [0u8, 1].map(|i| Tensor::full(60u8 + 50 * i, (128, 160, 3), &Device::Cpu).unwrap());
    let pi0 = policy.pi0().config().clone();
    let state = Tensor::zeros((1, pi0.max_state_dim), DType::F32, &Device::Cpu).unwrap();
    let cams = strata_models::processing::CameraFrames {
        base_0_rgb: Some(frames[0].clone()),
        left_wrist_0_rgb: Some(frames[1].clone()),
        right_wrist_0_rgb: None,
    };
    let s = pi0.vision.image_size;
    let pre = strata_models::processing::preprocess_cameras(&cams, (s, s)).unwrap();
    let inputs = pre
        .to_inputs(ids.unsqueeze(0).unwrap(), mask.unsqueeze(0).unwrap(), state)
        .unwrap();
    let views = vec![
        frames[0].clone(),
        frames[1].clone(),
        Tensor::zeros((8, 8, 3), DType::U8, &Device::Cpu).unwrap(),
    ];
    let noise = Tensor::zeros(
        (1, pi0.chunk_size, pi0.max_action_dim),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let step = policy.step(&inputs, &views, &noise).unwrap();
    assert_eq!(
        step.actions.dims(),
        &[1, pi0.chunk_size, pi0.max_action_dim]
    );
    // Flat grey frames have no contrast: quality 0.4·1 ≥ τ_q, so geometry runs (a miss).
    assert_eq!(step.telemetry.route, Route::Miss);
}

/// The default build is CPU-only: every command that takes `--device` refuses CUDA with an error
/// that names the missing `cuda` feature, before building any model.
#[test]
#[cfg(not(feature = "cuda"))]
fn cuda_device_needs_the_cuda_feature() {
    let cases: [&[&str]; 4] = [
        &["golden", "--device", "cuda"],
        &["demo", "--device", "cuda:0"],
        &["serve", "--checkpoint", "no-such-dir", "--device", "cuda"],
        &[
            "bench",
            "strata",
            "--preset",
            "full",
            "--random-weights",
            "--device",
            "cuda",
            "--dtype",
            "bf16",
        ],
    ];
    for args in cases {
        let out = strata().args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(
            stderr.contains("without the `cuda` feature") && stderr.contains("--features cuda"),
            "{args:?}: {stderr}"
        );
    }
}

/// The half-precision path (f32 norms, softmax, RoPE and mask; f32 action heads) on the CPU in
/// f16, held to the low-precision tolerance; bf16 on the CPU (bf16 products in every Linear,
/// f32 tensors) passes under bf16's tolerance where the CPU has AVX512-BF16, and is refused,
/// naming the missing instructions, where it has not.
#[test]
fn golden_runs_in_f16_and_bf16_on_the_cpu() {
    let out = strata()
        .args(["golden", "--dtype", "f16"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("dtype f16"), "{stdout}");
    assert!(
        stdout.contains("golden: 52 passed, 0 failed, 0 skipped"),
        "{stdout}"
    );
    let out = strata()
        .args(["golden", "--dtype", "bf16"])
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    if strata_models::nn::bf16_gemm::available() {
        assert!(out.status.success(), "{stdout}{stderr}");
        assert!(
            stdout.contains("dtype bf16") && stdout.contains("bf16 products"),
            "{stdout}"
        );
        assert!(
            stdout.contains("golden: 52 passed, 0 failed, 0 skipped"),
            "{stdout}"
        );
    } else {
        assert_eq!(out.status.code(), Some(1));
        assert!(stderr.contains("AVX512-BF16"), "{stderr}");
    }
    // An explicit tolerance overrides every float tolerance (here: impossibly tight for f16).
    let out = strata()
        .args(["golden", "--dtype", "f16", "--tolerance", "1e-9"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
}
