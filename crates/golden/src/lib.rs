//! Golden-fixture harness.
//!
//! A fixture is `<name>.safetensors` + `<name>.json` (format: `tests/fixtures/golden/README.md`,
//! copied from the reference set): weights under their official keys, `input.*` tensors and
//! `output.*` expected tensors, made by the official PyTorch code. [`discover`] finds fixtures by
//! file-name prefix; the runner the prefix names ([`runners`]) rebuilds the model from the json
//! config and the stored weights, and [`run_fixture`] compares every output it produces with
//! `max|actual − expected| / max|expected| ≤ tolerance` (integer outputs must match exactly).
//! A fixture of a known prefix that cannot be run is a failure, never a skip.
//!
//! [`RunOptions`] run the models on another device or in a lower precision (the fixtures' weights
//! and inputs are cast and moved, outputs compared on the host in f64); half-precision runs are
//! held to [`low_precision_tolerance`] instead of the fixtures' f32 tolerances.

mod fixture;
mod runners;

pub use fixture::{Expected, Fixture};
pub use runners::{runner_for, runners, FixtureRunner};

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

/// Where and in which precision fixtures run, and how their tolerances are chosen.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub device: Device,
    /// Dtype of the weights and activations (norms, softmax and RoPE still run in f32).
    pub dtype: DType,
    /// Replaces every float output's tolerance; `None`: the fixture's own, raised to
    /// [`low_precision_tolerance`] for half-precision dtypes.
    pub tolerance: Option<f64>,
}

impl Default for RunOptions {
    /// The fixtures' own setting: f32 on the CPU, their tolerances.
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            dtype: DType::F32,
            tolerance: None,
        }
    }
}

impl RunOptions {
    /// The tolerance a float output is held to, given the fixture's (f32) one.
    pub fn tolerance_for(&self, fixture_tolerance: f64) -> f64 {
        match (self.tolerance, low_precision_tolerance(self.dtype)) {
            (Some(t), _) => t,
            (None, Some(low)) => fixture_tolerance.max(low),
            (None, None) => fixture_tolerance,
        }
    }
}

/// Relative rounding error of one rounding to nearest (unit roundoff `2^-p` for a `p`-bit
/// significand): bf16 keeps 8 bits (2^-8 ≈ 3.9e-3), f16 11 bits (2^-11 ≈ 4.9e-4); `None` for f32
/// and wider, whose fixtures' tolerances apply as they are.
pub fn unit_roundoff(dtype: DType) -> Option<f64> {
    match dtype {
        DType::BF16 => Some(2f64.powi(-8)),
        DType::F16 => Some(2f64.powi(-11)),
        _ => None,
    }
}

/// Unit roundoffs a half-precision run may accumulate in one output, relative to its largest
/// value: [`low_precision_tolerance`] is this many `u`.
pub const LOW_PRECISION_ROUNDINGS: f64 = 16.0;

/// The tolerance of a half-precision run: `16·u` (bf16 6.25e-2, f16 7.8e-3). Weights, inputs and
/// every layer output are rounded to `u` (norms, softmax, RoPE, the attention mask and π0's action
/// heads stay in f32), and to first order the error each output accumulates is `c·u`, with an
/// amplification `c` that belongs to the network, not to the format. Measured on the CPU in f16
/// (`strata golden --dtype f16`), the worst of the 33 outputs has `c` = 4.1 (π0's first-step
/// velocity; VGGT ≤ 3.7, adapter 1.3, router ≤ 1.6), which predicts ≈ 1.6e-2 in bf16; 16·u leaves
/// a 4× margin for the max-over-elements statistic and cuBLAS's other summation order, while a
/// wrong kernel, mask or rotation still shows up as an O(0.1–1) error.
pub fn low_precision_tolerance(dtype: DType) -> Option<f64> {
    unit_roundoff(dtype).map(|u| LOW_PRECISION_ROUNDINGS * u)
}

/// Where a strata checkout keeps its fixtures, relative to its root.
pub const REPO_FIXTURE_SUBDIR: &str = "tests/fixtures/golden";

/// The fixture folder of the strata checkout holding `dir` (the first ancestor with
/// `tests/fixtures/golden` and `crates/golden`), if any.
pub fn find_repo_fixture_dir(dir: &Path) -> Option<PathBuf> {
    dir.ancestors()
        .find(|d| d.join(REPO_FIXTURE_SUBDIR).is_dir() && d.join("crates/golden").is_dir())
        .map(|d| d.join(REPO_FIXTURE_SUBDIR))
}

