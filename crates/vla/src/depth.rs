//! A privileged geometry expert for the simulator (issue 15 §2): the geometry memory from the
//! simulator's metric depth render of the same cameras instead of VGGT. VGGT-1B weights cannot
//! be downloaded here and VGGT with random weights carries no geometry, so this is how strata
//! measures whether injected geometry helps; VGGT stays the production expert. It is privileged
//! information (exact depth, no sensor noise) and documented as such wherever it is used.
//!
//! Per view, the depth map is back-projected to camera-frame points with the pinhole intrinsics
//! (`X = (u − cx)·z / fx`, `Y = (v − cy)·z / fy`, `Z = z` at pixel centres `u = col + ½`,
//! `v = row + ½`), then pooled on a `grid × grid` lattice of cells — 19 × 19 as VGGT's memory
//! (37 × 37 patches at stride 2) — into [`CELL_FEATURES`] numbers per cell: the mean point, the
//! depth spread, the mean surface normal (from the cross product of neighbouring point
//! differences, turned towards the camera), the share of valid pixels, the cell's place in the image and the view's index.
//! A fixed, parameter-free map lifts them to the memory width: random Fourier features
//! `sqrt(2 / D)·cos(2π·f·B + b)` with `B ~ N(0, σ²)` and `b ~ U(0, 1)` drawn from a seed, which
//! keep nearby geometry nearby (a Gaussian-kernel embedding) and need no training.
//!
//! Wiring: the dataset records depth (`tools/libero/lerobot_dataset.py --depth`,
//! `observation.depth.*`), `strata train --geometry-expert depth` trains with it, the checkpoint's
//! `strata_config.json` names it, and `strata serve` routes the robot profile's depth keys to it.
//! The RGB views still give the router's quality score and the cache key.

use candle_core::{Device, Tensor};
use strata_models::rng::SplitMix64;
use strata_models::{Error, Result};

/// Numbers pooled per cell: mean X, Y, Z (m), depth std (m), normal x, y, z, valid share, cell
/// centre u, v in [−1, 1], view index.
pub const CELL_FEATURES: usize = 11;

/// One view's metric depth.
#[derive(Debug, Clone)]
pub struct DepthView {
    /// Metres along the optical axis, row-major `height × width`; 0, negative or non-finite =
    /// no depth at that pixel.
    pub depth: Vec<f32>,
    pub height: usize,
    pub width: usize,
    /// Pinhole `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` at this size.
    pub intrinsics: [[f64; 3]; 3],
}

impl DepthView {
    fn check(&self, i: usize) -> Result<()> {
        if self.depth.len() != self.height * self.width || self.height == 0 || self.width == 0 {
            return Err(Error::Input(format!(
                "depth view {i}: {} values for {}×{}",
                self.depth.len(),
                self.height,
                self.width
            )));
        }
        let k = &self.intrinsics;
        if !(k[0][0] > 0.0 && k[1][1] > 0.0 && k[0][0].is_finite() && k[1][1].is_finite()) {
            return Err(Error::Input(format!(
                "depth view {i}: focal lengths fx {} fy {} must be positive",
                k[0][0], k[1][1]
            )));
        }
        Ok(())
    }

    fn z(&self, row: usize, col: usize) -> Option<f64> {
        let z = self.depth[row * self.width + col] as f64;
        (z.is_finite() && z > 0.0).then_some(z)
    }

    /// The camera-frame point of pixel (row, col).
    fn point(&self, row: usize, col: usize) -> Option<[f64; 3]> {
        let z = self.z(row, col)?;
        let k = &self.intrinsics;
        let (u, v) = (col as f64 + 0.5, row as f64 + 0.5);
        Some([(u - k[0][2]) * z / k[0][0], (v - k[1][2]) * z / k[1][1], z])
    }
}

/// The expert's settings (recorded in `strata_config.json` as
/// `"geometry_expert": {"kind": "depth", ...}`, so serving rebuilds the same map).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthGeometryConfig {
    /// Cells per side (19: VGGT's 361 tokens per view).
    pub grid: usize,
    /// Memory width (the adapters' `geometry_dim`); even.
    pub dim: usize,
    /// Std σ of the Fourier frequencies, per unit of feature (metres for the point features).
    pub frequency_std: f64,
    pub seed: u64,
}

impl DepthGeometryConfig {
    pub fn new(dim: usize) -> Self {
        Self {
            grid: 19,
            dim,
            frequency_std: 1.0,
            seed: 0x5EED_DE97,
        }
    }
}

/// Depth → geometry memory (see the module doc).
#[derive(Debug, Clone)]
pub struct DepthGeometry {
    cfg: DepthGeometryConfig,
    /// `[CELL_FEATURES, dim]` frequencies and `[dim]` phases (in turns).
    frequencies: Vec<f64>,
    phases: Vec<f64>,
}

