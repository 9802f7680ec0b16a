//! OFT's action and proprio normalization (`NormalizationType.BOUNDS_Q99`) from a checkpoint's
//! `dataset_statistics.json`: proprio in (`experiments/robot/openvla_utils.py`
//! `normalize_proprio`), actions out (`modeling_prismatic.py` `_unnormalize_actions`). Computed
//! in f64, as the official numpy code does.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::error::{bail_config, bail_input};
use crate::Result;

/// The `+ 1e-8` both official formulas add to `q99 - q01`.
const RANGE_EPS: f64 = 1e-8;

/// One entry of `dataset_statistics.json` (`action` or `proprio`): the bounds and the optional
/// mask of dimensions that are normalized (absent = all; LIBERO's action mask leaves the
/// gripper raw).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Bounds {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

impl Bounds {
    fn check(&self, what: &str, dim: usize) -> Result<()> {
        if self.q01.len() != dim || self.q99.len() != dim {
            bail_config!(
                "{what}: q01 has {} and q99 {} entries, the model's dimension is {dim}",
                self.q01.len(),
                self.q99.len()
            );
        }
        if let Some(m) = &self.mask {
            if m.len() != dim {
                bail_config!("{what}: mask has {} entries, expected {dim}", m.len());
            }
        }
        if let Some(i) = (0..dim).find(|&i| !self.q01[i].is_finite() || !self.q99[i].is_finite()) {
            bail_config!("{what}: q01/q99 entry {i} is not finite");
        }
        Ok(())
    }

    /// BOUNDS_Q99 of rows of this dimension: `clip(where(mask, 2(x − q01)/(q99 − q01 + 1e-8) −
    /// 1, x), −1, 1)` (`what` names the values in errors).
    fn normalize(&self, values: &[f64], what: &str) -> Result<Vec<f64>> {
        let dim = self.q01.len();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            bail_input!("{what} value {i} is not finite");
        }
        Ok(values
            .iter()
            .enumerate()
            .map(|(j, &x)| {
                let i = j % dim;
                let y = if self.masked(i) {
                    2.0 * (x - self.q01[i]) / (self.q99[i] - self.q01[i] + RANGE_EPS) - 1.0
                } else {
                    x
                };
                y.clamp(-1.0, 1.0)
            })
            .collect())
    }

    fn masked(&self, i: usize) -> bool {
        self.mask.as_ref().is_none_or(|m| m[i])
    }
}

#[derive(Debug, Clone, Deserialize)]
struct Entry {
    action: Bounds,
    #[serde(default)]
    proprio: Option<Bounds>,
}

/// The statistics of one dataset (`unnorm_key`), checked against the model's dimensions.
#[derive(Debug, Clone, PartialEq)]
pub struct OftNormStats {
    pub unnorm_key: String,
    pub action: Bounds,
    pub proprio: Option<Bounds>,
}

impl OftNormStats {
    /// Picks `unnorm_key` from `dataset_statistics.json`'s text (`_check_unnorm_key`: without a
    /// key the file must hold exactly one dataset).
    pub fn from_json(
        text: &str,
        unnorm_key: Option<&str>,
        action_dim: usize,
        proprio_dim: Option<usize>,
    ) -> Result<Self> {
        let all: BTreeMap<String, serde_json::Value> = serde_json::from_str(text)
            .map_err(|e| crate::Error::Config(format!("dataset statistics: {e}")))?;
        let key = match unnorm_key {
            Some(k) if all.contains_key(k) => k.to_string(),
            Some(k) => bail_config!(
                "dataset statistics have no unnorm_key {k:?} (present: {:?})",
                all.keys().collect::<Vec<_>>()
            ),
            None if all.len() == 1 => all.keys().next().unwrap().clone(),
            None => bail_config!(
                "dataset statistics hold {} datasets; pick one with unnorm_key (present: {:?})",
                all.len(),
                all.keys().collect::<Vec<_>>()
            ),
        };
        let entry: Entry = serde_json::from_value(all[&key].clone())
            .map_err(|e| crate::Error::Config(format!("dataset statistics {key:?}: {e}")))?;
        entry.action.check(&format!("{key}.action"), action_dim)?;
        let proprio = match (proprio_dim, entry.proprio) {
            (Some(d), Some(p)) => {
                p.check(&format!("{key}.proprio"), d)?;
                Some(p)
            }
            (Some(_), None) => {
                bail_config!("dataset statistics {key:?} have no proprio entry (use_proprio)")
            }
            (None, p) => p,
        };
        Ok(Self {
            unnorm_key: key,
            action: entry.action,
            proprio,
        })
    }

