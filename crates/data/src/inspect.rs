//! Looking at a LeRobot dataset: a summary of what it holds ([`DatasetInfo`], as
//! `strata dataset info` prints it) and the RGB frame a policy is fed at a global index
//! ([`frame_at`]).
//!
//! Camera codec and resolution come from probing the camera's first video file (what a decoder
//! will actually see); `meta/info.json`'s `video.*` entries (which lerobot writes from its own
//! probe) are the fallback when the file cannot be probed.

use std::path::PathBuf;

use serde::Serialize;
use serde_json::Value;

use crate::video::{self, Image};
use crate::{Error, LeRobotDataset, Result};

/// The five columns every LeRobot frame has, in lerobot's `DEFAULT_FEATURES` order.
pub const DEFAULT_FRAME_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

#[derive(Debug, Clone, Serialize)]
pub struct FeatureInfo {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<u64>,
    /// info.json's `names` (a list, a dict of lists, or null).
    pub names: Value,
}

#[derive(Debug, Clone, Serialize)]
pub struct CameraInfo {
    pub key: String,
    /// `"video"` (mp4 files) or `"image"` (PNG/JPEG bytes in the data parquet).
    pub storage: String,
    /// Codec name (`av1`, `h264`, ...); `None` for images in parquet.
    pub codec: Option<String>,
    pub pix_fmt: Option<String>,
    pub width: usize,
    pub height: usize,
    /// Frame rate of the video stream, when probed.
    pub fps: Option<f64>,
    /// Where codec and resolution come from: a probed file, `meta/info.json`, or a decoded frame.
    pub source: String,
    /// Why probing failed, when it did (the values then come from meta/info.json).
    pub probe_error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeLengths {
    pub min: usize,
    pub mean: f64,
    pub max: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct StatsInfo {
    /// Features with statistics in `meta/stats.json` (absent: `None`).
    pub stats_json: Option<Vec<String>>,
    /// Statistic names in `meta/stats.json` (`min`, `max`, `mean`, `std`, `q01`, ...).
    pub stats_json_stats: Vec<String>,
    /// An openpi `norm_stats.json` at the dataset root (what `strata norm-stats` writes).
    pub norm_stats_json: Option<PathBuf>,
}

/// What `strata dataset info` reports.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    pub root: PathBuf,
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub fps: f64,
    pub episodes: usize,
    pub frames: usize,
    pub duration_s: f64,
    pub episode_lengths: EpisodeLengths,
    /// Every feature of meta/info.json: data features by name, then lerobot's frame columns.
    pub features: Vec<FeatureInfo>,
    pub cameras: Vec<CameraInfo>,
    /// Task strings by `task_index`.
    pub tasks: Vec<String>,
    pub stats: StatsInfo,
}

fn features(info: &Value) -> Vec<FeatureInfo> {
    let Some(map) = info["features"].as_object() else {
        return Vec::new();
    };
    let rank = |name: &str| {
        DEFAULT_FRAME_COLUMNS
            .iter()
            .position(|c| *c == name)
            .map_or(0, |i| i + 1)
    };
    let mut out: Vec<FeatureInfo> = map
        .iter()
        .map(|(name, f)| FeatureInfo {
            name: name.clone(),
            dtype: f["dtype"].as_str().unwrap_or("?").to_string(),
            shape: f["shape"]
                .as_array()
                .map(|s| s.iter().filter_map(Value::as_u64).collect())
                .unwrap_or_default(),
            names: f["names"].clone(),
        })
        .collect();
    out.sort_by(|a, b| (rank(&a.name), &a.name).cmp(&(rank(&b.name), &b.name)));
    out
}

fn camera_info(ds: &LeRobotDataset, cam: usize) -> CameraInfo {
    let key = &ds.camera_keys()[cam];
    let feature = &ds.info()["features"][key];
    let shape: Vec<usize> = feature["shape"]
        .as_array()
        .map(|s| {
            s.iter()
                .filter_map(|v| v.as_u64())
                .map(|v| v as usize)
                .collect()
        })
        .unwrap_or_default();
    let (height, width) = (
        shape.first().copied().unwrap_or(0),
        shape.get(1).copied().unwrap_or(0),
    );
    let segment = ds
        .episodes()
        .first()
        .and_then(|e| e.videos.get(cam).cloned().flatten());
    let Some(segment) = segment else {
        // Images in parquet: the first frame's own size.
        let (height, width, source) = match ds.image(0, key, 0) {
            Ok(img) => (img.height, img.width, "decoded frame 0".to_string()),
            Err(_) => (height, width, "meta/info.json".to_string()),
        };
        return CameraInfo {
            key: key.clone(),
            storage: "image".into(),
            codec: None,
            pix_fmt: None,
            width,
            height,
            fps: None,
            source,
            probe_error: None,
        };
    };
    match video::probe(&segment.path) {
        Ok(v) => CameraInfo {
            key: key.clone(),
            storage: "video".into(),
            codec: Some(v.codec),
            pix_fmt: Some(v.pix_fmt),
            width: v.width,
            height: v.height,
            fps: Some(v.fps),
            source: segment.path.display().to_string(),
            probe_error: None,
        },
        Err(e) => {
            let vi = &feature["info"];
            let text = |k: &str| vi[k].as_str().map(str::to_string);
            let size = |k: &str, fallback: usize| vi[k].as_u64().map_or(fallback, |v| v as usize);
            CameraInfo {
                key: key.clone(),
                storage: "video".into(),
                codec: text("video.codec"),
                pix_fmt: text("video.pix_fmt"),
                width: size("video.width", width),
                height: size("video.height", height),
                fps: vi["video.fps"].as_f64(),
                source: "meta/info.json".into(),
                probe_error: Some(e.to_string()),
            }
        }
    }
}

fn stats_info(ds: &LeRobotDataset) -> StatsInfo {
    let (features, stats) = match ds.stats_json().and_then(Value::as_object) {
        Some(m) => {
            let mut stats: Vec<String> = m
                .values()
                .filter_map(Value::as_object)
                .flat_map(|f| f.keys().cloned())
                .collect();
            stats.sort();
            stats.dedup();
            (Some(m.keys().cloned().collect()), stats)
        }
        None => (None, Vec::new()),
    };
    let norm = ds.root().join("norm_stats.json");
    StatsInfo {
        stats_json: features,
        stats_json_stats: stats,
        norm_stats_json: norm.is_file().then_some(norm),
    }
}

impl DatasetInfo {
    /// Summarizes an opened dataset (probes one video file per camera).
    pub fn of(ds: &LeRobotDataset) -> Self {
        let lengths: Vec<usize> = ds.episodes().iter().map(|e| e.length).collect();
        let info = ds.info();
        DatasetInfo {
            root: ds.root().to_path_buf(),
            codebase_version: ds.version().to_string(),
            robot_type: info["robot_type"].as_str().map(str::to_string),
            fps: ds.fps(),
            episodes: ds.num_episodes(),
            frames: ds.num_frames(),
            duration_s: ds.num_frames() as f64 / ds.fps(),
            episode_lengths: EpisodeLengths {
                min: lengths.iter().copied().min().unwrap_or(0),
                mean: lengths.iter().sum::<usize>() as f64 / lengths.len().max(1) as f64,
                max: lengths.iter().copied().max().unwrap_or(0),
            },
            features: features(info),
            cameras: (0..ds.camera_keys().len())
                .map(|c| camera_info(ds, c))
                .collect(),
            tasks: ds.tasks().to_vec(),
            stats: stats_info(ds),
        }
    }
}

/// Tasks listed in full up to this many; then the first ones and a count.
const TASKS_SHOWN: usize = 50;

impl std::fmt::Display for DatasetInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "dataset   {}", self.root.display())?;
        writeln!(
            f,
            "version   {}{}",
            self.codebase_version,
            self.robot_type
                .as_deref()
                .map(|r| format!("  (robot_type {r})"))
                .unwrap_or_default()
        )?;
        let l = &self.episode_lengths;
        writeln!(
            f,
            "episodes  {}  (length min {} / mean {:.1} / max {})",
            self.episodes, l.min, l.mean, l.max
        )?;
        writeln!(
            f,
            "frames    {}  at {} fps ({:.1} s)",
            self.frames, self.fps, self.duration_s
        )?;
        writeln!(f, "features")?;
        let width = self
            .features
            .iter()
            .map(|x| x.name.len())
            .max()
            .unwrap_or(0);
        for x in &self.features {
            writeln!(f, "  {:width$}  {:8} {:?}", x.name, x.dtype, x.shape)?;
        }
        if self.cameras.is_empty() {
            writeln!(f, "cameras   none")?;
        } else {
            writeln!(f, "cameras")?;
            let width = self.cameras.iter().map(|c| c.key.len()).max().unwrap_or(0);
            for c in &self.cameras {
                let codec = match (&c.codec, &c.pix_fmt) {
                    (Some(codec), Some(p)) => format!("{codec} {p}"),
                    (Some(codec), None) => codec.clone(),
                    _ => "PNG/JPEG in parquet".into(),
                };
                let fps = c.fps.map(|r| format!(" {r} fps")).unwrap_or_default();
                writeln!(
                    f,
                    "  {:width$}  {:5} {}x{} (WxH) {codec}{fps}  [from {}]",
                    c.key, c.storage, c.width, c.height, c.source
                )?;
                if let Some(e) = &c.probe_error {
                    writeln!(f, "  {:width$}  probe failed: {e}", "")?;
                }
            }
        }
        writeln!(f, "tasks     {}", self.tasks.len())?;
        for (i, t) in self.tasks.iter().enumerate().take(TASKS_SHOWN) {
            writeln!(f, "  {i:>4}  {t}")?;
        }
        if self.tasks.len() > TASKS_SHOWN {
            writeln!(
                f,
                "  ... {} more (--json lists all)",
                self.tasks.len() - TASKS_SHOWN
            )?;
        }
        match &self.stats.stats_json {
            Some(feats) => writeln!(
                f,
                "stats     meta/stats.json: {} features ({})",
                feats.len(),
                self.stats.stats_json_stats.join(", ")
            )?,
            None => writeln!(f, "stats     no meta/stats.json")?,
        }
        match &self.stats.norm_stats_json {
            Some(p) => writeln!(f, "          openpi norm stats: {}", p.display()),
            None => writeln!(
                f,
                "          no norm_stats.json (openpi); `strata norm-stats` writes one"
            ),
        }
    }
}

