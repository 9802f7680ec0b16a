//! `strata dataset validate`: checks a LeRobot dataset (v3.0 or v2.1) file by file and reports
//! every problem it finds, each naming the file and the row or frame.
//!
//! [`LeRobotDataset::open`](crate::LeRobotDataset::open) stops at the first inconsistency; this
//! reads the same files leniently so that one run lists them all:
//! - `meta/info.json` (version, fps, features, path templates, totals), `meta/stats.json`,
//!   the tasks file and the episode metadata are readable;
//! - every data parquet is readable, holds each of its episodes' rows, with `frame_index`
//!   `0..length`, `index` = `dataset_from_index + frame_index` (v3.0; v2.1: the frames before the
//!   episode), finite state / action values of the declared size, and `task_index` in range;
//! - timestamps within an episode increase by `1/fps` (± a tolerance; lerobot's
//!   `check_timestamps_sync` uses 1e-4 s);
//! - every mp4 exists, probes, and has a decodable frame at each of its episodes' timestamps
//!   (`from_timestamp + timestamp`, within half a frame, as the reader looks them up), and every
//!   image in parquet decodes.
//!
//! Repeated problems of one kind within an episode (or a file's image column) are reported once,
//! at the first row, with a count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use serde::Serialize;
use serde_json::Value;

use crate::lerobot::{
    col, floats, format_template, ints, is_string, read_parquet, strings, v21_template_values,
    vectors, TemplateValue,
};
use crate::video::{self, Image};
use crate::Error;

/// One thing wrong with the dataset.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    pub file: PathBuf,
    /// Where in the file: `row 12 (episode 3, frame 4)`, `line 7`, `frames 10..=14 (...)`.
    pub at: Option<String>,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.at {
            Some(at) => write!(f, "{}: {at}: {}", self.file.display(), self.message),
            None => write!(f, "{}: {}", self.file.display(), self.message),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidateOptions {
    /// Decode every video frame and parquet image (else videos are only probed).
    pub decode: bool,
    /// Allowed deviation of a timestamp step from `1/fps`, in seconds.
    pub timestamp_tolerance_s: f64,
}

impl Default for ValidateOptions {
    fn default() -> Self {
        ValidateOptions {
            decode: true,
            timestamp_tolerance_s: 1e-4,
        }
    }
}

/// What was looked at.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Checked {
    pub files: usize,
    pub episodes: usize,
    pub frames: usize,
    pub video_frames_decoded: usize,
    pub images_decoded: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValidationReport {
    pub root: PathBuf,
    pub codebase_version: Option<String>,
    pub checked: Checked,
    pub problems: Vec<Problem>,
}

impl ValidationReport {
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Validates the dataset at `root`. `progress(stage, done, total)` reports long stages (data
/// files, video episodes, image columns).
pub fn validate_dataset(
    root: impl AsRef<Path>,
    options: &ValidateOptions,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> ValidationReport {
    let mut v = Validator {
        root: root.as_ref().to_path_buf(),
        options: *options,
        problems: Vec::new(),
        checked: Checked::default(),
    };
    let layout = v.read_info();
    if let Some(layout) = &layout {
        v.check_stats_json();
        let tasks = v.read_tasks(layout);
        let mut episodes = v.read_episodes(layout);
        v.check_episode_ranges(layout, &mut episodes);
        v.check_data_files(layout, &mut episodes, tasks, progress);
        v.check_videos(layout, &episodes, progress);
        if options.decode {
            v.check_parquet_images(layout, &episodes, progress);
        }
    }
    ValidationReport {
        root: v.root,
        codebase_version: layout.map(|l| l.version),
        checked: v.checked,
        problems: v.problems,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    Video,
    Image,
}

struct CameraSpec {
    key: String,
    storage: Storage,
    /// `[height, width]` from the feature's shape.
    size: Option<[usize; 2]>,
}

/// What meta/info.json says.
struct Layout {
    version: String,
    v3: bool,
    fps: f64,
    info_path: PathBuf,
    data_tpl: String,
    video_tpl: Option<String>,
    chunks_size: i64,
    cameras: Vec<CameraSpec>,
    state_dim: usize,
    action_dim: usize,
    total_episodes: Option<u64>,
    total_frames: Option<u64>,
    total_tasks: Option<u64>,
}

impl Layout {
    fn tolerance(&self) -> f64 {
        0.5 / self.fps
    }
}

#[derive(Clone)]
struct Segment {
    path: PathBuf,
    from_timestamp: f64,
    to_timestamp: f64,
}

struct Episode {
    index: i64,
    length: usize,
    /// v3.0 `dataset_from_index` / `dataset_to_index`; v2.1: frames before the episode.
    from: Option<i64>,
    to: Option<i64>,
    data_file: PathBuf,
    meta_file: PathBuf,
    /// `row R` of the episodes parquet or `line L` of episodes.jsonl.
    meta_at: String,
    /// Per camera: the mp4 segment (`None`: parquet images, or not described).
    videos: Vec<Option<Segment>>,
    /// Per frame, when the data rows are complete and ordered.
    timestamps: Option<Vec<f64>>,
}

struct Validator {
    root: PathBuf,
    options: ValidateOptions,
    problems: Vec<Problem>,
    checked: Checked,
}

/// The message of a crate error without its kind.
fn inner(e: &Error) -> String {
    match e {
        Error::Format(s) | Error::Video(s) | Error::Input(s) => s.clone(),
        Error::Io { path, source } => format!("{}: {source}", path.display()),
    }
}

/// The message of a crate error without the leading file name (the problem names the file).
fn describe(e: &Error, path: &Path) -> String {
    let text = inner(e);
    let prefix = format!("{}: ", path.display());
    text.strip_prefix(&prefix).unwrap_or(&text).to_string()
}

fn column<'b>(b: &'b RecordBatch, name: &str) -> Option<&'b dyn Array> {
    b.column_by_name(name).map(|a| a.as_ref())
}

/// `0, 1, 2, 5` → `"0..=2, 5"` (at most 8 runs, then the count).
fn ranges(values: &[usize]) -> String {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &v in values {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == v => *end = v,
            _ => runs.push((v, v)),
        }
    }
    let mut parts: Vec<String> = runs
        .iter()
        .take(8)
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}..={b}")
            }
        })
        .collect();
    if runs.len() > 8 {
        parts.push(format!("... ({} in all)", values.len()));
    }
    parts.join(", ")
}

