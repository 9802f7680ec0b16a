//! The training samplers of the paper's Appendix ("Data sampling"), on plain episode
//! descriptions ([`EpisodeDesc`]), independent of the dataset reader.
//!
//! - [`SamplerConfig::SuiteMixture`]: LIBERO, episode-first and hierarchical: suite (by weight,
//!   [`LIBERO_SUITE_WEIGHTS`] by default) → task in the suite (uniform) → demo of the task
//!   (uniform) → anchor timestep (uniform over `0..length`).
//! - [`SamplerConfig::InstructionTemperature`]: groups are the distinct instructions (`task`);
//!   `p(c) ∝ n_c^T` (T = 0.5, `n_c` the group's training episodes) → episode (uniform) → anchor
//!   (uniform), with a 2% episode-disjoint dev split.
//! - [`SamplerConfig::CategoryScene`]: category → scene → episode → anchor, uniform at each level
//!   (or by weight), with a dev split stratified per (category, scene) pair (36/4 of 40).
//! - [`SamplerConfig::Uniform`]: uniform over the training frames.
//!
//! Every draw is a pure function of the [`SplitMix64`] state (so `--resume` from a saved
//! `state()` continues the same sequence) and costs O(log n): weighted levels compare one 53-bit
//! integer draw against integer cumulative thresholds fixed at construction (no float
//! accumulation at draw time, and a zero weight can never be drawn); uniform levels use
//! Lemire's unbiased multiply-shift. Splits depend only on the episodes, the config and its
//! `split_seed`, never on the order the episodes are given in.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};
use strata_base::rng::SplitMix64;

use crate::{Error, Result};

/// One episode as the samplers see it. `index` is the dataset's episode index (what
/// [`Sampler::sample`] returns), `length` its number of frames.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeDesc {
    pub index: usize,
    pub length: usize,
    /// The instruction (LeRobot `task`).
    pub task: String,
    /// LIBERO suite (`libero_spatial`, ...): needed by the suite mixture.
    #[serde(default)]
    pub suite: Option<String>,
    /// Needed by the category → scene sampler.
    #[serde(default)]
    pub category: Option<String>,
    #[serde(default)]
    pub scene: Option<String>,
}

impl EpisodeDesc {
    pub fn new(index: usize, length: usize, task: impl Into<String>) -> Self {
        Self {
            index,
            length,
            task: task.into(),
            suite: None,
            category: None,
            scene: None,
        }
    }

    pub fn with_suite(mut self, suite: impl Into<String>) -> Self {
        self.suite = Some(suite.into());
        self
    }

    pub fn with_category_scene(
        mut self,
        category: impl Into<String>,
        scene: impl Into<String>,
    ) -> Self {
        self.category = Some(category.into());
        self.scene = Some(scene.into());
        self
    }
}

/// The paper's LIBERO suite weights (Appendix, "Data sampling").
pub const LIBERO_SUITE_WEIGHTS: [(&str, f64); 4] = [
    ("libero_spatial", 0.30),
    ("libero_object", 0.20),
    ("libero_goal", 0.20),
    ("libero_10", 0.30),
];

/// Which sampler a training config names: `{"kind": "suite_mixture", ...}`,
/// `"instruction_temperature"`, `"category_scene"` or `"uniform"`; omitted fields take the
/// paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SamplerConfig {
    Uniform(UniformConfig),
    SuiteMixture(SuiteMixtureConfig),
    InstructionTemperature(TemperatureConfig),
    CategoryScene(CategorySceneConfig),
}

impl SamplerConfig {
    /// Builds the sampler (and its train/dev split) for these episodes.
    pub fn build(&self, episodes: &[EpisodeDesc]) -> Result<Sampler> {
        Sampler::new(self, episodes)
    }
}

/// Uniform over all training frames. The dev split (off by default) is stratified by `task` as
/// for [`TemperatureConfig`].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UniformConfig {
    pub dev_fraction: f64,
    pub split_seed: u64,
}