/// The fixture folder of the strata checkout around the current folder, found at run time (no
/// path is compiled in, so an installed `strata` works anywhere given fixture folders).
pub fn repo_fixture_dir() -> anyhow::Result<PathBuf> {
    let cwd =
        std::env::current_dir().map_err(|e| anyhow::anyhow!("reading the current folder: {e}"))?;
    find_repo_fixture_dir(&cwd).ok_or_else(|| {
        anyhow::anyhow!(
            "{} is not inside a strata checkout (no {REPO_FIXTURE_SUBDIR} above it): pass fixture \
             folders (`strata golden DIR…`) or set STRATA_GOLDEN_DIR",
            cwd.display()
        )
    })
}

/// Folders listed in `$STRATA_GOLDEN_DIR` (colon-separated; empty entries ignored).
pub fn env_fixture_dirs() -> Vec<PathBuf> {
    std::env::var_os("STRATA_GOLDEN_DIR")
        .map(|v| {
            std::env::split_paths(&v)
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        })
        .unwrap_or_default()
}

/// Status of one compared output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Pass,
    Fail,
    /// Not compared: a debug output the runner does not make.
    Skip,
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Status::Pass => "PASS",
            Status::Fail => "FAIL",
            Status::Skip => "SKIP",
        })
    }
}

/// One line of a report: one output of one fixture (or the whole fixture when it cannot run).
#[derive(Debug, Clone)]
pub struct Line {
    /// Folder the fixture was found in.
    pub dir: PathBuf,
    pub fixture: String,
    pub output: String,
    pub rel_err: Option<f64>,
    pub tolerance: Option<f64>,
    pub status: Status,
    pub note: String,
}

impl fmt::Display for Line {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let err = self
            .rel_err
            .map(|e| format!("{e:.3e}"))
            .unwrap_or_else(|| "-".into());
        let tol = match self.tolerance {
            Some(0.0) => "exact".into(),
            Some(t) => format!("{t:.1e}"),
            None => "-".into(),
        };
        write!(
            f,
            "{:<14} {:<28} rel_err {:>10}  tol {:>7}  {}",
            self.fixture, self.output, err, tol, self.status
        )?;
        if !self.note.is_empty() {
            write!(f, "  ({})", self.note)?;
        }
        Ok(())
    }
}

/// A fixture found on disk: its name and the folder it lives in.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Found {
    pub name: String,
    pub dir: PathBuf,
}

/// Finds fixtures (by `<name>.json` or `<name>.safetensors`) whose name starts with one of
/// a runner's prefix ([`runners`]), in each folder (not recursively). A folder that cannot be read is an
/// error, so a mistyped `$STRATA_GOLDEN_DIR` entry is not silently empty.
pub fn discover(dirs: &[PathBuf]) -> anyhow::Result<Vec<Found>> {
    let mut found = std::collections::BTreeSet::new();
    let mut seen_dirs = std::collections::BTreeSet::new();
    for dir in dirs {
        let canon = dir
            .canonicalize()
            .map_err(|e| anyhow::anyhow!("fixture folder {}: {e}", dir.display()))?;
        if !seen_dirs.insert(canon.clone()) {
            continue;
        }
        for entry in std::fs::read_dir(&canon)
            .map_err(|e| anyhow::anyhow!("fixture folder {}: {e}", dir.display()))?
        {
            let path = entry?.path();
            let Some(file) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            let stem = file
                .strip_suffix(".json")
                .or_else(|| file.strip_suffix(".safetensors"));
            if let Some(stem) = stem {
                if runner_for(stem).is_some() {
                    found.insert(Found {
                        name: stem.to_string(),
                        dir: canon.clone(),
                    });
                }
            }
        }
    }
    Ok(found.into_iter().collect())
}

/// `max|a − e| / max|e|` (absolute when the expected tensor is all zeros).
pub fn rel_err(actual: &Tensor, expected: &Tensor) -> anyhow::Result<f64> {
    let a = actual.to_dtype(DType::F64)?.flatten_all()?;
    let e = expected.to_dtype(DType::F64)?.flatten_all()?;
    let diff = (&a - &e)?.abs()?.max(0)?.to_scalar::<f64>()?;
    let scale = e.abs()?.max(0)?.to_scalar::<f64>()?;
    let err = if scale > 0.0 { diff / scale } else { diff };
    // NaN anywhere makes max() propagate or hide it: check explicitly.
    let finite = a.sum_all()?.to_scalar::<f64>()?.is_finite();
    Ok(if finite { err } else { f64::INFINITY })
}

fn fail_line(found: &Found, output: &str, note: impl Into<String>) -> Line {
    Line {
        dir: found.dir.clone(),
        fixture: found.name.clone(),
        output: output.to_string(),
        rel_err: None,
        tolerance: None,
        status: Status::Fail,
        note: note.into(),
    }
}

