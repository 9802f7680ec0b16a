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
        if let Some(i) = proprio.iter().position(|v| !v.is_finite()) {
            bail_input!("proprio value {i} is not finite");
        }
        Ok(proprio
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let y = if p.masked(i) {
                    2.0 * (x - p.q01[i]) / (p.q99[i] - p.q01[i] + RANGE_EPS) - 1.0
                } else {
                    x
                };
                y.clamp(-1.0, 1.0)
            })
            .collect())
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