/// LIBERO suite mixture. `suites` lists the suites in draw order with their weights (need not
/// sum to 1); a suite with a positive weight and no episode is an error, and so is an episode
/// whose suite is not listed. Episodes of zero-weight suites are neither train nor dev. The dev
/// split (off by default: the Appendix names none for LIBERO) is stratified by (suite, task)
/// as for [`TemperatureConfig`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SuiteMixtureConfig {
    pub suites: Vec<SuiteWeight>,
    pub dev_fraction: f64,
    pub split_seed: u64,
}

impl Default for SuiteMixtureConfig {
    fn default() -> Self {
        Self {
            suites: LIBERO_SUITE_WEIGHTS
                .iter()
                .map(|&(name, weight)| SuiteWeight {
                    name: name.to_string(),
                    weight,
                })
                .collect(),
            dev_fraction: 0.0,
            split_seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuiteWeight {
    pub name: String,
    pub weight: f64,
}

/// Instruction-group temperature sampling, `p(c) ∝ n_c^temperature`.
///
/// Dev split: `max(1, round(dev_fraction · N))` episodes when `N ≥ 2` (at most `N − 1`), shared
/// out over the groups in proportion to their size by largest remainder (ties broken by a
/// seeded order), never taking a group's last training episode; only when that cannot reach
/// the target (mostly single-episode groups) are whole groups moved to dev, which then leave
/// the training draw. The dev episodes inside each group are a seeded shuffle's first ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TemperatureConfig {
    pub temperature: f64,
    pub dev_fraction: f64,
    pub split_seed: u64,
}

impl Default for TemperatureConfig {
    fn default() -> Self {
        Self {
            temperature: 0.5,
            dev_fraction: 0.02,
            split_seed: 0,
        }
    }
}

/// Category → scene → episode → anchor, uniform at each level unless weights are given
/// (`category_weights` by category name; `scene_weights` by scene name, renormalised inside
/// each category). With weights, every category (scene) present needs one.
///
/// Dev split per (category, scene) pair of `n` episodes: `round(dev_fraction · n)`, clamped to
/// `[1, n − 1]` when `n ≥ 2` (a single-episode pair stays in train); 4/40 by default, so a
/// 40-episode pair splits 36/4 exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CategorySceneConfig {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub category_weights: Option<BTreeMap<String, f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene_weights: Option<BTreeMap<String, f64>>,
    pub dev_fraction: f64,
    pub split_seed: u64,
}

impl Default for CategorySceneConfig {
    fn default() -> Self {
        Self {
            category_weights: None,
            scene_weights: None,
            dev_fraction: 4.0 / 40.0,
            split_seed: 0,
        }
    }
}

/// Which episodes [`Sampler::anchors`] walks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Dev,
}

/// A built sampler: the train/dev split and the draw tree. Infallible after construction.
#[derive(Debug, Clone)]
pub struct Sampler {
    kind: &'static str,
    root: Node,
    train: Vec<usize>,
    dev: Vec<usize>,
    lengths: BTreeMap<usize, usize>,
}

/// One level of the hierarchical draw.
#[derive(Debug, Clone)]
enum Node {
    Branch {
        pick: Pick,
        children: Vec<Node>,
    },
    /// Uniform over these (index, length) episodes, then a uniform anchor.
    Episodes(Vec<(usize, usize)>),
    /// Uniform over all frames of these episodes: `ends[k]` is the exclusive cumulative frame
    /// count up to and including episode `k`.
    Frames {
        ends: Vec<u64>,
        episodes: Vec<(usize, usize)>,
    },
}

#[derive(Debug, Clone)]
enum Pick {
    Uniform(usize),
    /// Cumulative thresholds out of 2^53, the last one exactly 2^53.
    Weighted(Vec<u64>),
}

const UNIT: u64 = 1 << 53;

impl Pick {
    /// Integer thresholds from non-negative weights with a positive sum (checked by callers).
    fn weighted(weights: &[f64]) -> Self {
        let total: f64 = weights.iter().sum();
        let mut prefix = 0.0;
        let mut thresholds: Vec<u64> = weights
            .iter()
            .map(|w| {
                prefix += w;
                ((prefix / total) * UNIT as f64).round().min(UNIT as f64) as u64
            })
            .collect();
        if let Some(last) = thresholds.last_mut() {
            *last = UNIT;
        }
        Pick::Weighted(thresholds)
    }

