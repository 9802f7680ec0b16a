//! Weak router supervision (paper Appendix "Router Warm-up and Weak Supervision").
//!
//! A sample's gate label y_gate comes from two signals: an *instruction prior* (the instruction
//! names a metric or relational relation that 2D appearance alone does not settle) and the
//! task's measured *geometry gain* g_k = (L_base − L_geo) / (L_base + ε) on the dev split
//! (`strata gain`). Prior OR g_k ≥ 0.02 → 1; prior negative AND g_k ≤ 0.005 → 0; otherwise the
//! sample is unlabelled and contributes no gate loss.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use strata_models::Result;

/// The instruction-prior lexicon: phrases that ask for metric or relational 3D reasoning.
/// Matched case-insensitively on whole words of the cleaned instruction.
///
/// | relation | phrases |
/// |---|---|
/// | relative direction | left of, right of, to the left, to the right, in front of, behind, above, below, under, beneath, over |
/// | containment | in the, into, inside, out of, onto, on top of |
/// | stacking | stack, on top, atop, tower |
/// | occlusion | occluded, hidden, covered, obscured, behind |
/// | between | between, middle, center of |
/// | depth-dependent selection | closest, nearest, farthest, furthest, near, far, front, back, nearer, farther |
/// | metric placement | next to, beside, close to, far from, away from, top drawer, bottom drawer, middle drawer, edge |
pub const PRIOR_LEXICON: &[&str] = &[
    // relative direction
    "left of",
    "right of",
    "to the left",
    "to the right",
    "in front of",
    "behind",
    "above",
    "below",
    "under",
    "beneath",
    "over",
    // containment
    "in the",
    "into",
    "inside",
    "out of",
    "onto",
    "on top of",
    // stacking
    "stack",
    "on top",
    "atop",
    "tower",
    // occlusion
    "occluded",
    "hidden",
    "covered",
    "obscured",
    // between
    "between",
    "middle",
    "center of",
    // depth-dependent selection
    "closest",
    "nearest",
    "farthest",
    "furthest",
    "near",
    "far",
    "front",
    "back",
    "nearer",
    "farther",
    // metric placement
    "next to",
    "beside",
    "close to",
    "far from",
    "away from",
    "top drawer",
    "bottom drawer",
    "middle drawer",
    "edge",
];

/// Thresholds on g_k.
pub const GAIN_POSITIVE: f64 = 0.02;
pub const GAIN_NEGATIVE: f64 = 0.005;

fn words(text: &str) -> Vec<String> {
    text.to_lowercase()
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_string)
        .collect()
}

/// Whether the instruction matches a lexicon phrase (whole-word sequence).
pub fn instruction_prior(instruction: &str) -> bool {
    let w = words(instruction);
    PRIOR_LEXICON.iter().any(|phrase| {
        let p = words(phrase);
        !p.is_empty() && w.windows(p.len()).any(|win| win == p.as_slice())
    })
}

/// One task's row of the gain table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskGain {
    /// Dev flow loss with geometry disabled.
    pub l_base: f64,
    /// Dev flow loss with geometry enabled (α = 1).
    pub l_geo: f64,
    pub gain: f64,
    /// Dev samples measured.
    pub samples: usize,
}

/// `strata gain`'s output: per task (instruction string) g_k.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GainTable {
    pub tasks: BTreeMap<String, TaskGain>,
    /// ε of g_k's denominator.
    pub eps: f64,
}

impl GainTable {
    pub fn gain(l_base: f64, l_geo: f64, eps: f64) -> f64 {
        (l_base - l_geo) / (l_base + eps)
    }

    pub fn load(path: &Path) -> Result<Self> {
        crate::io::read_json(path)
    }
}

/// y_gate per instruction.
#[derive(Debug, Clone, Default)]
pub struct WeakLabeler {
    gains: Option<GainTable>,
}

impl WeakLabeler {
    pub fn new(gains: Option<GainTable>) -> Self {
        Self { gains }
    }

    /// `Some(1.0)`, `Some(0.0)` or `None` (unlabelled).
    pub fn label(&self, instruction: &str) -> Option<f32> {
        let prior = instruction_prior(instruction);
        let g = self
            .gains
            .as_ref()
            .and_then(|t| t.tasks.get(instruction))
            .map(|r| r.gain);
        match (prior, g) {
            (true, _) => Some(1.0),
            (false, Some(g)) if g >= GAIN_POSITIVE => Some(1.0),
            (false, Some(g)) if g <= GAIN_NEGATIVE => Some(0.0),
            _ => None,
        }
    }
}
