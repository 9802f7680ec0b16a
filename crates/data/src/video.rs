//! Video decoding and encoding for LeRobot cameras.
//!
//! Decoding ([`probe`], [`decode_frames`], [`decode_all`]): AV1 in mp4 — LeRobot's default
//! camera codec (libsvtav1, yuv420p) — decodes in pure Rust in every build: our ISO-BMFF
//! reader (`video/mp4.rs`) feeds rav1d, the Rust port of dav1d (`video/av1.rs`), and frames are converted to RGB
//! as lerobot's decoders (torchcodec, pyav) get them from FFmpeg's swscale (`video/yuv.rs`: BT.601 for
//! untagged streams, BT.709 when tagged, limited range, chroma replicated over 2×2). Every other
//! codec (H.264, HEVC, MPEG-4 part 2, VP9, ...), other pixel formats (10-bit AV1, 4:4:4) and
//! other containers go through FFmpeg's libraries (ffmpeg-next, `video/av.rs`) behind the optional
//! `ffmpeg` feature; without it such a file is an error naming the file, the codec and the
//! feature. With the feature on, AV1 4:2:0 8-bit still takes the native path, so a dataset
//! decodes to the same pixels in every build ([`decode_all_with`] picks a decoder explicitly,
//! for `strata bench video`).
//!
//! A frame is found by its presentation time (`pts / timescale`, the timestamps pyav /
//! torchcodec report and LeRobot's `from_timestamp` + `timestamp` columns refer to): decoding
//! starts at the sync sample at or before the first wanted time and keeps each decoded frame
//! whose time lies within `tolerance` of a wanted time.
//!
//! Encoding ([`VideoEncoder`]): RGB frames → yuv420p → AV1 (libsvtav1, else libaom-av1, with
//! lerobot's settings: GOP 2, CRF 30, no B-frames) in an mp4 at a constant frame rate, through the
//! `ffmpeg` executable (rawvideo piped to its stdin, as lerobot's own writer feeds pyav) — or,
//! with the `ffmpeg` feature, in process through libavcodec (which may then fall back to libx264
//! / MPEG-4, readable with that feature).
//!
//! Speed and pixel agreement with FFmpeg are measured by `strata bench video` (numbers in the
//! README's Video section). Long GOPs (H.264 default 250) make a cold single-frame access decode
//! up to a whole GOP; the dataset reader keeps every frame decoded on the way, so neighbouring
//! frames are then free.

use std::path::Path;

use crate::{Error, Result};

/// One RGB uint8 picture, row-major height × width × 3 (HWC).
#[derive(Clone, PartialEq, Eq)]
pub struct Image {
    pub height: usize,
    pub width: usize,
    /// RGB bytes, `height * width * 3` of them, HWC order.
    pub data: Vec<u8>,
}

impl std::fmt::Debug for Image {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Image({}x{} RGB)", self.height, self.width)
    }
}

impl Image {
    /// An image filled with one colour.
    pub fn filled(height: usize, width: usize, rgb: [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(height * width * 3);
        for _ in 0..height * width {
            data.extend_from_slice(&rgb);
        }
        Image {
            height,
            width,
            data,
        }
    }

    /// The RGB value at row `y`, column `x`.
    pub fn pixel(&self, y: usize, x: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Mean of each channel over the whole image.
    pub fn mean_rgb(&self) -> [f64; 3] {
        let mut sum = [0f64; 3];
        for px in self.data.chunks_exact(3) {
            for c in 0..3 {
                sum[c] += px[c] as f64;
            }
        }
        let n = (self.height * self.width).max(1) as f64;
        [sum[0] / n, sum[1] / n, sum[2] / n]
    }

    /// Decodes PNG or JPEG bytes (as HF datasets stores `Image` features in parquet) to RGB.
    pub fn decode(bytes: &[u8], what: &dyn std::fmt::Display) -> Result<Self> {
        let img = image::load_from_memory(bytes)
            .map_err(|e| Error::Format(format!("{what}: cannot decode image bytes: {e}")))?
            .to_rgb8();
        Ok(Image {
            height: img.height() as usize,
            width: img.width() as usize,
            data: img.into_raw(),
        })
    }

    /// PNG bytes of this image.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        self.check_len("PNG encoding")?;
        let mut out = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new_with_quality(
                &mut out,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::Adaptive,
            ),
            &self.data,
            self.width as u32,
            self.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::Input(format!("PNG encoding of a {self:?}: {e}")))?;
        Ok(out)
    }

