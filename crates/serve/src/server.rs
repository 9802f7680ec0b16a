//! `strata serve`: an openpi-compatible websocket policy server (drop-in for openpi's
//! `scripts/serve_policy.py` / `serving/websocket_policy_server.py`).
//!
//! Protocol as openpi speaks it: a plain websocket; on connect the server sends one binary
//! msgpack frame with the policy metadata; every request is a binary msgpack map (an
//! observation) and every reply a binary msgpack map with the policy outputs plus
//! `server_timing.infer_ms` (and `prev_total_ms` from the second request on) and
//! `policy_timing.infer_ms`. StrataVLA's telemetry rides along under `strata`, which openpi
//! clients ignore. `GET /healthz` answers 200; `GET /metrics` answers JSON counters, or
//! Prometheus' text format (`?format=prometheus`, or an `Accept: text/plain` scrape).
//!
//! Unlike openpi, a bad request does not end the connection: the client gets a text frame that
//! says what is wrong (openpi-client raises it as `RuntimeError`) and can send the next request.
//! Model calls are serialised (one model, one lock); each connection keeps its own geometry
//! cache, reset when the connection opens, on an explicit `{"reset": true}` message and when
//! the observation's `episode_id` changes.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use strata_models::pi0::{FlowMatchingSampler, Pi0};
use strata_models::processing::{
    preprocess_cameras, CameraFrames, DeltaActions, ProcessingRecord, PromptTokenizer,
    StateActionProcessor,
};
use strata_vla::{GeometryCache, GeometryEncoder, Route, StrataPolicy};

pub use crate::checkpoint::CheckpointOptions;
use crate::checkpoint::{find_tokenizer, load_stats, prompt_limit, resolve_delta};
use crate::msgpack::{decode, encode, DType as NpType, Limits, NdArray, Value};

/// How a robot's observation keys map onto π0's camera slots, state and prompt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotProfile {
    pub name: String,
    /// Observation key → slot (`base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb`); slots
    /// without a key are masked.
    pub images: Vec<(String, String)>,
    pub state: String,
    pub prompt: String,
    /// Actions are truncated to this many dims.
    pub action_dim: usize,
    /// The first N action dims are predicted relative to the state (openpi's `DeltaActions`
    /// mask `make_bool_mask(N)`): training subtracts `state[..N]` from the targets before
    /// normalizing, serving adds it back after unnormalizing (`AbsoluteActions`). A checkpoint
    /// that records its own choice (`strata_processing.json` from `strata train`, or lerobot's
    /// `relative_actions_processor` step) overrides this; it applies to checkpoints that record
    /// nothing, i.e. openpi's. Default 0 (absolute actions).
    #[serde(default)]
    pub delta_action_dims: usize,
}

impl RobotProfile {
    /// openpi's LIBERO example (`examples/libero/main.py`, `policies/libero_policy.py`).
    pub fn libero() -> Self {
        Self {
            name: "libero".into(),
            images: vec![
                ("observation/image".into(), "base_0_rgb".into()),
                ("observation/wrist_image".into(), "left_wrist_0_rgb".into()),
            ],
            state: "observation/state".into(),
            prompt: "prompt".into(),
            action_dim: 7,
            // openpi's `pi0_libero` / `pi0_fast_libero` train with `extra_delta_transform=True`
            // (`src/openpi/training/config.py`): `make_bool_mask(6, -1)`, the gripper absolute.
            delta_action_dims: 6,
        }
    }

