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

/// Runs `check_server.py PORT ARGS...` against a tiny server started with `serve_args`.
fn client_check(serve_args: &[&str], args: &[&str]) {
    let py = openpi_python::openpi_python(Path::new(REPO));
    let server = server::start(serve_args);
    let out = Command::new(&py)
        .arg(Path::new(REPO).join("tests/openpi_client/check_server.py"))
        .arg(server.port.to_string())
        .args(args)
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

#[test]
fn real_openpi_client_round_trip() {
    client_check(&[], &[]);
}

/// A real client idle for 2.5 times the server's idle timeout is still served: the server's
/// pings are answered by the `websockets` library on its own (issue 13's idle timeout must not
/// drop a robot that pauses between episodes).
#[test]
fn real_openpi_client_survives_a_pause_beyond_the_idle_timeout() {
    // 2 s leaves the client's background thread 1.3 s to answer each ping even on a loaded
    // 2-core machine (at 1 s a concurrent build starved it once).
    client_check(&["--idle-timeout-s", "2"], &["5"]);
}

/// The same round trip served with `--dtype bf16` on the CPU (bf16 products in every Linear and
/// attention, f32 tensors), where the CPU has AVX512-BF16; elsewhere `cli.rs` checks the refusal.
#[test]
fn real_openpi_client_round_trip_with_bf16_products() {
    if !strata_models::nn::bf16_gemm::available() {
        eprintln!("skipped: this CPU has no AVX512-BF16 (--dtype bf16 is refused here)");
        return;
    }
    client_check(&["--dtype", "bf16"], &[]);
}
