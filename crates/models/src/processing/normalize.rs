//! State and action normalization: openpi's `norm_stats.json` (`src/openpi/transforms.py`
//! `Normalize` / `Unnormalize`) and lerobot's normalizer safetensors
//! (`src/lerobot/processor/normalize_processor.py`), and the processor that applies them.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::error::{bail_config, bail_input};
use crate::{Error, Result};

use super::delta::DeltaActions;

/// Stats keys in openpi's `norm_stats.json`.
pub const OPENPI_STATE_KEY: &str = "state";
pub const OPENPI_ACTIONS_KEY: &str = "actions";
/// Stats keys (feature names) in lerobot's normalizer safetensors.
pub const LEROBOT_STATE_KEY: &str = "observation.state";
pub const LEROBOT_ACTION_KEY: &str = "action";

pub use strata_base::OPENPI_EPS;
/// lerobot's default `eps` in `_NormalizationMixin` (`normalize_processor.py`).
pub const LEROBOT_EPS: f64 = 1e-8;

/// Which project wrote the stats; it fixes the epsilon and the exact formulas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatsFormat {
    /// `norm_stats.json` from openpi (`src/openpi/shared/normalize.py`).
    OpenPi,
    /// `*_normalizer_processor.safetensors` from lerobot.
    LeRobot,
}

/// How a feature is mapped to the model's range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// z-score with `mean`/`std` (openpi's default; lerobot's `MEAN_STD`, pi0's choice).
    MeanStd,
    /// `q01`/`q99` to [-1, 1] (openpi's `use_quantiles=True`, used by pi0.5; lerobot's `QUANTILES`).
    Quantiles,
    /// `q10`/`q90` to [-1, 1] (lerobot's `QUANTILE10`; openpi has no such mode).
    Quantile10,
    /// `min`/`max` to [-1, 1] (lerobot's `MIN_MAX`; openpi has no such mode).
    MinMax,
    /// Passed through unchanged (lerobot's `IDENTITY`, its choice for camera images).
    Identity,
}

impl NormMode {
    /// The two stats a mode reads (none for [`NormMode::Identity`]).
    fn stat_names(self) -> Option<[&'static str; 2]> {
        match self {
            NormMode::MeanStd => Some(["mean", "std"]),
            NormMode::Quantiles => Some(["q01", "q99"]),
            NormMode::Quantile10 => Some(["q10", "q90"]),
            NormMode::MinMax => Some(["min", "max"]),
            NormMode::Identity => None,
        }
    }

    /// lerobot's `NormalizationMode` value (`src/lerobot/configs/types.py`) as saved in a
    /// processor's `norm_map`.
    pub fn from_lerobot(name: &str) -> Result<Self> {
        Ok(match name {
            "MEAN_STD" => NormMode::MeanStd,
            "QUANTILES" => NormMode::Quantiles,
            "QUANTILE10" => NormMode::Quantile10,
            "MIN_MAX" => NormMode::MinMax,
            "IDENTITY" => NormMode::Identity,
            other => bail_config!(
                "unknown lerobot normalization mode {other:?} (MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10, IDENTITY)"
            ),
        })
    }
}

/// Per-feature statistics read from an openpi or lerobot file.
#[derive(Debug, Clone)]
pub struct NormStatsFile {
    source: String,
    format: StatsFormat,
    /// lerobot's `eps` (its processor config may set another than [`LEROBOT_EPS`]).
    eps: f64,
    /// feature -> stat name -> values (flattened).
    features: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
}

