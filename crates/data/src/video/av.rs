//! The FFmpeg side of [`super`] (the `ffmpeg` feature): probing, decoding and encoding through
//! `ffmpeg-next` for every codec and container libavcodec / libavformat handle.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg_next as ffmpeg;
use ffmpeg_next::format::Pixel;
use ffmpeg_next::software::scaling;
use ffmpeg_next::{codec, encoder, format, frame, media, Dictionary, Packet, Rational};

use super::{match_time, verr, Image, VideoInfo, VideoOptions};
use crate::{Error, Result};

pub(crate) fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Registration is a no-op on FFmpeg ≥ 4; only keep libav's console quiet.
        let _ = ffmpeg::init();
        ffmpeg::log::set_level(ffmpeg::log::Level::Error);
    });
}

/// Reads the first video stream's parameters.
pub(crate) fn probe(path: &Path) -> Result<VideoInfo> {
    init();
    let ictx = open_input(path)?;
    let stream = ictx
        .streams()
        .best(media::Type::Video)
        .ok_or_else(|| verr(path, "no video stream"))?;
    let params = stream.parameters();
    let dec = codec::context::Context::from_parameters(params.clone())
        .and_then(|c| c.decoder().video())
        .map_err(|e| {
            verr(
                path,
                format!("cannot read the video stream parameters: {e}"),
            )
        })?;
    let rate = |r: Rational| {
        if r.denominator() != 0 && r.numerator() > 0 {
            Some(f64::from(r))
        } else {
            None
        }
    };
    let fps = rate(stream.avg_frame_rate())
        .or_else(|| rate(stream.rate()))
        .unwrap_or(0.0);
    let tb = f64::from(stream.time_base());
    let duration_s = if stream.duration() > 0 {
        stream.duration() as f64 * tb
    } else if ictx.duration() > 0 {
        ictx.duration() as f64 / f64::from(ffmpeg::ffi::AV_TIME_BASE)
    } else {
        0.0
    };
    Ok(VideoInfo {
        width: dec.width() as usize,
        height: dec.height() as usize,
        codec: params.id().name().to_string(),
        pix_fmt: dec
            .format()
            .descriptor()
            .map(|d| d.name().to_string())
            .unwrap_or_default(),
        fps,
        frames: stream.frames().max(0) as usize,
        duration_s,
    })
}

fn open_input(path: &Path) -> Result<format::context::Input> {
    if !path.is_file() {
        return Err(verr(path, "video file not found"));
    }
    format::input(&path).map_err(|e| verr(path, format!("cannot open: {e}")))
}

/// Converts decoded frames of any pixel format / size to RGB24 (same size), with the YUV matrix
/// of the frame's colour space and the pixel format's default range, as torchcodec's swscale call
/// does (`FFMPEGCommon.cpp`, `sws_getCoefficients(frame->colorspace)`); see [`super::yuv`].
struct ToRgb {
    scaler: Option<(Pixel, u32, u32, ffmpeg::color::Space, scaling::Context)>,
    rgb: frame::Video,
}

impl ToRgb {
    fn new() -> Self {
        ToRgb {
            scaler: None,
            rgb: frame::Video::empty(),
        }
    }

    fn convert(&mut self, path: &Path, src: &frame::Video) -> Result<Image> {
        let (fmt, w, h, space) = (src.format(), src.width(), src.height(), src.color_space());
        let stale = !matches!(&self.scaler,
            Some((f, sw, sh, sp, _)) if *f == fmt && *sw == w && *sh == h && *sp == space);
        if stale {
            let mut ctx =
                scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, scaling::Flags::BILINEAR)
                    .map_err(|e| {
                        verr(path, format!("no RGB conversion from {fmt:?} {w}x{h}: {e}"))
                    })?;
            use_matrix_of(&mut ctx, space);
            self.scaler = Some((fmt, w, h, space, ctx));
            self.rgb = frame::Video::new(Pixel::RGB24, w, h);
        }
        let (_, _, _, _, ctx) = self.scaler.as_mut().expect("scaler set above");
        ctx.run(src, &mut self.rgb)
            .map_err(|e| verr(path, format!("RGB conversion failed: {e}")))?;
        let (w, h) = (w as usize, h as usize);
        let stride = self.rgb.stride(0);
        let plane = self.rgb.data(0);
        let mut data = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            data.extend_from_slice(&plane[y * stride..y * stride + w * 3]);
        }
        Ok(Image {
            height: h,
            width: w,
            data,
        })
    }
}

