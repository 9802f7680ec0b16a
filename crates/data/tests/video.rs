//! The built-in AV1 decoder on real files made by the ffmpeg CLI with lerobot's settings
//! (libsvtav1, yuv420p, `-g 2 -crf 30`): pixels against FFmpeg's own rgb24 output, frame-exact
//! seeking in a LeRobot v3.0-style multi-episode file, native probing, and the errors for other
//! codecs and broken files. Clips need the ffmpeg CLI (CI installs it); a test prints "skipped"
//! and returns when it is missing.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use strata_data::video::{self, Decoder};
use strata_data::{Image, LeRobotDataset};

/// Encodes `source` (a lavfi graph) with the ffmpeg CLI; `None` when ffmpeg or the encoder is
/// missing (printed).
fn ffmpeg_clip(
    dir: &Path,
    name: &str,
    source: &str,
    frames: usize,
    args: &[&str],
) -> Option<PathBuf> {
    let out = dir.join(name);
    let res = Command::new("ffmpeg")
        .args([
            "-hide_banner",
            "-loglevel",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            source,
        ])
        .args(["-frames:v", &frames.to_string()])
        .args(args)
        .arg(&out)
        .output();
    match res {
        Err(e) => {
            println!("skipped: no ffmpeg binary ({e})");
            None
        }
        Ok(o) if !o.status.success() => {
            println!(
                "skipped: ffmpeg cannot encode {name} with {args:?}: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            );
            None
        }
        Ok(_) => Some(out),
    }
}

/// lerobot's camera encoding (`lerobot/datasets/video_utils.py`, `encode_video_frames`).
const LEROBOT_AV1: &[&str] = &[
    "-c:v",
    "libsvtav1",
    "-pix_fmt",
    "yuv420p",
    "-g",
    "2",
    "-crf",
    "30",
    "-preset",
    "8",
];

/// FFmpeg's rgb24 frames of a file (`ffmpeg -i f.mp4 -f rawvideo -pix_fmt rgb24 -`), with extra
/// output options before the format (e.g. a `-vf`).
fn cli_rgb(path: &Path, w: usize, h: usize, extra: &[&str]) -> Vec<Vec<u8>> {
    let out = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-i"])
        .arg(path)
        .args(extra)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.stdout.len() % (w * h * 3), 0);
    out.stdout.chunks(w * h * 3).map(<[u8]>::to_vec).collect()
}

fn max_diff(a: &[u8], b: &[u8]) -> u8 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap_or(0)
}

/// Decodes `clip` natively and compares every frame with FFmpeg's rgb24; returns the max
/// difference over the clip.
fn native_vs_cli(clip: &Path, w: usize, h: usize, cli_extra: &[&str]) -> u8 {
    let ours = video::decode_all_with(clip, Decoder::Native).unwrap();
    let theirs = cli_rgb(clip, w, h, cli_extra);
    assert_eq!(ours.len(), theirs.len(), "{}", clip.display());
    ours.iter()
        .zip(&theirs)
        .map(|((_, img), r)| {
            assert_eq!((img.width, img.height), (w, h));
            max_diff(&img.data, r)
        })
        .max()
        .unwrap()
}

