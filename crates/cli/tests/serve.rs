//! `strata serve` end to end over a real websocket: the openpi protocol, bad input that never
//! breaks the connection, episodes, API keys, health and metrics (JSON and Prometheus),
//! concurrent clients; lerobot π0 folders as lerobot saves them, openpi's delta actions, default
//! prompts and prompt limits taken from the checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use strata_serve::msgpack::{decode, encode, Limits, NdArray, Value};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[path = "support/server.rs"]
mod server;

use server::{init_checkpoint, obs, serve_checkpoint, start, start_with};

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(port: u16, key: Option<&str>) -> Result<(Ws, Value), String> {
    let mut req = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    if let Some(k) = key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .map_err(|e| e.to_string())?;
    let meta = match ws.next().await.unwrap().unwrap() {
        Message::Binary(b) => decode(&b, &Limits::default()).unwrap(),
        m => panic!("metadata frame must be binary, got {m:?}"),
    };
    Ok((ws, meta))
}

enum Reply {
    Map(Value),
    Text(String),
}

async fn send(ws: &mut Ws, msg: Message) -> Reply {
    ws.send(msg).await.unwrap();
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(b) => Reply::Map(decode(&b, &Limits::default()).unwrap()),
        Message::Text(t) => Reply::Text(t.to_string()),
        m => panic!("unexpected frame {m:?}"),
    }
}

async fn infer(ws: &mut Ws, v: &Value) -> Value {
    match send(ws, Message::Binary(encode(v).unwrap().into())).await {
        Reply::Map(m) => m,
        Reply::Text(t) => panic!("error reply: {t}"),
    }
}

async fn error_of(ws: &mut Ws, msg: Message) -> String {
    match send(ws, msg).await {
        Reply::Text(t) => t,
        Reply::Map(m) => panic!("expected an error, got {m:?}"),
    }
}

