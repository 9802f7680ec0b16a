//! openpi's `scripts/compute_norm_stats.py` on a LeRobot dataset: per dimension the mean, std,
//! 1st and 99th percentile of `observation.state` (written as `state`) and `action` (`actions`),
//! saved as openpi's `norm_stats.json` (`normalize.save` in `src/openpi/shared/normalize.py`).
//!
//! openpi feeds its `RunningStats` one frame at a time, in dataset order, after the config's
//! transforms: the state row and the frame's action chunk (`action_horizon` rows: actions
//! `t..t+H`, the episode's last action repeated past its end, as lerobot's `delta_timestamps`
//! query clamps them). [`NormStatsOptions::action_horizon`] reproduces that chunking, and
//! [`NormStatsOptions::delta_action_dims`] openpi's `DeltaActions(make_bool_mask(N, …))`
//! transform (each chunk row's first N dims minus the frame's state, as `pi0_libero` trains);
//! the other config transforms (repacking, padding) are not applied.
//!
//! Mean and std are exact (two passes in f64, population std). Quantiles are
//! - [`QuantileMethod::Exact`] (default): `np.quantile(x, q)` with numpy's default linear
//!   interpolation, over the same multiset of rows openpi sees (an action counted once per
//!   chunk that holds it);
//! - [`QuantileMethod::Binned`]: openpi's `RunningStats` histograms — 5000 bins per dimension
//!   between the running min and max (padded by 1e-10), re-binned whenever the range grows (each
//!   old bin's count moves to the new bin holding its left edge), the quantile being the left
//!   edge of the first bin whose cumulative count reaches `q·count`. It follows the numpy 1.x
//!   arithmetic openpi pins (`numpy<2`: edges in float64).
//!
//! openpi's running mean and mean-of-squares are float32 (`E[x²] − E[x]²`); this module's are
//! not, which changes the last digits (see the README's numbers).

use std::path::Path;

use crate::stats::{numpy_lerp, write_openpi_file, OpenPiFeature};
use crate::{Error, LeRobotDataset, Result};

/// openpi's `RunningStats._num_quantile_bins`.
pub const OPENPI_QUANTILE_BINS: usize = 5000;

/// How q01 / q99 are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum QuantileMethod {
    /// `np.quantile` (linear interpolation) over every row.
    #[default]
    Exact,
    /// openpi's histogram estimate (`RunningStats`, 5000 re-binned bins).
    Binned,
}

/// openpi's `NormStats` of one feature (f64, as numpy's `tolist()` writes them).
#[derive(Debug, Clone, PartialEq)]
pub struct NormStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
}