    /// `libero`, or a JSON file holding a profile.
    pub fn load(name_or_path: &str) -> anyhow::Result<Self> {
        if name_or_path == "libero" {
            return Ok(Self::libero());
        }
        let text = std::fs::read_to_string(name_or_path).map_err(|e| {
            anyhow::anyhow!("robot profile {name_or_path}: {e} (known: libero, or a JSON file)")
        })?;
        let p: Self = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("robot profile {name_or_path}: {e}"))?;
        for (key, slot) in &p.images {
            if !strata_models::processing::IMAGE_KEYS.contains(&slot.as_str()) {
                anyhow::bail!("robot profile {name_or_path}: {key} maps to unknown slot {slot:?}");
            }
        }
        if p.delta_action_dims > p.action_dim {
            anyhow::bail!(
                "robot profile {name_or_path}: delta_action_dims {} exceeds action_dim {}",
                p.delta_action_dims,
                p.action_dim
            );
        }
        Ok(p)
    }
}

/// What is served: StrataVLA, or plain π0 (a checkpoint without `strata_config.json`).
enum Model {
    Strata(Box<StrataPolicy<GeometryEncoder>>),
    Pi0(Box<Pi0>),
}

impl Model {
    fn pi0(&self) -> &Pi0 {
        match self {
            Model::Strata(p) => p.pi0(),
            Model::Pi0(p) => p,
        }
    }
}

/// The model and everything around it that one request needs.
pub struct Runner {
    policy: Model,
    tokenizer: PromptTokenizer,
    processor: StateActionProcessor,
    sampler: FlowMatchingSampler,
    profile: RobotProfile,
    default_prompt: Option<String>,
}

fn bad(msg: impl Into<String>) -> String {
    msg.into()
}

impl Runner {
    /// A checkpoint folder served on the CPU in f32 (see [`Self::open`]).
    pub fn from_checkpoint(
        dir: &Path,
        vggt: Option<&Path>,
        profile: RobotProfile,
    ) -> anyhow::Result<Self> {
        Self::from_checkpoint_on(dir, vggt, profile, DType::F32, &Device::Cpu)
    }

    /// [`Self::from_checkpoint`] with the weights in `dtype` on `device`.
    pub fn from_checkpoint_on(
        dir: &Path,
        vggt: Option<&Path>,
        profile: RobotProfile,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let options = CheckpointOptions {
            vggt: vggt.map(Path::to_path_buf),
            dtype,
            device: device.clone(),
            ..CheckpointOptions::default()
        };
        Self::open(dir, profile, &options)
    }

    /// A checkpoint folder as strata, openpi or lerobot writes it: StrataVLA when it holds
    /// `strata_config.json`, plain π0 otherwise; the stats from openpi's `norm_stats.json` or
    /// lerobot's processor files; the prompt limit and delta actions from what the checkpoint
    /// records (see [`RobotProfile::delta_action_dims`]). Requests are decoded and preprocessed
    /// on the host; the models move their inputs, and the actions come back.
    pub fn open(
        dir: &Path,
        profile: RobotProfile,
        options: &CheckpointOptions,
    ) -> anyhow::Result<Self> {
        // The files around the weights first: their errors come before a long weight load.
        let record = ProcessingRecord::read(dir)?;
        let stats = load_stats(dir)?;
        let lerobot = stats.lerobot();
        let max_token_len = prompt_limit(dir, record.as_ref(), lerobot)?;
        let tokenizer_path = find_tokenizer(
            dir,
            options.tokenizer.as_deref(),
            lerobot.and_then(|l| l.tokenizer_name.as_deref()),
        )?;
        let tokenizer = PromptTokenizer::from_file(&tokenizer_path, max_token_len)?;
        let delta = resolve_delta(dir, &profile, record.as_ref(), lerobot);

        let vggt = options.vggt.clone().unwrap_or_else(|| dir.join("vggt"));
        let (dtype, device) = (options.dtype, &options.device);
        check_finite_weights(dir, &vggt)?;
        let policy = if dir.join(strata_vla::policy::STRATA_CONFIG_FILE).is_file() {
            Model::Strata(Box::new(StrataPolicy::from_pretrained(
                dir, &vggt, dtype, device,
            )?))
        } else {
            Model::Pi0(Box::new(Pi0::from_pretrained(dir, dtype, device)?))
        };
        let processor = stats
            .processor(dir, policy.pi0().config().max_state_dim, &profile)?
            .with_delta_actions(Some(delta))
            .map_err(|e| anyhow::anyhow!("robot profile {}: {e}", profile.name))?;
        tracing::info!(
            event = "checkpoint",
            dir = %dir.display(),
            stats = %stats.source(dir),
            tokenizer = %tokenizer_path.display(),
            max_token_len,
        );
        Ok(Self {
            policy,
            tokenizer,
            processor,
            sampler: FlowMatchingSampler::new(0),
            profile,
            default_prompt: options.default_prompt.clone(),
        })
    }