/// Runs one fixture and compares its outputs. Never panics on bad fixtures: any problem becomes a
/// `FAIL` line that says what went wrong.
pub fn run_fixture(found: &Found) -> Vec<Line> {
    run_fixture_with(found, &RunOptions::default())
}

/// [`run_fixture`] on `opts`' device and dtype, with its tolerance rule.
pub fn run_fixture_with(found: &Found, opts: &RunOptions) -> Vec<Line> {
    let name = found.name.as_str();
    let Some(runner) = runner_for(name) else {
        return vec![fail_line(found, "*", "no runner for this fixture's prefix")];
    };
    let fx = match Fixture::load(&found.dir, name) {
        Ok(fx) => fx,
        Err(e) => return vec![fail_line(found, "*", format!("cannot load fixture: {e:#}"))],
    };
    let expected = match fx.expected() {
        Ok(x) => x
            .into_iter()
            .map(|e| Expected {
                tolerance: if e.tolerance > 0.0 {
                    opts.tolerance_for(e.tolerance)
                } else {
                    e.tolerance
                },
                ..e
            })
            .collect::<Vec<_>>(),
        Err(e) => return vec![fail_line(found, "*", format!("bad fixture: {e:#}"))],
    };
    let mut lines = Vec::new();
    for req in runner.required {
        if !expected.iter().any(|x| x.name == *req) {
            lines.push(fail_line(
                found,
                req,
                format!("fixture lacks required output output.{req}"),
            ));
        }
    }
    let produced: BTreeMap<String, Tensor> = match (runner.run)(&fx, opts) {
        Ok(p) => p,
        Err(e) => {
            lines.push(fail_line(
                found,
                "*",
                format!("{} failed: {e:#}", runner.model),
            ));
            return lines;
        }
    };
    for exp in &expected {
        let Some(actual) = produced.get(&exp.name) else {
            let required = runner.required.contains(&exp.name.as_str());
            lines.push(Line {
                dir: found.dir.clone(),
                fixture: name.to_string(),
                output: exp.name.clone(),
                rel_err: None,
                tolerance: Some(exp.tolerance),
                status: if required { Status::Fail } else { Status::Skip },
                note: format!("not produced by the {} runner", runner.model),
            });
            continue;
        };
        lines.push(compare(found, exp, actual));
    }
    if !lines.iter().any(|l| l.status == Status::Pass)
        && !lines.iter().any(|l| l.status == Status::Fail)
    {
        lines.push(fail_line(found, "*", "no output was compared"));
    }
    lines
}

fn compare(found: &Found, exp: &Expected, actual: &Tensor) -> Line {
    let mut line = Line {
        dir: found.dir.clone(),
        fixture: found.name.clone(),
        output: exp.name.clone(),
        rel_err: None,
        tolerance: Some(exp.tolerance),
        status: Status::Fail,
        note: String::new(),
    };
    if actual.dims() != exp.tensor.dims() {
        line.note = format!(
            "shape {:?}, expected {:?}",
            actual.dims(),
            exp.tensor.dims()
        );
        return line;
    }
    match actual
        .to_device(&Device::Cpu)
        .map_err(anyhow::Error::from)
        .and_then(|a| rel_err(&a, &exp.tensor))
    {
        Ok(err) => {
            line.rel_err = Some(err);
            if err <= exp.tolerance {
                line.status = Status::Pass;
            }
        }
        Err(e) => line.note = format!("cannot compare: {e:#}"),
    }
    line
}

/// Outcome of a whole run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub lines: Vec<Line>,
}

impl Report {
    pub fn failed(&self) -> usize {
        self.lines
            .iter()
            .filter(|l| l.status == Status::Fail)
            .count()
    }
    pub fn passed(&self) -> usize {
        self.lines
            .iter()
            .filter(|l| l.status == Status::Pass)
            .count()
    }
    pub fn skipped(&self) -> usize {
        self.lines
            .iter()
            .filter(|l| l.status == Status::Skip)
            .count()
    }
}

/// Discovers and runs every fixture in `dirs`.
pub fn run_dirs(dirs: &[PathBuf]) -> anyhow::Result<Report> {
    run_dirs_with(dirs, &RunOptions::default())
}

/// [`run_dirs`] with [`RunOptions`].
pub fn run_dirs_with(dirs: &[PathBuf], opts: &RunOptions) -> anyhow::Result<Report> {
    let mut report = Report::default();
    for found in discover(dirs)? {
        report.lines.extend(run_fixture_with(&found, opts));
    }
    Ok(report)
}