impl NormStats {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

impl From<&NormStats> for OpenPiFeature {
    fn from(s: &NormStats) -> Self {
        OpenPiFeature {
            mean: s.mean.clone(),
            std: s.std.clone(),
            q01: Some(s.q01.clone()),
            q99: Some(s.q99.clone()),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NormStatsOptions {
    /// Rows of actions per frame (openpi: the model's `action_horizon`, 50 for pi0); 1 counts
    /// every action once.
    pub action_horizon: usize,
    pub quantiles: QuantileMethod,
    /// Actions relative to the state in their first N dims (openpi `DeltaActions`): every chunk
    /// row `a[t+k][..N] - s[t][..N]` counts, the frame's own state subtracted. 0: absolute.
    pub delta_action_dims: usize,
}

impl Default for NormStatsOptions {
    fn default() -> Self {
        NormStatsOptions {
            action_horizon: 1,
            quantiles: QuantileMethod::Exact,
            delta_action_dims: 0,
        }
    }
}

/// The statistics of one dataset, as `norm_stats.json` holds them.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetNormStats {
    pub state: NormStats,
    pub actions: NormStats,
    /// Frames read (= state rows).
    pub frames: usize,
    /// Action rows counted (frames × action_horizon).
    pub action_rows: usize,
    pub options: NormStatsOptions,
}

impl DatasetNormStats {
    /// Writes openpi's `norm_stats.json` at `path` (creating its folder).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_openpi_file(path.as_ref(), (&self.state).into(), (&self.actions).into())
    }
}

/// Values of one dimension with their multiplicity (an action repeated in several chunks).
#[derive(Default)]
struct WeightedColumn {
    values: Vec<(f64, u64)>,
}

impl WeightedColumn {
    /// Mean, population std, and `np.quantile(expanded, q)` for each q, where `expanded` repeats
    /// every value by its weight.
    fn stats(&mut self, qs: &[f64]) -> (f64, f64, Vec<f64>) {
        self.values.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: u64 = self.values.iter().map(|v| v.1).sum();
        let n = total as f64;
        let mean = self.values.iter().map(|&(x, w)| x * w as f64).sum::<f64>() / n;
        let var = self
            .values
            .iter()
            .map(|&(x, w)| (x - mean) * (x - mean) * w as f64)
            .sum::<f64>()
            / n;
        let cumulative: Vec<u64> = self
            .values
            .iter()
            .scan(0u64, |acc, v| {
                *acc += v.1;
                Some(*acc)
            })
            .collect();
        // The value at position p of the expanded sorted array.
        let at = |p: u64| self.values[cumulative.partition_point(|&c| c <= p)].0;
        let quantiles = qs
            .iter()
            .map(|&q| {
                let virtual_index = (total - 1) as f64 * q;
                let lo = virtual_index.floor();
                let hi = (lo as u64 + 1).min(total - 1);
                numpy_lerp(at(lo as u64), at(hi), virtual_index - lo)
            })
            .collect();
        (mean, var.sqrt(), quantiles)
    }
}

/// `np.linspace(lo, hi, bins + 1)` in float64 (numpy 1.x: `i·step + lo`, the last edge `hi`).
fn linspace_edges(lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    let delta = hi - lo;
    let step = delta / bins as f64;
    let mut edges: Vec<f64> = (0..=bins)
        .map(|i| {
            if step == 0.0 {
                i as f64 / bins as f64 * delta + lo
            } else {
                i as f64 * step + lo
            }
        })
        .collect();
    edges[bins] = hi;
    edges
}

/// The bin of `x` as `np.histogram` with explicit edges counts it: `[e_i, e_{i+1})`, the last bin
/// closed; `None` outside `[e_0, e_last]`.
fn bin_of(edges: &[f64], x: f64) -> Option<usize> {
    let last = edges.len() - 1;
    if !(x >= edges[0] && x <= edges[last]) {
        return None;
    }
    let i = edges.partition_point(|&e| e <= x);
    Some((i - 1).min(last - 1))
}

/// openpi's `RunningStats` quantile histograms of one feature (every dimension).
struct BinnedQuantiles {
    count: u64,
    min: Vec<f32>,
    max: Vec<f32>,
    histograms: Vec<Vec<f64>>,
    edges: Vec<Vec<f64>>,
}

impl BinnedQuantiles {
    fn new(dim: usize) -> Self {
        BinnedQuantiles {
            count: 0,
            min: vec![0.0; dim],
            max: vec![0.0; dim],
            histograms: vec![vec![0.0; OPENPI_QUANTILE_BINS]; dim],
            edges: vec![Vec::new(); dim],
        }
    }

    fn padded_edges(&self, d: usize) -> Vec<f64> {
        linspace_edges(
            self.min[d] as f64 - 1e-10,
            self.max[d] as f64 + 1e-10,
            OPENPI_QUANTILE_BINS,
        )
    }

    /// `RunningStats.update(batch)`: grow the range (re-binning every dimension if any grew),
    /// then add the batch to the histograms.
    fn update(&mut self, batch: &[&[f32]]) {
        let dim = self.min.len();
        let column_min = |d: usize| batch.iter().map(|r| r[d]).fold(f32::INFINITY, f32::min);
        let column_max = |d: usize| batch.iter().map(|r| r[d]).fold(f32::NEG_INFINITY, f32::max);
        if self.count == 0 {
            for d in 0..dim {
                self.min[d] = column_min(d);
                self.max[d] = column_max(d);
                self.edges[d] = self.padded_edges(d);
            }
        } else {
            let mut changed = false;
            for d in 0..dim {
                let (lo, hi) = (column_min(d), column_max(d));
                changed |= lo < self.min[d] || hi > self.max[d];
                self.min[d] = self.min[d].min(lo);
                self.max[d] = self.max[d].max(hi);
            }
            if changed {
                for d in 0..dim {
                    self.rebin(d);
                }
            }
        }
        self.count += batch.len() as u64;
        for d in 0..dim {
            for row in batch {
                if let Some(b) = bin_of(&self.edges[d], row[d] as f64) {
                    self.histograms[d][b] += 1.0;
                }
            }
        }
    }

