//! `strata gain` and `strata train` from a `strata checkpoint init --preset tiny` checkpoint on a
//! LeRobot v3.0 dataset with mp4 cameras, and the trained checkpoint served by `StrataPolicy`.

use std::path::Path;
use std::process::Command;

use candle_core::{DType, Device};
use strata_data::{DatasetWriter, Image, ImageStorage};

#[path = "support/run.rs"]
mod run;
use run::strata;

/// Six LIBERO-like episodes (state 8, action 7, two 64×64 cameras as AV1 mp4, the writer's
/// lerobot default), two tasks.
fn write_dataset(root: &Path) {
    write_dataset_of(
        root,
        &[
            "pick up the black bowl between the plate and the ramekin",
            "pick up the bowl",
        ],
        6,
    );
}

/// `episodes` episodes of that form, cycling through `tasks`.
fn write_dataset_of(root: &Path, tasks: &[&str], episodes: usize) {
    let mut w = DatasetWriter::create(
        root,
        10.0,
        8,
        7,
        &[
            ("observation.images.image", 64, 64),
            ("observation.images.wrist_image", 64, 64),
        ],
        ImageStorage::Video,
        "panda",
    )
    .unwrap();
    for ep in 0..episodes {
        let task = tasks[ep % tasks.len()];
        for t in 0..6 {
            let mut img = Image::filled(64, 64, [(40 * ep % 256) as u8, 30 * t as u8, 120]);
            for (i, px) in img.data.chunks_mut(3).enumerate() {
                px[2] = ((i * 7 + ep * 13) % 256) as u8;
            }
            let state: Vec<f32> = (0..8).map(|k| (ep * 10 + t + k) as f32 * 0.01).collect();
            let action: Vec<f32> = (0..7).map(|k| ((ep + k) as f32 * 0.1).sin()).collect();
            w.add_frame(&state, &action, &[img.clone(), img], task)
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

/// `strata train --init CKPT --dataset DATA --out RUN --config CFG EXTRA...`.
fn train_run(ckpt: &Path, data: &Path, run: &Path, cfg: &Path, extra: &[&str]) {
    let p = |p: &Path| p.to_str().unwrap().to_string();
    let (ckpt, data, run, cfg) = (p(ckpt), p(data), p(run), p(cfg));
    let mut args = vec![
        "train",
        "--init",
        &ckpt,
        "--dataset",
        &data,
        "--out",
        &run,
        "--config",
        &cfg,
    ];
    args.extend_from_slice(extra);
    strata(&args);
}

/// `strata checkpoint init --preset tiny DIR/ckpt`.
fn tiny_checkpoint(dir: &Path) -> std::path::PathBuf {
    let ckpt = dir.join("ckpt");
    strata(&[
        "checkpoint",
        "init",
        "--preset",
        "tiny",
        ckpt.to_str().unwrap(),
    ]);
    ckpt
}

#[test]
fn gain_then_two_stage_training_then_the_checkpoint_serves() {
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, data) = (tiny_checkpoint(dir.path()), dir.path().join("data"));
    write_dataset(&data);

    // A config with a 2-episode dev split so that gains have dev samples.
    let mut cfg: serde_json::Value =
        serde_json::to_value(strata_train::config::TrainConfig::preset("tiny").unwrap()).unwrap();
    cfg["data"]["sampler"] =
        serde_json::json!({"kind": "instruction_temperature", "dev_fraction": 0.34});
    cfg["batch_size"] = 2.into();
    let cfg_path = dir.path().join("train.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();

    let gains = dir.path().join("gains.json");
    let out = strata(&[
        "gain",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--dataset",
        data.to_str().unwrap(),
        "--config",
        cfg_path.to_str().unwrap(),
        "--out",
        gains.to_str().unwrap(),
    ]);
    let table: strata_train::labels::GainTable =
        serde_json::from_str(&std::fs::read_to_string(&gains).unwrap()).unwrap();
    assert!(
        !table.tasks.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    for g in table.tasks.values() {
        // Fresh adapters have W_up = 0: geometry cannot change the loss yet.
        assert_eq!(g.l_base, g.l_geo);
        assert_eq!(g.gain, 0.0);
    }

    let run = dir.path().join("run");
    let train = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "--init",
            ckpt.to_str().unwrap(),
            "--dataset",
            data.to_str().unwrap(),
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        strata(&args)
    };
    // The libero profile: openpi's delta actions on the first 6 dims.
    train(&["--gains", gains.to_str().unwrap(), "--profile", "libero"]);
    for f in [
        "metrics.jsonl",
        "loss.svg",
        "summary.json",
        "latest.json",
        "config.json",
        "split.json",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    // The split names every episode once; the held-out (dev) ones are the open-loop reference.
    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("split.json")).unwrap()).unwrap();
    let ids = |k: &str| -> Vec<u64> {
        split[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    let (train_eps, dev_eps) = (ids("train"), ids("dev"));
    assert!(!dev_eps.is_empty(), "{split}");
    let mut every: Vec<u64> = [train_eps, dev_eps.clone()].concat();
    every.sort();
    let n = strata_data::LeRobotDataset::open(&data)
        .unwrap()
        .num_episodes() as u64;
    assert_eq!(every, (0..n).collect::<Vec<_>>(), "{split}");
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let train_lines = lines
        .lines()
        .filter(|l| l.contains("\"kind\":\"train\""))
        .count();
    assert_eq!(train_lines, 12);
    // Weak labels reached the gate loss (the 'between' instruction is prior-positive).
    assert!(
        lines.contains("\"labelled\":1") || lines.contains("\"labelled\":2"),
        "{lines}"
    );

    let latest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("latest.json")).unwrap()).unwrap();
    let trained = run.join(latest["path"].as_str().unwrap());
    // The trained checkpoint loads as `strata serve` loads it (VGGT through the `vggt` link).
    let policy = strata_vla::policy::StrataPolicy::from_pretrained(
        &trained,
        &trained.join("vggt"),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(policy.config().layers, vec![2]);
    strata_models::processing::NormStatsFile::from_openpi_json(trained.join("norm_stats.json"))
        .unwrap();
    // It records the delta actions it was trained on, and serving follows the record even under
    // a profile that says otherwise.
    let record = strata_models::processing::ProcessingRecord::read(&trained)
        .unwrap()
        .unwrap();
    assert_eq!((record.delta_action_dims, record.max_token_len), (6, 48));
    let mut absolute = strata_serve::server::RobotProfile::libero();
    absolute.delta_action_dims = 0;
    let runner = strata_serve::server::Runner::from_checkpoint(&trained, None, absolute).unwrap();
    let served: Vec<i64> = runner
        .metadata()
        .get("delta_action_indices")
        .and_then(|v| v.as_array())
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(served, [0, 1, 2, 3, 4, 5]);
    // Open-loop action errors on the episodes the run held out.
    let ol = dir.path().join("open_loop.json");
    let (trained_s, data_s) = (trained.to_str().unwrap(), data.to_str().unwrap());
    let open_loop = [
        "eval",
        "open-loop",
        "--checkpoint",
        trained_s,
        "--dataset",
        data_s,
    ];
    let (run_s, ol_s) = (run.to_str().unwrap(), ol.to_str().unwrap());
    strata(
        &[
            &open_loop[..],
            &["--dev-of", run_s, "--stride", "10", "--out", ol_s],
        ]
        .concat(),
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ol).unwrap()).unwrap();
    let evaluated: Vec<u64> = r["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["episode"].as_u64().unwrap())
        .collect();
    assert_eq!(evaluated, dev_eps, "{r}");
    let not_a_run = dir.path().to_str().unwrap();
    let err = run::strata_fails(&[&open_loop[..], &["--dev-of", not_a_run]].concat());
    assert!(err.contains("split.json"), "{err}");

    // Resuming the finished run is a no-op that reports the same summary; a bad dataset path is
    // named.
    train(&["--resume"]);
    let bad = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args([
            "train",
            "--init",
            ckpt.to_str().unwrap(),
            "--dataset",
            "/nonexistent/ds",
            "--out",
            dir.path().join("run2").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("/nonexistent/ds"), "{err}");
}

/// `strata train --print-config --preset P` prints exactly the preset (the form `--config` reads),
/// and `--config` of that output with overrides prints the same plus the overrides.
#[test]
fn print_config_shows_each_preset_in_the_config_form() {
    let dir = tempfile::tempdir().unwrap();
    for name in strata_train::config::TrainConfig::PRESETS {
        let out = strata(&["train", "--print-config", "--preset", name]);
        let printed: strata_train::config::TrainConfig =
            serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(
            printed,
            strata_train::config::TrainConfig::preset(name).unwrap()
        );
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("\"router_dropout\": 0.1"), "{text}");
        let file = dir.path().join(format!("{name}.json"));
        std::fs::write(&file, &out.stdout).unwrap();
        let out = strata(&[
            "train",
            "--print-config",
            "--stage1-steps",
            "600",
            "--config",
            file.to_str().unwrap(),
        ]);
        let mut want = printed.clone();
        want.stage1.steps = 600;
        let again: strata_train::config::TrainConfig = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(again, want);
    }
}

/// The LIBERO preset's structure end to end, its step counts scaled down in the config it
/// prints: the suite mixture over a dataset that names only instructions (suites come from the
/// official task table), an episode-disjoint dev split, Stage I, g_k measured on the dev split
/// and recorded, Stage II, and the best dev checkpoint.
#[test]
fn the_libero_recipe_runs_stage_one_gains_and_stage_two() {
    let dir = tempfile::tempdir().unwrap();
    let (ckpt, data) = (tiny_checkpoint(dir.path()), dir.path().join("data"));
    write_dataset_of(
        &data,
        &[
            "pick up the black bowl on the stove and place it on the plate",
            "pick up the milk and place it in the basket",
            "put the bowl on the plate",
            "put both moka pots on the stove",
        ],
        8,
    );
    let out = strata(&["train", "--print-config", "--preset", "libero"]);
    let mut cfg: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(cfg["data"]["sampler"]["kind"], "suite_mixture");
    for (stage, steps) in [("stage1", 4), ("stage2", 4)] {
        cfg[stage]["steps"] = steps.into();
        cfg[stage]["warmup"] = 2.into();
    }
    for (k, v) in [
        ("batch_size", 2),
        ("n_force", 2),
        ("best_window", 8),
        ("eval_every", 2),
        ("save_every", 2),
        ("log_every", 1),
    ] {
        cfg[k] = v.into();
    }
    // Eight episodes: a dev episode per task (the preset's 2 % of 2,000 demonstrations).
    cfg["data"]["sampler"]["dev_fraction"] = 0.5.into();
    let cfg_path = dir.path().join("libero_small.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let run = dir.path().join("run");
    train_run(&ckpt, &data, &run, &cfg_path, &[]);
    assert!(run.join("best/model.safetensors").is_file(), "no best/");
    // The preset's checkpointed joint layers ran; its bf16 / f16 precision is CUDA's, so the
    // CPU run records the f32 it used.
    let ran: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(ran["gradient_checkpointing"], true);
    assert_eq!(cfg["precision"]["policy"], "bf16");
    for module in ["policy", "adapters", "geometry_expert"] {
        assert_eq!(ran["precision"][module], "f32", "{ran}");
    }
    let gains: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("gains.json")).unwrap()).unwrap();
    assert_eq!(gains["tasks"].as_object().unwrap().len(), 4, "{gains}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let g: Vec<_> = lines.iter().filter(|r| r["kind"] == "gains").collect();
    assert_eq!(g.len(), 1);
    assert_eq!(
        (g[0]["step"].as_u64(), g[0]["source"].as_str()),
        (Some(4), Some("stage_one"))
    );
    // The first Stage II update comes after it.
    let pos = |f: &dyn Fn(&serde_json::Value) -> bool| lines.iter().position(f).unwrap();
    assert!(pos(&|r| r["kind"] == "gains") < pos(&|r| r["kind"] == "train" && r["stage"] == "II"));
}

/// `strata train --no-geometry` on a `--pi0-only` checkpoint needs no VGGT, and what it writes
/// is served as plain π0.
#[test]
fn the_baseline_trains_from_a_pi0_only_checkpoint_and_serves_as_pi0() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("pi0");
    let data = dir.path().join("data");
    strata(&[
        "checkpoint",
        "init",
        "--preset",
        "tiny",
        "--pi0-only",
        ckpt.to_str().unwrap(),
    ]);
    assert!(!ckpt.join("vggt").exists());
    write_dataset(&data);
    let run = dir.path().join("run");
    let cfg_path = dir.path().join("tiny.json");
    let cfg = strata(&["train", "--print-config", "--preset", "tiny"]).stdout;
    std::fs::write(&cfg_path, cfg).unwrap();
    train_run(&ckpt, &data, &run, &cfg_path, &["--no-geometry"]);
    let latest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("latest.json")).unwrap()).unwrap();
    let trained = run.join(latest["path"].as_str().unwrap());
    assert!(!trained.join("strata_config.json").exists());
    // The record `strata serve` and `strata eval libero` read: the 64×64 training frames.
    let record = strata_models::processing::ProcessingRecord::read(&trained)
        .unwrap()
        .unwrap();
    assert_eq!(record.camera_resolution, Some([64, 64]));
    assert!(record.state_clip);
    // Served: plain π0 (the policy loads and the metadata says so).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--port", &port.to_string(), "--checkpoint"])
        .arg(&trained)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let mut ws = loop {
        if let Ok(s) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            break s;
        }
        assert!(child.try_wait().unwrap().is_none(), "strata serve exited");
        assert!(
            std::time::Instant::now() < deadline,
            "strata serve did not start"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    use std::io::{Read, Write};
    write!(
        ws,
        "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    ws.read_to_string(&mut reply).unwrap();
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    child.kill().unwrap();
    child.wait().unwrap();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(!err.contains("vggt"), "{err}");
}

/// `strata train` on an OpenVLA-OFT folder (`strata checkpoint init --base oft`): the paper's
/// two stages with OFT's L1 objective on a LIBERO-like LeRobot dataset, an extension by
/// `--resume`, and checkpoints that `strata serve` opens as StrataVLA-on-OFT; with
/// `--no-geometry` on a `--base-only` folder, plain OFT checkpoints.
#[test]
fn oft_folders_train_resume_and_serve() {
    use strata_serve::msgpack::{NdArray, Value};
    use strata_serve::server::{CheckpointOptions, EpisodeKey, RobotProfile, Runner};
    let dir = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (oft, plain, data) = (
        dir.path().join("oft"),
        dir.path().join("oft_plain"),
        dir.path().join("data"),
    );
    strata(&["checkpoint", "init", "--base", "oft", &s(&oft)]);
    strata(&[
        "checkpoint",
        "init",
        "--base",
        "oft",
        "--base-only",
        &s(&plain),
    ]);
    write_dataset(&data);
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };

    // The OFT rows of the presets.
    let out = strata(&[
        "train",
        "--print-config",
        "--base",
        "oft",
        "--preset",
        "libero",
    ]);
    let printed: strata_train::config::TrainConfig = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        printed,
        strata_train::config::TrainConfig::oft_preset("libero").unwrap()
    );
    assert_eq!(printed.stage2.lr.backbone, 1.0e-5);
    let err = run::strata_fails(&[
        "train",
        "--print-config",
        "--base",
        "oft",
        "--preset",
        "simplerenv",
    ]);
    assert!(err.contains("only for LIBERO"), "{err}");
    let err = run::strata_fails(&[
        "train",
        "--base",
        "pi0",
        "--init",
        &s(&oft),
        "--dataset",
        &s(&data),
        "--out",
        &s(&dir.path().join("x")),
    ]);
    assert!(err.contains("OpenVLA-OFT checkpoint"), "{err}");

    // g_k on OFT's L1 (`strata gain`): fresh adapters (W_up = 0) cannot change the loss yet.
    let mut cfg: serde_json::Value =
        serde_json::to_value(strata_train::config::TrainConfig::oft_preset("tiny").unwrap())
            .unwrap();
    cfg["data"]["sampler"] =
        serde_json::json!({"kind": "instruction_temperature", "dev_fraction": 0.34});
    let cfg_path = dir.path().join("oft_train.json");
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let gains = dir.path().join("gains.json");
    strata(&[
        "gain",
        "--checkpoint",
        &s(&oft),
        "--dataset",
        &s(&data),
        "--config",
        &s(&cfg_path),
        "--out",
        &s(&gains),
    ]);
    let table: strata_train::labels::GainTable =
        serde_json::from_str(&std::fs::read_to_string(&gains).unwrap()).unwrap();
    assert!(!table.tasks.is_empty());
    for g in table.tasks.values() {
        assert_eq!((g.l_base, g.gain), (g.l_geo, 0.0), "{g:?}");
    }
    // `--preset small` is OFT's.
    let err = run::strata_fails(&[
        "checkpoint",
        "init",
        "--preset",
        "small",
        &s(&dir.path().join("p")),
    ]);
    assert!(err.contains("OpenVLA-OFT's"), "{err}");

    let run = dir.path().join("run");
    let train = |stage2: &str, extra: &[&str]| {
        let mut args = vec![
            "train".to_string(),
            "--init".into(),
            s(&oft),
            "--dataset".into(),
            s(&data),
            "--out".into(),
            s(&run),
            "--preset".into(),
            "tiny".into(),
            "--stage1-steps".into(),
            "3".into(),
            "--stage2-steps".into(),
            stage2.into(),
        ];
        args.extend(extra.iter().map(|v| v.to_string()));
        strata(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    train("3", &[]);
    assert_eq!(read(&run.join("config.json"))["preset"], "tiny_oft");
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let train_lines: Vec<&str> = lines
        .lines()
        .filter(|l| l.contains("\"kind\":\"train\""))
        .collect();
    assert_eq!(train_lines.len(), 6, "{lines}");
    assert!(train_lines.iter().all(|l| l.contains("\"l1\":")), "{lines}");
    assert!(lines.contains("\"stage\":\"I\"") && lines.contains("\"stage\":\"II\""));
    // Extended by --resume: 3 more Stage II updates.
    let out = train("6", &["--resume"]);
    let summary: serde_json::Value = serde_json::from_slice(
        &out.stdout[..out
            .stdout
            .iter()
            .rposition(|&b| b == b'}')
            .map(|i| i + 1)
            .unwrap()],
    )
    .unwrap();
    assert_eq!(summary["steps"], 9, "{summary}");
    assert_eq!(summary["objective"], "l1", "{summary}");

    let latest = read(&run.join("latest.json"));
    let ckpt = run.join(latest["path"].as_str().unwrap());
    let sc = read(&ckpt.join("strata_config.json"));
    assert_eq!(sc["layers"], serde_json::json!([1]), "{sc}");
    assert!(ckpt.join("vggt").exists(), "the VGGT link");
    let stats = read(&ckpt.join("dataset_statistics.json"));
    assert!(
        stats.get("data").is_some(),
        "keyed by the dataset's name: {stats}"
    );
    let obs = Value::Map(vec![
        (
            "observation/image".into(),
            Value::NdArray(NdArray::from_u8(&[64, 64, 3], &vec![90; 64 * 64 * 3]).unwrap()),
        ),
        (
            "observation/wrist_image".into(),
            Value::NdArray(NdArray::from_u8(&[64, 64, 3], &vec![160; 64 * 64 * 3]).unwrap()),
        ),
        (
            "observation/state".into(),
            Value::NdArray(NdArray::from_f32(&[8], &[0.1; 8]).unwrap()),
        ),
        ("prompt".into(), Value::String("pick up the bowl".into())),
    ]);
    let serve = |ckpt: &Path| -> (String, Vec<f32>) {
        let mut r = Runner::open(ckpt, RobotProfile::libero(), &CheckpointOptions::default())
            .unwrap_or_else(|e| panic!("{}: {e:#}", ckpt.display()));
        let policy = r
            .metadata()
            .get("policy")
            .and_then(Value::as_str)
            .unwrap()
            .to_string();
        let mut episode = r.new_episode(EpisodeKey::Unnamed(0));
        let reply = r.infer(&mut episode, &obs).unwrap();
        let actions = reply
            .get("actions")
            .and_then(Value::as_ndarray)
            .unwrap()
            .to_f32_vec();
        (policy, actions)
    };
    let (policy, actions) = serve(&ckpt);
    assert_eq!(policy, "strata-oft");
    assert_eq!(actions.len(), 8 * 7);
    assert!(actions.iter().all(|a| a.is_finite()));

    // The baseline: geometry disabled on a base-only folder, plain OFT checkpoints.
    let base_run = dir.path().join("base_run");
    strata(&[
        "train",
        "--init",
        &s(&plain),
        "--dataset",
        &s(&data),
        "--out",
        &s(&base_run),
        "--preset",
        "tiny",
        "--no-geometry",
    ]);
    let latest = read(&base_run.join("latest.json"));
    let ckpt = base_run.join(latest["path"].as_str().unwrap());
    assert!(!ckpt.join("strata_config.json").exists());
    assert!(!ckpt.join("vggt").exists());
    let (policy, actions) = serve(&ckpt);
    assert_eq!(policy, "openvla-oft");
    assert_eq!(actions.len(), 8 * 7);

    // StrataVLA from the trained baseline: the tiny Llama has none of the paper's layers, so
    // the fresh adapters' layers are named; a folder with adapters keeps its own.
    let args = |init: &Path, out: &str, layers: &str| {
        vec![
            "train".to_string(),
            "--init".into(),
            s(init),
            "--dataset".into(),
            s(&data),
            "--out".into(),
            s(&dir.path().join(out)),
            "--preset".into(),
            "tiny".into(),
            "--stage1-steps".into(),
            "2".into(),
            "--stage2-steps".into(),
            "2".into(),
            "--geometry-expert".into(),
            "vggt".into(),
            "--vggt".into(),
            s(&oft.join("vggt")),
            "--adapter-layers".into(),
            layers.into(),
        ]
    };
    let a = args(&ckpt, "branch", "0");
    let err = run::strata_fails(&a.iter().map(String::as_str).collect::<Vec<_>>()[..17]);
    assert!(err.contains("none of the paper's adapter layers"), "{err}");
    strata(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let latest = read(&dir.path().join("branch/latest.json"));
    let branch = dir
        .path()
        .join("branch")
        .join(latest["path"].as_str().unwrap());
    assert_eq!(
        read(&branch.join("strata_config.json"))["layers"],
        serde_json::json!([0])
    );
    let a = args(&oft, "fixed", "0");
    let err = run::strata_fails(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("fixes [1]"), "{err}");
}