    pub(crate) fn check_len(&self, what: &str) -> Result<()> {
        if self.data.len() != self.height * self.width * 3 {
            return Err(Error::Input(format!(
                "{what}: image of {}x{} has {} bytes, expected {} (RGB HWC)",
                self.height,
                self.width,
                self.data.len(),
                self.height * self.width * 3
            )));
        }
        Ok(())
    }
}

fn verr(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Video(format!("{}: {what}", path.display()))
}

/// What [`probe`] reads from a video file's first video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    pub width: usize,
    pub height: usize,
    /// Canonical codec name (`av1`, `h264`, `mpeg4`, ...), as pyav's `codec.canonical_name`.
    pub codec: String,
    /// Pixel format name (`yuv420p`, ...).
    pub pix_fmt: String,
    /// Average frame rate (falls back to the stream's base rate).
    pub fps: f64,
    /// Number of frames the container declares (0 when unknown).
    pub frames: usize,
    /// Duration in seconds (stream duration, else container duration; 0 when unknown).
    pub duration_s: f64,
}

pub(crate) fn missing_frame(path: &Path, t: f64, tolerance: f64) -> Error {
    verr(
        path,
        format!("no frame at timestamp {t:.4} s (±{tolerance:.4} s); the video may be shorter than its metadata says"),
    )
}

/// Encoder settings for [`VideoEncoder`].
#[derive(Debug, Clone)]
pub struct VideoOptions {
    /// Encoder names to try in order; the first one that opens at the video's size is used
    /// (SVT-AV1 1.4 refuses frames under 64×64, so tiny cameras get libaom-av1).
    pub codecs: Vec<String>,
    /// Constant rate factor for SVT-AV1 / libaom / x264 (lower: better quality, larger files).
    pub crf: u32,
    /// Keyframe interval in frames (LeRobot: 2, so any frame decodes from ≤ 2 samples).
    pub gop: u32,
    /// Encoder speed preset (SVT-AV1 `-preset`, libaom `-cpu-used`, x264 `-preset`).
    pub preset: Option<String>,
    /// The `ffmpeg` executable a build without the `ffmpeg` feature encodes through.
    pub ffmpeg: std::path::PathBuf,
}

impl Default for VideoOptions {
    /// lerobot's camera settings (`lerobot/datasets/video_utils.py`: libsvtav1, yuv420p, g 2,
    /// crf 30, preset 8 via SVT's default here). H.264 / MPEG-4 fallbacks only where this build
    /// can read them back (the `ffmpeg` feature).
    fn default() -> Self {
        let mut codecs = vec!["libsvtav1".to_string(), "libaom-av1".to_string()];
        if cfg!(feature = "ffmpeg") {
            codecs.extend(["libx264".to_string(), "mpeg4".to_string()]);
        }
        VideoOptions {
            codecs,
            crf: 30,
            gop: 2,
            preset: None,
            ffmpeg: "ffmpeg".into(),
        }
    }
}

/// The encoder arguments both encoder routes check the same way.
pub(crate) fn check_encoder_args(path: &Path, width: usize, height: usize, fps: f64) -> Result<()> {
    if width == 0 || height == 0 || width % 2 == 1 || height % 2 == 1 {
        return Err(verr(
            path,
            format!("yuv420p video needs even, non-zero sizes; got {width}x{height} (W×H)"),
        ));
    }
    if !(fps > 0.0 && fps.is_finite()) {
        return Err(verr(path, format!("bad frame rate {fps}")));
    }
    Ok(())
}

/// A frame pushed to an encoder must be RGB of the video's size.
pub(crate) fn check_frame(
    path: &Path,
    img: &Image,
    width: usize,
    height: usize,
    index: usize,
) -> Result<()> {
    img.check_len(&format!("{}", path.display()))?;
    if img.width != width || img.height != height {
        return Err(verr(
            path,
            format!(
                "frame {index} is {}x{} (H×W), the video is {height}x{width}",
                img.height, img.width
            ),
        ));
    }
    Ok(())
}

