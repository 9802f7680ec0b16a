//! What every `strata` command shares: logging (`-v` / `-q`, `RUST_LOG`, library warnings on
//! stderr outside `serve`), choice arguments listed by `--help`, `--device` / `--dtype` on the
//! training commands, and a binary that works outside the repository.

use std::path::Path;
use std::process::{Command, Output};

use strata_data::{DatasetWriter, Image, ImageStorage};

#[path = "support/run.rs"]
mod run;
use run::strata;

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// The binary with no inherited logging or fixture settings, run in `cwd`.
fn strata_in(cwd: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_strata"));
    c.current_dir(cwd)
        .args(args)
        .env_remove("RUST_LOG")
        .env_remove("STRATA_GOLDEN_DIR")
        .env_remove("STRATA_LIBERO_PYTHON");
    c
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Four episodes (state 8, action 7, one 32×32 camera as PNG in the parquet: no FFmpeg).
fn write_dataset(root: &Path) {
    let mut w = DatasetWriter::create(
        root,
        10.0,
        8,
        7,
        &[("observation.images.image", 32, 32)],
        ImageStorage::Parquet,
        "panda",
    )
    .unwrap();
    for ep in 0..4 {
        for t in 0..4 {
            let img = Image::filled(32, 32, [40 * ep as u8, 30 * t as u8, 120]);
            let state: Vec<f32> = (0..8).map(|k| (ep * 10 + t + k) as f32 * 0.01).collect();
            let action: Vec<f32> = (0..7).map(|k| ((ep + k) as f32 * 0.1).sin()).collect();
            w.add_frame(
                &state,
                &action,
                &[img],
                "pick up the black bowl between the plate and the ramekin",
            )
            .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

/// A prompt longer than the config's `max_token_len` is cut with a warning (strata-models logs
/// it, as openpi does); `strata gain` is not `serve`, and the warning still reaches stderr, also
/// under `-q`, which silences the info lines; `RUST_LOG=error` silences it.
#[test]
fn library_warnings_reach_stderr_in_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, data) = (dir.path().join("ckpt"), dir.path().join("data"));
    strata(&[
        "checkpoint",
        "init",
        "--preset",
        "tiny",
        ckpt.to_str().unwrap(),
    ]);
    write_dataset(&data);
    let mut cfg: serde_json::Value =
        serde_json::to_value(strata_train::config::TrainConfig::preset("tiny").unwrap()).unwrap();
    cfg["data"]["sampler"] = serde_json::json!({"kind": "uniform", "dev_fraction": 0.5});
    cfg["data"]["max_token_len"] = 4.into();
    let cfg_path = dir.path().join("train.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let gain = |extra: &[&str], rust_log: Option<&str>| {
        let mut args = vec![
            "gain",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--dataset",
            data.to_str().unwrap(),
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
        ];
        let out = dir.path().join("gains.json");
        args.push(out.to_str().unwrap());
        args.extend_from_slice(extra);
        let mut c = strata_in(dir.path(), &args);
        if let Some(v) = rust_log {
            c.env("RUST_LOG", v);
        }
        let out = c.output().unwrap();
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "{args:?}\n{stdout}\n{stderr}");
        stderr
    };
    let warning = "exceeds max length (4), truncating";
    let info = "measuring g_k on";

    let stderr = gain(&[], None);
    assert!(
        stderr.contains(warning) && stderr.contains("WARN"),
        "{stderr}"
    );
    assert!(stderr.contains(info), "{stderr}");

    let stderr = gain(&["-q"], None);
    assert!(stderr.contains(warning), "{stderr}");
    assert!(
        !stderr.contains(info),
        "-q must silence info lines:\n{stderr}"
    );

    let stderr = gain(&[], Some("error"));
    assert!(
        !stderr.contains(warning) && !stderr.contains(info),
        "{stderr}"
    );
    // A targeted RUST_LOG directive adds to the default level instead of replacing it.
    let stderr = gain(&["-q"], Some("strata=info"));
    assert!(
        stderr.contains(warning) && stderr.contains(info),
        "{stderr}"
    );
}

#[test]
fn help_lists_the_values_of_choice_arguments() {
    let here = Path::new(REPO);
    for (args, values) in [
        (
            &["train", "--help"][..],
            &["libero", "simplerenv", "real_world", "tiny", "f32", "bf16"][..],
        ),
        (
            &["eval", "libero", "--help"],
            &[
                "libero_spatial",
                "libero_10",
                "openpi",
                "lerobot",
                "--device",
            ],
        ),
        (&["bench", "strata", "--help"], &["mid", "full"]),
        (&["checkpoint", "init", "--help"], &["tiny", "mid"]),
        (&["geometry", "--help"], &["--device", "--dtype"]),
        (&["gain", "--help"], &["--device", "real_world"]),
    ] {
        let out = strata_in(here, args).output().unwrap();
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "{args:?}: {stderr}");
        for v in values {
            assert!(stdout.contains(v), "{args:?} --help lacks {v}:\n{stdout}");
        }
    }
    // The old spelling of a preset still parses; an unknown one lists the choices.
    let out = strata_in(here, &["train", "--preset", "real-world", "--help"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out).1);
    let out = strata_in(here, &["train", "--preset", "nope", "--init", "x"])
        .output()
        .unwrap();
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(
        stderr.contains("possible values") && stderr.contains("real_world"),
        "{stderr}"
    );
}

