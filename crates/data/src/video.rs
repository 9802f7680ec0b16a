//! Video decoding and encoding with FFmpeg (`ffmpeg-next` against the system libav* libraries,
//! in [`av`] behind the default `ffmpeg` feature; without it every video operation is an error).
//!
//! Decoding: any codec the system libavcodec decodes (AV1 through libdav1d, H.264, HEVC, MPEG-4
//! part 2 ...), converted to RGB24 with swscale. A frame is found by its presentation time
//! (`pts × time_base`, the timestamps pyav / torchcodec report and LeRobot's `from_timestamp` /
//! `timestamp` columns refer to): seek to the keyframe at or before the first wanted time, decode
//! forward, and keep each decoded frame whose time lies within `tolerance` of a wanted time.
//!
//! Encoding ([`VideoEncoder`]): RGB frames → yuv420p → libx264 (else MPEG-4 part 2, or any encoder
//! named in [`VideoOptions::codecs`], e.g. `libsvtav1`) in an mp4, constant frame rate, with
//! LeRobot's random-access settings (GOP 2, no B-frames).
//!
//! Performance, measured on this 2-core machine (load ≈ 3 from other builds), debug test profile
//! (dependencies at opt-level 3), one decoder thread, 256×256 frames, with
//! `cargo test -p strata-data --test lerobot decode_timing -- --ignored --nocapture`:
//! - one frame from a cold file (open + seek + decode from its keyframe + RGB): ≈ 1.0 ms for H.264
//!   from [`VideoEncoder`] (GOP 2), ≈ 1.1 ms for AV1 (libdav1d; `libsvtav1 -g 2 -crf 30`,
//!   lerobot's settings, on `testsrc2`);
//! - a 100-frame segment: ≈ 21 ms for H.264 (0.21 ms a frame), ≈ 44 ms for AV1 (0.44 ms a frame);
//! - [`crate::LeRobotDataset::images`] with two 256×256 H.264 cameras: ≈ 1.7 ms on first access to
//!   a frame, 0.02 ms once the segment cache holds it (a copy); `episode_images` of 100 frames
//!   ≈ 18 ms.
//!
//! Long GOPs (H.264 default 250) make a cold single-frame access decode up to a whole GOP; the
//! reader keeps every frame it decoded on the way, so neighbouring frames are then free.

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
    /// Encoder names to try in order; the first one libavcodec has is used.
    pub codecs: Vec<String>,
    /// Constant rate factor for x264 / SVT-AV1 (lower: better quality, larger files).
    pub crf: u32,
    /// Keyframe interval in frames (LeRobot: 2, so any frame decodes from ≤ 2 packets).
    pub gop: u32,
    /// x264 / SVT-AV1 speed preset.
    pub preset: Option<String>,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions {
            codecs: vec!["libx264".into(), "mpeg4".into()],
            crf: 23,
            gop: 2,
            preset: None,
        }
    }
}

#[cfg(feature = "ffmpeg")]
mod av;
#[cfg(feature = "ffmpeg")]
pub(crate) use av::decode_times;
#[cfg(feature = "ffmpeg")]
pub use av::{decode_all, decode_frames, probe, VideoEncoder};
#[cfg(not(feature = "ffmpeg"))]
pub(crate) use off::decode_times;
#[cfg(not(feature = "ffmpeg"))]
pub use off::{decode_all, decode_frames, probe, VideoEncoder};

/// A build without FFmpeg (`--no-default-features`, e.g. the CUDA binary for machines without
/// Debian's libav*): datasets with images in parquet work; every video operation is an error
/// that says so and names the file.
#[cfg(not(feature = "ffmpeg"))]
mod off {
    use std::path::Path;

    use super::{verr, Image, VideoInfo, VideoOptions};
    use crate::{Error, Result};

    fn unsupported(path: &Path) -> Error {
        verr(
            path,
            "this strata was built without video support (strata-data's `ffmpeg` feature is off); \
             rebuild with default features, or store the cameras as images in parquet",
        )
    }

    pub fn probe(path: impl AsRef<Path>) -> Result<VideoInfo> {
        Err(unsupported(path.as_ref()))
    }

    pub fn decode_frames(path: impl AsRef<Path>, _: &[f64], _: f64) -> Result<Vec<Image>> {
        Err(unsupported(path.as_ref()))
    }

    pub(crate) fn decode_times(
        path: &Path,
        _: &[f64],
        _: f64,
        _: Option<usize>,
    ) -> Result<Vec<Option<Image>>> {
        Err(unsupported(path))
    }

    pub fn decode_all(path: impl AsRef<Path>) -> Result<Vec<(f64, Image)>> {
        Err(unsupported(path.as_ref()))
    }

    /// Never constructed: [`VideoEncoder::create`] always fails in this build.
    pub struct VideoEncoder(std::convert::Infallible);

    impl VideoEncoder {
        pub fn create(
            path: impl AsRef<Path>,
            _: usize,
            _: usize,
            _: f64,
            _: &VideoOptions,
        ) -> Result<Self> {
            Err(unsupported(path.as_ref()))
        }

        pub fn codec(&self) -> &str {
            match self.0 {}
        }

        pub fn frames(&self) -> usize {
            match self.0 {}
        }

        pub fn push(&mut self, _: &Image) -> Result<()> {
            match self.0 {}
        }

        pub fn finish(self) -> Result<usize> {
            match self.0 {}
        }
    }

    #[cfg(test)]
    mod tests {
        /// `cargo test -p strata-data --no-default-features --lib`
        #[test]
        fn every_video_operation_says_the_build_has_no_video() {
            let p = std::path::Path::new("/data/cam.mp4");
            let errs = [
                super::probe(p).err().unwrap(),
                super::decode_frames(p, &[0.0], 0.01).err().unwrap(),
                super::decode_all(p).err().unwrap(),
                super::VideoEncoder::create(p, 8, 8, 10.0, &Default::default())
                    .err()
                    .unwrap(),
            ];
            for e in errs {
                let msg = e.to_string();
                assert!(
                    msg.contains("/data/cam.mp4") && msg.contains("`ffmpeg` feature"),
                    "{msg}"
                );
            }
        }
    }
}
