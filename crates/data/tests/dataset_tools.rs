//! `strata dataset info / validate / frame` and `strata norm-stats` logic on datasets in the
//! LeRobot v3.0 layout written by the project's writer (AV1 mp4s as lerobot encodes them, or PNG
//! images in parquet), and on broken copies of them: each broken case must produce its named
//! problem (file and row or frame).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, Float32Array, Int64Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use strata_data::inspect::{frame_at, locate_frame, DatasetInfo};
use strata_data::norm_stats::{
    compute_norm_stats, DatasetNormStats, NormStatsOptions, QuantileMethod,
};
use strata_data::validate::{validate_dataset, Problem, ValidateOptions, ValidationReport};
use strata_data::video::VideoOptions;
use strata_data::{DatasetWriter, Error, Image, ImageStorage, LeRobotDataset};
use strata_models::processing::{NormMode, NormStatsFile};

const MAIN: &str = "observation.images.image";
const WRIST: &str = "observation.images.wrist_image";
/// SVT-AV1 needs frames of at least 64×64.
const MAIN_HW: (usize, usize) = (64, 96);
const WRIST_HW: (usize, usize) = (64, 64);
const LENGTHS: [usize; 3] = [12, 9, 15];
const STATE_DIM: usize = 3;
const ACTION_DIM: usize = 2;
const DATA: &str = "data/chunk-000/file-000.parquet";
const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";

fn video_path(key: &str) -> String {
    format!("videos/{key}/chunk-000/file-000.mp4")
}

fn colour(ep: usize, t: usize) -> [u8; 3] {
    [(40 + 70 * ep) as u8, (30 + 10 * t) as u8, 128]
}

fn wrist_colour(ep: usize, t: usize) -> [u8; 3] {
    let [r, g, b] = colour(ep, t);
    [255 - r, b, 255 - g]
}

/// Smooth, episode-dependent trajectories (not a grid: quantiles interpolate).
fn state(ep: usize, t: usize) -> Vec<f32> {
    let (e, t) = (ep as f32, t as f32);
    vec![
        (0.3 * t + e).sin() * (1.0 + 0.5 * e),
        0.05 * t * t - e,
        (0.7 * t).cos() + 0.1 * e,
    ]
}

fn action(ep: usize, t: usize) -> Vec<f32> {
    let (e, t) = (ep as f32, t as f32);
    vec![(0.2 * t - e).cos() * 2.0, 0.01 * (t - 4.0).powi(3) + e]
}

/// lerobot's video settings: AV1 (libsvtav1), GOP 2, crf 30.
fn lerobot_av1() -> VideoOptions {
    VideoOptions {
        codecs: vec!["libsvtav1".into()],
        crf: 30,
        gop: 2,
        ..Default::default()
    }
}

fn write_dataset(root: &Path, storage: ImageStorage, lengths: &[usize]) -> PathBuf {
    let cams = [
        (MAIN, MAIN_HW.0, MAIN_HW.1),
        (WRIST, WRIST_HW.0, WRIST_HW.1),
    ];
    let mut w = DatasetWriter::create(root, 10.0, STATE_DIM, ACTION_DIM, &cams, storage, "panda")
        .unwrap()
        .with_video_options(lerobot_av1());
    for (ep, &len) in lengths.iter().enumerate() {
        for t in 0..len {
            let images = [
                Image::filled(MAIN_HW.0, MAIN_HW.1, colour(ep, t)),
                Image::filled(WRIST_HW.0, WRIST_HW.1, wrist_colour(ep, t)),
            ];
            let task = if ep == 1 {
                "open the drawer"
            } else {
                "pick up the block"
            };
            w.add_frame(&state(ep, t), &action(ep, t), &images, task)
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap()
}

fn validate(root: &Path) -> ValidationReport {
    validate_dataset(root, &ValidateOptions::default(), &mut |_, _, _| {})
}

fn report_text(r: &ValidationReport) -> String {
    r.problems
        .iter()
        .map(|p| p.to_string())
        .collect::<Vec<_>>()
        .join("\n")
}

/// The one problem about `file` whose message contains `needle`.
fn find<'a>(r: &'a ValidationReport, file: &Path, needle: &str) -> &'a Problem {
    r.problems
        .iter()
        .find(|p| p.file == file && p.message.contains(needle))
        .unwrap_or_else(|| {
            panic!(
                "no problem about {} containing {needle:?}; got:\n{}",
                file.display(),
                report_text(r)
            )
        })
}

