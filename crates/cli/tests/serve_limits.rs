//! `strata serve` beside misbehaving clients (issue 13), loopback only, each check bounded in
//! time: a pong-unread ping flood, stalled and concurrent oversized requests, slowloris and
//! silent connections, the connection limit, the model queue, `/healthz` beside a long request,
//! SIGTERM with a request in flight, a drain held up by a half-sent request, and `Origin`.
//!
//! A "long request" is a geometry miss on the tiny StrataVLA checkpoint: VGGT runs on every new
//! frame, ~270 ms in the test build on the 2-core CI machine (checked before it is relied on).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use strata_serve::msgpack::{decode, encode, Limits, Value};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

#[path = "support/server.rs"]
mod server;

use server::{init_checkpoint, obs, serve_checkpoint, start};

/// One tiny StrataVLA checkpoint for the tests that need long requests: 100 flow steps instead
/// of 10, so that a request takes a few hundred ms on any CPU (at 10, a geometry miss took
/// 51-71 ms on an AVX-512 EPYC, around the 60 ms the health-check test needs).
fn long_checkpoint() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, ckpt) = DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = init_checkpoint(dir.path(), &[]);
        let path = ckpt.join("config.json");
        let mut config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        config["num_inference_steps"] = 100.into();
        std::fs::write(&path, config.to_string()).unwrap();
        (dir, ckpt)
    });
    ckpt
}

fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kib / 1024.0
}

/// `GET path` on a fresh connection: (status, body, time taken).
fn http_get(port: u16, path: &str) -> (u16, String, Duration) {
    let t0 = Instant::now();
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let out = String::from_utf8_lossy(&out).into_owned();
    let code = out
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = out.split_once("\r\n\r\n").map(|x| x.1).unwrap_or("").into();
    (code, body, t0.elapsed())
}

fn metrics(port: u16) -> serde_json::Value {
    let (code, body, _) = http_get(port, "/metrics");
    assert_eq!(code, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

/// A websocket opened by hand (so it can misbehave): the handshake is done, the metadata frame
/// is left unread.
fn raw_websocket(port: u16) -> TcpStream {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    .unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    assert!(
        head.starts_with(b"HTTP/1.1 101"),
        "{:?}",
        String::from_utf8_lossy(&head)
    );
    s
}

/// A client frame header (FIN, masked with the zero key, so the payload goes as is).
fn frame_header(opcode: u8, len: usize) -> Vec<u8> {
    let mut h = vec![0x80 | opcode];
    if len < 126 {
        h.push(0x80 | len as u8);
    } else {
        h.push(0x80 | 127);
        h.extend_from_slice(&(len as u64).to_be_bytes());
    }
    h.extend_from_slice(&[0, 0, 0, 0]);
    h
}

/// Whether the server closes `s` (EOF or reset) within `limit`; everything it sends is read.
fn closed_within(s: &mut TcpStream, limit: Duration) -> bool {
    let deadline = Instant::now() + limit;
    let mut buf = [0u8; 65536];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return false;
        }
        s.set_read_timeout(Some(left)).unwrap();
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return false
            }
            Err(_) => return true,
        }
    }
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(port: u16) -> Ws {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{port}"))
        .await
        .unwrap();
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(_) => ws,
        m => panic!("metadata frame must be binary, got {m:?}"),
    }
}

/// The next data frame (pings are answered by tungstenite while reading).
async fn reply(ws: &mut Ws) -> Result<Value, String> {
    loop {
        match ws.next().await {
            Some(Ok(Message::Binary(b))) => return Ok(decode(&b, &Limits::default()).unwrap()),
            Some(Ok(Message::Text(t))) => return Err(t.to_string()),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("connection ended: {other:?}"),
        }
    }
}

async fn infer(ws: &mut Ws, o: &Value) -> Result<Value, String> {
    ws.send(Message::Binary(encode(o).unwrap().into()))
        .await
        .unwrap();
    reply(ws).await
}

