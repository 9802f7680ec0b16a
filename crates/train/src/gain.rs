//! `strata gain`: per-task geometry gain g_k = (L_base − L_geo) / (L_base + ε) on the dev split
//! (paper Appendix "Router Warm-up and Weak Supervision"): the same dev samples, noise and
//! flow times through the model with geometry disabled (no adapter) and enabled (α = 1).

use std::collections::BTreeMap;

use strata_models::pi0::FlowMatchingSampler;

use crate::data::TrainData;
use crate::forward::{per_sample_flow, Gate};
use crate::labels::{GainTable, TaskGain};
use crate::params::ParamStore;
use crate::{Error, Result};

/// ε of g_k's denominator.
pub const GAIN_EPS: f64 = 1e-8;

pub fn compute_gains(
    store: &ParamStore,
    data: &TrainData,
    batch_size: usize,
    seed: u64,
) -> Result<GainTable> {
    let items = data.dev_items()?;
    if items.is_empty() {
        return Err(Error::Input(
            "the dev split is empty: g_k is measured on dev episodes (raise the sampler's dev_fraction)".into(),
        ));
    }
    let model = store.build_frozen()?;
    let mut flow = FlowMatchingSampler::new(seed);
    let mut sums: BTreeMap<String, (f64, f64, usize)> = BTreeMap::new();
    for chunk in items.chunks(batch_size.max(1)) {
        let batch = data.batch(chunk)?.to_device(store.device())?;
        let b = chunk.len();
        let noise = flow.noise(
            &[b, batch.actions.dim(1)?, data.action_dim()],
            store.device(),
        )?;
        let time = flow.time(b, store.device())?;
        let base = per_sample_flow(&model, &batch, Gate::Off, &noise, &time)?;
        let geo = per_sample_flow(&model, &batch, Gate::Forced(1.0), &noise, &time)?;
        for (i, &(ep, t)) in chunk.iter().enumerate() {
            let e = sums.entry(data.task(ep, t)?).or_default();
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