/// Rewrites one numeric column of a parquet file: `f(row, value)` gives the new value.
fn edit_column(path: &Path, name: &str, f: impl Fn(usize, f64) -> f64) {
    let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap())
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let mut w = ArrowWriter::try_new(File::create(path).unwrap(), schema.clone(), None).unwrap();
    let mut row0 = 0;
    for b in &batches {
        let i = schema.index_of(name).unwrap();
        let a = b.column(i);
        let new: ArrayRef = if let Some(x) = a.as_any().downcast_ref::<Float32Array>() {
            Arc::new(Float32Array::from_iter_values(
                x.values()
                    .iter()
                    .enumerate()
                    .map(|(r, &v)| f(row0 + r, v as f64) as f32),
            ))
        } else if let Some(x) = a.as_any().downcast_ref::<Int64Array>() {
            Arc::new(Int64Array::from_iter_values(
                x.values()
                    .iter()
                    .enumerate()
                    .map(|(r, &v)| f(row0 + r, v as f64) as i64),
            ))
        } else {
            panic!("column {name} is {}", a.data_type());
        };
        let mut cols = b.columns().to_vec();
        cols[i] = new;
        w.write(&RecordBatch::try_new(schema.clone(), cols).unwrap())
            .unwrap();
        row0 += b.num_rows();
    }
    w.close().unwrap();
}

// ---------------------------------------------------------------------------------------------
// validate

#[test]
fn written_datasets_validate_clean() {
    let dir = tempfile::tempdir().unwrap();
    let frames: usize = LENGTHS.iter().sum();
    let video = write_dataset(&dir.path().join("video"), ImageStorage::Video, &LENGTHS);
    let r = validate(&video);
    assert!(r.is_ok(), "{}", report_text(&r));
    assert_eq!(r.codebase_version.as_deref(), Some("v3.0"));
    assert_eq!((r.checked.episodes, r.checked.frames), (3, frames));
    assert_eq!(r.checked.video_frames_decoded, 2 * frames);
    assert_eq!(r.checked.images_decoded, 0);

    let parquet = write_dataset(&dir.path().join("parquet"), ImageStorage::Parquet, &LENGTHS);
    let r = validate(&parquet);
    assert!(r.is_ok(), "{}", report_text(&r));
    assert_eq!(r.checked.images_decoded, 2 * frames);

    // Probing only: nothing decoded, still clean.
    let quick = ValidateOptions {
        decode: false,
        ..Default::default()
    };
    let r = validate_dataset(&video, &quick, &mut |_, _, _| {});
    assert!(r.is_ok(), "{}", report_text(&r));
    assert_eq!(r.checked.video_frames_decoded, 0);
}

#[test]
fn missing_video_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video, &LENGTHS);
    let mp4 = root.join(video_path(WRIST));
    std::fs::remove_file(&mp4).unwrap();
    let r = validate(&root);
    let p = find(&r, &mp4, "missing mp4");
    assert!(
        p.message.contains(WRIST) && p.message.contains("episodes 0..=2"),
        "{p}"
    );
    // The other camera was still decoded in full.
    assert_eq!(
        r.checked.video_frames_decoded,
        LENGTHS.iter().sum::<usize>()
    );
    assert_eq!(r.problems.len(), 1, "{}", report_text(&r));
}

#[test]
fn truncated_parquet_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video, &LENGTHS);
    let data = root.join(DATA);
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let r = validate(&root);
    let p = find(&r, &data, "parquet");
    assert!(p.message.contains("not a readable parquet file"), "{p}");
    // Videos are still checked (at frame_index / fps).
    assert_eq!(
        r.checked.video_frames_decoded,
        2 * LENGTHS.iter().sum::<usize>()
    );
    assert_eq!(r.problems.len(), 1, "{}", report_text(&r));
}