/// Training keeps f32 master weights: another dtype is refused, naming the supported set,
/// before any file is read; CUDA without the `cuda` feature names the feature.
#[test]
fn training_commands_take_device_and_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let common = ["--dataset", "no-such-ds", "--out", "run"];
    for (cmd, ckpt_flag) in [("train", "--init"), ("gain", "--checkpoint")] {
        let mut args = vec![cmd, ckpt_flag, "no-such-ckpt"];
        args.extend_from_slice(&common);
        let mut bf16 = args.clone();
        bf16.extend_from_slice(&["--dtype", "f16"]);
        let out = strata_in(dir.path(), &bf16).output().unwrap();
        let (_, stderr) = text(&out);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(
            stderr.contains("keeps f32 weights") && stderr.contains("supported: f32"),
            "{stderr}"
        );
        #[cfg(not(feature = "cuda"))]
        {
            let mut cuda = args.clone();
            cuda.extend_from_slice(&["--device", "cuda:1"]);
            let out = strata_in(dir.path(), &cuda).output().unwrap();
            let (_, stderr) = text(&out);
            assert!(stderr.contains("without the `cuda` feature"), "{stderr}");
        }
        // On the CPU in f32 it gets as far as the checkpoint, and names it.
        let out = strata_in(dir.path(), &args).output().unwrap();
        let (_, stderr) = text(&out);
        assert!(stderr.contains("no-such-ckpt"), "{stderr}");
    }
}

/// No path of the build machine is compiled in: from a folder outside the checkout `strata
/// golden DIR` runs, `strata golden` alone and `strata eval libero` without a Python say what
/// to pass, and `--help` works.
#[test]
fn works_outside_the_repository() {
    let outside = tempfile::tempdir().unwrap();
    let fixtures = outside.path().join("fixtures");
    std::fs::create_dir(&fixtures).unwrap();
    for f in ["vggt_tiny.json", "vggt_tiny.safetensors"] {
        std::fs::copy(
            Path::new(REPO).join("tests/fixtures/golden").join(f),
            fixtures.join(f),
        )
        .unwrap();
    }
    let cwd = outside.path();
    let out = strata_in(cwd, &["golden", "fixtures"]).output().unwrap();
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("vggt_tiny") && stdout.contains("0 failed"),
        "{stdout}"
    );

    let out = strata_in(cwd, &["golden"]).output().unwrap();
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr.contains("not inside a strata checkout") && stderr.contains("strata golden DIR"),
        "{stderr}"
    );
    // $STRATA_GOLDEN_DIR alone is enough outside a checkout.
    let out = strata_in(cwd, &["golden"])
        .env("STRATA_GOLDEN_DIR", &fixtures)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out).1);

    let out = strata_in(cwd, &["eval", "libero", "--help"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let out = strata_in(cwd, &["eval", "libero", "--checkpoint", "ckpt"])
        .output()
        .unwrap();
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr.contains("no LIBERO Python") && stderr.contains("strata eval libero-venv"),
        "{stderr}"
    );
}