/// The native decoder agrees with FFmpeg's rgb24 (libdav1d + swscale) within 2 levels on
/// moving test patterns at LIBERO's 256×256, a size that is not a multiple of 16 (swscale's
/// C path instead of its SIMD one), and a BT.709-tagged stream; with the `ffmpeg` feature also
/// against the ffmpeg-next path.
#[test]
fn native_av1_matches_ffmpeg_rgb24() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &str, usize, usize, Vec<&str>); 3] = [
        (
            "testsrc2_256.mp4",
            "testsrc2=size=256x256:rate=10",
            256,
            256,
            LEROBOT_AV1.to_vec(),
        ),
        (
            "testsrc_200x120.mp4",
            "testsrc=size=200x120:rate=10",
            200,
            120,
            LEROBOT_AV1.to_vec(),
        ),
        (
            "testsrc2_bt709.mp4",
            "testsrc2=size=128x96:rate=10",
            128,
            96,
            [
                LEROBOT_AV1,
                &[
                    "-colorspace",
                    "bt709",
                    "-color_primaries",
                    "bt709",
                    "-color_trc",
                    "bt709",
                ],
            ]
            .concat(),
        ),
    ];
    for (name, source, w, h, args) in cases {
        let Some(clip) = ffmpeg_clip(dir.path(), name, source, 24, &args) else {
            return;
        };
        let d = native_vs_cli(&clip, w, h, &[]);
        println!("{name}: native vs ffmpeg CLI rgb24: max |diff| {d}");
        assert!(d <= 2, "{name}: max |diff| {d} against the ffmpeg CLI");
        if Decoder::available().contains(&Decoder::Ffmpeg) {
            let a = video::decode_all_with(&clip, Decoder::Native).unwrap();
            let b = video::decode_all_with(&clip, Decoder::Ffmpeg).unwrap();
            let d = a
                .iter()
                .zip(&b)
                .map(|(x, y)| max_diff(&x.1.data, &y.1.data))
                .max()
                .unwrap();
            println!("{name}: native vs ffmpeg-next: max |diff| {d}");
            assert!(d <= 2, "{name}: max |diff| {d} against ffmpeg-next");
        }
    }
}

/// A stream tagged full range converts as limited range, as torchcodec's swscale call does (it
/// never passes the range flag): it matches `ffmpeg -vf scale=in_range=tv`, and visibly differs
/// from the CLI's default, which honours the tag.
#[test]
fn full_range_tag_is_treated_as_torchcodec_does() {
    let dir = tempfile::tempdir().unwrap();
    let args = [LEROBOT_AV1, &["-color_range", "pc"]].concat();
    let Some(clip) = ffmpeg_clip(
        dir.path(),
        "full.mp4",
        "testsrc2=size=128x96:rate=10",
        6,
        &args,
    ) else {
        return;
    };
    let as_limited = native_vs_cli(&clip, 128, 96, &["-vf", "scale=in_range=tv"]);
    assert!(
        as_limited <= 2,
        "max |diff| {as_limited} against in_range=tv"
    );
    let honouring = native_vs_cli(&clip, 128, 96, &[]);
    println!("full-range tag: vs in_range=tv {as_limited}, vs the CLI default {honouring}");
    assert!(
        honouring > 2,
        "the CLI did not honour the full-range tag ({honouring})"
    );
}

/// Frames of an episode inside a concatenated LeRobot v3.0 file (episode `e` starts at its
/// `from_timestamp`): a seek to any frame gives exactly that frame of a full decode — with the
/// keyframe every 2 frames, from an odd frame too — and it is FFmpeg's frame of that index.
#[test]
fn frame_accurate_seeks_across_episodes() {
    let dir = tempfile::tempdir().unwrap();
    // Three "episodes" of 13, 8 and 19 frames at 10 fps in one file.
    let lengths = [13usize, 8, 19];
    let total: usize = lengths.iter().sum();
    let Some(clip) = ffmpeg_clip(
        dir.path(),
        "episodes.mp4",
        "testsrc2=size=96x64:rate=10",
        total,
        LEROBOT_AV1,
    ) else {
        return;
    };
    let all = video::decode_all(&clip).unwrap();
    assert_eq!(all.len(), total);
    let reference = cli_rgb(&clip, 96, 64, &[]);
    let mut from = 0;
    for (e, &len) in lengths.iter().enumerate() {
        let from_timestamp = from as f64 / 10.0;
        let times: Vec<f64> = (0..len).map(|t| from_timestamp + t as f64 / 10.0).collect();
        // The whole episode.
        let seg = video::decode_frames(&clip, &times, 0.05).unwrap();
        for (t, img) in seg.iter().enumerate() {
            assert_eq!(img, &all[from + t].1, "episode {e} frame {t}");
        }
        // Single frames, as a data loader asks for them.
        for t in [0, 1, len / 2, len - 1] {
            let one = video::decode_frames(&clip, &[times[t]], 0.05).unwrap();
            let i = from + t;
            assert_eq!(one[0], all[i].1, "episode {e} frame {t} after a seek");
            assert!(
                max_diff(&one[0].data, &reference[i]) <= 2,
                "episode {e} frame {t}"
            );
            for j in [i.wrapping_sub(1), i + 1] {
                if let Some(r) = reference.get(j) {
                    assert!(
                        max_diff(&one[0].data, r) > 10,
                        "frame {i} looks like frame {j}"
                    );
                }
            }
        }
        from += len;
    }
    let e = video::decode_frames(&clip, &[total as f64 / 10.0 + 0.5], 0.05)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episodes.mp4") && e.contains("no frame at timestamp"),
        "{e}"
    );
}

