//! Safetensors checkpoints, loaded by official tensor name.
//!
//! A model's expected parameter set ([`ParamSpec`]) is derived by running the model's own
//! constructor against a [`ShapeRecorder`] backend that hands out zero-stride views instead of
//! real tensors, so the list of names and shapes has one source of truth (the constructor) and
//! costs no allocation even for the full-size configs. A [`Checkpoint`] (one file, or shards with
//! `model.safetensors.index.json`, memory-mapped) is validated against that set before any weight
//! is read: every missing, unexpected, mis-shaped or non-float tensor is named in one error.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::{Error, Result};

/// Parameter names (without the checkpoint prefix) and shapes a model config expects.
pub type ParamSpec = BTreeMap<String, Vec<usize>>;

/// Total number of scalar parameters in a spec.
pub fn num_params(spec: &ParamSpec) -> usize {
    spec.values().map(|s| s.iter().product::<usize>()).sum()
}

/// A [`SimpleBackend`] that records every requested (name, shape) and returns a zero-stride
/// broadcast of one zero, so building a full-size model through it allocates nothing.
#[derive(Default, Clone)]
pub struct ShapeRecorder {
    seen: std::sync::Arc<Mutex<ParamSpec>>,
}

impl ShapeRecorder {
    /// What has been requested so far.
    pub fn spec(&self) -> ParamSpec {
        self.seen.lock().unwrap().clone()
    }
}

impl SimpleBackend for ShapeRecorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut seen = self.seen.lock().unwrap();
        if let Some(prev) = seen.get(name) {
            if prev.as_slice() != s.dims() {
                candle_core::bail!(
                    "parameter {name} requested with shapes {prev:?} and {:?}",
                    s.dims()
                );
            }
        }
        seen.insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("parameter {name} requested without a shape")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// Runs `build` against a [`ShapeRecorder`] and returns the parameters it asked for.
pub fn record_params<T>(
    build: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
) -> Result<ParamSpec> {
    let recorder = ShapeRecorder::default();
    build(VarBuilder::from_backend(
        Box::new(recorder.clone()),
        DType::F32,
        Device::Cpu,
    ))?;
    Ok(recorder.spec())
}

/// Everything wrong with a checkpoint relative to the parameter set a config expects.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct CheckpointError {
    pub path: String,
    pub missing: Vec<(String, Vec<usize>)>,
    pub unexpected: Vec<String>,
    /// (name, expected shape, found shape)
    pub wrong_shape: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// (name, found dtype) for tensors that are not floating point
    pub wrong_dtype: Vec<(String, String)>,
    /// Problems with the files themselves (shard index pointing at a missing file or tensor, ...).
    pub other: Vec<String>,
}

impl CheckpointError {
    fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.wrong_shape.is_empty()
            && self.wrong_dtype.is_empty()
            && self.other.is_empty()
    }
}

impl std::error::Error for CheckpointError {}

/// How many names each category lists before summarising the rest as a count.
const MAX_LISTED: usize = 40;

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "checkpoint {} does not match the model config:",
            self.path
        )?;
        fn section<T>(
            f: &mut fmt::Formatter<'_>,
            title: &str,
            items: &[T],
            show: impl Fn(&T) -> String,
        ) -> fmt::Result {
            if items.is_empty() {
                return Ok(());
            }
            write!(f, "\n  {title} ({}):", items.len())?;
            for it in items.iter().take(MAX_LISTED) {
                write!(f, "\n    {}", show(it))?;
            }
            if items.len() > MAX_LISTED {
                write!(f, "\n    ... and {} more", items.len() - MAX_LISTED)?;
            }
            Ok(())
        }
        section(f, "missing tensors", &self.missing, |(n, s)| {
            format!("{n} {s:?}")
        })?;
        section(f, "unexpected tensors", &self.unexpected, |n| n.clone())?;
        section(f, "wrong shape", &self.wrong_shape, |(n, e, g)| {
            format!("{n}: expected {e:?}, found {g:?}")
        })?;
        section(f, "not a float tensor", &self.wrong_dtype, |(n, d)| {
            format!("{n}: {d}")
        })?;
        section(f, "file problems", &self.other, |s| s.clone())
    }
}

/// Shape and dtype of one stored tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    pub shape: Vec<usize>,
    pub dtype: DType,
}

