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
//! Model calls run one at a time on a dedicated thread ([`crate::inference`]); each connection
//! keeps its own episode ([`crate::episode`]: geometry cache and π0's noise), made anew when the
//! connection opens, on an explicit `{"reset": true}` message and when the observation's
//! `episode_id` changes. Limits on
//! connections, buffered bytes, queued requests and time are [`ServeOptions`]; how they are
//! enforced is [`crate::transport`], [`crate::limits`] and `session.rs`.

use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use strata_models::pi0::Pi0;
use strata_models::processing::{
    preprocess_cameras, CameraFrames, DeltaActions, Pi0Images, ProcessingRecord, PromptTokenizer,
    StateActionProcessor,
};
use strata_vla::depth::DepthView;
use strata_vla::expert::Expert;
use strata_vla::policy::StepTelemetry;
use strata_vla::{GeometryCache, GeometryExpert, StrataPolicy};

pub use crate::checkpoint::CheckpointOptions;
use crate::checkpoint::{find_tokenizer, load_stats, prompt_limit, resolve_delta};
pub use crate::episode::{Episode, EpisodeKey};
pub use crate::error::{RequestError, NON_FINITE_ACTIONS};
use crate::msgpack::{DType as NpType, NdArray, Value};
use crate::oft::OftRunner;
pub use crate::profile::{DepthKeys, RobotProfile};
pub use crate::transport::{serve, shutdown_signals, Shutdown};

/// What is served: StrataVLA, or plain π0 (a checkpoint without `strata_config.json`).
enum Served {
    Strata(Box<StrataPolicy<Expert>>),
    Pi0(Box<Pi0>),
}

impl Served {
    fn pi0(&self) -> &Pi0 {
        match self {
            Served::Strata(p) => p.pi0(),
            Served::Pi0(p) => p,
        }
    }
}

/// The model and everything around it that one request needs: a π0 / StrataVLA folder
/// (below) or an OpenVLA-OFT one ([`crate::oft`]).
pub struct Runner(Engine);

enum Engine {
    Pi0(Box<Pi0Runner>),
    Oft(Box<OftRunner>),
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

    /// A checkpoint folder: OpenVLA-OFT when its `config.json` is an `OpenVLAConfig`
    /// ([`crate::oft`]), else π0 as strata, openpi or lerobot writes it (`Pi0Runner::open`);
    /// either with StrataVLA when the folder holds `strata_config.json`.
    pub fn open(
        dir: &Path,
        profile: RobotProfile,
        options: &CheckpointOptions,
    ) -> anyhow::Result<Self> {
        Ok(Self(if crate::oft::is_oft_folder(dir) {
            Engine::Oft(Box::new(OftRunner::open(dir, profile, options)?))
        } else {
            Engine::Pi0(Box::new(Pi0Runner::open(dir, profile, options)?))
        }))
    }

    /// Serves without the geometry cache (`--no-cache`).
    pub fn without_geometry_cache(self) -> Self {
        Self(match self.0 {
            Engine::Pi0(r) => Engine::Pi0(Box::new(r.without_geometry_cache())),
            Engine::Oft(r) => Engine::Oft(Box::new(r.without_geometry_cache())),
        })
    }

    /// The prompt token limit the checkpoint was trained with.
    pub fn max_token_len(&self) -> usize {
        match &self.0 {
            Engine::Pi0(r) => r.max_token_len(),
            Engine::Oft(r) => r.max_token_len(),
        }
    }

    /// A fresh episode: its geometry cache and its noise (see [`crate::episode`]).
    pub fn new_episode(&self, key: EpisodeKey) -> Episode {
        Episode::new(self.cache_spec(), self.noise_seed(), key)
    }

    /// `--noise-seed`: what every episode's noise is seeded from, with the episode's identity.
    pub fn noise_seed(&self) -> u64 {
        match &self.0 {
            Engine::Pi0(r) => r.seed,
            Engine::Oft(_) => 0,
        }
    }