#[test]
fn video_shorter_than_its_episodes_names_the_missing_frames() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video, &LENGTHS);
    // Same dataset with a 10-frame last episode: its mp4 lacks frames 10..=14 of episode 2.
    let short = write_dataset(&dir.path().join("short"), ImageStorage::Video, &[12, 9, 10]);
    let mp4 = root.join(video_path(MAIN));
    std::fs::copy(short.join(video_path(MAIN)), &mp4).unwrap();
    let r = validate(&root);
    let p = find(&r, &mp4, "do not decode");
    assert_eq!(
        p.at.as_deref(),
        Some(format!("frames 10..=14 (episode 2, camera {MAIN:?})").as_str()),
        "{p}"
    );
    assert!(p.message.starts_with("5 of the episode's 15 frames"), "{p}");
    assert_eq!(r.problems.len(), 1, "{}", report_text(&r));

    // Probing only: the container's frame count gives it away.
    let quick = ValidateOptions {
        decode: false,
        ..Default::default()
    };
    let r = validate_dataset(&root, &quick, &mut |_, _, _| {});
    let p = find(&r, &mp4, "declares 31 frames");
    assert!(p.message.contains("claim 36"), "{p}");
}

#[test]
fn non_monotone_timestamps_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let data = root.join(DATA);
    // Episode 1 starts at row 12: its frame 3 (row 15) gets frame 1's timestamp.
    edit_column(&data, "timestamp", |r, v| if r == 15 { 0.1 } else { v });
    let r = validate(&root);
    let p = find(&r, &data, "is not after");
    assert_eq!(p.at.as_deref(), Some("row 15 (episode 1, frame 3)"), "{p}");
    assert!(
        p.message
            .contains("0.100000 s is not after the previous frame's 0.200000 s"),
        "{p}"
    );
    // The step to frame 4 (0.1 → 0.4) is off the 1/fps rate.
    let p = find(&r, &data, "timestamp step");
    assert_eq!(p.at.as_deref(), Some("row 16 (episode 1, frame 4)"), "{p}");
    assert!(p.message.contains("step 0.3"), "{p}");
    assert_eq!(r.problems.len(), 2, "{}", report_text(&r));
}

#[test]
fn index_ranges_inconsistent_with_the_rows_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let data = root.join(DATA);
    // Episode 1's rows (12..21) shifted by one in the global `index` column.
    edit_column(&data, "index", |r, v| {
        if (12..21).contains(&r) {
            v + 1.0
        } else {
            v
        }
    });
    let r = validate(&root);
    let p = find(&r, &data, "index 13, expected 12");
    assert_eq!(p.at.as_deref(), Some("row 12 (episode 1, frame 0)"), "{p}");
    assert!(p.message.contains("and 8 more rows"), "{p}");
    assert_eq!(r.problems.len(), 1, "{}", report_text(&r));

    // Episode metadata: episode 0 says length 11 (its range and rows hold 12).
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let episodes = root.join(EPISODES);
    edit_column(&episodes, "length", |r, v| if r == 0 { 11.0 } else { v });
    let r = validate(&root);
    let p = find(&r, &episodes, "spans 12 frames but length is 11");
    assert_eq!(p.at.as_deref(), Some("row 0"));
    find(
        &r,
        &episodes,
        "episode 1: dataset_from_index 12, but the episodes before it hold 11",
    );
    find(
        &r,
        &root.join(DATA),
        "episode 0 has 12 rows but its metadata",
    );
    find(
        &r,
        &root.join("meta/info.json"),
        "total_frames is 36 but the episodes' lengths sum to 35",
    );
}

