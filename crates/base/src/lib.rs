//! What `strata-data` (datasets, samplers, statistics) and `strata-models` (the networks and
//! their processing) both need, kept here so that neither depends on the other: the seeded
//! generator behind reproducible sampling, random weights and flow-matching draws, and the
//! epsilon of openpi's normalization, which the training statistics and the serving normalizer
//! must share.

pub mod rng;

/// openpi's epsilon in `Normalize`/`Unnormalize` (`src/openpi/transforms.py`).
pub const OPENPI_EPS: f64 = 1e-6;