/// A flood of pings whose pongs are never read used to grow the server by +579 MiB in 2.6 s:
/// the write buffer is bounded now.
#[test]
fn a_ping_flood_with_unread_pongs_stays_bounded() {
    let server = start(&[]);
    let mut s = raw_websocket(server.port);
    let before = rss_mib(server.child.id());
    let mut ping = frame_header(0x9, 125);
    ping.extend_from_slice(&[b'p'; 125]);
    let burst: Vec<u8> = ping
        .iter()
        .copied()
        .cycle()
        .take(ping.len() * 2000)
        .collect();
    s.set_write_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let t0 = Instant::now();
    let mut sent = 0usize;
    while t0.elapsed() < Duration::from_secs(3) {
        match s.write(&burst) {
            Ok(n) => sent += n,
            Err(_) => break,
        }
    }
    let after = rss_mib(server.child.id());
    let grown = after - before;
    eprintln!(
        "ping flood: {:.0} MiB of pings sent in {:.1} s, server RSS {before:.0} -> {after:.0} MiB",
        sent as f64 / 1048576.0,
        t0.elapsed().as_secs_f64()
    );
    assert!(
        sent > 8 << 20,
        "the flood was too small to show anything ({sent} bytes)"
    );
    assert!(
        grown < 32.0,
        "server grew by {grown:.0} MiB under a ping flood"
    );
    // And the server still answers.
    assert_eq!(http_get(server.port, "/healthz").0, 200);
}

