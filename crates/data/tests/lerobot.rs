//! LeRobot reader / writer round trips (v3.0 with mp4 or in-parquet images, a hand-made v2.1
//! layout), error messages, and decoding of an AV1 clip made by the ffmpeg CLI as lerobot does.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use arrow_array::builder::{Float64Builder, ListBuilder};
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use strata_data::video::{self, VideoEncoder, VideoOptions};
use strata_data::{DatasetWriter, Error, Image, ImageStorage, LeRobotDataset};

const MAIN: &str = "observation.images.image";
const WRIST: &str = "observation.images.wrist_image";
const LENGTHS: [usize; 3] = [12, 9, 15];
const STATE_DIM: usize = 4;
const ACTION_DIM: usize = 3;

/// The flat colour of (episode, frame): red encodes the episode, green the frame.
fn colour(ep: usize, t: usize) -> [u8; 3] {
    [(40 + 70 * ep) as u8, (30 + 10 * t) as u8, 128]
}

fn wrist_colour(ep: usize, t: usize) -> [u8; 3] {
    let [r, g, b] = colour(ep, t);
    [255 - r, b, 255 - g]
}

fn state(ep: usize, t: usize) -> Vec<f32> {
    (0..STATE_DIM)
        .map(|i| (ep * 100 + t) as f32 + 0.25 * i as f32)
        .collect()
}

fn action(ep: usize, t: usize) -> Vec<f32> {
    (0..ACTION_DIM)
        .map(|i| -((ep * 100 + t) as f32) - 0.5 * i as f32)
        .collect()
}

fn task_of(ep: usize, t: usize) -> &'static str {
    match ep {
        1 if t >= 5 => "close the drawer",
        1 => "open the drawer",
        _ => "pick up the red block",
    }
}

