//! AV1 in mp4 without FFmpeg: samples from [`super::mp4`], decoded by rav1d ([`super::av1`]),
//! converted to RGB as lerobot's decoders do ([`super::yuv`]).
//!
//! Seeking uses the sample table directly: decoding starts at the last sync sample at or before
//! the first wanted frame (as FFmpeg's `av_seek_frame(.., AVSEEK_FLAG_BACKWARD)` lands there) and
//! frames are matched by presentation time (`pts / timescale`).

use std::path::Path;

use super::av1::{Decoder, Picture};
use super::mp4::Movie;
use super::yuv::{i420_to_rgb, Coefficients};
use super::{match_time, verr, Image};
use crate::Result;

/// What to do after a decoded frame.
enum Flow {
    Continue,
    Stop,
}

/// Decodes samples `start..` of `movie` in decode order, calling `on_frame(time_s, image)` for
/// each picture until it returns [`Flow::Stop`] or `keep_going(sample)` says no.
fn decode_range(
    path: &Path,
    movie: &mut Movie,
    start: usize,
    mut keep_going: impl FnMut(usize) -> bool,
    mut on_frame: impl FnMut(f64, Image) -> Result<Flow>,
) -> Result<()> {
    let mut dec = Decoder::new().map_err(|e| verr(path, e))?;
    if let Some(config) = movie.track.av1.as_ref().map(|c| c.config_obus.clone()) {
        if !config.is_empty() {
            dec.send(config.len(), -1, |b| {
                b.copy_from_slice(&config);
                Ok(())
            })
            .map_err(|e| {
                verr(
                    path,
                    format!("the av1C sequence header does not decode: {e}"),
                )
            })?;
        }
    }
    let timescale = movie.track.timescale as f64;
    let mut convert = ToRgb::default();
    for i in start..movie.track.samples.len() {
        if !keep_going(i) {
            return Ok(());
        }
        let s = movie.track.samples[i];
        let when = s.pts as f64 / timescale;
        dec.send(s.size as usize, s.pts, |buf| {
            movie.read_sample(i, buf).map_err(|e| e.to_string())
        })
        .map_err(|e| verr(path, format!("frame {i} ({when:.4} s): {e}")))?;
        while let Some(pic) = dec.picture().map_err(|e| {
            verr(
                path,
                format!("decoding frame {i} ({when:.4} s) failed: {e}"),
            )
        })? {
            let img = convert.run(path, &pic)?;
            if let Flow::Stop = on_frame(pic.timestamp() as f64 / timescale, img)? {
                return Ok(());
            }
        }
    }
    // End of stream: pictures still inside the decoder.
    while let Some(pic) = dec
        .picture()
        .map_err(|e| verr(path, format!("decoding the last frames failed: {e}")))?
    {
        let img = convert.run(path, &pic)?;
        if let Flow::Stop = on_frame(pic.timestamp() as f64 / timescale, img)? {
            break;
        }
    }
    Ok(())
}

/// RGB conversion with the coefficients of the stream's colour tags (see [`super::yuv`]).
#[derive(Default)]
struct ToRgb {
    coefficients: Option<Coefficients>,
}

impl ToRgb {
    fn run(&mut self, path: &Path, pic: &Picture) -> Result<Image> {
        if !pic.is_8bit_420() {
            return Err(verr(
                path,
                format!(
                    "a {} AV1 picture; the built-in decoder converts 8-bit 4:2:0 (yuv420p) only — \
                     rebuild with the `ffmpeg` feature (`--features ffmpeg` on strata-data, \
                     `--features video` on strata-cli) for other pixel formats",
                    pic.describe_layout()
                ),
            ));
        }
        // Range: limited, as torchcodec's swscale call (see `yuv`).
        let k = *self
            .coefficients
            .get_or_insert_with(|| Coefficients::new(pic.matrix(), false));
        let (planes, strides) = pic.planes_420();
        let (w, h) = (pic.width(), pic.height());
        Ok(Image {
            height: h,
            width: w,
            data: i420_to_rgb(planes, strides, w, h, k),
        })
    }
}

/// The sample presenting time `t` (± `tolerance`, the nearest), else the last one before `t`.
fn presenting_sample(pts: &[f64], t: f64, tolerance: f64) -> Option<usize> {
    let nearest = pts
        .iter()
        .enumerate()
        .filter(|(_, &p)| (p - t).abs() <= tolerance)
        .min_by(|a, b| (a.1 - t).abs().total_cmp(&(b.1 - t).abs()))
        .map(|(i, _)| i);
    nearest.or_else(|| pts.iter().rposition(|&p| p <= t))
}

/// See [`super::decode_times`]: decodes from the last sync sample at or before the first wanted
/// frame (or `times[target]`) and fills every slot a decoded frame matches; with a target it
/// stops at the next sync sample after the target (its whole GOP decoded), else once every slot
/// is filled or past the last wanted time.
pub(crate) fn decode_times(
    path: &Path,
    mut movie: Movie,
    times: &[f64],
    tolerance: f64,
    target: Option<usize>,
) -> Result<Vec<Option<Image>>> {
    let mut out: Vec<Option<Image>> = vec![None; times.len()];
    let (Some(&first_wanted), Some(&last_wanted)) = (times.first(), times.last()) else {
        return Ok(out);
    };
    let ts = movie.track.timescale as f64;
    let pts: Vec<f64> = movie
        .track
        .samples
        .iter()
        .map(|s| s.pts as f64 / ts)
        .collect();
    let sync: Vec<bool> = movie.track.samples.iter().map(|s| s.sync).collect();
    let first = target.map_or(first_wanted, |i| times[i]);
    let start = presenting_sample(&pts, first, tolerance)
        .map_or(0, |k| sync[..=k].iter().rposition(|&s| s).unwrap_or(0));
    let end = match target.and_then(|tg| presenting_sample(&pts, times[tg], tolerance)) {
        Some(k) => (k + 1..pts.len()).find(|&i| sync[i]).unwrap_or(pts.len()),
        None => pts.len(),
    };
    let mut filled = 0;
    decode_range(
        path,
        &mut movie,
        start,
        |i| i < end && pts[i] <= last_wanted + tolerance,
        |t, img| {
            if let Some(i) = match_time(times, t, tolerance) {
                if out[i].is_none() {
                    out[i] = Some(img);
                    filled += 1;
                }
            }
            Ok(if target.is_none() && filled == times.len() {
                Flow::Stop
            } else {
                Flow::Continue
            })
        },
    )?;
    Ok(out)
}

/// See [`super::decode_all`].
pub(crate) fn decode_all(path: &Path, mut movie: Movie) -> Result<Vec<(f64, Image)>> {
    let mut frames = Vec::with_capacity(movie.track.samples.len());
    decode_range(
        path,
        &mut movie,
        0,
        |_| true,
        |t, img| {
            frames.push((t, img));
            Ok(Flow::Continue)
        },
    )?;
    frames.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(frames)
}
