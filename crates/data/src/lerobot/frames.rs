//! The frame table of a LeRobot dataset (codebase v3.0 and v2.1): every data parquet's
//! `episode_index`, `frame_index`, `timestamp`, `task_index`, `observation.state` and `action`,
//! read once at [`LeRobotDataset::open`], ordered by (episode, frame_index) and checked against
//! the episode metadata (each episode's frames are exactly `0..length`).
//!
//! The images are not read here (see `images.rs` and `depth.rs`); for parquet image columns the
//! table keeps each frame's source file and row so they can be read on demand.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;

use super::columns::{col, column, floats, ints, read_parquet, vectors};
use super::episodes::RawEpisode;
use super::meta::{CameraKind, ACTION, STATE};
use super::{EpisodeMeta, LeRobotDataset};
use crate::{Error, Result};

/// The frame columns of every data file, concatenated in reading order (file by file, row by
/// row), before they are sorted.
#[derive(Default)]
struct FramesAsRead {
    /// (episode_index, frame_index) of each frame.
    key: Vec<(i64, i64)>,
    timestamp: Vec<f64>,
    task: Vec<i64>,
    /// `len × state_dim` (empty without a state feature), likewise `action`.
    state: Vec<f32>,
    action: Vec<f32>,
    /// Position in the data file list, and row in that file.
    file: Vec<u32>,
    row: Vec<u32>,
}

impl LeRobotDataset {
    /// Reads every data file's frame columns, orders the frames by (episode, frame_index) and
    /// attaches them to the episodes.
    pub(super) fn load_frames(&mut self, raw: Vec<RawEpisode>) -> Result<()> {
        let files = data_files(&raw)?;
        let read = self.read_frame_columns(&files)?;
        let perm = sorted_frames(&read, &files)?;
        self.store_frames(&read, &perm, &files)?;
        self.episodes = self.attach_episodes(raw, &read, &perm, &files)?;
        self.data_files = files;
        Ok(())
    }

    /// Every frame column of every data file, in reading order (see [`FramesAsRead`]);
    /// `observation.state` and `action` only when info.json declares them.
    fn read_frame_columns(&self, files: &[PathBuf]) -> Result<FramesAsRead> {
        let mut cols = vec!["episode_index", "frame_index", "timestamp", "task_index"];
        if self.state_dim > 0 {
            cols.push(STATE);
        }
        if self.action_dim > 0 {
            cols.push(ACTION);
        }
        let mut read = FramesAsRead::default();
        for (fi, path) in files.iter().enumerate() {
            let mut row0 = 0usize;
            for b in &read_parquet(path, Some(&cols), None)? {
                self.read_batch(b, path, row0, &mut read)?;
                read.file
                    .extend(std::iter::repeat_n(fi as u32, b.num_rows()));
                read.row
                    .extend((row0..row0 + b.num_rows()).map(|r| r as u32));
                row0 += b.num_rows();
            }
        }
        Ok(read)
    }

    /// Appends one record batch's frame columns to `read` (rows from `row0` of `path`).
    fn read_batch(
        &self,
        b: &RecordBatch,
        path: &Path,
        row0: usize,
        read: &mut FramesAsRead,
    ) -> Result<()> {
        let epi = ints(
            column(b, path, "episode_index")?,
            &col(path, "episode_index", row0),
        )?;
        let fri = ints(
            column(b, path, "frame_index")?,
            &col(path, "frame_index", row0),
        )?;
        read.timestamp.extend(floats(
            column(b, path, "timestamp")?,
            &col(path, "timestamp", row0),
        )?);
        read.task.extend(ints(
            column(b, path, "task_index")?,
            &col(path, "task_index", row0),
        )?);
        if self.state_dim > 0 {
            read.state.extend(vectors(
                column(b, path, STATE)?,
                self.state_dim,
                &col(path, STATE, row0),
            )?);
        }
        if self.action_dim > 0 {
            read.action.extend(vectors(
                column(b, path, ACTION)?,
                self.action_dim,
                &col(path, ACTION, row0),
            )?);
        }
        read.key.extend(epi.into_iter().zip(fri));
        Ok(())
    }

