//! A LeRobot dataset's episodes as training draws from them, for any base policy: the
//! sampler with its train / dev split, the deterministic dev anchors, and the weak gate labels
//! of their instructions (replaced when Stage II's g_k are measured).

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;
use strata_data::sampler::{EpisodeDesc, Sampler, Split};
use strata_data::LeRobotDataset;

use crate::data::DataConfig;
use crate::labels::{GainTable, WeakLabeler};
use crate::Result;

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct EpisodeExtra {
    suite: Option<String>,
    category: Option<String>,
    scene: Option<String>,
}

/// The dataset, its sampler and split, and the weak labeler.
pub struct Episodes {
    ds: LeRobotDataset,
    sampler: Sampler,
    labeler: RefCell<WeakLabeler>,
    dev_stride: usize,
    max_dev_samples: usize,
}

impl Episodes {
    /// Opens the dataset and builds `cfg.sampler` over its episodes, with the suite, category
    /// and scene of `cfg.episode_meta` (LeRobot LIBERO datasets name the instruction, not the
    /// suite: the 40 standard LIBERO instructions get theirs without it).
    pub fn open(dataset: &Path, cfg: &DataConfig, labeler: WeakLabeler) -> Result<Self> {
        let ds = LeRobotDataset::open(dataset)?;
        let extra: BTreeMap<String, EpisodeExtra> = match &cfg.episode_meta {
            Some(p) => crate::io::read_json(p)?,
            None => BTreeMap::new(),
        };
        let descs: Vec<EpisodeDesc> = ds
            .episodes()
            .iter()
            .enumerate()
            .map(|(pos, e)| {
                let mut d =
                    EpisodeDesc::new(pos, e.length, e.tasks.first().cloned().unwrap_or_default());
                if let Some(x) = extra.get(&e.index.to_string()) {
                    d.suite = x.suite.clone();
                    d.category = x.category.clone();
                    d.scene = x.scene.clone();
                }
                if d.suite.is_none() {
                    d.suite = strata_data::libero_tasks::suite_of(&d.task).map(str::to_string);
                }
                d
            })
            .collect();
        let sampler = cfg.sampler.build(&descs)?;
        Ok(Self {
            ds,
            sampler,
            labeler: RefCell::new(labeler),
            dev_stride: cfg.dev_stride,
            max_dev_samples: cfg.max_dev_samples,
        })
    }

    pub fn dataset(&self) -> &LeRobotDataset {
        &self.ds
    }

    pub fn sampler(&self) -> &Sampler {
        &self.sampler
    }

    /// The training split's episode positions.
    pub fn train_episodes(&self) -> &[usize] {
        self.sampler.train_episodes()
    }

    /// The dev anchors evaluated for dev loss (deterministic): every `dev_stride` frames of
    /// each dev episode, at most `max_dev_samples`.
    pub fn dev_items(&self) -> Result<Vec<(usize, usize)>> {
        Ok(self
            .sampler
            .anchors(Split::Dev, self.dev_stride.max(1))?
            .take(self.max_dev_samples)
            .collect())
    }

    /// Instruction of episode position `ep` at frame `t`.
    pub fn task(&self, ep: usize, t: usize) -> Result<String> {
        Ok(self.ds.task(ep, t)?.to_string())
    }

    /// The weak labeler batches take y_gate from.
    pub fn labeler(&self) -> WeakLabeler {
        self.labeler.borrow().clone()
    }

    /// y_gate of `instruction` ([`WeakLabeler::label`]).
    pub fn label(&self, instruction: &str) -> Option<f32> {
        self.labeler.borrow().label(instruction)
    }

    /// Labels from now on come from `gains` (and the instruction prior).
    pub fn set_gains(&self, gains: GainTable) {
        let mut l = self.labeler.borrow_mut();
        *l = l.clone().with_gains(gains);
    }
}
