//! `strata gain`: per-task geometry gain g_k = (L_base − L_geo) / (L_base + ε) on the dev split
//! (paper Appendix "Router Warm-up and Weak Supervision"): the same dev samples, noise and
//! flow times through the model with geometry disabled (no adapter) and enabled (α = 1).

use std::collections::BTreeMap;

use strata_models::pi0::FlowMatchingSampler;

use crate::config::Precision;
use crate::data::TrainData;
use crate::forward::Gate;
use crate::labels::{GainTable, TaskGain};
use crate::learner::{Learner, Pi0Learner};
use crate::params::ParamStore;
use crate::{Error, Result};

/// ε of g_k's denominator.
pub const GAIN_EPS: f64 = 1e-8;

/// g_k of π0 `store` on `data`'s dev split ([`measure_gains`]).
pub fn compute_gains(
    store: &ParamStore,
    data: &TrainData,
    batch_size: usize,
    seed: u64,
) -> Result<GainTable> {
    let learner = Pi0Learner {
        store,
        data,
        files: None,
    };
    measure_gains(&learner, batch_size, seed)
}

/// g_k of any base policy's native loss (π0's flow loss with draws from `seed`, OFT's L1) on
/// the learner's dev split.
pub fn measure_gains<L: Learner>(learner: &L, batch_size: usize, seed: u64) -> Result<GainTable> {
    let items = learner.episodes().dev_items()?;
    if items.is_empty() {
        return Err(Error::Input(
            "the dev split is empty: g_k is measured on dev episodes (raise the sampler's dev_fraction)".into(),
        ));
    }
    let model = learner.build_frozen(Precision::F32)?;
    let mut flow = FlowMatchingSampler::new(seed);
    let mut sums: BTreeMap<String, (f64, f64, usize)> = BTreeMap::new();
    for chunk in items.chunks(batch_size.max(1)) {
        // The same draws for both passes.
        let mut same = flow.clone();
        let base = learner.per_sample_losses(&model, chunk, Gate::Off, &mut flow)?;
        let geo = learner.per_sample_losses(&model, chunk, Gate::Forced(1.0), &mut same)?;
        for (i, &(ep, t)) in chunk.iter().enumerate() {
            let e = sums.entry(learner.episodes().task(ep, t)?).or_default();
            e.0 += base[i];
            e.1 += geo[i];
            e.2 += 1;
        }
    }
    let tasks = sums
        .into_iter()
        .map(|(task, (b, g, n))| {
            let (l_base, l_geo) = (b / n as f64, g / n as f64);
            (
                task,
                TaskGain {
                    l_base,
                    l_geo,
                    gain: GainTable::gain(l_base, l_geo, GAIN_EPS),
                    samples: n,
                },
            )
        })
        .collect();
    Ok(GainTable {
        tasks,
        eps: GAIN_EPS,
    })
}