/// `probe` reads an mp4's sample entry and sample table without FFmpeg.
#[test]
fn probe_reads_the_sample_table() {
    let dir = tempfile::tempdir().unwrap();
    let Some(clip) = ffmpeg_clip(
        dir.path(),
        "p.mp4",
        "testsrc2=size=128x64:rate=15",
        30,
        LEROBOT_AV1,
    ) else {
        return;
    };
    let info = video::probe(&clip).unwrap();
    assert_eq!(
        (
            info.codec.as_str(),
            info.pix_fmt.as_str(),
            info.width,
            info.height,
            info.frames
        ),
        ("av1", "yuv420p", 128, 64, 30)
    );
    assert_eq!(info.fps, 15.0);
    assert!((info.duration_s - 2.0).abs() < 1e-6, "{}", info.duration_s);
    if let Some(h264) = ffmpeg_clip(
        dir.path(),
        "h.mp4",
        "testsrc2=size=64x64:rate=10",
        10,
        &["-c:v", "libx264", "-pix_fmt", "yuv420p"],
    ) {
        let info = video::probe(&h264).unwrap();
        assert_eq!(
            (
                info.codec.as_str(),
                info.pix_fmt.as_str(),
                info.frames,
                info.fps
            ),
            ("h264", "yuv420p", 10, 10.0)
        );
    }
}

/// Without the `ffmpeg` feature an H.264 (or any non-AV1) file is an error naming the file, the
/// codec and the feature to enable.
#[cfg(not(feature = "ffmpeg"))]
#[test]
fn other_codecs_name_the_file_codec_and_feature() {
    let dir = tempfile::tempdir().unwrap();
    for (name, args) in [
        (
            "cam_h264.mp4",
            &["-c:v", "libx264", "-pix_fmt", "yuv420p"][..],
        ),
        (
            "cam_av1_10bit.mp4",
            &["-c:v", "libsvtav1", "-pix_fmt", "yuv420p10le"][..],
        ),
    ] {
        let Some(clip) = ffmpeg_clip(dir.path(), name, "testsrc2=size=64x64:rate=10", 4, args)
        else {
            continue;
        };
        for e in [
            video::decode_all(&clip).unwrap_err().to_string(),
            video::decode_frames(&clip, &[0.1], 0.05)
                .unwrap_err()
                .to_string(),
        ] {
            let codec = if name.contains("h264") {
                "h264 video (yuv420p)"
            } else {
                "av1 video (yuv420p10le)"
            };
            assert!(
                e.contains(name)
                    && e.contains(codec)
                    && e.contains("`ffmpeg` feature")
                    && e.contains("--features ffmpeg"),
                "{e}"
            );
        }
    }
}