    /// A connection's geometry cache (the config's capacity and key radius; 1 entry for a
    /// plain base policy, which has none; `None` without the cache).
    pub fn cache_spec(&self) -> Option<CacheSpec> {
        match &self.0 {
            Engine::Pi0(r) => r.cache_spec(),
            Engine::Oft(r) => r.cache_spec(),
        }
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        match &self.0 {
            Engine::Pi0(r) => r.metadata(),
            Engine::Oft(r) => r.metadata(),
        }
    }

    /// One request: observation map → reply map (without the server timing).
    pub fn infer(&mut self, episode: &mut Episode, obs: &Value) -> Result<Value, RequestError> {
        match &mut self.0 {
            Engine::Pi0(r) => r.infer(episode, obs),
            Engine::Oft(r) => r.infer(&mut episode.cache, obs),
        }
    }
}

/// A π0 or StrataVLA-on-π0 folder and everything one request needs.
pub(crate) struct Pi0Runner {
    policy: Served,
    tokenizer: PromptTokenizer,
    processor: StateActionProcessor,
    /// `--noise-seed` of every episode's noise.
    seed: u64,
    profile: RobotProfile,
    default_prompt: Option<String>,
    /// `false`: `--no-cache`, geometry computed on every geometry-active step.
    geometry_cache: bool,
}