/// Sets the YUV→RGB matrix of `space` on a fresh swscale context, keeping its ranges.
fn use_matrix_of(ctx: &mut scaling::Context, space: ffmpeg::color::Space) {
    let space: ffmpeg::ffi::AVColorSpace = space.into();
    let (mut inv, mut table) = (std::ptr::null_mut(), std::ptr::null_mut());
    let (mut src_range, mut dst_range, mut brightness, mut contrast, mut saturation) =
        (0, 0, 0, 0, 0);
    // SAFETY: `ctx` is a valid, initialised SwsContext; the out-pointers are valid locals, and
    // `sws_getCoefficients` returns a pointer to a static table swscale copies from.
    unsafe {
        let c = ctx.as_mut_ptr();
        if ffmpeg::ffi::sws_getColorspaceDetails(
            c,
            &mut inv,
            &mut src_range,
            &mut table,
            &mut dst_range,
            &mut brightness,
            &mut contrast,
            &mut saturation,
        ) < 0
        {
            return;
        }
        let coefficients = ffmpeg::ffi::sws_getCoefficients(space as i32);
        ffmpeg::ffi::sws_setColorspaceDetails(
            c,
            coefficients,
            src_range,
            coefficients,
            dst_range,
            brightness,
            contrast,
            saturation,
        );
    }
}

/// What to do after a decoded frame.
enum Flow {
    Continue,
    Stop,
}

/// Opens `path`, seeks to the keyframe at or before `seek_s` (when `seek_s > 0`) and calls
/// `on_frame(time_s, is_key, frame)` for every decoded frame in presentation order until it
/// returns [`Flow::Stop`] or the stream ends. Returns whether any frame was seen.
fn decode_from(
    path: &Path,
    seek_s: f64,
    mut on_frame: impl FnMut(f64, bool, &frame::Video) -> Result<Flow>,
) -> Result<bool> {
    init();
    let mut ictx = open_input(path)?;
    let (index, tb, params) = {
        let stream = ictx
            .streams()
            .best(media::Type::Video)
            .ok_or_else(|| verr(path, "no video stream"))?;
        (stream.index(), stream.time_base(), stream.parameters())
    };
    let mut dec = codec::context::Context::from_parameters(params)
        .and_then(|c| c.decoder().video())
        .map_err(|e| verr(path, format!("no decoder for this video stream: {e}")))?;
    if seek_s > 0.0 {
        let ts = (seek_s * f64::from(ffmpeg::ffi::AV_TIME_BASE)).round() as i64;
        ictx.seek(ts, ..ts)
            .map_err(|e| verr(path, format!("cannot seek to {seek_s:.4} s: {e}")))?;
    }
    let tb = f64::from(tb);
    let mut decoded = frame::Video::empty();
    let mut seen = false;
    let mut last_pts: Option<i64> = None;
    // Returns Ok(true) when the callback asked to stop.
    let mut drain = |dec: &mut ffmpeg::decoder::Video, seen: &mut bool| -> Result<bool> {
        while dec.receive_frame(&mut decoded).is_ok() {
            // Frames without a timestamp follow the previous one (never happens in mp4).
            let pts = decoded.timestamp().or(last_pts.map(|p| p + 1)).unwrap_or(0);
            last_pts = Some(pts);
            *seen = true;
            if let Flow::Stop = on_frame(pts as f64 * tb, decoded.is_key(), &decoded)? {
                return Ok(true);
            }
        }
        Ok(false)
    };
    for (stream, packet) in ictx.packets() {
        if stream.index() != index {
            continue;
        }
        dec.send_packet(&packet).map_err(|e| {
            verr(
                path,
                format!(
                    "decoding failed near {:.4} s: {e}",
                    packet_time(&packet, tb)
                ),
            )
        })?;
        if drain(&mut dec, &mut seen)? {
            return Ok(seen);
        }
    }
    dec.send_eof()
        .map_err(|e| verr(path, format!("decoder flush failed: {e}")))?;
    drain(&mut dec, &mut seen)?;
    Ok(seen)
}

