//! `strata serve` against the real openpi client (PyPI `openpi-client==0.1.2`), driven by
//! `tests/openpi_client/check_server.py`. The Python comes from `tests/support/openpi_python.rs`
//! (`$STRATA_OPENPI_PYTHON`, which `tools/test.sh` sets, else `target/openpi-venv`).

use std::path::Path;
use std::process::Command;

#[path = "../../../tests/support/openpi_python.rs"]
mod openpi_python;

#[path = "support/server.rs"]
mod server;

const REPO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

#[test]
fn real_openpi_client_round_trip() {
    let py = openpi_python::openpi_python(Path::new(REPO));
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
