//! LIBERO in the loop: `strata eval libero` against `strata serve` on a tiny checkpoint, the
//! recorded frames through `strata eval cache-stats`, and one scripted demonstration written
//! as a LeRobot v3.0 dataset and read back with `strata_data::lerobot`.
//!
//! The Python comes from `$STRATA_LIBERO_PYTHON` (`.ci/run` makes that venv) or, when unset, from
//! `target/libero-venv`, which this test makes with `tools/libero/make_venv.sh` if it is missing
//! (PyPI needed, ~2 GB). Rendering needs `apt-get install -y libosmesa6`, the dataset writer the
//! ffmpeg CLI.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde_json::Value;

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

fn python() -> PathBuf {
    static PY: OnceLock<PathBuf> = OnceLock::new();
    PY.get_or_init(|| {
        if let Some(p) = std::env::var_os("STRATA_LIBERO_PYTHON") {
            return PathBuf::from(p);
        }
        let venv = Path::new(REPO).join("target/libero-venv");
        let st = Command::new("bash")
            .arg(Path::new(REPO).join("tools/libero/make_venv.sh"))
            .arg(&venv)
            .status()
            .expect("bash is needed to make the LIBERO venv");
        assert!(
            st.success(),
            "could not make the LIBERO venv: run `tools/libero/make_venv.sh target/libero-venv` \
             (needs PyPI and CPython 3.10/3.11) and `apt-get install -y libosmesa6 ffmpeg`, or set \
             STRATA_LIBERO_PYTHON to a Python that has tools/libero/requirements.txt"
        );
        venv.join("bin/python")
    })
    .clone()
}