/// The episode (position in [`LeRobotDataset::episodes`]) and frame holding global frame
/// `index` (the dataset's `index` column: episode `e` holds `dataset_from_index .. + length`).
pub fn locate_frame(ds: &LeRobotDataset, index: usize) -> Result<(usize, usize)> {
    ds.episodes()
        .iter()
        .position(|e| (e.dataset_from_index..e.dataset_from_index + e.length).contains(&index))
        .map(|p| (p, index - ds.episodes()[p].dataset_from_index))
        .ok_or_else(|| {
            Error::Input(format!(
                "frame index {index} out of range: {} holds {} frames (global indices 0..{})",
                ds.root().display(),
                ds.num_frames(),
                ds.num_frames()
            ))
        })
}

/// The decoded RGB frame at global `index` of one camera, or of every camera side by side (in
/// [`LeRobotDataset::camera_keys`] order, top-aligned, black below shorter views).
pub fn frame_at(ds: &LeRobotDataset, index: usize, camera: Option<&str>) -> Result<Image> {
    let (episode, t) = locate_frame(ds, index)?;
    if let Some(key) = camera {
        return ds.image(episode, key, t);
    }
    if ds.camera_keys().is_empty() {
        return Err(Error::Input(format!(
            "{}: the dataset has no camera features (dtype video or image)",
            ds.root().display()
        )));
    }
    Ok(side_by_side(&ds.images(episode, t)?))
}

/// Concatenates images left to right.
pub fn side_by_side(images: &[Image]) -> Image {
    let height = images.iter().map(|i| i.height).max().unwrap_or(0);
    let width: usize = images.iter().map(|i| i.width).sum();
    let mut out = Image::filled(height, width, [0, 0, 0]);
    let mut x0 = 0;
    for img in images {
        for y in 0..img.height {
            let src = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
            let dst = (y * width + x0) * 3;
            out.data[dst..dst + src.len()].copy_from_slice(src);
        }
        x0 += img.width;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn side_by_side_pads_shorter_views() {
        let a = Image::filled(2, 3, [10, 20, 30]);
        let b = Image::filled(1, 2, [200, 100, 50]);
        let c = side_by_side(&[a, b]);
        assert_eq!((c.height, c.width), (2, 5));
        assert_eq!(c.pixel(1, 2), [10, 20, 30]);
        assert_eq!(c.pixel(0, 3), [200, 100, 50]);
        assert_eq!(c.pixel(1, 4), [0, 0, 0]);
    }
}