fn write_dataset(root: &Path, storage: ImageStorage) -> PathBuf {
    let mut w = DatasetWriter::create(
        root,
        10.0,
        STATE_DIM,
        ACTION_DIM,
        &[(MAIN, 48, 64), (WRIST, 32, 32)],
        storage,
        "panda",
    )
    .unwrap();
    for (ep, &len) in LENGTHS.iter().enumerate() {
        for t in 0..len {
            let images = [
                Image::filled(48, 64, colour(ep, t)),
                Image::filled(32, 32, wrist_colour(ep, t)),
            ];
            w.add_frame(&state(ep, t), &action(ep, t), &images, task_of(ep, t))
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap()
}

fn assert_colour(img: &Image, want: [u8; 3], tol: f64, what: &str) {
    let m = img.mean_rgb();
    for c in 0..3 {
        assert!(
            (m[c] - want[c] as f64).abs() <= tol,
            "{what}: mean colour {m:?}, expected {want:?} ± {tol}"
        );
    }
}

fn check_dataset(ds: &LeRobotDataset, tol: f64) {
    assert_eq!(ds.version(), "v3.0");
    assert_eq!(ds.fps(), 10.0);
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.num_frames(), LENGTHS.iter().sum::<usize>());
    assert_eq!(ds.camera_keys(), [MAIN, WRIST]);
    assert_eq!((ds.state_dim(), ds.action_dim()), (STATE_DIM, ACTION_DIM));
    assert_eq!(
        ds.tasks(),
        [
            "pick up the red block",
            "open the drawer",
            "close the drawer"
        ]
    );
    let mut from = 0;
    for (e, ep) in ds.episodes().iter().enumerate() {
        assert_eq!(
            (ep.index, ep.length, ep.dataset_from_index),
            (e, LENGTHS[e], from)
        );
        from += ep.length;
        for t in 0..ep.length {
            assert_eq!(ds.state(e, t).unwrap(), state(e, t));
            assert_eq!(ds.action(e, t).unwrap(), action(e, t));
            assert_eq!(ds.task(e, t).unwrap(), task_of(e, t));
        }
    }
    assert_eq!(
        ds.episodes()[1].tasks,
        ["open the drawer", "close the drawer"]
    );
    assert_eq!(ds.episodes()[1].task_index, 1);
    assert_eq!(ds.episodes()[2].tasks, ["pick up the red block"]);

    // Action chunks: padded with the last action past the end.
    let (acts, pad) = ds.action_chunk(1, 6, 5).unwrap();
    assert_eq!(pad, [false, false, false, true, true]);
    assert_eq!(acts[0], action(1, 6));
    assert_eq!(acts[2], action(1, 8));
    assert_eq!(acts[3], action(1, 8));
    assert_eq!(acts[4], action(1, 8));
    let (acts, pad) = ds.action_chunk(0, 0, 3).unwrap();
    assert_eq!(pad, [false; 3]);
    assert_eq!(acts[2], action(0, 2));

    // Rows for statistics.
    let rows = ds.state_rows(&[0, 2]);
    assert_eq!(rows.len(), LENGTHS[0] + LENGTHS[2]);
    assert_eq!(rows[LENGTHS[0]], &state(2, 0)[..]);
    assert_eq!(ds.action_rows(&[1]).len(), LENGTHS[1]);

    // Images: size and colour; the middle of episode 2 comes from episode 2.
    let imgs = ds.images(2, 7).unwrap();
    assert_eq!(imgs.len(), 2);
    assert_eq!((imgs[0].height, imgs[0].width), (48, 64));
    assert_eq!((imgs[1].height, imgs[1].width), (32, 32));
    assert_colour(&imgs[0], colour(2, 7), tol, "episode 2 frame 7 main");
    assert_colour(&imgs[1], wrist_colour(2, 7), tol, "episode 2 frame 7 wrist");
    // Random access across episodes, with a cache too small to hold them.
    ds.set_cache_segments(1);
    for &(e, t) in &[(1, 0), (0, 11), (2, 14), (1, 8), (0, 0), (2, 3), (1, 4)] {
        let img = &ds.images(e, t).unwrap()[0];
        assert_colour(img, colour(e, t), tol, &format!("episode {e} frame {t}"));
    }
    ds.set_cache_segments(8);
    let all = ds.episode_images(1, WRIST).unwrap();
    assert_eq!(all.len(), LENGTHS[1]);
    for (t, img) in all.iter().enumerate() {
        assert_colour(
            img,
            wrist_colour(1, t),
            tol,
            &format!("episode 1 frame {t} wrist"),
        );
    }
    // Cached frames equal freshly decoded ones.
    assert_eq!(ds.images(1, 3).unwrap()[1], all[3]);

    // Out of range.
    assert!(matches!(ds.state(3, 0), Err(Error::Input(_))));
    let e = ds.images(0, LENGTHS[0]).unwrap_err().to_string();
    assert!(e.contains("frame 12 out of range"), "{e}");
    assert!(ds.episode_images(0, "observation.images.nope").is_err());

    // stats.json.
    let stats = ds.stats_json().expect("stats.json");
    let s = &stats["observation.state"];
    assert_eq!(s["count"][0], 36);
    assert_eq!(s["min"][1], 0.25);
    assert_eq!(s["max"][0], 214.0);
    assert!(s["q01"].is_array() && s["q99"].is_array() && s["std"].is_array());
    let img = &stats[MAIN];
    assert_eq!(img["mean"].as_array().unwrap().len(), 3);
    assert!((img["max"][0][0][0].as_f64().unwrap() - 180.0 / 255.0).abs() < 1e-9);
    assert_eq!(stats["index"]["max"][0], 35.0);
}

#[test]
fn dataset_is_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<LeRobotDataset>();
}