fn packet_time(p: &Packet, tb: f64) -> f64 {
    p.pts().or(p.dts()).unwrap_or(0) as f64 * tb
}

/// Decodes around `times[target]`: from the keyframe at or before it up to the next keyframe after
/// it (the whole GOP), filling every slot of `times` that a decoded frame matches. With
/// `target == None` it decodes every wanted time. Slots not decoded stay `None`.
pub(crate) fn decode_times(
    path: &Path,
    times: &[f64],
    tolerance: f64,
    target: Option<usize>,
) -> Result<Vec<Option<Image>>> {
    let mut out: Vec<Option<Image>> = vec![None; times.len()];
    let (Some(&first_wanted), Some(&last_wanted)) = (times.first(), times.last()) else {
        return Ok(out);
    };
    let first = target.map_or(first_wanted, |i| times[i]);
    let mut conv = ToRgb::new();
    let mut run = |seek_s: f64, out: &mut Vec<Option<Image>>| -> Result<Option<f64>> {
        let mut first_time = None;
        let mut filled = 0;
        let mut past_target = false;
        decode_from(path, seek_s, |t, is_key, f| {
            first_time.get_or_insert(t);
            if t > last_wanted + tolerance || (past_target && is_key) {
                return Ok(Flow::Stop);
            }
            if let Some(i) = match_time(times, t, tolerance) {
                if out[i].is_none() {
                    out[i] = Some(conv.convert(path, f)?);
                    filled += 1;
                }
            }
            match target {
                None if filled == times.len() => return Ok(Flow::Stop),
                Some(tg) if t >= times[tg] - tolerance => past_target = true,
                _ => {}
            }
            Ok(Flow::Continue)
        })?;
        Ok(first_time)
    };
    // Seek to the last keyframe whose pts is at most a hair (< half a frame) after the wanted
    // time: that is the wanted frame itself or a keyframe before it. (The mp4 demuxer compares
    // presentation times, so a keyframe exactly at the wanted time must not be excluded by
    // rounding, or a whole GOP more gets decoded.)
    let seek_s = (first + tolerance.min(1e-3)).max(0.0);
    let first_time = run(seek_s, &mut out)?;
    // A demuxer that lands after the wanted time (or cannot seek) gets one retry from the start.
    if seek_s > 0.0 && first_time.is_none_or(|t| t > first + tolerance) {
        out.iter_mut().for_each(|s| *s = None);
        run(0.0, &mut out)?;
    }
    Ok(out)
}

/// Every frame of the file with its presentation time (seconds), in presentation order.
pub(crate) fn decode_all(path: &Path) -> Result<Vec<(f64, Image)>> {
    let mut conv = ToRgb::new();
    let mut frames = Vec::new();
    decode_from(path, 0.0, |t, _, f| {
        frames.push((t, conv.convert(path, f)?));
        Ok(Flow::Continue)
    })?;
    if frames.is_empty() {
        return Err(verr(path, "no decodable video frame"));
    }
    Ok(frames)
}