impl Pi0Runner {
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
        let policy = if dir.join(strata_vla::config::STRATA_CONFIG_FILE).is_file() {
            Served::Strata(Box::new(StrataPolicy::open(dir, &vggt, dtype, device)?))
        } else {
            Served::Pi0(Box::new(Pi0::from_pretrained(dir, dtype, device)?))
        };
        let mut processor = stats
            .processor(dir, policy.pi0().config().max_state_dim, &profile)?
            .with_delta_actions(Some(delta))
            .map_err(|e| anyhow::anyhow!("robot profile {}: {e}", profile.name))?;
        // The state is clipped as training clipped it (issue 15: a train/serve difference).
        if record.as_ref().is_some_and(|r| r.state_clip) {
            let (lo, hi) = stats.state_clip_bounds()?;
            processor = processor.with_state_clip(lo, hi)?;
        }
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
            seed: options.seed,
            profile,
            default_prompt: options.default_prompt.clone(),
            geometry_cache: true,
        })
    }

    /// Serves without the geometry cache (`--no-cache`).
    pub fn without_geometry_cache(mut self) -> Self {
        self.geometry_cache = false;
        self
    }

    /// The prompt token limit the checkpoint was trained with.
    pub fn max_token_len(&self) -> usize {
        self.tokenizer.max_len()
    }

    /// A connection's geometry cache (the config's capacity and key radius; 1 entry for plain
    /// π0, which has none; `None` without the cache).
    pub fn cache_spec(&self) -> Option<CacheSpec> {
        self.geometry_cache.then(|| match &self.policy {
            Served::Strata(p) => CacheSpec {
                capacity: p.config().cache_capacity,
                hamming_radius: p.config().cache_key.hamming_radius,
            },
            Served::Pi0(_) => CacheSpec {
                capacity: 1,
                hamming_radius: 0,
            },
        })
    }

    /// The metadata frame sent on connect.
    pub fn metadata(&self) -> Value {
        let c = self.policy.pi0().config();
        let (name, layers) = match &self.policy {
            Served::Strata(p) => ("strata", p.config().layers.clone()),
            Served::Pi0(_) => ("pi0", Vec::new()),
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
            ("geometry_cache", Value::Bool(self.geometry_cache)),
            // Every episode's noise is seeded from this and the episode (crate::episode).
            ("noise_seed", Value::Int(self.seed as i64)),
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

    /// One request: observation map → reply map (without the server timing).
    pub fn infer(&mut self, episode: &mut Episode, obs: &Value) -> Result<Value, RequestError> {
        if obs.as_map().is_none() {
            return Err(RequestError::NotAMap(obs.type_name()));
        }
        let t0 = Instant::now();
        let cameras = self.cameras(obs)?;
        let raw_state = self.raw_state(obs)?;
        let prompt = self.prompt(obs)?;
        let prepared = self.prepare(&cameras, &raw_state, prompt)?;
        let depth = match &self.policy {
            Served::Strata(p) if p.expert().reads_depth() => self.depth_views(obs)?,
            _ => Vec::new(),
        };
        let (actions, telemetry) = self
            .sample(episode, prepared, &cameras.views, &depth, &raw_state)
            .map_err(RequestError::policy)?;
        let actions = finite_actions(&actions)?;
        let mut reply = vec![
            ("actions".to_string(), Value::NdArray(actions)),
            (
                "policy_timing".to_string(),
                Value::map([("infer_ms", Value::Float(t0.elapsed().as_secs_f64() * 1e3))]),
            ),
        ];
        if let Some(tel) = telemetry {
            reply.push((
                "strata".into(),
                strata_telemetry(&tel, episode.cache.stats()),
            ));
        }
        Ok(Value::Map(reply))
    }

    /// The profile's camera images, in their π0 slots (a slot without a key stays masked).
    fn cameras(&self, obs: &Value) -> Result<Cameras, RequestError> {
        let mut frames = CameraFrames::default();
        let mut views = [None, None, None];
        for (key, slot) in &self.profile.images {
            let f = frame(obs, key)?;
            let i = slot_index(&self.profile, key, slot)?;
            match i {
                0 => frames.base_0_rgb = Some(f.clone()),
                1 => frames.left_wrist_0_rgb = Some(f.clone()),
                _ => frames.right_wrist_0_rgb = Some(f.clone()),
            }
            views[i] = Some(f);
        }
        Ok(Cameras { frames, views })
    }

    /// The profile's state entry: a finite 1-D numeric array, as `f32`.
    fn raw_state(&self, obs: &Value) -> Result<Vec<f32>, RequestError> {
        let key = &self.profile.state;
        let expected = "a 1-D numeric array";
        let sv = obs
            .get(key)
            .ok_or_else(|| RequestError::MissingKey(key.clone()))?;
        let sa = sv
            .as_ndarray()
            .ok_or_else(|| RequestError::expected(key, expected, sv.type_name()))?;
        if sa.ndim() != 1 || sa.dtype() == NpType::Bool {
            let got = format!("{} {:?}", sa.dtype(), sa.shape());
            return Err(RequestError::expected(key, expected, got));
        }
        let raw_state = sa.to_f32_vec();
        if raw_state.iter().any(|x| !x.is_finite()) {
            return Err(RequestError::NonFinite(key.clone()));
        }
        Ok(raw_state)
    }

    /// The prompt; openpi's `InjectDefaultPrompt`: the default only stands in for a missing one.
    fn prompt<'v>(&'v self, obs: &'v Value) -> Result<&'v str, RequestError> {
        let key = &self.profile.prompt;
        match obs.get(key) {
            Some(v) => v.as_str().ok_or_else(|| RequestError::Expected {
                key: key.clone(),
                expected: "a string".into(),
                got: None,
            }),
            None => self
                .default_prompt
                .as_deref()
                .ok_or_else(|| RequestError::MissingPrompt(key.clone())),
        }
    }

    /// The host-side inputs: normalized state, prompt tokens and resized camera images.
    fn prepare(
        &self,
        cameras: &Cameras,
        raw_state: &[f32],
        prompt: &str,
    ) -> Result<Prepared, RequestError> {
        let cfg = self.policy.pi0().config();
        let state = self
            .processor
            .prepare_state(raw_state)
            .map_err(RequestError::policy)?;
        let state = Tensor::from_vec(state, (1, cfg.max_state_dim), &Device::Cpu)
            .map_err(RequestError::policy)?;
        let tokens = self
            .tokenizer
            .tokenize(prompt)
            .map_err(RequestError::policy)?;
        let (ids, mask) = tokens
            .to_tensors(&Device::Cpu)
            .map_err(RequestError::policy)?;
        let s = cfg.vision.image_size;
        let images = preprocess_cameras(&cameras.frames, (s, s)).map_err(RequestError::policy)?;
        Ok(Prepared {
            state,
            ids,
            mask,
            images,
        })
    }

    /// Each camera slot's metric depth from the profile's depth keys (all of them required).
    fn depth_views(&self, obs: &Value) -> Result<Vec<Option<DepthView>>, RequestError> {
        let mut out = vec![None, None, None];
        for d in &self.profile.depth {
            let (key, slot) = self
                .profile
                .images
                .iter()
                .find(|(key, _)| *key == d.image)
                .ok_or_else(|| RequestError::DepthWithoutImage {
                    profile: self.profile.name.clone(),
                    depth: d.depth.clone(),
                    image: d.image.clone(),
                })?;
            let slot = slot_index(&self.profile, key, slot)?;
            out[slot] = Some(depth_view(obs, d)?);
        }
        Ok(out)
    }

    /// The model's chunk, as robot actions `[chunk, action_dim]` (unnormalized, the state added
    /// back where the actions are deltas), and StrataVLA's telemetry.
    fn sample(
        &mut self,
        episode: &mut Episode,
        prepared: Prepared,
        raw: &[Option<Tensor>; 3],
        depth: &[Option<DepthView>],
        raw_state: &[f32],
    ) -> strata_models::Result<(Tensor, Option<StepTelemetry>)> {
        let cfg = self.policy.pi0().config();
        let Prepared {
            state,
            ids,
            mask,
            images,
        } = prepared;
        let inputs = images.to_inputs(ids.unsqueeze(0)?, mask.unsqueeze(0)?, state)?;
        let black = Tensor::zeros((8, 8, 3), DType::U8, &Device::Cpu)?;
        let views: Vec<Tensor> = raw
            .iter()
            .map(|f| f.clone().unwrap_or_else(|| black.clone()))
            .collect();
        let noise = episode
            .noise
            .noise(&[1, cfg.chunk_size, cfg.max_action_dim], &Device::Cpu)?;
        let (actions, telemetry) = match &self.policy {
            Served::Strata(p) => {
                let out = p.step_with_depth(&mut episode.cache, &inputs, &views, depth, &noise)?;
                (out.actions, Some(out.telemetry))
            }
            Served::Pi0(p) => (p.sample_actions(&inputs, &noise, None)?.actions, None),
        };
        let actions = self
            .processor
            .robot_actions(&actions.squeeze(0)?.to_device(&Device::Cpu)?, raw_state)?;
        Ok((actions, telemetry))
    }
}

/// The camera images of one request: π0's slots, and the raw frames by slot for the geometry
/// expert.
struct Cameras {
    frames: CameraFrames,
    views: [Option<Tensor>; 3],
}

/// What [`Pi0Runner::prepare`] makes for the model.
struct Prepared {
    state: Tensor,
    ids: Tensor,
    mask: Tensor,
    images: Pi0Images,
}

/// One camera image: a uint8 `[H, W, 3]` array, as a host tensor.
pub(crate) fn frame(obs: &Value, key: &str) -> Result<Tensor, RequestError> {
    let expected = "a uint8 [H, W, 3] array";
    let v = obs
        .get(key)
        .ok_or_else(|| RequestError::MissingKey(key.to_string()))?;
    let a = v
        .as_ndarray()
        .ok_or_else(|| RequestError::expected(key, expected, v.type_name()))?;
    if a.dtype() != NpType::U8
        || a.ndim() != 3
        || a.shape()[2] != 3
        || a.shape()[0] == 0
        || a.shape()[1] == 0
    {
        let got = format!("{} {:?}", a.dtype(), a.shape());
        return Err(RequestError::expected(key, expected, got));
    }
    let (h, w) = (a.shape()[0], a.shape()[1]);
    Tensor::from_vec(a.data().to_vec(), (h, w, 3), &Device::Cpu).map_err(RequestError::policy)
}

/// The actions as the reply's `[chunk, dim]` `<f4` array; never a non-finite one (issue 13):
/// the client raises on the error frame instead of sending it to the arm.
pub(crate) fn finite_actions(actions: &Tensor) -> Result<NdArray, RequestError> {
    let (chunk, dim) = actions.dims2().map_err(RequestError::policy)?;
    let flat: Vec<f32> = actions
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(RequestError::policy)?;
    if let Some(i) = flat.iter().position(|v| !v.is_finite()) {
        return Err(RequestError::NonFiniteActions {
            count: flat.iter().filter(|v| !v.is_finite()).count(),
            total: flat.len(),
            first: flat[i],
            step: i / dim.max(1),
            dim: i % dim.max(1),
        });
    }
    NdArray::from_f32(&[chunk, dim], &flat).map_err(RequestError::policy)
}

/// The index in `IMAGE_KEYS` of camera slot `slot`, which `key` maps to. [`RobotProfile::load`]
/// refuses unknown slots; a profile built in code may still name one.
fn slot_index(profile: &RobotProfile, key: &str, slot: &str) -> Result<usize, RequestError> {
    strata_models::processing::IMAGE_KEYS
        .iter()
        .position(|s| *s == slot)
        .ok_or_else(|| RequestError::UnknownSlot {
            profile: profile.name.clone(),
            key: key.to_string(),
            slot: slot.to_string(),
        })
}

/// One camera's depth view from the observation (see [`DepthKeys`]).
pub(crate) fn depth_view(obs: &Value, keys: &DepthKeys) -> Result<DepthView, RequestError> {
    let array = |key: &str, what: &'static str| {
        let v = obs.get(key).ok_or_else(|| RequestError::MissingDepth {
            key: key.to_string(),
            what,
        })?;
        v.as_ndarray()
            .filter(|a| matches!(a.dtype(), NpType::F32 | NpType::F64))
            .ok_or_else(|| RequestError::Expected {
                key: key.to_string(),
                expected: format!("a float array ({what})"),
                got: None,
            })
    };
    let d = array(&keys.depth, "a float [H, W] depth map in metres")?;
    if d.ndim() != 2 || d.shape()[0] == 0 || d.shape()[1] == 0 {
        let got = format!("shape {:?}", d.shape());
        return Err(RequestError::expected(
            &keys.depth,
            "a float [H, W] depth map in metres",
            got,
        ));
    }
    let k = array(
        &keys.intrinsics,
        "the [3, 3] pinhole intrinsics of the depth map",
    )?;
    if k.shape() != [3, 3] {
        let got = format!("shape {:?}", k.shape());
        return Err(RequestError::expected(
            &keys.intrinsics,
            "[3, 3] pinhole intrinsics",
            got,
        ));
    }
    let kv = k.to_f64_vec();
    let intrinsics = [
        [kv[0], kv[1], kv[2]],
        [kv[3], kv[4], kv[5]],
        [kv[6], kv[7], kv[8]],
    ];
    if !(kv.iter().all(|v| v.is_finite()) && kv[0] > 0.0 && kv[4] > 0.0) {
        return Err(RequestError::BadIntrinsics {
            key: keys.intrinsics.clone(),
            values: kv,
        });
    }
    Ok(DepthView {
        depth: d.to_f32_vec(),
        height: d.shape()[0],
        width: d.shape()[1],
        intrinsics,
    })
}

