//! LeRobot dataset reader: codebase v3.0 and v2.1, frames from parquet, images from mp4 (shared
//! v3.0 files or per-episode v2.1 files) or from parquet (HF `Image` structs of PNG/JPEG bytes).
//!
//! Layouts (see `/work/shared/notes/data-and-eval.md` and lerobot's `datasets/utils.py`):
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

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection};
use parquet::arrow::ProjectionMask;
use serde_json::Value;

use crate::video::{self, Image};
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

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CameraKind {
    Video,
    Image,
}

#[derive(Debug, Clone)]
struct Camera {
    key: String,
    kind: CameraKind,
}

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

/// An image/video feature holding depth: one channel, or lerobot's `video.is_depth_map`.
fn is_depth_feature(f: &Value) -> bool {
    matches!(f["dtype"].as_str(), Some("image" | "video"))
        && (f["shape"]
            .as_array()
            .and_then(|s| s.last())
            .and_then(Value::as_u64)
            == Some(1)
            || f["info"]["video.is_depth_map"].as_bool() == Some(true))
}

/// Decoded frames of one (episode, camera); `bytes` holds the encoded images of parquet cameras.
struct Segment {
    episode: usize,
    camera: usize,
    frames: Vec<Option<Image>>,
    bytes: Option<Vec<Vec<u8>>>,
}

struct SegmentCache {
    capacity: usize,
    /// Most recently used first.
    segments: VecDeque<Segment>,
}

impl SegmentCache {
    fn position(&self, episode: usize, camera: usize) -> Option<usize> {
        self.segments
            .iter()
            .position(|s| s.episode == episode && s.camera == camera)
    }

    /// Moves the segment to the front (creating it) and returns it.
    fn touch(&mut self, episode: usize, camera: usize, len: usize) -> &mut Segment {
        let seg = match self.position(episode, camera) {
            Some(i) => self.segments.remove(i).expect("index from position"),
            None => Segment {
                episode,
                camera,
                frames: vec![None; len],
                bytes: None,
            },
        };
        self.segments.push_front(seg);
        while self.segments.len() > self.capacity.max(1) {
            self.segments.pop_back();
        }
        &mut self.segments[0]
    }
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

const STATE: &str = "observation.state";
const ACTION: &str = "action";

fn fmt_err(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Format(format!("{}: {what}", path.display()))
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| fmt_err(path, format!("invalid JSON: {e}")))
}

fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| fmt_err(path, format!("line {}: invalid JSON: {e}", i + 1)))
        })
        .collect()
}

/// The keys of info.json's `features` object in file order (serde_json's map is sorted).
fn feature_order(text: &str) -> Vec<String> {
    use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};
    struct Keys(Vec<String>);
    impl<'de> serde::Deserialize<'de> for Keys {
        fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
            struct V;
            impl<'de> Visitor<'de> for V {
                type Value = Keys;
                fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                    f.write_str("an object")
                }
                fn visit_map<A: MapAccess<'de>>(
                    self,
                    mut m: A,
                ) -> std::result::Result<Keys, A::Error> {
                    let mut keys = Vec::new();
                    while let Some(k) = m.next_key::<String>()? {
                        m.next_value::<IgnoredAny>()?;
                        keys.push(k);
                    }
                    Ok(Keys(keys))
                }
            }
            d.deserialize_map(V)
        }
    }
    #[derive(serde::Deserialize)]
    struct Info {
        features: Option<Keys>,
    }
    serde_json::from_str::<Info>(text)
        .ok()
        .and_then(|i| i.features)
        .map(|k| k.0)
        .unwrap_or_default()
}

