//! Serving OpenVLA-OFT (plain, or StrataVLA on OFT) over the same openpi protocol and robot
//! profiles as π0.
//!
//! What the server does to a request is what OFT's LIBERO evaluation does between the
//! simulator and `get_vla_action` (moojink/openvla-oft `experiments/robot/libero/
//! run_libero_eval.py`, `experiments/robot/openvla_utils.py`), so an openpi client (which sends
//! the 180°-rotated frames already resized to 224, and the 8-D eef-pos + axis-angle + gripper
//! state) drives an OFT checkpoint unchanged:
//!
//! 1. images: resized to the backbones' size if they are not (PIL bicubic, Prismatic's
//!    `resize-naive`), then the center crop of the released LIBERO settings (`center_crop=True`:
//!    `tf.image.crop_and_resize` of the central 90 % area, bilinear, back to the same size);
//! 2. the prompt ([`OftPromptTokenizer`]): `In: What action should the robot take to
//!    {task.lower()}?\nOut:`, BOS first;
//! 3. proprio: `normalize_proprio` with the checkpoint's statistics;
//! 4. the chunk: `_unnormalize_actions`, then the gripper as the LIBERO eval sends it
//!    (`normalize_gripper_action(binarize=True)` then `invert_gripper_action`: `−sign(2g − 1)`).

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
pub use strata_models::oft::{center_crop, policy_image};
use strata_models::oft::{pixel_values, Oft, OftNormStats, OftPromptTokenizer};
use strata_vla::depth::DepthView;
use strata_vla::expert::Expert;
use strata_vla::oft_policy::{OftObservation, OftStepTelemetry, StrataOft};
use strata_vla::{GeometryCache, GeometryExpert};

use crate::checkpoint::CheckpointOptions;
use crate::error::RequestError;
use crate::msgpack::{DType as NpType, Value};
use crate::profile::RobotProfile;
use crate::server::{depth_view, finite_actions, frame, CacheSpec};

/// What is served: StrataVLA on OFT, or plain OFT.
enum OftServed {
    Strata(Box<StrataOft<Expert>>),
    Oft(Box<Oft>),
}

impl OftServed {
    fn oft(&self) -> &Oft {
        match self {
            OftServed::Strata(p) => p.oft(),
            OftServed::Oft(p) => p,
        }
    }
}

/// An OFT checkpoint folder and everything one request needs.
pub(crate) struct OftRunner {
    policy: OftServed,
    stats: OftNormStats,
    tokenizer: OftPromptTokenizer,
    profile: RobotProfile,
    default_prompt: Option<String>,
    geometry_cache: bool,
}

pub(crate) use strata_models::oft::is_oft_folder;

impl OftRunner {
    pub(crate) fn open(
        dir: &Path,
        profile: RobotProfile,
        options: &CheckpointOptions,
    ) -> anyhow::Result<Self> {
        let tokenizer_path = options
            .tokenizer
            .clone()
            .unwrap_or_else(|| dir.join("tokenizer.json"));
        if !tokenizer_path.is_file() {
            anyhow::bail!(
                "{}: no tokenizer.json (the Llama-2 tokenizer the OFT checkpoints ship; or pass \
                 --tokenizer)",
                dir.display()
            );
        }
        let tokenizer = OftPromptTokenizer::from_file(&tokenizer_path)?;
        let (dtype, device) = (options.dtype, &options.device);
        let key = options.unnorm_key.as_deref();
        let (policy, stats) = if dir.join(strata_vla::config::STRATA_CONFIG_FILE).is_file() {
            let vggt = options.vggt.clone().unwrap_or_else(|| dir.join("vggt"));
            let (p, stats) = StrataOft::open(dir, &vggt, key, dtype, device)?;
            (OftServed::Strata(Box::new(p)), stats)
        } else {
            let (p, stats) = Oft::from_pretrained(dir, key, dtype, device)?;
            (OftServed::Oft(Box::new(p)), stats)
        };
        let n = policy.oft().config().action.num_images_in_input;
        if profile.images.len() != n {
            anyhow::bail!(
                "robot profile {}: {} image keys, this OFT model takes {n} images",
                profile.name,
                profile.images.len()
            );
        }
        tracing::info!(
            event = "checkpoint",
            dir = %dir.display(),
            model = "openvla-oft",
            unnorm_key = %stats.unnorm_key,
            tokenizer = %tokenizer_path.display(),
        );
        Ok(Self {
            policy,
            stats,
            tokenizer,
            profile,
            default_prompt: options.default_prompt.clone(),
            geometry_cache: true,
        })
    }

    pub(crate) fn without_geometry_cache(mut self) -> Self {
        self.geometry_cache = false;
        self
    }

