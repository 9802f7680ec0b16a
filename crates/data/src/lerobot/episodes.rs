//! The task and episode lists of a LeRobot dataset, before any frame is read.
//!
//! - codebase v3.0: `meta/tasks.parquet` (or `meta/tasks.jsonl`) and `meta/episodes/chunk-*/
//!   file-*.parquet`, one row per episode naming its data file (`data/chunk_index`,
//!   `data/file_index`), its `dataset_from_index` and, per video camera, the mp4 and the
//!   `from_timestamp` / `to_timestamp` of its segment.
//! - codebase v2.1: `meta/tasks.jsonl` and `meta/episodes.jsonl`; each episode has its own
//!   parquet and its own mp4 per camera, found through the path templates and `chunks_size`.

use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use serde_json::Value;

use super::columns::{col, column, floats, ints, is_string, read_parquet, string_lists, strings};
use super::meta::{
    format_template, read_jsonl, v21_template_values, Camera, CameraKind, InfoJson, TemplateValue,
};
use super::VideoSegment;
use crate::{Error, Result};

/// Episode rows before the frames are attached.
pub(super) struct RawEpisode {
    pub(super) index: usize,
    pub(super) length: usize,
    pub(super) tasks: Vec<String>,
    pub(super) dataset_from_index: Option<usize>,
    pub(super) data_file: PathBuf,
    pub(super) videos: Vec<Option<VideoSegment>>,
}

/// The task strings by `task_index`: v3.0 `meta/tasks.parquet` (or `meta/tasks.jsonl`), v2.1
/// `meta/tasks.jsonl`.
pub(super) fn load_tasks(root: &Path, v3: bool) -> Result<Vec<String>> {
    if v3 {
        load_tasks_v3(root)
    } else {
        load_tasks_jsonl(&root.join("meta/tasks.jsonl"))
    }
}

/// The episodes the metadata lists, sorted by `episode_index` (each once), with their data file
/// and video segments; no frame is read yet.
pub(super) fn load_episodes(root: &Path, info: &InfoJson) -> Result<Vec<RawEpisode>> {
    let video_tpl = info.video_tpl.as_deref();
    if info.v3 {
        load_episodes_v3(root, &info.data_tpl, video_tpl, &info.cameras)
    } else {
        load_episodes_v21(
            root,
            &info.data_tpl,
            video_tpl,
            &info.cameras,
            info.chunks_size,
            info.fps,
        )
    }
}

/// Every video segment's mp4 exists: a missing camera file fails at open, not mid-training.
pub(super) fn check_videos_exist(raw: &[RawEpisode], cameras: &[Camera]) -> Result<()> {
    for ep in raw {
        for (ci, seg) in ep.videos.iter().enumerate() {
            if let Some(seg) = seg.as_ref().filter(|s| !s.path.is_file()) {
                return Err(Error::Video(format!(
                    "{}: missing mp4 (episode {} of camera {:?})",
                    seg.path.display(),
                    ep.index,
                    cameras[ci].key
                )));
            }
        }
    }
    Ok(())
}

fn tasks_from_pairs(path: &Path, pairs: Vec<(i64, String)>) -> Result<Vec<String>> {
    let n = pairs.len();
    let mut tasks: Vec<Option<String>> = vec![None; n];
    for (i, s) in pairs {
        if i < 0 || i as usize >= n {
            return Err(Error::format(
                path,
                format!("task_index {i} for {s:?} is out of 0..{n} (indices must be 0..number of tasks)"),
            ));
        }
        if tasks[i as usize].is_some() {
            return Err(Error::format(path, format!("task_index {i} appears twice")));
        }
        tasks[i as usize] = Some(s);
    }
    Ok(tasks
        .into_iter()
        .map(|t| t.expect("n distinct indices in 0..n"))
        .collect())
}

fn load_tasks_jsonl(path: &Path) -> Result<Vec<String>> {
    let mut pairs = Vec::new();
    for (line, v) in read_jsonl(path)?.into_iter().enumerate() {
        let i = v["task_index"].as_i64().ok_or_else(|| {
            Error::format(path, format!("line {}: no integer task_index", line + 1))
        })?;
        let s = v["task"]
            .as_str()
            .ok_or_else(|| Error::format(path, format!("line {}: no task string", line + 1)))?;
        pairs.push((i, s.to_string()));
    }
    tasks_from_pairs(path, pairs)
}