/// Python `str.format` for LeRobot's path templates: `{name}` and `{name:03d}`.
pub(crate) fn format_template(template: &str, values: &[(&str, TemplateValue)]) -> Result<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| Error::Format(format!("path template {template:?}: unclosed '{{'")))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| {
                Error::Format(format!(
                    "path template {template:?}: unknown field {{{name}}}"
                ))
            })?;
        match value {
            TemplateValue::Str(s) => out.push_str(s),
            TemplateValue::Int(i) => {
                let width: usize = spec
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{i:0width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

pub(crate) enum TemplateValue<'a> {
    Str(&'a str),
    Int(i64),
}

// ---------------------------------------------------------------------------------------------
// Parquet / Arrow helpers

/// Reads the named top-level columns (those present; all when `columns` is `None`) of a parquet
/// file, optionally only the selected rows.
pub(crate) fn read_parquet(
    path: &Path,
    columns: Option<&[&str]>,
    selection: Option<RowSelection>,
) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| fmt_err(path, format!("not a readable parquet file: {e}")))?;
    let builder = match columns {
        Some(cols) => {
            let roots: Vec<usize> = builder
                .schema()
                .fields()
                .iter()
                .enumerate()
                .filter(|(_, f)| cols.contains(&f.name().as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            builder.with_projection(mask)
        }
        None => builder,
    };
    let builder = match selection {
        Some(sel) => builder.with_row_selection(sel),
        None => builder,
    };
    let reader = builder
        .with_batch_size(8192)
        .build()
        .map_err(|e| fmt_err(path, format!("cannot read parquet: {e}")))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| fmt_err(path, format!("cannot read parquet: {e}")))
}

/// Context for column errors: file, column, first row of the batch.
pub(crate) struct Col<'a> {
    pub path: &'a Path,
    pub column: &'a str,
    pub row0: usize,
}

pub(crate) fn col<'a>(path: &'a Path, column: &'a str, row0: usize) -> Col<'a> {
    Col { path, column, row0 }
}

impl Col<'_> {
    fn err(&self, what: impl std::fmt::Display) -> Error {
        Error::Format(format!(
            "{}: column {:?}: {what}",
            self.path.display(),
            self.column
        ))
    }
    fn row_err(&self, row: usize, what: impl std::fmt::Display) -> Error {
        Error::Format(format!(
            "{}: column {:?}, row {}: {what}",
            self.path.display(),
            self.column,
            self.row0 + row
        ))
    }
}

fn no_nulls(a: &dyn Array, c: &Col) -> Result<()> {
    if a.null_count() > 0 {
        let row = (0..a.len()).find(|&i| a.is_null(i)).unwrap_or(0);
        return Err(c.row_err(row, "null value"));
    }
    Ok(())
}

/// Integer column values (any integer type).
pub(crate) fn ints(a: &dyn Array, c: &Col) -> Result<Vec<i64>> {
    no_nulls(a, c)?;
    macro_rules! prim {
        ($t:ty) => {
            a.as_primitive::<$t>()
                .values()
                .iter()
                .map(|&v| v as i64)
                .collect()
        };
    }
    Ok(match a.data_type() {
        DataType::Int64 => a.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int16 => prim!(Int16Type),
        DataType::Int8 => prim!(Int8Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt8 => prim!(UInt8Type),
        t => return Err(c.err(format!("expected integers, found {t}"))),
    })
}

/// Float column values (float or integer types).
pub(crate) fn floats(a: &dyn Array, c: &Col) -> Result<Vec<f64>> {
    no_nulls(a, c)?;
    Ok(match a.data_type() {
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        t if t.is_integer() => ints(a, c)?.into_iter().map(|v| v as f64).collect(),
        t => return Err(c.err(format!("expected numbers, found {t}"))),
    })
}

fn float_values_f32(a: &dyn Array, c: &Col) -> Result<Vec<f32>> {
    Ok(match a.data_type() {
        DataType::Float32 => a.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => a
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect(),
        t => return Err(c.err(format!("expected float32/float64 values, found {t}"))),
    })
}

/// A vector column (FixedSizeList / List / LargeList of Float32 or Float64; a plain float column
/// when `dim == 1`) as `len × dim` row-major values; every row must hold `dim` values.
pub(crate) fn vectors(a: &dyn Array, dim: usize, c: &Col) -> Result<Vec<f32>> {
    no_nulls(a, c)?;
    let n = a.len();
    let check_len = |row: usize, len: usize| -> Result<()> {
        if len != dim {
            return Err(c.row_err(
                row,
                format!("has {len} values, meta/info.json gives shape [{dim}]"),
            ));
        }
        Ok(())
    };
    match a.data_type() {
        DataType::FixedSizeList(_, size) => {
            let l = a.as_fixed_size_list();
            check_len(0, *size as usize)?;
            let values = l.values();
            if values.null_count() > 0 {
                return Err(c.err("null values inside the lists"));
            }
            let all = float_values_f32(values.as_ref(), c)?;
            let off = l.offset() * dim;
            Ok(all[off..off + n * dim].to_vec())
        }
        DataType::List(_) | DataType::LargeList(_) => {
            let (offsets, values): (Vec<usize>, _) = match a.data_type() {
                DataType::List(_) => {
                    let l = a.as_list::<i32>();
                    (
                        l.value_offsets().iter().map(|&o| o as usize).collect(),
                        l.values().clone(),
                    )
                }
                _ => {
                    let l = a.as_list::<i64>();
                    (
                        l.value_offsets().iter().map(|&o| o as usize).collect(),
                        l.values().clone(),
                    )
                }
            };
            if values.null_count() > 0 {
                return Err(c.err("null values inside the lists"));
            }
            let all = float_values_f32(values.as_ref(), c)?;
            let mut out = Vec::with_capacity(n * dim);
            for r in 0..n {
                let (s, e) = (offsets[r], offsets[r + 1]);
                check_len(r, e - s)?;
                out.extend_from_slice(&all[s..e]);
            }
            Ok(out)
        }
        DataType::Float32 | DataType::Float64 => {
            if dim != 1 {
                return Err(c.err(format!(
                    "is a scalar column but meta/info.json gives shape [{dim}]"
                )));
            }
            float_values_f32(a, c)
        }
        t => Err(c.err(format!("expected a list of floats, found {t}"))),
    }
}

fn string_at(a: &dyn Array, i: usize) -> Option<String> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Utf8 => Some(a.as_string::<i32>().value(i).to_string()),
        DataType::LargeUtf8 => Some(a.as_string::<i64>().value(i).to_string()),
        DataType::Utf8View => Some(a.as_string_view().value(i).to_string()),
        DataType::Dictionary(_, _) => {
            let d = a.as_any_dictionary();
            let key = d.normalized_keys()[i];
            string_at(d.values().as_ref(), key)
        }
        _ => None,
    }
}

