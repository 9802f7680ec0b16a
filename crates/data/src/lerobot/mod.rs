//! LeRobot dataset reader: codebase v3.0 and v2.1, frames from parquet, images from mp4 (shared
//! v3.0 files or per-episode v2.1 files) or from parquet (HF `Image` structs of PNG/JPEG bytes).
//!
//! Layouts (lerobot's `datasets/utils.py` and `datasets/lerobot_dataset.py`):
//! - v3.0: `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet` (task string in the column
//!   `task` — pandas' index column — or `__index_level_0__`, plus `task_index`; `meta/tasks.jsonl`
//!   is accepted too), `meta/episodes/chunk-*/file-*.parquet` (one row per episode), frames in the
//!   `data_path` files, videos in the `video_path` files with per-episode `from_timestamp`.
//! - v2.1: `meta/{info.json, tasks.jsonl, episodes.jsonl}`, one parquet and one mp4 per episode.
//!
//! Every frame column (timestamps, indices, `observation.state`, `action`) is loaded at
//! [`LeRobotDataset::open`]; images are read on demand and the decoded frames of the most recently
//! used (episode, camera) segments stay in a small LRU (see [`LeRobotDataset::set_cache_segments`]).
//! Decode cost: see [`crate::video`].
//!
//! One file per job (each names the format version it implements):
//! - `mod.rs` (this file): [`LeRobotDataset`], its opening and its per-frame accessors;
//! - `meta.rs`: `meta/info.json`, JSON Lines, the path templates;
//! - `columns.rs`: the Arrow column readers of the parquet files;
//! - `episodes.rs`: the task and episode lists (v3.0 and v2.1);
//! - `frames.rs`: the frame table read at open (states, actions, timestamps, tasks);
//! - `images.rs`: camera frames from mp4 or parquet, and their cache;
//! - `depth.rs`: depth maps stored as parquet PNGs.

mod columns;
mod depth;
mod episodes;
mod frames;
mod images;
mod meta;

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde_json::Value;

pub(crate) use columns::{col, floats, ints, is_string, read_parquet, strings, vectors};
pub use depth::{depth_key_of, DepthMap};
use episodes::{check_videos_exist, load_episodes, load_tasks};
use images::SegmentCache;
pub(crate) use meta::{format_template, v21_template_values, TemplateValue};
use meta::{read_stats, Camera, InfoJson};

use crate::{Error, Result};

/// One episode, as listed in `meta/episodes` (v3.0) or `meta/episodes.jsonl` (v2.1).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// The dataset's `episode_index` (methods take the position in [`LeRobotDataset::episodes`]).
    pub index: usize,
    /// Number of frames.
    pub length: usize,
    /// Task strings of the episode.
    pub tasks: Vec<String>,
    /// `task_index` of the episode's first frame.
    pub task_index: usize,
    /// Global `index` of the first frame (v3.0 `dataset_from_index`; v2.1: frames before it).
    pub dataset_from_index: usize,
    /// Per camera key (in [`LeRobotDataset::camera_keys`] order): the episode's video segment, or
    /// `None` for cameras stored as images in parquet.
    pub videos: Vec<Option<VideoSegment>>,
    /// Position of the first frame in the reader's frame arrays.
    first_row: usize,
}

/// Where one episode of one camera lies in an mp4.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSegment {
    pub path: PathBuf,
    /// Frame `t` of the episode is at `from_timestamp + timestamp[t]` in the file.
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// A LeRobot dataset on disk (v3.0 or v2.1). `episode` arguments are positions in
/// [`episodes`](Self::episodes) (`0..num_episodes()`), `t` is the frame within the episode.
pub struct LeRobotDataset {
    root: PathBuf,
    version: String,
    info: Value,
    fps: f64,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    camera_keys: Vec<String>,
    /// Depth-map features, in info.json order.
    depth_keys: Vec<String>,
    cameras: Vec<Camera>,
    state_dim: usize,
    action_dim: usize,
    states: Vec<f32>,
    actions: Vec<f32>,
    /// Per frame (episode-major, frame_index order): `timestamp`, `task_index`, source file / row.
    timestamps: Vec<f64>,
    task_index: Vec<usize>,
    src_file: Vec<u32>,
    src_row: Vec<u32>,
    data_files: Vec<PathBuf>,
    stats: Option<Value>,
    cache: Mutex<SegmentCache>,
}

impl std::fmt::Debug for LeRobotDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LeRobotDataset")
            .field("root", &self.root)
            .field("version", &self.version)
            .field("fps", &self.fps)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.timestamps.len())
            .field("cameras", &self.camera_keys)
            .finish()
    }
}

