//! The HTTP routes and one websocket session: the openpi protocol loop (see [`crate::server`]),
//! with the per-connection limits of issue 13 — request and idle timeouts, keep-alive pings,
//! a bounded write buffer, the shared request budget, the bounded model queue — and the drain
//! on shutdown (a request being answered finishes; then a close frame).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Extension, Router};
use strata_vla::Route;
use tokio::sync::watch;

use crate::episode::{Episode, EpisodeKey};
use crate::error::RequestError;
use crate::inference::{Busy, InferenceThread};
use crate::limits::{BufferBudget, ConnMeter};
use crate::metrics::{wants_prometheus, Gauges, Metrics};
use crate::msgpack::{decode, encode, Limits, Value};
use crate::server::ServeOptions;

/// What the routes share.
pub(crate) struct AppState {
    pub inference: InferenceThread,
    /// The metadata frame sent on connect, encoded once.
    pub metadata: Vec<u8>,
    pub options: ServeOptions,
    pub metrics: Mutex<Metrics>,
    pub budget: Arc<BufferBudget>,
    /// The `--max-connections` slots; each TCP connection holds one until it closes.
    pub slots: Arc<tokio::sync::Semaphore>,
    /// Turns true on the first shutdown signal.
    pub draining: watch::Receiver<bool>,
}

impl AppState {
    fn metrics(&self) -> std::sync::MutexGuard<'_, Metrics> {
        self.metrics.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn gauges(&self) -> Gauges {
        Gauges {
            queued_requests: self.inference.waiting(),
            buffered_bytes: self.budget.held(),
            tcp_connections: self.options.max_connections - self.slots.available_permits(),
            max_connections: self.options.max_connections,
            max_buffered_bytes: self.budget.limit(),
            max_queued_requests: self.options.max_queued_requests,
        }
    }
}

/// Bytes tungstenite may buffer for sending before a write fails. Replies are a few KiB; the
/// bound is what a client that never reads (a ping flood whose pongs pile up) can cost.
pub(crate) const WRITE_BUFFER: usize = 64 << 10;
pub(crate) const MAX_WRITE_BUFFER: usize = 1 << 20;

/// The router (`/` websocket, `/healthz`, `/metrics`).
pub(crate) fn app(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/", get(ws_handler))
        .route("/healthz", get(|| async { "OK\n" }))
        .route("/metrics", get(metrics))
        .with_state(state)
}

async fn metrics(State(state): State<Arc<AppState>>, uri: Uri, headers: HeaderMap) -> Response {
    let gauges = state.gauges();
    match wants_prometheus(&uri, &headers) {
        Ok(true) => (
            [(
                axum::http::header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            state.metrics().prometheus(&gauges),
        )
            .into_response(),
        Ok(false) => axum::Json(state.metrics().json(&gauges)).into_response(),
        Err(msg) => (StatusCode::BAD_REQUEST, format!("{msg}\n")).into_response(),
    }
}

async fn ws_handler(
    ws: WebSocketUpgrade,
    headers: HeaderMap,
    State(state): State<Arc<AppState>>,
    Extension(meter): Extension<Arc<ConnMeter>>,
) -> Response {
    if let Some(key) = &state.options.api_key {
        let given = headers.get("authorization").map(|v| v.as_bytes());
        if !same_key(given, key) {
            tracing::warn!(event = "refused", reason = "missing or wrong api key");
            return (
                StatusCode::UNAUTHORIZED,
                "missing or wrong Authorization: Api-Key\n",
            )
                .into_response();
        }
    }
    if let Err(msg) = origin_allowed(&headers, &state.options.allowed_origins) {
        tracing::warn!(event = "refused", reason = %msg);
        return (StatusCode::FORBIDDEN, format!("{msg}\n")).into_response();
    }
    if *state.draining.borrow() {
        return (StatusCode::SERVICE_UNAVAILABLE, "server is shutting down\n").into_response();
    }
    let hard = state.options.transport_limit();
    ws.max_message_size(hard)
        .max_frame_size(hard)
        .write_buffer_size(WRITE_BUFFER)
        .max_write_buffer_size(MAX_WRITE_BUFFER)
        .on_upgrade(move |socket| connection(socket, state, meter))
}

/// Browsers send `Origin` on every websocket handshake and let any page open one to
/// `ws://127.0.0.1` (and cannot add an `Authorization` header), so a page could drive a robot
/// through a keyless server; robot clients (openpi-client's `websockets`, tungstenite) send no
/// `Origin`. So a handshake that carries one is refused unless `--allow-origin` lists it.
fn origin_allowed(headers: &HeaderMap, allowed: &[String]) -> Result<(), String> {
    let Some(origin) = headers.get(axum::http::header::ORIGIN) else {
        return Ok(());
    };
    let origin = String::from_utf8_lossy(origin.as_bytes());
    if allowed.iter().any(|a| a == "*" || *a == origin) {
        return Ok(());
    }
    Err(format!(
        "websocket from origin {origin:?} refused: browsers send an Origin, robot clients do \
         not (allow it with --allow-origin {origin})"
    ))
}

async fn connection(socket: WebSocket, state: Arc<AppState>, meter: Arc<ConnMeter>) {
    {
        let mut m = state.metrics();
        m.connections += 1;
        m.open_connections += 1;
    }
    tracing::info!(event = "connected");
    let ended = Session::new(socket, &state, &meter).run().await;
    state.metrics().open_connections -= 1;
    tracing::info!(event = "disconnected", reason = ended.reason());
}

/// Why a session ended.
enum Ended {
    ClientClosed,
    Draining,
    Idle,
    Stalled,
    /// A reply could not be written in time (the client stopped reading) or at all.
    WriteFailed,
}

impl Ended {
    fn reason(&self) -> &'static str {
        match self {
            Ended::ClientClosed => "client closed",
            Ended::Draining => "server shutting down",
            Ended::Idle => "idle timeout",
            Ended::Stalled => "request timeout",
            Ended::WriteFailed => "write failed or timed out",
        }
    }
}

struct Session<'a> {
    socket: WebSocket,
    state: &'a AppState,
    meter: &'a ConnMeter,
    /// The episode being served (taken while its request runs).
    episode: Option<Episode>,
    /// Its `episode_id`, when the client names episodes.
    episode_id: Option<Value>,
    /// Episode boundaries on this connection without an id (`{"reset": true}`).
    resets: u64,
    prev_total_ms: Option<f64>,
    last_ping: Instant,
}

