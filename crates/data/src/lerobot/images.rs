//! Camera frames of a LeRobot dataset (codebase v3.0 and v2.1), read on demand: from mp4 (v3.0's
//! shared files at the episode's `from_timestamp`, or v2.1's per-episode files) or from parquet
//! image columns (HF `Image` structs `{bytes, path}` of PNG/JPEG, or plain binary).
//!
//! The decoded frames of the most recently used (episode, camera) segments stay in a small LRU,
//! [`SegmentCache`]; the encoded bytes of a parquet camera's episode are kept there too, so that
//! frame-by-frame access decodes each image once and reads the parquet once.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;

use arrow_array::cast::AsArray;
use arrow_array::Array;
use parquet::arrow::arrow_reader::RowSelection;

use super::columns::{binary_at, column, parquet_rows, read_parquet, string_at};
use super::meta::CameraKind;
use super::{EpisodeMeta, LeRobotDataset};
use crate::video::{self, Image};
use crate::{Error, Result};

/// Decoded frames of one (episode, camera); `bytes` holds the encoded images of parquet cameras.
struct Segment {
    episode: usize,
    camera: usize,
    frames: Vec<Option<Image>>,
    bytes: Option<Vec<Vec<u8>>>,
}

pub(super) struct SegmentCache {
    capacity: usize,
    /// Most recently used first.
    segments: VecDeque<Segment>,
}

impl SegmentCache {
    /// An empty cache of `capacity` segments.
    pub(super) fn new(capacity: usize) -> Self {
        SegmentCache {
            capacity,
            segments: VecDeque::new(),
        }
    }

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

impl LeRobotDataset {
    /// How many (episode, camera) segments of decoded frames stay cached (default: 4 episodes'
    /// worth, i.e. 4 × the number of cameras). A 256×256 frame is 192 KiB.
    pub fn set_cache_segments(&self, segments: usize) {
        let mut c = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        c.capacity = segments.max(1);
        while c.segments.len() > c.capacity {
            c.segments.pop_back();
        }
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
    pub(super) fn column_bytes(&self, episode: usize, key: &str) -> Result<Vec<Vec<u8>>> {
        self.column_bytes_of(episode, key, 0..self.episodes[episode].length)
    }

    /// [`Self::column_bytes`] of the episode's `frames` only (the parquet reads just those
    /// rows), in frame order.
    pub(super) fn column_bytes_of(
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
                return Err(Error::format(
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
