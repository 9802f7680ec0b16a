//! Geometry cache: most robot steps see (nearly) the same scene, so the geometry memory of a
//! recent identical-looking observation is reused instead of running VGGT again.
//!
//! Key: per geometry view a 64-bit difference hash (dHash) of the luma (0.299R + 0.587G + 0.114B
//! on [0, 1]) averaged over a 9×8 grid of boxes (box rows `[r·H/8, (r+1)·H/8)`, cols
//! `[c·W/9, (c+1)·W/9)`, integer division); bit `r·8 + c` is `box[r][c+1] > box[r][c]`. The joint
//! key is the hashes of the key views ([`CacheKeyConfig::views`], default all geometry views) in
//! view order; with a Hamming radius r a stored key matches when every view's hash differs from
//! the query's in at most r bits (the closest such entry wins, the most recent among equals).
//! Entries are kept least-recently-used first out, up to a capacity (8), and cleared at every
//! episode reset.
//!
//! The paper (efficiency table) reports 68 % hits on LIBERO-Spatial for "fixed-camera" scenes but
//! defines neither the key nor a tolerance; a wrist camera moves every step, so an exact key that
//! includes it almost never repeats. Both choices are configurable for that reason.
//!
//! Memories stay on the device the expert computed them on (GPU memory in a CUDA run): a hit
//! hands back the stored tensor itself (a reference-counted handle), never a host copy; only the
//! key is computed on the host, from the host frames.

use candle_core::{DType, Tensor};
use strata_models::{Error, Result};

/// dHash grid: 8 rows of 9 boxes give 8×8 horizontal differences.
pub const HASH_ROWS: usize = 8;
pub const HASH_COLS: usize = 8;

/// The 64-bit dHash of each view of `[S, 3, H, W]` (float, nominally in [0, 1]; only order
/// matters, so slight over/undershoot from resampling is fine) or uint8 HWC `[S, H, W, 3]`.
/// Bit `i` of the result is bit `r·8 + c`.
pub fn dhash(views: &Tensor) -> Result<Vec<u64>> {
    let views = match views.dtype() {
        DType::U8 => strata_models::image::to_float_chw(views)?,
        dt if dt.is_float() => views.clone(),
        dt => {
            return Err(Error::Input(format!(
                "dHash views must be uint8 or float, got {dt:?}"
            )))
        }
    };
    if views.rank() != 4 {
        return Err(Error::Input(format!(
            "dHash needs views [S, 3, H, W] (or uint8 [S, H, W, 3]), got {:?}",
            views.dims()
        )));
    }
    let (s, c, h, w) = views.dims4()?;
    if c != 3 || h < HASH_ROWS || w < HASH_COLS + 1 {
        return Err(Error::Input(format!(
            "dHash needs [S, 3, H, W] views of at least {HASH_ROWS}x{} pixels, got {:?}",
            HASH_COLS + 1,
            views.dims()
        )));
    }
    let coef = Tensor::new(&[0.299f32, 0.587, 0.114], views.device())?.reshape((1, 3, 1, 1))?;
    let luma = views
        .to_dtype(DType::F32)?
        .broadcast_mul(&coef)?
        .sum(1)?
        .to_vec3::<f32>()?;
    let mut out = Vec::with_capacity(s);
    for img in luma {
        let cell = |r: usize, col: usize| -> f64 {
            let (r0, r1) = (r * h / HASH_ROWS, (r + 1) * h / HASH_ROWS);
            let (c0, c1) = (col * w / (HASH_COLS + 1), (col + 1) * w / (HASH_COLS + 1));
            let mut sum = 0f64;
            for row in &img[r0..r1] {
                sum += row[c0..c1].iter().map(|&v| v as f64).sum::<f64>();
            }
            sum / ((r1 - r0) * (c1 - c0)) as f64
        };
        let mut bits = 0u64;
        for r in 0..HASH_ROWS {
            let cells: Vec<f64> = (0..=HASH_COLS).map(|col| cell(r, col)).collect();
            for col in 0..HASH_COLS {
                if cells[col + 1] > cells[col] {
                    bits |= 1 << (r * HASH_COLS + col);
                }
            }
        }
        out.push(bits);
    }
    Ok(out)
}

/// What forms a geometry-cache key and when two keys match (part of `StrataConfig`).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CacheKeyConfig {
    /// Positions within the geometry views whose hashes form the key; `None`: all of them. A
    /// key over the fixed camera only reuses the memory while the wrist view changes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub views: Option<Vec<usize>>,
    /// Bits by which each view's hash may differ from a stored one for a hit (0: exact).
    pub hamming_radius: u32,
}

impl CacheKeyConfig {
    /// The key views among `n` geometry views, or an error naming a position that does not exist.
    pub fn key_views(&self, n: usize) -> Result<Vec<usize>> {
        match &self.views {
            None => Ok((0..n).collect()),
            Some(list) => {
                if let Some(&bad) = list.iter().find(|&&i| i >= n) {
                    return Err(Error::Config(format!(
                        "cache_key.views: position {bad} does not exist ({n} geometry views)"
                    )));
                }
                if list.is_empty() {
                    return Err(Error::Config("cache_key.views is empty".into()));
                }
                Ok(list.clone())
            }
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.hamming_radius > 64 {
            return Err(Error::Config(format!(
                "cache_key.hamming_radius {} exceeds the 64 bits of a dHash",
                self.hamming_radius
            )));
        }
        if self.views.as_ref().is_some_and(Vec::is_empty) {
            return Err(Error::Config("cache_key.views is empty".into()));
        }
        Ok(())
    }
}

/// Counters of the cache, over an episode (or since the statistics were last taken).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct CacheStats {
    /// Policy steps seen.
    pub steps: u64,
    /// Steps on which geometry was active (not bypassed by the router).
    pub active_steps: u64,
    pub hits: u64,
    /// Misses that ran the geometry expert and stored its memory.
    pub writes: u64,
    /// Steps the router bypassed geometry entirely.
    pub router_skips: u64,
    pub peak_entries: usize,
    /// Bytes held by the cached memories now.
    pub resident_bytes: usize,
}

