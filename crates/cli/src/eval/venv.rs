//! `strata eval libero-venv`: the LIBERO venv from the compiled-in `tools/libero/make_venv.sh`.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context};
use clap::Args;

/// `tools/libero/make_venv.sh` and its pinned requirements, for `strata eval libero-venv`.
const VENV_FILES: [(&str, &str); 2] = [
    (
        "make_venv.sh",
        include_str!("../../../../tools/libero/make_venv.sh"),
    ),
    (
        "requirements.txt",
        include_str!("../../../../tools/libero/requirements.txt"),
    ),
];

#[derive(Args)]
pub struct VenvArgs {
    /// Folder of the new venv (re-running on a finished one does nothing).
    dir: PathBuf,
}

/// Writes the compiled-in make_venv.sh + requirements.txt to a temporary folder and runs it.
pub(super) fn run(a: VenvArgs) -> anyhow::Result<()> {
    let work = tempfile::tempdir()?;
    for (name, text) in VENV_FILES {
        std::fs::write(work.path().join(name), text)?;
    }
    let status = Command::new("bash")
        .arg(work.path().join("make_venv.sh"))
        .arg(&a.dir)
        .status()
        .context("running bash (needed to make the LIBERO venv)")?;
    if !status.success() {
        bail!(
            "making the LIBERO venv in {} failed ({status}; its output is above)",
            a.dir.display()
        );
    }
    println!(
        "LIBERO venv ready: pass --python {} (rendering also needs `apt-get install -y libosmesa6`)",
        a.dir.join("bin/python").display()
    );
    Ok(())
}
