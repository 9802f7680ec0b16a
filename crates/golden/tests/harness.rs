//! The harness itself: a broken or mismatching fixture must fail, never pass or skip.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::Value;
use strata_golden::{discover, env_fixture_dirs, repo_fixture_dir, run_dirs, Status};

fn copy_tiny(dir: &Path) -> (Value, HashMap<String, Tensor>) {
    let src = repo_fixture_dir().unwrap();
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("vggt_tiny.json")).unwrap())
            .unwrap();
    let tensors =
        candle_core::safetensors::load(src.join("vggt_tiny.safetensors"), &Device::Cpu).unwrap();
    write(dir, "vggt_tiny", &json, &tensors);
    (json, tensors)
}

fn write(dir: &Path, name: &str, json: &Value, tensors: &HashMap<String, Tensor>) {
    let mut json = json.clone();
    json["file"] = Value::String(format!("{name}.safetensors"));
    std::fs::write(dir.join(format!("{name}.json")), json.to_string()).unwrap();
    candle_core::safetensors::save(tensors, dir.join(format!("{name}.safetensors"))).unwrap();
}

/// Runs the folder and returns (status, output, note) per line.
fn run(dir: &Path) -> Vec<(Status, String, String)> {
    run_dirs(&[dir.to_path_buf()])
        .unwrap()
        .lines
        .into_iter()
        .map(|l| (l.status, l.output, l.note))
        .collect()
}

#[test]
fn intact_copy_passes() {
    let dir = tempfile::tempdir().unwrap();
    copy_tiny(dir.path());
    let lines = run(dir.path());
    assert_eq!(lines.len(), 6);
    assert!(lines.iter().all(|l| l.0 == Status::Pass), "{lines:?}");
}

#[test]
fn wrong_expected_values_fail() {
    let dir = tempfile::tempdir().unwrap();
    let (json, mut t) = copy_tiny(dir.path());
    let gm = t["output.geometry_memory"].clone();
    t.insert("output.geometry_memory".into(), (gm * 1.01).unwrap());
    write(dir.path(), "vggt_tiny", &json, &t);
    let lines = run(dir.path());
    let gm = lines.iter().find(|l| l.1 == "geometry_memory").unwrap();
    assert_eq!(gm.0, Status::Fail);
    assert_eq!(lines.iter().filter(|l| l.0 == Status::Fail).count(), 1);
}

#[test]
fn missing_output_tensor_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (json, mut t) = copy_tiny(dir.path());
    t.remove("output.output_list_0");
    write(dir.path(), "vggt_tiny", &json, &t);
    let lines = run(dir.path());
    assert_eq!(lines.len(), 1);
    assert_eq!(lines[0].0, Status::Fail);
    assert!(
        lines[0].2.contains("output.output_list_0 is missing"),
        "{lines:?}"
    );
}

#[test]
fn required_output_absent_from_fixture_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (mut json, mut t) = copy_tiny(dir.path());
    t.remove("output.geometry_memory");
    json["outputs"]
        .as_object_mut()
        .unwrap()
        .remove("geometry_memory");
    write(dir.path(), "vggt_tiny", &json, &t);
    let lines = run(dir.path());
    let fail = lines
        .iter()
        .find(|l| l.0 == Status::Fail)
        .expect("a FAIL line");
    assert!(
        fail.2
            .contains("lacks required output output.geometry_memory"),
        "{lines:?}"
    );
}

#[test]
fn unreadable_config_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (mut json, t) = copy_tiny(dir.path());
    json["config"]["aggregator"]
        .as_object_mut()
        .unwrap()
        .remove("embed_dim");
    write(dir.path(), "vggt_tiny", &json, &t);
    let lines = run(dir.path());
    assert!(
        lines
            .iter()
            .any(|l| l.0 == Status::Fail && l.2.contains("config.aggregator.embed_dim is missing")),
        "{lines:?}"
    );

    // A json that is not JSON at all.
    std::fs::write(dir.path().join("vggt_tiny.json"), "{ not json").unwrap();
    let lines = run(dir.path());
    assert_eq!(lines[0].0, Status::Fail);
    assert!(lines[0].2.contains("parsing"), "{lines:?}");
}

#[test]
fn no_usable_tolerance_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (mut json, t) = copy_tiny(dir.path());
    json.as_object_mut().unwrap().remove("tolerance");
    write(dir.path(), "vggt_tiny", &json, &t);
    let lines = run(dir.path());
    assert_eq!(lines[0].0, Status::Fail);
    assert!(lines[0].2.contains("no usable tolerance"), "{lines:?}");
}

#[test]
fn safetensors_without_json_fails_and_unknown_prefixes_are_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let (json, t) = copy_tiny(dir.path());
    candle_core::safetensors::save(&t, dir.path().join("vggt_orphan.safetensors")).unwrap();
    write(dir.path(), "other_model", &json, &t);
    std::fs::write(dir.path().join("README.md"), "not a fixture").unwrap();
    let found = discover(&[dir.path().to_path_buf()]).unwrap();
    let names: Vec<_> = found.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["vggt_orphan", "vggt_tiny"]);
    let report = run_dirs(&[dir.path().to_path_buf()]).unwrap();
    let orphan: Vec<_> = report
        .lines
        .iter()
        .filter(|l| l.fixture == "vggt_orphan")
        .collect();
    assert_eq!(orphan.len(), 1);
    assert_eq!(orphan[0].status, Status::Fail);
}

#[test]
fn fixture_for_another_model_fails() {
    // A dhash_ name on a VGGT fixture: the dHash runner cannot read its config.
    let dir = tempfile::tempdir().unwrap();
    let (json, t) = copy_tiny(dir.path());
    write(dir.path(), "dhash_wrong", &json, &t);
    let report = run_dirs(&[dir.path().to_path_buf()]).unwrap();
    let lines: Vec<_> = report
        .lines
        .iter()
        .filter(|l| l.fixture == "dhash_wrong")
        .collect();
    assert!(lines.iter().all(|l| l.status == Status::Fail), "{lines:?}");
    assert!(lines
        .iter()
        .any(|l| l.note.contains("lacks required output output.bits")));
    assert!(
        lines
            .iter()
            .any(|l| l.note.contains("config.hash_rows is missing")),
        "{lines:?}"
    );
}

#[test]
fn env_dirs_are_colon_separated_and_missing_dirs_error() {
    // SAFETY-free in edition 2021; no other test in this binary reads the variable.
    std::env::set_var("STRATA_GOLDEN_DIR", "/a/b::/c");
    assert_eq!(
        env_fixture_dirs(),
        vec![
            Path::new("/a/b").to_path_buf(),
            Path::new("/c").to_path_buf()
        ]
    );
    std::env::remove_var("STRATA_GOLDEN_DIR");
    assert!(env_fixture_dirs().is_empty());
    let err = discover(&[Path::new("/definitely/not/here").to_path_buf()]).unwrap_err();
    assert!(err.to_string().contains("/definitely/not/here"));
}