#[path = "support/run.rs"]
mod run;
use run::strata;

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `strata eval cache-stats --frames FRAMES EXTRA... --out OUT`.
fn cache_stats(frames: &Path, extra: &[&str], out: &Path) -> std::process::Output {
    let (frames, out) = (frames.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec!["eval", "cache-stats", "--frames", frames];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--out", out]);
    strata(&args)
}

#[test]
fn eval_libero_smoke_and_cache_stats() {
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny");
    let (rec, res, stats) = (
        dir.path().join("rec"),
        dir.path().join("results.json"),
        dir.path().join("cache.json"),
    );
    let s = |p: &Path| p.to_str().unwrap().to_string();
    strata(&["checkpoint", "init", "--preset", "tiny", &s(&ckpt)]);
    // One trial of task 0 at 128 px, with `extra` flags.
    let eval = |max_steps: &str, extra: &[&str]| {
        let (ckpt, py) = (s(&ckpt), s(&py));
        let mut args = vec![
            "eval",
            "libero",
            "--checkpoint",
            &ckpt,
            "--suite",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--max-steps",
            max_steps,
            "--python",
            &py,
        ];
        args.extend_from_slice(extra);
        strata(&args)
    };
    let out = eval(
        "20",
        &[
            "--render-size",
            "128",
            "--record",
            &s(&rec),
            "--out",
            &s(&res),
        ],
    );
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table.contains("| suite | tasks | trials | success rate % | mean steps | policy ms/step | sim ms/step |"),
        "{table}"
    );
    assert!(table.contains("| libero_spatial | 1 | 1 |"), "{table}");

    let r = read_json(&res);
    assert_eq!(r["protocol"], "openpi");
    assert_eq!(r["settings"]["render_size"], 128);
    assert_eq!(r["settings"]["resize"], 224);
    assert_eq!(r["settings"]["max_steps"], 20);
    assert_eq!(r["settings"]["geometry_cache"], true);
    assert_eq!(r["settings"]["noise_seed"], 0);
    let eps = r["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 1);
    let ep = &eps[0];
    for key in [
        "task_id",
        "task",
        "trial",
        "success",
        "steps",
        "env_steps",
        "queries",
        "policy_ms",
        "sim_ms",
        "policy_ms_per_step",
        "sim_ms_per_step",
        "routes",
        "cache",
    ] {
        assert!(ep.get(key).is_some(), "episode record without {key}: {ep}");
    }
    assert!(ep["error"].is_null(), "{ep}");
    // How far the pick-and-place got (tools/libero/progress.py): a milestone and its distances.
    let progress = &ep["progress"];
    let furthest = progress["furthest"].as_str().unwrap();
    assert!(
        ["none", "reached", "held", "over_plate", "placed"].contains(&furthest),
        "{progress}"
    );
    assert!(
        progress["min_eef_to_bowl_m"].as_f64().unwrap() > 0.0,
        "{progress}"
    );
    assert_eq!(
        ep["init_state"], 0,
        "openpi's protocol: trial 0 from init state 0"
    );
    let steps = ep["steps"].as_u64().unwrap();
    let success = ep["success"].as_bool().unwrap();
    assert!(steps <= 20 && (success || steps == 20), "{ep}");
    // 10 settle steps, then one query per 5 actions.
    assert_eq!(ep["env_steps"].as_u64().unwrap(), 10 + steps);
    let queries = ep["queries"].as_u64().unwrap();
    assert_eq!(queries, steps.div_ceil(5));
    assert!(ep["policy_ms_per_step"].as_f64().unwrap() > 0.0);
    assert!(ep["sim_ms_per_step"].as_f64().unwrap() > 0.0);
    let routed: u64 = ep["routes"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(routed, queries, "every reply carries StrataVLA telemetry");
    assert_eq!(ep["cache"]["steps"].as_u64().unwrap(), queries);
    let task = &r["tasks"][0];
    assert_eq!(task["trials"], 1);
    let suite = &r["suite_summary"];
    assert_eq!(suite["tasks"], 1);
    assert_eq!(suite["trials"], 1);
    assert_eq!(suite["queries"].as_u64().unwrap(), queries);
    assert!(suite["policy_ms_per_step"].as_f64().unwrap() > 0.0);

    // The recorded observations: one PNG per camera and query, 224x224 after resize-with-pad.
    let ep_dir = rec.join("libero_spatial/task00_trial000");
    let meta = read_json(&ep_dir.join("episode.json"));
    assert_eq!(meta["steps"].as_array().unwrap().len() as u64, queries);
    let frame = image::open(ep_dir.join("0000_image.png")).unwrap();
    assert_eq!((frame.width(), frame.height()), (224, 224));

    // Replayed through the checkpoint's StrataVLA step, the cache sees the same sequence the
    // server saw during the episode.
    let out = cache_stats(&rec, &["--checkpoint", &s(&ckpt)], &stats);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("| episode | steps | hits | writes | skips | peak entries |"),
        "{text}"
    );
    let cs = read_json(&stats);
    let all = &cs["overall"]["stats"];
    assert_eq!(all["steps"].as_u64().unwrap(), queries);
    assert_eq!(
        all["hits"].as_u64().unwrap()
            + all["writes"].as_u64().unwrap()
            + all["router_skips"].as_u64().unwrap(),
        queries
    );
    assert_eq!(all["hits"], ep["cache"]["hits"], "{cs}\n{ep}");
    assert_eq!(all["writes"], ep["cache"]["writes"], "{cs}\n{ep}");
    // Without a checkpoint: dHash keys and the LRU only.
    let out = strata(&["eval", "cache-stats", "--frames", &s(&rec)]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("dHash keys + LRU cache only"));
    // Key options: the fixed camera alone, a radius of all 64 bits (every later step is a
    // hit), VGGT memories and each hit's reuse error against a fresh memory.
    let near = dir.path().join("near.json");
    let vggt = s(&ckpt.join("vggt"));
    let key = ["--views", "image", "--hamming-radius", "64"];
    cache_stats(&rec, &[&key[..], &["--expert", &vggt]].concat(), &near);
    let cs = read_json(&near);
    let all = &cs["overall"];
    assert_eq!(all["stats"]["hits"].as_u64().unwrap(), queries - 1, "{cs}");
    assert_eq!(all["stats"]["writes"], 1, "{cs}");
    assert_eq!(
        all["reuse_relative_error"]["hits"].as_u64().unwrap(),
        queries - 1
    );
    let err = all["reuse_relative_error"]["mean"].as_f64().unwrap();
    assert!(err.is_finite() && err > 0.0, "{cs}");
    assert_eq!(cs["hamming_radius"], 64);
    // The depth expert needs the depth, which this recording does not have.
    let err = run::strata_fails(&[
        "eval",
        "cache-stats",
        "--frames",
        &s(&rec),
        "--depth-expert",
    ]);
    assert!(err.contains("recorded without depth"), "{err}");

    // `--no-cache` (the paper's SR−C): geometry on every active step, recorded as such, as is
    // the noise seed passed on to the server. The
    // checkpoint now records the 96 px frames it was (say) trained on, so without
    // `--render-size` the simulator renders at 96.
    std::fs::write(
        ckpt.join("strata_processing.json"),
        r#"{"delta_action_dims": 0, "max_token_len": 48, "camera_resolution": [96, 96]}"#,
    )
    .unwrap();
    let no_cache = dir.path().join("no_cache.json");
    eval(
        "10",
        &["--no-cache", "--noise-seed", "3", "--out", &s(&no_cache)],
    );
    let r = read_json(&no_cache);
    assert_eq!(r["settings"]["geometry_cache"], false, "{r}");
    assert_eq!(r["settings"]["noise_seed"], 3, "{r}");
    assert_eq!(r["settings"]["render_size"], 96, "{r}");
    let ep = &r["episodes"][0];
    assert_eq!(ep["cache"]["hits"], 0, "{ep}");
    assert_eq!(ep["cache"]["writes"], 0, "{ep}");
    assert!(ep["routes"].get("hit").is_none_or(|h| h == 0), "{ep}");
}

/// Runs a self-check of a tool in tools/libero (`python ARGS...` there) and asserts it passed,
/// printing `ok`.
fn tool_self_check(args: &[&str], ok: &str) {
    let out = Command::new(python())
        .args(args)
        .current_dir(Path::new(REPO).join("tools/libero"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains(ok),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The milestones `eval_libero.py` reports follow the scripted oracle's phases when it is stopped
/// after 20, 45, 60, 80 and 220 steps: none, reached, held, over_plate, placed.
#[test]
fn progress_milestones_follow_the_oracle() {
    tool_self_check(&["progress.py"], "ok: the milestones follow");
}

/// The comparison statistics of `spatial_report.py` (Newcombe's interval, Fisher's and McNemar's
/// exact tests) against published values, and its pairing of episodes by task and init state.
#[test]
fn spatial_report_statistics_match_published_values() {
    tool_self_check(
        &["spatial_report.py", "--self-check"],
        "ok: Newcombe, Fisher and McNemar",
    );
}

/// One oracle demonstration of task 0 at 128 px with depth, recorded once for the tests that
/// read it: (dataset, report).
fn depth_demo() -> &'static (PathBuf, PathBuf) {
    static DEMO: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    DEMO.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        let (ds, report) = (dir.join("ds"), dir.join("report.json"));
        record_depth_demo(&ds, &report);
        (ds, report)
    })
}

fn record_depth_demo(ds: &Path, report: &Path) {
    let py = python();
    let out = Command::new(&py)
        .arg(Path::new(REPO).join("tools/libero/lerobot_dataset.py"))
        .args([
            "--tasks",
            "0",
            "--episodes-per-task",
            "1",
            "--max-attempts",
            "2",
            "--depth",
        ])
        .args(["--render-size", "128", "--out"])
        .arg(ds)
        .arg("--report")
        .arg(report)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lerobot_dataset.py failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn oracle_demo_round_trips_through_the_lerobot_reader() {
    use strata_data::lerobot::LeRobotDataset;

    let (ds, report) = depth_demo();
    let rep = read_json(report);
    let episode = &rep["episodes"][0];
    let len = episode["length"].as_u64().unwrap() as usize;
    assert!(len > 20, "{rep}");
    // Demonstrations take the init states from the last one (of 50) backwards; evaluation
    // from the first on: held apart.
    assert_eq!(rep["init_states"], "from_end");
    let first = rep["tasks"][0]["attempt_log"][0]["init_state"]
        .as_u64()
        .unwrap();
    assert_eq!(first, 49, "{rep}");
    let kept = episode["init_state"].as_u64().unwrap();
    assert!(kept >= 48, "{rep}");

    let data = LeRobotDataset::open(ds).unwrap();
    assert_eq!(data.version(), "v3.0");
    assert_eq!(data.num_episodes(), 1);
    assert_eq!(data.num_frames(), len);
    assert_eq!(data.state_dim(), 8);
    assert_eq!(data.action_dim(), 7);
    // The depth maps (16-bit PNG millimetres, privileged) are features but not camera views.
    assert_eq!(
        data.camera_keys(),
        ["observation.images.image", "observation.images.wrist_image"]
    );
    let info = read_json(&ds.join("meta/info.json"));
    for key in ["observation.depth.image", "observation.depth.wrist_image"] {
        let f = &info["features"][key];
        assert_eq!(f["dtype"], "image", "{f}");
        assert_eq!(f["shape"], serde_json::json!([128, 128, 1]), "{f}");
        assert_eq!(f["info"]["depth.unit"], "mm", "{f}");
        let k = f["info"]["depth.intrinsics"].as_array().unwrap();
        assert_eq!(k[0][2], 64.0, "{f}");
    }
    let fx = info["features"]["observation.depth.image"]["info"]["depth.intrinsics"][0][0]
        .as_f64()
        .unwrap();
    assert!((fx - 154.51).abs() < 0.01, "agentview fx {fx} at 128 px");
    let stats = read_json(&ds.join("meta/stats.json"));
    let mean = stats["observation.depth.image"]["mean"][0][0][0]
        .as_f64()
        .unwrap();
    assert!((0.6..3.1).contains(&mean), "mean agentview depth {mean} m");
    // strata reads them back as metres, with the intrinsics.
    assert_eq!(
        data.depth_keys(),
        ["observation.depth.image", "observation.depth.wrist_image"]
    );
    let k = data
        .depth_intrinsics("observation.depth.image")
        .unwrap()
        .unwrap();
    assert!((k[0][0] - 154.51).abs() < 0.01 && k[1][2] == 64.0, "{k:?}");
    let depths = data.episode_depths(0, "observation.depth.image").unwrap();
    assert_eq!(depths.len(), len);
    assert_eq!((depths[0].height, depths[0].width), (128, 128));
    // One frame read alone (the trainer's path) is that frame of the episode read whole.
    for t in [0, len / 2, len - 1] {
        let one = data.depth(0, "observation.depth.image", t).unwrap();
        assert_eq!(one.metres, depths[t].metres, "frame {t}");
    }
    let err = data
        .depth(0, "observation.depth.image", len)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("not frame {len}")), "{err}");
    let (lo, hi) = depths[0]
        .metres
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &z| (lo.min(z), hi.max(z)));
    assert!(lo > 0.5 && hi < 3.2, "agentview depth {lo}..{hi} m");
    let wrist = data
        .episode_depths(0, "observation.depth.wrist_image")
        .unwrap();
    assert!(wrist[0].metres.iter().all(|&z| z > 0.0 && z < 3.2));
    let err = data
        .episode_depths(0, "observation.images.image")
        .unwrap_err()
        .to_string();
    assert!(err.contains("is not a depth feature"), "{err}");
    let meta = &data.episodes()[0];
    assert_eq!(meta.length, len);
    assert_eq!(meta.tasks, [episode["task"].as_str().unwrap()]);
    assert_eq!(
        data.task(0, len - 1).unwrap(),
        episode["task"].as_str().unwrap()
    );
    let as_f32 = |v: &Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    assert_eq!(data.state(0, 0).unwrap(), as_f32(&episode["first_state"]));
    assert_eq!(data.action(0, 0).unwrap(), as_f32(&episode["first_action"]));
    assert_eq!(
        data.action(0, len - 1).unwrap(),
        as_f32(&episode["last_action"])
    );
    assert!(data.state(0, len).is_err());

    let first = data.images(0, 0).unwrap();
    assert_eq!(first.len(), 2);
    for img in &first {
        assert_eq!(
            (img.height, img.width, img.data.len()),
            (128, 128, 128 * 128 * 3)
        );
        let mean = img.data.iter().map(|&v| v as f64).sum::<f64>() / img.data.len() as f64;
        assert!(mean > 10.0, "a decoded frame is black (mean {mean})");
    }
    for key in data.camera_keys().to_vec() {
        let frames = data.episode_images(0, &key).unwrap();
        assert_eq!(frames.len(), len, "{key}");
        // The scene moves: the first and the last frame differ.
        assert_ne!(frames[0].data, frames[len - 1].data, "{key}");
    }
}