/// What a connection's geometry cache is made with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheSpec {
    pub capacity: usize,
    pub hamming_radius: u32,
}

/// A cache as `spec` says, or none.
pub(crate) fn new_cache(spec: Option<CacheSpec>) -> GeometryCache {
    spec.map_or_else(GeometryCache::disabled, |s| {
        GeometryCache::new(s.capacity).with_hamming_radius(s.hamming_radius)
    })
}

/// StrataVLA's per-request extras (α, route, per-stage latency, cache counters).
fn strata_telemetry(tel: &StepTelemetry, st: &strata_vla::CacheStats) -> Value {
    let l = &tel.latency_ms;
    let ms = |v: f64| Value::Float(v);
    let n = |v: u64| Value::Int(v as i64);
    Value::map([
        ("alpha", Value::Float(tel.alpha as f64)),
        ("route", Value::String(tel.route.name().into())),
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

/// Server settings, with the limits that keep one process up beside misbehaving clients
/// (issue 13). Defaults suit a robot with a few clients on a LAN.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub host: String,
    pub port: u16,
    /// When set, connections must send `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// Largest request accepted; larger frames get a text error (the connection stays open).
    pub max_frame_bytes: usize,
    /// TCP connections open at once (HTTP and websocket); more are answered HTTP 503.
    pub max_connections: usize,
    /// Request bytes read and not yet answered, over all connections; reads wait beyond it.
    pub max_buffered_bytes: usize,
    /// Requests waiting for the model behind the one running; more get a "server busy" reply.
    pub max_queued_requests: usize,
    /// HTTP request headers (so the websocket handshake) must arrive within this.
    pub header_timeout: Duration,
    /// A websocket request must arrive completely within this once it has begun; replies must
    /// be written within it too.
    pub request_timeout: Duration,
    /// A websocket peer that sends nothing at all (no request, no pong to the server's pings,
    /// sent every third of this) for this long is closed.
    pub idle_timeout: Duration,
    /// How long a shutdown waits for the requests being answered.
    pub shutdown_grace: Duration,
    /// `Origin`s a websocket handshake may carry (browsers send one; robot clients do not);
    /// `*` allows any.
    pub allowed_origins: Vec<String>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_frame_bytes: 16 << 20,
            max_connections: 64,
            max_buffered_bytes: 256 << 20,
            max_queued_requests: 8,
            header_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(30),
            idle_timeout: Duration::from_secs(60),
            shutdown_grace: Duration::from_secs(30),
            allowed_origins: Vec::new(),
        }
    }
}