fn load_tasks_v3(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    if !path.is_file() {
        let jsonl = root.join("meta/tasks.jsonl");
        if jsonl.is_file() {
            return load_tasks_jsonl(&jsonl);
        }
        return Err(Error::format(
            &path,
            "missing (and no meta/tasks.jsonl either)",
        ));
    }
    let mut pairs = Vec::new();
    let mut row0 = 0;
    for b in read_parquet(&path, None, None)? {
        let schema = b.schema();
        let name = ["task", "__index_level_0__"]
            .into_iter()
            .find(|n| schema.field_with_name(n).is_ok())
            .map(str::to_string)
            .or_else(|| {
                let others: Vec<_> = schema
                    .fields()
                    .iter()
                    .filter(|f| f.name() != "task_index" && is_string(f.data_type()))
                    .collect();
                (others.len() == 1).then(|| others[0].name().clone())
            })
            .ok_or_else(|| {
                Error::format(
                    &path,
                    "no task string column (\"task\" or \"__index_level_0__\")",
                )
            })?;
        let idx = ints(
            column(&b, &path, "task_index")?,
            &col(&path, "task_index", row0),
        )?;
        let s = strings(column(&b, &path, &name)?, &col(&path, &name, row0))?;
        pairs.extend(idx.into_iter().zip(s));
        row0 += b.num_rows();
    }
    tasks_from_pairs(&path, pairs)
}

fn episode_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for chunk in chunks {
        let chunk = chunk.map_err(|e| Error::io(dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| Error::io(&chunk, e))? {
            let f = f.map_err(|e| Error::io(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                files.push(f);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::format(
            dir,
            "no episode parquet files (expected chunk-*/file-*.parquet)",
        ));
    }
    Ok(files)
}

/// v3.0: one row per episode in `meta/episodes/chunk-*/file-*.parquet`, sorted by
/// `episode_index`.
fn load_episodes_v3(
    root: &Path,
    data_tpl: &str,
    video_tpl: Option<&str>,
    cameras: &[Camera],
) -> Result<Vec<RawEpisode>> {
    let cols = episode_columns_v3(cameras);
    let cols: Vec<&str> = cols.iter().map(String::as_str).collect();
    let mut out = Vec::new();
    for path in episode_files(&root.join("meta/episodes"))? {
        let mut row0 = 0;
        for b in read_parquet(&path, Some(&cols), None)? {
            let batch = EpisodeBatch {
                batch: &b,
                path: &path,
                row0,
            };
            out.extend(batch.episodes(root, data_tpl, video_tpl, cameras)?);
            row0 += b.num_rows();
        }
    }
    out.sort_by_key(|e| e.index);
    check_unique(&root.join("meta/episodes"), &out)?;
    Ok(out)
}

/// The columns of a v3.0 episodes file the reader uses (the file has more: per-episode stats).
fn episode_columns_v3(cameras: &[Camera]) -> Vec<String> {
    let mut cols: Vec<String> = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    .map(String::from)
    .to_vec();
    for c in cameras.iter().filter(|c| c.kind == CameraKind::Video) {
        for f in [
            "chunk_index",
            "file_index",
            "from_timestamp",
            "to_timestamp",
        ] {
            cols.push(format!("videos/{}/{f}", c.key));
        }
    }
    cols
}

/// One record batch of a v3.0 episodes file, with what its column errors name.
struct EpisodeBatch<'a> {
    batch: &'a RecordBatch,
    path: &'a Path,
    /// Row of the file where the batch starts.
    row0: usize,
}

impl EpisodeBatch<'_> {
    fn ints(&self, name: &str) -> Result<Vec<i64>> {
        ints(
            column(self.batch, self.path, name)?,
            &col(self.path, name, self.row0),
        )
    }

    fn floats(&self, name: &str) -> Result<Vec<f64>> {
        floats(
            column(self.batch, self.path, name)?,
            &col(self.path, name, self.row0),
        )
    }

    /// The batch's episodes, in row order: their data file (from `data_tpl`), tasks and video
    /// segments; negative indices or lengths are refused.
    fn episodes(
        &self,
        root: &Path,
        data_tpl: &str,
        video_tpl: Option<&str>,
        cameras: &[Camera],
    ) -> Result<Vec<RawEpisode>> {
        let index = self.ints("episode_index")?;
        let length = self.ints("length")?;
        let chunk = self.ints("data/chunk_index")?;
        let file = self.ints("data/file_index")?;
        let from = self.ints("dataset_from_index")?;
        let tasks = string_lists(
            column(self.batch, self.path, "tasks")?,
            &col(self.path, "tasks", self.row0),
        )?;
        let videos = self.video_segments(root, video_tpl, cameras, &index)?;
        tasks
            .into_iter()
            .zip(videos)
            .enumerate()
            .map(|(r, (tasks, videos))| {
                if index[r] < 0 || length[r] < 0 || from[r] < 0 {
                    return Err(col(self.path, "episode_index", self.row0)
                        .row_err(r, "negative index or length"));
                }
                let rel = format_template(
                    data_tpl,
                    &[
                        ("chunk_index", TemplateValue::Int(chunk[r])),
                        ("file_index", TemplateValue::Int(file[r])),
                        ("episode_index", TemplateValue::Int(index[r])),
                    ],
                )?;
                Ok(RawEpisode {
                    index: index[r] as usize,
                    length: length[r] as usize,
                    tasks,
                    dataset_from_index: Some(from[r] as usize),
                    data_file: root.join(rel),
                    videos,
                })
            })
            .collect()
    }

    /// Per row, per camera (in `cameras` order): the mp4 the `videos/{key}/chunk_index` and
    /// `file_index` columns name through `video_tpl`, and the segment's timestamps in it; `None`
    /// for cameras stored in parquet.
    fn video_segments(
        &self,
        root: &Path,
        video_tpl: Option<&str>,
        cameras: &[Camera],
        index: &[i64],
    ) -> Result<Vec<Vec<Option<VideoSegment>>>> {
        let mut videos: Vec<Vec<Option<VideoSegment>>> = vec![Vec::new(); self.batch.num_rows()];
        for cam in cameras {
            if cam.kind == CameraKind::Image {
                videos.iter_mut().for_each(|v| v.push(None));
                continue;
            }
            let k = &cam.key;
            let vc = self.ints(&format!("videos/{k}/chunk_index"))?;
            let vf = self.ints(&format!("videos/{k}/file_index"))?;
            let ft = self.floats(&format!("videos/{k}/from_timestamp"))?;
            let tt = self.floats(&format!("videos/{k}/to_timestamp"))?;
            let tpl = video_tpl.expect("checked by the caller");
            for (r, v) in videos.iter_mut().enumerate() {
                let rel = format_template(
                    tpl,
                    &[
                        ("video_key", TemplateValue::Str(k)),
                        ("chunk_index", TemplateValue::Int(vc[r])),
                        ("file_index", TemplateValue::Int(vf[r])),
                        ("episode_index", TemplateValue::Int(index[r])),
                    ],
                )?;
                v.push(Some(VideoSegment {
                    path: root.join(rel),
                    from_timestamp: ft[r],
                    to_timestamp: tt[r],
                }));
            }
        }
        Ok(videos)
    }
}

