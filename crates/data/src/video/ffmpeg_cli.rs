//! [`VideoEncoder`] through the `ffmpeg` executable, for builds without the `ffmpeg` feature:
//! RGB24 frames are piped to `ffmpeg -f rawvideo -pix_fmt rgb24 -i -`, exactly as lerobot's
//! writer (`lerobot/datasets/video_utils.py` through pyav) and `tools/libero/lerobot_dataset.py`
//! produce their mp4s, so the RGB→yuv420p conversion is FFmpeg's own.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::thread::JoinHandle;

use super::{verr, Image, VideoOptions};
use crate::{Error, Result};

/// The codec arguments for one encoder, from [`VideoOptions`] (lerobot's values for AV1).
fn codec_args(codec: &str, opts: &VideoOptions) -> Vec<String> {
    let crf = opts.crf.to_string();
    let mut a: Vec<String> = vec!["-c:v".into(), codec.into()];
    let mut push = |xs: &[&str]| a.extend(xs.iter().map(|s| s.to_string()));
    match codec {
        "libsvtav1" => push(&[
            "-crf",
            &crf,
            "-preset",
            opts.preset.as_deref().unwrap_or("8"),
        ]),
        "libaom-av1" => push(&[
            "-crf",
            &crf,
            "-b:v",
            "0",
            "-cpu-used",
            opts.preset.as_deref().unwrap_or("8"),
            "-row-mt",
            "1",
        ]),
        "libx264" => push(&[
            "-crf",
            &crf,
            "-preset",
            opts.preset.as_deref().unwrap_or("veryfast"),
            "-bf",
            "0",
        ]),
        // MPEG-4 part 2 and others: a fixed quantiser (qscale 3 ≈ visually lossless).
        _ => push(&["-q:v", "3", "-bf", "0"]),
    }
    push(&["-g", &opts.gop.max(1).to_string(), "-pix_fmt", "yuv420p"]);
    a
}

fn missing_program(path: &Path, program: &Path, e: &std::io::Error) -> Error {
    verr(
        path,
        format!(
            "cannot run the `{}` program to encode the video ({e}); install FFmpeg's command-line \
             tool (e.g. `apt-get install ffmpeg`), or build with the `ffmpeg` feature \
             (`--features ffmpeg` on strata-data, `--features video` on strata-cli) to encode \
             through FFmpeg's libraries instead",
            program.display()
        ),
    )
}

/// Whether `ffmpeg` can open `codec` for `width × height` frames: one frame of a grey test
/// source through it. SVT-AV1 1.4 (Debian 12), for one, refuses frames under 64×64. Results are
/// kept per (program, codec, size) for the process. `Err` is the reason it cannot.
fn encoder_opens(
    program: &Path,
    codec: &str,
    width: usize,
    height: usize,
    opts: &VideoOptions,
) -> std::result::Result<(), String> {
    type Key = (PathBuf, String, usize, usize);
    static SEEN: OnceLock<Mutex<HashMap<Key, std::result::Result<(), String>>>> = OnceLock::new();
    let key = (program.to_path_buf(), codec.to_string(), width, height);
    let seen = SEEN.get_or_init(Default::default);
    if let Some(r) = seen.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
        return r.clone();
    }
    let out = Command::new(program)
        .args(["-hide_banner", "-loglevel", "error", "-f", "lavfi", "-i"])
        .arg(format!("color=c=gray:s={width}x{height}:r=10"))
        .args(["-frames:v", "1"])
        .args(codec_args(codec, opts))
        .args(["-f", "null", "-"])
        .stdin(Stdio::null())
        .output();
    let r = match out {
        Err(e) => return Err(format!("cannot run it: {e}")),
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(last_line(&String::from_utf8_lossy(&o.stderr))),
    };
    seen.lock()
        .unwrap_or_else(|e| e.into_inner())
        .insert(key, r.clone());
    r
}

fn last_line(s: &str) -> String {
    s.lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("failed")
        .trim()
        .to_string()
}

/// Writes RGB frames into an mp4 at a constant frame rate: frame `i` has presentation time
/// `i / fps`.
pub struct VideoEncoder {
    path: PathBuf,
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Option<JoinHandle<String>>,
    width: usize,
    height: usize,
    frames: usize,
    codec: String,
}

impl VideoEncoder {
    /// Creates `path` (mp4) for `width × height` RGB frames at `fps`, with the first encoder of
    /// `opts.codecs` the ffmpeg executable (`opts.ffmpeg`) can open at this size.
    pub fn create(
        path: impl AsRef<Path>,
        width: usize,
        height: usize,
        fps: f64,
        opts: &VideoOptions,
    ) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        super::check_encoder_args(&path, width, height, fps)?;
        let program = &opts.ffmpeg;
        if let Err(e) = Command::new(program)
            .arg("-version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
        {
            return Err(missing_program(&path, program, &e));
        }
        let mut refused = Vec::new();
        let codec = opts
            .codecs
            .iter()
            .find(|c| match encoder_opens(program, c, width, height, opts) {
                Ok(()) => true,
                Err(why) => {
                    refused.push(format!("{c}: {why}"));
                    false
                }
            })
            .ok_or_else(|| {
                verr(
                    &path,
                    format!(
                        "`{}` cannot encode {width}x{height} video with any of {:?} ({})",
                        program.display(),
                        opts.codecs,
                        refused.join("; ")
                    ),
                )
            })?
            .clone();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let mut child = Command::new(program)
            .args(["-hide_banner", "-loglevel", "error", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}"), "-r", &format!("{fps}")])
            .args(["-i", "-"])
            .args(codec_args(&codec, opts))
            .args(["-f", "mp4"])
            .arg(&path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| missing_program(&path, program, &e))?;
        let stdin = child.stdin.take();
        let stderr = child.stderr.take().map(|mut s| {
            std::thread::spawn(move || {
                let mut text = String::new();
                let _ = s.read_to_string(&mut text);
                text
            })
        });
        Ok(VideoEncoder {
            path,
            child,
            stdin,
            stderr,
            width,
            height,
            frames: 0,
            codec,
        })
    }

    /// The encoder in use (`libsvtav1`, `libaom-av1`, `libx264`, ...).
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
        let written = self
            .stdin
            .as_mut()
            .map(|s| s.write_all(&img.data))
            .unwrap_or_else(|| Err(std::io::ErrorKind::BrokenPipe.into()));
        if let Err(e) = written {
            let why = self.stop();
            return Err(verr(
                &self.path,
                format!("ffmpeg stopped at frame {} ({e}): {why}", self.frames),
            ));
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes ffmpeg's input and waits for it; its error output when it failed.
    fn stop(&mut self) -> String {
        drop(self.stdin.take());
        let status = self.child.wait();
        let text = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        match status {
            Ok(s) if s.success() => String::new(),
            Ok(s) => format!("ffmpeg exited with {s}: {}", last_line(&text)),
            Err(e) => format!("cannot wait for ffmpeg: {e}"),
        }
    }

    /// Flushes the encoder and closes the file; returns the number of frames written.
    pub fn finish(mut self) -> Result<usize> {
        let why = self.stop();
        if !why.is_empty() {
            return Err(verr(&self.path, why));
        }
        Ok(self.frames)
    }
}

impl Drop for VideoEncoder {
    fn drop(&mut self) {
        if self.stdin.is_some() {
            // Dropped without `finish` (an error elsewhere): let ffmpeg end, do not leave a zombie.
            let _ = self.stop();
        }
    }
}