#[test]
fn every_problem_is_reported_in_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video, &LENGTHS);
    let data = root.join(DATA);
    std::fs::remove_file(root.join(video_path(WRIST))).unwrap();
    edit_column(&data, "timestamp", |r, v| if r == 30 { 0.0 } else { v });
    edit_column(&data, "index", |r, v| if r == 3 { 99.0 } else { v });
    let r = validate(&root);
    find(&r, &root.join(video_path(WRIST)), "missing mp4");
    let p = find(&r, &data, "is not after");
    assert_eq!(p.at.as_deref(), Some("row 30 (episode 2, frame 9)"));
    let p = find(&r, &data, "index 99, expected 3");
    assert_eq!(p.at.as_deref(), Some("row 3 (episode 0, frame 3)"));
    // With its timestamps broken, episode 2's frames are looked up at frame_index / fps: the
    // intact camera raises nothing (a timestamp problem, not a video one).
    assert!(
        !r.problems
            .iter()
            .any(|p| p.file == root.join(video_path(MAIN))),
        "{}",
        report_text(&r)
    );
}

/// Rewrites a v3.0 dataset with images in parquet into the v2.1 layout: one parquet per episode
/// (`data/chunk-000/episode_{e:06d}.parquet`), `meta/{tasks,episodes}.jsonl`.
fn to_v21(root: &Path) {
    let data = root.join(DATA);
    let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(&data).unwrap())
        .unwrap()
        .with_batch_size(1 << 20)
        .build()
        .unwrap();
    let batch = reader.map(|b| b.unwrap()).next().unwrap();
    let mut from = 0;
    let mut episodes = String::new();
    for (e, &len) in LENGTHS.iter().enumerate() {
        let path = root.join(format!("data/chunk-000/episode_{e:06}.parquet"));
        let mut w =
            ArrowWriter::try_new(File::create(&path).unwrap(), batch.schema(), None).unwrap();
        w.write(&batch.slice(from, len)).unwrap();
        w.close().unwrap();
        from += len;
        let task = if e == 1 {
            "open the drawer"
        } else {
            "pick up the block"
        };
        episodes +=
            &format!("{{\"episode_index\": {e}, \"tasks\": [\"{task}\"], \"length\": {len}}}\n");
    }
    std::fs::remove_file(&data).unwrap();
    std::fs::remove_dir_all(root.join("meta/episodes")).unwrap();
    std::fs::remove_file(root.join("meta/tasks.parquet")).unwrap();
    std::fs::write(root.join("meta/episodes.jsonl"), episodes).unwrap();
    std::fs::write(
        root.join("meta/tasks.jsonl"),
        "{\"task_index\": 0, \"task\": \"pick up the block\"}\n{\"task_index\": 1, \"task\": \"open the drawer\"}\n",
    )
    .unwrap();
    let info_path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["codebase_version"] = "v2.1".into();
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into();
    std::fs::write(&info_path, serde_json::to_string_pretty(&info).unwrap()).unwrap();
}

#[test]
fn v21_layout_validates_and_reports_its_problems() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    to_v21(&root);
    assert_eq!(LeRobotDataset::open(&root).unwrap().num_frames(), 36);
    let r = validate(&root);
    assert!(r.is_ok(), "{}", report_text(&r));
    assert_eq!(r.codebase_version.as_deref(), Some("v2.1"));
    assert_eq!((r.checked.frames, r.checked.images_decoded), (36, 72));

    // Episode 1's file gone, episode 2's `index` column restarted at 0.
    let ep1 = root.join("data/chunk-000/episode_000001.parquet");
    std::fs::remove_file(&ep1).unwrap();
    let ep2 = root.join("data/chunk-000/episode_000002.parquet");
    edit_column(&ep2, "index", |r, _| r as f64);
    let r = validate(&root);
    find(&r, &ep1, "missing data file (episodes 1)");
    let p = find(&r, &ep2, "index 0, expected 21");
    assert_eq!(p.at.as_deref(), Some("row 0 (episode 2, frame 0)"));
    assert_eq!(r.problems.len(), 2, "{}", report_text(&r));
}

#[test]
fn not_a_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let r = validate(dir.path());
    assert_eq!(r.problems.len(), 1);
    assert_eq!(r.problems[0].file, dir.path().join("meta/info.json"));
    assert!(r.problems[0].message.contains("missing"));
}