#[test]
fn v30_video_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Video);
    for f in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.images.image/chunk-000/file-000.mp4",
        "videos/observation.images.wrist_image/chunk-000/file-000.mp4",
    ] {
        assert!(root.join(f).is_file(), "{f} missing");
    }
    let ds = LeRobotDataset::open(&root).unwrap();
    // Flat colours survive yuv420p + AV1 (CRF 30) within a few levels.
    check_dataset(&ds, 6.0);
    let seg = ds.episodes()[2].videos[0].as_ref().unwrap();
    assert!((seg.from_timestamp - 2.1).abs() < 1e-9 && (seg.to_timestamp - 3.6).abs() < 1e-9);
    let info = ds.info();
    assert_eq!(info["features"][MAIN]["dtype"], "video");
    assert_eq!(
        info["features"][MAIN]["shape"],
        serde_json::json!([48, 64, 3])
    );
    assert_eq!(info["features"][MAIN]["info"]["video.pix_fmt"], "yuv420p");
    assert_eq!(
        info["video_path"],
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    );
    let v = video::probe(&seg.path).unwrap();
    assert_eq!((v.width, v.height, v.fps), (64, 48, 10.0));
    let frames = video::decode_all(&seg.path).unwrap();
    assert_eq!(frames.len(), 36);
    for (i, (t, _)) in frames.iter().enumerate() {
        assert!((t - i as f64 / 10.0).abs() < 1e-3, "frame {i} at {t}");
    }
}

#[test]
fn v30_parquet_images_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet);
    assert!(!root.join("videos").exists());
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.info()["features"][WRIST]["dtype"], "image");
    assert!(ds.info()["video_path"].is_null());
    // PNG is lossless.
    check_dataset(&ds, 0.0);
    assert!(ds.episodes()[0].videos.iter().all(Option::is_none));
}

/// What a pyarrow writer may produce: the task string as the pandas index column
/// `__index_level_0__`, state as List<Float64>.
#[test]
fn v30_tasks_index_level_column() {
    let dir = tempfile::tempdir().unwrap();
    let root = write_dataset(&dir.path().join("ds"), ImageStorage::Parquet);
    let schema = Arc::new(Schema::new(vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("__index_level_0__", DataType::Utf8, true),
    ]));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(Int64Array::from(vec![2, 0, 1])) as ArrayRef,
            Arc::new(StringArray::from(vec![
                "close the drawer",
                "pick up the red block",
                "open the drawer",
            ])),
        ],
    )
    .unwrap();
    write_parquet(&root.join("meta/tasks.parquet"), &batch);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.tasks()[2], "close the drawer");
    assert_eq!(ds.task(1, 6).unwrap(), "close the drawer");
}

