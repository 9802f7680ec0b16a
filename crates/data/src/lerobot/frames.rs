//! The frame table of a LeRobot dataset (codebase v3.0 and v2.1): every data parquet's
//! `episode_index`, `frame_index`, `timestamp`, `task_index`, `observation.state` and `action`,
//! read once at [`LeRobotDataset::open`], ordered by (episode, frame_index) and checked against
//! the episode metadata (each episode's frames are exactly `0..length`).
//!
//! The images are not read here (see `images.rs` and `depth.rs`); for parquet image columns the
//! table keeps each frame's source file and row so they can be read on demand.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use super::columns::{col, column, floats, ints, read_parquet, vectors};
use super::episodes::RawEpisode;
use super::{fmt_err, CameraKind, EpisodeMeta, LeRobotDataset, ACTION, STATE};
use crate::Result;

impl LeRobotDataset {
    /// Reads every data file's frame columns, orders the frames by (episode, frame_index) and
    /// attaches them to the episodes.
    pub(super) fn load_frames(&mut self, raw: Vec<RawEpisode>) -> Result<()> {
        let mut files: Vec<PathBuf> = Vec::new();
        let mut file_id: HashMap<PathBuf, u32> = HashMap::new();
        for ep in &raw {
            if !file_id.contains_key(&ep.data_file) {
                if !ep.data_file.is_file() {
                    return Err(fmt_err(
                        &ep.data_file,
                        format!("missing data file (episode {})", ep.index),
                    ));
                }
                file_id.insert(ep.data_file.clone(), files.len() as u32);
                files.push(ep.data_file.clone());
            }
        }
        let want_state = self.state_dim > 0;
        let want_action = self.action_dim > 0;
        let mut cols = vec!["episode_index", "frame_index", "timestamp", "task_index"];
        if want_state {
            cols.push(STATE);
        }
        if want_action {
            cols.push(ACTION);
        }
        // Per frame as read: (episode_index, frame_index), timestamp, task, state, action, file, row.
        let mut key: Vec<(i64, i64)> = Vec::new();
        let (mut ts, mut task, mut st, mut ac) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut sfile, mut srow) = (Vec::new(), Vec::new());
        for (fi, path) in files.iter().enumerate() {
            let batches = read_parquet(path, Some(&cols), None)?;
            let mut row0 = 0usize;
            for b in &batches {
                let epi = ints(
                    column(b, path, "episode_index")?,
                    &col(path, "episode_index", row0),
                )?;
                let fri = ints(
                    column(b, path, "frame_index")?,
                    &col(path, "frame_index", row0),
                )?;
                ts.extend(floats(
                    column(b, path, "timestamp")?,
                    &col(path, "timestamp", row0),
                )?);
                task.extend(ints(
                    column(b, path, "task_index")?,
                    &col(path, "task_index", row0),
                )?);
                if want_state {
                    st.extend(vectors(
                        column(b, path, STATE)?,
                        self.state_dim,
                        &col(path, STATE, row0),
                    )?);
                }
                if want_action {
                    ac.extend(vectors(
                        column(b, path, ACTION)?,
                        self.action_dim,
                        &col(path, ACTION, row0),
                    )?);
                }
                key.extend(epi.into_iter().zip(fri));
                sfile.extend(std::iter::repeat_n(fi as u32, b.num_rows()));
                srow.extend((row0..row0 + b.num_rows()).map(|r| r as u32));
                row0 += b.num_rows();
            }
        }
        let mut perm: Vec<usize> = (0..key.len()).collect();
        perm.sort_by_key(|&i| key[i]);
        for w in perm.windows(2) {
            if key[w[0]] == key[w[1]] {
                let (e, f) = key[w[0]];
                return Err(fmt_err(
                    &files[sfile[w[1]] as usize],
                    format!("episode {e} has frame_index {f} twice"),
                ));
            }
        }
        let n = perm.len();
        let (sd, ad) = (self.state_dim, self.action_dim);
        self.states = Vec::with_capacity(n * sd);
        self.actions = Vec::with_capacity(n * ad);
        self.timestamps = Vec::with_capacity(n);
        self.task_index = Vec::with_capacity(n);
        for &i in &perm {
            if want_state {
                self.states.extend_from_slice(&st[i * sd..(i + 1) * sd]);
            }
            if want_action {
                self.actions.extend_from_slice(&ac[i * ad..(i + 1) * ad]);
            }
            self.timestamps.push(ts[i]);
            let t = task[i];
            if t < 0 || t as usize >= self.tasks.len() {
                return Err(fmt_err(
                    &files[sfile[i] as usize],
                    format!(
                        "column \"task_index\", row {}: task_index {t} but there are {} tasks",
                        srow[i],
                        self.tasks.len()
                    ),
                ));
            }
            self.task_index.push(t as usize);
        }
        // Row locations, for parquet image columns (cameras and depth maps).
        if self.cameras.iter().any(|c| c.kind == CameraKind::Image) || !self.depth_keys.is_empty() {
            self.src_file = perm.iter().map(|&i| sfile[i]).collect();
            self.src_row = perm.iter().map(|&i| srow[i]).collect();
        }
        // Episode start positions in the sorted frames.
        let mut starts: BTreeMap<i64, (usize, usize)> = BTreeMap::new();
        for (pos, &i) in perm.iter().enumerate() {
            let e = starts.entry(key[i].0).or_insert((pos, 0));
            e.1 += 1;
        }
        let mut from_index = 0usize;
        let mut episodes = Vec::with_capacity(raw.len());
        for ep in raw {
            let Some(&(first, count)) = starts.get(&(ep.index as i64)) else {
                return Err(fmt_err(
                    &ep.data_file,
                    format!(
                        "no frames of episode {} (its metadata says length {})",
                        ep.index, ep.length
                    ),
                ));
            };
            starts.remove(&(ep.index as i64));
            if count != ep.length {
                return Err(fmt_err(
                    &ep.data_file,
                    format!(
                        "episode {} has {count} frames but its metadata says length {}",
                        ep.index, ep.length
                    ),
                ));
            }
            for t in 0..count {
                let (_, f) = key[perm[first + t]];
                if f != t as i64 {
                    return Err(fmt_err(
                        &ep.data_file,
                        format!("episode {}: frame_index {f} where {t} was expected (frames must be 0..length)", ep.index),
                    ));
                }
            }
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
            return Err(fmt_err(
                &files[sfile[perm[first]] as usize],
                format!("frames of episode {e}, which the episode metadata does not list"),
            ));
        }
        self.episodes = episodes;
        self.data_files = files;
        Ok(())
    }
}