/// Checks that the stored tensors under `prefix` are exactly `expected` (float dtypes, same
/// shapes). Tensors outside `prefix` are unexpected unless they start with one of `ignored`
/// (e.g. a full VGGT checkpoint's `camera_head.` when only the aggregator is wanted).
pub fn check_tensors<'a>(
    path: &str,
    stored: impl IntoIterator<Item = (&'a str, TensorInfo)>,
    expected: &ParamSpec,
    prefix: &str,
    ignored: &[&str],
) -> std::result::Result<(), Box<CheckpointError>> {
    let stored: BTreeMap<&str, TensorInfo> = stored.into_iter().collect();
    let mut err = CheckpointError {
        path: path.to_string(),
        ..Default::default()
    };
    for (name, shape) in expected {
        let full = format!("{prefix}{name}");
        match stored.get(full.as_str()) {
            None => err.missing.push((full, shape.clone())),
            Some(info) => {
                if &info.shape != shape {
                    err.wrong_shape
                        .push((full.clone(), shape.clone(), info.shape.clone()));
                }
                if !info.dtype.is_float() {
                    err.wrong_dtype.push((full, format!("{:?}", info.dtype)));
                }
            }
        }
    }
    for name in stored.keys() {
        let ours = name
            .strip_prefix(prefix)
            .is_some_and(|n| expected.contains_key(n));
        if !ours && !ignored.iter().any(|i| name.starts_with(i)) {
            err.unexpected.push(name.to_string());
        }
    }
    if err.is_empty() {
        Ok(())
    } else {
        Err(Box::new(err))
    }
}

/// A memory-mapped safetensors checkpoint: one file or a sharded set.
pub struct Checkpoint {
    path: PathBuf,
    files: Vec<PathBuf>,
    tensors: MmapedSafetensors,
    infos: BTreeMap<String, TensorInfo>,
    file_problems: Vec<String>,
}

impl fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Checkpoint")
            .field("path", &self.path)
            .field("files", &self.files)
            .field("tensors", &self.infos.len())
            .finish()
    }
}

const INDEX_NAME: &str = "model.safetensors.index.json";
const SINGLE_NAME: &str = "model.safetensors";

