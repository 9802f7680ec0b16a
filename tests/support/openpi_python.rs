//! The Python that has the real openpi client (PyPI `openpi-client==0.1.2`), for the tests that
//! talk to it: `$STRATA_OPENPI_PYTHON` (`tools/test.sh` makes that venv), else the venv
//! `target/openpi-venv`, made here from `tests/openpi_client/requirements.txt` when it is missing.
//! A machine where neither works fails the test with what to install; it is never skipped.

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn openpi_python(repo: &Path) -> PathBuf {
    if let Some(p) = std::env::var_os("STRATA_OPENPI_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = repo.join("target/openpi-venv");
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
            .expect("python3 (with venv) is needed for the openpi-client tests");
        assert!(st.success(), "could not create {}", venv.display());
        let st = Command::new(&py)
            .args(["-m", "pip", "install", "-q", "-r"])
            .arg(repo.join("tests/openpi_client/requirements.txt"))
            .status()
            .unwrap();
        assert!(
            st.success(),
            "pip could not install tests/openpi_client/requirements.txt (PyPI needed), or set \
             STRATA_OPENPI_PYTHON to a Python that has openpi-client 0.1.2"
        );
    }
    py
}
