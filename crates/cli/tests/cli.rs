//! The `strata` binary end to end: golden exit codes and the bench JSON.

use std::process::Command;

fn strata() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_strata"));
    c.env_remove("STRATA_GOLDEN_DIR");
    c
}

#[test]
fn golden_passes_on_repo_fixtures() {
    let out = strata().arg("golden").output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("vggt_518") && stdout.contains("geometry_memory"),
        "{stdout}"
    );
    assert!(stdout.contains("golden: 12 passed, 0 failed"), "{stdout}");
}

#[test]
fn golden_exits_nonzero_on_failure() {
    let dir = tempfile::tempdir().unwrap();
    let repo = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/golden");
    std::fs::copy(
        format!("{repo}/vggt_tiny.json"),
        dir.path().join("vggt_tiny.json"),
    )
    .unwrap();
    // Weights file of the other fixture: wrong shapes for this config.
    std::fs::copy(
        format!("{repo}/vggt_518.safetensors"),
        dir.path().join("vggt_tiny.safetensors"),
    )
    .unwrap();
    let out = strata().arg("golden").arg(dir.path()).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("FAIL"), "{stdout}");
    // $STRATA_GOLDEN_DIR adds folders.
    let out = strata()
        .arg("golden")
        .env("STRATA_GOLDEN_DIR", dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("12 passed") && stdout.contains("FAIL"),
        "{stdout}"
    );
}

#[test]
fn bench_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("b.json");
    let out = strata()
        .args([
            "bench",
            "vggt",
            "--embed-dim",
            "32",
            "--depth",
            "1",
            "--heads",
            "2",
            "--img-size",
            "56",
        ])
        .args(["--runs", "3", "--warmup", "0", "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(v["runs"], 3);
    assert_eq!(v["times_ms"].as_array().unwrap().len(), 3);
    assert!(v["median_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(v["config"]["embed_dim"], 32);
    assert_eq!(v["tokens_per_view"], 5 + 16);
    assert!(v["peak_rss_bytes"].as_u64().unwrap() > 0);
}
