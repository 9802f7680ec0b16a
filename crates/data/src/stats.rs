//! Per-dimension clipping and normalization statistics (paper Appendix, "Data sampling": state
//! and actions are clipped at the training split's 1st/99th percentiles, then z-scored), and
//! openpi's `norm_stats.json` (`src/openpi/shared/normalize.py`) for the trained policy.
//!
//! The z-score is openpi's `Normalize._normalize` / `Unnormalize._unnormalize`
//! (`src/openpi/transforms.py`): `(x - mean) / (std + 1e-6)` and `x * (std + 1e-6) + mean`, so
//! on in-range values [`ClipNorm::apply`] equals what `strata_models::processing::Normalizer`
//! computes from the written file.

use std::path::Path;

use serde::{Deserialize, Serialize};
use strata_base::OPENPI_EPS;

use crate::{Error, Result};

/// Clip to `[q01, q99]`, then z-score with the clipped values' `mean`/`std` (per dimension).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipNorm {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// `np.quantile(sorted, q)` with numpy's default `method="linear"`: virtual index `(n - 1)·q`,
/// and numpy's `_lerp` (`b - (b - a)(1 - γ)` for `γ ≥ 0.5`).
fn quantile_linear(sorted: &[f64], q: f64) -> f64 {
    let virtual_index = (sorted.len() - 1) as f64 * q;
    let lo = virtual_index.floor();
    let gamma = virtual_index - lo;
    let lo = lo as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    numpy_lerp(sorted[lo], sorted[hi], gamma)
}

/// numpy's `_lerp(a, b, γ)` as `np.quantile` uses it: `b - (b - a)(1 - γ)` for `γ ≥ 0.5`.
pub(crate) fn numpy_lerp(a: f64, b: f64, gamma: f64) -> f64 {
    let diff = b - a;
    if gamma >= 0.5 {
        b - diff * (1.0 - gamma)
    } else {
        a + diff * gamma
    }
}

impl ClipNorm {
    /// Fits on the training rows (one row per frame): per dimension the 1st/99th percentiles
    /// as `np.quantile` (linear), then the mean and population std (ddof 0, two passes in f64)
    /// of the values clipped to them. openpi's `RunningStats` gets its quantiles from 5000-bin
    /// histograms; these are exact.
    pub fn fit(rows: &[&[f32]]) -> Result<Self> {
        let Some(first) = rows.first() else {
            return Err(Error::Input("clip/norm stats: no rows".into()));
        };
        let dim = first.len();
        if dim == 0 {
            return Err(Error::Input("clip/norm stats: row 0 is empty".into()));
        }
        for (r, row) in rows.iter().enumerate() {
            if row.len() != dim {
                return Err(Error::Input(format!(
                    "clip/norm stats: row {r} has {} values, row 0 has {dim}",
                    row.len()
                )));
            }
            if let Some(d) = row.iter().position(|v| !v.is_finite()) {
                return Err(Error::Input(format!(
                    "clip/norm stats: row {r} dim {d} is {}",
                    row[d]
                )));
            }
        }
        let n = rows.len() as f64;
        let mut out = Self {
            q01: Vec::with_capacity(dim),
            q99: Vec::with_capacity(dim),
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
        };
        let mut column = Vec::with_capacity(rows.len());
        for d in 0..dim {
            column.clear();
            column.extend(rows.iter().map(|row| row[d] as f64));
            column.sort_by(f64::total_cmp);
            // Quantiles rounded to f32 first: the clip uses the stored bounds.
            let q01 = quantile_linear(&column, 0.01) as f32;
            let q99 = quantile_linear(&column, 0.99) as f32;
            let (lo, hi) = (q01 as f64, q99 as f64);
            let clipped = column.iter().map(|&v| v.max(lo).min(hi));
            let mean = clipped.clone().sum::<f64>() / n;
            let var = clipped.map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
            out.q01.push(q01);
            out.q99.push(q99);
            out.mean.push(mean as f32);
            out.std.push(var.sqrt() as f32);
        }
        Ok(out)
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    fn check(&self, len: usize, what: &str) -> Result<()> {
        let d = self.dim();
        if self.q01.len() != d || self.q99.len() != d || self.std.len() != d {
            return Err(Error::Input(format!(
                "clip/norm stats: q01/q99/mean/std have {}/{}/{}/{} values",
                self.q01.len(),
                self.q99.len(),
                d,
                self.std.len()
            )));
        }
        if len != d {
            return Err(Error::Input(format!(
                "clip/norm stats: {what} has {len} values, the stats cover {d}"
            )));
        }
        Ok(())
    }

    /// Clip to `[q01, q99]`, then `(x - mean) / (std + 1e-6)` (in f64). NaN stays NaN.
    pub fn apply(&self, x: &[f32]) -> Result<Vec<f32>> {
        self.check(x.len(), "input")?;
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let v = (v as f64).max(self.q01[i] as f64).min(self.q99[i] as f64);
                ((v - self.mean[i] as f64) / (self.std[i] as f64 + OPENPI_EPS)) as f32
            })
            .collect())
    }

    /// `y * (std + 1e-6) + mean`: inverts the z-score (not the clip).
    pub fn invert(&self, y: &[f32]) -> Result<Vec<f32>> {
        self.check(y.len(), "normalized input")?;
        Ok(y.iter()
            .enumerate()
            .map(|(i, &v)| {
                (v as f64 * (self.std[i] as f64 + OPENPI_EPS) + self.mean[i] as f64) as f32
            })
            .collect())
    }
}

