//! LeRobot v3.0 dataset writer (tests, synthetic datasets).
//!
//! Writes what lerobot's `LeRobotDataset.create` + `add_frame` + `save_episode` +
//! `finalize` write, with the same paths, column names and types:
//! - `meta/info.json` (codebase_version "v3.0", features incl. the five default frame columns,
//!   path templates, totals, splits),
//! - `meta/stats.json` (per feature: min, max, mean, std, count, q01, q10, q50, q90, q99; images as
//!   per-channel `[3][1][1]` values in [0, 1]),
//! - `meta/tasks.parquet` (`task_index` int64 + `task` string marked as the pandas index, as
//!   `DataFrame.to_parquet` writes it),
//! - `meta/episodes/chunk-000/file-000.parquet` (episode_index, tasks, length, data/*,
//!   dataset_from/to_index, videos/{key}/*, stats/{feature}/{stat}, meta/episodes/*),
//! - `data/chunk-000/file-000.parquet` (one row group per episode; state / action as
//!   `FixedSizeList<float32>`, images stored in parquet as HF `Image` structs {bytes, path} of PNG),
//! - `videos/{key}/chunk-000/file-000.mp4` (every episode of one camera in one mp4, episode `e`
//!   from `from_timestamp` = frames before it / fps).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray, StructArray,
};
use arrow_buffer::NullBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde::Serialize;
use serde_json::{json, Value};

use crate::video::{self, Image, VideoEncoder, VideoOptions};
use crate::{Error, Result};

pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// How camera frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageStorage {
    /// One mp4 per camera (features of dtype "video").
    Video,
    /// PNG bytes in the data parquet (features of dtype "image").
    Parquet,
}

struct CameraOut {
    key: String,
    height: usize,
    width: usize,
    encoder: Option<VideoEncoder>,
    /// Per channel histogram of the current episode / of the dataset, and frame counts.
    ep_hist: ImageHist,
    hist: ImageHist,
    /// PNG bytes of the current episode (parquet storage).
    png: Vec<Vec<u8>>,
}

#[derive(Clone)]
struct ImageHist {
    counts: [[u64; 256]; 3],
    frames: usize,
}

impl ImageHist {
    fn new() -> Self {
        ImageHist {
            counts: [[0; 256]; 3],
            frames: 0,
        }
    }
    fn add(&mut self, img: &Image) {
        for px in img.data.chunks_exact(3) {
            for (counts, &v) in self.counts.iter_mut().zip(px) {
                counts[v as usize] += 1;
            }
        }
        self.frames += 1;
    }
    fn merge(&mut self, other: &ImageHist) {
        for c in 0..3 {
            for v in 0..256 {
                self.counts[c][v] += other.counts[c][v];
            }
        }
        self.frames += other.frames;
    }
    /// Per channel stats of the pixel values / 255 (quantiles: numpy's linear interpolation).
    fn stats(&self) -> Stats {
        let mut s = Stats::default();
        for c in 0..3 {
            let h = &self.counts[c];
            let n: u64 = h.iter().sum();
            let nz = || {
                h.iter()
                    .enumerate()
                    .filter(|(_, &k)| k > 0)
                    .map(|(v, _)| v as f64)
            };
            let (sum, sq) = h.iter().enumerate().fold((0f64, 0f64), |(a, b), (v, &k)| {
                let x = v as f64 / 255.0;
                (a + x * k as f64, b + x * x * k as f64)
            });
            let nf = n.max(1) as f64;
            let mean = sum / nf;
            s.min.push(nz().next().unwrap_or(0.0) / 255.0);
            s.max.push(nz().next_back().unwrap_or(0.0) / 255.0);
            s.mean.push(mean);
            s.std.push((sq / nf - mean * mean).max(0.0).sqrt());
            let value_at = |k: u64| -> f64 {
                let mut acc = 0;
                for (v, &cnt) in h.iter().enumerate() {
                    acc += cnt;
                    if acc > k {
                        return v as f64;
                    }
                }
                255.0
            };
            for (i, (_, q)) in QUANTILES.iter().enumerate() {
                let pos = q * (n.saturating_sub(1)) as f64;
                let (lo, frac) = (pos.floor(), pos - pos.floor());
                let a = value_at(lo as u64);
                let b = value_at((lo as u64 + 1).min(n.saturating_sub(1)));
                s.quantiles[i].push((a + (b - a) * frac) / 255.0);
            }
        }
        s.count = self.frames;
        s
    }
}