    /// The prompt token limit the checkpoint was trained with.
    pub fn max_token_len(&self) -> usize {
        self.tokenizer.max_len()
    }

    pub fn new_cache(&self) -> GeometryCache {
        match &self.policy {
            Model::Strata(p) => p.new_cache(),
            Model::Pi0(_) => GeometryCache::new(1),
        }
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let c = self.policy.pi0().config();
        let (name, layers) = match &self.policy {
            Model::Strata(p) => ("strata", p.config().layers.clone()),
            Model::Pi0(_) => ("pi0", Vec::new()),
        };
        Value::map([
            ("policy", Value::String(name.into())),
            ("robot_profile", Value::String(self.profile.name.clone())),
            ("action_horizon", Value::Int(c.chunk_size as i64)),
            ("action_dim", Value::Int(self.profile.action_dim as i64)),
            (
                "image_keys",
                Value::Array(
                    self.profile
                        .images
                        .iter()
                        .map(|(k, _)| Value::String(k.clone()))
                        .collect(),
                ),
            ),
            (
                "geometry_adapter_layers",
                Value::Array(layers.iter().map(|&l| Value::Int(l as i64)).collect()),
            ),
            ("max_token_len", Value::Int(self.tokenizer.max_len() as i64)),
            (
                // Action dims the server adds the observation's state to (openpi AbsoluteActions).
                "delta_action_indices",
                Value::Array(
                    self.processor
                        .delta_actions()
                        .map(DeltaActions::indices)
                        .unwrap_or_default()
                        .into_iter()
                        .map(|i| Value::Int(i as i64))
                        .collect(),
                ),
            ),
        ])
    }

    fn frame(&self, obs: &Value, key: &str) -> Result<Tensor, String> {
        let v = obs
            .get(key)
            .ok_or_else(|| bad(format!("missing key {key:?}")))?;
        let a = v.as_ndarray().ok_or_else(|| {
            bad(format!(
                "{key}: expected a uint8 [H, W, 3] array, got {}",
                v.type_name()
            ))
        })?;
        if a.dtype() != NpType::U8
            || a.ndim() != 3
            || a.shape()[2] != 3
            || a.shape()[0] == 0
            || a.shape()[1] == 0
        {
            return Err(bad(format!(
                "{key}: expected a uint8 [H, W, 3] array, got {} {:?}",
                a.dtype(),
                a.shape()
            )));
        }
        let (h, w) = (a.shape()[0], a.shape()[1]);
        Tensor::from_vec(a.data().to_vec(), (h, w, 3), &Device::Cpu).map_err(|e| e.to_string())
    }

