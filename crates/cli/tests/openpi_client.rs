//! `strata serve` against the real openpi client (PyPI `openpi-client==0.1.2`), driven by
//! `tests/openpi_client/check_server.py`. The Python comes from `$STRATA_OPENPI_PYTHON` (`.ci/run`
//! makes that venv) or, when unset, from a venv this test creates under `target/`.

use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "support/server.rs"]
mod server;

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("STRATA_OPENPI_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(REPO).join("target/openpi-venv");
    let py = venv.join("bin/python");
    let ok = py.exists()
        && Command::new(&py)
            .args(["-c", "import openpi_client"])
            .status()
            .is_ok_and(|s| s.success());
    if !ok {
        let st = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&venv)
            .status()
            .expect("python3 is needed for this test");
        assert!(st.success(), "could not create {}", venv.display());
        let st = Command::new(&py)
            .args([
                "-m",
                "pip",
                "install",
                "-q",
                "openpi-client==0.1.2",
                "typing_extensions",
            ])
            .status()
            .unwrap();
        assert!(
            st.success(),
            "pip could not install openpi-client==0.1.2 (PyPI needed)"
        );
    }
    py
}

#[test]
fn real_openpi_client_round_trip() {
    let py = python();
    let server = server::start(&[]);
    let out = Command::new(&py)
        .arg(Path::new(REPO).join("tests/openpi_client/check_server.py"))
        .arg(server.port.to_string())
        .output()
        .unwrap();
    drop(server);
    assert!(
        out.status.success(),
        "client check failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("openpi-client check passed"));
}