// ---------------------------------------------------------------------------------------------
// info and frame

#[test]
fn info_describes_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video, &LENGTHS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let info = DatasetInfo::of(&ds);
    assert_eq!(info.codebase_version, "v3.0");
    assert_eq!(info.robot_type.as_deref(), Some("panda"));
    assert_eq!((info.episodes, info.frames, info.fps), (3, 36, 10.0));
    assert_eq!(
        (info.episode_lengths.min, info.episode_lengths.max),
        (9, 15)
    );
    let names: Vec<&str> = info.features.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "action",
            MAIN,
            WRIST,
            "observation.state",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index"
        ]
    );
    let state = &info.features[3];
    assert_eq!(
        (state.dtype.as_str(), state.shape.as_slice()),
        ("float32", &[3u64][..])
    );
    let main = &info.cameras[0];
    assert_eq!(main.codec.as_deref(), Some("av1"));
    assert_eq!(main.pix_fmt.as_deref(), Some("yuv420p"));
    assert_eq!((main.width, main.height), (96, 64));
    assert_eq!(
        main.source,
        root.join(video_path(MAIN)).display().to_string()
    );
    assert_eq!(info.tasks, ["pick up the block", "open the drawer"]);
    let stats = info.stats.stats_json.as_ref().unwrap();
    assert!(stats.iter().any(|k| k == "observation.state"));
    assert!(info.stats.stats_json_stats.iter().any(|s| s == "q99"));
    assert_eq!(info.stats.norm_stats_json, None);
    let text = info.to_string();
    assert!(
        text.contains("episodes  3  (length min 9 / mean 12.0 / max 15)"),
        "{text}"
    );
    assert!(text.contains("96x64 (WxH) av1 yuv420p"), "{text}");

    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let info = DatasetInfo::of(&LeRobotDataset::open(&root).unwrap());
    let wrist = &info.cameras[1];
    assert_eq!(
        (wrist.storage.as_str(), wrist.codec.as_ref()),
        ("image", None)
    );
    assert_eq!((wrist.width, wrist.height), (64, 64));
}

fn assert_colour(img: &Image, x0: usize, width: usize, want: [u8; 3], what: &str) {
    for y in [0, img.height / 2, img.height - 1] {
        for x in [x0, x0 + width / 2, x0 + width - 1] {
            let got = img.pixel(y, x);
            for c in 0..3 {
                assert!(
                    (got[c] as i32 - want[c] as i32).abs() <= 6,
                    "{what}: pixel ({y}, {x}) is {got:?}, expected {want:?}"
                );
            }
        }
    }
}