impl Checkpoint {
    /// Opens `path`: a `.safetensors` file, a `*.safetensors.index.json` shard index, or a
    /// directory holding `model.safetensors.index.json` or `model.safetensors`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let io = |source: std::io::Error| Error::Io {
            path: path.display().to_string(),
            source,
        };
        let meta = std::fs::metadata(path).map_err(io)?;
        let target = if meta.is_dir() {
            let index = path.join(INDEX_NAME);
            let single = path.join(SINGLE_NAME);
            if index.is_file() {
                index
            } else if single.is_file() {
                single
            } else {
                return Err(not_a_weights_dir(path, &index, &single));
            }
        } else {
            path.to_path_buf()
        };
        let is_index = target
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(".json"));
        if is_index {
            Self::open_sharded(&target)
        } else {
            Self::open_files(target.clone(), vec![target], vec![])
        }
    }

    fn open_sharded(index: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(index).map_err(|source| Error::Io {
            path: index.display().to_string(),
            source,
        })?;
        let parsed: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Io {
            path: index.display().to_string(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
        })?;
        let Some(map) = parsed.get("weight_map").and_then(|m| m.as_object()) else {
            return Err(Error::Io {
                path: index.display().to_string(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    "shard index has no \"weight_map\" object",
                ),
            });
        };
        let dir = index.parent().unwrap_or(Path::new("."));
        let mut files = BTreeSet::new();
        let mut problems = Vec::new();
        let mut wanted: Vec<(String, String)> = Vec::new();
        for (name, file) in map {
            match file.as_str() {
                Some(f) => {
                    files.insert(f.to_string());
                    wanted.push((name.clone(), f.to_string()));
                }
                None => problems.push(format!("weight_map entry {name} is not a file name")),
            }
        }
        let mut paths = Vec::new();
        for f in &files {
            let p = dir.join(f);
            if p.is_file() {
                paths.push(p);
            } else {
                problems.push(format!(
                    "shard {} named in the index does not exist",
                    p.display()
                ));
            }
        }
        let mut ckpt = Self::open_files(index.to_path_buf(), paths, problems)?;
        for (name, file) in wanted {
            if !ckpt.infos.contains_key(&name) && dir.join(&file).is_file() {
                ckpt.file_problems.push(format!(
                    "index puts {name} in {file}, which does not hold it"
                ));
            }
        }
        Ok(ckpt)
    }

    fn open_files(path: PathBuf, files: Vec<PathBuf>, file_problems: Vec<String>) -> Result<Self> {
        // SAFETY: the files are mapped read-only; like every mmap user we rely on nobody
        // truncating them while the checkpoint is open.
        let tensors = unsafe { MmapedSafetensors::multi(&files) }.map_err(|e| Error::Io {
            path: path.display().to_string(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()),
        })?;
        let mut infos = BTreeMap::new();
        for (name, view) in tensors.tensors() {
            let dtype = DType::try_from(view.dtype()).map_err(|e| Error::Io {
                path: path.display().to_string(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("tensor {name}: {e}"),
                ),
            })?;
            infos.insert(
                name,
                TensorInfo {
                    shape: view.shape().to_vec(),
                    dtype,
                },
            );
        }
        Ok(Self {
            path,
            files,
            tensors,
            infos,
            file_problems,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Every stored tensor, by name.
    pub fn infos(&self) -> &BTreeMap<String, TensorInfo> {
        &self.infos
    }

    /// Refuses a checkpoint holding NaN or ±inf in any float tensor, naming the first such tensor
    /// and how many of its values are bad: a policy with non-finite weights would send NaN
    /// actions to the arm on every request (issue 13). Scans the stored bytes in place (the
    /// exponent bits of f32 / f64 / bf16 / f16), so it costs one read of the mapped files.
    pub fn check_finite(&self) -> Result<()> {
        for (name, info) in &self.infos {
            let view = self.tensors.get(name)?;
            let data = view.data();
            let bad = match view.dtype() {
                safetensors::Dtype::F32 => count_bad(data, 4, |b| {
                    u32::from_le_bytes([b[0], b[1], b[2], b[3]]) & 0x7f80_0000 == 0x7f80_0000
                }),
                safetensors::Dtype::F64 => count_bad(data, 8, |b| {
                    let v = u64::from_le_bytes(b.try_into().expect("8 bytes"));
                    v & 0x7ff0_0000_0000_0000 == 0x7ff0_0000_0000_0000
                }),
                safetensors::Dtype::BF16 => count_bad(data, 2, |b| {
                    u16::from_le_bytes([b[0], b[1]]) & 0x7f80 == 0x7f80
                }),
                safetensors::Dtype::F16 => count_bad(data, 2, |b| {
                    u16::from_le_bytes([b[0], b[1]]) & 0x7c00 == 0x7c00
                }),
                _ => 0,
            };
            if bad > 0 {
                return Err(Error::Config(format!(
                    "{}: tensor `{name}` ({:?} {:?}) holds {bad} non-finite value(s) (NaN or ±inf); \
                     refusing a checkpoint whose actions would be NaN",
                    self.path.display(),
                    info.dtype,
                    info.shape
                )));
            }
        }
        Ok(())
    }

    /// Checks that the tensors under `prefix` are exactly `expected` (see [`check_tensors`]).
    pub fn validate(
        &self,
        expected: &ParamSpec,
        prefix: &str,
        ignored: &[&str],
    ) -> std::result::Result<(), Box<CheckpointError>> {
        let mut err = check_tensors(
            &self.path.display().to_string(),
            self.infos.iter().map(|(n, i)| (n.as_str(), i.clone())),
            expected,
            prefix,
            ignored,
        )
        .err()
        .map(|e| *e)
        .unwrap_or_default();
        err.path = self.path.display().to_string();
        err.other.extend(self.file_problems.iter().cloned());
        if err.is_empty() {
            Ok(())
        } else {
            Err(Box::new(err))
        }
    }

    /// A [`VarBuilder`] reading from this checkpoint, converting each tensor to `dtype` once.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'_> {
        VarBuilder::from_backend(Box::new(Reader(self, None)), dtype, device.clone())
    }

    /// Like [`Self::var_builder`], but the model's (canonical) names are looked up through
    /// `names` (canonical → stored), for checkpoints whose layout needs renaming.
    pub fn var_builder_renamed(
        &self,
        names: BTreeMap<String, String>,
        dtype: DType,
        device: &Device,
    ) -> VarBuilder<'_> {
        VarBuilder::from_backend(Box::new(Reader(self, Some(names))), dtype, device.clone())
    }
}

/// Tells the kernel the pages behind `data` (part of a read-only file mapping) are not needed;
/// they are re-read from the file if touched again.
fn release_pages(data: &[u8]) {
    #[cfg(unix)]
    {
        const PAGE: usize = 4096;
        let start = data.as_ptr() as usize;
        let first = start.div_ceil(PAGE) * PAGE;
        let last = (start + data.len()) / PAGE * PAGE;
        if last > first {
            // SAFETY: [first, last) lies inside the mapping that `data` borrows; MADV_DONTNEED on
            // a private read-only file mapping only drops clean pages (no data is lost).
            unsafe {
                libc::madvise(
                    first as *mut libc::c_void,
                    last - first,
                    libc::MADV_DONTNEED,
                );
            }
        }
    }
}