fn check_unique(path: &Path, eps: &[RawEpisode]) -> Result<()> {
    for w in eps.windows(2) {
        if w[0].index == w[1].index {
            return Err(Error::format(
                path,
                format!("episode_index {} listed twice", w[0].index),
            ));
        }
    }
    Ok(())
}

/// v2.1: one line per episode in `meta/episodes.jsonl`, sorted by `episode_index`; the data
/// file and mp4s follow from the templates, each mp4 holding just that episode.
fn load_episodes_v21(
    root: &Path,
    data_tpl: &str,
    video_tpl: Option<&str>,
    cameras: &[Camera],
    chunks_size: i64,
    fps: f64,
) -> Result<Vec<RawEpisode>> {
    let path = root.join("meta/episodes.jsonl");
    let mut out = Vec::new();
    for (line, v) in read_jsonl(&path)?.into_iter().enumerate() {
        let field = |k: &str| {
            v[k].as_u64()
                .ok_or_else(|| Error::format(&path, format!("line {}: no integer {k}", line + 1)))
        };
        let index = field("episode_index")? as i64;
        let length = field("length")? as usize;
        let tasks = match &v["tasks"] {
            Value::Array(a) => a
                .iter()
                .filter_map(|t| t.as_str().map(str::to_string))
                .collect(),
            Value::String(s) => vec![s.clone()],
            _ => Vec::new(),
        };
        let chunk = index / chunks_size;
        let data_file = root.join(format_template(
            data_tpl,
            &v21_template_values(chunk, index, ""),
        )?);
        let mut videos = Vec::new();
        for cam in cameras {
            videos.push(match (cam.kind, video_tpl) {
                (CameraKind::Video, Some(tpl)) => Some(VideoSegment {
                    path: root.join(format_template(
                        tpl,
                        &v21_template_values(chunk, index, &cam.key),
                    )?),
                    from_timestamp: 0.0,
                    to_timestamp: length as f64 / fps,
                }),
                _ => None,
            });
        }
        out.push(RawEpisode {
            index: index as usize,
            length,
            tasks,
            dataset_from_index: None,
            data_file,
            videos,
        });
    }
    out.sort_by_key(|e| e.index);
    check_unique(&path, &out)?;
    Ok(out)
}