impl NormStatsFile {
    /// Reads openpi's `norm_stats.json`: `{"norm_stats": {"state": {"mean": [...], "std": [...],
    /// "q01": [...], "q99": [...]}, "actions": {...}}}`, where the quantiles may be `null`
    /// (`NormStats` in `src/openpi/shared/normalize.py`).
    pub fn from_openpi_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_openpi_str(&text, &path.display().to_string())
    }

    /// [`Self::from_openpi_json`] on a string; `source` names it in errors.
    pub fn from_openpi_str(json: &str, source: &str) -> Result<Self> {
        let root: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| Error::Config(format!("{source}: not JSON: {e}")))?;
        let Some(stats) = root.get("norm_stats").and_then(|v| v.as_object()) else {
            bail_config!("{source}: no `norm_stats` object (not an openpi norm_stats.json?)");
        };
        let mut features = BTreeMap::new();
        for (key, feature) in stats {
            let Some(feature) = feature.as_object() else {
                bail_config!("{source}: `norm_stats.{key}` is not an object");
            };
            let mut out = BTreeMap::new();
            for (stat, values) in feature {
                if values.is_null() {
                    continue; // q01/q99 are null when the quantiles were not computed
                }
                let parsed: Option<Vec<f64>> = values
                    .as_array()
                    .and_then(|a| a.iter().map(|v| v.as_f64()).collect());
                let Some(parsed) = parsed else {
                    bail_config!("{source}: `norm_stats.{key}.{stat}` is not a list of numbers");
                };
                out.insert(stat.clone(), parsed);
            }
            features.insert(key.clone(), out);
        }
        Ok(Self {
            source: source.to_string(),
            format: StatsFormat::OpenPi,
            eps: OPENPI_EPS,
            features,
        })
    }

    /// Reads lerobot's normalizer state (`policy_preprocessor_step_*_normalizer_processor.safetensors`
    /// or the postprocessor's unnormalizer file): flat tensors named `{feature}.{stat}`, e.g.
    /// `observation.state.mean`, `action.std` (`_NormalizationMixin.state_dict`). Values of any
    /// dtype are read as f32, as lerobot's `load_state_dict` does.
    pub fn from_lerobot_safetensors(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let source = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: source.clone(),
            source: e,
        })?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| Error::Config(format!("{source}: not a safetensors file: {e}")))?;
        let mut features: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        for (name, t) in tensors {
            let Some((key, stat)) = name.rsplit_once('.') else {
                bail_config!("{source}: tensor `{name}` is not named `feature.stat`");
            };
            let values: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            features.entry(key.to_string()).or_default().insert(
                stat.to_string(),
                values.into_iter().map(f64::from).collect(),
            );
        }
        Ok(Self {
            source,
            format: StatsFormat::LeRobot,
            eps: LEROBOT_EPS,
            features,
        })
    }

    /// lerobot stats with the `eps` of the processor step that owns them (its saved `config.eps`).
    pub fn with_lerobot_eps(mut self, eps: f64) -> Result<Self> {
        if self.format != StatsFormat::LeRobot {
            bail_config!("{}: only lerobot normalizer stats take an eps", self.source);
        }
        if !(eps.is_finite() && eps >= 0.0) {
            bail_config!("{}: eps {eps} is not a non-negative number", self.source);
        }
        self.eps = eps;
        Ok(self)
    }

    pub fn format(&self) -> StatsFormat {
        self.format
    }

    /// The file the stats came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Feature names with stats.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.features.keys().map(String::as_str)
    }

    /// One statistic of one feature; the error names both and the file.
    pub fn stat(&self, key: &str, stat: &str) -> Result<&[f64]> {
        let Some(feature) = self.features.get(key) else {
            let have: Vec<&str> = self.keys().collect();
            bail_config!(
                "stats key `{key}.{stat}` not found in {}: no feature `{key}` (features: {have:?})",
                self.source
            );
        };
        let Some(values) = feature.get(stat) else {
            let have: Vec<&str> = feature.keys().map(String::as_str).collect();
            bail_config!(
                "stats key `{key}.{stat}` not found in {} (`{key}` has {have:?})",
                self.source
            );
        };
        Ok(values)
    }

    /// The normalizer for one feature in one mode, with this file's formulas.
    pub fn normalizer(&self, key: &str, mode: NormMode) -> Result<Normalizer> {
        if self.format == StatsFormat::OpenPi
            && matches!(mode, NormMode::MinMax | NormMode::Quantile10)
        {
            bail_config!(
                "{}: openpi normalizes with mean/std or q01/q99 quantiles, not {mode:?}",
                self.source
            );
        }
        let Some([a, b]) = mode.stat_names() else {
            return Ok(Normalizer::identity(key, &self.source, self.format));
        };
        let lo = self.stat(key, a)?.to_vec();
        let hi = self.stat(key, b)?;
        if lo.len() != hi.len() || lo.is_empty() {
            bail_config!(
                "{}: `{key}` has {} `{a}` and {} `{b}` values",
                self.source,
                lo.len(),
                hi.len()
            );
        }
        // Stats that are not finite as f32 (NaN, or |v| > 3.4e38 such as a std of 1e39) would turn
        // every action into NaN / ±inf: refuse them here, at load (issue 13).
        for (stat, values) in [(a, &lo[..]), (b, hi)] {
            if let Some((i, v)) = values
                .iter()
                .enumerate()
                .find(|(_, v)| v.is_nan() || v.abs() > f32::MAX as f64)
            {
                bail_config!(
                    "{}: `{key}.{stat}[{i}]` = {v:e} is not a finite f32; refusing statistics that \
                     would make the actions non-finite",
                    self.source
                );
            }
        }
        let (den, inv_den): (Vec<f64>, Vec<f64>) = lo
            .iter()
            .zip(hi)
            .map(|(&lo, &hi)| match (self.format, mode) {
                // transforms.py: (x - mean) / (std + 1e-6); x * (std + 1e-6) + mean.
                (StatsFormat::OpenPi, NormMode::MeanStd) => (hi + OPENPI_EPS, hi + OPENPI_EPS),
                // transforms.py: (x - q01) / (q99 - q01 + 1e-6) * 2 - 1, and its inverse.
                (StatsFormat::OpenPi, _) => {
                    let d = hi - lo + OPENPI_EPS;
                    (d, d)
                }
                // normalize_processor.py: (x - mean) / (std + eps), but x * std + mean back.
                (StatsFormat::LeRobot, NormMode::MeanStd) => (hi + self.eps, hi),
                // normalize_processor.py: a zero range becomes eps, both ways.
                (StatsFormat::LeRobot, _) => {
                    let d = if hi - lo == 0.0 { self.eps } else { hi - lo };
                    (d, d)
                }
            })
            .unzip();
        Ok(Normalizer {
            key: key.to_string(),
            source: self.source.clone(),
            format: self.format,
            mode,
            lo,
            den,
            inv_den,
        })
    }
}