pub(crate) fn is_string(t: &DataType) -> bool {
    match t {
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => true,
        DataType::Dictionary(_, v) => is_string(v),
        _ => false,
    }
}

/// A string column.
pub(crate) fn strings(a: &dyn Array, c: &Col) -> Result<Vec<String>> {
    if !is_string(a.data_type()) {
        return Err(c.err(format!("expected strings, found {}", a.data_type())));
    }
    (0..a.len())
        .map(|i| string_at(a, i).ok_or_else(|| c.row_err(i, "null value")))
        .collect()
}

/// A list-of-strings column (a plain string column gives one-element lists).
pub(crate) fn string_lists(a: &dyn Array, c: &Col) -> Result<Vec<Vec<String>>> {
    let list = |values: &dyn Array, s: usize, e: usize| -> Result<Vec<String>> {
        (s..e)
            .map(|j| string_at(values, j).ok_or_else(|| c.err("null string inside a list")))
            .collect()
    };
    match a.data_type() {
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let o = l.value_offsets();
            (0..a.len())
                .map(|i| list(l.values().as_ref(), o[i] as usize, o[i + 1] as usize))
                .collect()
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let o = l.value_offsets();
            (0..a.len())
                .map(|i| list(l.values().as_ref(), o[i] as usize, o[i + 1] as usize))
                .collect()
        }
        t if is_string(t) => Ok(strings(a, c)?.into_iter().map(|s| vec![s]).collect()),
        t => Err(c.err(format!("expected a list of strings, found {t}"))),
    }
}

fn binary_at(a: &dyn Array, i: usize) -> Option<Vec<u8>> {
    if a.is_null(i) {
        return None;
    }
    match a.data_type() {
        DataType::Binary => Some(a.as_binary::<i32>().value(i).to_vec()),
        DataType::LargeBinary => Some(a.as_binary::<i64>().value(i).to_vec()),
        DataType::BinaryView => Some(a.as_binary_view().value(i).to_vec()),
        _ => None,
    }
}

fn column<'b>(batch: &'b RecordBatch, path: &Path, name: &str) -> Result<&'b dyn Array> {
    batch
        .column_by_name(name)
        .map(|a| a.as_ref())
        .ok_or_else(|| fmt_err(path, format!("missing column {name:?}")))
}

// ---------------------------------------------------------------------------------------------

