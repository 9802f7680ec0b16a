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

use crate::Result;

/// The paper's kinds of "metric or relational concept" an instruction can name (Appendix
/// "Router Warm-up and Weak Supervision", lines 865–868 of the paper).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    RelativeDirection,
    Containment,
    Stacking,
    Occlusion,
    Between,
    DepthSelection,
}

/// One lexicon entry: a phrase (matched case-insensitively on whole words) and the relation it
/// names.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorPhrase {
    pub relation: Relation,
    pub phrase: String,
}

/// The built-in instruction-prior lexicon (the paper names the relations, not the words: the
/// phrases are strata's; `TrainConfig::prior_lexicon` replaces them). Checked in order, so an
/// instruction is reported under its first match. Readings of the LIBERO instructions that are
/// a judgement call (the test `every_libero_instruction_has_its_label` lists all 40):
/// - **"in the basket / bowl / drawer / microwave", "inside"** are containment: the object ends
///   up enclosed by another, which is the paper's containment.
/// - **"next to", "beside", "close to", "far from", "away from"** are relative directions
///   (proximity between two objects is a direction-free relative position; the paper's list has
///   no separate proximity entry).
/// - **"the left plate", "the right plate"**, and **"top / middle / bottom drawer"** select an
///   object by its relative position: relative direction.
/// - **"on top of"** is stacking; a bare **"on the plate / stove / cabinet"** (support) is none
///   of the paper's relations and stays negative, so e.g. "put the bowl on the plate" and "turn
///   on the stove" get no prior — their g_k decides.
/// - **"front", "back"** ("the front of the stove", "the back compartment") are depth-dependent
///   selection.
pub const PRIOR_LEXICON: &[(Relation, &str)] = &[
    (Relation::Between, "between"),
    (Relation::Between, "center of"),
    (Relation::Occlusion, "occluded"),
    (Relation::Occlusion, "hidden"),
    (Relation::Occlusion, "covered"),
    (Relation::Occlusion, "obscured"),
    (Relation::Occlusion, "behind"),
    (Relation::Stacking, "stack"),
    (Relation::Stacking, "on top of"),
    (Relation::Stacking, "on top"),
    (Relation::Stacking, "atop"),
    (Relation::Stacking, "tower"),
    (Relation::RelativeDirection, "left of"),
    (Relation::RelativeDirection, "right of"),
    (Relation::RelativeDirection, "to the left"),
    (Relation::RelativeDirection, "to the right"),
    (Relation::RelativeDirection, "left"),
    (Relation::RelativeDirection, "right"),
    (Relation::RelativeDirection, "in front of"),
    (Relation::RelativeDirection, "above"),
    (Relation::RelativeDirection, "below"),
    (Relation::RelativeDirection, "under"),
    (Relation::RelativeDirection, "beneath"),
    (Relation::RelativeDirection, "over"),
    (Relation::RelativeDirection, "next to"),
    (Relation::RelativeDirection, "beside"),
    (Relation::RelativeDirection, "close to"),
    (Relation::RelativeDirection, "far from"),
    (Relation::RelativeDirection, "away from"),
    (Relation::RelativeDirection, "top drawer"),
    (Relation::RelativeDirection, "bottom drawer"),
    (Relation::RelativeDirection, "middle drawer"),
    (Relation::RelativeDirection, "middle"),
    (Relation::Containment, "in the"),
    (Relation::Containment, "into"),
    (Relation::Containment, "inside"),
    (Relation::Containment, "out of"),
    (Relation::Containment, "onto"),
    (Relation::DepthSelection, "closest"),
    (Relation::DepthSelection, "nearest"),
    (Relation::DepthSelection, "farthest"),
    (Relation::DepthSelection, "furthest"),
    (Relation::DepthSelection, "nearer"),
    (Relation::DepthSelection, "farther"),
    (Relation::DepthSelection, "near"),
    (Relation::DepthSelection, "far"),
    (Relation::DepthSelection, "front"),
    (Relation::DepthSelection, "back"),
    (Relation::DepthSelection, "edge"),
];

/// [`PRIOR_LEXICON`] as config entries.
pub fn default_lexicon() -> Vec<PriorPhrase> {
    PRIOR_LEXICON
        .iter()
        .map(|&(relation, phrase)| PriorPhrase {
            relation,
            phrase: phrase.to_string(),
        })
        .collect()
}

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

/// The first lexicon entry the instruction contains (as a whole-word sequence).
pub fn prior_match<'a>(instruction: &str, lexicon: &'a [PriorPhrase]) -> Option<&'a PriorPhrase> {
    let w = words(instruction);
    lexicon.iter().find(|e| {
        let p = words(&e.phrase);
        !p.is_empty() && w.windows(p.len()).any(|win| win == p.as_slice())
    })
}

/// Whether the instruction names a relation of the built-in lexicon.
pub fn instruction_prior(instruction: &str) -> bool {
    prior_match(instruction, &default_lexicon()).is_some()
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
#[derive(Debug, Clone)]
pub struct WeakLabeler {
    gains: Option<GainTable>,
    lexicon: Vec<PriorPhrase>,
}

impl Default for WeakLabeler {
    fn default() -> Self {
        Self::new(None)
    }
}

impl WeakLabeler {
    /// The built-in lexicon and `gains` (none: the prior alone labels).
    pub fn new(gains: Option<GainTable>) -> Self {
        Self {
            gains,
            lexicon: default_lexicon(),
        }
    }

    /// Another lexicon (`TrainConfig::prior_lexicon`); `None` keeps the built-in one.
    pub fn with_lexicon(mut self, lexicon: Option<Vec<PriorPhrase>>) -> Self {
        if let Some(l) = lexicon {
            self.lexicon = l;
        }
        self
    }

    /// The same lexicon with `gains`.
    pub fn with_gains(mut self, gains: GainTable) -> Self {
        self.gains = Some(gains);
        self
    }

    /// The gain table in use.
    pub fn gains(&self) -> Option<&GainTable> {
        self.gains.as_ref()
    }

    /// `Some(1.0)`, `Some(0.0)` or `None` (unlabelled).
    pub fn label(&self, instruction: &str) -> Option<f32> {
        let prior = prior_match(instruction, &self.lexicon).is_some();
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