/// (Un)normalization of one feature.
///
/// Forward: `(x - lo) / den` for mean/std, `(x - lo) / den * 2 - 1` for the ranges, with `lo` the
/// mean, q01 or min. Computed in f64. Length rules follow upstream: openpi slices the stats to a
/// shorter input when normalizing and pads them (mean 0, std 1; quantiles pass through) for a
/// longer one when unnormalizing (`transforms.py`); lerobot's tensors must match exactly.
#[derive(Debug, Clone)]
pub struct Normalizer {
    key: String,
    source: String,
    format: StatsFormat,
    mode: NormMode,
    lo: Vec<f64>,
    den: Vec<f64>,
    inv_den: Vec<f64>,
}

impl Normalizer {
    /// [`NormMode::Identity`]: values pass unchanged, whatever their length.
    pub fn identity(key: &str, source: &str, format: StatsFormat) -> Self {
        Self {
            key: key.to_string(),
            source: source.to_string(),
            format,
            mode: NormMode::Identity,
            lo: Vec::new(),
            den: Vec::new(),
            inv_den: Vec::new(),
        }
    }

    /// Number of dims the stats cover (0 for [`NormMode::Identity`]).
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    pub fn mode(&self) -> NormMode {
        self.mode
    }

    pub fn format(&self) -> StatsFormat {
        self.format
    }

    fn is_range(&self) -> bool {
        !matches!(self.mode, NormMode::MeanStd | NormMode::Identity)
    }

    /// Length check shared by both directions: openpi accepts `openpi_ok`, lerobot needs the
    /// exact stats width.
    fn check_len(&self, len: usize, openpi_ok: bool) -> Result<()> {
        let ok = match self.format {
            StatsFormat::OpenPi => openpi_ok,
            StatsFormat::LeRobot => len == self.dim(),
        };
        if !ok {
            bail_input!(
                "`{}` has {len} values but the stats in {} cover {}",
                self.key,
                self.source,
                self.dim()
            );
        }
        Ok(())
    }

