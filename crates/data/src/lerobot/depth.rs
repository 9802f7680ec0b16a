//! Depth maps stored in a LeRobot dataset, as `tools/libero/lerobot_dataset.py --depth` records
//! them: features `observation.depth.X` beside the cameras `observation.images.X`, one-channel
//! (8- or 16-bit) PNG images in parquet (the HF `Image` feature of codebase v3.0 and v2.1), in
//! the unit `info["depth.unit"]` names, with the pinhole intrinsics in `info["depth.intrinsics"]`.
//!
//! A feature is a depth map when it is an image or video of one channel, or carries lerobot's
//! `video.is_depth_map`; depth stored as video is refused (lossy codecs do not keep depth).

use serde_json::Value;

use super::meta::is_depth_feature;
use super::LeRobotDataset;
use crate::{Error, Result};

/// A depth map: metres along the optical axis, row-major; 0 where it holds no depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub metres: Vec<f32>,
    pub height: usize,
    pub width: usize,
}

impl DepthMap {
    /// A one-channel (16-bit) PNG of `metres_per_unit` units, as `lerobot_dataset.py --depth`
    /// stores depth in a dataset and `eval_libero.py --record --depth` beside the frames; `what`
    /// names it in errors.
    pub fn decode_png(bytes: &[u8], metres_per_unit: f64, what: &str) -> Result<Self> {
        let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
            .map_err(|e| Error::Format(format!("{what}: {e}")))?;
        if img.color().channel_count() != 1 {
            return Err(Error::Format(format!(
                "{what}: a depth map has one channel, this PNG has {}",
                img.color().channel_count()
            )));
        }
        let (width, height) = (img.width() as usize, img.height() as usize);
        let metres = img
            .into_luma16()
            .into_raw()
            .into_iter()
            .map(|v| (v as f64 * metres_per_unit) as f32)
            .collect();
        Ok(DepthMap {
            metres,
            height,
            width,
        })
    }
}

/// The depth feature of camera `camera_key`: `observation.images.X` → `observation.depth.X`, as
/// `tools/libero/lerobot_dataset.py --depth` records them.
pub fn depth_key_of(camera_key: &str) -> String {
    let name = camera_key
        .strip_prefix("observation.images.")
        .unwrap_or(camera_key);
    format!("observation.depth.{name}")
}

impl LeRobotDataset {
    /// Depth-map features (one channel, or lerobot's `video.is_depth_map`), in info.json order.
    pub fn depth_keys(&self) -> &[String] {
        &self.depth_keys
    }

    fn depth_feature(&self, key: &str) -> Result<&Value> {
        let f = &self.info["features"][key];
        if !is_depth_feature(f) {
            return Err(Error::Input(format!(
                "{}: {key:?} is not a depth feature (it has {:?})",
                self.root.display(),
                self.depth_keys()
            )));
        }
        Ok(f)
    }

    /// The pinhole intrinsics `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` a depth feature records
    /// at its size (`info["depth.intrinsics"]`, as `tools/libero/lerobot_dataset.py --depth`
    /// writes them); `None` when it records none.
    pub fn depth_intrinsics(&self, key: &str) -> Result<Option<[[f64; 3]; 3]>> {
        let k = &self.depth_feature(key)?["info"]["depth.intrinsics"];
        if k.is_null() {
            return Ok(None);
        }
        let bad = || {
            Error::format(
                &self.root,
                format!("{key:?} depth.intrinsics must be a 3x3 array of numbers, got {k}"),
            )
        };
        let mut out = [[0f64; 3]; 3];
        let rows = k.as_array().filter(|r| r.len() == 3).ok_or_else(bad)?;
        for (o, r) in out.iter_mut().zip(rows) {
            let r = r.as_array().filter(|r| r.len() == 3).ok_or_else(bad)?;
            for (x, v) in o.iter_mut().zip(r) {
                *x = v.as_f64().ok_or_else(bad)?;
            }
        }
        Ok(Some(out))
    }

    /// Every depth map of one episode of depth feature `key`: one-channel PNG images in the
    /// parquet (8 or 16 bit) in the unit `info["depth.unit"]` names (`mm` or `m`), as metres.
    /// Depth stored as video is refused (lossy codecs do not keep depth).
    pub fn episode_depths(&self, episode: usize, key: &str) -> Result<Vec<DepthMap>> {
        let scale = self.depth_scale(key, episode)?;
        self.column_bytes(episode, key)?
            .iter()
            .enumerate()
            .map(|(t, bytes)| self.decode_depth(bytes, scale, key, episode, t))
            .collect()
    }

    /// Frame `t`'s depth map of one episode (see [`Self::episode_depths`]).
    pub fn depth(&self, episode: usize, key: &str, t: usize) -> Result<DepthMap> {
        let scale = self.depth_scale(key, episode)?;
        let len = self.episodes[episode].length;
        if t >= len {
            return Err(Error::Input(format!(
                "{}: {key:?} episode {episode} has {len} frames, not frame {t}",
                self.root.display()
            )));
        }
        // One row read: the trainer asks frame by frame.
        let bytes = self.column_bytes_of(episode, key, t..t + 1)?;
        self.decode_depth(&bytes[0], scale, key, episode, t)
    }

    /// Metres per stored unit of depth feature `key` (checked to be lossless images).
    fn depth_scale(&self, key: &str, episode: usize) -> Result<f64> {
        let f = self.depth_feature(key)?;
        if f["dtype"].as_str() != Some("image") {
            return Err(Error::Input(format!(
                "{}: depth feature {key:?} is stored as {}; strata reads depth from lossless \
                 parquet images only",
                self.root.display(),
                f["dtype"]
            )));
        }
        let scale = match f["info"]["depth.unit"].as_str() {
            Some("mm") => 1e-3,
            Some("m") => 1.0,
            other => {
                return Err(Error::format(
                    &self.root,
                    format!(
                        "depth feature {key:?}: depth.unit {other:?}; strata reads \"mm\" or \"m\""
                    ),
                ))
            }
        };
        if episode >= self.episodes.len() {
            return Err(Error::Input(format!(
                "episode {episode} of {}",
                self.episodes.len()
            )));
        }
        Ok(scale)
    }

    fn decode_depth(
        &self,
        bytes: &[u8],
        scale: f64,
        key: &str,
        episode: usize,
        t: usize,
    ) -> Result<DepthMap> {
        let what = || {
            format!(
                "{}: {key:?} episode {episode} frame {t}",
                self.root.display()
            )
        };
        DepthMap::decode_png(bytes, scale, &what())
    }
}