fn feature_dim(info: &Value, info_path: &Path, key: &str) -> Result<usize> {
    let Some(f) = info["features"].get(key) else {
        return Ok(0);
    };
    let shape = f["shape"].as_array().ok_or_else(|| {
        fmt_err(
            info_path,
            format!("features.{key}.shape is missing or not a list"),
        )
    })?;
    shape.iter().try_fold(1usize, |acc, d| {
        d.as_u64().map(|d| acc * d as usize).ok_or_else(|| {
            fmt_err(
                info_path,
                format!("features.{key}.shape has a non-integer {d}"),
            )
        })
    })
}

/// Episode rows before the frames are attached.
struct RawEpisode {
    index: usize,
    length: usize,
    tasks: Vec<String>,
    dataset_from_index: Option<usize>,
    data_file: PathBuf,
    videos: Vec<Option<VideoSegment>>,
}

impl LeRobotDataset {
    /// Opens the dataset at `root` (the folder holding `meta/`, `data/`, `videos/`).
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        if !info_path.is_file() {
            return Err(fmt_err(
                &info_path,
                "missing: not a LeRobot dataset root (expected meta/info.json)",
            ));
        }
        let info_text =
            std::fs::read_to_string(&info_path).map_err(|e| Error::io(&info_path, e))?;
        let info: Value = serde_json::from_str(&info_text)
            .map_err(|e| fmt_err(&info_path, format!("invalid JSON: {e}")))?;
        let version = info["codebase_version"]
            .as_str()
            .ok_or_else(|| fmt_err(&info_path, "no codebase_version string"))?
            .to_string();
        let v3 = match version.as_str() {
            "v3.0" => true,
            "v2.1" => false,
            v if v.starts_with("v2.0") || v.starts_with("v1.") => {
                return Err(fmt_err(
                    &info_path,
                    format!(
                        "codebase_version {v:?} is not supported (v3.0 and v2.1 are); convert it with lerobot's \
                         convert_dataset_v20_to_v21 (and v21_to_v30)"
                    ),
                ))
            }
            v => {
                return Err(fmt_err(
                    &info_path,
                    format!("unknown codebase_version {v:?} (v3.0 and v2.1 are supported)"),
                ))
            }
        };
        let fps = info["fps"].as_f64().filter(|f| *f > 0.0).ok_or_else(|| {
            fmt_err(
                &info_path,
                format!("fps is missing or not positive: {}", info["fps"]),
            )
        })?;
        let features = info["features"]
            .as_object()
            .ok_or_else(|| fmt_err(&info_path, "no features object"))?;
        let mut order = feature_order(&info_text);
        if order.len() != features.len() {
            order = features.keys().cloned().collect();
        }
        // Depth maps are not RGB camera views (`LeRobotDataset::episode_depths` reads them).
        let depth_keys: Vec<String> = order
            .iter()
            .filter(|k| is_depth_feature(&features[k.as_str()]))
            .cloned()
            .collect();
        let cameras: Vec<Camera> = order
            .iter()
            .filter(|k| !is_depth_feature(&features[k.as_str()]))
            .filter_map(|k| match features[k]["dtype"].as_str() {
                Some("video") => Some(Camera {
                    key: k.clone(),
                    kind: CameraKind::Video,
                }),
                Some("image") => Some(Camera {
                    key: k.clone(),
                    kind: CameraKind::Image,
                }),
                _ => None,
            })
            .collect();
        let state_dim = feature_dim(&info, &info_path, STATE)?;
        let action_dim = feature_dim(&info, &info_path, ACTION)?;
        let chunks_size = info["chunks_size"].as_u64().unwrap_or(1000).max(1) as i64;
        let data_tpl = info["data_path"]
            .as_str()
            .ok_or_else(|| fmt_err(&info_path, "no data_path template"))?
            .to_string();
        let video_tpl = info["video_path"].as_str().map(str::to_string);
        if cameras.iter().any(|c| c.kind == CameraKind::Video) && video_tpl.is_none() {
            return Err(fmt_err(
                &info_path,
                "video features but no video_path template",
            ));
        }