    pub(crate) fn cache_spec(&self) -> Option<CacheSpec> {
        self.geometry_cache.then(|| match &self.policy {
            OftServed::Strata(p) => CacheSpec {
                capacity: p.config().cache_capacity,
                hamming_radius: p.config().cache_key.hamming_radius,
            },
            OftServed::Oft(_) => CacheSpec {
                capacity: 1,
                hamming_radius: 0,
            },
        })
    }

    /// OFT has no prompt limit of its own (the Llama's 2,048 positions bound the sequence).
    pub(crate) fn max_token_len(&self) -> usize {
        self.policy
            .oft()
            .config()
            .text_config
            .max_position_embeddings
    }

    pub(crate) fn metadata(&self) -> Value {
        let c = self.policy.oft().config();
        let (name, layers) = match &self.policy {
            OftServed::Strata(p) => ("strata-oft", p.config().layers.clone()),
            OftServed::Oft(_) => ("openvla-oft", Vec::new()),
        };
        let strings = |v: Vec<String>| Value::Array(v.into_iter().map(Value::String).collect());
        Value::map([
            ("policy", Value::String(name.into())),
            ("robot_profile", Value::String(self.profile.name.clone())),
            (
                "action_horizon",
                Value::Int(c.action.num_actions_chunk as i64),
            ),
            ("action_dim", Value::Int(self.profile.action_dim as i64)),
            (
                "image_keys",
                strings(self.profile.images.iter().map(|(k, _)| k.clone()).collect()),
            ),
            (
                "geometry_adapter_layers",
                Value::Array(layers.iter().map(|&l| Value::Int(l as i64)).collect()),
            ),
            ("max_token_len", Value::Int(self.max_token_len() as i64)),
            ("geometry_cache", Value::Bool(self.geometry_cache)),
            ("unnorm_key", Value::String(self.stats.unnorm_key.clone())),
            ("delta_action_indices", Value::Array(Vec::new())),
        ])
    }

    /// One request: observation map → reply map (without the server timing).
    pub(crate) fn infer(
        &mut self,
        cache: &mut GeometryCache,
        obs: &Value,
    ) -> Result<Value, RequestError> {
        if obs.as_map().is_none() {
            return Err(RequestError::NotAMap(obs.type_name()));
        }
        let t0 = Instant::now();
        let frames = self.frames(obs)?;
        let proprio = self.proprio(obs)?;
        let prompt = self.prompt_ids(obs)?;
        let depth = match &self.policy {
            OftServed::Strata(p) if p.expert().reads_depth() => self.depth_views(obs)?,
            _ => Vec::new(),
        };
        let (normalized, telemetry) = self
            .step(cache, &frames, proprio.as_ref(), &prompt, &depth)
            .map_err(RequestError::policy)?;
        let actions = self.robot_actions(&normalized)?;
        let mut reply = vec![
            (
                "actions".to_string(),
                Value::NdArray(finite_actions(&actions)?),
            ),
            (
                "policy_timing".to_string(),
                Value::map([("infer_ms", Value::Float(t0.elapsed().as_secs_f64() * 1e3))]),
            ),
        ];
        if let Some(tel) = telemetry {
            reply.push(("strata".into(), telemetry_value(&tel, cache.stats())));
        }
        Ok(Value::Map(reply))
    }

    /// The profile's images in order (third-person, then wrist), as received (uint8 HWC).
    fn frames(&self, obs: &Value) -> Result<Vec<Tensor>, RequestError> {
        self.profile
            .images
            .iter()
            .map(|(key, _)| frame(obs, key))
            .collect()
    }

    /// `normalize_proprio` of the profile's state entry, `[1, PROPRIO_DIM]`; `None` for a
    /// model without proprio.
    fn proprio(&self, obs: &Value) -> Result<Option<Tensor>, RequestError> {
        let a = &self.policy.oft().config().action;
        if !a.use_proprio {
            return Ok(None);
        }
        let key = &self.profile.state;
        let expected = format!("a 1-D numeric array of {} values", a.proprio_dim);
        let v = obs
            .get(key)
            .ok_or_else(|| RequestError::MissingKey(key.clone()))?;
        let arr = v
            .as_ndarray()
            .ok_or_else(|| RequestError::expected(key, &expected, v.type_name()))?;
        if arr.ndim() != 1 || arr.dtype() == NpType::Bool || arr.shape()[0] != a.proprio_dim {
            let got = format!("{} {:?}", arr.dtype(), arr.shape());
            return Err(RequestError::expected(key, &expected, got));
        }
        let raw = arr.to_f64_vec();
        if raw.iter().any(|x| !x.is_finite()) {
            return Err(RequestError::NonFinite(key.clone()));
        }
        let norm = self
            .stats
            .normalize_proprio(&raw)
            .map_err(RequestError::policy)?;
        let norm: Vec<f32> = norm.into_iter().map(|x| x as f32).collect();
        Tensor::from_vec(norm, (1, a.proprio_dim), &Device::Cpu)
            .map(Some)
            .map_err(RequestError::policy)
    }