    /// `normalize_proprio`: `clip(where(mask, 2(x − q01)/(q99 − q01 + 1e-8) − 1, x), −1, 1)`.
    pub fn normalize_proprio(&self, proprio: &[f64]) -> Result<Vec<f64>> {
        let Some(p) = &self.proprio else {
            bail_input!("these statistics have no proprio entry")
        };
        if proprio.len() != p.q01.len() {
            bail_input!(
                "proprio has {} values, the statistics {}",
                proprio.len(),
                p.q01.len()
            );
        }
        p.normalize(proprio, "proprio")
    }

    /// The training side's action normalization (the RLDS pipeline's BOUNDS_Q99,
    /// `normalize_action_and_proprio`): `clip(where(mask, 2(a − q01)/(q99 − q01 + 1e-8) − 1, a),
    /// −1, 1)` per action row.
    pub fn normalize_actions(&self, actions: &[f64]) -> Result<Vec<f64>> {
        let a = &self.action;
        let dim = a.q01.len();
        if !actions.len().is_multiple_of(dim) {
            bail_input!("{} action values are not rows of {dim}", actions.len());
        }
        a.normalize(actions, "action")
    }

    /// Bounds computed from data rows, as OFT's dataset statistics are (`np.quantile(x, 0.01)`
    /// and `0.99` per dimension, linear interpolation); `action_mask` as the dataset's (LIBERO:
    /// every dim but the gripper).
    pub fn from_rows(
        unnorm_key: &str,
        actions: &[&[f32]],
        action_mask: Option<Vec<bool>>,
        proprio: Option<&[&[f32]]>,
    ) -> Result<Self> {
        let bounds = |rows: &[&[f32]], what: &str| -> Result<Bounds> {
            let Some(dim) = rows.first().map(|r| r.len()) else {
                bail_input!("no {what} rows to compute statistics from");
            };
            let mut q01 = Vec::with_capacity(dim);
            let mut q99 = Vec::with_capacity(dim);
            for d in 0..dim {
                let mut col: Vec<f64> = rows.iter().map(|r| r[d] as f64).collect();
                if let Some(i) = col.iter().position(|v| !v.is_finite()) {
                    bail_input!("{what} row {i} dim {d} is not finite");
                }
                col.sort_by(f64::total_cmp);
                q01.push(quantile(&col, 0.01));
                q99.push(quantile(&col, 0.99));
            }
            Ok(Bounds {
                q01,
                q99,
                mask: None,
            })
        };
        let mut action = bounds(actions, "action")?;
        if let Some(m) = action_mask {
            if m.len() != action.q01.len() {
                bail_input!(
                    "action mask has {} entries, actions {}",
                    m.len(),
                    action.q01.len()
                );
            }
            action.mask = Some(m);
        }
        let proprio = proprio.map(|p| bounds(p, "proprio")).transpose()?;
        Ok(Self {
            unnorm_key: unnorm_key.to_string(),
            action,
            proprio,
        })
    }

    /// The `dataset_statistics.json` text of these statistics (one dataset).
    pub fn to_json(&self) -> serde_json::Value {
        let b = |b: &Bounds| {
            let mut v = serde_json::json!({"q01": b.q01, "q99": b.q99});
            if let Some(m) = &b.mask {
                v["mask"] = serde_json::json!(m);
            }
            v
        };
        let mut entry = serde_json::json!({"action": b(&self.action)});
        if let Some(p) = &self.proprio {
            entry["proprio"] = b(p);
        }
        serde_json::json!({ self.unnorm_key.clone(): entry })
    }

    /// `_unnormalize_actions`: `where(mask, 0.5(a + 1)(q99 − q01 + 1e-8) + q01, a)` per action
    /// row (`actions` row-major `[n, ACTION_DIM]`).
    pub fn unnormalize_actions(&self, actions: &[f64]) -> Result<Vec<f64>> {
        let a = &self.action;
        let dim = a.q01.len();
        if !actions.len().is_multiple_of(dim) {
            bail_input!("{} action values are not rows of {dim}", actions.len());
        }
        Ok(actions
            .iter()
            .enumerate()
            .map(|(j, &v)| {
                let i = j % dim;
                if a.masked(i) {
                    0.5 * (v + 1.0) * (a.q99[i] - a.q01[i] + RANGE_EPS) + a.q01[i]
                } else {
                    v
                }
            })
            .collect())
    }
}

/// numpy's default (`linear`) quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}