/// Bytes copied between page releases in [`load_cpu_chunked`].
const LOAD_CHUNK: usize = 16 << 20;

/// Reads a float tensor from the mapping into an owned CPU buffer of `dtype`, a chunk at a
/// time, releasing each chunk's mapped pages as soon as it is copied: resident memory stays
/// near one copy of the weights even for a single huge tensor (the 257k-row embedding).
/// `None` for dtype pairs it does not handle (the caller falls back to candle's loader).
fn load_cpu_chunked(
    view: &safetensors::tensor::TensorView<'_>,
    dtype: DType,
) -> candle_core::Result<Option<Tensor>> {
    use safetensors::Dtype as S;
    let data = view.data();
    let shape = view.shape().to_vec();
    fn convert<T: Copy>(data: &[u8], width: usize, f: impl Fn(&[u8]) -> T) -> Vec<T> {
        let mut out = Vec::with_capacity(data.len() / width);
        for chunk in data.chunks(LOAD_CHUNK / width * width) {
            out.extend(chunk.chunks_exact(width).map(&f));
            release_pages(chunk);
        }
        out
    }
    let t = match (view.dtype(), dtype) {
        (S::F32, DType::F32) => {
            let v = convert(data, 4, |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            Tensor::from_vec(v, shape, &Device::Cpu)?
        }
        (S::BF16, DType::F32) => {
            let v = convert(data, 2, |b| {
                half::bf16::from_le_bytes([b[0], b[1]]).to_f32()
            });
            Tensor::from_vec(v, shape, &Device::Cpu)?
        }
        (S::F16, DType::F32) => {
            let v = convert(data, 2, |b| half::f16::from_le_bytes([b[0], b[1]]).to_f32());
            Tensor::from_vec(v, shape, &Device::Cpu)?
        }
        (S::BF16, DType::BF16) => {
            let v = convert(data, 2, |b| half::bf16::from_le_bytes([b[0], b[1]]));
            Tensor::from_vec(v, shape, &Device::Cpu)?
        }
        _ => return Ok(None),
    };
    Ok(Some(t))
}

/// Borrowing backend: reads a tensor straight from the mapping into its final dtype and device,
/// optionally through a canonical → stored name table.
struct Reader<'a>(&'a Checkpoint, Option<BTreeMap<String, String>>);

impl Reader<'_> {
    fn stored<'n>(&'n self, name: &'n str) -> &'n str {
        self.1
            .as_ref()
            .and_then(|m| m.get(name))
            .map(String::as_str)
            .unwrap_or(name)
    }
}

impl SimpleBackend for Reader<'_> {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            candle_core::bail!(
                "tensor {name}: expected shape {:?}, found {:?}",
                s.dims(),
                t.dims()
            );
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let stored = self.stored(name);
        let view = self.0.tensors.get(stored)?;
        if dev.is_cpu() {
            if let Some(t) = load_cpu_chunked(&view, dtype)? {
                return Ok(t);
            }
        }
        let t = self.0.tensors.load(stored, dev)?;
        release_pages(view.data());
        if t.dtype() == dtype {
            Ok(t)
        } else {
            t.to_dtype(dtype)
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.infos.contains_key(self.stored(name))
    }
}