/// A truncated, cut or non-mp4 file is an error naming the file (and what is wrong), never a
/// panic.
#[test]
fn broken_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let Some(clip) = ffmpeg_clip(
        dir.path(),
        "good.mp4",
        "testsrc2=size=64x64:rate=10",
        20,
        &[LEROBOT_AV1, &["-movflags", "+faststart"]].concat(),
    ) else {
        return;
    };
    let bytes = std::fs::read(&clip).unwrap();
    let write = |name: &str, b: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, b).unwrap();
        p
    };
    // moov first (faststart): cutting the tail loses the last samples' data.
    let tail_cut = write("tail_cut.mp4", &bytes[..bytes.len() - 3000]);
    let all = video::decode_all(&tail_cut).unwrap_err().to_string();
    assert!(
        all.contains("tail_cut.mp4") && all.contains("truncated"),
        "{all}"
    );
    // The first frames still decode: nothing before the damage is lost.
    assert_eq!(
        video::decode_frames(&tail_cut, &[0.0, 0.1], 0.05)
            .unwrap()
            .len(),
        2
    );
    // Cut inside the moov box.
    let moov_cut = write("moov_cut.mp4", &bytes[..200]);
    for e in [
        video::probe(&moov_cut).unwrap_err().to_string(),
        video::decode_all(&moov_cut).unwrap_err().to_string(),
    ] {
        assert!(
            e.contains("moov_cut.mp4") && e.contains("corrupt or truncated mp4"),
            "{e}"
        );
    }
    // Garbage in the sample data: a decode error naming the frame, or frames (never a panic).
    let mut garbled = bytes.clone();
    let n = garbled.len();
    for b in &mut garbled[n / 2..n / 2 + 400] {
        *b ^= 0x5a;
    }
    let garbled = write("garbled.mp4", &garbled);
    if let Err(e) = video::decode_all(&garbled) {
        let e = e.to_string();
        assert!(e.contains("garbled.mp4") && e.contains("frame"), "{e}");
    }
    // Not an mp4 at all.
    let text = write(
        "notes.mp4",
        b"this is not a video, only some text that is long enough",
    );
    let e = video::decode_all(&text).unwrap_err().to_string();
    // With the `ffmpeg` feature such a file goes to libavformat, which words it its own way.
    let why = if cfg!(feature = "ffmpeg") {
        "cannot open"
    } else {
        "not an mp4"
    };
    assert!(e.contains("notes.mp4") && e.contains(why), "{e}");
}

/// The committed LeRobot v3.0 dataset with AV1 cameras (`tests/fixtures/lerobot_av1_v3`, written
/// by [`write_av1_fixture`]) loads and decodes with the default features: every frame's colour
/// is the one written (red: episode, green: frame index, blue: camera).
#[test]
fn committed_av1_dataset_loads() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_av1_v3");
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(
        (ds.version(), ds.num_episodes()),
        ("v3.0", FIXTURE_LENGTHS.len())
    );
    assert_eq!(ds.camera_keys(), FIXTURE_CAMERAS.map(|(k, _, _)| k));
    for (c, (key, h, w)) in FIXTURE_CAMERAS.iter().enumerate() {
        let info = &ds.info()["features"][key]["info"];
        assert_eq!(
            (info["video.codec"].as_str(), info["video.pix_fmt"].as_str()),
            (Some("av1"), Some("yuv420p"))
        );
        for (e, &len) in FIXTURE_LENGTHS.iter().enumerate() {
            let frames = ds.episode_images(e, key).unwrap();
            assert_eq!(frames.len(), len);
            for (t, img) in frames.iter().enumerate() {
                assert_eq!((img.height, img.width), (*h, *w));
                let m = img.mean_rgb();
                let want = fixture_colour(e, t, c);
                for ch in 0..3 {
                    assert!(
                        (m[ch] - want[ch] as f64).abs() <= 4.0,
                        "{key} episode {e} frame {t}: {m:?} vs {want:?}"
                    );
                }
            }
        }
    }
    // Random access through the dataset's cache-aware path.
    let last = FIXTURE_LENGTHS.len() - 1;
    let imgs = ds.images(last, FIXTURE_LENGTHS[last] - 1).unwrap();
    assert_eq!(imgs.len(), FIXTURE_CAMERAS.len());
}

const FIXTURE_LENGTHS: [usize; 3] = [6, 4, 7];
const FIXTURE_CAMERAS: [(&str, usize, usize); 2] = [
    ("observation.images.image", 64, 64),
    ("observation.images.wrist_image", 32, 32),
];