    /// Fills the frame table in sorted order (`perm`): states, actions, timestamps and task
    /// indices (each checked to name a task), and, when a parquet image column needs them, the
    /// frames' source file and row.
    fn store_frames(
        &mut self,
        read: &FramesAsRead,
        perm: &[usize],
        files: &[PathBuf],
    ) -> Result<()> {
        let n = perm.len();
        let (sd, ad) = (self.state_dim, self.action_dim);
        self.states = Vec::with_capacity(n * sd);
        self.actions = Vec::with_capacity(n * ad);
        self.timestamps = Vec::with_capacity(n);
        self.task_index = Vec::with_capacity(n);
        for &i in perm {
            if sd > 0 {
                self.states
                    .extend_from_slice(&read.state[i * sd..(i + 1) * sd]);
            }
            if ad > 0 {
                self.actions
                    .extend_from_slice(&read.action[i * ad..(i + 1) * ad]);
            }
            self.timestamps.push(read.timestamp[i]);
            let t = read.task[i];
            if t < 0 || t as usize >= self.tasks.len() {
                return Err(Error::format(
                    &files[read.file[i] as usize],
                    format!(
                        "column \"task_index\", row {}: task_index {t} but there are {} tasks",
                        read.row[i],
                        self.tasks.len()
                    ),
                ));
            }
            self.task_index.push(t as usize);
        }
        // Row locations, for parquet image columns (cameras and depth maps).
        if self.cameras.iter().any(|c| c.kind == CameraKind::Image) || !self.depth_keys.is_empty() {
            self.src_file = perm.iter().map(|&i| read.file[i]).collect();
            self.src_row = perm.iter().map(|&i| read.row[i]).collect();
        }
        Ok(())
    }

    /// The episodes with their place in the sorted frames: each must have exactly `length`
    /// frames numbered `0..length`, and no frame may belong to an episode the metadata does not
    /// list. v2.1 episodes get `dataset_from_index` from the frames before them.
    fn attach_episodes(
        &self,
        raw: Vec<RawEpisode>,
        read: &FramesAsRead,
        perm: &[usize],
        files: &[PathBuf],
    ) -> Result<Vec<EpisodeMeta>> {
        // Episode start positions in the sorted frames, and frame counts.
        let mut starts: BTreeMap<i64, (usize, usize)> = BTreeMap::new();
        for (pos, &i) in perm.iter().enumerate() {
            let e = starts.entry(read.key[i].0).or_insert((pos, 0));
            e.1 += 1;
        }
        let mut from_index = 0usize;
        let mut episodes = Vec::with_capacity(raw.len());
        for ep in raw {
            let Some(&(first, count)) = starts.get(&(ep.index as i64)) else {
                return Err(Error::format(
                    &ep.data_file,
                    format!(
                        "no frames of episode {} (its metadata says length {})",
                        ep.index, ep.length
                    ),
                ));
            };
            starts.remove(&(ep.index as i64));
            check_episode_frames(&ep, read, &perm[first..first + count])?;
            episodes.push(EpisodeMeta {
                index: ep.index,
                length: ep.length,
                tasks: ep.tasks,
                task_index: self.task_index[first],
                dataset_from_index: ep.dataset_from_index.unwrap_or(from_index),
                videos: ep.videos,
                first_row: first,
            });
            from_index += count;
        }
        if let Some((&e, &(first, _))) = starts.iter().next() {
            return Err(Error::format(
                &files[read.file[perm[first]] as usize],
                format!("frames of episode {e}, which the episode metadata does not list"),
            ));
        }
        Ok(episodes)
    }
}

/// The distinct data files the episodes name, in first-named order; each must exist.
fn data_files(raw: &[RawEpisode]) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = Vec::new();
    let mut seen: HashSet<&Path> = HashSet::new();
    for ep in raw {
        if !seen.contains(ep.data_file.as_path()) {
            if !ep.data_file.is_file() {
                return Err(Error::format(
                    &ep.data_file,
                    format!("missing data file (episode {})", ep.index),
                ));
            }
            seen.insert(&ep.data_file);
            files.push(ep.data_file.clone());
        }
    }
    Ok(files)
}

/// The frames in (episode_index, frame_index) order, as positions in `read`; a pair read twice
/// is an error (it names the file of the second).
fn sorted_frames(read: &FramesAsRead, files: &[PathBuf]) -> Result<Vec<usize>> {
    let key = &read.key;
    let mut perm: Vec<usize> = (0..key.len()).collect();
    perm.sort_by_key(|&i| key[i]);
    for w in perm.windows(2) {
        if key[w[0]] == key[w[1]] {
            let (e, f) = key[w[0]];
            return Err(Error::format(
                &files[read.file[w[1]] as usize],
                format!("episode {e} has frame_index {f} twice"),
            ));
        }
    }
    Ok(perm)
}

/// An episode's sorted frames (`frames`, positions in `read`) are as many as its metadata's
/// `length` and numbered `0..length`.
fn check_episode_frames(ep: &RawEpisode, read: &FramesAsRead, frames: &[usize]) -> Result<()> {
    let count = frames.len();
    if count != ep.length {
        return Err(Error::format(
            &ep.data_file,
            format!(
                "episode {} has {count} frames but its metadata says length {}",
                ep.index, ep.length
            ),
        ));
    }
    for (t, &i) in frames.iter().enumerate() {
        let (_, f) = read.key[i];
        if f != t as i64 {
            return Err(Error::format(
                &ep.data_file,
                format!(
                    "episode {}: frame_index {f} where {t} was expected (frames must be 0..length)",
                    ep.index
                ),
            ));
        }
    }
    Ok(())
}