    fn draw(&self, rng: &mut SplitMix64) -> usize {
        match self {
            Pick::Uniform(n) => below(rng, *n as u64) as usize,
            Pick::Weighted(thresholds) => {
                let r = rng.next_u64() >> 11;
                thresholds.partition_point(|&c| c <= r)
            }
        }
    }
}

/// Uniform in `0..n` (`n > 0`) without modulo bias (Lemire 2019).
fn below(rng: &mut SplitMix64, n: u64) -> u64 {
    debug_assert!(n > 0);
    let mut m = rng.next_u64() as u128 * n as u128;
    if (m as u64) < n {
        let threshold = n.wrapping_neg() % n;
        while (m as u64) < threshold {
            m = rng.next_u64() as u128 * n as u128;
        }
    }
    (m >> 64) as u64
}

/// Fisher–Yates with [`below`].
fn shuffle<T>(items: &mut [T], rng: &mut SplitMix64) {
    for i in (1..items.len()).rev() {
        let j = below(rng, i as u64 + 1) as usize;
        items.swap(i, j);
    }
}

impl Sampler {
    pub fn new(config: &SamplerConfig, episodes: &[EpisodeDesc]) -> Result<Self> {
        match config {
            SamplerConfig::Uniform(c) => Self::uniform(c, episodes),
            SamplerConfig::SuiteMixture(c) => Self::suite_mixture(c, episodes),
            SamplerConfig::InstructionTemperature(c) => Self::instruction_temperature(c, episodes),
            SamplerConfig::CategoryScene(c) => Self::category_scene(c, episodes),
        }
    }

    pub fn uniform(config: &UniformConfig, episodes: &[EpisodeDesc]) -> Result<Self> {
        const KIND: &str = "uniform";
        let episodes = prepare(KIND, episodes)?;
        check_fraction(KIND, config.dev_fraction)?;
        let strata: Vec<Vec<&EpisodeDesc>> = group_by(&episodes, |e| e.task.clone())
            .into_values()
            .collect();
        let dev = split_global(&strata, config.dev_fraction, config.split_seed);
        let train: Vec<(usize, usize)> = episodes
            .iter()
            .filter(|e| !dev.contains(&e.index))
            .map(|e| (e.index, e.length))
            .collect();
        let mut total = 0u64;
        let ends = train
            .iter()
            .map(|&(_, len)| {
                total += len as u64;
                total
            })
            .collect();
        let root = Node::Frames {
            ends,
            episodes: train,
        };
        Ok(Self::assemble(KIND, root, &episodes, dev))
    }