mod av1;
mod mp4;
mod native;
mod yuv;

#[cfg(feature = "ffmpeg")]
mod av;
#[cfg(feature = "ffmpeg")]
pub use av::VideoEncoder;
#[cfg(not(feature = "ffmpeg"))]
mod ffmpeg_cli;
#[cfg(not(feature = "ffmpeg"))]
pub use ffmpeg_cli::VideoEncoder;

/// A video decoder of this build.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoder {
    /// rav1d (AV1 8-bit 4:2:0 in mp4), in every build.
    Native,
    /// FFmpeg's libavcodec through ffmpeg-next (AV1 via libdav1d), with the `ffmpeg` feature.
    Ffmpeg,
}

impl Decoder {
    /// The decoders compiled into this build.
    pub fn available() -> &'static [Decoder] {
        if cfg!(feature = "ffmpeg") {
            &[Decoder::Native, Decoder::Ffmpeg]
        } else {
            &[Decoder::Native]
        }
    }

    /// What the decoder is, for reports: `rav1d 1.1 (asm)` / `rav1d 1.1 (no asm)` /
    /// `ffmpeg-next (libavcodec)`.
    pub fn name(self) -> &'static str {
        match self {
            Decoder::Native if cfg!(feature = "asm") => "rav1d 1.1 (asm)",
            Decoder::Native => "rav1d 1.1 (no asm)",
            Decoder::Ffmpeg => "ffmpeg-next (libavcodec)",
        }
    }
}

#[cfg_attr(feature = "ffmpeg", allow(dead_code))]
fn needs_ffmpeg(path: &Path, what: &str) -> Error {
    verr(
        path,
        format!(
            "{what}: this build decodes AV1 (8-bit 4:2:0) in mp4 only; rebuild with the `ffmpeg` \
             feature (`--features ffmpeg` on strata-data, `--features video` on strata-cli; it \
             needs FFmpeg's development libraries) to decode it"
        ),
    )
}

/// Which decoder takes a file: the native one for 8-bit 4:2:0 AV1 in mp4, FFmpeg for the rest.
enum Route {
    Native(mp4::Movie),
    #[cfg(feature = "ffmpeg")]
    Ffmpeg,
}

fn route(path: &Path) -> Result<Route> {
    if !path.is_file() {
        return Err(verr(path, "video file not found"));
    }
    let what = match mp4::Movie::open(path) {
        Ok(m) => match &m.track.av1 {
            Some(c) if c.is_8bit_420() => return Ok(Route::Native(m)),
            _ => format!(
                "{} video ({})",
                m.track.codec,
                pix_fmt_or_unknown(&m.track.pix_fmt)
            ),
        },
        Err(e @ mp4::Mp4Error::NotMp4(_)) => e.to_string(),
        Err(e) => return Err(verr(path, e)),
    };
    #[cfg(feature = "ffmpeg")]
    {
        let _ = what;
        Ok(Route::Ffmpeg)
    }
    #[cfg(not(feature = "ffmpeg"))]
    Err(needs_ffmpeg(path, &what))
}

fn pix_fmt_or_unknown(p: &str) -> &str {
    if p.is_empty() {
        "pixel format not in the sample entry"
    } else {
        p
    }
}