fn route(v: &Value) -> &str {
    v.get("strata")
        .unwrap()
        .get("route")
        .unwrap()
        .as_str()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_protocol_errors_and_episodes() {
    let server = start(&["--max-frame-mb", "1"]);
    let (mut ws, meta) = connect(server.port, None).await.unwrap();
    assert_eq!(meta.get("action_horizon").unwrap().as_i64(), Some(10));
    assert_eq!(meta.get("action_dim").unwrap().as_i64(), Some(7));

    let first = infer(&mut ws, &obs(90, 0.0)).await;
    let actions = first.get("actions").unwrap().as_ndarray().unwrap();
    assert_eq!(actions.shape(), &[10, 7]);
    assert_eq!(actions.dtype().numpy_str(), "<f4");
    assert!(actions.to_f32_vec().iter().all(|x| x.is_finite()));
    let timing = first.get("server_timing").unwrap();
    assert!(timing.get("infer_ms").unwrap().as_f64().unwrap() > 0.0);
    assert!(timing.get("prev_total_ms").is_none());
    assert!(first
        .get("policy_timing")
        .unwrap()
        .get("infer_ms")
        .is_some());
    assert_eq!(route(&first), "miss");
    let second = infer(&mut ws, &obs(90, 0.0)).await;
    assert!(second
        .get("server_timing")
        .unwrap()
        .get("prev_total_ms")
        .is_some());
    assert_eq!(route(&second), "hit", "identical frames reuse the geometry");

    // Every kind of bad input gets a text error, and the connection keeps working.
    let mut f32_image = obs(90, 0.0);
    if let Value::Map(m) = &mut f32_image {
        m[0].1 =
            Value::NdArray(NdArray::from_f32(&[224, 224, 3], &vec![0.5; 224 * 224 * 3]).unwrap());
    }
    let mut nan_state = obs(90, 0.0);
    if let Value::Map(m) = &mut nan_state {
        m[2].1 = Value::NdArray(NdArray::from_slice(&[8], &[f64::NAN; 8]).unwrap());
    }
    let mut long_state = obs(90, 0.0);
    if let Value::Map(m) = &mut long_state {
        m[2].1 = Value::NdArray(NdArray::from_slice(&[40], &[0.0f64; 40]).unwrap());
    }
    let mut no_prompt = obs(90, 0.0);
    if let Value::Map(m) = &mut no_prompt {
        m.pop();
    }
    let cases: Vec<(Message, &str)> = vec![
        (
            Message::Binary(vec![0xc1, 0x00, 0x13].into()),
            "malformed request",
        ),
        (
            Message::Binary(encode(&Value::Int(3)).unwrap().into()),
            "must be a map",
        ),
        (
            Message::Binary(encode(&f32_image).unwrap().into()),
            "observation/image: expected a uint8 [H, W, 3] array, got <f4",
        ),
        (Message::Binary(encode(&nan_state).unwrap().into()), "NaN"),
        (Message::Binary(encode(&long_state).unwrap().into()), "40"),
        (
            Message::Binary(encode(&no_prompt).unwrap().into()),
            "missing key \"prompt\"",
        ),
        (Message::Text("hello".into()), "binary msgpack"),
        (
            Message::Binary(vec![0u8; 1_500_000].into()),
            "larger than the server's limit",
        ),
    ];
    for (msg, want) in cases {
        let err = error_of(&mut ws, msg).await;
        assert!(err.contains(want), "wanted {want:?} in {err:?}");
        let ok = infer(&mut ws, &obs(90, 0.0)).await;
        assert!(ok.get("actions").is_some());
    }

    // A new episode_id, or an explicit reset, starts a fresh cache.
    let ep = |id: i64| {
        let mut o = obs(90, 0.0);
        if let Value::Map(m) = &mut o {
            m.push(("episode_id".into(), Value::Int(id)));
        }
        o
    };
    assert_eq!(route(&infer(&mut ws, &ep(1)).await), "miss");
    assert_eq!(route(&infer(&mut ws, &ep(1)).await), "hit");
    assert_eq!(route(&infer(&mut ws, &ep(2)).await), "miss");
    let reset = infer(&mut ws, &Value::map([("reset", Value::Bool(true))])).await;
    assert_eq!(reset.get("reset").unwrap().as_bool(), Some(true));
    assert_eq!(route(&infer(&mut ws, &ep(2)).await), "miss");

    // A new connection starts its own episode too; several clients are served side by side.
    let mut handles = Vec::new();
    for c in 0..3u8 {
        let port = server.port;
        handles.push(tokio::spawn(async move {
            let (mut ws, _) = connect(port, None).await.unwrap();
            let mut routes = Vec::new();
            for _ in 0..3 {
                routes.push(route(&infer(&mut ws, &obs(90, 0.0)).await).to_string());
            }
            (c, routes)
        }));
    }
    for h in handles {
        let (_, routes) = h.await.unwrap();
        assert_eq!(routes, ["miss", "hit", "hit"]);
    }

    // Health and metrics over plain HTTP on the same port.
    let http = |path: &str, headers: &str| {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\n{headers}Connection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        let (head, body) = out.split_once("\r\n\r\n").unwrap();
        (head.to_string(), body.to_string())
    };
    assert!(http("/healthz", "").0.starts_with("HTTP/1.1 200"));
    let (head, body) = http("/metrics", "");
    assert!(head.contains("content-type: application/json"), "{head}");
    let body: serde_json::Value = serde_json::from_str(&body).unwrap();
    let requests = body["requests"].as_u64().unwrap();
    assert!(requests >= 20);
    assert_eq!(body["errors"].as_u64().unwrap(), 8);
    assert!(body["latency_ms"]["p50"].as_f64().unwrap() > 0.0);

    // The same counters in Prometheus' text format, by query or by a scraper's Accept header.
    let (head, text) = http("/metrics?format=prometheus", "");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.contains("content-type: text/plain; version=0.0.4"),
        "{head}"
    );
    let (_, scraped) = http(
        "/metrics",
        "Accept: application/openmetrics-text;version=1.0.0;q=0.5,text/plain;version=0.0.4;q=0.4,*/*;q=0.1\r\n",
    );
    assert_eq!(scraped, text);
    let samples = prometheus_samples(&text);
    assert_eq!(samples["strata_requests_total"], requests as f64);
    assert_eq!(samples["strata_request_errors_total"], 8.0);
    assert_eq!(samples["strata_connections_total"], 4.0);
    // This test's first connection is still open; the three clients' may still be closing.
    let open = samples["strata_connections_open"];
    assert!((1.0..=4.0).contains(&open), "{open}");
    // TCP slots: that websocket and this scrape at least, the closing clients' at most.
    let tcp = samples["strata_tcp_connections"];
    assert!((2.0..=5.0).contains(&tcp), "{tcp}");
    let route = |r: &str| samples[&format!("strata_geometry_routes_total{{route=\"{r}\"}}")];
    assert_eq!(
        route("bypass") + route("hit") + route("miss"),
        requests as f64
    );
    assert_eq!(route("hit"), body["routes"]["hit"].as_u64().unwrap() as f64);
    assert_eq!(
        samples["strata_request_duration_seconds_count"],
        requests as f64
    );
    let p50 = samples["strata_request_duration_seconds{quantile=\"0.5\"}"];
    assert!((p50 * 1e3 - body["latency_ms"]["p50"].as_f64().unwrap()).abs() < 1e-9);
    for (name, kind) in [
        ("strata_requests_total", "counter"),
        ("strata_connections_open", "gauge"),
        ("strata_tcp_connections", "gauge"),
        ("strata_request_duration_seconds", "summary"),
    ] {
        assert!(text.contains(&format!("# TYPE {name} {kind}\n")), "{text}");
        assert!(text.contains(&format!("# HELP {name} ")), "{text}");
    }
    let (head, _) = http("/metrics?format=xml", "");
    assert!(head.starts_with("HTTP/1.1 400"), "{head}");
}

