//! `strata bench video`: AV1 decode speed of this build's decoders (rav1d with or without its
//! assembly, FFmpeg's libdav1d through ffmpeg-next with `--features video`) and their pixel
//! agreement with FFmpeg's own rgb24 output (`ffmpeg -i f.mp4 -f rawvideo -pix_fmt rgb24 -`).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use serde_json::json;
use strata_data::video::{self, Decoder};
use strata_data::Image;

#[derive(Args)]
pub struct VideoBench {
    /// The mp4 to decode; default: a LeRobot-style clip made with the ffmpeg CLI (testsrc2,
    /// libsvtav1, yuv420p, -g 2 -crf 30 -preset 8 as lerobot's writer).
    #[arg(long)]
    video: Option<PathBuf>,
    /// Frame size of the generated clip (LIBERO's cameras: 256).
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Frames of the generated clip.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Timed full decodes per decoder (the fastest and the median are reported).
    #[arg(long, default_value_t = 7)]
    runs: usize,
    /// Where to write the JSON result; default `bench/results/video_<decoder>.json`.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Makes the default clip as lerobot's writer encodes cameras.
fn lerobot_clip(dir: &Path, size: usize, frames: usize) -> anyhow::Result<PathBuf> {
    let out = dir.join(format!("testsrc2_{size}_av1.mp4"));
    let status = Command::new("ffmpeg")
        .args([
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
        ])
        .arg(format!("testsrc2=size={size}x{size}:rate=10"))
        .args(["-frames:v", &frames.to_string()])
        .args([
            "-c:v",
            "libsvtav1",
            "-pix_fmt",
            "yuv420p",
            "-g",
            "2",
            "-crf",
            "30",
        ])
        .args(["-preset", "8"])
        .arg(&out)
        .status()
        .context(
            "running the ffmpeg CLI to make the test clip (install ffmpeg, or pass --video)",
        )?;
    if !status.success() {
        bail!("ffmpeg could not encode the test clip with libsvtav1 ({status})");
    }
    Ok(out)
}

/// FFmpeg's rgb24 frames of the file and the seconds the CLI took (one decoder thread,
/// process start included).
fn ffmpeg_cli_rgb(path: &Path, width: usize, height: usize) -> anyhow::Result<(Vec<Vec<u8>>, f64)> {
    let t = Instant::now();
    let out = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-threads", "1", "-i"])
        .arg(path)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .output()
        .context("running the ffmpeg CLI for the reference frames")?;
    let secs = t.elapsed().as_secs_f64();
    if !out.status.success() {
        bail!(
            "ffmpeg could not decode {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let n = width * height * 3;
    if n == 0 || out.stdout.len() % n != 0 {
        bail!(
            "ffmpeg wrote {} bytes, not whole {width}x{height} RGB frames",
            out.stdout.len()
        );
    }
    Ok((out.stdout.chunks(n).map(<[u8]>::to_vec).collect(), secs))
}

/// Largest and mean absolute difference over all pixels of two frame sequences.
fn diff(a: &[&[u8]], b: &[&[u8]]) -> anyhow::Result<(u8, f64)> {
    if a.len() != b.len() {
        bail!("{} frames against {}", a.len(), b.len());
    }
    let (mut max, mut sum, mut n) = (0u8, 0u64, 0u64);
    for (x, y) in a.iter().zip(b) {
        if x.len() != y.len() {
            bail!("frames of {} and {} bytes", x.len(), y.len());
        }
        for (&p, &q) in x.iter().zip(y.iter()) {
            let d = p.abs_diff(q);
            max = max.max(d);
            sum += d as u64;
        }
        n += x.len() as u64;
    }
    Ok((max, sum as f64 / n.max(1) as f64))
}

fn frames_of(decoded: &[(f64, Image)]) -> Vec<&[u8]> {
    decoded.iter().map(|(_, i)| i.data.as_slice()).collect()
}

pub fn run(b: VideoBench) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let path = match &b.video {
        Some(p) => p.clone(),
        None => lerobot_clip(tmp.path(), b.size, b.frames)?,
    };
    let info = video::probe(&path)?;
    println!(
        "{}: {} {}x{} {}, {} frames at {} fps",
        path.display(),
        info.codec,
        info.width,
        info.height,
        info.pix_fmt,
        info.frames,
        info.fps
    );
    let (reference, cli_s) = ffmpeg_cli_rgb(&path, info.width, info.height)?;
    let reference: Vec<&[u8]> = reference.iter().map(Vec::as_slice).collect();
    println!(
        "ffmpeg CLI (libdav1d, -threads 1, process start included): {:.1} frames/s",
        reference.len() as f64 / cli_s
    );

    let mut rows = Vec::new();
    let mut outputs = Vec::new();
    for &dec in Decoder::available() {
        let mut secs = Vec::new();
        let mut frames = Vec::new();
        for _ in 0..b.runs.max(1) {
            let t = Instant::now();
            frames = video::decode_all_with(&path, dec)?;
            secs.push(t.elapsed().as_secs_f64());
        }
        secs.sort_by(f64::total_cmp);
        let (best, median) = (secs[0], secs[secs.len() / 2]);
        // A cold single-frame access, as a data loader makes it: open, seek, decode, RGB.
        let n = frames.len();
        let picks: Vec<f64> = (0..20).map(|i| frames[(i * 37 + 11) % n].0).collect();
        let t = Instant::now();
        for &p in &picks {
            video::decode_frames(&path, &[p], 0.5 / info.fps.max(1.0))?;
        }
        let cold_ms = t.elapsed().as_secs_f64() * 1e3 / picks.len() as f64;
        let (max_cli, mean_cli) = diff(&frames_of(&frames), &reference)?;
        println!(
            "{}: {:.1} frames/s (full decode + RGB, best of {}; median {:.1}), cold single frame \
             {cold_ms:.2} ms, vs ffmpeg CLI rgb24: max |diff| {max_cli}, mean {mean_cli:.4}",
            dec.name(),
            n as f64 / best,
            secs.len(),
            n as f64 / median,
        );
        rows.push(json!({
            "decoder": dec.name(),
            "frames": n,
            "runs": secs.len(),
            "seconds_best": best,
            "frames_per_s": n as f64 / best,
            "frames_per_s_median": n as f64 / median,
            "cold_single_frame_ms": cold_ms,
            "vs_ffmpeg_cli_rgb24": {"max_abs_diff": max_cli, "mean_abs_diff": mean_cli},
        }));
        outputs.push((dec, frames));
    }
    let mut pairs = Vec::new();
    for (i, (da, fa)) in outputs.iter().enumerate() {
        for (db, fb) in &outputs[i + 1..] {
            let (max, mean) = diff(&frames_of(fa), &frames_of(fb))?;
            println!(
                "{} vs {}: max |diff| {max}, mean {mean:.4}",
                da.name(),
                db.name()
            );
            pairs.push(json!({
                "a": da.name(), "b": db.name(), "max_abs_diff": max, "mean_abs_diff": mean,
            }));
        }
    }
    let result = json!({
        "video": {
            "path": b.video.as_ref().map(|p| p.display().to_string()),
            "generated": b.video.is_none().then(|| json!({
                "source": "testsrc2", "size": b.size, "frames": b.frames,
                "ffmpeg_args": "-c:v libsvtav1 -pix_fmt yuv420p -g 2 -crf 30 -preset 8",
            })),
            "codec": info.codec, "width": info.width, "height": info.height,
            "pix_fmt": info.pix_fmt, "fps": info.fps, "frames": info.frames,
        },
        "threads": 1,
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "ffmpeg_cli": {
            "frames_per_s_incl_process_start": reference.len() as f64 / cli_s,
            "version": ffmpeg_version(),
        },
        "decoders": rows,
        "decoder_pairs": pairs,
    });
    let out = b.out.unwrap_or_else(|| {
        let tag = Decoder::available()
            .iter()
            .map(|d| match d {
                Decoder::Native if cfg!(feature = "video-asm") => "rav1d-asm",
                Decoder::Native => "rav1d",
                Decoder::Ffmpeg => "ffmpeg",
            })
            .collect::<Vec<_>>()
            .join("_");
        PathBuf::from(format!("bench/results/video_{tag}.json"))
    });
    super::timing::write_json(&out, &result)?;
    println!("wrote {}", out.display());
    Ok(())
}

fn ffmpeg_version() -> Option<String> {
    let out = Command::new("ffmpeg").arg("-version").output().ok()?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .map(str::to_string)
}