fn write_parquet(path: &Path, batch: &RecordBatch) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut w = ArrowWriter::try_new(File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

fn list_f64(rows: &[Vec<f32>]) -> ArrayRef {
    let mut b = ListBuilder::new(Float64Builder::new());
    for r in rows {
        for &v in r {
            b.values().append_value(v as f64);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// A v2.1 dataset by hand: per-episode parquet (state as List<Float64>, action as
/// List<Float64>), tasks.jsonl, episodes.jsonl, one mp4 per episode and camera.
/// `bad_row`: (episode, frame) whose state gets one value too few.
fn write_v21(root: &Path, bad_row: Option<(usize, usize)>) {
    let meta = root.join("meta");
    std::fs::create_dir_all(&meta).unwrap();
    let info = serde_json::json!({
        "codebase_version": "v2.1",
        "robot_type": "panda",
        "total_episodes": 3, "total_frames": 36, "total_tasks": 3, "total_videos": 3,
        "total_chunks": 1, "chunks_size": 1000, "fps": 10,
        "splits": {"train": "0:3"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.images.image": {"dtype": "video", "shape": [48, 64, 3],
                "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": null},
            "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": null},
            "timestamp": {"dtype": "float32", "shape": [1], "names": null},
            "frame_index": {"dtype": "int64", "shape": [1], "names": null},
            "episode_index": {"dtype": "int64", "shape": [1], "names": null},
            "index": {"dtype": "int64", "shape": [1], "names": null},
            "task_index": {"dtype": "int64", "shape": [1], "names": null}
        }
    });
    std::fs::write(
        meta.join("info.json"),
        serde_json::to_string_pretty(&info).unwrap(),
    )
    .unwrap();
    let tasks = [
        "pick up the red block",
        "open the drawer",
        "close the drawer",
    ];
    let lines: Vec<String> = tasks
        .iter()
        .enumerate()
        .map(|(i, t)| serde_json::json!({"task_index": i, "task": t}).to_string())
        .collect();
    std::fs::write(meta.join("tasks.jsonl"), lines.join("\n") + "\n").unwrap();
    let mut eps = Vec::new();
    let mut index = 0i64;
    for (ep, &len) in LENGTHS.iter().enumerate() {
        let mut ep_tasks: Vec<&str> = Vec::new();
        for t in 0..len {
            if !ep_tasks.contains(&task_of(ep, t)) {
                ep_tasks.push(task_of(ep, t));
            }
        }
        eps.push(
            serde_json::json!({"episode_index": ep, "tasks": ep_tasks, "length": len}).to_string(),
        );
        let states: Vec<Vec<f32>> = (0..len)
            .map(|t| {
                let mut s = state(ep, t);
                if bad_row == Some((ep, t)) {
                    s.pop();
                }
                s
            })
            .collect();
        let actions: Vec<Vec<f32>> = (0..len).map(|t| action(ep, t)).collect();
        let task_idx: Vec<i64> = (0..len)
            .map(|t| tasks.iter().position(|s| *s == task_of(ep, t)).unwrap() as i64)
            .collect();
        let schema = Arc::new(Schema::new(vec![
            Field::new(
                "observation.state",
                DataType::new_list(DataType::Float64, true),
                true,
            ),
            Field::new("action", DataType::new_list(DataType::Float64, true), true),
            Field::new("timestamp", DataType::Float32, true),
            Field::new("frame_index", DataType::Int64, true),
            Field::new("episode_index", DataType::Int64, true),
            Field::new("index", DataType::Int64, true),
            Field::new("task_index", DataType::Int64, true),
        ]));
        // Rows deliberately reversed: the reader orders by frame_index.
        let rev = |v: Vec<i64>| {
            Arc::new(Int64Array::from(v.into_iter().rev().collect::<Vec<_>>())) as ArrayRef
        };
        let mut s_rev = states.clone();
        s_rev.reverse();
        let mut a_rev = actions.clone();
        a_rev.reverse();
        let batch = RecordBatch::try_new(
            schema,
            vec![
                list_f64(&s_rev),
                list_f64(&a_rev),
                Arc::new(Float32Array::from(
                    (0..len).rev().map(|t| t as f32 / 10.0).collect::<Vec<_>>(),
                )),
                rev((0..len as i64).collect()),
                rev(vec![ep as i64; len]),
                rev((index..index + len as i64).collect()),
                rev(task_idx),
            ],
        )
        .unwrap();
        write_parquet(
            &root.join(format!("data/chunk-000/episode_{ep:06}.parquet")),
            &batch,
        );
        let mp4 = root.join(format!("videos/chunk-000/{MAIN}/episode_{ep:06}.mp4"));
        let mut enc = VideoEncoder::create(&mp4, 64, 48, 10.0, &VideoOptions::default()).unwrap();
        for t in 0..len {
            enc.push(&Image::filled(48, 64, colour(ep, t))).unwrap();
        }
        assert_eq!(enc.finish().unwrap(), len);
        index += len as i64;
    }
    std::fs::write(meta.join("episodes.jsonl"), eps.join("\n") + "\n").unwrap();
}

#[test]
fn v21_layout_loads() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("v21");
    write_v21(&root, None);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.version(), "v2.1");
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.num_frames(), 36);
    assert_eq!(ds.camera_keys(), [MAIN]);
    assert_eq!(ds.tasks().len(), 3);
    assert!(ds.stats_json().is_none());
    for (e, &len) in LENGTHS.iter().enumerate() {
        assert_eq!(
            ds.episodes()[e].dataset_from_index,
            LENGTHS[..e].iter().sum::<usize>()
        );
        for t in 0..len {
            assert_eq!(ds.state(e, t).unwrap(), state(e, t));
            assert_eq!(ds.action(e, t).unwrap(), action(e, t));
            assert_eq!(ds.task(e, t).unwrap(), task_of(e, t));
        }
    }
    assert_eq!(
        ds.episodes()[1].tasks,
        ["open the drawer", "close the drawer"]
    );
    let (_, pad) = ds.action_chunk(2, 13, 4).unwrap();
    assert_eq!(pad, [false, false, true, true]);
    let seg = ds.episodes()[1].videos[0].as_ref().unwrap();
    assert!(seg
        .path
        .ends_with("videos/chunk-000/observation.images.image/episode_000001.mp4"));
    assert_eq!(seg.from_timestamp, 0.0);
    let img = &ds.images(1, 4).unwrap()[0];
    assert_eq!((img.height, img.width), (48, 64));
    assert_colour(img, colour(1, 4), 6.0, "v2.1 episode 1 frame 4");
    let all = ds.episode_images(2, MAIN).unwrap();
    assert_eq!(all.len(), LENGTHS[2]);
    assert_colour(&all[14], colour(2, 14), 6.0, "v2.1 episode 2 frame 14");
}