/// Deterministic random weights for a parameter set (benchmarks and demo checkpoints, never
/// training init): 1-D `*.weight` tensors (norm scales) are ones, every other tensor is
/// N(0, `std`²) from a seeded [`crate::rng::SplitMix64`] stream, so a seed always gives the same
/// weights on every machine.
pub fn random_tensors(
    spec: &ParamSpec,
    std: f32,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> Result<std::collections::HashMap<String, Tensor>> {
    let mut rng = crate::rng::SplitMix64::new(seed);
    let mut out = std::collections::HashMap::new();
    for (name, shape) in spec {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if shape.len() == 1 && name.ends_with("weight") {
            vec![1.0; n]
        } else {
            (0..n).map(|_| rng.normal() as f32 * std).collect()
        };
        let t = Tensor::from_vec(data, shape.as_slice(), device)?.to_dtype(dtype)?;
        out.insert(name.clone(), t);
    }
    Ok(out)
}

/// Random weights created where they will live and directly in `dtype`, for full-size timing
/// models: π0 + VGGT-1B hold over 4 billion numbers, which must not first be built on the host
/// (or as f32) and copied. Same law as [`random_tensors`] (1-D `*.weight` = 1, everything else
/// N(0, `std`²)) but other draws: on an accelerator candle's device generator seeded with `seed`
/// (f32, cast on the device), on the CPU [`crate::rng::SplitMix64`] streams per tensor chunk,
/// filled in parallel (reproducible for a seed, yet not [`random_tensors`]'s values).
pub fn random_tensors_on_device(
    spec: &ParamSpec,
    std: f32,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> Result<std::collections::HashMap<String, Tensor>> {
    if !device.is_cpu() {
        device.set_seed(seed)?;
    }
    let mut out = std::collections::HashMap::new();
    for (i, (name, shape)) in spec.iter().enumerate() {
        let t = if shape.len() == 1 && name.ends_with("weight") {
            Tensor::ones(shape.as_slice(), dtype, device)?
        } else if device.is_cpu() {
            let s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (i as u64 + 1);
            let n: usize = shape.iter().product();
            match dtype {
                DType::F32 => {
                    Tensor::from_vec(normal_par::<f32>(n, std, s), shape.as_slice(), device)?
                }
                DType::F64 => {
                    Tensor::from_vec(normal_par::<f64>(n, std, s), shape.as_slice(), device)?
                }
                DType::F16 => {
                    Tensor::from_vec(normal_par::<half::f16>(n, std, s), shape.as_slice(), device)?
                }
                DType::BF16 => Tensor::from_vec(
                    normal_par::<half::bf16>(n, std, s),
                    shape.as_slice(),
                    device,
                )?,
                other => {
                    return Err(Error::Config(format!(
                        "random weights in {other:?}: only f32, f64, f16 and bf16 are supported"
                    )))
                }
            }
        } else {
            // candle's CUDA generator draws f32/f64 only.
            Tensor::randn(0f32, std, shape.as_slice(), device)?.to_dtype(dtype)?
        };
        out.insert(name.clone(), t);
    }
    Ok(out)
}

/// `n` draws of N(0, `std`²) in `T`, from one SplitMix64 stream per 64 Ki chunk (seeded from
/// `seed` and the chunk index), filled in parallel.
fn normal_par<T: candle_core::WithDType>(n: usize, std: f32, seed: u64) -> Vec<T> {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    let mut data = vec![T::from_f64(0.0); n];
    data.par_chunks_mut(CHUNK).enumerate().for_each(|(c, out)| {
        let mut rng =
            crate::rng::SplitMix64::new(seed ^ (c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
        for v in out {
            *v = T::from_f64(rng.normal() * std as f64);
        }
    });
    data
}

/// How many `width`-byte elements of `data` `is_bad` flags.
fn count_bad(data: &[u8], width: usize, is_bad: impl Fn(&[u8]) -> bool) -> usize {
    data.chunks_exact(width).filter(|b| is_bad(b)).count()
}

/// Why a checkpoint directory has no usable weights file: missing, or present as something
/// that is not a regular file (a directory, a FIFO or device, a symlink loop or a dangling
/// link), named as such rather than as "missing" (issue 13).
fn not_a_weights_dir(dir: &Path, index: &Path, single: &Path) -> Error {
    let describe = |p: &Path| -> Option<String> {
        let link = std::fs::symlink_metadata(p).ok()?;
        Some(match std::fs::metadata(p) {
            Err(e) => format!("{} is a symlink that cannot be followed: {e}", p.display()),
            Ok(m) if m.is_dir() => format!("{} is a directory, not a file", p.display()),
            Ok(m) => match special_kind(&m) {
                Some(kind) => format!("{} is a {kind}, not a file", p.display()),
                None if link.file_type().is_symlink() => {
                    format!("{} is an unusable symlink", p.display())
                }
                None => format!("{} is not a regular file", p.display()),
            },
        })
    };
    let why = describe(index)
        .or_else(|| describe(single))
        .unwrap_or_else(|| format!("directory holds neither {INDEX_NAME} nor {SINGLE_NAME}"));
    Error::Io {
        path: dir.display().to_string(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, why),
    }
}

#[cfg(unix)]
fn special_kind(m: &std::fs::Metadata) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    let t = m.file_type();
    if t.is_fifo() {
        Some("FIFO")
    } else if t.is_block_device() || t.is_char_device() {
        Some("device")
    } else if t.is_socket() {
        Some("socket")
    } else {
        None
    }
}

#[cfg(not(unix))]
fn special_kind(_: &std::fs::Metadata) -> Option<&'static str> {
    None
}