/// Opens `codec` for yuv420p frames with lerobot's random-access settings (GOP `opts.gop`, no
/// B-frames) and the codec's rate control from `opts`.
fn open_encoder(
    codec: ffmpeg::Codec,
    width: usize,
    height: usize,
    rate: Rational,
    global_header: bool,
    opts: &VideoOptions,
) -> std::result::Result<encoder::Video, ffmpeg::Error> {
    let mut enc = codec::context::Context::new_with_codec(codec)
        .encoder()
        .video()?;
    enc.set_width(width as u32);
    enc.set_height(height as u32);
    enc.set_format(Pixel::YUV420P);
    enc.set_time_base(rate.invert());
    enc.set_frame_rate(Some(rate));
    enc.set_gop(opts.gop.max(1));
    enc.set_max_b_frames(0);
    let header = if global_header {
        codec::Flags::GLOBAL_HEADER
    } else {
        codec::Flags::empty()
    };
    enc.set_flags(header);
    let mut dict = Dictionary::new();
    let crf = opts.crf.to_string();
    match codec.name() {
        "libx264" => {
            dict.set("crf", &crf);
            dict.set("preset", opts.preset.as_deref().unwrap_or("veryfast"));
            dict.set("bf", "0");
        }
        "libsvtav1" => {
            dict.set("crf", &crf);
            dict.set("preset", opts.preset.as_deref().unwrap_or("8"));
        }
        "libaom-av1" => {
            dict.set("crf", &crf);
            dict.set("b", "0");
            dict.set("cpu-used", opts.preset.as_deref().unwrap_or("8"));
            dict.set("row-mt", "1");
        }
        _ => {
            // MPEG-4 part 2 and others: a fixed quantiser (qscale 3 ≈ visually lossless).
            enc.set_flags(codec::Flags::QSCALE | header);
            enc.set_global_quality(3 * ffmpeg::ffi::FF_QP2LAMBDA);
        }
    }
    enc.open_with(dict)
}

/// Writes RGB frames into an mp4 at a constant frame rate: frame `i` has presentation time
/// `i / fps`.
pub struct VideoEncoder {
    path: PathBuf,
    octx: format::context::Output,
    enc: encoder::Video,
    scaler: scaling::Context,
    yuv: frame::Video,
    enc_tb: Rational,
    stream_tb: Rational,
    width: usize,
    height: usize,
    frames: usize,
    codec: String,
}

impl VideoEncoder {
    /// Creates `path` (mp4) for `width × height` RGB frames at `fps`.
    pub fn create(
        path: impl AsRef<Path>,
        width: usize,
        height: usize,
        fps: f64,
        opts: &VideoOptions,
    ) -> Result<Self> {
        init();
        let path = path.as_ref().to_path_buf();
        super::check_encoder_args(&path, width, height, fps)?;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let mut octx = format::output_as(&path, "mp4")
            .map_err(|e| verr(&path, format!("cannot create mp4: {e}")))?;
        let global_header = octx.format().flags().contains(format::Flags::GLOBAL_HEADER);
        let rate = Rational::from(fps).reduce();
        let enc_tb = rate.invert();
        // The first encoder of the list that libavcodec has and that opens at this size.
        let mut refused = Vec::new();
        let mut opened = None;
        for name in &opts.codecs {
            let Some(codec) = encoder::find_by_name(name) else {
                refused.push(format!("{name}: not in this libavcodec"));
                continue;
            };
            match open_encoder(codec, width, height, rate, global_header, opts) {
                Ok(enc) => {
                    opened = Some((codec, enc));
                    break;
                }
                Err(e) => refused.push(format!("{name}: {e}")),
            }
        }
        let (codec, enc) = opened.ok_or_else(|| {
            verr(
                &path,
                format!(
                    "cannot encode {width}x{height} video with any of {:?} ({})",
                    opts.codecs,
                    refused.join("; ")
                ),
            )
        })?;
        let codec_name = codec.name().to_string();
        {
            let mut ost = octx
                .add_stream(codec)
                .map_err(|e| verr(&path, format!("cannot add a video stream: {e}")))?;
            ost.set_parameters(&enc);
            ost.set_time_base(enc_tb);
            ost.set_avg_frame_rate(rate);
            ost.set_rate(rate);
        }
        octx.write_header()
            .map_err(|e| verr(&path, format!("cannot write the mp4 header: {e}")))?;
        let stream_tb = octx.stream(0).map(|s| s.time_base()).unwrap_or(enc_tb);
        let scaler = scaling::Context::get(
            Pixel::RGB24,
            width as u32,
            height as u32,
            Pixel::YUV420P,
            width as u32,
            height as u32,
            scaling::Flags::BILINEAR,
        )
        .map_err(|e| verr(&path, format!("no RGB→yuv420p conversion: {e}")))?;
        Ok(VideoEncoder {
            path,
            octx,
            enc,
            scaler,
            yuv: frame::Video::new(Pixel::YUV420P, width as u32, height as u32),
            enc_tb,
            stream_tb,
            width,
            height,
            frames: 0,
            codec: codec_name,
        })
    }