/// `name{labels} value` lines of a Prometheus text exposition (comments checked apart).
fn prometheus_samples(text: &str) -> HashMap<String, f64> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (name, v) = l.rsplit_once(' ').unwrap();
            (name.to_string(), v.parse().unwrap())
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_is_enforced() {
    let server = start(&["--api-key", "s3cret"]);
    let err = connect(server.port, None)
        .await
        .expect_err("refused without a key");
    assert!(err.contains("401"), "{err}");
    assert!(connect(server.port, Some("wrong")).await.is_err());
    let (mut ws, _) = connect(server.port, Some("s3cret")).await.unwrap();
    assert!(infer(&mut ws, &obs(90, 0.0)).await.get("actions").is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_can_come_from_the_environment() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    let server = serve_checkpoint(&ckpt, &[], &[("STRATA_API_KEY", "fr0m-env")]);
    assert!(connect(server.port, None).await.is_err());
    let (mut ws, _) = connect(server.port, Some("fr0m-env")).await.unwrap();
    assert!(infer(&mut ws, &obs(90, 0.0)).await.get("actions").is_some());
}

fn actions_of(v: &Value) -> Vec<f32> {
    v.get("actions").unwrap().as_ndarray().unwrap().to_f32_vec()
}

fn ints(v: &Value, key: &str) -> Vec<i64> {
    v.get(key)
        .unwrap_or_else(|| panic!("metadata has no {key}"))
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_i64().unwrap())
        .collect()
}

/// The first reply of a fresh server to `o` (a connection's first unnamed episode draws the
/// noise of `--noise-seed` itself, on every server).
async fn first_reply(server: &server::Server, o: &Value) -> (Value, Value) {
    let (mut ws, meta) = connect(server.port, None).await.unwrap();
    (meta, infer(&mut ws, o).await)
}