    /// Normalizes one vector (openpi: `len <= dim`; lerobot: `len == dim`; identity: any).
    pub fn normalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.mode == NormMode::Identity {
            return Ok(x.to_vec());
        }
        self.check_len(x.len(), x.len() <= self.dim())?;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let n = (v as f64 - self.lo[i]) / self.den[i];
                (if self.is_range() { n * 2.0 - 1.0 } else { n }) as f32
            })
            .collect())
    }

    /// Inverts [`Self::normalize`] on one vector (openpi: `len >= dim`; lerobot: `len == dim`).
    pub fn unnormalize(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.mode == NormMode::Identity {
            return Ok(x.to_vec());
        }
        self.check_len(x.len(), x.len() >= self.dim())?;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = v as f64;
                let out = match (self.lo.get(i), self.is_range()) {
                    (Some(&lo), false) => v * self.inv_den[i] + lo,
                    (Some(&lo), true) => (v + 1.0) / 2.0 * self.inv_den[i] + lo,
                    // openpi pads the stats: mean 0, std 1 (z-score); quantiles pass through.
                    (None, false) => v * (1.0 + OPENPI_EPS),
                    (None, true) => v,
                };
                out as f32
            })
            .collect())
    }
}

/// Zero-pads a vector to `dim` (openpi `pad_to_dim`, `PadStatesAndActions`; lerobot pi0
/// `pad_vector`). A longer vector is an error: it would not fit the model's projection.
pub fn pad_to_dim(x: &[f32], dim: usize) -> Result<Vec<f32>> {
    if x.len() > dim {
        bail_input!(
            "state has {} dims but the model takes at most {dim}",
            x.len()
        );
    }
    let mut out = x.to_vec();
    out.resize(dim, 0.0);
    Ok(out)
}

/// The state going in and the actions coming out of pi0.
#[derive(Debug, Clone)]
pub struct StateActionProcessor {
    state: Normalizer,
    actions: Normalizer,
    max_state_dim: usize,
    action_dim: usize,
    /// Actions the model predicts relative to the state (see [`DeltaActions`]).
    delta: Option<DeltaActions>,
    /// Per-dim (low, high) the raw state is clipped to before normalizing (what training did).
    state_clip: Option<(Vec<f32>, Vec<f32>)>,
}

impl StateActionProcessor {
    /// `max_state_dim` is the model's state width (32 for pi0, padded with zeros);
    /// `action_dim` is the robot's (e.g. 7 for LIBERO), kept from the model's output.
    pub fn new(
        state: Normalizer,
        actions: Normalizer,
        max_state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        if action_dim == 0 || max_state_dim == 0 {
            bail_config!(
                "state and action dims must be positive, got {max_state_dim} and {action_dim}"
            );
        }
        Ok(Self {
            state,
            actions,
            max_state_dim,
            action_dim,
            delta: None,
            state_clip: None,
        })
    }

    /// Clips the raw state to `[low, high]` per dim before normalizing (a checkpoint whose
    /// [`super::ProcessingRecord::state_clip`] says training did).
    pub fn with_state_clip(mut self, low: Vec<f32>, high: Vec<f32>) -> Result<Self> {
        if low.len() != high.len()
            || low
                .iter()
                .zip(&high)
                .any(|(l, h)| l.partial_cmp(h).is_none_or(|o| o.is_gt()))
        {
            bail_config!(
                "state clip bounds: {} lows and {} highs, each low ≤ its high required",
                low.len(),
                high.len()
            );
        }
        self.state_clip = Some((low, high));
        Ok(self)
    }

    /// The model predicts `delta` actions: [`Self::robot_actions`] adds the state back
    /// (openpi's `AbsoluteActions` after `Unnormalize`). The mask must fit the robot's actions.
    pub fn with_delta_actions(mut self, delta: Option<DeltaActions>) -> Result<Self> {
        if let Some(d) = &delta {
            if d.mask().len() > self.action_dim {
                bail_config!(
                    "the delta-action mask covers {} dims but the robot has {} action dims",
                    d.mask().len(),
                    self.action_dim
                );
            }
        }
        self.delta = delta.filter(|d| !d.is_noop());
        Ok(self)
    }