impl LeRobotDataset {
    /// Opens the dataset at `root` (the folder holding `meta/`, `data/`, `videos/`): checks
    /// `meta/info.json`, lists the tasks and episodes, reads the frame table, and checks the
    /// totals info.json announces. Each step fails with the file and key at fault.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        let info = InfoJson::read(&info_path)?;
        let tasks = load_tasks(&root, info.v3)?;
        let raw = load_episodes(&root, &info)?;
        check_videos_exist(&raw, &info.cameras)?;
        let mut ds = Self::without_frames(root, info, tasks);
        ds.load_frames(raw)?;
        ds.stats = read_stats(&ds.root)?;
        ds.check_totals(&info_path)?;
        Ok(ds)
    }

    /// The dataset before [`Self::load_frames`]: metadata only, empty frame table.
    fn without_frames(root: PathBuf, info: InfoJson, tasks: Vec<String>) -> Self {
        let InfoJson {
            info,
            version,
            fps,
            cameras,
            depth_keys,
            state_dim,
            action_dim,
            ..
        } = info;
        LeRobotDataset {
            camera_keys: cameras.iter().map(|c| c.key.clone()).collect(),
            depth_keys,
            cache: Mutex::new(SegmentCache::new(4 * cameras.len().max(1))),
            cameras,
            root,
            version,
            stats: None,
            fps,
            tasks,
            episodes: Vec::new(),
            state_dim,
            action_dim,
            states: Vec::new(),
            actions: Vec::new(),
            timestamps: Vec::new(),
            task_index: Vec::new(),
            src_file: Vec::new(),
            src_row: Vec::new(),
            data_files: Vec::new(),
            info,
        }
    }

    /// info.json's `total_episodes` and `total_frames`, when given, must match what was read: a
    /// mismatch means files are missing or left over.
    fn check_totals(&self, info_path: &Path) -> Result<()> {
        let check_total = |key: &str, have: usize| -> Result<()> {
            match self.info[key].as_u64() {
                Some(n) if n as usize != have => Err(Error::format(
                    info_path,
                    format!("{key} is {n} but the dataset holds {have}"),
                )),
                _ => Ok(()),
            }
        };
        check_total("total_episodes", self.episodes.len())?;
        check_total("total_frames", self.timestamps.len())
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `"v3.0"` or `"v2.1"`.
    pub fn version(&self) -> &str {
        &self.version
    }

    pub fn fps(&self) -> f64 {
        self.fps
    }

    /// The raw `meta/info.json`.
    pub fn info(&self) -> &Value {
        &self.info
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn num_frames(&self) -> usize {
        self.timestamps.len()
    }

    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    /// Task strings by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// Features of dtype `video` or `image`, in info.json order, depth maps excluded (one
    /// channel or `video.is_depth_map`).
    pub fn camera_keys(&self) -> &[String] {
        &self.camera_keys
    }

    /// Size of `observation.state` (0 when the dataset has none).
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Size of `action` (0 when the dataset has none).
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// `meta/stats.json` when present.
    pub fn stats_json(&self) -> Option<&Value> {
        self.stats.as_ref()
    }

    /// The data parquet files, in reading order.
    pub fn data_files(&self) -> &[PathBuf] {
        &self.data_files
    }

    fn row(&self, episode: usize, t: usize) -> Result<usize> {
        let ep = self.episodes.get(episode).ok_or_else(|| {
            Error::Input(format!(
                "episode {episode} out of range ({} episodes in {})",
                self.episodes.len(),
                self.root.display()
            ))
        })?;
        if t >= ep.length {
            return Err(Error::Input(format!(
                "frame {t} out of range: episode {episode} (episode_index {}) has {} frames",
                ep.index, ep.length
            )));
        }
        Ok(ep.first_row + t)
    }

    /// The frame's `observation.state`.
    pub fn state(&self, episode: usize, t: usize) -> Result<&[f32]> {
        let r = self.row(episode, t)?;
        Ok(&self.states[r * self.state_dim..(r + 1) * self.state_dim])
    }

    /// The frame's `action`.
    pub fn action(&self, episode: usize, t: usize) -> Result<&[f32]> {
        let r = self.row(episode, t)?;
        Ok(&self.actions[r * self.action_dim..(r + 1) * self.action_dim])
    }

    /// The frame's `timestamp` (seconds from the episode start).
    pub fn timestamp(&self, episode: usize, t: usize) -> Result<f64> {
        Ok(self.timestamps[self.row(episode, t)?])
    }

    /// `horizon` actions from t; steps past the episode end repeat the last action and are marked
    /// pad (lerobot `action_is_pad`).
    pub fn action_chunk(
        &self,
        episode: usize,
        t: usize,
        horizon: usize,
    ) -> Result<(Vec<Vec<f32>>, Vec<bool>)> {
        let r = self.row(episode, t)?;
        let ep = &self.episodes[episode];
        let last = ep.first_row + ep.length - 1;
        let ad = self.action_dim;
        let mut actions = Vec::with_capacity(horizon);
        let mut pad = Vec::with_capacity(horizon);
        for k in 0..horizon {
            let i = r + k;
            let (i, p) = if i <= last { (i, false) } else { (last, true) };
            actions.push(self.actions[i * ad..(i + 1) * ad].to_vec());
            pad.push(p);
        }
        Ok((actions, pad))
    }

    /// The frame's task string (`task_index` → tasks).
    pub fn task(&self, episode: usize, t: usize) -> Result<&str> {
        Ok(&self.tasks[self.task_index[self.row(episode, t)?]])
    }

    /// The frame's `task_index`.
    pub fn task_index(&self, episode: usize, t: usize) -> Result<usize> {
        Ok(self.task_index[self.row(episode, t)?])
    }

    /// Every state row of the given episodes (positions), in episode order, without touching video.
    pub fn state_rows(&self, episodes: &[usize]) -> Vec<&[f32]> {
        self.rows(&self.states, self.state_dim, episodes)
    }

    /// Every action row of the given episodes (positions), in episode order.
    pub fn action_rows(&self, episodes: &[usize]) -> Vec<&[f32]> {
        self.rows(&self.actions, self.action_dim, episodes)
    }

    fn rows<'a>(&'a self, data: &'a [f32], dim: usize, episodes: &[usize]) -> Vec<&'a [f32]> {
        let mut out = Vec::new();
        for &e in episodes {
            if let Some(ep) = self.episodes.get(e) {
                for r in ep.first_row..ep.first_row + ep.length {
                    out.push(&data[r * dim..(r + 1) * dim]);
                }
            }
        }
        out
    }
}