        let tasks = if v3 {
            load_tasks_v3(&root)?
        } else {
            load_tasks_jsonl(&root.join("meta/tasks.jsonl"))?
        };
        let raw = if v3 {
            load_episodes_v3(&root, &data_tpl, video_tpl.as_deref(), &cameras)?
        } else {
            load_episodes_v21(
                &root,
                &data_tpl,
                video_tpl.as_deref(),
                &cameras,
                chunks_size,
                fps,
            )?
        };
        for ep in &raw {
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

        let mut ds = LeRobotDataset {
            camera_keys: cameras.iter().map(|c| c.key.clone()).collect(),
            depth_keys,
            cache: Mutex::new(SegmentCache {
                capacity: 4 * cameras.len().max(1),
                segments: VecDeque::new(),
            }),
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
        };
        ds.load_frames(raw)?;
        let stats_path = ds.root.join("meta/stats.json");
        if stats_path.is_file() {
            ds.stats = Some(read_json(&stats_path)?);
        }
        let check_total = |key: &str, have: usize| -> Result<()> {
            match ds.info[key].as_u64() {
                Some(n) if n as usize != have => Err(fmt_err(
                    &info_path,
                    format!("{key} is {n} but the dataset holds {have}"),
                )),
                _ => Ok(()),
            }
        };
        check_total("total_episodes", ds.episodes.len())?;
        check_total("total_frames", ds.timestamps.len())?;
        Ok(ds)
    }