impl<'a> Session<'a> {
    fn new(socket: WebSocket, state: &'a AppState, meter: &'a ConnMeter) -> Self {
        Self {
            socket,
            state,
            meter,
            episode: Some(state.inference.new_episode(EpisodeKey::Unnamed(0))),
            episode_id: None,
            resets: 0,
            prev_total_ms: None,
            last_ping: Instant::now(),
        }
    }

    fn options(&self) -> &ServeOptions {
        &self.state.options
    }

    async fn run(mut self) -> Ended {
        if self
            .send(Message::Binary(self.state.metadata.clone().into()))
            .await
            .is_err()
        {
            return Ended::WriteFailed;
        }
        let mut draining = self.state.draining.clone();
        let mut ticker = tokio::time::interval(self.options().check_period());
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            let msg = tokio::select! {
                biased;
                _ = crate::transport::until(&mut draining, |d| *d) => {
                    self.close(1001, "server shutting down").await;
                    return Ended::Draining;
                }
                m = self.socket.recv() => m,
                _ = ticker.tick() => {
                    if let Some(ended) = self.check_timeouts().await {
                        return ended;
                    }
                    continue;
                }
            };
            let Some(Ok(msg)) = msg else {
                return Ended::ClientClosed;
            };
            let reply = self.handle(msg).await;
            if let Some(reply) = reply {
                if let Err(ended) = self.send(reply).await {
                    return ended;
                }
            }
            self.meter.release();
        }
    }

    /// Closes connections whose request stopped arriving or whose peer went silent; keeps
    /// live ones alive with pings (clients answer them without the application's help, so an
    /// openpi client that pauses between episodes is never closed).
    async fn check_timeouts(&mut self) -> Option<Ended> {
        let (request_timeout, idle_timeout) =
            (self.options().request_timeout, self.options().idle_timeout);
        if let Some(t) = self.meter.arriving_for() {
            if t > request_timeout {
                let why = format!(
                    "request not completed within {} s (--request-timeout-s)",
                    request_timeout.as_secs_f64()
                );
                tracing::warn!(event = "closing", reason = %why);
                self.close(1008, &why).await;
                self.state.metrics().timed_out += 1;
                return Some(Ended::Stalled);
            }
        }
        let silent = self.meter.silent_for();
        if silent > idle_timeout {
            let why = format!(
                "no frame for {} s (--idle-timeout-s)",
                idle_timeout.as_secs_f64()
            );
            tracing::info!(event = "closing", reason = %why);
            self.close(1001, &why).await;
            self.state.metrics().timed_out += 1;
            return Some(Ended::Idle);
        }
        let ping_every = idle_timeout / 3;
        if silent >= ping_every && self.last_ping.elapsed() >= ping_every {
            self.last_ping = Instant::now();
            if self.send(Message::Ping(Vec::new().into())).await.is_err() {
                return Some(Ended::WriteFailed);
            }
        }
        None
    }

    /// One frame from the client → the frame to answer with (None for control frames).
    async fn handle(&mut self, msg: Message) -> Option<Message> {
        let start = Instant::now();
        match self.answer(msg, start).await {
            Ok(reply) => reply,
            Err(e) => Some(self.error(e)),
        }
    }

    /// The steps of one request, each of which may end it with the client's error reply.
    async fn answer(
        &mut self,
        msg: Message,
        start: Instant,
    ) -> Result<Option<Message>, RequestError> {
        let Some(bytes) = self.request_bytes(msg)? else {
            return Ok(None);
        };
        let obs = decode_request(bytes, self.options().max_frame_bytes).await?;
        if self.episode_boundary(&obs) {
            return binary(&Value::map([("reset", Value::Bool(true))])).map(Some);
        }
        let (entries, infer_ms) = self.infer(obs).await?;
        self.reply(entries, start, infer_ms).map(Some)
    }

    /// A request's bytes: a binary frame within `--max-frame-mb` (None: a control frame, which
    /// needs no answer).
    fn request_bytes(&self, msg: Message) -> Result<Option<Bytes>, RequestError> {
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => return Err(RequestError::TextFrame),
            // Pings are answered by tungstenite; pongs and closes need nothing here.
            _ => return Ok(None),
        };
        let max = self.options().max_frame_bytes;
        if bytes.len() > max {
            return Err(RequestError::FrameTooLarge {
                len: bytes.len(),
                max,
            });
        }
        Ok(Some(bytes))
    }

    /// Episode boundaries: an explicit `{"reset": true}` (answered by itself: returns true), or
    /// a new `episode_id` (a fresh episode, and the request goes on). Both start a new episode:
    /// a fresh cache, and noise seeded from the id or from the count of resets.
    fn episode_boundary(&mut self, obs: &Value) -> bool {
        if obs.get("reset").and_then(Value::as_bool) == Some(true) {
            self.resets += 1;
            let key = EpisodeKey::Unnamed(self.resets);
            self.episode = Some(self.state.inference.new_episode(key));
            self.episode_id = None;
            return true;
        }
        if let Some(id) = obs.get("episode_id") {
            if self.episode_id.as_ref() != Some(id) {
                self.episode = Some(self.state.inference.new_episode(EpisodeKey::Id(id)));
                self.episode_id = Some(id.clone());
            }
        }
        false
    }

    /// The key the current episode was made with (also what replaces a lost one).
    fn episode_key(&self) -> EpisodeKey<'_> {
        match &self.episode_id {
            Some(id) => EpisodeKey::Id(id),
            None => EpisodeKey::Unnamed(self.resets),
        }
    }

    /// Runs the policy on the inference thread with this connection's episode (refused at once
    /// when the queue is full); the reply's entries and the milliseconds it took.
    async fn infer(&mut self, obs: Value) -> Result<(Vec<(String, Value)>, f64), RequestError> {
        let episode = match self.episode.take() {
            Some(e) => e,
            None => self.state.inference.new_episode(self.episode_key()),
        };
        let infer_start = Instant::now();
        let rx = match self.state.inference.submit(obs, episode) {
            Ok(rx) => rx,
            Err((Busy { max_queued }, episode)) => {
                self.episode = Some(episode);
                self.state.metrics().busy_requests += 1;
                return Err(RequestError::Busy { max_queued });
            }
        };
        let (result, episode) = match rx.await {
            Ok(outcome) => outcome,
            Err(_) => (
                Err(RequestError::Internal(
                    "the inference thread stopped".into(),
                )),
                self.state.inference.new_episode(self.episode_key()),
            ),
        };
        self.episode = Some(episode);
        let infer_ms = infer_start.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(Value::Map(entries)) => Ok((entries, infer_ms)),
            Ok(other) => Err(RequestError::Internal(format!(
                "reply is {}",
                other.type_name()
            ))),
            Err(e) => {
                tracing::warn!(event = "bad request", error = %e);
                Err(e)
            }
        }
    }

    /// The reply frame: the policy's entries plus openpi's `server_timing`, recorded in the
    /// metrics.
    fn reply(
        &mut self,
        mut entries: Vec<(String, Value)>,
        start: Instant,
        infer_ms: f64,
    ) -> Result<Message, RequestError> {
        let mut timing = vec![("infer_ms".to_string(), Value::Float(infer_ms))];
        if let Some(p) = self.prev_total_ms {
            timing.push(("prev_total_ms".to_string(), Value::Float(p)));
        }
        entries.push(("server_timing".into(), Value::Map(timing)));
        let reply = Value::Map(entries);
        let route = reply
            .get("strata")
            .and_then(|s| s.get("route"))
            .and_then(Value::as_str)
            .and_then(Route::from_name);
        let frame = binary(&reply)?;
        // openpi's `prev_total_ms` is the previous request's receipt-to-reply time.
        let total = start.elapsed().as_secs_f64() * 1e3;
        self.prev_total_ms = Some(total);
        let mut m = self.state.metrics();
        m.record(total, route);
        if m.requests.is_multiple_of(100) {
            tracing::info!(event = "metrics", metrics = %m.json(&self.state.gauges()));
        }
        Ok(frame)
    }

    /// An error reply (openpi-client raises text frames as `RuntimeError`), counted.
    fn error(&self, e: RequestError) -> Message {
        let mut m = self.state.metrics();
        m.errors += 1;
        if matches!(e, RequestError::NonFiniteActions { .. }) {
            m.non_finite_actions += 1;
        }
        Message::Text(e.to_string().into())
    }

    /// Sends one frame within the request timeout: a client that stops reading its replies
    /// cannot hold the session (or the server's memory) forever.
    async fn send(&mut self, msg: Message) -> Result<(), Ended> {
        let limit = self.options().request_timeout;
        match tokio::time::timeout(limit, self.socket.send(msg)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) => Err(Ended::WriteFailed),
            Err(_) => {
                self.state.metrics().timed_out += 1;
                Err(Ended::WriteFailed)
            }
        }
    }

    async fn close(&mut self, code: u16, reason: &str) {
        let frame = CloseFrame {
            code,
            reason: reason.chars().take(120).collect::<String>().into(),
        };
        let _ = tokio::time::timeout(
            Duration::from_secs(1),
            self.socket.send(Message::Close(Some(frame))),
        )
        .await;
    }
}