fn and_more(n: usize, what: &str) -> String {
    if n > 1 {
        format!(" (and {} more {what})", n - 1)
    } else {
        String::new()
    }
}

/// The first occurrence of a repeated problem and how many there were.
#[derive(Default)]
struct Fold {
    first: Option<(String, String)>,
    count: usize,
}

impl Fold {
    fn add(&mut self, at: impl FnOnce() -> String, message: impl FnOnce() -> String) {
        if self.first.is_none() {
            self.first = Some((at(), message()));
        }
        self.count += 1;
    }
}

/// One data row's bookkeeping columns.
struct Row {
    row: usize,
    episode: i64,
    frame: i64,
    index: Option<i64>,
    timestamp: f64,
    task: Option<i64>,
}

impl Validator {
    fn problem(&mut self, file: &Path, at: Option<String>, message: impl Into<String>) {
        self.problems.push(Problem {
            file: file.to_path_buf(),
            at,
            message: message.into(),
        });
    }

    fn fold(&mut self, file: &Path, fold: Fold, what: &str) {
        if let Some((at, message)) = fold.first {
            let message = format!("{message}{}", and_more(fold.count, what));
            self.problem(file, Some(at), message);
        }
    }

    fn read_json(&mut self, path: &Path) -> Option<Value> {
        self.checked.files += 1;
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                self.problem(path, None, format!("cannot read: {e}"));
                return None;
            }
        };
        match serde_json::from_str(&text) {
            Ok(v) => Some(v),
            Err(e) => {
                self.problem(path, None, format!("invalid JSON: {e}"));
                None
            }
        }
    }

    fn read_parquet(&mut self, path: &Path, columns: Option<&[&str]>) -> Option<Vec<RecordBatch>> {
        self.checked.files += 1;
        match read_parquet(path, columns, None) {
            Ok(b) => Some(b),
            Err(e) => {
                let message = describe(&e, path);
                self.problem(path, None, message);
                None
            }
        }
    }

    // -----------------------------------------------------------------------------------------
    // meta/info.json, meta/stats.json, tasks

    fn read_info(&mut self) -> Option<Layout> {
        let info_path = self.root.join("meta/info.json");
        if !info_path.is_file() {
            self.problem(
                &info_path,
                None,
                "missing: not a LeRobot dataset root (expected meta/info.json)",
            );
            return None;
        }
        let info = self.read_json(&info_path)?;
        let fatal = |v: &mut Self, message: String| {
            v.problem(&info_path, None, message);
            None
        };
        let Some(version) = info["codebase_version"].as_str().map(str::to_string) else {
            return fatal(self, "no codebase_version string".into());
        };
        let v3 = match version.as_str() {
            "v3.0" => true,
            "v2.1" => false,
            v => {
                return fatal(
                    self,
                    format!("codebase_version {v:?} is not supported (v3.0 and v2.1 are)"),
                )
            }
        };
        let Some(fps) = info["fps"].as_f64().filter(|f| *f > 0.0 && f.is_finite()) else {
            return fatal(
                self,
                format!("fps is missing or not positive: {}", info["fps"]),
            );
        };
        let Some(features) = info["features"].as_object() else {
            return fatal(self, "no features object".into());
        };
        let Some(data_tpl) = info["data_path"].as_str().map(str::to_string) else {
            return fatal(self, "no data_path template".into());
        };
        let mut cameras = Vec::new();
        let mut dims = BTreeMap::new();
        for (key, f) in features {
            let shape: Option<Vec<usize>> = f["shape"].as_array().and_then(|s| {
                s.iter()
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect::<Option<Vec<_>>>()
            });
            let Some(shape) = shape else {
                self.problem(
                    &info_path,
                    None,
                    format!("features.{key}.shape is missing or not a list of integers"),
                );
                continue;
            };
            let storage = match f["dtype"].as_str() {
                Some("video") => Some(Storage::Video),
                Some("image") => Some(Storage::Image),
                Some(_) => None,
                None => {
                    self.problem(&info_path, None, format!("features.{key} has no dtype"));
                    None
                }
            };
            match storage {
                Some(storage) => cameras.push(CameraSpec {
                    key: key.clone(),
                    storage,
                    size: (shape.len() == 3).then(|| [shape[0], shape[1]]),
                }),
                None => {
                    dims.insert(key.clone(), shape.iter().product::<usize>());
                }
            }
        }
        let video_tpl = info["video_path"].as_str().map(str::to_string);
        if video_tpl.is_none() && cameras.iter().any(|c| c.storage == Storage::Video) {
            self.problem(
                &info_path,
                None,
                "video features but no video_path template (their mp4s are not checked)",
            );
        }
        Some(Layout {
            version,
            v3,
            fps,
            data_tpl,
            video_tpl,
            chunks_size: info["chunks_size"].as_i64().unwrap_or(1000).max(1),
            cameras,
            state_dim: dims.get("observation.state").copied().unwrap_or(0),
            action_dim: dims.get("action").copied().unwrap_or(0),
            total_episodes: info["total_episodes"].as_u64(),
            total_frames: info["total_frames"].as_u64(),
            total_tasks: info["total_tasks"].as_u64(),
            info_path,
        })
    }

    fn check_stats_json(&mut self) {
        let path = self.root.join("meta/stats.json");
        if path.is_file() {
            if let Some(v) = self.read_json(&path) {
                if !v.is_object() {
                    self.problem(&path, None, "not a JSON object of per-feature statistics");
                }
            }
        }
    }

    /// The number of tasks (`None` when the tasks file is unreadable).
    fn read_tasks(&mut self, layout: &Layout) -> Option<usize> {
        let parquet = self.root.join("meta/tasks.parquet");
        let jsonl = self.root.join("meta/tasks.jsonl");
        let (path, pairs) = if layout.v3 && parquet.is_file() {
            (parquet.clone(), self.tasks_parquet(&parquet)?)
        } else if jsonl.is_file() {
            (jsonl.clone(), self.tasks_jsonl(&jsonl)?)
        } else {
            let want = if layout.v3 { &parquet } else { &jsonl };
            self.problem(want, None, "missing: the dataset's task list");
            return None;
        };
        let n = pairs.len();
        let mut seen = vec![false; n];
        for (at, i) in pairs {
            if i < 0 || i as usize >= n {
                self.problem(
                    &path,
                    Some(at),
                    format!("task_index {i} out of 0..{n} (indices must be 0..number of tasks)"),
                );
            } else if std::mem::replace(&mut seen[i as usize], true) {
                self.problem(&path, Some(at), format!("task_index {i} appears twice"));
            }
        }
        if let Some(t) = layout.total_tasks.filter(|&t| t as usize != n) {
            self.problem(
                &layout.info_path,
                None,
                format!("total_tasks is {t} but {} lists {n}", path.display()),
            );
        }
        Some(n)
    }

    /// (location, task_index) of each task.
    fn tasks_parquet(&mut self, path: &Path) -> Option<Vec<(String, i64)>> {
        let batches = self.read_parquet(path, None)?;
        let mut out = Vec::new();
        let mut row0 = 0;
        for b in &batches {
            let has_text = ["task", "__index_level_0__"]
                .iter()
                .any(|n| column(b, n).is_some_and(|a| is_string(a.data_type())));
            if !has_text && !b.schema().fields().iter().any(|f| is_string(f.data_type())) {
                self.problem(path, None, "no task string column (\"task\")");
                return None;
            }
            let Some(a) = column(b, "task_index") else {
                self.problem(path, None, "missing column \"task_index\"");
                return None;
            };
            match ints(a, &col(path, "task_index", row0)) {
                Ok(idx) => out.extend(
                    idx.into_iter()
                        .enumerate()
                        .map(|(r, i)| (format!("row {}", row0 + r), i)),
                ),
                Err(e) => {
                    let message = describe(&e, path);
                    self.problem(path, None, message);
                    return None;
                }
            }
            row0 += b.num_rows();
        }
        Some(out)
    }

    fn jsonl(&mut self, path: &Path) -> Option<Vec<(usize, Value)>> {
        self.checked.files += 1;
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                self.problem(path, None, format!("cannot read: {e}"));
                return None;
            }
        };
        let mut out = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str(line) {
                Ok(v) => out.push((i + 1, v)),
                Err(e) => self.problem(
                    path,
                    Some(format!("line {}", i + 1)),
                    format!("invalid JSON: {e}"),
                ),
            }
        }
        Some(out)
    }

    fn tasks_jsonl(&mut self, path: &Path) -> Option<Vec<(String, i64)>> {
        let mut out = Vec::new();
        for (line, v) in self.jsonl(path)? {
            let at = format!("line {line}");
            match (v["task_index"].as_i64(), v["task"].as_str()) {
                (Some(i), Some(_)) => out.push((at, i)),
                _ => self.problem(
                    path,
                    Some(at),
                    "needs an integer task_index and a task string",
                ),
            }
        }
        Some(out)
    }

    // -----------------------------------------------------------------------------------------
    // Episode metadata

    fn read_episodes(&mut self, layout: &Layout) -> Vec<Episode> {
        let mut episodes = if layout.v3 {
            self.episodes_v3(layout)
        } else {
            self.episodes_v21(layout)
        };
        episodes.sort_by_key(|e| e.index);
        let mut kept: Vec<Episode> = Vec::with_capacity(episodes.len());
        for e in episodes {
            match kept.last() {
                Some(prev) if prev.index == e.index => {
                    let message = format!(
                        "episode_index {} listed twice (also at {} of {})",
                        e.index,
                        prev.meta_at,
                        prev.meta_file.display()
                    );
                    self.problem(&e.meta_file, Some(e.meta_at.clone()), message);
                }
                _ => kept.push(e),
            }
        }
        self.checked.episodes = kept.len();
        if let Some(t) = layout.total_episodes.filter(|&t| t as usize != kept.len()) {
            self.problem(
                &layout.info_path,
                None,
                format!(
                    "total_episodes is {t} but the episode metadata lists {}",
                    kept.len()
                ),
            );
        }
        kept
    }

    fn episode_files(&mut self, dir: &Path) -> Vec<PathBuf> {
        let mut files = Vec::new();
        let Ok(chunks) = std::fs::read_dir(dir) else {
            self.problem(dir, None, "missing: the episode metadata folder");
            return files;
        };
        for chunk in chunks.flatten().map(|c| c.path()).filter(|c| c.is_dir()) {
            if let Ok(entries) = std::fs::read_dir(&chunk) {
                files.extend(
                    entries
                        .flatten()
                        .map(|f| f.path())
                        .filter(|f| f.extension().is_some_and(|e| e == "parquet")),
                );
            }
        }
        files.sort();
        if files.is_empty() {
            self.problem(
                dir,
                None,
                "no episode parquet files (expected chunk-*/file-*.parquet)",
            );
        }
        files
    }

    fn episodes_v3(&mut self, layout: &Layout) -> Vec<Episode> {
        let mut out = Vec::new();
        let video_cams: Vec<&CameraSpec> = layout
            .cameras
            .iter()
            .filter(|c| c.storage == Storage::Video)
            .collect();
        for path in self.episode_files(&self.root.join("meta/episodes")) {
            let Some(batches) = self.read_parquet(&path, None) else {
                continue;
            };
            let mut row0 = 0;
            for b in &batches {
                out.extend(self.episode_rows_v3(layout, &path, b, row0, &video_cams));
                row0 += b.num_rows();
            }
        }
        out
    }

    fn episode_rows_v3(
        &mut self,
        layout: &Layout,
        path: &Path,
        b: &RecordBatch,
        row0: usize,
        video_cams: &[&CameraSpec],
    ) -> Vec<Episode> {
        let get_ints = |v: &mut Self, name: &str| -> Option<Vec<i64>> {
            let Some(a) = column(b, name) else {
                v.problem(path, None, format!("missing column {name:?}"));
                return None;
            };
            ints(a, &col(path, name, row0))
                .map_err(|e| v.problem(path, None, describe(&e, path)))
                .ok()
        };
        let (Some(index), Some(length), Some(chunk), Some(file), Some(from), Some(to)) = (
            get_ints(self, "episode_index"),
            get_ints(self, "length"),
            get_ints(self, "data/chunk_index"),
            get_ints(self, "data/file_index"),
            get_ints(self, "dataset_from_index"),
            get_ints(self, "dataset_to_index"),
        ) else {
            return Vec::new();
        };
        // Per video camera: (chunk, file, from_timestamp, to_timestamp) columns, if complete.
        let mut cams = Vec::new();
        for cam in video_cams {
            let k = &cam.key;
            let vc = get_ints(self, &format!("videos/{k}/chunk_index"));
            let vf = get_ints(self, &format!("videos/{k}/file_index"));
            let get_floats = |v: &mut Self, name: String| -> Option<Vec<f64>> {
                let Some(a) = column(b, &name) else {
                    v.problem(path, None, format!("missing column {name:?}"));
                    return None;
                };
                floats(a, &col(path, &name, row0))
                    .map_err(|e| v.problem(path, None, describe(&e, path)))
                    .ok()
            };
            let ft = get_floats(self, format!("videos/{k}/from_timestamp"));
            let tt = get_floats(self, format!("videos/{k}/to_timestamp"));
            cams.push(match (vc, vf, ft, tt) {
                (Some(a), Some(b), Some(c), Some(d)) => Some((a, b, c, d)),
                _ => None,
            });
        }
        let mut out = Vec::new();
        for r in 0..b.num_rows() {
            let at = format!("row {}", row0 + r);
            if index[r] < 0 || length[r] < 0 {
                self.problem(
                    path,
                    Some(at),
                    format!(
                        "negative episode_index {} or length {}",
                        index[r], length[r]
                    ),
                );
                continue;
            }
            let data = format_template(
                &layout.data_tpl,
                &[
                    ("chunk_index", TemplateValue::Int(chunk[r])),
                    ("file_index", TemplateValue::Int(file[r])),
                    ("episode_index", TemplateValue::Int(index[r])),
                ],
            );
            let data_file = match data {
                Ok(rel) => self.root.join(rel),
                Err(e) => {
                    self.problem(&layout.info_path, None, describe(&e, &layout.info_path));
                    return out;
                }
            };
            let mut videos = Vec::new();
            let mut cam_iter = cams.iter();
            for cam in &layout.cameras {
                if cam.storage == Storage::Image {
                    videos.push(None);
                    continue;
                }
                let seg = match (cam_iter.next().and_then(Option::as_ref), &layout.video_tpl) {
                    (Some((vc, vf, ft, tt)), Some(tpl)) => format_template(
                        tpl,
                        &[
                            ("video_key", TemplateValue::Str(&cam.key)),
                            ("chunk_index", TemplateValue::Int(vc[r])),
                            ("file_index", TemplateValue::Int(vf[r])),
                            ("episode_index", TemplateValue::Int(index[r])),
                        ],
                    )
                    .ok()
                    .map(|rel| Segment {
                        path: self.root.join(rel),
                        from_timestamp: ft[r],
                        to_timestamp: tt[r],
                    }),
                    _ => None,
                };
                videos.push(seg);
            }
            out.push(Episode {
                index: index[r],
                length: length[r] as usize,
                from: Some(from[r]),
                to: Some(to[r]),
                data_file,
                meta_file: path.to_path_buf(),
                meta_at: at,
                videos,
                timestamps: None,
            });
        }
        out
    }

    fn episodes_v21(&mut self, layout: &Layout) -> Vec<Episode> {
        let path = self.root.join("meta/episodes.jsonl");
        let Some(lines) = self.jsonl(&path) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for (line, v) in lines {
            let at = format!("line {line}");
            let (Some(index), Some(length)) = (v["episode_index"].as_i64(), v["length"].as_u64())
            else {
                self.problem(&path, Some(at), "needs integer episode_index and length");
                continue;
            };
            let chunk = index / layout.chunks_size;
            let values = v21_template_values(chunk, index, "");
            let Ok(data) = format_template(&layout.data_tpl, &values) else {
                self.problem(
                    &layout.info_path,
                    None,
                    "data_path template does not format",
                );
                return out;
            };
            let videos = layout
                .cameras
                .iter()
                .map(|cam| match (cam.storage, &layout.video_tpl) {
                    (Storage::Video, Some(tpl)) => {
                        let vals = v21_template_values(chunk, index, &cam.key);
                        format_template(tpl, &vals).ok().map(|rel| Segment {
                            path: self.root.join(rel),
                            from_timestamp: 0.0,
                            to_timestamp: length as f64 / layout.fps,
                        })
                    }
                    _ => None,
                })
                .collect();
            out.push(Episode {
                index,
                length: length as usize,
                from: None,
                to: None,
                data_file: self.root.join(data),
                meta_file: path.clone(),
                meta_at: at,
                videos,
                timestamps: None,
            });
        }
        out
    }

    /// v3.0: `dataset_to_index − dataset_from_index = length` and the ranges tile `0..frames` in
    /// episode order; v2.1: the ranges are the running frame count. Totals against info.json.
    fn check_episode_ranges(&mut self, layout: &Layout, episodes: &mut [Episode]) {
        let mut before = 0i64;
        for e in episodes.iter_mut() {
            match (e.from, e.to) {
                (Some(from), Some(to)) => {
                    if to - from != e.length as i64 {
                        let message = format!(
                            "episode {}: dataset_from_index {from} .. dataset_to_index {to} spans {} frames but length is {}",
                            e.index,
                            to - from,
                            e.length
                        );
                        self.problem(&e.meta_file, Some(e.meta_at.clone()), message);
                    }
                    if from != before {
                        let message = format!(
                            "episode {}: dataset_from_index {from}, but the episodes before it hold {before} frames (expected {before})",
                            e.index
                        );
                        self.problem(&e.meta_file, Some(e.meta_at.clone()), message);
                    }
                }
                _ => {
                    e.from = Some(before);
                    e.to = Some(before + e.length as i64);
                }
            }
            before += e.length as i64;
        }
        if let Some(t) = layout.total_frames.filter(|&t| t as i64 != before) {
            self.problem(
                &layout.info_path,
                None,
                format!("total_frames is {t} but the episodes' lengths sum to {before}"),
            );
        }
    }

    // -----------------------------------------------------------------------------------------
    // Data parquet files

    fn check_data_files(
        &mut self,
        layout: &Layout,
        episodes: &mut [Episode],
        tasks: Option<usize>,
        progress: &mut dyn FnMut(&str, usize, usize),
    ) {
        let mut by_file: BTreeMap<PathBuf, Vec<usize>> = BTreeMap::new();
        for (i, e) in episodes.iter().enumerate() {
            by_file.entry(e.data_file.clone()).or_default().push(i);
        }
        let files = by_file.len();
        for (done, (path, members)) in by_file.into_iter().enumerate() {
            progress("data files", done, files);
            if !path.is_file() {
                let ids: Vec<usize> = members
                    .iter()
                    .map(|&i| episodes[i].index as usize)
                    .collect();
                self.problem(
                    &path,
                    None,
                    format!("missing data file (episodes {})", ranges(&ids)),
                );
                continue;
            }
            let Some(rows) = self.read_rows(layout, &path) else {
                continue;
            };
            self.checked.frames += rows.len();
            let mut by_episode: BTreeMap<i64, Vec<Row>> = BTreeMap::new();
            for r in rows {
                by_episode.entry(r.episode).or_default().push(r);
            }
            for &i in &members {
                let rows = by_episode.remove(&episodes[i].index).unwrap_or_default();
                let ts = self.check_episode_rows(layout, &path, &episodes[i], rows, tasks);
                episodes[i].timestamps = ts;
            }
            for (e, rows) in by_episode {
                let at = format!(
                    "rows {}",
                    ranges(&rows.iter().map(|r| r.row).collect::<Vec<_>>())
                );
                let message = match episodes.iter().find(|x| x.index == e) {
                    Some(x) => format!(
                        "{} rows of episode {e}, whose metadata ({} of {}) points at {}",
                        rows.len(),
                        x.meta_at,
                        x.meta_file.display(),
                        x.data_file.display()
                    ),
                    None => format!(
                        "{} rows with episode_index {e}, which the episode metadata does not list",
                        rows.len()
                    ),
                };
                self.problem(&path, Some(at), message);
            }
        }
        progress("data files", files, files);
    }

    /// Every row's bookkeeping columns; state / action checked for size and finiteness.
    fn read_rows(&mut self, layout: &Layout, path: &Path) -> Option<Vec<Row>> {
        let mut cols = vec![
            "index",
            "episode_index",
            "frame_index",
            "timestamp",
            "task_index",
        ];
        let vectors_wanted: Vec<(&str, usize)> = [
            ("observation.state", layout.state_dim),
            ("action", layout.action_dim),
        ]
        .into_iter()
        .filter(|(_, d)| *d > 0)
        .collect();
        cols.extend(vectors_wanted.iter().map(|(k, _)| *k));
        let batches = self.read_parquet(path, Some(&cols))?;
        let Some(first) = batches.first() else {
            self.problem(path, None, "no rows");
            return Some(Vec::new());
        };
        for name in cols.iter().filter(|n| column(first, n).is_none()) {
            self.problem(path, None, format!("missing column {name:?}"));
        }
        if ["episode_index", "frame_index", "timestamp"]
            .iter()
            .any(|n| column(first, n).is_none())
        {
            return None;
        }
        let mut rows = Vec::new();
        let mut row0 = 0;
        let mut non_finite: Vec<Fold> = vectors_wanted.iter().map(|_| Fold::default()).collect();
        for b in &batches {
            let n = b.num_rows();
            let get = |name: &str| -> Option<crate::Result<Vec<i64>>> {
                column(b, name).map(|a| ints(a, &col(path, name, row0)))
            };
            let unwrap = |v: &mut Self, r: Option<crate::Result<Vec<i64>>>| match r {
                Some(Ok(x)) => Some(x),
                Some(Err(e)) => {
                    v.problem(path, None, describe(&e, path));
                    None
                }
                None => None,
            };
            let episode = unwrap(self, get("episode_index"));
            let frame = unwrap(self, get("frame_index"));
            let index = unwrap(self, get("index"));
            let task = unwrap(self, get("task_index"));
            let timestamp = column(b, "timestamp")
                .map(|a| floats(a, &col(path, "timestamp", row0)))
                .and_then(|r| {
                    r.map_err(|e| self.problem(path, None, describe(&e, path)))
                        .ok()
                });
            let (Some(episode), Some(frame), Some(timestamp)) = (episode, frame, timestamp) else {
                return None;
            };
            for (k, &(key, dim)) in vectors_wanted.iter().enumerate() {
                let Some(a) = column(b, key) else { continue };
                match vectors(a, dim, &col(path, key, row0)) {
                    Ok(values) => {
                        for (r, row) in values.chunks_exact(dim).enumerate() {
                            if let Some(d) = row.iter().position(|v| !v.is_finite()) {
                                non_finite[k].add(
                                    || {
                                        format!(
                                            "row {} (episode {}, frame {})",
                                            row0 + r,
                                            episode[r],
                                            frame[r]
                                        )
                                    },
                                    || format!("{key} dim {d} is {}", row[d]),
                                );
                            }
                        }
                    }
                    Err(e) => self.problem(path, None, describe(&e, path)),
                }
            }
            for r in 0..n {
                rows.push(Row {
                    row: row0 + r,
                    episode: episode[r],
                    frame: frame[r],
                    index: index.as_ref().map(|v| v[r]),
                    timestamp: timestamp[r],
                    task: task.as_ref().map(|v| v[r]),
                });
            }
            row0 += n;
        }
        for f in non_finite {
            self.fold(path, f, "non-finite rows");
        }
        Some(rows)
    }

    /// Checks one episode's rows; returns its timestamps by frame when the rows are complete.
    fn check_episode_rows(
        &mut self,
        layout: &Layout,
        path: &Path,
        ep: &Episode,
        mut rows: Vec<Row>,
        tasks: Option<usize>,
    ) -> Option<Vec<f64>> {
        let e = ep.index;
        let meta = format!("{} of {}", ep.meta_at, ep.meta_file.display());
        if rows.is_empty() {
            self.problem(
                path,
                None,
                format!(
                    "no rows of episode {e} (its metadata, {meta}, says length {})",
                    ep.length
                ),
            );
            return None;
        }
        rows.sort_by_key(|r| (r.frame, r.row));
        let at = |r: &Row| format!("row {} (episode {e}, frame {})", r.row, r.frame);
        let mut complete = true;
        if rows.len() != ep.length {
            self.problem(
                path,
                None,
                format!(
                    "episode {e} has {} rows but its metadata ({meta}) says length {}",
                    rows.len(),
                    ep.length
                ),
            );
            complete = false;
        }
        // frame_index 0..length, each once.
        if let Some((pos, r)) = rows.iter().enumerate().find(|(p, r)| r.frame != *p as i64) {
            let message = if pos > 0 && rows[pos - 1].frame == r.frame {
                format!("frame_index {} appears twice in episode {e}", r.frame)
            } else {
                format!(
                    "frame_index {} where {pos} was expected (frames must be 0..length)",
                    r.frame
                )
            };
            self.problem(path, Some(at(r)), message);
            complete = false;
        }
        // index = dataset_from_index + frame_index.
        let from = ep.from.unwrap_or(0);
        let mut index = Fold::default();
        for r in &rows {
            if let Some(i) = r.index.filter(|&i| i != from + r.frame) {
                index.add(
                    || at(r),
                    || {
                        format!(
                            "index {i}, expected {}: the episode's range starts at {from} ({meta})",
                            from + r.frame
                        )
                    },
                );
            }
        }
        self.fold(path, index, "rows of this episode");
        // Timestamps increase by 1/fps.
        let period = 1.0 / layout.fps;
        let tol = self.options.timestamp_tolerance_s;
        let (mut backwards, mut off_rate) = (Fold::default(), Fold::default());
        for w in rows.windows(2) {
            let step = w[1].timestamp - w[0].timestamp;
            if step <= 0.0 {
                backwards.add(
                    || at(&w[1]),
                    || {
                        format!(
                            "timestamp {:.6} s is not after the previous frame's {:.6} s",
                            w[1].timestamp, w[0].timestamp
                        )
                    },
                );
            } else if (step - period).abs() > tol {
                off_rate.add(
                    || at(&w[1]),
                    || format!("timestamp step {step:.6} s, expected 1/fps = {period:.6} s (± {tol} s)"),
                );
            }
        }
        // Video frames are then looked up at frame_index / fps (the timestamps are reported).
        complete &= backwards.count == 0;
        self.fold(path, backwards, "non-increasing timestamps in this episode");
        self.fold(path, off_rate, "off-rate steps in this episode");
        if let Some(n) = tasks {
            let mut task = Fold::default();
            for r in &rows {
                if let Some(t) = r.task.filter(|&t| t < 0 || t as usize >= n) {
                    task.add(
                        || at(r),
                        || format!("task_index {t} but there are {n} tasks"),
                    );
                }
            }
            self.fold(path, task, "rows of this episode");
        }
        complete.then(|| rows.iter().map(|r| r.timestamp).collect())
    }

    // -----------------------------------------------------------------------------------------
    // Videos

    fn check_videos(
        &mut self,
        layout: &Layout,
        episodes: &[Episode],
        progress: &mut dyn FnMut(&str, usize, usize),
    ) {
        let total: usize = layout
            .cameras
            .iter()
            .filter(|c| c.storage == Storage::Video)
            .count()
            * episodes.len();
        let mut done = 0;
        for (c, cam) in layout.cameras.iter().enumerate() {
            if cam.storage != Storage::Video {
                continue;
            }
            let mut by_file: BTreeMap<PathBuf, Vec<usize>> = BTreeMap::new();
            for (i, e) in episodes.iter().enumerate() {
                if let Some(seg) = &e.videos[c] {
                    by_file.entry(seg.path.clone()).or_default().push(i);
                }
            }
            for (path, members) in by_file {
                let eps: Vec<&Episode> = members.iter().map(|&i| &episodes[i]).collect();
                self.check_video_file(layout, c, &path, &eps, &mut |n| {
                    done += n;
                    progress("video episodes", done, total);
                });
            }
        }
    }

    fn check_video_file(
        &mut self,
        layout: &Layout,
        c: usize,
        path: &Path,
        eps: &[&Episode],
        progress: &mut dyn FnMut(usize),
    ) {
        let key = &layout.cameras[c].key;
        let ids: Vec<usize> = eps.iter().map(|e| e.index as usize).collect();
        if !path.is_file() {
            self.problem(
                path,
                None,
                format!("missing mp4 (camera {key:?}, episodes {})", ranges(&ids)),
            );
            progress(eps.len());
            return;
        }
        self.checked.files += 1;
        let info = match video::probe(path) {
            Ok(i) => i,
            Err(e) => {
                self.problem(path, None, describe(&e, path));
                progress(eps.len());
                return;
            }
        };
        if let Some([h, w]) = layout.cameras[c]
            .size
            .filter(|s| *s != [info.height, info.width])
        {
            self.problem(
                path,
                None,
                format!(
                    "frames are {}x{} (H×W) but meta/info.json gives {key:?} shape [{h}, {w}, 3]",
                    info.height, info.width
                ),
            );
        }
        for e in eps {
            let seg = e.videos[c].as_ref().expect("grouped by segment");
            let span = seg.to_timestamp - seg.from_timestamp;
            let want = e.length as f64 / layout.fps;
            if layout.v3 && (span - want).abs() > 1.0 / layout.fps {
                self.problem(
                    &e.meta_file,
                    Some(e.meta_at.clone()),
                    format!(
                        "episode {}: videos/{key}/to_timestamp − from_timestamp = {span:.4} s, but its {} frames last {want:.4} s",
                        e.index, e.length
                    ),
                );
            }
        }
        if !self.options.decode {
            let claimed: usize = eps.iter().map(|e| e.length).sum();
            if info.frames > 0 && info.frames < claimed {
                self.problem(
                    path,
                    None,
                    format!(
                        "declares {} frames but its episodes ({}) claim {claimed} (decode to find which are missing)",
                        info.frames,
                        ranges(&ids)
                    ),
                );
            }
            progress(eps.len());
            return;
        }
        for e in eps {
            self.decode_segment(layout, key, path, e, e.videos[c].as_ref().expect("grouped"));
            progress(1);
        }
    }

    /// Decodes every frame of one episode's segment; on failure finds which frames are missing.
    fn decode_segment(
        &mut self,
        layout: &Layout,
        key: &str,
        path: &Path,
        e: &Episode,
        seg: &Segment,
    ) {
        let times: Vec<f64> = match &e.timestamps {
            Some(ts) => ts.iter().map(|t| seg.from_timestamp + t).collect(),
            None => (0..e.length)
                .map(|t| seg.from_timestamp + t as f64 / layout.fps)
                .collect(),
        };
        let tol = layout.tolerance();
        let err = match video::decode_frames(path, &times, tol) {
            Ok(frames) => {
                self.checked.video_frames_decoded += frames.len();
                return;
            }
            Err(err) => err,
        };
        let mut missing = Vec::new();
        let mut first_err = None;
        for (t, &time) in times.iter().enumerate() {
            match video::decode_frames(path, &[time], tol) {
                Ok(_) => self.checked.video_frames_decoded += 1,
                Err(err) => {
                    missing.push(t);
                    first_err.get_or_insert(err);
                }
            }
        }
        let Some(first_err) = first_err else {
            self.problem(
                path,
                Some(format!("episode {} (camera {key:?})", e.index)),
                format!(
                    "decoding the episode's frames together failed: {}",
                    describe(&err, path)
                ),
            );
            return;
        };
        let (t0, t1) = (
            times[missing[0]],
            times[*missing.last().expect("non-empty")],
        );
        self.problem(
            path,
            Some(format!(
                "frames {} (episode {}, camera {key:?})",
                ranges(&missing),
                e.index
            )),
            format!(
                "{} of the episode's {} frames do not decode (wanted at {t0:.3}..={t1:.3} s in the file): {}",
                missing.len(),
                e.length,
                describe(&first_err, path)
            ),
        );
    }

    // -----------------------------------------------------------------------------------------
    // Images in parquet

    fn check_parquet_images(
        &mut self,
        layout: &Layout,
        episodes: &[Episode],
        progress: &mut dyn FnMut(&str, usize, usize),
    ) {
        let cams: Vec<&CameraSpec> = layout
            .cameras
            .iter()
            .filter(|c| c.storage == Storage::Image)
            .collect();
        if cams.is_empty() {
            return;
        }
        let mut files: Vec<&PathBuf> = episodes.iter().map(|e| &e.data_file).collect();
        files.sort();
        files.dedup();
        let files: Vec<&PathBuf> = files.into_iter().filter(|p| p.is_file()).collect();
        let total = files.len() * cams.len();
        let mut done = 0;
        for path in files {
            for cam in &cams {
                progress("image columns", done, total);
                self.check_image_column(path, cam);
                done += 1;
            }
        }
        progress("image columns", total, total);
    }

    fn check_image_column(&mut self, path: &Path, cam: &CameraSpec) {
        let key = cam.key.as_str();
        let cols = [key, "episode_index", "frame_index"];
        let Ok(batches) = read_parquet(path, Some(&cols), None) else {
            return; // unreadable: already reported with the rows
        };
        let (mut undecodable, mut wrong_size) = (Fold::default(), Fold::default());
        let mut row0 = 0;
        for b in &batches {
            let Some(a) = column(b, key) else {
                self.problem(path, None, format!("missing column {key:?}"));
                return;
            };
            let ids = |name: &str| column(b, name).and_then(|a| ints(a, &col(path, name, 0)).ok());
            let (episode, frame) = (ids("episode_index"), ids("frame_index"));
            for r in 0..b.num_rows() {
                let at = || match (&episode, &frame) {
                    (Some(e), Some(f)) => {
                        format!("row {} (episode {}, frame {})", row0 + r, e[r], f[r])
                    }
                    _ => format!("row {}", row0 + r),
                };
                let what = format!("column {key:?}");
                let decoded = image_bytes(a, r, &self.root)
                    .map_err(|e| format!("{what}: {e}"))
                    .and_then(|b| Image::decode(&b, &what).map_err(|e| inner(&e)));
                match decoded {
                    Ok(img) => {
                        self.checked.images_decoded += 1;
                        if let Some([h, w]) = cam.size.filter(|s| *s != [img.height, img.width]) {
                            wrong_size.add(at, || {
                                format!(
                                    "column {key:?}: image is {}x{} (H×W) but meta/info.json gives shape [{h}, {w}, 3]",
                                    img.height, img.width
                                )
                            });
                        }
                    }
                    Err(e) => undecodable.add(at, || e),
                }
            }
            row0 += b.num_rows();
        }
        self.fold(path, undecodable, "undecodable images in this column");
        self.fold(path, wrong_size, "wrongly sized images in this column");
    }
}