fn open_err(root: &Path) -> String {
    match LeRobotDataset::open(root) {
        Ok(_) => panic!("{} opened but should not", root.display()),
        Err(e) => e.to_string(),
    }
}

fn edit_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();

    // Missing info.json.
    let e = open_err(&dir.path().join("nothing-here"));
    assert!(e.contains("meta/info.json") && e.contains("missing"), "{e}");

    // Unknown and old codebase versions.
    let root = write_dataset(&dir.path().join("a"), ImageStorage::Video);
    edit_info(&root, |v| v["codebase_version"] = "v9.9".into());
    let e = open_err(&root);
    assert!(e.contains("unknown codebase_version \"v9.9\""), "{e}");
    edit_info(&root, |v| v["codebase_version"] = "v2.0".into());
    let e = open_err(&root);
    assert!(e.contains("\"v2.0\" is not supported"), "{e}");

    // info.json says the state has 5 values, the parquet (fixed-size lists) has 4.
    edit_info(&root, |v| {
        v["codebase_version"] = "v3.0".into();
        v["features"]["observation.state"]["shape"] = serde_json::json!([5]);
    });
    let e = open_err(&root);
    assert!(
        e.contains("data/chunk-000/file-000.parquet")
            && e.contains("\"observation.state\"")
            && e.contains("has 4 values")
            && e.contains("shape [5]"),
        "{e}"
    );
    edit_info(&root, |v| {
        v["features"]["observation.state"]["shape"] = serde_json::json!([4])
    });
    LeRobotDataset::open(&root).unwrap();

    // A missing mp4.
    let mp4 = root.join("videos/observation.images.wrist_image/chunk-000/file-000.mp4");
    std::fs::remove_file(&mp4).unwrap();
    let e = open_err(&root);
    assert!(
        e.contains("missing mp4") && e.contains("wrist_image/chunk-000/file-000.mp4"),
        "{e}"
    );

    // A v2.1 state row with one value too few: file, column and row are named.
    let v21 = dir.path().join("v21");
    write_v21(&v21, Some((1, 3)));
    let e = open_err(&v21);
    // Rows are written in reverse, so frame 3 of the 9-frame episode is parquet row 5.
    assert!(
        e.contains("episode_000001.parquet")
            && e.contains("column \"observation.state\", row 5")
            && e.contains("has 3 values"),
        "{e}"
    );

    // A data file that disagrees with the episode metadata.
    let root = write_dataset(&dir.path().join("b"), ImageStorage::Parquet);
    edit_info(&root, |v| v["total_frames"] = 35.into());
    let e = open_err(&root);
    assert!(
        e.contains("total_frames is 35 but the dataset holds 36"),
        "{e}"
    );
}

/// Encodes `testsrc2` with the ffmpeg CLI; `None` (with the reason printed) when the binary or the
/// encoder is missing.
fn ffmpeg_clip(dir: &Path, size: usize, frames: usize, codec_args: &[&str]) -> Option<PathBuf> {
    let out = dir.join(format!("testsrc2_{size}_{}.mp4", codec_args[1]));
    let res = Command::new("ffmpeg")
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
        .args(codec_args)
        .args(["-pix_fmt", "yuv420p"])
        .arg(&out)
        .output();
    match res {
        Err(e) => {
            println!("skipped: no ffmpeg binary ({e})");
            None
        }
        Ok(o) if !o.status.success() => {
            println!(
                "skipped: ffmpeg cannot encode with {:?}: {}",
                codec_args,
                String::from_utf8_lossy(&o.stderr).trim()
            );
            None
        }
        Ok(_) => Some(out),
    }
}