    /// Reads every data file's frame columns, orders the frames by (episode, frame_index) and
    /// attaches them to the episodes.
    fn load_frames(&mut self, raw: Vec<RawEpisode>) -> Result<()> {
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

    /// How many (episode, camera) segments of decoded frames stay cached (default: 4 episodes'
    /// worth, i.e. 4 × the number of cameras). A 256×256 frame is 192 KiB.
    pub fn set_cache_segments(&self, segments: usize) {
        let mut c = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        c.capacity = segments.max(1);
        while c.segments.len() > c.capacity {
            c.segments.pop_back();
        }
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

    fn camera(&self, key: &str) -> Result<usize> {
        self.camera_keys
            .iter()
            .position(|k| k == key)
            .ok_or_else(|| {
                Error::Input(format!(
                    "no camera {key:?} in {} (cameras: {:?})",
                    self.root.display(),
                    self.camera_keys
                ))
            })
    }

    /// One RGB uint8 HWC frame per camera key (in [`camera_keys`](Self::camera_keys) order) at
    /// frame t of the episode.
    pub fn images(&self, episode: usize, t: usize) -> Result<Vec<Image>> {
        self.row(episode, t)?;
        (0..self.cameras.len())
            .map(|c| self.frame(episode, c, t))
            .collect()
    }

    /// Frame `t` of one camera.
    pub fn image(&self, episode: usize, key: &str, t: usize) -> Result<Image> {
        self.row(episode, t)?;
        self.frame(episode, self.camera(key)?, t)
    }

    /// Every frame of one camera of one episode (decodes the episode's video segment once).
    pub fn episode_images(&self, episode: usize, key: &str) -> Result<Vec<Image>> {
        let cam = self.camera(key)?;
        let len = self.episodes.get(episode).map(|e| e.length).unwrap_or(0);
        if len == 0 {
            self.row(episode, 0)?;
        }
        // Already complete in the cache?
        {
            let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(i) = cache.position(episode, cam) {
                if cache.segments[i].frames.iter().all(Option::is_some) {
                    let seg = cache.touch(episode, cam, len);
                    return Ok(seg
                        .frames
                        .iter()
                        .map(|f| f.clone().expect("checked"))
                        .collect());
                }
            }
        }
        let frames: Vec<Image> = match self.cameras[cam].kind {
            CameraKind::Video => {
                let (path, times, tol) = self.segment_times(episode, cam)?;
                video::decode_frames(&path, &times, tol)?
            }
            CameraKind::Image => {
                let bytes = self.column_bytes(episode, &self.cameras[cam].key)?;
                let ep = &self.episodes[episode];
                bytes
                    .iter()
                    .enumerate()
                    .map(|(t, b)| Image::decode(b, &self.image_what(ep, cam, t)))
                    .collect::<Result<_>>()?
            }
        };
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        let seg = cache.touch(episode, cam, len);
        seg.frames = frames.iter().cloned().map(Some).collect();
        Ok(frames)
    }

    fn image_what(&self, ep: &EpisodeMeta, cam: usize, t: usize) -> String {
        let r = ep.first_row + t;
        let file = self
            .src_file
            .get(r)
            .and_then(|&f| self.data_files.get(f as usize))
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        format!(
            "{file}: column {:?}, row {} (episode {}, frame {t})",
            self.cameras[cam].key,
            self.src_row.get(r).copied().unwrap_or(0),
            ep.index
        )
    }

    /// The mp4, the wanted presentation time of every frame of the episode and the tolerance.
    fn segment_times(&self, episode: usize, cam: usize) -> Result<(PathBuf, Vec<f64>, f64)> {
        let ep = &self.episodes[episode];
        let seg = ep.videos[cam].as_ref().ok_or_else(|| {
            Error::Format(format!(
                "episode {} has no video segment for {:?}",
                ep.index, self.cameras[cam].key
            ))
        })?;
        let times = self.timestamps[ep.first_row..ep.first_row + ep.length]
            .iter()
            .map(|t| seg.from_timestamp + t)
            .collect();
        Ok((seg.path.clone(), times, 0.5 / self.fps))
    }

    fn frame(&self, episode: usize, cam: usize, t: usize) -> Result<Image> {
        let len = self.episodes[episode].length;
        {
            let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(i) = cache.position(episode, cam) {
                let seg = &cache.segments[i];
                if seg.frames[t].is_some() || seg.bytes.is_some() {
                    let seg = cache.touch(episode, cam, len);
                    if let Some(img) = &seg.frames[t] {
                        return Ok(img.clone());
                    }
                    let bytes = seg.bytes.as_ref().expect("checked")[t].clone();
                    drop(cache);
                    return self.decode_cached_bytes(episode, cam, t, &bytes);
                }
            }
        }
        match self.cameras[cam].kind {
            CameraKind::Video => {
                let (path, times, tol) = self.segment_times(episode, cam)?;
                let decoded = video::decode_times(&path, &times, tol, Some(t))?;
                let img = decoded[t]
                    .clone()
                    .ok_or_else(|| video::missing_frame(&path, times[t], tol))?;
                let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
                let seg = cache.touch(episode, cam, len);
                for (slot, d) in seg.frames.iter_mut().zip(decoded) {
                    if slot.is_none() {
                        *slot = d;
                    }
                }
                Ok(img)
            }
            CameraKind::Image => {
                let bytes = self.column_bytes(episode, &self.cameras[cam].key)?;
                let b = bytes[t].clone();
                {
                    let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
                    cache.touch(episode, cam, len).bytes = Some(bytes);
                }
                self.decode_cached_bytes(episode, cam, t, &b)
            }
        }
    }

    fn decode_cached_bytes(
        &self,
        episode: usize,
        cam: usize,
        t: usize,
        bytes: &[u8],
    ) -> Result<Image> {
        let img = Image::decode(bytes, &self.image_what(&self.episodes[episode], cam, t))?;
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(i) = cache.position(episode, cam) {
            cache.segments[i].frames[t] = Some(img.clone());
        }
        Ok(img)
    }

    /// The encoded image bytes of every frame of parquet image column `key` for one episode.
    fn column_bytes(&self, episode: usize, key: &str) -> Result<Vec<Vec<u8>>> {
        self.column_bytes_of(episode, key, 0..self.episodes[episode].length)
    }

    /// [`Self::column_bytes`] of the episode's `frames` only (the parquet reads just those
    /// rows), in frame order.
    fn column_bytes_of(
        &self,
        episode: usize,
        key: &str,
        frames: std::ops::Range<usize>,
    ) -> Result<Vec<Vec<u8>>> {
        let ep = &self.episodes[episode];
        let first = frames.start;
        let mut out: Vec<Option<Vec<u8>>> = vec![None; frames.len()];
        // Frames grouped by source file, rows ascending.
        let mut by_file: BTreeMap<u32, Vec<(u32, usize)>> = BTreeMap::new();
        for t in frames {
            let r = ep.first_row + t;
            by_file
                .entry(self.src_file[r])
                .or_default()
                .push((self.src_row[r], t - first));
        }
        for (f, mut rows) in by_file {
            rows.sort_unstable();
            let path = &self.data_files[f as usize];
            let total = parquet_rows(path)?;
            let mut ranges: Vec<std::ops::Range<usize>> = Vec::new();
            for &(r, _) in &rows {
                let r = r as usize;
                match ranges.last_mut() {
                    Some(last) if last.end == r => last.end = r + 1,
                    _ => ranges.push(r..r + 1),
                }
            }
            let sel = RowSelection::from_consecutive_ranges(ranges.into_iter(), total);
            let batches = read_parquet(path, Some(&[key]), Some(sel))?;
            let mut k = 0usize;
            for b in &batches {
                let a = column(b, path, key)?;
                for i in 0..b.num_rows() {
                    let (row, t) = rows[k];
                    let what = || format!("{}: column {key:?}, row {row}", path.display());
                    out[t] = Some(self.image_bytes(a, i, &what)?);
                    k += 1;
                }
            }
            if k != rows.len() {
                return Err(fmt_err(
                    path,
                    format!(
                        "column {key:?}: read {k} rows of the {} selected",
                        rows.len()
                    ),
                ));
            }
        }
        Ok(out
            .into_iter()
            .map(|b| b.expect("every frame has a row"))
            .collect())
    }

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
            Error::Format(format!(
                "{}: {key:?} depth.intrinsics must be a 3x3 array of numbers, got {k}",
                self.root.display()
            ))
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
                return Err(Error::Format(format!(
                    "{}: depth feature {key:?}: depth.unit {other:?}; strata reads \"mm\" or \"m\"",
                    self.root.display()
                )))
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

    /// Bytes of one HF `Image` value (struct {bytes, path}; a plain binary column works too).
    fn image_bytes(&self, a: &dyn Array, i: usize, what: &dyn Fn() -> String) -> Result<Vec<u8>> {
        if a.is_null(i) {
            return Err(Error::Format(format!("{}: null image", what())));
        }
        if let Some(b) = binary_at(a, i) {
            return Ok(b);
        }
        let Some(s) = a.as_struct_opt() else {
            return Err(Error::Format(format!(
                "{}: expected an image struct {{bytes, path}}, found {}",
                what(),
                a.data_type()
            )));
        };
        if let Some(b) = s
            .column_by_name("bytes")
            .and_then(|c| binary_at(c.as_ref(), i))
        {
            return Ok(b);
        }
        if let Some(p) = s
            .column_by_name("path")
            .and_then(|c| string_at(c.as_ref(), i))
        {
            let p = PathBuf::from(p);
            let p = if p.is_absolute() {
                p
            } else {
                self.root.join(p)
            };
            return std::fs::read(&p).map_err(|e| Error::io(&p, e));
        }
        Err(Error::Format(format!(
            "{}: image with neither bytes nor path",
            what()
        )))
    }
}

fn parquet_rows(path: &Path) -> Result<usize> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| fmt_err(path, format!("not a readable parquet file: {e}")))?;
    Ok(b.metadata().file_metadata().num_rows() as usize)
}