#[test]
fn frame_at_a_global_index() {
    let dir = tempfile::tempdir().unwrap();
    for storage in [ImageStorage::Video, ImageStorage::Parquet] {
        let root = write_dataset(&dir.path().join(format!("{storage:?}")), storage, &LENGTHS);
        let ds = LeRobotDataset::open(&root).unwrap();
        // Global index 15 = episode 1 (rows 12..21), frame 3.
        assert_eq!(locate_frame(&ds, 15).unwrap(), (1, 3));
        assert_eq!(locate_frame(&ds, 35).unwrap(), (2, 14));
        let one = frame_at(&ds, 15, Some(WRIST)).unwrap();
        assert_eq!((one.height, one.width), WRIST_HW);
        assert_colour(&one, 0, WRIST_HW.1, wrist_colour(1, 3), "wrist");
        let all = frame_at(&ds, 15, None).unwrap();
        assert_eq!((all.height, all.width), (64, MAIN_HW.1 + WRIST_HW.1));
        assert_colour(&all, 0, MAIN_HW.1, colour(1, 3), "main, left");
        assert_colour(
            &all,
            MAIN_HW.1,
            WRIST_HW.1,
            wrist_colour(1, 3),
            "wrist, right",
        );

        let e = frame_at(&ds, 36, None).unwrap_err();
        assert!(matches!(e, Error::Input(_)), "{e}");
        assert!(e.to_string().contains("frame index 36 out of range"), "{e}");
        assert!(e.to_string().contains("36 frames"), "{e}");
        let e = frame_at(&ds, 0, Some("observation.images.top")).unwrap_err();
        assert!(
            e.to_string()
                .contains("no camera \"observation.images.top\"")
                && e.to_string().contains(WRIST),
            "{e}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// norm stats

/// `np.quantile(values, q)` (linear), written out plainly.
fn np_quantile(values: &[f64], q: f64) -> f64 {
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = (s.len() - 1) as f64 * q;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(s.len() - 1);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * b.abs().max(1.0),
        "{what}: {a} vs {b}"
    );
}

/// The rows openpi's compute_norm_stats feeds (state per frame; the action chunk per frame).
fn expanded_rows(horizon: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    for (e, &len) in LENGTHS.iter().enumerate() {
        for t in 0..len {
            states.push(state(e, t));
            for k in 0..horizon {
                actions.push(action(e, (t + k).min(len - 1)));
            }
        }
    }
    (states, actions)
}

fn check_against_plain(stats: &DatasetNormStats, horizon: usize) {
    let (states, actions) = expanded_rows(horizon);
    for (name, s, rows) in [
        ("state", &stats.state, &states),
        ("actions", &stats.actions, &actions),
    ] {
        for d in 0..s.dim() {
            let col: Vec<f64> = rows.iter().map(|r| r[d] as f64).collect();
            let (mean, std) = mean_std(&col);
            close(s.mean[d], mean, &format!("{name} mean[{d}]"));
            close(s.std[d], std, &format!("{name} std[{d}]"));
            close(
                s.q01[d],
                np_quantile(&col, 0.01),
                &format!("{name} q01[{d}]"),
            );
            close(
                s.q99[d],
                np_quantile(&col, 0.99),
                &format!("{name} q99[{d}]"),
            );
        }
    }
}

#[test]
fn norm_stats_match_a_plain_computation_and_numpy() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let mut calls = Vec::new();
    let stats = compute_norm_stats(&ds, NormStatsOptions::default(), &mut |d, t| {
        calls.push((d, t))
    })
    .unwrap();
    assert_eq!(calls, [(12, 36), (21, 36), (36, 36)]);
    assert_eq!((stats.frames, stats.action_rows), (36, 36));
    check_against_plain(&stats, 1);
    // numpy 1.26 on the dataset's parquet (pyarrow → float64 arrays): np.mean, np.std,
    // np.quantile(x, [0.01, 0.99]) of observation.state dim 1 and action dim 1.
    close(
        stats.state.mean[1],
        1.3125000721257594,
        "numpy state mean[1]",
    );
    close(stats.state.std[1], 2.4981487117737804, "numpy state std[1]");
    close(
        stats.state.q01[1],
        -1.9825000166893005,
        "numpy state q01[1]",
    );
    close(stats.state.q99[1], 7.327500391006468, "numpy state q99[1]");
    close(
        stats.actions.q01[1],
        -0.5104999840259552,
        "numpy actions q01[1]",
    );
    close(
        stats.actions.q99[1],
        11.051499986648556,
        "numpy actions q99[1]",
    );

    // openpi's chunking: every frame counts its 4-action chunk, the last action repeated.
    let opts = NormStatsOptions {
        action_horizon: 4,
        ..Default::default()
    };
    let chunked = compute_norm_stats(&ds, opts, &mut |_, _| {}).unwrap();
    assert_eq!(chunked.action_rows, 144);
    check_against_plain(&chunked, 4);
    assert_eq!(chunked.state, stats.state);
    assert_ne!(chunked.actions.mean, stats.actions.mean);
}

/// `--delta-action-dims N`: openpi's DeltaActions on every chunk row (the frame's state
/// subtracted from the first N dims, the last action repeated past the end) before the stats.
#[test]
fn delta_action_stats_subtract_each_frames_state() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let (h, n) = (4, 1);
    let opts = NormStatsOptions {
        action_horizon: h,
        delta_action_dims: n,
        ..Default::default()
    };
    let delta = compute_norm_stats(&ds, opts, &mut |_, _| {}).unwrap();
    let absolute = compute_norm_stats(
        &ds,
        NormStatsOptions {
            delta_action_dims: 0,
            ..opts
        },
        &mut |_, _| {},
    )
    .unwrap();
    // By hand: every (frame, k) row of dim 0 is action(t+k clamped)[0] - state(t)[0].
    let mut rows = Vec::new();
    for (ep, &len) in LENGTHS.iter().enumerate() {
        for t in 0..len {
            for k in 0..h {
                // In f32, as numpy subtracts float32 columns.
                rows.push((action(ep, (t + k).min(len - 1))[0] - state(ep, t)[0]) as f64);
            }
        }
    }
    let mean = rows.iter().sum::<f64>() / rows.len() as f64;
    let std = (rows.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / rows.len() as f64).sqrt();
    close(delta.actions.mean[0], mean, "delta mean[0]");
    close(delta.actions.std[0], std, "delta std[0]");
    // The dims past N and the state are untouched.
    close(
        delta.actions.mean[1],
        absolute.actions.mean[1],
        "absolute dim 1",
    );
    assert_eq!(delta.state, absolute.state);
    let too_many = NormStatsOptions {
        delta_action_dims: 9,
        ..opts
    };
    let err = compute_norm_stats(&ds, too_many, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("delta_action_dims 9"), "{err}");
}