fn write_json(path: &Path, v: &serde_json::Value) {
    std::fs::write(path, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// Adds `tokenizer_max_length` to a checkpoint's config.json (lerobot's PI0Config key).
fn set_prompt_limit(ckpt: &Path, n: usize) {
    let path = ckpt.join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg["tokenizer_max_length"] = n.into();
    write_json(&path, &cfg);
}

/// A `checkpoint init --pi0-only` folder turned into what lerobot's `PI0Policy.save_pretrained`
/// leaves: weights under lerobot's `model.` prefix, `policy_preprocessor.json` /
/// `policy_postprocessor.json` with their normalizer safetensors (state MEAN_STD with mean 0,
/// std 1, eps 1e-6; actions QUANTILES with q01 -2, q99 4; relative actions on every dim but the
/// gripper; 64 prompt tokens), and no norm_stats.json or tokenizer.json.
fn lerobot_folder(src: &Path, dst: &Path) -> PathBuf {
    std::fs::create_dir_all(dst).unwrap();
    let weights =
        candle_core::safetensors::load(src.join("model.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    let renamed: HashMap<String, candle_core::Tensor> = weights
        .into_iter()
        .map(|(k, v)| (format!("model.{k}"), v))
        .collect();
    candle_core::safetensors::save(&renamed, dst.join("model.safetensors")).unwrap();
    std::fs::copy(src.join("config.json"), dst.join("config.json")).unwrap();
    let t = |v: f32, n: usize| {
        candle_core::Tensor::from_vec(vec![v; n], n, &candle_core::Device::Cpu).unwrap()
    };
    let stats: HashMap<String, candle_core::Tensor> = [
        ("observation.state.mean", t(0.0, 8)),
        ("observation.state.std", t(1.0, 8)),
        ("observation.state.min", t(-1.0, 8)),
        ("observation.state.max", t(1.0, 8)),
        ("action.mean", t(0.5, 7)),
        ("action.std", t(2.0, 7)),
        ("action.q01", t(-2.0, 7)),
        ("action.q99", t(4.0, 7)),
        (
            "observation.images.image.mean",
            candle_core::Tensor::zeros(
                (3, 1, 1),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap(),
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    candle_core::safetensors::save(
        &stats,
        dst.join("policy_preprocessor_step_6_normalizer_processor.safetensors"),
    )
    .unwrap();
    candle_core::safetensors::save(
        &stats,
        dst.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors"),
    )
    .unwrap();
    let features = serde_json::json!({
        "observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
        "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
        "observation.state": {"type": "STATE", "shape": [8]},
        "action": {"type": "ACTION", "shape": [7]}
    });
    let norm_map =
        serde_json::json!({"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "QUANTILES"});
    let device = serde_json::json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    write_json(
        &dst.join("policy_preprocessor.json"),
        &serde_json::json!({"name": "policy_preprocessor", "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "pi0_new_line_processor", "config": {}},
            {"registry_name": "tokenizer_processor", "config": {"max_length": 64, "task_key": "task",
                "padding_side": "right", "padding": "max_length", "truncation": true,
                "tokenizer_name": "google/paligemma-3b-pt-224"}},
            device,
            {"registry_name": "relative_actions_processor", "config": {"enabled": true,
                "exclude_joints": ["gripper"],
                "action_names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]}},
            {"registry_name": "normalizer_processor", "config": {"eps": 1e-6, "features": features,
                "norm_map": norm_map},
             "state_file": "policy_preprocessor_step_6_normalizer_processor.safetensors"}
        ]}),
    );
    write_json(
        &dst.join("policy_postprocessor.json"),
        &serde_json::json!({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-6,
                "features": {"action": {"type": "ACTION", "shape": [7]}}, "norm_map": norm_map},
             "state_file": "policy_postprocessor_step_0_unnormalizer_processor.safetensors"},
            {"registry_name": "absolute_actions_processor", "config": {"enabled": true}},
            device
        ]}),
    );
    set_prompt_limit(dst, 64);
    dst.to_path_buf()
}

/// A state whose entries differ, so that a wrong dim added back shows.
fn obs_with_state(state: &[f64], prompt: Option<&str>) -> Value {
    let mut o = obs(90, 0.0);
    if let Value::Map(m) = &mut o {
        m[2].1 = Value::NdArray(NdArray::from_slice(&[state.len()], state).unwrap());
        match prompt {
            Some(p) => m[3].1 = Value::String(p.into()),
            None => {
                m.pop();
            }
        }
    }
    o
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lerobot_folders_delta_actions_and_default_prompts() {
    const PROMPT: &str = "pick up the black bowl";
    let state = [0.25, -0.5, 0.75, 0.1, -0.2, 0.3, 0.02, -0.02];
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    // The same prompt limit as the lerobot folder below, so that both see the same tokens.
    set_prompt_limit(&ckpt, 64);
    let absolute = dir.path().join("absolute.json");
    write_json(
        &absolute,
        &serde_json::json!({"name": "libero-absolute", "images": [["observation/image", "base_0_rgb"],
            ["observation/wrist_image", "left_wrist_0_rgb"]], "state": "observation/state",
            "prompt": "prompt", "action_dim": 7, "delta_action_dims": 0}),
    );

    // openpi layout (norm_stats.json, identity stats): absolute actions vs the built-in libero
    // profile, which adds the state back to the first 6 dims (openpi's pi0_libero).
    let plain = serve_checkpoint(&ckpt, &["--profile", absolute.to_str().unwrap()], &[]);
    let (meta, out) = first_reply(&plain, &obs_with_state(&state, Some(PROMPT))).await;
    drop(plain);
    assert_eq!(ints(&meta, "delta_action_indices"), Vec::<i64>::new());
    assert_eq!(meta.get("max_token_len").unwrap().as_i64(), Some(64));
    let base = actions_of(&out);
    let libero = serve_checkpoint(&ckpt, &["--default-prompt", PROMPT], &[]);
    // No prompt in the observation: the default stands in for it.
    let (meta, out) = first_reply(&libero, &obs_with_state(&state, None)).await;
    drop(libero);
    assert_eq!(ints(&meta, "delta_action_indices"), vec![0, 1, 2, 3, 4, 5]);
    let delta = actions_of(&out);
    assert_eq!(base.len(), 10 * 7);
    for (i, (d, b)) in delta.iter().zip(&base).enumerate() {
        let want = if i % 7 < 6 {
            b + state[i % 7] as f32
        } else {
            *b
        };
        assert_eq!(*d, want, "action value {i}");
    }

    // The lerobot folder as lerobot saves it. No tokenizer.json: the error names both ways.
    let lr = lerobot_folder(&ckpt, &dir.path().join("lerobot"));
    let out = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--checkpoint"])
        .arg(&lr)
        .args(["--port", &server::free_port().to_string()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--tokenizer")
            && err.contains("lerobot/tokenizer.json")
            && err.contains("google/paligemma-3b-pt-224"),
        "{err}"
    );
    let tok = ckpt.join("tokenizer.json");
    let server = serve_checkpoint(&lr, &["--tokenizer", tok.to_str().unwrap()], &[]);
    let (meta, out) = first_reply(&server, &obs_with_state(&state, Some(PROMPT))).await;
    drop(server);
    assert_eq!(meta.get("max_token_len").unwrap().as_i64(), Some(64));
    assert_eq!(ints(&meta, "delta_action_indices"), vec![0, 1, 2, 3, 4, 5]);
    // Same weights and normalized state (mean 0, std 1 + eps 1e-6 as openpi's z-score), so the
    // model output y is the reference's base / (1 + 1e-6); the QUANTILES unnormalizer maps it to
    // (y + 1) / 2 * 6 - 2, and the relative step adds the raw state back except to the gripper.
    let got = actions_of(&out);
    for (i, (g, b)) in got.iter().zip(&base).enumerate() {
        let y = *b as f64 / (1.0 + 1e-6);
        let mut want = (y + 1.0) / 2.0 * 6.0 - 2.0;
        if i % 7 < 6 {
            want += state[i % 7];
        }
        assert!(
            (*g as f64 - want).abs() < 1e-5,
            "action value {i}: {g} vs {want}"
        );
    }

    // A tokenizer lerobot saved beside the files (`tokenizer_name` relative to the folder).
    let pre = lr.join("policy_preprocessor.json");
    let text = std::fs::read_to_string(&pre).unwrap();
    std::fs::write(
        &pre,
        text.replace("google/paligemma-3b-pt-224", "tokenizer"),
    )
    .unwrap();
    std::fs::create_dir(lr.join("tokenizer")).unwrap();
    std::fs::copy(&tok, lr.join("tokenizer/tokenizer.json")).unwrap();
    let server = serve_checkpoint(&lr, &[], &[]);
    let (_, out) = first_reply(&server, &obs_with_state(&state, Some(PROMPT))).await;
    assert_eq!(actions_of(&out), got);
}

#[test]
fn every_serve_argument_has_a_help_line() {
    let out = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = help.lines().collect();
    let mut options = 0;
    for (i, line) in lines.iter().enumerate() {
        if line.trim_start().starts_with("--") {
            options += 1;
            let next = lines.get(i + 1).copied().unwrap_or("");
            let described = next.starts_with("          ") && !next.trim().is_empty();
            assert!(described, "{line} has no help line:\n{help}");
        }
    }
    assert!(options >= 11, "{help}");
    assert!(help.contains("[env: STRATA_API_KEY]"), "{help}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn strata_trained_checkpoints_record_their_pipeline() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    // What `strata train` writes: absolute actions, 40 prompt tokens. It wins over the libero
    // profile's 6 delta dims and over config.json.
    write_json(
        &ckpt.join("strata_processing.json"),
        &serde_json::json!({"delta_action_dims": 0, "max_token_len": 40}),
    );
    set_prompt_limit(&ckpt, 64);
    let server = serve_checkpoint(&ckpt, &[], &[]);
    let (meta, out) = first_reply(&server, &obs(90, 0.5)).await;
    assert_eq!(meta.get("max_token_len").unwrap().as_i64(), Some(40));
    assert_eq!(ints(&meta, "delta_action_indices"), Vec::<i64>::new());
    assert_eq!(actions_of(&out).len(), 70);
    drop(server);
    // Training clipped the state to its q01 / q99 (±1 in these stats): serving clips too, so a
    // state beyond q99 acts as q99 itself. (A fresh server per request: the same flow noise.)
    let first_actions = |state: f64| {
        let ckpt = ckpt.clone();
        async move {
            let server = serve_checkpoint(&ckpt, &[], &[]);
            actions_of(&first_reply(&server, &obs(90, state)).await.1)
        }
    };
    let (at_q99, beyond) = (first_actions(1.0).await, first_actions(5.0).await);
    assert_eq!(at_q99, beyond, "the state was not clipped at serving");
    // A record that says training did not clip: neither does serving.
    write_json(
        &ckpt.join("strata_processing.json"),
        &serde_json::json!({"delta_action_dims": 0, "max_token_len": 40, "state_clip": false}),
    );
    assert_ne!(first_actions(1.0).await, first_actions(5.0).await);
    // Without the record, config.json's limit is used; without either, pi0's 48.
    std::fs::remove_file(ckpt.join("strata_processing.json")).unwrap();
    let server = serve_checkpoint(&ckpt, &[], &[]);
    let (meta, _) = first_reply(&server, &obs(90, 0.5)).await;
    assert_eq!(meta.get("max_token_len").unwrap().as_i64(), Some(64));
    drop(server);
    let plain = start_with(&["--pi0-only"], &[]);
    let (meta, _) = first_reply(&plain, &obs(90, 0.5)).await;
    assert_eq!(meta.get("max_token_len").unwrap().as_i64(), Some(48));
}

/// Each episode draws π0's noise from a generator of its own (`--noise-seed` and the episode): the same
/// episode gets the same actions whatever else the server answers between its requests, other
/// clients' included; another episode, a reset and another seed draw other noise.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_episode_draws_its_own_noise() {
    let named = |id: &str| {
        let mut o = obs(90, 0.0);
        if let Value::Map(m) = &mut o {
            m.push(("episode_id".into(), Value::String(id.into())));
        }
        o
    };
    let server = start_with(&["--pi0-only"], &[]);
    let port = server.port;
    let (mut ws, meta) = connect(port, None).await.unwrap();
    assert_eq!(meta.get("noise_seed").unwrap().as_i64(), Some(0));
    let alone = [
        actions_of(&infer(&mut ws, &named("libero_spatial/0/3")).await),
        actions_of(&infer(&mut ws, &named("libero_spatial/0/3")).await),
    ];
    assert_ne!(alone[0], alone[1], "an episode's requests draw fresh noise");

    // The same episode on another connection, with a third client's requests in between.
    let (mut again, _) = connect(port, None).await.unwrap();
    let (mut other, _) = connect(port, None).await.unwrap();
    let first = actions_of(&infer(&mut again, &named("libero_spatial/0/3")).await);
    let b = actions_of(&infer(&mut other, &named("libero_spatial/0/4")).await);
    infer(&mut other, &obs(90, 0.0)).await;
    let second = actions_of(&infer(&mut again, &named("libero_spatial/0/3")).await);
    assert_eq!(
        [first, second],
        alone,
        "the episode's noise depends on nothing else"
    );
    assert_ne!(b, alone[0], "another episode draws other noise");

    // Unnamed episodes: a connection's first draws the seed's own noise, a reset starts another.
    let (mut ws, _) = connect(port, None).await.unwrap();
    let unnamed = actions_of(&infer(&mut ws, &obs(90, 0.0)).await);
    infer(&mut ws, &Value::map([("reset", Value::Bool(true))])).await;
    let after_reset = actions_of(&infer(&mut ws, &obs(90, 0.0)).await);
    assert_ne!(unnamed, after_reset);
    let (_, fresh) = first_reply(&server, &obs(90, 0.0)).await;
    assert_eq!(actions_of(&fresh), unnamed);

    // Another seed, other noise for the same episode.
    let dir = tempfile::tempdir().unwrap();
    let seeded = serve_checkpoint(
        &init_checkpoint(dir.path(), &["--pi0-only"]),
        &["--noise-seed", "1"],
        &[],
    );
    let (mut ws, meta) = connect(seeded.port, None).await.unwrap();
    assert_eq!(meta.get("noise_seed").unwrap().as_i64(), Some(1));
    let one = actions_of(&infer(&mut ws, &named("libero_spatial/0/3")).await);
    assert_ne!(one, alone[0]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plain_pi0_is_served_from_the_same_binary() {
    let server = start_with(&["--pi0-only"], &[]);
    let (mut ws, meta) = connect(server.port, None).await.unwrap();
    assert_eq!(meta.get("policy").unwrap().as_str(), Some("pi0"));
    let out = infer(&mut ws, &obs(90, 0.0)).await;
    assert_eq!(
        out.get("actions").unwrap().as_ndarray().unwrap().shape(),
        &[10, 7]
    );
    assert!(out.get("strata").is_none());
}

#[test]
fn sigterm_shuts_down_gracefully() {
    let mut server = start(&[]);
    let st = Command::new("kill")
        .args(["-TERM", &server.child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            assert!(status.success(), "exit status {status:?}");
            break;
        }
        assert!(Instant::now() < deadline, "server ignored SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `strata serve` on `ckpt` must refuse to start: its error names `what`.
fn refused_at_load(ckpt: &Path, what: &str) {
    let port = server::free_port().to_string();
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--checkpoint"])
        .arg(ckpt)
        .args(["--port", &port])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("strata serve accepted {} (still running)", ckpt.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success(), "served {}", ckpt.display());
    assert!(err.contains(what), "error does not name {what}:\n{err}");
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
}

/// Sets `norm_stats.actions.STAT` to `v` in every dim.
fn set_action_stat(ckpt: &Path, stat: &str, v: f64) {
    let path = ckpt.join("norm_stats.json");
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for x in j["norm_stats"]["actions"][stat].as_array_mut().unwrap() {
        *x = serde_json::json!(v);
    }
    write_json(&path, &j);
}

/// Issue 13 (robot safety): NaN weights and statistics that are not finite in f32 are refused at
/// load, naming the tensor or statistic; actions that still come out non-finite (finite but
/// absurd statistics) never leave the server: the reply is an error frame, counted in /metrics.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_weights_stats_and_actions_never_reach_the_robot() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);

    let nan = dir.path().join("nan");
    copy_dir(&ckpt, &nan);
    let weights = nan.join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &candle_core::Device::Cpu).unwrap();
    let name = tensors
        .keys()
        .filter(|k| k.ends_with("weight"))
        .min()
        .unwrap()
        .clone();
    let t = &tensors[&name];
    let poisoned = (t.ones_like().unwrap() * f64::NAN).unwrap();
    tensors.insert(name.clone(), poisoned);
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    refused_at_load(&nan, &format!("tensor `{name}`"));

    let huge = dir.path().join("huge_std");
    copy_dir(&ckpt, &huge);
    set_action_stat(&huge, "std", 1e39);
    refused_at_load(&huge, "`actions.std[0]` = 1e39");

    // Finite in f32, but x * std + mean overflows for any positive x.
    let absurd = dir.path().join("absurd");
    copy_dir(&ckpt, &absurd);
    set_action_stat(&absurd, "std", 3.4e38);
    set_action_stat(&absurd, "mean", 3.4e38);
    let server = serve_checkpoint(&absurd, &["--profile", "libero"], &[]);
    let (mut ws, _) = connect(server.port, None).await.unwrap();
    let err = error_of(
        &mut ws,
        Message::Binary(encode(&obs(90, 0.0)).unwrap().into()),
    )
    .await;
    assert!(
        err.starts_with(strata_serve::server::NON_FINITE_ACTIONS),
        "{err}"
    );
    // The connection stays usable and the refusal is counted.
    assert!(error_of(
        &mut ws,
        Message::Binary(encode(&obs(91, 0.0)).unwrap().into())
    )
    .await
    .starts_with(strata_serve::server::NON_FINITE_ACTIONS));
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let body: serde_json::Value =
        serde_json::from_str(out.split_once("\r\n\r\n").unwrap().1).unwrap();
    assert_eq!(body["non_finite_actions"], 2, "{body}");
}

/// Issue 13: `--max-frame-mb` outside 1..=4096 is refused (0 used to become a 0-byte limit), and
/// binding a non-loopback address without an API key warns.
#[test]
fn frame_limit_is_validated_and_open_binds_warn() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    for bad in ["0", "5000"] {
        let out = Command::new(env!("CARGO_BIN_EXE_strata"))
            .args(["serve", "--checkpoint"])
            .arg(&ckpt)
            .args(["--max-frame-mb", bad])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "--max-frame-mb {bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--max-frame-mb"), "{err}");
    }
    let port = server::free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--host", "0.0.0.0", "--checkpoint"])
        .arg(&ckpt)
        .args(["--port", &port.to_string()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(child.try_wait().unwrap().is_none(), "server exited");
        assert!(Instant::now() < deadline, "server did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(err.contains("without an API key"), "{err}");
}

/// Issue 13: a load error names its cause once (anyhow's chain used to repeat the source that
/// the message already quotes).
#[test]
fn load_errors_are_printed_once() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    std::fs::remove_file(ckpt.join("model.safetensors")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["serve", "--checkpoint"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let line = err.lines().find(|l| l.starts_with("error: ")).unwrap();
    assert_eq!(line.matches("directory holds neither").count(), 1, "{line}");
}

/// A tiny StrataVLA turned into one trained with the privileged depth expert (parameter-free,
/// so naming it in `strata_config.json` is all it takes), with the router always on and no
/// VGGT folder at all.
fn depth_expert_checkpoint(dir: &Path) -> PathBuf {
    let ckpt = init_checkpoint(dir, &[]);
    let path = ckpt.join("strata_config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let dim = cfg["adapter"]["geometry_dim"].clone();
    cfg["geometry_expert"] = serde_json::json!({
        "kind": "depth", "grid": 19, "dim": dim, "frequency_std": 1.0, "seed": 7
    });
    cfg["router"]["tau_route"] = serde_json::json!(0.0);
    write_json(&path, &cfg);
    std::fs::remove_dir_all(ckpt.join("vggt")).unwrap();
    ckpt
}

/// `obs` plus each camera's depth (a plane at `z` metres, 32×32) and intrinsics.
fn obs_with_depth(z: f32) -> Value {
    let mut o = obs(90, 0.0);
    let Value::Map(entries) = &mut o else {
        unreachable!()
    };
    for key in ["observation/depth_image", "observation/depth_wrist_image"] {
        let depth = NdArray::from_f32(&[32, 32], &[z; 32 * 32]).unwrap();
        let k = [30.0f64, 0.0, 16.0, 0.0, 30.0, 16.0, 0.0, 0.0, 1.0];
        entries.push((key.into(), Value::NdArray(depth)));
        entries.push((
            format!("{key}_intrinsics"),
            Value::NdArray(NdArray::from_slice(&[3, 3], &k).unwrap()),
        ));
    }
    o
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_depth_expert_reads_the_profiles_depth_keys() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = depth_expert_checkpoint(dir.path());
    let server = serve_checkpoint(&ckpt, &[], &[]);
    let (mut ws, _) = connect(server.port, None).await.unwrap();
    // Without depth: a named error, and the connection stays up.
    let err = error_of(
        &mut ws,
        Message::Binary(encode(&obs(90, 0.0)).unwrap().into()),
    )
    .await;
    assert!(err.contains("observation/depth_image"), "{err}");
    let near = infer(&mut ws, &obs_with_depth(0.5)).await;
    assert_eq!(route(&near), "miss");
    // The key is the frames' dHash: the same frames hit the cached memory.
    assert_eq!(route(&infer(&mut ws, &obs_with_depth(0.5)).await), "hit");
    // Malformed depth is named too.
    let mut bad = obs_with_depth(1.0);
    if let Value::Map(e) = &mut bad {
        for (k, v) in e.iter_mut() {
            if k == "observation/depth_wrist_image_intrinsics" {
                *v = Value::NdArray(NdArray::from_slice(&[2, 3], &[1.0f64; 6]).unwrap());
            }
        }
    }
    let err = error_of(&mut ws, Message::Binary(encode(&bad).unwrap().into())).await;
    assert!(
        err.contains("observation/depth_wrist_image_intrinsics") && err.contains("[3, 3]"),
        "{err}"
    );
}