    /// One request: observation map → reply map (without the server timing).
    pub fn infer(&mut self, cache: &mut GeometryCache, obs: &Value) -> Result<Value, String> {
        if obs.as_map().is_none() {
            return Err(bad(format!(
                "a request must be a map (an observation), got {}",
                obs.type_name()
            )));
        }
        let t0 = Instant::now();
        let mut cams = CameraFrames::default();
        let mut raw = [None, None, None];
        for (key, slot) in &self.profile.images {
            let f = self.frame(obs, key)?;
            let i = strata_models::processing::IMAGE_KEYS
                .iter()
                .position(|s| s == slot)
                .expect("validated slot");
            match i {
                0 => cams.base_0_rgb = Some(f.clone()),
                1 => cams.left_wrist_0_rgb = Some(f.clone()),
                _ => cams.right_wrist_0_rgb = Some(f.clone()),
            }
            raw[i] = Some(f);
        }
        let key = &self.profile.state;
        let sv = obs
            .get(key)
            .ok_or_else(|| bad(format!("missing key {key:?}")))?;
        let sa = sv.as_ndarray().ok_or_else(|| {
            bad(format!(
                "{key}: expected a 1-D numeric array, got {}",
                sv.type_name()
            ))
        })?;
        if sa.ndim() != 1 || sa.dtype() == NpType::Bool {
            return Err(bad(format!(
                "{key}: expected a 1-D numeric array, got {} {:?}",
                sa.dtype(),
                sa.shape()
            )));
        }
        let raw_state = sa.to_f32_vec();
        if raw_state.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("{key}: contains NaN or infinite values")));
        }
        let key = &self.profile.prompt;
        // openpi's `InjectDefaultPrompt`: the default only stands in for a missing prompt.
        let prompt = match obs.get(key) {
            Some(v) => v
                .as_str()
                .ok_or_else(|| bad(format!("{key}: expected a string")))?,
            None => self.default_prompt.as_deref().ok_or_else(|| {
                bad(format!(
                    "missing key {key:?} (the server has no --default-prompt)"
                ))
            })?,
        };
        let cfg = self.policy.pi0().config().clone();
        let state = self
            .processor
            .prepare_state(&raw_state)
            .map_err(|e| e.to_string())?;
        let state = Tensor::from_vec(state, (1, cfg.max_state_dim), &Device::Cpu)
            .map_err(|e| e.to_string())?;
        let tokens = self.tokenizer.tokenize(prompt).map_err(|e| e.to_string())?;
        let (ids, mask) = tokens.to_tensors(&Device::Cpu).map_err(|e| e.to_string())?;
        let s = cfg.vision.image_size;
        let pre = preprocess_cameras(&cams, (s, s)).map_err(|e| e.to_string())?;
        let run =
            || -> strata_models::Result<(Tensor, Option<strata_vla::policy::StepTelemetry>)> {
                let inputs = pre.to_inputs(ids.unsqueeze(0)?, mask.unsqueeze(0)?, state)?;
                let black = Tensor::zeros((8, 8, 3), DType::U8, &Device::Cpu)?;
                let views: Vec<Tensor> = raw
                    .iter()
                    .map(|f| f.clone().unwrap_or_else(|| black.clone()))
                    .collect();
                let noise = self
                    .sampler
                    .noise(&[1, cfg.chunk_size, cfg.max_action_dim], &Device::Cpu)?;
                let (actions, telemetry) = match &self.policy {
                    Model::Strata(p) => {
                        let out = p.step_with(cache, &inputs, &views, &noise)?;
                        (out.actions, Some(out.telemetry))
                    }
                    Model::Pi0(p) => (p.sample_actions(&inputs, &noise, None)?.actions, None),
                };
                let actions = self
                    .processor
                    .robot_actions(&actions.squeeze(0)?.to_device(&Device::Cpu)?, &raw_state)?;
                Ok((actions, telemetry))
            };
        let (actions, tel) = run().map_err(|e| e.to_string())?;
        let (chunk, dim) = actions.dims2().map_err(|e| e.to_string())?;
        let flat: Vec<f32> = actions
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(|e| e.to_string())?;
        if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
            // Never send a non-finite action to the arm (issue 13): the client raises on the
            // error frame instead.
            let bad = flat.iter().filter(|v| !v.is_finite()).count();
            return Err(format!(
                "{NON_FINITE_ACTIONS}: {bad} of {} values, first {} at [step {}, dim {}]; no \
                 actions sent (check the checkpoint's weights and action statistics)",
                flat.len(),
                flat[i],
                i / dim.max(1),
                i % dim.max(1)
            ));
        }
        let actions = NdArray::from_f32(&[chunk, dim], &flat).map_err(|e| e.to_string())?;
        let mut reply = vec![
            ("actions".to_string(), Value::NdArray(actions)),
            (
                "policy_timing".to_string(),
                Value::map([("infer_ms", Value::Float(t0.elapsed().as_secs_f64() * 1e3))]),
            ),
        ];
        if let Some(tel) = tel {
            reply.push(("strata".into(), strata_telemetry(&tel, cache.stats())));
        }
        Ok(Value::Map(reply))
    }
}