/// `strata geometry --dtype f16` runs VGGT in f16 (on the CPU) and saves the memory in f16,
/// within half-precision rounding of the f32 memory; bf16 on the CPU (bf16 products, f32
/// tensors) saves an f32 memory within bf16 rounding, or is refused without AVX512-BF16.
#[test]
fn geometry_takes_the_dtype() {
    use candle_core::{DType, Device};
    let dir = tempfile::tempdir().unwrap();
    let all = candle_core::safetensors::load(
        Path::new(REPO).join("tests/fixtures/golden/vggt_tiny.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let weights: std::collections::HashMap<_, _> = all
        .into_iter()
        .filter(|(k, _)| k.starts_with("aggregator."))
        .collect();
    candle_core::safetensors::save(&weights, dir.path().join("model.safetensors")).unwrap();
    let cfg = strata_models::vggt::AggregatorConfig::reduced(98, 64, 4, 2, 3);
    let cfg_path = dir.path().join("aggregator.json");
    std::fs::write(&cfg_path, serde_json::to_string(&cfg).unwrap()).unwrap();
    let img =
        image::RgbImage::from_fn(98, 98, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 7]));
    let view = dir.path().join("view.png");
    img.save(&view).unwrap();
    let memory = |dtype: &str| {
        let out_path = dir.path().join(format!("memory_{dtype}.safetensors"));
        let out = strata_in(
            dir.path(),
            &[
                "geometry",
                "--vggt",
                dir.path().to_str().unwrap(),
                "--aggregator-config",
                cfg_path.to_str().unwrap(),
                "--out",
                out_path.to_str().unwrap(),
                "--dtype",
                dtype,
                view.to_str().unwrap(),
            ],
        )
        .output()
        .unwrap();
        let (_, stderr) = text(&out);
        assert!(out.status.success(), "{dtype}: {stderr}");
        candle_core::safetensors::load(&out_path, &Device::Cpu).unwrap()["geometry_memory"].clone()
    };
    let (full, half) = (memory("f32"), memory("f16"));
    assert_eq!(full.dtype(), DType::F32);
    assert_eq!(half.dtype(), DType::F16);
    let max = |t: &candle_core::Tensor| {
        t.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let err = max(&(half.to_dtype(DType::F32).unwrap() - &full).unwrap()) / max(&full);
    // Not bit-equal (it really ran in f16), and within the golden f16 tolerance (16 u).
    assert!(err > 0.0 && err < 7.8e-3, "relative error {err}");

    if strata_models::nn::bf16_gemm::available() {
        let bf16 = memory("bf16");
        assert_eq!(bf16.dtype(), DType::F32);
        let err = max(&(&bf16 - &full).unwrap()) / max(&full);
        // Rounded products (not f32), within the golden bf16 tolerance (16 u = 6.25e-2).
        assert!(err > 1e-5 && err < 6.25e-2, "bf16 relative error {err}");
    } else {
        let out = strata_in(
            dir.path(),
            &[
                "geometry", "--vggt", "x", "--out", "y", "--dtype", "bf16", "z.png",
            ],
        )
        .output()
        .unwrap();
        assert!(text(&out).1.contains("AVX512-BF16"), "{}", text(&out).1);
    }
}

/// Output into a pipe whose reader is gone (`strata train --print-config | head -0`) ends the
/// command by SIGPIPE, as with any Unix tool, not by a "failed printing to stdout" panic.
#[cfg(unix)]
#[test]
fn printing_into_a_closed_pipe_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    let dir = tempfile::tempdir().unwrap();
    // The read end is closed before the child starts, so its first write meets no reader
    // (dropping a piped stdout after `spawn` raced the child's write into the pipe buffer).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = strata_in(
        dir.path(),
        &["train", "--print-config", "--preset", "libero"],
    )
    .stdout(writer)
    .stderr(Stdio::piped())
    .output()
    .unwrap();
    let (_, stderr) = text(&out);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        out.status.signal(),
        Some(13),
        "status {:?}: {stderr}",
        out.status
    );
}