    pub fn suite_mixture(config: &SuiteMixtureConfig, episodes: &[EpisodeDesc]) -> Result<Self> {
        const KIND: &str = "suite_mixture";
        let episodes = prepare(KIND, episodes)?;
        check_fraction(KIND, config.dev_fraction)?;
        let names: Vec<&str> = config.suites.iter().map(|s| s.name.as_str()).collect();
        if names.is_empty() {
            return Err(input(KIND, "no suites configured"));
        }
        for (i, name) in names.iter().enumerate() {
            if names[..i].contains(name) {
                return Err(input(KIND, format!("suite `{name}` is listed twice")));
            }
        }
        let weights: Vec<f64> = config.suites.iter().map(|s| s.weight).collect();
        check_weights(KIND, "suite", &names, &weights)?;

        // suite (config order) -> task -> episodes
        let mut by_suite: Vec<BTreeMap<String, Vec<&EpisodeDesc>>> =
            vec![BTreeMap::new(); names.len()];
        for e in &episodes {
            let Some(suite) = &e.suite else {
                return Err(input(
                    KIND,
                    format!(
                        "episode {} (task `{}`) has no suite: its instruction is none of the 40 \
                         standard LIBERO ones, so name its suite in data.episode_meta",
                        e.index, e.task
                    ),
                ));
            };
            let Some(s) = names.iter().position(|n| n == suite) else {
                return Err(input(
                    KIND,
                    format!(
                        "episode {} has suite `{suite}`, which has no weight (suites: {names:?})",
                        e.index
                    ),
                ));
            };
            by_suite[s].entry(e.task.clone()).or_default().push(e);
        }
        let empty: Vec<&str> = (0..names.len())
            .filter(|&s| weights[s] > 0.0 && by_suite[s].is_empty())
            .map(|s| names[s])
            .collect();
        if !empty.is_empty() {
            return Err(input(
                KIND,
                format!("suites {empty:?} have a positive weight but no episodes"),
            ));
        }
        let used: Vec<usize> = (0..names.len()).filter(|&s| weights[s] > 0.0).collect();
        let strata: Vec<Vec<&EpisodeDesc>> = used
            .iter()
            .flat_map(|&s| by_suite[s].values().cloned())
            .collect();
        let dev = split_global(&strata, config.dev_fraction, config.split_seed);

        let mut children = Vec::new();
        let mut child_weights = Vec::new();
        for &s in &used {
            let tasks: Vec<Node> = by_suite[s]
                .values()
                .filter_map(|eps| train_leaf(eps, &dev))
                .collect();
            if tasks.is_empty() {
                return Err(input(
                    KIND,
                    format!(
                        "suite `{}` has no training episodes left after the dev split",
                        names[s]
                    ),
                ));
            }
            children.push(Node::Branch {
                pick: Pick::Uniform(tasks.len()),
                children: tasks,
            });
            child_weights.push(weights[s]);
        }
        let root = Node::Branch {
            pick: Pick::weighted(&child_weights),
            children,
        };
        let included: Vec<&EpisodeDesc> = strata.iter().flatten().copied().collect();
        Ok(Self::assemble(KIND, root, &included, dev))
    }

    pub fn instruction_temperature(
        config: &TemperatureConfig,
        episodes: &[EpisodeDesc],
    ) -> Result<Self> {
        const KIND: &str = "instruction_temperature";
        let episodes = prepare(KIND, episodes)?;
        check_fraction(KIND, config.dev_fraction)?;
        let t = config.temperature;
        if !t.is_finite() || t < 0.0 {
            return Err(input(
                KIND,
                format!("temperature {t} is not a finite number ≥ 0"),
            ));
        }
        let strata: Vec<Vec<&EpisodeDesc>> = group_by(&episodes, |e| e.task.clone())
            .into_values()
            .collect();
        let dev = split_global(&strata, config.dev_fraction, config.split_seed);
        let groups: Vec<Node> = strata
            .iter()
            .filter_map(|eps| train_leaf(eps, &dev))
            .collect();
        let weights: Vec<f64> = groups
            .iter()
            .map(|g| match g {
                Node::Episodes(eps) => (eps.len() as f64).powf(t),
                _ => unreachable!("groups are leaves"),
            })
            .collect();
        let root = Node::Branch {
            pick: Pick::weighted(&weights),
            children: groups,
        };
        Ok(Self::assemble(KIND, root, &episodes, dev))
    }