    /// `_adjust_histograms`: `np.histogram(old_edges[:-1], bins=new_edges, weights=old_hist)`.
    fn rebin(&mut self, d: usize) {
        let new_edges = self.padded_edges(d);
        let mut hist = vec![0.0; OPENPI_QUANTILE_BINS];
        for (i, &w) in self.histograms[d].iter().enumerate() {
            if let Some(b) = bin_of(&new_edges, self.edges[d][i]) {
                hist[b] += w;
            }
        }
        self.histograms[d] = hist;
        self.edges[d] = new_edges;
    }

    /// `_compute_quantiles`: the left edge of the first bin whose cumulative count is ≥ q·count.
    fn quantile(&self, d: usize, q: f64) -> f64 {
        let target = q * self.count as f64;
        let mut cumsum = 0.0;
        for (i, &c) in self.histograms[d].iter().enumerate() {
            cumsum += c;
            if cumsum >= target {
                return self.edges[d][i];
            }
        }
        self.edges[d][OPENPI_QUANTILE_BINS]
    }
}

/// One feature's accumulator: weighted columns for the exact statistics, plus openpi's
/// histograms when the binned quantiles are wanted.
struct FeatureStats {
    name: &'static str,
    columns: Vec<WeightedColumn>,
    binned: Option<BinnedQuantiles>,
}

impl FeatureStats {
    fn new(name: &'static str, dim: usize, method: QuantileMethod) -> Self {
        FeatureStats {
            name,
            columns: (0..dim).map(|_| WeightedColumn::default()).collect(),
            binned: (method == QuantileMethod::Binned).then(|| BinnedQuantiles::new(dim)),
        }
    }

    fn add_row(&mut self, row: &[f32], weight: u64) {
        for (c, &v) in self.columns.iter_mut().zip(row) {
            c.values.push((v as f64, weight));
        }
    }