/// One feature of openpi's file, fields in `NormStats` order. Values are the f64 of each f32, as
/// numpy's `tolist()` gives them (and written in their shortest round-trip form, as Python does).
#[derive(Serialize, Deserialize)]
pub(crate) struct OpenPiFeature {
    pub(crate) mean: Vec<f64>,
    pub(crate) std: Vec<f64>,
    pub(crate) q01: Option<Vec<f64>>,
    pub(crate) q99: Option<Vec<f64>>,
}

#[derive(Serialize, Deserialize)]
struct OpenPiStats {
    state: OpenPiFeature,
    actions: OpenPiFeature,
}

#[derive(Serialize, Deserialize)]
struct OpenPiFile {
    norm_stats: OpenPiStats,
}

fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

impl From<&ClipNorm> for OpenPiFeature {
    fn from(c: &ClipNorm) -> Self {
        Self {
            mean: widen(&c.mean),
            std: widen(&c.std),
            q01: Some(widen(&c.q01)),
            q99: Some(widen(&c.q99)),
        }
    }
}

/// Writes openpi's `norm_stats.json` (`normalize.save`: `{"norm_stats": {"state": {"mean",
/// "std", "q01", "q99"}, "actions": {...}}}`, indent 2) at `path`, creating its folder.
///
/// Python reads the numbers back exactly. serde_json without its `float_roundtrip` feature (how
/// `NormStatsFile` reads them) can land an f64 ulp or two off on some 17-digit decimals, which
/// no decimal form avoids for every value; the f32 [`read_openpi_norm_stats`] returns are exact.
pub fn write_openpi_norm_stats(
    path: impl AsRef<Path>,
    state: &ClipNorm,
    actions: &ClipNorm,
) -> Result<()> {
    state.check(state.dim(), "state")?;
    actions.check(actions.dim(), "actions")?;
    write_openpi_file(path.as_ref(), state.into(), actions.into())
}

/// Writes `{"norm_stats": {"state": ..., "actions": ...}}` (indent 2) at `path`, creating its
/// folder; a non-finite value is an error (JSON has no NaN / inf).
pub(crate) fn write_openpi_file(
    path: &Path,
    state: OpenPiFeature,
    actions: OpenPiFeature,
) -> Result<()> {
    for (key, f) in [("state", &state), ("actions", &actions)] {
        let quantiles = f.q01.iter().chain(f.q99.iter());
        let all = [&f.mean, &f.std].into_iter().chain(quantiles);
        if let Some(v) = all.flat_map(|v| v.iter()).find(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "{}: `{key}` stats hold {v}, which JSON cannot represent",
                path.display()
            )));
        }
    }
    let file = OpenPiFile {
        norm_stats: OpenPiStats { state, actions },
    };
    let text = serde_json::to_string_pretty(&file)
        .map_err(|e| Error::format(path, format!("cannot serialize: {e}")))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    std::fs::write(path, text).map_err(|e| Error::io(path, e))
}

/// Reads back `(state, actions)` from an openpi `norm_stats.json` that has quantiles.
pub fn read_openpi_norm_stats(path: impl AsRef<Path>) -> Result<(ClipNorm, ClipNorm)> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let file: OpenPiFile = serde_json::from_str(&text)
        .map_err(|e| Error::format(path, format!("not an openpi norm_stats.json: {e}")))?;
    let convert = |key: &str, f: OpenPiFeature| -> Result<ClipNorm> {
        let narrow = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        let (Some(q01), Some(q99)) = (f.q01, f.q99) else {
            return Err(Error::format(
                path,
                format!("`norm_stats.{key}` has no q01/q99"),
            ));
        };
        let c = ClipNorm {
            q01: narrow(q01),
            q99: narrow(q99),
            mean: narrow(f.mean),
            std: narrow(f.std),
        };
        c.check(c.dim(), key)
            .map_err(|e| Error::format(path, format!("`norm_stats.{key}`: {e}")))?;
        Ok(c)
    };
    Ok((
        convert("state", file.norm_stats.state)?,
        convert("actions", file.norm_stats.actions)?,
    ))
}