    pub fn category_scene(config: &CategorySceneConfig, episodes: &[EpisodeDesc]) -> Result<Self> {
        const KIND: &str = "category_scene";
        let episodes = prepare(KIND, episodes)?;
        check_fraction(KIND, config.dev_fraction)?;
        let mut tree: BTreeMap<&str, BTreeMap<&str, Vec<&EpisodeDesc>>> = BTreeMap::new();
        for e in &episodes {
            let (Some(category), Some(scene)) = (&e.category, &e.scene) else {
                let missing = match (&e.category, &e.scene) {
                    (None, None) => "category and scene",
                    (None, _) => "category",
                    _ => "scene",
                };
                let others = episodes
                    .iter()
                    .filter(|o| o.category.is_none() || o.scene.is_none())
                    .count()
                    - 1;
                return Err(input(
                    KIND,
                    format!(
                        "episode {} (task `{}`) has no {missing} ({others} more episodes lack one)",
                        e.index, e.task
                    ),
                ));
            };
            tree.entry(category.as_str())
                .or_default()
                .entry(scene.as_str())
                .or_default()
                .push(e);
        }
        let categories: Vec<&str> = tree.keys().copied().collect();
        let category_pick = level_pick(KIND, "category", &categories, &config.category_weights)?;
        if let Some(w) = &config.scene_weights {
            let all: BTreeSet<&str> = tree.values().flat_map(|s| s.keys().copied()).collect();
            let unknown: Vec<&str> = w
                .iter()
                .filter(|(k, &v)| v > 0.0 && !all.contains(k.as_str()))
                .map(|(k, _)| k.as_str())
                .collect();
            if !unknown.is_empty() {
                return Err(input(
                    KIND,
                    format!("scenes {unknown:?} have a positive weight but no episodes"),
                ));
            }
        }

        let strata: Vec<Vec<&EpisodeDesc>> = tree
            .values()
            .flat_map(|scenes| scenes.values().cloned())
            .collect();
        let dev = split_per_stratum(&strata, config.dev_fraction, config.split_seed);

        let mut children = Vec::new();
        for (category, scenes) in &tree {
            let scene_names: Vec<&str> = scenes.keys().copied().collect();
            let leaves: Vec<Node> = scenes
                .values()
                .map(|eps| train_leaf(eps, &dev).expect("every pair keeps a training episode"))
                .collect();
            let pick = level_pick(KIND, "scene", &scene_names, &config.scene_weights).map_err(
                |e| match e {
                    Error::Input(m) => Error::Input(format!("{m} (in category `{category}`)")),
                    e => e,
                },
            )?;
            children.push(Node::Branch {
                pick,
                children: leaves,
            });
        }
        let root = Node::Branch {
            pick: category_pick,
            children,
        };
        Ok(Self::assemble(KIND, root, &episodes, dev))
    }

    fn assemble(
        kind: &'static str,
        root: Node,
        included: &[&EpisodeDesc],
        dev: BTreeSet<usize>,
    ) -> Self {
        let mut train: Vec<usize> = included
            .iter()
            .map(|e| e.index)
            .filter(|i| !dev.contains(i))
            .collect();
        train.sort_unstable();
        Self {
            kind,
            root,
            train,
            dev: dev.into_iter().collect(),
            lengths: included.iter().map(|e| (e.index, e.length)).collect(),
        }
    }

    /// The config kind (`"suite_mixture"`, ...).
    pub fn kind(&self) -> &'static str {
        self.kind
    }

    /// One training anchor: `(episode index, timestep)`, `timestep < length`. Deterministic in
    /// the rng state; a few draws of it per call.
    pub fn sample(&self, rng: &mut SplitMix64) -> (usize, usize) {
        let mut node = &self.root;
        loop {
            match node {
                Node::Branch { pick, children } => node = &children[pick.draw(rng)],
                Node::Episodes(eps) => {
                    let (index, len) = eps[below(rng, eps.len() as u64) as usize];
                    return (index, below(rng, len as u64) as usize);
                }
                Node::Frames { ends, episodes } => {
                    let f = below(rng, *ends.last().expect("non-empty"));
                    let k = ends.partition_point(|&c| c <= f);
                    let start = if k == 0 { 0 } else { ends[k - 1] };
                    return (episodes[k].0, (f - start) as usize);
                }
            }
        }
    }

    /// Training episode indices, ascending.
    pub fn train_episodes(&self) -> &[usize] {
        &self.train
    }

    /// Dev episode indices, ascending; disjoint from [`Self::train_episodes`].
    pub fn dev_episodes(&self) -> &[usize] {
        &self.dev
    }

    /// Length of a train or dev episode.
    pub fn episode_length(&self, index: usize) -> Option<usize> {
        self.lengths.get(&index).copied()
    }

    /// Every `(episode, t)` of a split, episodes ascending, `t = 0, stride, 2·stride, … <
    /// length` (`stride = 1`: all frames). For dev-loss evaluation and training statistics.
    pub fn anchors(&self, split: Split, stride: usize) -> Result<Anchors<'_>> {
        if stride == 0 {
            return Err(Error::Input("anchor stride must be ≥ 1".into()));
        }
        let episodes = match split {
            Split::Train => &self.train,
            Split::Dev => &self.dev,
        };
        let remaining = episodes
            .iter()
            .map(|i| self.lengths[i].div_ceil(stride))
            .sum();
        Ok(Anchors {
            episodes,
            lengths: &self.lengths,
            stride,
            next_episode: 0,
            t: 0,
            remaining,
        })
    }

    /// [`Self::anchors`] on the dev split.
    pub fn dev_anchors(&self, stride: usize) -> Result<Anchors<'_>> {
        self.anchors(Split::Dev, stride)
    }
}