fn fixture_colour(ep: usize, t: usize, cam: usize) -> [u8; 3] {
    [
        (40 + 80 * ep) as u8,
        (20 + 30 * t) as u8,
        (60 + 120 * cam) as u8,
    ]
}

/// Writes `tests/fixtures/lerobot_av1_v3` with the project's dataset writer and the ffmpeg CLI
/// encoder (SVT-AV1 for the 64×64 camera, libaom-av1 for the 32×32 one, which SVT refuses):
/// `STRATA_WRITE_FIXTURE=1 cargo test -p strata-data --test video write_av1_fixture -- --ignored`.
#[test]
#[ignore]
fn write_av1_fixture() {
    if std::env::var("STRATA_WRITE_FIXTURE").is_err() {
        println!("skipped: STRATA_WRITE_FIXTURE is not set");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/lerobot_av1_v3");
    let _ = std::fs::remove_dir_all(&root);
    let mut w = strata_data::DatasetWriter::create(
        &root,
        10.0,
        2,
        2,
        &FIXTURE_CAMERAS,
        strata_data::ImageStorage::Video,
        "panda",
    )
    .unwrap();
    for (e, &len) in FIXTURE_LENGTHS.iter().enumerate() {
        for t in 0..len {
            let images: Vec<Image> = FIXTURE_CAMERAS
                .iter()
                .enumerate()
                .map(|(c, &(_, h, w))| Image::filled(h, w, fixture_colour(e, t, c)))
                .collect();
            let x = (e * 10 + t) as f32;
            w.add_frame(&[x, -x], &[x * 0.5, 1.0], &images, "pick up the block")
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

/// Without the `ffmpeg` feature videos are written through the ffmpeg executable; when it is
/// missing the error names the file, the program and the feature alternative.
#[cfg(not(feature = "ffmpeg"))]
#[test]
fn missing_ffmpeg_program_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cam.mp4");
    let opts = video::VideoOptions {
        ffmpeg: "/nonexistent/bin/ffmpeg".into(),
        ..Default::default()
    };
    let e = video::VideoEncoder::create(&out, 64, 64, 10.0, &opts)
        .err()
        .expect("no encoder without an ffmpeg program")
        .to_string();
    assert!(
        e.contains("cam.mp4")
            && e.contains("/nonexistent/bin/ffmpeg")
            && e.contains("`ffmpeg` feature"),
        "{e}"
    );
}

/// The ffmpeg CLI route writes what the decoder reads back: AV1 by default (SVT-AV1 at 64 px,
/// libaom below, which SVT-AV1 1.4 refuses), frame `i` at `i / fps`, flat colours within a few
/// levels.
#[cfg(not(feature = "ffmpeg"))]
#[test]
fn cli_encoder_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    for (size, want_codec) in [(64usize, "libsvtav1"), (32, "libaom-av1")] {
        let out = dir.path().join(format!("cam{size}.mp4"));
        let Ok(mut enc) = video::VideoEncoder::create(&out, size, size, 10.0, &Default::default())
        else {
            println!("skipped: no ffmpeg CLI with AV1 encoders");
            return;
        };
        assert_eq!(enc.codec(), want_codec);
        for t in 0..5u8 {
            enc.push(&Image::filled(size, size, [40 * t, 100, 200 - 30 * t]))
                .unwrap();
        }
        assert_eq!(enc.finish().unwrap(), 5);
        let info = video::probe(&out).unwrap();
        assert_eq!(
            (info.codec.as_str(), info.frames, info.fps),
            ("av1", 5, 10.0)
        );
        for (t, (time, img)) in video::decode_all(&out).unwrap().iter().enumerate() {
            assert!((time - t as f64 / 10.0).abs() < 1e-6);
            let m = img.mean_rgb();
            let want = [40.0 * t as f64, 100.0, 200.0 - 30.0 * t as f64];
            assert!(
                (0..3).all(|c| (m[c] - want[c]).abs() <= 4.0),
                "frame {t}: {m:?} vs {want:?}"
            );
        }
    }
}