/// StrataVLA's per-request extras (α, route, per-stage latency, cache counters).
fn strata_telemetry(tel: &strata_vla::policy::StepTelemetry, st: &strata_vla::CacheStats) -> Value {
    let l = &tel.latency_ms;
    let route = match tel.route {
        Route::Bypass => "bypass",
        Route::Hit => "hit",
        Route::Miss => "miss",
    };
    let ms = |v: f64| Value::Float(v);
    let n = |v: u64| Value::Int(v as i64);
    Value::map([
        ("alpha", Value::Float(tel.alpha as f64)),
        ("route", Value::String(route.into())),
        (
            "latency_ms",
            Value::map([
                ("vision", ms(l.vision)),
                ("router", ms(l.router)),
                ("geometry", ms(l.geometry)),
                ("prefix", ms(l.prefix)),
                ("denoise", ms(l.denoise)),
            ]),
        ),
        (
            "cache",
            Value::map([
                ("steps", n(st.steps)),
                ("hits", n(st.hits)),
                ("writes", n(st.writes)),
                ("router_skips", n(st.router_skips)),
                ("peak_entries", n(st.peak_entries as u64)),
            ]),
        ),
    ])
}

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub host: String,
    pub port: u16,
    /// When set, connections must send `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// Largest request accepted; larger frames get a text error (the connection stays open).
    pub max_frame_bytes: usize,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_frame_bytes: 16 << 20,
        }
    }
}

/// Refuses NaN / ±inf weights at load, in the policy's checkpoint and (for StrataVLA) VGGT's,
/// naming the tensor: served, they would put NaN actions on the arm (issue 13).
fn check_finite_weights(dir: &Path, vggt: &Path) -> anyhow::Result<()> {
    strata_models::checkpoint::Checkpoint::open(dir)?.check_finite()?;
    if dir.join(strata_vla::policy::STRATA_CONFIG_FILE).is_file() && vggt.exists() {
        strata_models::checkpoint::Checkpoint::open(vggt)?.check_finite()?;
    }
    Ok(())
}

/// How an error reply for non-finite actions begins (counted apart in `/metrics`).
pub const NON_FINITE_ACTIONS: &str = "the policy produced non-finite actions";

/// Request counters and recent latencies for `/metrics` and the periodic log line.
#[derive(Default)]
struct Metrics {
    connections: u64,
    open_connections: u64,
    requests: u64,
    errors: u64,
    /// Requests refused because the actions were NaN / ±inf (also counted in `errors`).
    non_finite_actions: u64,
    routes: [u64; 3],
    latencies_ms: VecDeque<f64>,
    /// Over all requests (the quantiles cover the last [`Self::WINDOW`]).
    latency_sum_ms: f64,
}

impl Metrics {
    const WINDOW: usize = 1000;

    fn record(&mut self, ms: f64, route: Option<&str>) {
        self.requests += 1;
        self.latency_sum_ms += ms;
        if self.latencies_ms.len() == Self::WINDOW {
            self.latencies_ms.pop_front();
        }
        self.latencies_ms.push_back(ms);
        match route {
            Some("bypass") => self.routes[0] += 1,
            Some("hit") => self.routes[1] += 1,
            Some("miss") => self.routes[2] += 1,
            _ => {}
        }
    }