/// Iterator from [`Sampler::anchors`].
#[derive(Debug, Clone)]
pub struct Anchors<'a> {
    episodes: &'a [usize],
    lengths: &'a BTreeMap<usize, usize>,
    stride: usize,
    next_episode: usize,
    t: usize,
    remaining: usize,
}

impl Iterator for Anchors<'_> {
    type Item = (usize, usize);

    fn next(&mut self) -> Option<(usize, usize)> {
        let &index = self.episodes.get(self.next_episode)?;
        let out = (index, self.t);
        self.t += self.stride;
        if self.t >= self.lengths[&index] {
            self.next_episode += 1;
            self.t = 0;
        }
        self.remaining -= 1;
        Some(out)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.remaining, Some(self.remaining))
    }
}

impl ExactSizeIterator for Anchors<'_> {}

fn input(kind: &str, message: impl std::fmt::Display) -> Error {
    Error::Input(format!("{kind} sampler: {message}"))
}

/// Sorted by index; checks non-empty, unique indices, non-empty episodes.
fn prepare<'a>(kind: &str, episodes: &'a [EpisodeDesc]) -> Result<Vec<&'a EpisodeDesc>> {
    if episodes.is_empty() {
        return Err(input(kind, "no episodes"));
    }
    let mut sorted: Vec<&EpisodeDesc> = episodes.iter().collect();
    sorted.sort_by_key(|e| e.index);
    for pair in sorted.windows(2) {
        if pair[0].index == pair[1].index {
            return Err(input(
                kind,
                format!("episode index {} appears twice", pair[0].index),
            ));
        }
    }
    if let Some(e) = sorted.iter().find(|e| e.length == 0) {
        return Err(input(
            kind,
            format!("episode {} (task `{}`) has no frames", e.index, e.task),
        ));
    }
    Ok(sorted)
}

fn check_fraction(kind: &str, fraction: f64) -> Result<()> {
    if !(0.0..1.0).contains(&fraction) {
        return Err(input(
            kind,
            format!("dev_fraction {fraction} is not in [0, 1)"),
        ));
    }
    Ok(())
}

fn check_weights(kind: &str, what: &str, names: &[&str], weights: &[f64]) -> Result<()> {
    for (name, &w) in names.iter().zip(weights) {
        if !w.is_finite() || w < 0.0 {
            return Err(input(
                kind,
                format!("{what} `{name}` has weight {w}, not a finite number ≥ 0"),
            ));
        }
    }
    if !weights.iter().any(|&w| w > 0.0) {
        return Err(input(kind, format!("every {what} weight is zero")));
    }
    Ok(())
}

/// Uniform, or weighted by name; with weights every name needs one and every positively
/// weighted name must be present (checked by the caller for scenes, which span categories).
fn level_pick(
    kind: &str,
    what: &str,
    names: &[&str],
    weights: &Option<BTreeMap<String, f64>>,
) -> Result<Pick> {
    let Some(map) = weights else {
        return Ok(Pick::Uniform(names.len()));
    };
    let missing: Vec<&str> = names
        .iter()
        .copied()
        .filter(|n| !map.contains_key(*n))
        .collect();
    if !missing.is_empty() {
        return Err(input(kind, format!("{what}s {missing:?} have no weight")));
    }
    if what == "category" {
        let unknown: Vec<&str> = map
            .iter()
            .filter(|(k, &v)| v > 0.0 && !names.contains(&k.as_str()))
            .map(|(k, _)| k.as_str())
            .collect();
        if !unknown.is_empty() {
            return Err(input(
                kind,
                format!("{what}s {unknown:?} have a positive weight but no episodes"),
            ));
        }
    }
    let w: Vec<f64> = names.iter().map(|n| map[*n]).collect();
    check_weights(kind, what, names, &w)?;
    Ok(Pick::weighted(&w))
}