#[test]
fn binned_quantiles_follow_openpi_running_stats() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let opts = NormStatsOptions {
        action_horizon: 4,
        quantiles: QuantileMethod::Binned,
        ..Default::default()
    };
    let binned = compute_norm_stats(&ds, opts, &mut |_, _| {}).unwrap();
    let exact = compute_norm_stats(
        &ds,
        NormStatsOptions {
            quantiles: QuantileMethod::Exact,
            ..opts
        },
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(
        (binned.state.mean.clone(), binned.state.std.clone()),
        (exact.state.mean.clone(), exact.state.std.clone())
    );
    // openpi's RunningStats (src/openpi/shared/normalize.py, numpy 1.26 as openpi pins), fed
    // as compute_norm_stats does: per frame update(state[None]) and update(action_chunk[4]).
    let openpi_state_q01 = [-1.9998464585350586, -2.0000000001, -0.9422222972916199];
    let openpi_state_q99 = [1.8178311251924666, 7.7980401907966765, 1.1995716033147006];
    let openpi_actions_q01 = [-1.1770023108528687, -0.2734399862039336];
    let openpi_actions_q99 = [1.9993645996378095, 11.997472000102821];
    for d in 0..STATE_DIM {
        close(
            binned.state.q01[d],
            openpi_state_q01[d],
            &format!("state q01[{d}]"),
        );
        close(
            binned.state.q99[d],
            openpi_state_q99[d],
            &format!("state q99[{d}]"),
        );
    }
    for d in 0..ACTION_DIM {
        close(
            binned.actions.q01[d],
            openpi_actions_q01[d],
            &format!("actions q01[{d}]"),
        );
        close(
            binned.actions.q99[d],
            openpi_actions_q99[d],
            &format!("actions q99[{d}]"),
        );
    }
}