impl ServeOptions {
    /// The websocket message limit: above the request limit, so an oversized request gets a
    /// clear error instead of a dropped connection.
    pub fn transport_limit(&self) -> usize {
        self.max_frame_bytes.saturating_mul(2).max(1 << 20)
    }

    /// How often a session checks its timeouts.
    pub(crate) fn check_period(&self) -> Duration {
        (self.request_timeout.min(self.idle_timeout) / 8)
            .clamp(Duration::from_millis(10), Duration::from_secs(1))
    }

    /// Settings that cannot work together, named.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.max_connections == 0 {
            anyhow::bail!("--max-connections must be at least 1");
        }
        if self.max_buffered_bytes < self.transport_limit() {
            anyhow::bail!(
                "--max-buffered-mb ({} MiB) must be at least twice --max-frame-mb ({} MiB): one \
                 request up to the websocket limit must fit in the budget",
                self.max_buffered_bytes >> 20,
                self.max_frame_bytes >> 20
            );
        }
        for (flag, d) in [
            ("--header-timeout-s", self.header_timeout),
            ("--request-timeout-s", self.request_timeout),
            ("--idle-timeout-s", self.idle_timeout),
        ] {
            if d.is_zero() {
                anyhow::bail!("{flag} must be above 0");
            }
        }
        Ok(())
    }

    /// One line for the log.
    pub fn summary(&self) -> String {
        format!(
            "max_connections={} max_buffered_mb={} max_queued_requests={} max_frame_mb={} \
             header_timeout_s={} request_timeout_s={} idle_timeout_s={} shutdown_grace_s={}",
            self.max_connections,
            self.max_buffered_bytes >> 20,
            self.max_queued_requests,
            self.max_frame_bytes >> 20,
            self.header_timeout.as_secs_f64(),
            self.request_timeout.as_secs_f64(),
            self.idle_timeout.as_secs_f64(),
            self.shutdown_grace.as_secs_f64(),
        )
    }
}

/// Refuses NaN / ±inf weights at load, in the policy's checkpoint and (for StrataVLA) VGGT's,
/// naming the tensor: served, they would put NaN actions on the arm (issue 13).
fn check_finite_weights(dir: &Path, vggt: &Path) -> anyhow::Result<()> {
    strata_models::checkpoint::Checkpoint::open(dir)?.check_finite()?;
    if dir.join(strata_vla::config::STRATA_CONFIG_FILE).is_file() && vggt.exists() {
        strata_models::checkpoint::Checkpoint::open(vggt)?.check_finite()?;
    }
    Ok(())
}