/// Stalled, unfinished maximum-size frames used to hold ~30 MiB each with no cap on connections
/// (20 held 600 MiB). Now they share one budget, stalled ones are closed after the request
/// timeout, a normal client is served meanwhile, and connections past the limit get HTTP 503.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_frames_share_one_budget_and_connections_are_limited() {
    let server = start(&[
        "--max-buffered-mb",
        "48",
        "--request-timeout-s",
        "3",
        "--max-connections",
        "16",
    ]);
    let port = server.port;
    let before = rss_mib(server.child.id());
    // 12 connections each start a 30 MiB frame and send 24 MiB of it: 288 MiB unbudgeted.
    let chunk = vec![0u8; 1 << 20];
    let mut stalled = Vec::new();
    for _ in 0..12 {
        let chunk = chunk.clone();
        stalled.push(std::thread::spawn(move || {
            let mut s = raw_websocket(port);
            s.set_write_timeout(Some(Duration::from_millis(500)))
                .unwrap();
            let _ = s.write_all(&frame_header(0x2, 30 << 20));
            let mut sent = 0usize;
            for _ in 0..24 {
                match s.write_all(&chunk) {
                    Ok(()) => sent += chunk.len(),
                    Err(_) => break,
                }
            }
            (s, sent)
        }));
    }
    let mut stalled: Vec<(TcpStream, usize)> =
        stalled.into_iter().map(|t| t.join().unwrap()).collect();
    let accepted: usize = stalled.iter().map(|(_, n)| n).sum();
    let m = metrics(port);
    let held = m["buffered_bytes"].as_u64().unwrap();
    let rss = rss_mib(server.child.id()) - before;
    eprintln!(
        "12 stalled 30 MiB frames: {} MiB written by clients (kernel buffers included), server \
         holds {} MiB of budget, RSS +{rss:.0} MiB",
        accepted >> 20,
        held >> 20
    );
    assert!(held <= 48 << 20, "budget exceeded: {held}");
    assert!(
        rss < 160.0,
        "stalled frames grew the server by {rss:.0} MiB"
    );

    // A normal client waits for the budget at worst until the stalled frames time out.
    let t0 = Instant::now();
    let mut ws = connect(port).await;
    let out = infer(&mut ws, &obs(90, 0.1)).await.unwrap();
    assert!(out.get("actions").is_some());
    eprintln!(
        "a normal request beside them: {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    assert!(t0.elapsed() < Duration::from_secs(10));
    for (s, _) in &mut stalled {
        assert!(
            closed_within(s, Duration::from_secs(10)),
            "stalled frame kept open"
        );
    }
    let m = metrics(port);
    assert!(m["timed_out"].as_u64().unwrap() >= 12, "{m}");
    // A stalled frame's slot comes back when its session has ended, a moment after the client
    // sees the close: wait for it (CI once opened the silent connections below while some were
    // still held, so some of those were refused and the limit was never reached).
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        // The websocket above and this scrape.
        let m = metrics(port);
        if m["tcp_connections"].as_u64() == Some(2) {
            break;
        }
        assert!(Instant::now() < deadline, "stalled slots not returned: {m}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let refused_before = metrics(port)["refused_connections"].as_u64().unwrap();

    // The connection limit: 16 open (15 silent + the websocket above), the 17th gets 503. A
    // slot comes back a moment after its client has read the end of the answer, so a silent
    // connection opened right after a scrape can itself be refused (CI failed so once; with a
    // scrape just before the last one, 2 runs in 11 failed here): each such refusal, seen in
    // the counters of a scrape that got in, is replaced by a new silent connection after a
    // pause.
    // The header timeout (10 s) keeps the silent ones open meanwhile.
    let connect = || TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut silent: Vec<TcpStream> = (0..15).map(|_| connect()).collect();
    let mut refused_seen = refused_before;
    let deadline = Instant::now() + Duration::from_secs(10);
    let (code, body) = loop {
        let (code, body, _) = http_get(port, "/metrics");
        if code != 200 || Instant::now() > deadline {
            break (code, body);
        }
        let m: serde_json::Value = serde_json::from_str(&body).unwrap();
        let refused = m["refused_connections"].as_u64().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        silent.extend((refused_seen..refused).map(|_| connect()));
        refused_seen = refused;
    };
    assert_eq!(code, 503, "{body}");
    assert!(body.contains("--max-connections"), "{body}");
    // How many silent connections were refused in all: the websocket's slot freed, the
    // counters read (every refusal since `refused_before` is a silent connection or a probe).
    let mut probes_refused = 1;
    drop(ws);
    let deadline = Instant::now() + Duration::from_secs(5);
    let m = loop {
        let (code, body, _) = http_get(port, "/metrics");
        if code == 200 {
            break serde_json::from_str::<serde_json::Value>(&body).unwrap();
        }
        probes_refused += 1;
        assert!(
            Instant::now() < deadline,
            "no slot came back: {code} {body}"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let silent_refused =
        m["refused_connections"].as_u64().unwrap() - refused_before - probes_refused;
    eprintln!("silent connections refused and replaced: {silent_refused}");
    // Exactly 15 silent connections were held when the 17th was refused.
    assert_eq!(silent.len() as u64 - silent_refused, 15, "{m}");
    drop(silent);
    let deadline = Instant::now() + Duration::from_secs(5);
    while http_get(port, "/healthz").0 != 200 {
        assert!(Instant::now() < deadline, "slots not returned");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(metrics(port)["refused_connections"].as_u64().unwrap() > refused_before);
}

/// Slowloris headers, silent TCP connections and silent websockets are closed after their
/// timeouts; a client that answers pings (as openpi-client's `websockets` does by itself) stays
/// connected through a pause longer than the idle timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_silent_connections_are_closed_after_their_timeouts() {
    let server = start(&[
        "--header-timeout-s",
        "1",
        "--idle-timeout-s",
        "2",
        "--request-timeout-s",
        "1",
    ]);
    let port = server.port;
    let mut silent = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut loris = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut quiet_ws = raw_websocket(port);
    let mut half_frame = raw_websocket(port);
    half_frame.write_all(&frame_header(0x2, 4096)).unwrap();
    half_frame.write_all(&[0u8; 100]).unwrap();
    let t0 = Instant::now();
    loris
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    let drip = std::thread::spawn(move || {
        // One header byte every 200 ms: never a complete head.
        for _ in 0..40 {
            if loris.write_all(b"X").is_err() {
                return (loris, true);
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        (loris, false)
    });
    let mut live = connect(port).await;
    // The live client reads (so answers pings) and sends nothing for 5 s: it sees only the
    // server's pings.
    let until = tokio::time::Instant::now() + Duration::from_secs(5);
    let mut pings = 0;
    loop {
        match tokio::time::timeout_at(until, live.next()).await {
            Err(_) => break,
            Ok(Some(Ok(Message::Ping(_)))) => pings += 1,
            other => panic!("a live client was closed or sent something: {other:?}"),
        }
    }
    assert!(
        pings >= 3,
        "{pings} pings in 5 s of silence (idle timeout 2 s)"
    );
    assert!(infer(&mut live, &obs(90, 0.1)).await.is_ok());

    assert!(
        closed_within(&mut silent, Duration::from_secs(3)),
        "silent TCP kept"
    );
    assert!(
        closed_within(&mut quiet_ws, Duration::from_secs(3)),
        "silent websocket kept"
    );
    assert!(
        closed_within(&mut half_frame, Duration::from_secs(3)),
        "stalled frame kept"
    );
    let (mut loris, cut) = drip.join().unwrap();
    assert!(
        cut || closed_within(&mut loris, Duration::from_secs(1)),
        "slowloris kept"
    );
    eprintln!(
        "all four closed {:.1} s after they began",
        t0.elapsed().as_secs_f64()
    );
    assert!(metrics(port)["timed_out"].as_u64().unwrap() >= 2);
}

/// The model runs on its own thread: `/healthz` stays fast while clients connect and reset
/// beside a long request (it went from ~1 ms to ~570 ms when those took the model lock on the
/// async workers); and with `--max-queued-requests 0` a request that would wait is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_checks_stay_fast_beside_a_long_request() {
    let server = serve_checkpoint(long_checkpoint(), &["--max-queued-requests", "0"], &[]);
    let port = server.port;
    let mut long = connect(port).await;
    let t0 = Instant::now();
    infer(&mut long, &obs(90, 0.1)).await.unwrap();
    let one = t0.elapsed();
    eprintln!("one long request: {:.0} ms", one.as_secs_f64() * 1e3);
    // Longer than the 50 ms /healthz bound below, so that a health check waiting for the model
    // would fail it (`long_checkpoint`'s 100 flow steps: 0.66-0.76 s on an AVX-512 EPYC beside the
    // other tests).
    assert!(
        one > Duration::from_millis(60),
        "the request is too short to test with"
    );

    let busy = tokio::spawn(async move {
        let t0 = Instant::now();
        let mut n = 0u8;
        while t0.elapsed() < Duration::from_secs(3) {
            // With no queue, this client is refused too when a resetter's request got the
            // model between two of its own.
            if let Err(e) = infer(&mut long, &obs(100 + n, 0.1)).await {
                assert!(e.contains("server busy"), "{e}");
            }
            n = n.wrapping_add(1);
        }
    });
    tokio::time::sleep(Duration::from_millis(50)).await;
    let resetter = tokio::spawn(async move {
        let mut refused = 0;
        for _ in 0..10 {
            let mut ws = connect(port).await;
            ws.send(Message::Binary(
                encode(&Value::map([("reset", Value::Bool(true))]))
                    .unwrap()
                    .into(),
            ))
            .await
            .unwrap();
            reply(&mut ws).await.unwrap();
            // A request while the model is busy and no queue is allowed: refused at once.
            if let Err(e) = infer(&mut ws, &obs(7, 0.1)).await {
                assert!(e.contains("server busy"), "{e}");
                refused += 1;
            }
        }
        refused
    });
    let mut worst = Duration::ZERO;
    let health = tokio::task::spawn_blocking(move || {
        for _ in 0..40 {
            let (code, _, t) = http_get(port, "/healthz");
            assert_eq!(code, 200);
            worst = worst.max(t);
            std::thread::sleep(Duration::from_millis(50));
        }
        worst
    });
    let worst = health.await.unwrap();
    let refused = resetter.await.unwrap();
    busy.await.unwrap();
    eprintln!(
        "/healthz worst {:.1} ms over 40 checks; {refused} of 10 requests refused busy",
        worst.as_secs_f64() * 1e3
    );
    assert!(worst < Duration::from_millis(50), "/healthz took {worst:?}");
    assert!(refused > 0, "no request was refused with the queue at 0");
    assert!(metrics(port)["busy_requests"].as_u64().unwrap() >= refused);
}

fn signal(server: &server::Server, sig: &str) {
    let st = Command::new("kill")
        .args([sig, &server.child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
}

fn exit_within(server: &mut server::Server, limit: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            return Some(status);
        }
        if Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// SIGTERM during a request: the reply arrives, then a close frame, then exit 0. A client
/// holding a half-sent HTTP request delays the exit only up to the grace period, and a second
/// signal ends the drain at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_delivers_the_reply_in_flight_and_the_drain_is_bounded() {
    let mut server = serve_checkpoint(long_checkpoint(), &[], &[]);
    let mut ws = connect(server.port).await;
    ws.send(Message::Binary(encode(&obs(90, 0.1)).unwrap().into()))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(60)).await;
    signal(&server, "-TERM");
    let out = reply(&mut ws)
        .await
        .expect("the in-flight request was answered");
    assert!(out.get("actions").is_some());
    match ws.next().await {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("expected a close frame, got {other:?}"),
    }
    let st = exit_within(&mut server, Duration::from_secs(10)).expect("no exit after SIGTERM");
    assert!(st.success(), "{st:?}");

    // A half-sent HTTP request (header timeout far away) holds the drain: up to the grace.
    let mut server = start(&["--header-timeout-s", "600", "--shutdown-grace-s", "1"]);
    let mut half = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    half.write_all(b"GET /healthz HTTP/1.1\r\nHo").unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let t0 = Instant::now();
    signal(&server, "-TERM");
    let st = exit_within(&mut server, Duration::from_secs(5)).expect("drain not bounded");
    assert!(st.success(), "{st:?}");
    eprintln!(
        "grace 1 s: exited {:.2} s after SIGTERM",
        t0.elapsed().as_secs_f64()
    );

    // The second signal: immediately, with 130.
    let mut server = start(&["--header-timeout-s", "600", "--shutdown-grace-s", "600"]);
    let mut half = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    half.write_all(b"GET /healthz HTTP/1.1\r\nHo").unwrap();
    std::thread::sleep(Duration::from_millis(100));
    signal(&server, "-TERM");
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        server.child.try_wait().unwrap().is_none(),
        "left before the grace"
    );
    signal(&server, "-INT");
    let st = exit_within(&mut server, Duration::from_secs(3)).expect("second signal ignored");
    assert_eq!(st.code(), Some(130), "{st:?}");
}

/// Browsers send `Origin` (and any page may open `ws://127.0.0.1`); robot clients do not. A
/// handshake with an unlisted Origin is refused with 403.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_origins_are_refused_unless_allowed() {
    let server = start(&["--allow-origin", "http://lab-dashboard:3000"]);
    let with_origin = |o: &str| {
        let mut req = format!("ws://127.0.0.1:{}", server.port)
            .into_client_request()
            .unwrap();
        req.headers_mut().insert("origin", o.parse().unwrap());
        req
    };
    let err = tokio_tungstenite::connect_async(with_origin("http://evil.example"))
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("403"), "{err}");
    assert!(
        tokio_tungstenite::connect_async(with_origin("http://lab-dashboard:3000"))
            .await
            .is_ok()
    );
    let _ = connect(server.port).await;
}

/// Limits that cannot work together are refused before the weights load.
#[test]
fn limit_flags_are_validated() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = init_checkpoint(dir.path(), &["--pi0-only"]);
    for (args, want) in [
        (&["--max-buffered-mb", "16"][..], "--max-buffered-mb"),
        (&["--idle-timeout-s", "0"], "--idle-timeout-s"),
        (&["--request-timeout-s", "nan"], "--request-timeout-s"),
        (&["--max-connections", "0"], "--max-connections"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_strata"))
            .args(["serve", "--checkpoint"])
            .arg(&ckpt)
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
    }
}