fn tasks_from_pairs(path: &Path, pairs: Vec<(i64, String)>) -> Result<Vec<String>> {
    let n = pairs.len();
    let mut tasks: Vec<Option<String>> = vec![None; n];
    for (i, s) in pairs {
        if i < 0 || i as usize >= n {
            return Err(fmt_err(
                path,
                format!("task_index {i} for {s:?} is out of 0..{n} (indices must be 0..number of tasks)"),
            ));
        }
        if tasks[i as usize].is_some() {
            return Err(fmt_err(path, format!("task_index {i} appears twice")));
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
        let i = v["task_index"]
            .as_i64()
            .ok_or_else(|| fmt_err(path, format!("line {}: no integer task_index", line + 1)))?;
        let s = v["task"]
            .as_str()
            .ok_or_else(|| fmt_err(path, format!("line {}: no task string", line + 1)))?;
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
        return Err(fmt_err(&path, "missing (and no meta/tasks.jsonl either)"));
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
                fmt_err(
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
        return Err(fmt_err(
            dir,
            "no episode parquet files (expected chunk-*/file-*.parquet)",
        ));
    }
    Ok(files)
}

fn load_episodes_v3(
    root: &Path,
    data_tpl: &str,
    video_tpl: Option<&str>,
    cameras: &[Camera],
) -> Result<Vec<RawEpisode>> {
    let mut out = Vec::new();
    for path in episode_files(&root.join("meta/episodes"))? {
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
        let col_refs: Vec<&str> = cols.iter().map(String::as_str).collect();
        let mut row0 = 0;
        for b in read_parquet(&path, Some(&col_refs), None)? {
            let get_ints = |name: &str| ints(column(&b, &path, name)?, &col(&path, name, row0));
            let index = get_ints("episode_index")?;
            let length = get_ints("length")?;
            let chunk = get_ints("data/chunk_index")?;
            let file = get_ints("data/file_index")?;
            let from = get_ints("dataset_from_index")?;
            let tasks = string_lists(column(&b, &path, "tasks")?, &col(&path, "tasks", row0))?;
            let mut videos: Vec<Vec<Option<VideoSegment>>> = vec![Vec::new(); b.num_rows()];
            for cam in cameras {
                if cam.kind == CameraKind::Image {
                    videos.iter_mut().for_each(|v| v.push(None));
                    continue;
                }
                let k = &cam.key;
                let vc = get_ints(&format!("videos/{k}/chunk_index"))?;
                let vf = get_ints(&format!("videos/{k}/file_index"))?;
                let name = format!("videos/{k}/from_timestamp");
                let ft = floats(column(&b, &path, &name)?, &col(&path, &name, row0))?;
                let name = format!("videos/{k}/to_timestamp");
                let tt = floats(column(&b, &path, &name)?, &col(&path, &name, row0))?;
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
            for (r, (tasks, videos)) in tasks.into_iter().zip(videos).enumerate() {
                if index[r] < 0 || length[r] < 0 || from[r] < 0 {
                    return Err(
                        col(&path, "episode_index", row0).row_err(r, "negative index or length")
                    );
                }
                let rel = format_template(
                    data_tpl,
                    &[
                        ("chunk_index", TemplateValue::Int(chunk[r])),
                        ("file_index", TemplateValue::Int(file[r])),
                        ("episode_index", TemplateValue::Int(index[r])),
                    ],
                )?;
                out.push(RawEpisode {
                    index: index[r] as usize,
                    length: length[r] as usize,
                    tasks,
                    dataset_from_index: Some(from[r] as usize),
                    data_file: root.join(rel),
                    videos,
                });
            }
            row0 += b.num_rows();
        }
    }
    out.sort_by_key(|e| e.index);
    check_unique(&root.join("meta/episodes"), &out)?;
    Ok(out)
}

fn check_unique(path: &Path, eps: &[RawEpisode]) -> Result<()> {
    for w in eps.windows(2) {
        if w[0].index == w[1].index {
            return Err(fmt_err(
                path,
                format!("episode_index {} listed twice", w[0].index),
            ));
        }
    }
    Ok(())
}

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
                .ok_or_else(|| fmt_err(&path, format!("line {}: no integer {k}", line + 1)))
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
        fn vals(chunk: i64, index: i64, key: &str) -> [(&'static str, TemplateValue<'_>); 5] {
            [
                ("episode_chunk", TemplateValue::Int(chunk)),
                ("chunk_index", TemplateValue::Int(chunk)),
                ("episode_index", TemplateValue::Int(index)),
                ("file_index", TemplateValue::Int(index)),
                ("video_key", TemplateValue::Str(key)),
            ]
        }
        let data_file = root.join(format_template(data_tpl, &vals(chunk, index, ""))?);
        let mut videos = Vec::new();
        for cam in cameras {
            videos.push(match (cam.kind, video_tpl) {
                (CameraKind::Video, Some(tpl)) => Some(VideoSegment {
                    path: root.join(format_template(tpl, &vals(chunk, index, &cam.key))?),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates() {
        let s = format_template(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                ("video_key", TemplateValue::Str("observation.images.image")),
                ("chunk_index", TemplateValue::Int(2)),
                ("file_index", TemplateValue::Int(17)),
            ],
        )
        .unwrap();
        assert_eq!(s, "videos/observation.images.image/chunk-002/file-017.mp4");
        let s = format_template(
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            &[
                ("episode_chunk", TemplateValue::Int(0)),
                ("episode_index", TemplateValue::Int(42)),
            ],
        )
        .unwrap();
        assert_eq!(s, "data/chunk-000/episode_000042.parquet");
        assert!(format_template("{nope}", &[]).is_err());
    }

    #[test]
    fn feature_key_order() {
        let keys = feature_order(
            r#"{"fps": 10, "features": {"z": {"a": 1}, "a": [1, {"b": 2}], "m": null}}"#,
        );
        assert_eq!(keys, ["z", "a", "m"]);
    }
}