    pub fn delta_actions(&self) -> Option<&DeltaActions> {
        self.delta.as_ref()
    }

    /// Takes the state and action normalizers from a stats file under its format's standard
    /// names ([`OPENPI_STATE_KEY`]/[`OPENPI_ACTIONS_KEY`] or [`LEROBOT_STATE_KEY`]/
    /// [`LEROBOT_ACTION_KEY`]).
    pub fn from_stats(
        stats: &NormStatsFile,
        mode: NormMode,
        max_state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        let (s, a) = match stats.format() {
            StatsFormat::OpenPi => (OPENPI_STATE_KEY, OPENPI_ACTIONS_KEY),
            StatsFormat::LeRobot => (LEROBOT_STATE_KEY, LEROBOT_ACTION_KEY),
        };
        Self::new(
            stats.normalizer(s, mode)?,
            stats.normalizer(a, mode)?,
            max_state_dim,
            action_dim,
        )
    }

    pub fn max_state_dim(&self) -> usize {
        self.max_state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Normalizes the robot state, then zero-pads it to `max_state_dim` (openpi: `Normalize`
    /// before `PadStatesAndActions`; lerobot: the preprocessor before the model's `pad_vector`).
    pub fn prepare_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        if state.len() > self.max_state_dim {
            bail_input!(
                "state has {} dims but the model takes at most {}",
                state.len(),
                self.max_state_dim
            );
        }
        let clipped;
        let state = match &self.state_clip {
            Some((lo, hi)) => {
                if state.len() > lo.len() {
                    bail_input!(
                        "state has {} dims but the clip bounds cover {}",
                        state.len(),
                        lo.len()
                    );
                }
                clipped = state
                    .iter()
                    .zip(lo.iter().zip(hi))
                    .map(|(&v, (&l, &h))| v.clamp(l, h))
                    .collect::<Vec<f32>>();
                &clipped[..]
            }
            None => state,
        };
        pad_to_dim(&self.state.normalize(state)?, self.max_state_dim)
    }

    /// Turns model actions `[..., model_action_dim]` into robot actions `[..., action_dim]`
    /// (f32, same device): unnormalized, then cut to `action_dim`.
    ///
    /// openpi unnormalizes the padded vector, then cuts (`Unnormalize`, then e.g. `LiberoOutputs`);
    /// lerobot cuts in the model, then unnormalizes. The maps are elementwise, so the two orders
    /// give the same values; each format keeps its own order for its length rules.
    pub fn postprocess_actions(&self, actions: &Tensor) -> Result<Tensor> {
        let dims = actions.dims().to_vec();
        let Some(&d) = dims.last() else {
            bail_input!("actions must have at least one dim, got a scalar");
        };
        if d < self.action_dim {
            bail_input!(
                "model actions have {d} dims, fewer than the robot's {}",
                self.action_dim
            );
        }
        let flat: Vec<f32> = actions.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let mut out = Vec::with_capacity(flat.len() / d * self.action_dim);
        for row in flat.chunks(d) {
            match self.actions.format() {
                StatsFormat::OpenPi => {
                    let full = self.actions.unnormalize(row)?;
                    out.extend_from_slice(&full[..self.action_dim]);
                }
                StatsFormat::LeRobot => {
                    out.extend(self.actions.unnormalize(&row[..self.action_dim])?);
                }
            }
        }
        let mut shape = dims;
        *shape.last_mut().unwrap() = self.action_dim;
        Ok(Tensor::from_vec(out, shape, actions.device())?)
    }

    /// What the robot executes: [`Self::postprocess_actions`], then, for a delta-action model,
    /// the raw (unnormalized) `state` of the observation added back ([`DeltaActions::to_absolute`]).
    pub fn robot_actions(&self, actions: &Tensor, state: &[f32]) -> Result<Tensor> {
        let out = self.postprocess_actions(actions)?;
        let Some(delta) = &self.delta else {
            return Ok(out);
        };
        let shape = out.dims().to_vec();
        let mut flat: Vec<f32> = out.flatten_all()?.to_vec1()?;
        delta.to_absolute(&mut flat, self.action_dim, state)?;
        Ok(Tensor::from_vec(flat, shape, out.device())?)
    }
}