/// Reads the first video stream's parameters: natively from an mp4's sample entry and sample
/// table (codec from the sample entry's fourcc, pixel format from `av1C` / `avcC` / `hvcC`),
/// through FFmpeg for other containers when the `ffmpeg` feature is on.
pub fn probe(path: impl AsRef<Path>) -> Result<VideoInfo> {
    let path = path.as_ref();
    if !path.is_file() {
        return Err(verr(path, "video file not found"));
    }
    match mp4::Movie::open(path) {
        Ok(m) => {
            let t = &m.track;
            #[allow(unused_mut)]
            let mut pix_fmt = t.pix_fmt.clone();
            #[cfg(feature = "ffmpeg")]
            if pix_fmt.is_empty() {
                pix_fmt = av::probe(path)?.pix_fmt;
            }
            Ok(VideoInfo {
                width: t.width,
                height: t.height,
                codec: t.codec.clone(),
                pix_fmt,
                fps: t.fps(),
                frames: t.samples.len(),
                duration_s: t.duration_s(),
            })
        }
        #[cfg(feature = "ffmpeg")]
        Err(mp4::Mp4Error::NotMp4(_)) => av::probe(path),
        #[cfg(not(feature = "ffmpeg"))]
        Err(e @ mp4::Mp4Error::NotMp4(_)) => Err(needs_ffmpeg(path, &e.to_string())),
        Err(e) => Err(verr(path, e)),
    }
}

/// Decodes the frames at the given presentation times (seconds, ascending) of the file; each
/// decoded frame within `tolerance` of a wanted time fills that slot. Any slot left empty is an
/// error naming the file and the timestamp.
pub fn decode_frames(path: impl AsRef<Path>, times: &[f64], tolerance: f64) -> Result<Vec<Image>> {
    let path = path.as_ref();
    let mut out = decode_times(path, times, tolerance, None)?;
    let mut images = Vec::with_capacity(times.len());
    for (i, slot) in out.iter_mut().enumerate() {
        match slot.take() {
            Some(img) => images.push(img),
            None => return Err(missing_frame(path, times[i], tolerance)),
        }
    }
    Ok(images)
}

/// Decodes around `times[target]`: from the sync sample at or before it up to the next sync
/// sample after it (the whole GOP), filling every slot of `times` that a decoded frame matches.
/// With `target == None` it decodes every wanted time. Slots not decoded stay `None`.
pub(crate) fn decode_times(
    path: &Path,
    times: &[f64],
    tolerance: f64,
    target: Option<usize>,
) -> Result<Vec<Option<Image>>> {
    match route(path)? {
        Route::Native(m) => native::decode_times(path, m, times, tolerance, target),
        #[cfg(feature = "ffmpeg")]
        Route::Ffmpeg => av::decode_times(path, times, tolerance, target),
    }
}

/// Every frame of the file with its presentation time (seconds), in presentation order.
pub fn decode_all(path: impl AsRef<Path>) -> Result<Vec<(f64, Image)>> {
    let path = path.as_ref();
    let frames = match route(path)? {
        Route::Native(m) => native::decode_all(path, m)?,
        #[cfg(feature = "ffmpeg")]
        Route::Ffmpeg => av::decode_all(path)?,
    };
    if frames.is_empty() {
        return Err(verr(path, "no decodable video frame"));
    }
    Ok(frames)
}

/// [`decode_all`] with a chosen decoder (both must be in this build, see
/// [`Decoder::available`]); for comparing them (`strata bench video`).
pub fn decode_all_with(path: impl AsRef<Path>, decoder: Decoder) -> Result<Vec<(f64, Image)>> {
    let path = path.as_ref();
    match decoder {
        Decoder::Native => match route(path)? {
            Route::Native(m) => native::decode_all(path, m),
            #[cfg(feature = "ffmpeg")]
            Route::Ffmpeg => Err(verr(
                path,
                "not an 8-bit 4:2:0 AV1 mp4, which the native decoder needs",
            )),
        },
        #[cfg(feature = "ffmpeg")]
        Decoder::Ffmpeg => av::decode_all(path),
        #[cfg(not(feature = "ffmpeg"))]
        Decoder::Ffmpeg => Err(needs_ffmpeg(path, "the ffmpeg-next decoder was asked for")),
    }
}

/// The index in `times` (ascending) nearest to `t`, if within `tol`.
fn match_time(times: &[f64], t: f64, tol: f64) -> Option<usize> {
    let i = times.partition_point(|&x| x < t);
    let mut best: Option<(usize, f64)> = None;
    for j in [i.wrapping_sub(1), i] {
        if let Some(&x) = times.get(j) {
            let d = (x - t).abs();
            if d <= tol && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((j, d));
            }
        }
    }
    best.map(|(j, _)| j)
}