/// The encoded bytes of one HF `Image` value (struct {bytes, path}, or a plain binary column).
fn image_bytes(a: &dyn Array, i: usize, root: &Path) -> std::result::Result<Vec<u8>, String> {
    if a.is_null(i) {
        return Err("null image".into());
    }
    let binary = |a: &dyn Array| -> Option<Vec<u8>> {
        if a.is_null(i) {
            return None;
        }
        match a.data_type() {
            DataType::Binary => Some(a.as_binary::<i32>().value(i).to_vec()),
            DataType::LargeBinary => Some(a.as_binary::<i64>().value(i).to_vec()),
            _ => None,
        }
    };
    if let Some(b) = binary(a) {
        return Ok(b);
    }
    let Some(s) = a.as_struct_opt() else {
        return Err(format!(
            "expected an image struct {{bytes, path}}, found {}",
            a.data_type()
        ));
    };
    if let Some(b) = s.column_by_name("bytes").and_then(|c| binary(c.as_ref())) {
        return Ok(b);
    }
    let path = s
        .column_by_name("path")
        .filter(|c| !c.is_null(i))
        .and_then(|c| strings(&c.slice(i, 1), &col(root, "path", i)).ok())
        .and_then(|v| v.into_iter().next());
    match path {
        Some(p) => {
            let p = root.join(p);
            std::fs::read(&p).map_err(|e| Error::io(&p, e).to_string())
        }
        None => Err("image with neither bytes nor path".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_compact() {
        assert_eq!(ranges(&[0, 1, 2, 5, 7, 8]), "0..=2, 5, 7..=8");
        assert_eq!(ranges(&[3]), "3");
        let many: Vec<usize> = (0..40).step_by(2).collect();
        assert!(ranges(&many).ends_with("... (20 in all)"));
    }
}