#[test]
fn norm_stats_json_round_trips_through_the_serving_loader() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet, &LENGTHS);
    let ds = LeRobotDataset::open(&root).unwrap();
    let stats = compute_norm_stats(&ds, NormStatsOptions::default(), &mut |_, _| {}).unwrap();
    let path = dir.path().join("assets/ds/norm_stats.json");
    stats.write(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(
        text.starts_with("{\n  \"norm_stats\": {\n    \"state\": {\n      \"mean\": ["),
        "{text}"
    );
    let file = NormStatsFile::from_openpi_json(&path).unwrap();
    for (key, s) in [("state", &stats.state), ("actions", &stats.actions)] {
        assert_eq!(file.stat(key, "mean").unwrap(), s.mean.as_slice());
        assert_eq!(file.stat(key, "std").unwrap(), s.std.as_slice());
        assert_eq!(file.stat(key, "q01").unwrap(), s.q01.as_slice());
        assert_eq!(file.stat(key, "q99").unwrap(), s.q99.as_slice());
    }
    // The serving normalizer maps the mean to 0 and q01/q99 to ∓1.
    let n = file.normalizer("state", NormMode::MeanStd).unwrap();
    let mean: Vec<f32> = stats.state.mean.iter().map(|&v| v as f32).collect();
    assert!(n.normalize(&mean).unwrap().iter().all(|v| v.abs() < 1e-5));
    let q = file.normalizer("actions", NormMode::Quantiles).unwrap();
    let q99: Vec<f32> = stats.actions.q99.iter().map(|&v| v as f32).collect();
    assert!(q
        .normalize(&q99)
        .unwrap()
        .iter()
        .all(|v| (v - 1.0).abs() < 1e-4));
}

#[test]
fn norm_stats_need_state_and_actions() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut w = DatasetWriter::create(&root, 10.0, 0, 2, &[], ImageStorage::Parquet, "x").unwrap();
    for t in 0..3 {
        w.add_frame(&[], &[t as f32, 1.0], &[], "task").unwrap();
    }
    w.finish().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = compute_norm_stats(&ds, NormStatsOptions::default(), &mut |_, _| {}).unwrap_err();
    assert!(
        e.to_string().contains("no `observation.state` feature"),
        "{e}"
    );
}

/// A LIBERO-sized-per-episode synthetic set without cameras (40 episodes of 100..180 frames,
/// state 8, action 7): arm-like smooth joints with noise, a gripper that is open or closed
/// (±1 / two finger widths), 7-dof delta actions. For comparing quantile methods.
fn write_trajectories(root: &Path) {
    let mut w =
        DatasetWriter::create(root, 20.0, 8, 7, &[], ImageStorage::Parquet, "panda").unwrap();
    let mut seed = 0x2545_f491_u64;
    let mut noise = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 33) as f64 / (1u64 << 31) as f64) - 0.5
    };
    for e in 0..40 {
        let len = 100 + (e * 37) % 80;
        let phase = e as f64 * 0.61;
        let mut prev = [0f64; 6];
        for t in 0..len {
            let u = t as f64 / len as f64;
            let closed = u > 0.35 && u < 0.8;
            let mut s = [0f32; 8];
            let mut a = [0f32; 7];
            for d in 0..6 {
                let x = (0.4 + 0.1 * d as f64) * (2.0 * u + phase + d as f64).sin()
                    + 0.3 * u * (d as f64 - 2.5)
                    + 0.01 * noise();
                if t > 0 {
                    a[d] = ((x - prev[d]) * 20.0 + 0.05 * noise()) as f32;
                }
                prev[d] = x;
                s[d] = x as f32;
            }
            let width = if closed { 0.004 } else { 0.039 } + 0.0005 * noise();
            s[6] = width as f32;
            s[7] = -width as f32;
            a[6] = if closed { 1.0 } else { -1.0 };
            w.add_frame(&s, &a, &[], "put the bowl on the plate")
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
}

/// Writes this file's dataset (images in parquet) and [`write_trajectories`] under
/// `$STRATA_SAMPLE_DIR/{dataset_tools,trajectories}` to compute their statistics with numpy /
/// openpi's RunningStats:
/// `STRATA_SAMPLE_DIR=/tmp/s cargo test -p strata-data --test dataset_tools write_sample -- --ignored`.
#[test]
#[ignore]
fn write_sample() {
    let Ok(dir) = std::env::var("STRATA_SAMPLE_DIR") else {
        println!("skipped: STRATA_SAMPLE_DIR is not set");
        return;
    };
    let dir = PathBuf::from(dir);
    write_dataset(&dir.join("dataset_tools"), ImageStorage::Parquet, &LENGTHS);
    write_trajectories(&dir.join("trajectories"));
}