/// lerobot's video settings.
const LEROBOT_AV1: &[&str] = &["-c:v", "libsvtav1", "-g", "2", "-crf", "30"];

/// Clips made by the ffmpeg CLI — AV1 as lerobot makes its videos (libsvtav1, g=2, crf 30), H.264
/// with x264's defaults (GOP 250, B-frames) and MPEG-4 part 2 — decode frame-exact, and a seek
/// gives exactly the frames of a full decode. AV1 decodes in every build (rav1d); H.264 and
/// MPEG-4 need the `ffmpeg` feature and are otherwise errors naming file, codec and feature.
#[test]
fn clips_from_ffmpeg_cli() {
    let dir = tempfile::tempdir().unwrap();
    let clips: [(&[&str], &str); 3] = [
        (LEROBOT_AV1, "av1"),
        (&["-c:v", "libx264"], "h264"),
        (&["-c:v", "mpeg4", "-q:v", "3"], "mpeg4"),
    ];
    for (args, codec) in clips {
        let Some(clip) = ffmpeg_clip(dir.path(), 64, 20, args) else {
            continue;
        };
        let info = video::probe(&clip).unwrap();
        assert_eq!(
            (info.codec.as_str(), info.width, info.height),
            (codec, 64, 64)
        );
        assert_eq!(info.fps, 10.0);
        if codec != "av1" && !cfg!(feature = "ffmpeg") {
            let e = video::decode_all(&clip).unwrap_err().to_string();
            assert!(
                e.contains(&format!("testsrc2_64_{}.mp4", args[1]))
                    && e.contains(codec)
                    && e.contains("`ffmpeg` feature"),
                "{e}"
            );
            continue;
        }
        let all = video::decode_all(&clip).unwrap();
        assert_eq!(all.len(), 20, "{codec}");
        for (i, (t, img)) in all.iter().enumerate() {
            assert!(
                (t - i as f64 / 10.0).abs() < 1e-6,
                "{codec}: frame {i} at {t}"
            );
            assert_eq!(
                (img.height, img.width, img.data.len()),
                (64, 64, 64 * 64 * 3)
            );
        }
        // testsrc2 changes every frame.
        assert_ne!(all[4].1, all[5].1);
        let some = video::decode_frames(&clip, &[0.5, 1.0, 1.9], 0.05).unwrap();
        assert_eq!(some[0], all[5].1, "{codec}: frame 5 after a seek");
        assert_eq!(some[1], all[10].1, "{codec}: frame 10 after a seek");
        assert_eq!(some[2], all[19].1, "{codec}: frame 19 after a seek");
        let e = video::decode_frames(&clip, &[2.5], 0.05)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("testsrc2_64_{}.mp4", args[1]))
                && e.contains("no frame at timestamp 2.5000"),
            "{e}"
        );
    }
    let e = video::decode_all(dir.path().join("none.mp4"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.mp4: video file not found"), "{e}");
}

fn time_ms(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e3
}

/// Decode cost at LIBERO's size through the public API and the dataset reader (run with
/// `--ignored --nocapture`; `strata bench video` measures the decoders themselves).
#[test]
#[ignore]
fn decode_timing() {
    let dir = tempfile::tempdir().unwrap();
    let n = 100;
    let ours = dir.path().join("encoder.mp4");
    let mut enc = VideoEncoder::create(&ours, 256, 256, 10.0, &VideoOptions::default()).unwrap();
    for t in 0..n {
        let mut img = Image::filled(256, 256, [0, 0, 0]);
        for (i, px) in img.data.iter_mut().enumerate() {
            *px = ((i / 3 % 256 + i / 768 + 3 * t) % 256) as u8;
        }
        enc.push(&img).unwrap();
    }
    let name = format!("{} (VideoEncoder)", enc.codec());
    enc.finish().unwrap();
    let mut clips = vec![(name.as_str(), ours)];
    if let Some(av1) = ffmpeg_clip(dir.path(), 256, n, LEROBOT_AV1) {
        clips.push(("av1 (libsvtav1 -g 2 -crf 30)", av1));
    }
    for (name, clip) in clips {
        let times: Vec<f64> = (0..n).map(|i| i as f64 / 10.0).collect();
        let reps = 20;
        let one = (0..reps)
            .map(|i| {
                let t = times[(i * 37 + 11) % n];
                time_ms(|| {
                    video::decode_frames(&clip, &[t], 0.05).unwrap();
                })
            })
            .sum::<f64>()
            / reps as f64;
        let seg = (0..3)
            .map(|_| {
                time_ms(|| {
                    assert_eq!(video::decode_frames(&clip, &times, 0.05).unwrap().len(), n);
                })
            })
            .fold(f64::INFINITY, f64::min);
        println!(
            "{name}: one 256x256 frame (open + seek + decode + RGB) {one:.2} ms; {n}-frame segment {seg:.1} ms ({:.2} ms/frame)",
            seg / n as f64
        );
    }

    // Through the dataset: two 256x256 cameras, 3 episodes of 100 frames.
    let root = dir.path().join("ds");
    let cams = [(MAIN, 256, 256), (WRIST, 256, 256)];
    let mut w = DatasetWriter::create(&root, 10.0, 1, 1, &cams, ImageStorage::Video, "x").unwrap();
    for e in 0..3 {
        for t in 0..n {
            let img = Image::filled(256, 256, colour(e, t % 20));
            w.add_frame(&[0.0], &[0.0], &[img.clone(), img], "task")
                .unwrap();
        }
        w.end_episode().unwrap();
    }
    w.finish().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let cold = time_ms(|| {
        ds.images(1, 50).unwrap();
    });
    let warm = time_ms(|| {
        ds.images(1, 50).unwrap();
    });
    let seg = time_ms(|| {
        ds.episode_images(2, MAIN).unwrap();
    });
    println!(
        "LeRobotDataset::images (2 cameras, 256x256): first access {cold:.2} ms, cached {warm:.3} ms; episode_images ({n} frames) {seg:.1} ms"
    );
}

/// Writes the test datasets (video and parquet storage) under `$STRATA_SAMPLE_DIR` to inspect
/// them with other tools (pyarrow, lerobot): `STRATA_SAMPLE_DIR=/tmp/s cargo test -p strata-data
/// --test lerobot write_sample_datasets -- --ignored`.
#[test]
#[ignore]
fn write_sample_datasets() {
    let Ok(dir) = std::env::var("STRATA_SAMPLE_DIR") else {
        println!("skipped: STRATA_SAMPLE_DIR is not set");
        return;
    };
    let dir = PathBuf::from(dir);
    write_dataset(&dir.join("video"), ImageStorage::Video);
    write_dataset(&dir.join("parquet"), ImageStorage::Parquet);
    write_v21(&dir.join("v21"), None);
}

/// Opens the dataset at `$STRATA_LEROBOT_DATASET` (e.g. a LIBERO download or a pyarrow-written
/// one), prints a summary and decodes a few frames.
#[test]
#[ignore]
fn open_external_dataset() {
    let Ok(root) = std::env::var("STRATA_LEROBOT_DATASET") else {
        println!("skipped: STRATA_LEROBOT_DATASET is not set");
        return;
    };
    let t = Instant::now();
    let ds = LeRobotDataset::open(&root).unwrap();
    println!(
        "{root}: {} {} episodes, {} frames, {} tasks, cameras {:?}, state {}, action {} (opened in {:.2} s)",
        ds.version(),
        ds.num_episodes(),
        ds.num_frames(),
        ds.tasks().len(),
        ds.camera_keys(),
        ds.state_dim(),
        ds.action_dim(),
        t.elapsed().as_secs_f64()
    );
    let last = ds.num_episodes() - 1;
    for (e, t) in [(0, 0), (last, ds.episodes()[last].length / 2)] {
        let imgs = ds.images(e, t).unwrap();
        println!(
            "episode {e} frame {t}: task {:?}, state {:?}, images {:?}",
            ds.task(e, t).unwrap(),
            ds.state(e, t).unwrap(),
            imgs.iter()
                .map(|i| (i.height, i.width, i.mean_rgb()))
                .collect::<Vec<_>>()
        );
    }
}
