//! The geometry memory of dataset frames for training batches, shared by the π0 and OFT data
//! pipelines: the frozen expert's output for a frame's geometry views (or, for the depth expert,
//! its recorded depth), the views' image-quality score, memoised per frame (both depend only on
//! the frame, and the expert is frozen).

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor};
use strata_data::lerobot::depth_key_of;
use strata_data::LeRobotDataset;
use strata_vla::depth::DepthView;
use strata_vla::expert::GeometryExpert;
use strata_vla::policy::views_quality;

use crate::{Error, Result};

/// Per-frame geometry memories and quality scores of one dataset.
pub(crate) struct FrameMemories<'a> {
    expert: &'a dyn GeometryExpert,
    /// Per geometry view, its camera's depth feature and intrinsics (only for an expert that
    /// reads depth).
    depth_features: Vec<(String, [[f64; 3]; 3])>,
    /// (geometry memory, image quality q) per (episode, frame).
    memo: RefCell<HashMap<(usize, usize), (Tensor, Tensor)>>,
    max_entries: usize,
    /// τ_q: frames below it get no geometry (and the expert does not run on them).
    tau_q: f64,
    /// Zeros shaped (and placed) like the memories computed so far: gated frames' memory.
    zero_memory: RefCell<Option<Tensor>>,
}

impl<'a> FrameMemories<'a> {
    /// `geometry_cameras`: the dataset camera keys of the geometry views, in order (their depth
    /// features are looked up for an expert that reads depth).
    pub fn new(
        ds: &LeRobotDataset,
        dataset: &Path,
        expert: &'a dyn GeometryExpert,
        geometry_cameras: &[String],
        max_entries: usize,
        tau_q: f64,
    ) -> Result<Self> {
        let depth_features = if expert.reads_depth() {
            geometry_cameras
                .iter()
                .map(|key| camera_depth_feature(ds, key, dataset))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        Ok(Self {
            expert,
            depth_features,
            memo: RefCell::new(HashMap::new()),
            max_entries,
            tau_q,
            zero_memory: RefCell::new(None),
        })
    }

    /// The frame's geometry memory and quality score, computed once per frame while the
    /// memo has room (the views are only prepared on a miss).
    pub fn get(
        &self,
        ds: &LeRobotDataset,
        key: (usize, usize),
        views: impl FnOnce() -> strata_models::Result<Vec<Tensor>>,
    ) -> Result<(Tensor, Tensor)> {
        let (ep, t) = key;
        if let Some(m) = self.memo.borrow().get(&key) {
            return Ok(m.clone());
        }
        let views = &views()?;
        // Paper lines 922–923: "VGGT is evaluated for all frames that pass the image-quality
        // constraint"; a frame below τ_q has its geometry branch disabled (α = 0, also while α is
        // forced to 1, see `forward`), so its memory is zeros and VGGT does not run — except once,
        // when no memory has been computed yet, to learn the memory's shape.
        let quality = views_quality(views)?;
        let passes = quality.to_vec1::<f32>()?.first().copied().unwrap_or(0.0) as f64 >= self.tau_q;
        let known = self.zero_memory.borrow().clone();
        let memory = match known {
            Some(zeros) if !passes => zeros,
            _ => {
                // Kept in f32 on the host whatever the expert's precision; the adapters cast
                // it to theirs.
                let m = if self.expert.reads_depth() {
                    self.expert.encode_depth(&self.depth_views(ds, ep, t)?)?
                } else {
                    self.expert.encode_views(views)?
                };
                let m = m.to_dtype(DType::F32)?.detach();
                let zeros = m.zeros_like()?;
                *self.zero_memory.borrow_mut() = Some(zeros.clone());
                if passes {
                    m
                } else {
                    zeros
                }
            }
        };
        let m = (memory, quality);
        let mut memo = self.memo.borrow_mut();
        if memo.len() < self.max_entries {
            memo.insert(key, m.clone());
        }
        Ok(m)
    }

    /// Frame `t`'s metric depth of the geometry cameras, as recorded (the evaluation client
    /// sends the render unchanged too, so both ends see the same depth).
    fn depth_views(&self, ds: &LeRobotDataset, ep: usize, t: usize) -> Result<Vec<DepthView>> {
        self.depth_features
            .iter()
            .map(|(key, intrinsics)| {
                let d = ds.depth(ep, key, t)?;
                Ok(DepthView {
                    depth: d.metres,
                    height: d.height,
                    width: d.width,
                    intrinsics: *intrinsics,
                })
            })
            .collect()
    }
}

/// The depth feature recorded for camera `key` ([`depth_key_of`]) and its intrinsics, for the
/// depth geometry expert.
fn camera_depth_feature(
    ds: &LeRobotDataset,
    key: &str,
    dataset: &Path,
) -> Result<(String, [[f64; 3]; 3])> {
    let depth_key = depth_key_of(key);
    if !ds.depth_keys().contains(&depth_key) {
        return Err(Error::Config(format!(
            "{}: the depth geometry expert needs the depth of camera {key:?} as {depth_key:?}, \
             but the dataset has depth features {:?} (record with --depth)",
            dataset.display(),
            ds.depth_keys()
        )));
    }
    let k = ds.depth_intrinsics(&depth_key)?.ok_or_else(|| {
        Error::Config(format!(
            "{}: depth feature {depth_key:?} has no info.depth.intrinsics",
            dataset.display()
        ))
    })?;
    Ok((depth_key, k))
}