    fn finish(mut self) -> Result<NormStats> {
        let rows: u64 = self.columns[0].values.iter().map(|v| v.1).sum();
        if rows < 2 {
            return Err(Error::Input(format!(
                "norm stats of `{}`: {rows} row(s); openpi's RunningStats needs at least 2",
                self.name
            )));
        }
        let mut out = NormStats {
            mean: Vec::new(),
            std: Vec::new(),
            q01: Vec::new(),
            q99: Vec::new(),
        };
        for (d, c) in self.columns.iter_mut().enumerate() {
            let (mean, std, q) = c.stats(&[0.01, 0.99]);
            out.mean.push(mean);
            out.std.push(std);
            match &self.binned {
                Some(b) => {
                    out.q01.push(b.quantile(d, 0.01));
                    out.q99.push(b.quantile(d, 0.99));
                }
                None => {
                    out.q01.push(q[0]);
                    out.q99.push(q[1]);
                }
            }
        }
        Ok(out)
    }
}

fn check_finite(ds: &LeRobotDataset, key: &str, e: usize, t: usize, row: &[f32]) -> Result<()> {
    match row.iter().position(|v| !v.is_finite()) {
        Some(d) => Err(Error::format(
            ds.root(),
            format!(
                "`{key}` of episode {} frame {t}, dim {d} is {}",
                ds.episodes()[e].index,
                row[d]
            ),
        )),
        None => Ok(()),
    }
}

/// Computes the statistics over every frame of `ds`, in dataset order. `progress(done, total)`
/// is called after each episode with frame counts.
pub fn compute_norm_stats(
    ds: &LeRobotDataset,
    options: NormStatsOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DatasetNormStats> {
    let root = ds.root().display();
    for (key, dim) in [
        ("observation.state", ds.state_dim()),
        ("action", ds.action_dim()),
    ] {
        if dim == 0 {
            return Err(Error::Input(format!(
                "{root}: no `{key}` feature in meta/info.json; norm stats need `observation.state` and `action`"
            )));
        }
    }
    if options.action_horizon == 0 {
        return Err(Error::Input("action horizon must be at least 1".into()));
    }
    let delta = options.delta_action_dims;
    if delta > ds.action_dim().min(ds.state_dim()) {
        return Err(Error::Input(format!(
            "{root}: delta_action_dims {delta} exceeds the action ({}) or state ({}) dims",
            ds.action_dim(),
            ds.state_dim()
        )));
    }
    let horizon = options.action_horizon;
    let mut state = FeatureStats::new("state", ds.state_dim(), options.quantiles);
    let mut actions = FeatureStats::new("actions", ds.action_dim(), options.quantiles);
    let total = ds.num_frames();
    let mut done = 0;
    for (e, ep) in ds.episodes().iter().enumerate() {
        // How many chunks hold each action of the episode.
        let mut weight = vec![0u64; ep.length];
        for t in 0..ep.length {
            let s = ds.state(e, t)?;
            check_finite(ds, "observation.state", e, t, s)?;
            state.add_row(s, 1);
            for k in 0..horizon {
                weight[(t + k).min(ep.length - 1)] += 1;
            }
            if let Some(b) = state.binned.as_mut() {
                b.update(&[s]);
            }
            if delta > 0 {
                // Each chunk row is its own value once the state is subtracted.
                let (mut chunk, _) = ds.action_chunk(e, t, horizon)?;
                for (k, row) in chunk.iter_mut().enumerate() {
                    check_finite(ds, "action", e, (t + k).min(ep.length - 1), row)?;
                    for (a, s) in row[..delta].iter_mut().zip(s) {
                        *a -= s;
                    }
                    actions.add_row(row, 1);
                }
                if let Some(b) = actions.binned.as_mut() {
                    let rows: Vec<&[f32]> = chunk.iter().map(Vec::as_slice).collect();
                    b.update(&rows);
                }
            } else if let Some(b) = actions.binned.as_mut() {
                let (chunk, _) = ds.action_chunk(e, t, horizon)?;
                let rows: Vec<&[f32]> = chunk.iter().map(Vec::as_slice).collect();
                b.update(&rows);
            }
        }
        if delta == 0 {
            for (t, &w) in weight.iter().enumerate() {
                let a = ds.action(e, t)?;
                check_finite(ds, "action", e, t, a)?;
                actions.add_row(a, w);
            }
        }
        done += ep.length;
        progress(done, total);
    }
    Ok(DatasetNormStats {
        state: state.finish()?,
        actions: actions.finish()?,
        frames: total,
        action_rows: total * horizon,
        options,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_quantiles_equal_the_expanded_array() {
        // [3, 1, 1, 2, 2, 2] expanded, sorted [1, 1, 2, 2, 2, 3]: np.quantile(.., 0.5) = 2,
        // 0.1 → index 0.5 → 1; 0.9 → index 4.5 → 2.5; mean 11/6.
        let mut c = WeightedColumn {
            values: vec![(3.0, 1), (1.0, 2), (2.0, 3)],
        };
        let (mean, std, q) = c.stats(&[0.5, 0.1, 0.9]);
        assert_eq!(q, [2.0, 1.0, 2.5]);
        assert!((mean - 11.0 / 6.0).abs() < 1e-12);
        let var = [1.0, 1.0, 2.0, 2.0, 2.0, 3.0]
            .iter()
            .map(|x: &f64| (x - mean).powi(2))
            .sum::<f64>()
            / 6.0;
        assert!((std - var.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn histogram_bins_follow_numpy() {
        let edges = linspace_edges(0.0, 1.0, 4);
        assert_eq!(edges, [0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(bin_of(&edges, 0.0), Some(0));
        assert_eq!(bin_of(&edges, 0.25), Some(1));
        assert_eq!(bin_of(&edges, 1.0), Some(3));
        assert_eq!(bin_of(&edges, 1.5), None);
        assert_eq!(bin_of(&edges, -0.1), None);
    }

    #[test]
    fn binned_quantiles_of_a_uniform_ramp() {
        // 0..=9999 in one batch: bin width ≈ 2 (range 9999 / 5000 bins); q01 = 1% of 10000 =
        // 100 values → the bin whose cumulative count first reaches 100 starts near 99.
        let values: Vec<[f32; 1]> = (0..10_000).map(|v| [v as f32]).collect();
        let rows: Vec<&[f32]> = values.iter().map(|r| r.as_slice()).collect();
        let mut b = BinnedQuantiles::new(1);
        b.update(&rows);
        let width = 9999.0 / 5000.0;
        let q01 = b.quantile(0, 0.01);
        let q99 = b.quantile(0, 0.99);
        assert!((q01 - 99.0).abs() <= width, "{q01}");
        assert!((q99 - 9899.0).abs() <= width, "{q99}");
        assert_eq!(b.histograms[0].iter().sum::<f64>(), 10_000.0);
    }
}
