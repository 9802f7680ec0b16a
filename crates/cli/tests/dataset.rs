//! The `strata` binary's dataset commands end to end: `dataset info` (text and JSON),
//! `dataset validate` (exit codes and named problems), `dataset frame` (PNG size and colours) and
//! `norm-stats` (openpi's norm_stats.json, read back with the serving loader), on LeRobot v3.0
//! datasets written by strata's writer with AV1 videos as lerobot encodes them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use strata_data::video::VideoOptions;
use strata_data::{DatasetWriter, Image, ImageStorage};
use strata_models::processing::NormStatsFile;

const MAIN: &str = "observation.images.image";
const WRIST: &str = "observation.images.wrist_image";
const LENGTHS: [usize; 2] = [8, 5];

fn strata(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(args)
        .output()
        .unwrap()
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn colour(ep: usize, t: usize) -> [u8; 3] {
    [(60 + 100 * ep) as u8, (20 + 20 * t) as u8, 90]
}

/// Two AV1 cameras (libsvtav1, GOP 2, crf 30: lerobot's defaults), 64×96 and 64×64.
fn write_dataset(root: &Path) -> PathBuf {
    let cams = [(MAIN, 64, 96), (WRIST, 64, 64)];
    let mut w = DatasetWriter::create(root, 10.0, 2, 2, &cams, ImageStorage::Video, "panda")
        .unwrap()
        .with_video_options(VideoOptions {
            codecs: vec!["libsvtav1".into()],
            crf: 30,
            gop: 2,
            ..Default::default()
        });
    for (e, &len) in LENGTHS.iter().enumerate() {
        for t in 0..len {
            let [r, g, b] = colour(e, t);
            let images = [
                Image::filled(64, 96, [r, g, b]),
                Image::filled(64, 64, [b, r, g]),
            ];
            let s = [t as f32, (e * 10) as f32 - t as f32 * 0.5];
            w.add_frame(&s, &[s[0] * 2.0, 1.0 - s[1]], &images, "stack the cups")
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn info_prints_text_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"));
    let ds = root.to_str().unwrap();
    let out = strata(&["dataset", "info", ds]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    for want in [
        "version   v3.0  (robot_type panda)",
        "episodes  2  (length min 5 / mean 6.5 / max 8)",
        "frames    13  at 10 fps (1.3 s)",
        "observation.state               float32  [2]",
        "96x64 (WxH) av1 yuv420p 10 fps",
        "0  stack the cups",
        "meta/stats.json: 9 features",
    ] {
        assert!(stdout.contains(want), "{want:?} not in\n{stdout}");
    }

    let out = strata(&["dataset", "info", ds, "--json"]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["codebase_version"], "v3.0");
    assert_eq!(
        (v["episodes"].as_u64(), v["frames"].as_u64()),
        (Some(2), Some(13))
    );
    assert_eq!(v["cameras"][1]["key"], WRIST);
    assert_eq!(v["cameras"][1]["codec"], "av1");
    assert_eq!(
        (
            v["cameras"][1]["width"].as_u64(),
            v["cameras"][1]["height"].as_u64()
        ),
        (Some(64), Some(64))
    );
    assert_eq!(v["tasks"][0], "stack the cups");

    // Not a dataset: a named error, exit 1.
    let out = strata(&["dataset", "info", dir.path().to_str().unwrap()]);
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr.contains("meta/info.json") && stderr.contains("dataset validate"),
        "{stderr}"
    );
}

#[test]
fn validate_exit_status_and_named_problems() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"));
    let ds = root.to_str().unwrap();
    let out = strata(&["dataset", "validate", ds]);
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("13 frames, 26 video frames and 0 images decoded"),
        "{stdout}"
    );
    assert!(stdout.contains("OK: no problems found"), "{stdout}");

    // A missing camera file and a truncated data parquet: both reported, exit 1.
    let mp4 = root.join(format!("videos/{WRIST}/chunk-000/file-000.mp4"));
    std::fs::remove_file(&mp4).unwrap();
    let data = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() - 40]).unwrap();
    let out = strata(&["dataset", "validate", ds]);
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stdout.contains(&format!(
            "{}: missing mp4 (camera \"{WRIST}\", episodes 0..=1)",
            mp4.display()
        )),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("{}: not a readable parquet file", data.display())),
        "{stdout}"
    );
    assert!(stdout.contains("2 problem(s) found"), "{stdout}");

    let out = strata(&["dataset", "validate", ds, "--json", "--no-decode"]);
    assert_eq!(out.status.code(), Some(1));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let problems = v["problems"].as_array().unwrap();
    assert_eq!(problems.len(), 2, "{v}");
    assert_eq!(problems[1]["file"], mp4.display().to_string());
}

