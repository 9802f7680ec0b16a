//! `strata serve` end to end over a real websocket: the openpi protocol, bad input that never
//! breaks the connection, episodes, API keys, health and metrics, concurrent clients.

use std::process::Command;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use strata_serve::msgpack::{decode, encode, Limits, NdArray, Value};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[path = "support/server.rs"]
mod server;

use server::{start, start_with};

fn obs(gray: u8, state: f64) -> Value {
    let img =
        |v: u8| Value::NdArray(NdArray::from_u8(&[224, 224, 3], &vec![v; 224 * 224 * 3]).unwrap());
    Value::map([
        ("observation/image", img(gray)),
        ("observation/wrist_image", img(gray / 2 + 40)),
        (
            "observation/state",
            Value::NdArray(NdArray::from_slice(&[8], &[state; 8]).unwrap()),
        ),
        ("prompt", Value::String("pick up the black bowl".into())),
    ])
}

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
    match send(ws, Message::Binary(encode(v).into())).await {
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
            Message::Binary(encode(&Value::Int(3)).into()),
            "must be a map",
        ),
        (
            Message::Binary(encode(&f32_image).into()),
            "observation/image: expected a uint8 [H, W, 3] array, got <f4",
        ),
        (Message::Binary(encode(&nan_state).into()), "NaN"),
        (Message::Binary(encode(&long_state).into()), "40"),
        (
            Message::Binary(encode(&no_prompt).into()),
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
    let http = |path: &str| {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", server.port)).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    };
    assert!(http("/healthz").starts_with("HTTP/1.1 200"));
    let m = http("/metrics");
    let body: serde_json::Value =
        serde_json::from_str(m.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert!(body["requests"].as_u64().unwrap() >= 20);
    assert_eq!(body["errors"].as_u64().unwrap(), 8);
    assert!(body["latency_ms"]["p50"].as_f64().unwrap() > 0.0);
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