/// The observation, decoded off the async workers (decoding a large frame is CPU work).
async fn decode_request(bytes: Bytes, max_bytes: usize) -> Result<Value, RequestError> {
    let limits = Limits {
        max_bytes,
        ..Limits::default()
    };
    match tokio::task::spawn_blocking(move || decode(&bytes, &limits)).await {
        Ok(decoded) => decoded.map_err(RequestError::Malformed),
        Err(e) => Err(RequestError::Internal(e.to_string())),
    }
}

/// `reply` as a binary frame.
fn binary(reply: &Value) -> Result<Message, RequestError> {
    let bytes = encode(reply).map_err(|e| RequestError::Internal(format!("reply: {e}")))?;
    Ok(Message::Binary(bytes.into()))
}

/// Whether an `Authorization` header is `Api-Key KEY`, compared in constant time for a given
/// length, so response timing does not reveal how much of a guess was right (issue 13).
fn same_key(given: Option<&[u8]>, key: &str) -> bool {
    let want = format!("Api-Key {key}");
    let (want, given) = (want.as_bytes(), given.unwrap_or_default());
    let mut diff = u8::from(want.len() != given.len());
    for (i, &w) in want.iter().enumerate() {
        diff |= w ^ given.get(i).copied().unwrap_or(!w);
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::{origin_allowed, same_key};
    use axum::http::HeaderMap;

    #[test]
    fn api_keys_match_exactly() {
        assert!(same_key(Some(b"Api-Key s3cret"), "s3cret"));
        for wrong in [
            &b"Api-Key s3cres"[..],
            b"Api-Key s3cre",
            b"Api-Key s3cret!",
            b"",
            b"s3cret",
        ] {
            assert!(!same_key(Some(wrong), "s3cret"), "{wrong:?}");
        }
        assert!(!same_key(None, "s3cret"));
    }

    #[test]
    fn only_listed_origins_pass() {
        let mut h = HeaderMap::new();
        assert!(
            origin_allowed(&h, &[]).is_ok(),
            "robot clients send no Origin"
        );
        h.insert("origin", "http://evil.example".parse().unwrap());
        let err = origin_allowed(&h, &[]).unwrap_err();
        assert!(err.contains("http://evil.example") && err.contains("--allow-origin"));
        assert!(origin_allowed(&h, &["http://evil.example".into()]).is_ok());
        assert!(origin_allowed(&h, &["http://other".into()]).is_err());
        assert!(origin_allowed(&h, &["*".into()]).is_ok());
    }
}