    fn percentile(&self, p: f64) -> Option<f64> {
        let mut v: Vec<f64> = self.latencies_ms.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[((v.len() - 1) as f64 * p).round() as usize])
    }

    fn json(&self) -> serde_json::Value {
        let served = self.routes.iter().sum::<u64>().max(1) as f64;
        serde_json::json!({
            "connections": self.connections,
            "requests": self.requests,
            "errors": self.errors,
            "non_finite_actions": self.non_finite_actions,
            "latency_ms": {"p50": self.percentile(0.5), "p90": self.percentile(0.9), "p99": self.percentile(0.99)},
            "routes": {"bypass": self.routes[0], "hit": self.routes[1], "miss": self.routes[2]},
            "hit_rate": self.routes[1] as f64 / served,
            "skip_rate": (self.routes[0] + self.routes[1]) as f64 / served,
        })
    }

    /// The same numbers in Prometheus' text exposition format (version 0.0.4): counters end in
    /// `_total`, latency is a summary in seconds over the recent window.
    fn prometheus(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let mut family = |name: &str, kind: &str, help: &str, samples: &[(String, f64)]| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
            for (labels, v) in samples {
                let _ = writeln!(out, "{name}{labels} {v}");
            }
        };
        let one = |v: f64| [(String::new(), v)];
        family(
            "strata_connections_total",
            "counter",
            "Websocket connections accepted.",
            &one(self.connections as f64),
        );
        family(
            "strata_connections_open",
            "gauge",
            "Websocket connections open now.",
            &one(self.open_connections as f64),
        );
        family(
            "strata_requests_total",
            "counter",
            "Inference requests answered with actions.",
            &one(self.requests as f64),
        );
        family(
            "strata_request_errors_total",
            "counter",
            "Requests answered with an error message.",
            &one(self.errors as f64),
        );
        family(
            "strata_non_finite_actions_total",
            "counter",
            "Requests refused because the policy's actions were NaN or infinite.",
            &one(self.non_finite_actions as f64),
        );
        let routes = ["bypass", "hit", "miss"]
            .iter()
            .zip(self.routes)
            .map(|(r, n)| (format!("{{route=\"{r}\"}}"), n as f64))
            .collect::<Vec<_>>();
        family(
            "strata_geometry_routes_total",
            "counter",
            "StrataVLA requests by geometry route (bypass, cache hit, miss).",
            &routes,
        );
        let mut latency: Vec<(String, f64)> = [0.5, 0.9, 0.99]
            .iter()
            .filter_map(|&q| {
                self.percentile(q)
                    .map(|ms| (format!("{{quantile=\"{q}\"}}"), ms / 1e3))
            })
            .collect();
        latency.push(("_sum".into(), self.latency_sum_ms / 1e3));
        latency.push(("_count".into(), self.requests as f64));
        // `_sum` / `_count` are suffixes of the metric name, not labels.
        let _ = writeln!(
            out,
            "# HELP strata_request_duration_seconds Request time from receipt to reply sent (quantiles over the last {} requests).\n# TYPE strata_request_duration_seconds summary",
            Self::WINDOW
        );
        for (suffix, v) in latency {
            let (name, labels) = match suffix.strip_prefix('_') {
                Some(s) => (
                    format!("strata_request_duration_seconds_{s}"),
                    String::new(),
                ),
                None => ("strata_request_duration_seconds".to_string(), suffix),
            };
            let _ = writeln!(out, "{name}{labels} {v}");
        }
        out
    }
}