impl DepthGeometry {
    pub fn new(cfg: DepthGeometryConfig) -> Result<Self> {
        if cfg.dim == 0 || cfg.grid == 0 {
            return Err(Error::Config(format!(
                "depth geometry: dim {} and grid {} must be positive",
                cfg.dim, cfg.grid
            )));
        }
        let mut rng = SplitMix64::new(cfg.seed);
        let frequencies = (0..CELL_FEATURES * cfg.dim)
            .map(|_| rng.normal() * cfg.frequency_std)
            .collect();
        let phases = (0..cfg.dim).map(|_| rng.uniform()).collect();
        Ok(Self {
            cfg,
            frequencies,
            phases,
        })
    }

    pub fn dim(&self) -> usize {
        self.cfg.dim
    }

    /// The pooled features of every cell of one view, row-major over the grid.
    pub fn cell_features(
        &self,
        view: &DepthView,
        index: usize,
    ) -> Result<Vec<[f64; CELL_FEATURES]>> {
        view.check(index)?;
        let (h, w) = (view.height, view.width);
        // Every pixel's point once, then its unit normal from the neighbours right and below.
        let points: Vec<Option<[f64; 3]>> = (0..h * w).map(|i| view.point(i / w, i % w)).collect();
        let normals: Vec<Option<[f64; 3]>> = (0..h * w)
            .map(|i| {
                let (r, c) = (i / w, i % w);
                let p = points[i]?;
                let right = points[(c + 1 < w).then_some(i + 1)?]?;
                let below = points[(r + 1 < h).then_some(i + w)?]?;
                pixel_normal(p, right, below)
            })
            .collect();
        let g = self.cfg.grid;
        let span = |i: usize, n: usize| (i * n / g, ((i + 1) * n / g).max(i * n / g + 1).min(n));
        let centre = |i: usize| 2.0 * (i as f64 + 0.5) / g as f64 - 1.0;
        let mut out = Vec::with_capacity(g * g);
        for gr in 0..g {
            for gc in 0..g {
                let ((r0, r1), (c0, c1)) = (span(gr, h), span(gc, w));
                let pixels = (r0..r1).flat_map(|r| (c0..c1).map(move |c| r * w + c));
                let (mut sum, mut normal, mut zz, mut n, mut total) =
                    ([0f64; 3], [0f64; 3], 0f64, 0usize, 0usize);
                for i in pixels {
                    total += 1;
                    let Some(p) = points[i] else { continue };
                    add(&mut sum, p);
                    zz += p[2] * p[2];
                    n += 1;
                    if let Some(nm) = normals[i] {
                        add(&mut normal, nm);
                    }
                }
                let mean = if n > 0 {
                    sum.map(|s| s / n as f64)
                } else {
                    [0.0; 3]
                };
                let spread = if n > 0 {
                    (zz / n as f64 - mean[2] * mean[2]).max(0.0).sqrt()
                } else {
                    0.0
                };
                let normal = unit(normal).unwrap_or([0.0; 3]);
                out.push([
                    mean[0],
                    mean[1],
                    mean[2],
                    spread,
                    normal[0],
                    normal[1],
                    normal[2],
                    n as f64 / total.max(1) as f64,
                    centre(gc),
                    centre(gr),
                    index as f64,
                ]);
            }
        }
        Ok(out)
    }

    /// The memory `[1, S·grid², dim]` (f32) of one observation's depth views.
    pub fn memory(&self, views: &[DepthView], device: &Device) -> Result<Tensor> {
        if views.is_empty() {
            return Err(Error::Input(
                "depth geometry needs at least one view".into(),
            ));
        }
        let d = self.cfg.dim;
        let scale = (2.0 / d as f64).sqrt();
        let mut data = Vec::new();
        for (i, v) in views.iter().enumerate() {
            for f in self.cell_features(v, i)? {
                for j in 0..d {
                    let mut t = self.phases[j];
                    for (k, x) in f.iter().enumerate() {
                        t += x * self.frequencies[k * d + j];
                    }
                    data.push((scale * (std::f64::consts::TAU * t).cos()) as f32);
                }
            }
        }
        let tokens = data.len() / d;
        Ok(Tensor::from_vec(data, (1, tokens, d), device)?)
    }
}

fn add(acc: &mut [f64; 3], x: [f64; 3]) {
    for (a, v) in acc.iter_mut().zip(x) {
        *a += v;
    }
}

fn unit(x: [f64; 3]) -> Option<[f64; 3]> {
    let len = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    (len > 0.0).then(|| x.map(|v| v / len))
}

/// The unit normal at `p` of the surface through its right and lower neighbours, turned
/// towards the camera (the origin: n · p < 0).
fn pixel_normal(p: [f64; 3], right: [f64; 3], below: [f64; 3]) -> Option<[f64; 3]> {
    let a = [right[0] - p[0], right[1] - p[1], right[2] - p[2]];
    let b = [below[0] - p[0], below[1] - p[1], below[2] - p[2]];
    let n = unit([
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ])?;
    let facing = n.iter().zip(p).map(|(n, x)| n * x).sum::<f64>() > 0.0;
    Some(if facing { n.map(|v| -v) } else { n })
}