#[derive(Default, Clone)]
struct Stats {
    min: Vec<f64>,
    max: Vec<f64>,
    mean: Vec<f64>,
    std: Vec<f64>,
    count: usize,
    quantiles: [Vec<f64>; 5],
}

impl Stats {
    /// Stats over `rows` (each of `dim` values), numpy semantics (std with ddof 0, linear
    /// interpolated quantiles).
    fn of_rows(values: &[f64], dim: usize) -> Stats {
        let n = values.len().checked_div(dim).unwrap_or(0);
        let mut s = Stats {
            count: n,
            ..Default::default()
        };
        for d in 0..dim {
            let mut col: Vec<f64> = (0..n).map(|r| values[r * dim + d]).collect();
            col.sort_by(|a, b| a.total_cmp(b));
            let nf = n.max(1) as f64;
            let mean = col.iter().sum::<f64>() / nf;
            let var = col.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / nf;
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (i, (_, q)) in QUANTILES.iter().enumerate() {
                s.quantiles[i].push(quantile_sorted(&col, *q));
            }
        }
        s
    }

    /// (stat name, values) in lerobot's order.
    fn named(&self) -> Vec<(&'static str, &[f64])> {
        let mut v: Vec<(&'static str, &[f64])> = vec![
            ("min", &self.min),
            ("max", &self.max),
            ("mean", &self.mean),
            ("std", &self.std),
        ];
        for (i, (name, _)) in QUANTILES.iter().enumerate() {
            v.push((name, &self.quantiles[i]));
        }
        v
    }

    fn to_json(&self, image: bool) -> Value {
        let mut m = serde_json::Map::new();
        for (name, vals) in self.named() {
            let v = if image {
                json!(vals.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
            } else {
                json!(vals)
            };
            m.insert(name.to_string(), v);
        }
        m.insert("count".into(), json!([self.count]));
        Value::Object(m)
    }
}

fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

struct EpisodeOut {
    index: usize,
    length: usize,
    tasks: Vec<String>,
    from_index: usize,
    /// Per camera (from_timestamp, to_timestamp) for video storage.
    video_times: Vec<(f64, f64)>,
    /// (feature, stats, is_image) in feature order.
    stats: Vec<(String, Stats, bool)>,
}

/// Writes a LeRobot v3.0 dataset frame by frame.
pub struct DatasetWriter {
    root: PathBuf,
    fps: f64,
    state_dim: usize,
    action_dim: usize,
    storage: ImageStorage,
    robot_type: String,
    cameras: Vec<CameraOut>,
    video_options: VideoOptions,
    tasks: Vec<String>,
    task_ids: HashMap<String, usize>,
    // Every frame so far (for the dataset statistics).
    states: Vec<f64>,
    actions: Vec<f64>,
    timestamps: Vec<f64>,
    frame_index: Vec<f64>,
    episode_index: Vec<f64>,
    task_index: Vec<f64>,
    // The current episode.
    ep_start: usize,
    ep_tasks: Vec<String>,
    episodes: Vec<EpisodeOut>,
    data: Option<ArrowWriter<File>>,
}

fn props() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build()
}

fn perr(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::format(path, format!("cannot write parquet: {e}"))
}

fn mkdirs(path: &Path) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    Ok(())
}

fn write_parquet(path: &Path, batch: &RecordBatch, kv: Option<KeyValue>) -> Result<()> {
    mkdirs(path)?;
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w =
        ArrowWriter::try_new(file, batch.schema(), Some(props())).map_err(|e| perr(path, e))?;
    if let Some(kv) = kv {
        w.append_key_value_metadata(kv);
    }
    w.write(batch).map_err(|e| perr(path, e))?;
    w.close().map_err(|e| perr(path, e))?;
    Ok(())
}

fn float_list(values: Vec<f32>, dim: usize) -> Result<ArrayRef> {
    if dim == 1 {
        return Ok(Arc::new(Float32Array::from(values)));
    }
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values)), None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| Error::Input(format!("cannot build a list column of width {dim}: {e}")))
}