/// Which `/metrics` format a request asks for: `?format=json|prometheus`, else Prometheus when
/// `Accept` names `text/plain` or OpenMetrics (what Prometheus' scraper sends) and not JSON,
/// else JSON.
fn wants_prometheus(uri: &Uri, headers: &HeaderMap) -> Result<bool, String> {
    let format = uri
        .query()
        .unwrap_or("")
        .split('&')
        .find_map(|kv| kv.strip_prefix("format="));
    match format {
        Some("prometheus") => return Ok(true),
        Some("json") => return Ok(false),
        Some(other) => return Err(format!("unknown format {other:?} (json, prometheus)")),
        None => {}
    }
    let accept = headers
        .get(axum::http::header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    Ok(!accept.contains("application/json")
        && (accept.contains("text/plain") || accept.contains("application/openmetrics-text")))
}

struct AppState {
    runner: Mutex<Runner>,
    metadata: Vec<u8>,
    options: ServeOptions,
    metrics: Mutex<Metrics>,
}

impl AppState {
    /// The model, also after a request panicked while holding it: the runner keeps no state
    /// between requests that a panic could leave half-updated (caches belong to connections),
    /// so the server keeps serving instead of failing every later request.
    fn runner(&self) -> std::sync::MutexGuard<'_, Runner> {
        self.runner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Builds the router (`/` websocket, `/healthz`, `/metrics`).
fn app(runner: Runner, options: ServeOptions) -> Router {
    let metadata = encode(&runner.metadata());
    let state = Arc::new(AppState {
        runner: Mutex::new(runner),
        metadata,
        options,
        metrics: Mutex::default(),
    });
    Router::new()
        .route("/", get(ws_handler))
        .route("/healthz", get(|| async { "OK\n" }))
        .route("/metrics", get(metrics))
        .with_state(state)
}

async fn metrics(State(state): State<Arc<AppState>>, uri: Uri, headers: HeaderMap) -> Response {
    match wants_prometheus(&uri, &headers) {
        Ok(true) => (
            [(
                axum::http::header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            state.metrics.lock().unwrap().prometheus(),
        )
            .into_response(),
        Ok(false) => axum::Json(state.metrics.lock().unwrap().json()).into_response(),
        Err(msg) => (StatusCode::BAD_REQUEST, format!("{msg}\n")).into_response(),
    }
}

async fn ws_handler(
    ws: WebSocketUpgrade,
    headers: HeaderMap,
    State(state): State<Arc<AppState>>,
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
    // The transport limit sits above the request limit, so oversized requests get a clear
    // error instead of a dropped connection.
    let hard = state.options.max_frame_bytes.saturating_mul(2).max(1 << 20);
    ws.max_message_size(hard)
        .max_frame_size(hard)
        .on_upgrade(move |socket| connection(socket, state))
}

async fn connection(socket: WebSocket, state: Arc<AppState>) {
    {
        let mut m = state.metrics.lock().unwrap();
        m.connections += 1;
        m.open_connections += 1;
    }
    serve_connection(socket, &state).await;
    state.metrics.lock().unwrap().open_connections -= 1;
    tracing::info!(event = "disconnected");
}

async fn serve_connection(mut socket: WebSocket, state: &Arc<AppState>) {
    tracing::info!(event = "connected");
    if socket
        .send(Message::Binary(state.metadata.clone().into()))
        .await
        .is_err()
    {
        return;
    }
    let mut cache = Some(state.runner().new_cache());
    let mut episode: Option<Value> = None;
    let mut prev_total_ms: Option<f64> = None;
    let limits = Limits {
        max_bytes: state.options.max_frame_bytes,
        ..Limits::default()
    };
    while let Some(Ok(msg)) = socket.recv().await {
        let start = Instant::now();
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                let _ = socket
                    .send(Message::Text(
                        "requests must be binary msgpack frames, got a text frame".into(),
                    ))
                    .await;
                state.metrics.lock().unwrap().errors += 1;
                continue;
            }
            Message::Close(_) => break,
            _ => continue,
        };
        if bytes.len() > state.options.max_frame_bytes {
            state.metrics.lock().unwrap().errors += 1;
            let msg = format!(
                "request frame is {} bytes, larger than the server's limit of {} bytes (--max-frame-mb)",
                bytes.len(),
                state.options.max_frame_bytes
            );
            let _ = socket.send(Message::Text(msg.into())).await;
            continue;
        }
        let obs = match decode(&bytes, &limits) {
            Ok(v) => v,
            Err(e) => {
                state.metrics.lock().unwrap().errors += 1;
                let _ = socket
                    .send(Message::Text(format!("malformed request: {e}").into()))
                    .await;
                continue;
            }
        };
        // Episode boundaries: an explicit reset, or a new episode_id.
        if obs.get("reset").and_then(Value::as_bool) == Some(true) {
            cache = Some(state.runner().new_cache());
            episode = None;
            let reply = Value::map([("reset", Value::Bool(true))]);
            let _ = socket.send(Message::Binary(encode(&reply).into())).await;
            continue;
        }
        if let Some(id) = obs.get("episode_id") {
            if episode.as_ref() != Some(id) {
                cache = Some(state.runner().new_cache());
                episode = Some(id.clone());
            }
        }
        let st = state.clone();
        let mut c = cache.take().expect("cache present between requests");
        let infer_start = Instant::now();
        let joined = tokio::task::spawn_blocking(move || {
            let out = st.runner().infer(&mut c, &obs);
            (out, c)
        })
        .await;
        let (result, c) = match joined {
            Ok(x) => x,
            Err(e) => {
                tracing::error!(event = "inference task failed", error = %e);
                let _ = socket
                    .send(Message::Text(format!("internal error: {e}").into()))
                    .await;
                cache = Some(state.runner().new_cache());
                continue;
            }
        };
        cache = Some(c);
        let infer_ms = infer_start.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(Value::Map(mut entries)) => {
                let mut timing = vec![("infer_ms".to_string(), Value::Float(infer_ms))];
                if let Some(p) = prev_total_ms {
                    timing.push(("prev_total_ms".to_string(), Value::Float(p)));
                }
                entries.push(("server_timing".into(), Value::Map(timing)));
                let reply = Value::Map(entries);
                let route = reply
                    .get("strata")
                    .and_then(|s| s.get("route"))
                    .and_then(Value::as_str)
                    .map(str::to_string);
                if socket
                    .send(Message::Binary(encode(&reply).into()))
                    .await
                    .is_err()
                {
                    break;
                }
                let total = start.elapsed().as_secs_f64() * 1e3;
                prev_total_ms = Some(total);
                let mut m = state.metrics.lock().unwrap();
                m.record(total, route.as_deref());
                if m.requests.is_multiple_of(100) {
                    tracing::info!(event = "metrics", metrics = %m.json());
                }
            }
            Ok(other) => {
                let _ = socket
                    .send(Message::Text(
                        format!("internal error: reply is {}", other.type_name()).into(),
                    ))
                    .await;
            }
            Err(msg) => {
                {
                    let mut m = state.metrics.lock().unwrap();
                    m.errors += 1;
                    if msg.starts_with(NON_FINITE_ACTIONS) {
                        m.non_finite_actions += 1;
                    }
                }
                tracing::warn!(event = "bad request", error = %msg);
                if socket.send(Message::Text(msg.into())).await.is_err() {
                    break;
                }
            }
        }
    }
}

/// Serves until `shutdown` resolves (then finishes in-flight requests and returns).
pub async fn serve(
    runner: Runner,
    options: ServeOptions,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let addr = listener.local_addr()?;
    tracing::info!(event = "listening", %addr);
    if !addr.ip().is_loopback() && options.api_key.is_none() {
        tracing::warn!(
            "listening on {addr} without an API key: anyone who can reach this address can drive \
             the robot (set --api-key or STRATA_API_KEY)"
        );
    }
    axum::serve(listener, app(runner, options))
        .with_graceful_shutdown(shutdown)
        .await?;
    Ok(())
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

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!(event = "shutting down");
}

#[cfg(test)]
mod tests {
    use super::same_key;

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
}