#[test]
fn frame_writes_the_decoded_png() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"));
    let ds = root.to_str().unwrap();
    let png = dir.path().join("out/frame.png");
    // Global index 10 = episode 1, frame 2.
    let out = strata(&[
        "dataset",
        "frame",
        ds,
        "--index",
        "10",
        "--out",
        png.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("episode 1 frame 2"), "{stdout}");
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (96 + 64, 64));
    let [r, g, b] = colour(1, 2);
    let near = |got: [u8; 3], want: [u8; 3]| {
        got.iter()
            .zip(want)
            .all(|(&a, b)| (a as i32 - b as i32).abs() <= 6)
    };
    assert!(
        near(img.get_pixel(40, 30).0, [r, g, b]),
        "{:?}",
        img.get_pixel(40, 30)
    );
    assert!(
        near(img.get_pixel(130, 30).0, [b, r, g]),
        "{:?}",
        img.get_pixel(130, 30)
    );

    let out = strata(&[
        "dataset",
        "frame",
        ds,
        "--index",
        "10",
        "--camera",
        WRIST,
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    assert_eq!(image::open(&png).unwrap().to_rgb8().dimensions(), (64, 64));

    let out = strata(&[
        "dataset",
        "frame",
        ds,
        "--index",
        "13",
        "--out",
        png.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr.contains("frame index 13 out of range") && stderr.contains("13 frames"),
        "{stderr}"
    );
    let out = strata(&[
        "dataset",
        "frame",
        ds,
        "--index",
        "0",
        "--camera",
        "observation.images.top",
        "--out",
        png.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr.contains("no camera \"observation.images.top\"") && stderr.contains(MAIN),
        "{stderr}"
    );
}

#[test]
fn norm_stats_writes_openpi_json() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"));
    let ds = root.to_str().unwrap();
    // Default: DATASET/norm_stats.json.
    let out = strata(&["norm-stats", "--dataset", ds]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let path = root.join("norm_stats.json");
    assert!(
        stdout.contains(&format!("Writing stats to: {}", path.display())),
        "{stdout}"
    );
    let file = NormStatsFile::from_openpi_json(&path).unwrap();
    // State dim 0 is the frame index t: episodes 0..8 and 0..5 → mean 38/13; np.quantile of
    // the 13 values (sorted [0,0,1,1,2,2,3,3,4,4,5,6,7]) at 0.01 / 0.99: virtual indices 0.12
    // and 11.88 → 0 and 6 + 0.88.
    let mean = file.stat("state", "mean").unwrap();
    assert!((mean[0] - 38.0 / 13.0).abs() < 1e-12, "{mean:?}");
    let q01 = file.stat("state", "q01").unwrap();
    let q99 = file.stat("state", "q99").unwrap();
    assert!(
        q01[0] == 0.0 && (q99[0] - 6.88).abs() < 1e-12,
        "{q01:?} {q99:?}"
    );
    // Actions dim 0 = 2t.
    assert!((file.stat("actions", "mean").unwrap()[0] - 76.0 / 13.0).abs() < 1e-12);
    assert!(file.stat("actions", "std").unwrap().len() == 2);

    // A folder for --out (openpi's normalize.save(directory)), binned quantiles, chunks of 4.
    let assets = dir.path().join("assets");
    std::fs::create_dir_all(&assets).unwrap();
    let out = strata(&[
        "norm-stats",
        "--dataset",
        ds,
        "--out",
        assets.to_str().unwrap(),
        "--quantiles",
        "binned",
        "--action-horizon",
        "4",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains("actions: 2 dims over 52 rows (action horizon 4)"),
        "{stdout}"
    );
    let binned = NormStatsFile::from_openpi_json(assets.join("norm_stats.json")).unwrap();
    // openpi's binned q99: the left edge of the first bin holding 99% of the 13 counts, i.e.
    // of the last bin (7 - 7/5000), not numpy's interpolated 6.88.
    let q = binned.stat("state", "q99").unwrap()[0];
    assert!((q - (7.0 - 7.0 / 5000.0)).abs() < 1e-9, "{q}");

    let out = strata(&["norm-stats", "--dataset", ds, "--quantiles", "median"]);
    let (_, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr.contains("exact") && stderr.contains("binned"),
        "{stderr}"
    );
}