/// `lerobot_dataset.py --parts-only` as `tools/libero/spatial.sh` runs it: two recorders on
/// disjoint tasks fill one `--parts` folder side by side and write no dataset; the run over both
/// tasks then writes the dataset from the parts without recording anything again.
#[test]
fn side_by_side_recorders_share_one_parts_folder() {
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let parts = dir.path().join("parts");
    let script = Path::new(REPO).join("tools/libero/lerobot_dataset.py");
    let recorder = |extra: &[&str]| {
        let mut c = Command::new(&py);
        c.arg(&script)
            .args(["--episodes-per-task", "1", "--max-attempts", "1"])
            .args(["--render-size", "128", "--parts"])
            .arg(&parts)
            .args(extra);
        c
    };
    let out = Command::new(&py)
        .arg(&script)
        .args(["--parts-only", "--tasks", "0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--parts-only needs --parts"),
        "{err}"
    );

    let spawned: Vec<_> = ["0", "1"]
        .iter()
        .map(|t| {
            recorder(&["--parts-only", "--tasks", t])
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for child in spawned {
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "recorder failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let attempts = || -> Vec<Value> {
        std::fs::read_to_string(parts.join("attempts.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let recorded = attempts();
    let mut tasks: Vec<u64> = recorded
        .iter()
        .map(|a| a["task_id"].as_u64().unwrap())
        .collect();
    tasks.sort();
    assert_eq!(tasks, [0, 1], "{recorded:?}");
    // The first attempt of a task runs without action noise; LIBERO-Spatial's oracle succeeds
    // there on both tasks.
    assert!(
        recorded.iter().all(|a| a["success"] == true),
        "{recorded:?}"
    );
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["parts"], "--parts-only wrote more than its parts");

    let (ds, report) = (dir.path().join("ds"), dir.path().join("report.json"));
    let out = recorder(&["--tasks", "0,1", "--out"])
        .arg(&ds)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "writing from the parts failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(attempts(), recorded, "the writer recorded again");
    let rep = read_json(&report);
    let lengths: Vec<u64> = rep["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["length"].as_u64().unwrap())
        .collect();
    let steps: Vec<u64> = [0, 1]
        .iter()
        .map(|t| {
            let a = recorded.iter().find(|a| a["task_id"] == *t).unwrap();
            a["steps"].as_u64().unwrap()
        })
        .collect();
    assert_eq!(lengths, steps, "{rep}");
    let data = strata_data::lerobot::LeRobotDataset::open(&ds).unwrap();
    assert_eq!(data.num_episodes(), 2);
    assert_eq!(data.num_frames() as u64, steps.iter().sum::<u64>());
}

/// The privileged depth expert end to end: trained on the recorded depth
/// (`--geometry-expert depth`), named in the checkpoint, served, and fed depth by the LIBERO
/// client rendering it.
#[test]
fn a_depth_expert_strata_trains_on_recorded_depth_and_acts_in_libero() {
    let (ds, _) = depth_demo();
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (init, run, cfg) = (
        dir.path().join("pi0"),
        dir.path().join("run"),
        dir.path().join("config.json"),
    );
    strata(&[
        "checkpoint",
        "init",
        "--preset",
        "tiny",
        "--pi0-only",
        &s(&init),
    ]);
    let out = strata(&[
        "train",
        "--print-config",
        "--preset",
        "tiny",
        "--stage1-steps",
        "2",
        "--stage2-steps",
        "2",
        "--batch-size",
        "2",
    ]);
    let mut c: Value = serde_json::from_slice(&out.stdout).unwrap();
    for stage in ["stage1", "stage2"] {
        c[stage]["warmup"] = 1.into();
    }
    std::fs::write(&cfg, c.to_string()).unwrap();
    let args = |extra: &[&str]| {
        let mut a: Vec<String> = [
            "train",
            "--init",
            &s(&init),
            "--dataset",
            &s(ds),
            "--out",
            &s(&run),
            "--config",
            &s(&cfg),
        ]
        .iter()
        .map(|v| v.to_string())
        .collect();
        a.extend(extra.iter().map(|v| v.to_string()));
        a
    };
    // Without a VGGT folder the default expert (VGGT) is refused; the depth expert needs none.
    let a = args(&[]);
    let err = run::strata_fails(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("vggt"), "{err}");
    let a = args(&["--geometry-expert", "depth"]);
    strata(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let latest = read_json(&run.join("latest.json"));
    let ckpt = run.join(latest["path"].as_str().unwrap());
    let sc = read_json(&ckpt.join("strata_config.json"));
    assert_eq!(sc["geometry_expert"]["kind"], "depth", "{sc}");
    assert_eq!(
        sc["geometry_expert"]["dim"], sc["adapter"]["geometry_dim"],
        "{sc}"
    );
    assert!(
        !ckpt.join("vggt").exists(),
        "a depth-expert checkpoint links no VGGT"
    );
    // The router always on, so that every query runs the expert on the client's depth.
    let mut sc = sc;
    sc["router"]["tau_route"] = 0.0.into();
    std::fs::write(ckpt.join("strata_config.json"), sc.to_string()).unwrap();
    let (res, rec) = (dir.path().join("results.json"), dir.path().join("rec"));
    strata(&[
        "eval",
        "libero",
        "--checkpoint",
        &s(&ckpt),
        "--suite",
        "libero_spatial",
        "--tasks",
        "0",
        "--trials",
        "1",
        "--max-steps",
        "10",
        "--render-size",
        "128",
        "--python",
        &s(&py),
        "--record",
        &s(&rec),
        "--out",
        &s(&res),
    ]);
    let r = read_json(&res);
    let ep = &r["episodes"][0];
    assert!(ep["error"].is_null(), "{ep}");
    let queries = ep["queries"].as_u64().unwrap();
    assert_eq!(queries, 2, "{ep}");
    // Exact keys over both cameras: the wrist view moves, so each query is a miss.
    assert!(ep["routes"]["miss"].as_u64().unwrap() >= 1, "{ep}");

    // The recording keeps the depth sent with each query (16-bit millimetres, as the dataset
    // stores it) and its intrinsics; replayed through the checkpoint's step it meets the same
    // cache as the server did, and the depth expert alone gives the reuse error of a key option.
    let ep_dir = rec.join("libero_spatial/task00_trial000");
    let meta = read_json(&ep_dir.join("episode.json"));
    let fx = meta["depth_intrinsics"]["image"][0][0].as_f64().unwrap();
    assert!((fx - 154.51).abs() < 0.01, "{meta}");
    let depth = image::open(ep_dir.join("0000_wrist_image_depth.png")).unwrap();
    assert_eq!(depth.color(), image::ColorType::L16);
    assert_eq!((depth.width(), depth.height()), (128, 128));
    let stats = dir.path().join("cache.json");
    cache_stats(&rec, &["--checkpoint", &s(&ckpt)], &stats);
    let cs = read_json(&stats);
    assert_eq!(cs["overall"]["stats"]["steps"], queries, "{cs}");
    assert_eq!(
        cs["overall"]["stats"]["writes"], ep["cache"]["writes"],
        "{cs}\n{ep}"
    );
    assert_eq!(
        cs["overall"]["stats"]["hits"], ep["cache"]["hits"],
        "{cs}\n{ep}"
    );
    let near = dir.path().join("near.json");
    let key = ["--views", "image", "--hamming-radius", "64"];
    let out = cache_stats(&rec, &[&key[..], &["--depth-expert"]].concat(), &near);
    assert!(String::from_utf8_lossy(&out.stdout).contains("depth-expert memories"));
    let cs = read_json(&near);
    assert_eq!(cs["overall"]["stats"]["hits"], queries - 1, "{cs}");
    let err = cs["overall"]["reuse_relative_error"]["mean"]
        .as_f64()
        .unwrap();
    assert!(err.is_finite() && err >= 0.0, "{cs}");

    // Open loop against the recorded demonstration, through the same serving path: the
    // recorded depth goes with every query (the router is always on, so a query without it
    // would be refused).
    let ol = dir.path().join("open_loop.json");
    let out = strata(&[
        "eval",
        "open-loop",
        "--checkpoint",
        &s(&ckpt),
        "--dataset",
        &s(ds),
        "--stride",
        "20",
        "--out",
        &s(&ol),
    ]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("| episode | queries | delta_x |"), "{table}");
    let r = read_json(&ol);
    let len = strata_data::lerobot::LeRobotDataset::open(ds)
        .unwrap()
        .num_frames();
    assert_eq!(
        r["overall"]["queries"].as_u64().unwrap() as usize,
        len.div_ceil(20),
        "{r}"
    );
    for key in ["chunk_mae", "first_action_mae"] {
        let v = r["overall"][key].as_array().unwrap();
        assert_eq!(v.len(), 7, "{r}");
        assert!(
            v.iter()
                .all(|x| x.as_f64().unwrap().is_finite() && x.as_f64().unwrap() >= 0.0),
            "{r}"
        );
    }
}

/// OpenVLA-OFT in the loop (issue 18): tiny OFT folders — plain and StrataVLA — trained by
/// `strata train` on a recorded LIBERO demonstration (the StrataVLA one through both stages with
/// the depth expert on the recorded depth), their L1 falling, then served by `strata serve` and
/// driven by the same openpi LIBERO client for a few steps.
#[test]
fn trained_oft_checkpoints_act_in_libero() {
    let (ds, _) = depth_demo();
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    for base_only in [true, false] {
        let init_dir = dir.path().join(format!("init-{base_only}"));
        let mut init = vec!["checkpoint", "init", "--base", "oft"];
        if base_only {
            init.push("--base-only");
        }
        let c = s(&init_dir);
        init.push(&c);
        strata(&init);
        let run = dir.path().join(format!("run-{base_only}"));
        let mut train = vec![
            "train".to_string(),
            "--init".into(),
            c.clone(),
            "--dataset".into(),
            s(ds),
            "--out".into(),
            s(&run),
            "--preset".into(),
            "tiny".into(),
            "--stage1-steps".into(),
            if base_only { "0" } else { "3" }.into(),
            "--stage2-steps".into(),
            "12".into(),
            "--batch-size".into(),
            "4".into(),
        ];
        train.extend(
            if base_only {
                &["--no-geometry"][..]
            } else {
                &["--geometry-expert", "depth"][..]
            }
            .iter()
            .map(|v| v.to_string()),
        );
        strata(&train.iter().map(String::as_str).collect::<Vec<_>>());
        let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        let l1: Vec<f64> = text
            .lines()
            .map(|l| serde_json::from_str::<Value>(l).unwrap())
            .filter(|r| r["kind"] == "train" && r["stage"] == "II")
            .map(|r| r["l1"].as_f64().unwrap())
            .collect();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(
            mean(&l1[l1.len() - 3..]) < mean(&l1[..3]),
            "Stage II L1 should fall: {l1:?}"
        );
        let latest = read_json(&run.join("latest.json"));
        let ckpt = run.join(latest["path"].as_str().unwrap());
        if !base_only {
            let sc = read_json(&ckpt.join("strata_config.json"));
            assert_eq!(sc["geometry_expert"]["kind"], "depth", "{sc}");
            // The router always on, so that every query runs the expert on the client's depth.
            let mut sc = sc;
            sc["router"]["tau_route"] = 0.0.into();
            std::fs::write(ckpt.join("strata_config.json"), sc.to_string()).unwrap();
        }
        let c = s(&ckpt);
        let res = dir.path().join(format!("oft-{base_only}.json"));
        let (r, p) = (s(&res), s(&py));
        strata(&[
            "eval",
            "libero",
            "--checkpoint",
            &c,
            "--suite",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--max-steps",
            "10",
            "--render-size",
            "128",
            "--python",
            &p,
            "--out",
            &r,
        ]);
        let r = read_json(&res);
        let ep = &r["episodes"][0];
        assert!(ep["error"].is_null(), "{ep}");
        assert_eq!(ep["steps"].as_u64().unwrap(), 10, "{ep}");
        let queries = ep["queries"].as_u64().unwrap();
        assert_eq!(queries, 2, "one query per 5 actions of OFT's 8-step chunk");
        let routed: u64 = ep["routes"]
            .as_object()
            .map(|m| m.values().map(|v| v.as_u64().unwrap()).sum())
            .unwrap_or(0);
        if base_only {
            assert_eq!(routed, 0, "plain OFT sends no StrataVLA telemetry: {ep}");
        } else {
            assert_eq!(routed, queries, "{ep}");
            assert_eq!(ep["cache"]["steps"].as_u64().unwrap(), queries);
            // The depth expert ran on the depth the client rendered.
            assert!(ep["routes"]["miss"].as_u64().unwrap() >= 1, "{ep}");
        }
    }
}
