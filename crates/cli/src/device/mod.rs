//! `--device` / `--dtype`, shared by every command that runs a model.

use candle_core::{DType, Device};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::Args;

/// Where the models run and in which precision.
#[derive(Args, Clone, Debug)]
pub struct DeviceArgs {
    /// `cpu`, or `cuda` / `cuda:N` (needs a build with the `cuda` feature).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: DeviceSpec,
    /// Weights and activations (norms, softmax and RoPE run in f32 whatever is chosen). bf16 on
    /// the CPU (AVX512-BF16 needed) keeps f32 tensors and rounds only the products (dense layers,
    /// attention) to bf16, summed in f32 (candle's CPU matmul has no bf16 kernel; strata's own does it).
    /// Training and `strata gain` take f32 only (training's per-module precision is its config's
    /// `precision`).
    #[arg(long, default_value = "f32", value_parser = dtype_parser())]
    pub dtype: DType,
}

/// The dtypes `--dtype` accepts, listed by `--help`.
pub const DTYPES: [&str; 3] = ["f32", "bf16", "f16"];

fn dtype_parser() -> impl TypedValueParser<Value = DType> {
    PossibleValuesParser::new(DTYPES).map(|s| parse_dtype(&s).expect("one of DTYPES"))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

fn parse_device(s: &str) -> Result<DeviceSpec, String> {
    match s {
        "cpu" => Ok(DeviceSpec::Cpu),
        "cuda" => Ok(DeviceSpec::Cuda(0)),
        _ => s
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(DeviceSpec::Cuda)
            .ok_or_else(|| format!("unknown device {s:?} (cpu, cuda, cuda:N)")),
    }
}

fn parse_dtype(s: &str) -> Result<DType, String> {
    match s {
        "f32" => Ok(DType::F32),
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        _ => Err(format!("unknown dtype {s:?} (f32, bf16, f16)")),
    }
}

/// Short name of a dtype for reports and JSON.
pub fn dtype_name(dtype: DType) -> &'static str {
    match dtype {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        DType::F64 => "f64",
        _ => "other",
    }
}

impl DeviceArgs {
    /// Opens the device; refuses combinations this build cannot run, before any model is built.
    pub fn open(&self) -> anyhow::Result<Device> {
        let dev = match self.device {
            DeviceSpec::Cpu => Device::Cpu,
            DeviceSpec::Cuda(n) => open_cuda(n)?,
        };
        if dev.is_cpu() && self.dtype == DType::BF16 {
            strata_models::nn::set_cpu_bf16_products(true)
                .map_err(|e| anyhow::anyhow!("--dtype bf16 on the CPU: {e}"))?;
        }
        Ok(dev)
    }

    /// The dtype the models' tensors are loaded in: `--dtype`, except bf16 on the CPU, which
    /// keeps f32 tensors and multiplies in bf16 ([`strata_models::nn::set_cpu_bf16_products`],
    /// switched on by [`Self::open`]).
    pub fn model_dtype(&self) -> DType {
        if self.device == DeviceSpec::Cpu && self.dtype == DType::BF16 {
            DType::F32
        } else {
            self.dtype
        }
    }

    pub fn dtype_name(&self) -> &'static str {
        dtype_name(self.dtype)
    }

    /// [`Self::open`] for training and gain measurement, which keep f32 master weights and f32
    /// AdamW moments (updating bf16 weights in place would round away updates smaller than 2⁻⁸
    /// of a weight). Their compute precision per module is the training config's `precision`
    /// (autocast over the f32 weights), not `--dtype`: any other `--dtype` is refused before
    /// anything is loaded.
    pub fn open_for_training(&self, command: &str) -> anyhow::Result<Device> {
        if self.dtype != DType::F32 {
            anyhow::bail!(
                "--dtype {}: {command} keeps f32 weights; supported: f32 (the training \
                 config's `precision` sets the compute precision per module of `strata train`: \
                 policy / adapters / geometry_expert, f32, bf16 or f16)",
                self.dtype_name()
            );
        }
        self.open()
    }

    /// The flags that give a child `strata` process (e.g. the server `strata eval libero`
    /// starts) this device and dtype.
    pub fn to_args(&self) -> [String; 4] {
        [
            "--device".into(),
            self.device.to_string(),
            "--dtype".into(),
            self.dtype_name().into(),
        ]
    }
}

#[cfg(feature = "cuda")]
fn open_cuda(ordinal: usize) -> anyhow::Result<Device> {
    use anyhow::Context;
    Device::new_cuda(ordinal).with_context(|| format!("opening CUDA device {ordinal}"))
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(ordinal: usize) -> anyhow::Result<Device> {
    anyhow::bail!(
        "--device cuda:{ordinal}: this strata was built without the `cuda` feature (CPU only); rebuild with `cargo build --release --features cuda -p strata-cli` (or tools/gpu/build_cuda.sh)"
    )
}

/// Device-wide memory of a CUDA device and its memory pool's high-water marks (the CUDA FFI).
#[cfg(feature = "cuda")]
pub mod gpu_memory;