impl CacheStats {
    /// Hits over geometry-active steps.
    pub fn hit_rate(&self) -> f64 {
        ratio(self.hits, self.active_steps)
    }
    /// Writes over geometry-active steps.
    pub fn write_rate(&self) -> f64 {
        ratio(self.writes, self.active_steps)
    }
    /// Steps that did not run the geometry expert (hits and bypasses) over all steps.
    pub fn skip_rate(&self) -> f64 {
        ratio(self.hits + self.router_skips, self.steps)
    }
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// What a lookup did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CacheEvent {
    Hit,
    Miss,
}

/// LRU cache from joint view hashes to geometry memory.
#[derive(Debug, Clone)]
pub struct GeometryCache {
    capacity: usize,
    hamming_radius: u32,
    /// Most recently used last.
    entries: Vec<(Vec<u64>, Tensor)>,
    stats: CacheStats,
}

impl GeometryCache {
    pub const DEFAULT_CAPACITY: usize = 8;

    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            hamming_radius: 0,
            entries: Vec::new(),
            stats: CacheStats::default(),
        }
    }

    /// Hits also within `radius` differing bits per view (see the module doc).
    pub fn with_hamming_radius(mut self, radius: u32) -> Self {
        self.hamming_radius = radius;
        self
    }

    pub fn hamming_radius(&self) -> u32 {
        self.hamming_radius
    }

    /// The entry `key` hits: an equal key, or with a radius the closest within it per view
    /// (most recent among equally close ones). A hit keeps the stored key, the one its memory
    /// was computed from, so reuse never drifts more than the radius from those frames.
    fn matching(&self, key: &[u64]) -> Option<usize> {
        if self.hamming_radius == 0 {
            return self.entries.iter().position(|(k, _)| k == key);
        }
        let mut best: Option<(u32, usize)> = None;
        for (i, (k, _)) in self.entries.iter().enumerate() {
            if k.len() != key.len() {
                continue;
            }
            let per_view = k.iter().zip(key).map(|(a, b)| (a ^ b).count_ones());
            if per_view.clone().any(|d| d > self.hamming_radius) {
                continue;
            }
            let total = per_view.sum::<u32>();
            // Later entries are more recent: `<=` lets them win ties.
            if best.is_none_or(|(d, _)| total <= d) {
                best = Some((total, i));
            }
        }
        best.map(|(_, i)| i)
    }

    /// No cache: every geometry-active step computes its memory (the paper's "SR−C" column of
    /// the efficiency table; `--no-cache` in `strata serve` / `strata eval libero`).
    pub fn disabled() -> Self {
        Self {
            capacity: 0,
            hamming_radius: 0,
            entries: Vec::new(),
            stats: CacheStats::default(),
        }
    }

    /// Whether memories are kept at all.
    pub fn is_enabled(&self) -> bool {
        self.capacity > 0
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn stats(&self) -> &CacheStats {
        &self.stats
    }

    /// Keys from least to most recently used.
    pub fn keys(&self) -> impl Iterator<Item = &[u64]> {
        self.entries.iter().map(|(k, _)| k.as_slice())
    }

    /// Clears entries and statistics (episode reset).
    pub fn reset(&mut self) {
        self.entries.clear();
        self.stats = CacheStats::default();
    }

    /// A step on which the router bypassed geometry.
    pub fn record_bypass(&mut self) {
        self.stats.steps += 1;
        self.stats.router_skips += 1;
    }

    /// A geometry-active step: the cached memory for `key`, or `compute()`'s result, stored
    /// (evicting the least recently used entry when full).
    pub fn get_or_compute(
        &mut self,
        key: Vec<u64>,
        compute: impl FnOnce() -> Result<Tensor>,
    ) -> Result<(Tensor, CacheEvent)> {
        if let Some(i) = self.matching(&key) {
            let entry = self.entries.remove(i);
            let memory = entry.1.clone();
            self.entries.push(entry);
            self.stats.steps += 1;
            self.stats.active_steps += 1;
            self.stats.hits += 1;
            return Ok((memory, CacheEvent::Hit));
        }
        let memory = compute()?.detach();
        if self.capacity == 0 {
            self.stats.steps += 1;
            self.stats.active_steps += 1;
            return Ok((memory, CacheEvent::Miss));
        }
        if self.entries.len() == self.capacity {
            self.entries.remove(0);
        }
        self.entries.push((key, memory.clone()));
        self.stats.steps += 1;
        self.stats.active_steps += 1;
        self.stats.writes += 1;
        self.stats.peak_entries = self.stats.peak_entries.max(self.entries.len());
        self.stats.resident_bytes = self
            .entries
            .iter()
            .map(|(_, t)| t.elem_count() * t.dtype().size_in_bytes())
            .sum();
        Ok((memory, CacheEvent::Miss))
    }
}
