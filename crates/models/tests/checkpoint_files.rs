//! A checkpoint folder whose weights file is not a regular file names the real cause (issue 13).

use strata_models::checkpoint::Checkpoint;

fn open_err(dir: &std::path::Path) -> String {
    Checkpoint::open(dir).unwrap_err().to_string()
}

#[test]
fn weights_that_are_not_files_are_named_as_such() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let weights = dir.join("model.safetensors");
    assert!(open_err(dir).contains("directory holds neither"));
    std::fs::create_dir(&weights).unwrap();
    assert!(open_err(dir).contains("model.safetensors is a directory, not a file"));
    std::fs::remove_dir(&weights).unwrap();
    std::os::unix::fs::symlink("model.safetensors", &weights).unwrap();
    let e = open_err(dir);
    assert!(e.contains("is a symlink that cannot be followed"), "{e}");
    std::fs::remove_file(&weights).unwrap();
    let made = std::process::Command::new("mkfifo")
        .arg(&weights)
        .status()
        .unwrap();
    assert!(made.success());
    assert!(open_err(dir).contains("model.safetensors is a FIFO, not a file"));
}