fn group_by<'a>(
    episodes: &[&'a EpisodeDesc],
    key: impl Fn(&EpisodeDesc) -> String,
) -> BTreeMap<String, Vec<&'a EpisodeDesc>> {
    let mut groups: BTreeMap<String, Vec<&EpisodeDesc>> = BTreeMap::new();
    for &e in episodes {
        groups.entry(key(e)).or_default().push(e);
    }
    groups
}

/// The training episodes of a stratum as a leaf, or `None` if all went to dev.
fn train_leaf(episodes: &[&EpisodeDesc], dev: &BTreeSet<usize>) -> Option<Node> {
    let eps: Vec<(usize, usize)> = episodes
        .iter()
        .filter(|e| !dev.contains(&e.index))
        .map(|e| (e.index, e.length))
        .collect();
    (!eps.is_empty()).then_some(Node::Episodes(eps))
}

/// Takes `counts[c]` seeded-random episodes of each stratum.
fn take_dev(
    strata: &[Vec<&EpisodeDesc>],
    counts: &[usize],
    rng: &mut SplitMix64,
) -> BTreeSet<usize> {
    let mut dev = BTreeSet::new();
    for (stratum, &k) in strata.iter().zip(counts) {
        let mut idx: Vec<usize> = stratum.iter().map(|e| e.index).collect();
        idx.sort_unstable();
        shuffle(&mut idx, rng);
        dev.extend(idx.into_iter().take(k));
    }
    dev
}

/// Global target `max(1, round(fraction · N))` (N ≥ 2, at most N − 1), shared out over the
/// strata by largest remainder in exact integer arithmetic, ties in a seeded order, keeping one
/// training episode per stratum unless the target cannot be met otherwise.
fn split_global(strata: &[Vec<&EpisodeDesc>], fraction: f64, seed: u64) -> BTreeSet<usize> {
    let n: Vec<usize> = strata.iter().map(Vec::len).collect();
    let total: usize = n.iter().sum();
    if fraction == 0.0 || total < 2 {
        return BTreeSet::new();
    }
    let target = ((fraction * total as f64).round() as usize).clamp(1, total - 1);
    let mut rng = SplitMix64::new(seed);
    let mut order: Vec<usize> = (0..strata.len()).collect();
    shuffle(&mut order, &mut rng);
    let quota = |c: usize| target as u128 * n[c] as u128;
    let mut counts: Vec<usize> = (0..strata.len())
        .map(|c| (quota(c) / total as u128) as usize)
        .collect();
    // Stable sort: equal remainders keep the seeded order.
    order.sort_by_key(|&c| std::cmp::Reverse(quota(c) % total as u128));
    let mut need = target - counts.iter().sum::<usize>();
    for keep_one in [true, false] {
        while need > 0 {
            let mut progressed = false;
            for &c in &order {
                let cap = if keep_one { n[c] - 1 } else { n[c] };
                if need > 0 && counts[c] < cap {
                    counts[c] += 1;
                    need -= 1;
                    progressed = true;
                }
            }
            if !progressed {
                break;
            }
        }
    }
    take_dev(strata, &counts, &mut rng)
}

/// Per stratum of `n`: `round(fraction · n)` clamped to `[1, n − 1]` when `n ≥ 2`, else 0.
fn split_per_stratum(strata: &[Vec<&EpisodeDesc>], fraction: f64, seed: u64) -> BTreeSet<usize> {
    let counts: Vec<usize> = strata
        .iter()
        .map(|s| {
            let n = s.len();
            if fraction == 0.0 || n < 2 {
                0
            } else {
                ((fraction * n as f64).round() as usize).clamp(1, n - 1)
            }
        })
        .collect();
    take_dev(strata, &counts, &mut SplitMix64::new(seed))
}