    /// The encoder in use (`libx264`, `mpeg4`, `libsvtav1`, ...).
    pub fn codec(&self) -> &str {
        &self.codec
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Appends one frame (its presentation time is `frames() / fps`).
    pub fn push(&mut self, img: &Image) -> Result<()> {
        super::check_frame(&self.path, img, self.width, self.height, self.frames)?;
        let mut rgb = frame::Video::new(Pixel::RGB24, self.width as u32, self.height as u32);
        let stride = rgb.stride(0);
        let row = self.width * 3;
        let plane = rgb.data_mut(0);
        for y in 0..self.height {
            plane[y * stride..y * stride + row].copy_from_slice(&img.data[y * row..(y + 1) * row]);
        }
        self.scaler
            .run(&rgb, &mut self.yuv)
            .map_err(|e| verr(&self.path, format!("RGB→yuv420p conversion failed: {e}")))?;
        self.yuv.set_pts(Some(self.frames as i64));
        self.enc.send_frame(&self.yuv).map_err(|e| {
            verr(
                &self.path,
                format!("encoding frame {} failed: {e}", self.frames),
            )
        })?;
        self.frames += 1;
        self.write_packets()
    }

    fn write_packets(&mut self) -> Result<()> {
        let mut pkt = Packet::empty();
        while self.enc.receive_packet(&mut pkt).is_ok() {
            pkt.set_stream(0);
            pkt.rescale_ts(self.enc_tb, self.stream_tb);
            pkt.write_interleaved(&mut self.octx)
                .map_err(|e| verr(&self.path, format!("cannot write a packet: {e}")))?;
        }
        Ok(())
    }

    /// Flushes the encoder and closes the file; returns the number of frames written.
    pub fn finish(mut self) -> Result<usize> {
        self.enc
            .send_eof()
            .map_err(|e| verr(&self.path, format!("encoder flush failed: {e}")))?;
        self.write_packets()?;
        self.octx
            .write_trailer()
            .map_err(|e| verr(&self.path, format!("cannot finish the mp4: {e}")))?;
        Ok(self.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Single-frame access (decode the GOP around a frame) gives the frames of a full decode, on
    /// a long-GOP H.264 clip with B-frames made by the ffmpeg CLI (skipped without it).
    #[test]
    fn gop_access_matches_full_decode() {
        let dir = std::env::temp_dir().join(format!("strata-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let clip = dir.join("x264.mp4");
        let made = std::process::Command::new("ffmpeg")
            .args([
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-f",
                "lavfi",
                "-i",
            ])
            .args([
                "testsrc2=size=64x64:rate=10",
                "-frames:v",
                "40",
                "-c:v",
                "libx264",
            ])
            .args(["-g", "12", "-bf", "3", "-pix_fmt", "yuv420p"])
            .arg(&clip)
            .status()
            .is_ok_and(|s| s.success());
        if !made {
            println!("skipped: no ffmpeg binary with libx264");
            return;
        }
        let all = decode_all(&clip).unwrap();
        // The segment of "an episode" starting at 1.0 s (frames 10..40).
        let times: Vec<f64> = (10..40).map(|i| i as f64 / 10.0).collect();
        for target in [0, 1, 13, 14, 29] {
            let got = decode_times(&clip, &times, 0.05, Some(target)).unwrap();
            assert_eq!(
                got[target].as_ref(),
                Some(&all[10 + target].1),
                "target {target}"
            );
            for (i, g) in got.iter().enumerate() {
                if let Some(g) = g {
                    assert_eq!(g, &all[10 + i].1, "target {target}, slot {i}");
                }
            }
            // The whole GOP around the target is decoded, not more than the next GOP.
            let filled = got.iter().filter(|g| g.is_some()).count();
            println!("target {target}: {filled} frames decoded");
            assert!(
                (1..=13).contains(&filled),
                "target {target}: {filled} frames"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