    /// OFT's prompt for the request's task, BOS first.
    fn prompt_ids(&self, obs: &Value) -> Result<Vec<u32>, RequestError> {
        let key = &self.profile.prompt;
        let task = match obs.get(key) {
            Some(v) => v.as_str().ok_or_else(|| RequestError::Expected {
                key: key.clone(),
                expected: "a string".into(),
                got: None,
            })?,
            None => self
                .default_prompt
                .as_deref()
                .ok_or_else(|| RequestError::MissingPrompt(key.clone()))?,
        };
        self.tokenizer.ids(task).map_err(RequestError::policy)
    }

    fn depth_views(&self, obs: &Value) -> Result<Vec<Option<DepthView>>, RequestError> {
        self.profile
            .images
            .iter()
            .map(|(image, _)| {
                self.profile
                    .depth
                    .iter()
                    .find(|d| &d.image == image)
                    .map(|d| depth_view(obs, d))
                    .transpose()
            })
            .collect()
    }

    /// One step on the received `frames`: the backbones see them resized to their size if
    /// needed, then center cropped; the geometry expert sees the frames themselves (paper line
    /// 284: "the same frames are independently resized to the 3D expert's input resolution").
    fn step(
        &self,
        cache: &mut GeometryCache,
        frames: &[Tensor],
        proprio: Option<&Tensor>,
        prompt: &[u32],
        depth: &[Option<DepthView>],
    ) -> strata_models::Result<(Tensor, Option<OftStepTelemetry>)> {
        let size = self.policy.oft().config().featurizer.img_size;
        let views = frames
            .iter()
            .map(|f| policy_image(f, size))
            .collect::<strata_models::Result<Vec<_>>>()?;
        let images = Tensor::stack(&views, 0)?.unsqueeze(0)?;
        let px = pixel_values(&images)?;
        match &self.policy {
            OftServed::Strata(p) => {
                let obs = OftObservation {
                    prompt,
                    pixel_values: &px,
                    proprio,
                    views: frames,
                    depth,
                };
                let out = p.step_with(cache, &obs)?;
                Ok((out.actions, Some(out.telemetry)))
            }
            OftServed::Oft(p) => {
                let out = p.predict_action(&[prompt.to_vec()], &px, proprio, None)?;
                Ok((out.normalized_actions, None))
            }
        }
    }

    /// Normalized `[1, chunk, A]` → the robot's `[chunk, action_dim]`: unnormalized, the
    /// gripper binarized and inverted as the LIBERO evaluation sends it.
    fn robot_actions(&self, normalized: &Tensor) -> Result<Tensor, RequestError> {
        let (_, chunk, dim) = normalized.dims3().map_err(RequestError::policy)?;
        let flat: Vec<f64> = normalized
            .to_device(&Device::Cpu)
            .and_then(|t| t.to_dtype(DType::F32))
            .and_then(|t| t.to_dtype(DType::F64))
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .map_err(RequestError::policy)?;
        let mut a = self
            .stats
            .unnormalize_actions(&flat)
            .map_err(RequestError::policy)?;
        for row in a.chunks_mut(dim) {
            let g = row[dim - 1];
            // normalize_gripper_action(binarize=True): [0, 1] → [-1, 1], sign; then invert.
            row[dim - 1] = -signum0(2.0 * g - 1.0);
        }
        let keep = self.profile.action_dim.min(dim);
        let out: Vec<f32> = a
            .chunks(dim)
            .flat_map(|row| row[..keep].iter().map(|&x| x as f32))
            .collect();
        Tensor::from_vec(out, (chunk, keep), &Device::Cpu).map_err(RequestError::policy)
    }
}

/// `np.sign`: 0 stays 0.
fn signum0(x: f64) -> f64 {
    if x == 0.0 {
        0.0
    } else {
        x.signum()
    }
}

/// StrataVLA-on-OFT's per-request extras (α, route, per-stage latency, cache counters).
fn telemetry_value(tel: &OftStepTelemetry, st: &strata_vla::CacheStats) -> Value {
    let l = &tel.latency_ms;
    let n = |v: u64| Value::Int(v as i64);
    Value::map([
        ("alpha", Value::Float(tel.alpha as f64)),
        ("route", Value::String(tel.route.name().into())),
        (
            "latency_ms",
            Value::map([
                ("vision", Value::Float(l.vision)),
                ("router", Value::Float(l.router)),
                ("geometry", Value::Float(l.geometry)),
                ("decode", Value::Float(l.decode)),
            ]),
        ),
        (
            "injection_ratios",
            Value::Array(
                tel.injection_ratios
                    .iter()
                    .map(|&(layer, r)| {
                        Value::Array(vec![Value::Int(layer as i64), Value::Float(r)])
                    })
                    .collect(),
            ),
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