fn vector_type(dim: usize) -> DataType {
    if dim == 1 {
        DataType::Float32
    } else {
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            dim as i32,
        )
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// Serializes `features` as a JSON object in the given order.
struct Ordered<'a>(&'a [(String, Value)]);

impl Serialize for Ordered<'_> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

#[derive(Serialize)]
struct InfoJson<'a> {
    codebase_version: &'a str,
    robot_type: &'a str,
    total_episodes: usize,
    total_frames: usize,
    total_tasks: usize,
    chunks_size: usize,
    data_files_size_in_mb: usize,
    video_files_size_in_mb: usize,
    fps: Value,
    splits: BTreeMap<&'a str, String>,
    data_path: &'a str,
    video_path: Option<&'a str>,
    features: Ordered<'a>,
}

fn pretty_json(v: &impl Serialize, path: &Path) -> Result<()> {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    v.serialize(&mut ser)
        .map_err(|e| Error::format(path, format!("cannot serialize: {e}")))?;
    out.push(b'\n');
    mkdirs(path)?;
    std::fs::write(path, out).map_err(|e| Error::io(path, e))
}

impl DatasetWriter {
    /// Starts a dataset at `root` (which must not exist or be an empty folder). `cameras` are
    /// (feature key, height, width), e.g. `("observation.images.image", 256, 256)`.
    pub fn create(
        root: impl AsRef<Path>,
        fps: f64,
        state_dim: usize,
        action_dim: usize,
        cameras: &[(&str, usize, usize)],
        storage: ImageStorage,
        robot_type: &str,
    ) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if root.exists() {
            let mut entries = std::fs::read_dir(&root).map_err(|e| Error::io(&root, e))?;
            if entries.next().is_some() {
                return Err(Error::Input(format!(
                    "{}: dataset root exists and is not empty",
                    root.display()
                )));
            }
        }
        if !(fps > 0.0 && fps.is_finite()) {
            return Err(Error::Input(format!("fps must be positive, got {fps}")));
        }
        let mut cams = Vec::new();
        for &(key, h, w) in cameras {
            if key.is_empty() || cams.iter().any(|c: &CameraOut| c.key == key) {
                return Err(Error::Input(format!(
                    "camera key {key:?} is empty or repeated"
                )));
            }
            if [
                "observation.state",
                "action",
                "timestamp",
                "frame_index",
                "episode_index",
                "index",
                "task_index",
            ]
            .contains(&key)
            {
                return Err(Error::Input(format!(
                    "camera key {key:?} is a reserved feature name"
                )));
            }
            if h == 0 || w == 0 || (storage == ImageStorage::Video && (h % 2 == 1 || w % 2 == 1)) {
                return Err(Error::Input(format!(
                    "camera {key:?}: size {h}x{w} (H×W) must be non-zero{}",
                    if storage == ImageStorage::Video {
                        " and even for yuv420p video"
                    } else {
                        ""
                    }
                )));
            }
            cams.push(CameraOut {
                key: key.to_string(),
                height: h,
                width: w,
                encoder: None,
                ep_hist: ImageHist::new(),
                hist: ImageHist::new(),
                png: Vec::new(),
            });
        }
        std::fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
        Ok(DatasetWriter {
            root,
            fps,
            state_dim,
            action_dim,
            storage,
            robot_type: robot_type.to_string(),
            cameras: cams,
            video_options: VideoOptions::default(),
            tasks: Vec::new(),
            task_ids: HashMap::new(),
            states: Vec::new(),
            actions: Vec::new(),
            timestamps: Vec::new(),
            frame_index: Vec::new(),
            episode_index: Vec::new(),
            task_index: Vec::new(),
            ep_start: 0,
            ep_tasks: Vec::new(),
            episodes: Vec::new(),
            data: None,
        })
    }

    /// Encoder settings for the mp4s (before the first frame).
    pub fn with_video_options(mut self, options: VideoOptions) -> Self {
        self.video_options = options;
        self
    }

    fn frames(&self) -> usize {
        self.timestamps.len()
    }

    /// Adds one frame to the current episode (`images` in camera order).
    pub fn add_frame(
        &mut self,
        state: &[f32],
        action: &[f32],
        images: &[Image],
        task: &str,
    ) -> Result<()> {
        let t = self.frames() - self.ep_start;
        let ep = self.episodes.len();
        let at = || format!("episode {ep}, frame {t}");
        if state.len() != self.state_dim || action.len() != self.action_dim {
            return Err(Error::Input(format!(
                "{}: state has {} values and action {}, the dataset has state_dim {} and action_dim {}",
                at(),
                state.len(),
                action.len(),
                self.state_dim,
                self.action_dim
            )));
        }
        if images.len() != self.cameras.len() {
            return Err(Error::Input(format!(
                "{}: {} images for {} cameras",
                at(),
                images.len(),
                self.cameras.len()
            )));
        }
        if task.is_empty() {
            return Err(Error::Input(format!("{}: empty task string", at())));
        }
        for (cam, img) in self.cameras.iter().zip(images) {
            img.check_len(&format!("{}, camera {:?}", at(), cam.key))?;
            if img.height != cam.height || img.width != cam.width {
                return Err(Error::Input(format!(
                    "{}, camera {:?}: image is {}x{} (H×W), the camera is {}x{}",
                    at(),
                    cam.key,
                    img.height,
                    img.width,
                    cam.height,
                    cam.width
                )));
            }
        }
        for (cam, img) in self.cameras.iter_mut().zip(images) {
            match self.storage {
                ImageStorage::Video => {
                    if cam.encoder.is_none() {
                        let path = self.root.join(
                            VIDEO_PATH
                                .replace("{video_key}", &cam.key)
                                .replace("{chunk_index:03d}", "000")
                                .replace("{file_index:03d}", "000"),
                        );
                        cam.encoder = Some(VideoEncoder::create(
                            &path,
                            cam.width,
                            cam.height,
                            self.fps,
                            &self.video_options,
                        )?);
                    }
                    cam.encoder.as_mut().expect("created above").push(img)?;
                }
                ImageStorage::Parquet => cam.png.push(img.to_png()?),
            }
            cam.ep_hist.add(img);
        }
        let task_id = match self.task_ids.get(task) {
            Some(&i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.task_ids.insert(task.to_string(), self.tasks.len() - 1);
                self.tasks.len() - 1
            }
        };
        if !self.ep_tasks.iter().any(|s| s == task) {
            self.ep_tasks.push(task.to_string());
        }
        self.states.extend(state.iter().map(|&v| v as f64));
        self.actions.extend(action.iter().map(|&v| v as f64));
        self.timestamps.push((t as f64 / self.fps) as f32 as f64);
        self.frame_index.push(t as f64);
        self.episode_index.push(ep as f64);
        self.task_index.push(task_id as f64);
        Ok(())
    }

    fn data_path(&self) -> PathBuf {
        self.root.join("data/chunk-000/file-000.parquet")
    }

    fn data_schema(&self) -> Arc<Schema> {
        let mut fields = Vec::new();
        if self.state_dim > 0 {
            fields.push(Field::new(
                "observation.state",
                vector_type(self.state_dim),
                true,
            ));
        }
        if self.action_dim > 0 {
            fields.push(Field::new("action", vector_type(self.action_dim), true));
        }
        if self.storage == ImageStorage::Parquet {
            for c in &self.cameras {
                fields.push(Field::new(&c.key, DataType::Struct(image_fields()), true));
            }
        }
        fields.push(Field::new("timestamp", DataType::Float32, true));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            fields.push(Field::new(k, DataType::Int64, true));
        }
        Arc::new(Schema::new(fields))
    }

    /// Closes the current episode: writes its frames (one row group) and records its metadata.
    pub fn end_episode(&mut self) -> Result<()> {
        let (a, b) = (self.ep_start, self.frames());
        if b == a {
            return Err(Error::Input(format!(
                "episode {}: end_episode with no frames added",
                self.episodes.len()
            )));
        }
        let ep = self.episodes.len();
        let (sd, ad) = (self.state_dim, self.action_dim);
        let mut cols: Vec<ArrayRef> = Vec::new();
        if sd > 0 {
            cols.push(float_list(
                self.states[a * sd..b * sd]
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
                sd,
            )?);
        }
        if ad > 0 {
            cols.push(float_list(
                self.actions[a * ad..b * ad]
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
                ad,
            )?);
        }
        if self.storage == ImageStorage::Parquet {
            for c in &mut self.cameras {
                let png = std::mem::take(&mut c.png);
                let bytes = BinaryArray::from_iter_values(png.iter());
                let paths = StringArray::new_null(png.len());
                let s = StructArray::try_new(
                    image_fields(),
                    vec![Arc::new(bytes) as ArrayRef, Arc::new(paths)],
                    None::<NullBuffer>,
                )
                .map_err(|e| Error::Input(format!("camera {:?}: {e}", c.key)))?;
                cols.push(Arc::new(s));
            }
        }
        let ints = |v: &[f64]| {
            Arc::new(Int64Array::from_iter_values(v.iter().map(|&x| x as i64))) as ArrayRef
        };
        cols.push(Arc::new(Float32Array::from_iter_values(
            self.timestamps[a..b].iter().map(|&x| x as f32),
        )));
        cols.push(ints(&self.frame_index[a..b]));
        cols.push(ints(&self.episode_index[a..b]));
        cols.push(Arc::new(Int64Array::from_iter_values(a as i64..b as i64)));
        cols.push(ints(&self.task_index[a..b]));
        let schema = self.data_schema();
        let path = self.data_path();
        let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| perr(&path, e))?;
        if self.data.is_none() {
            mkdirs(&path)?;
            let file = File::create(&path).map_err(|e| Error::io(&path, e))?;
            self.data = Some(
                ArrowWriter::try_new(file, schema, Some(props())).map_err(|e| perr(&path, e))?,
            );
        }
        let w = self.data.as_mut().expect("opened above");
        w.write(&batch).map_err(|e| perr(&path, e))?;
        w.flush().map_err(|e| perr(&path, e))?;

        // Episode statistics (as lerobot's compute_episode_stats).
        let mut stats = Vec::new();
        if sd > 0 {
            stats.push((
                "observation.state".to_string(),
                Stats::of_rows(&self.states[a * sd..b * sd], sd),
                false,
            ));
        }
        if ad > 0 {
            stats.push((
                "action".to_string(),
                Stats::of_rows(&self.actions[a * ad..b * ad], ad),
                false,
            ));
        }
        for c in &mut self.cameras {
            stats.push((c.key.clone(), c.ep_hist.stats(), true));
            c.hist.merge(&c.ep_hist);
            c.ep_hist = ImageHist::new();
        }
        let index: Vec<f64> = (a..b).map(|i| i as f64).collect();
        for (name, v) in [
            ("timestamp", &self.timestamps[a..b]),
            ("frame_index", &self.frame_index[a..b]),
            ("episode_index", &self.episode_index[a..b]),
            ("index", &index[..]),
            ("task_index", &self.task_index[a..b]),
        ] {
            stats.push((name.to_string(), Stats::of_rows(v, 1), false));
        }
        let from_frames = a as f64 / self.fps;
        let video_times = match self.storage {
            ImageStorage::Video => vec![(from_frames, b as f64 / self.fps); self.cameras.len()],
            ImageStorage::Parquet => Vec::new(),
        };
        self.episodes.push(EpisodeOut {
            index: ep,
            length: b - a,
            tasks: std::mem::take(&mut self.ep_tasks),
            from_index: a,
            video_times,
            stats,
        });
        self.ep_start = b;
        Ok(())
    }

    /// Writes the metadata and closes every file (an open episode with frames is ended first).
    /// Returns the dataset root.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.frames() > self.ep_start {
            self.end_episode()?;
        }
        if self.episodes.is_empty() {
            return Err(Error::Input(format!(
                "{}: no episode was written",
                self.root.display()
            )));
        }
        let data_path = self.data_path();
        if let Some(w) = self.data.take() {
            w.close().map_err(|e| perr(&data_path, e))?;
        }
        let mut video_info = Vec::new();
        for c in &mut self.cameras {
            if let Some(enc) = c.encoder.take() {
                let path = self.root.join(
                    VIDEO_PATH
                        .replace("{video_key}", &c.key)
                        .replace("{chunk_index:03d}", "000")
                        .replace("{file_index:03d}", "000"),
                );
                enc.finish()?;
                video_info.push(Some(video::probe(&path)?));
            } else {
                video_info.push(None);
            }
        }
        self.write_tasks()?;
        self.write_episodes()?;
        self.write_stats()?;
        self.write_info(&video_info)?;
        Ok(self.root)
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.root.join("meta/tasks.parquet");
        // What pyarrow writes for `DataFrame({"task_index": ...}, index=Index(tasks, name="task"))`,
        // so that pandas (lerobot's load_tasks) restores `task` as the index. pyarrow takes the
        // schema metadata from ARROW:schema; the plain key-value copy is for other readers.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "pyarrow", "version": "17.0.0"},
            "pandas_version": "2.2.3"
        })
        .to_string();
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ],
            HashMap::from([("pandas".to_string(), pandas.clone())]),
        ));
        let batch = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
                Arc::new(StringArray::from_iter_values(self.tasks.iter())),
            ],
        )
        .map_err(|e| perr(&path, e))?;
        write_parquet(
            &path,
            &batch,
            Some(KeyValue::new("pandas".to_string(), pandas)),
        )
    }

    fn write_episodes(&self) -> Result<()> {
        let path = self.root.join(EPISODES_PATH);
        let n = self.episodes.len();
        let mut fields: Vec<Field> = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let int_col =
            |fields: &mut Vec<Field>, cols: &mut Vec<ArrayRef>, name: &str, v: Vec<i64>| {
                fields.push(Field::new(name, DataType::Int64, true));
                cols.push(Arc::new(Int64Array::from(v)));
            };
        let eps = &self.episodes;
        int_col(
            &mut fields,
            &mut cols,
            "episode_index",
            eps.iter().map(|e| e.index as i64).collect(),
        );
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in eps {
            for t in &e.tasks {
                tasks.values().append_value(t);
            }
            tasks.append(true);
        }
        let tasks = tasks.finish();
        fields.push(Field::new("tasks", tasks.data_type().clone(), true));
        cols.push(Arc::new(tasks));
        int_col(
            &mut fields,
            &mut cols,
            "length",
            eps.iter().map(|e| e.length as i64).collect(),
        );
        int_col(&mut fields, &mut cols, "data/chunk_index", vec![0; n]);
        int_col(&mut fields, &mut cols, "data/file_index", vec![0; n]);
        int_col(
            &mut fields,
            &mut cols,
            "dataset_from_index",
            eps.iter().map(|e| e.from_index as i64).collect(),
        );
        int_col(
            &mut fields,
            &mut cols,
            "dataset_to_index",
            eps.iter()
                .map(|e| (e.from_index + e.length) as i64)
                .collect(),
        );
        if self.storage == ImageStorage::Video {
            for (ci, c) in self.cameras.iter().enumerate() {
                int_col(
                    &mut fields,
                    &mut cols,
                    &format!("videos/{}/chunk_index", c.key),
                    vec![0; n],
                );
                int_col(
                    &mut fields,
                    &mut cols,
                    &format!("videos/{}/file_index", c.key),
                    vec![0; n],
                );
                for (k, name) in ["from_timestamp", "to_timestamp"].iter().enumerate() {
                    let v: Vec<f64> = eps
                        .iter()
                        .map(|e| {
                            if k == 0 {
                                e.video_times[ci].0
                            } else {
                                e.video_times[ci].1
                            }
                        })
                        .collect();
                    fields.push(Field::new(
                        format!("videos/{}/{name}", c.key),
                        DataType::Float64,
                        true,
                    ));
                    cols.push(Arc::new(Float64Array::from(v)));
                }
            }
        }
        // stats/{feature}/{stat}: list<double> (images: list<list<list<double>>> of [3][1][1]),
        // count: list<int64>.
        let n_feats = eps[0].stats.len();
        for f in 0..n_feats {
            let (name, _, image) = &eps[0].stats[f];
            let names: Vec<&str> = eps[0].stats[f].1.named().iter().map(|(s, _)| *s).collect();
            for (si, stat) in names.iter().enumerate() {
                let col: ArrayRef = if *image {
                    let mut b =
                        ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                    for e in eps {
                        for &x in e.stats[f].1.named()[si].1 {
                            b.values().values().values().append_value(x);
                            b.values().values().append(true);
                            b.values().append(true);
                        }
                        b.append(true);
                    }
                    Arc::new(b.finish())
                } else {
                    let mut b = ListBuilder::new(Float64Builder::new());
                    for e in eps {
                        for &x in e.stats[f].1.named()[si].1 {
                            b.values().append_value(x);
                        }
                        b.append(true);
                    }
                    Arc::new(b.finish())
                };
                fields.push(Field::new(
                    format!("stats/{name}/{stat}"),
                    col.data_type().clone(),
                    true,
                ));
                cols.push(col);
            }
            let mut b = ListBuilder::new(Int64Builder::new());
            for e in eps {
                b.values().append_value(e.stats[f].1.count as i64);
                b.append(true);
            }
            let col = b.finish();
            fields.push(Field::new(
                format!("stats/{name}/count"),
                col.data_type().clone(),
                true,
            ));
            cols.push(Arc::new(col));
        }
        int_col(
            &mut fields,
            &mut cols,
            "meta/episodes/chunk_index",
            vec![0; n],
        );
        int_col(
            &mut fields,
            &mut cols,
            "meta/episodes/file_index",
            vec![0; n],
        );
        let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
            .map_err(|e| perr(&path, e))?;
        write_parquet(&path, &batch, None)
    }

    fn write_stats(&self) -> Result<()> {
        let mut m = serde_json::Map::new();
        let (sd, ad) = (self.state_dim, self.action_dim);
        if sd > 0 {
            m.insert(
                "observation.state".into(),
                Stats::of_rows(&self.states, sd).to_json(false),
            );
        }
        if ad > 0 {
            m.insert(
                "action".into(),
                Stats::of_rows(&self.actions, ad).to_json(false),
            );
        }
        for c in &self.cameras {
            m.insert(c.key.clone(), c.hist.stats().to_json(true));
        }
        let index: Vec<f64> = (0..self.frames()).map(|i| i as f64).collect();
        for (name, v) in [
            ("timestamp", &self.timestamps),
            ("frame_index", &self.frame_index),
            ("episode_index", &self.episode_index),
            ("index", &index),
            ("task_index", &self.task_index),
        ] {
            m.insert(name.into(), Stats::of_rows(v, 1).to_json(false));
        }
        pretty_json(&Value::Object(m), &self.root.join("meta/stats.json"))
    }

    fn write_info(&self, video_info: &[Option<video::VideoInfo>]) -> Result<()> {
        let fps_json = if self.fps.fract() == 0.0 {
            json!(self.fps as i64)
        } else {
            json!(self.fps)
        };
        let vec_feature = |dim: usize, prefix: &str| {
            json!({
                "dtype": "float32",
                "shape": [dim],
                "names": (0..dim).map(|i| format!("{prefix}_{i}")).collect::<Vec<_>>(),
            })
        };
        let mut features: Vec<(String, Value)> = Vec::new();
        if self.state_dim > 0 {
            features.push((
                "observation.state".into(),
                vec_feature(self.state_dim, "state"),
            ));
        }
        if self.action_dim > 0 {
            features.push(("action".into(), vec_feature(self.action_dim, "action")));
        }
        for (c, vi) in self.cameras.iter().zip(video_info) {
            let mut f = json!({
                "dtype": if self.storage == ImageStorage::Video { "video" } else { "image" },
                "shape": [c.height, c.width, 3],
                "names": ["height", "width", "channels"],
            });
            if let Some(vi) = vi {
                f["info"] = json!({
                    "video.height": vi.height,
                    "video.width": vi.width,
                    "video.codec": vi.codec,
                    "video.pix_fmt": vi.pix_fmt,
                    "video.is_depth_map": false,
                    "video.fps": fps_json,
                    "video.channels": 3,
                    "has_audio": false,
                });
            }
            features.push((c.key.clone(), f));
        }
        for (k, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ] {
            features.push((
                k.into(),
                json!({"dtype": dtype, "shape": [1], "names": null}),
            ));
        }
        let info = InfoJson {
            codebase_version: "v3.0",
            robot_type: &self.robot_type,
            total_episodes: self.episodes.len(),
            total_frames: self.frames(),
            total_tasks: self.tasks.len(),
            chunks_size: 1000,
            data_files_size_in_mb: 100,
            video_files_size_in_mb: 200,
            fps: fps_json.clone(),
            splits: BTreeMap::from([("train", format!("0:{}", self.episodes.len()))]),
            data_path: DATA_PATH,
            video_path: (self.storage == ImageStorage::Video && !self.cameras.is_empty())
                .then_some(VIDEO_PATH),
            features: Ordered(&features),
        };
        pretty_json(&info, &self.root.join("meta/info.json"))
    }
}
