//! What the benches share: medians and summaries, peak RSS from `/proc`, GPU memory, progress
//! bars, the JSON writer and the machine's names.

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

/// A `/proc/self/status` memory field (`VmHWM`: peak resident, `VmRSS`: current), in bytes.
pub(crate) fn status_bytes(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Peak resident memory of this process, in bytes.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    status_bytes("VmHWM:")
}

/// Restarts the peak-RSS counter (Linux `clear_refs` 5), so a phase can be measured alone.
pub(crate) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Reads one number computed from `t` back to the host, so the work behind it has finished.
pub(crate) fn touch(t: &Tensor) -> anyhow::Result<()> {
    t.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
    Ok(())
}

/// Median of a non-empty sample.
pub(crate) fn median(xs: &[f64]) -> f64 {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

pub(crate) fn progress(total: usize, msg: &'static str) -> ProgressBar {
    let bar = ProgressBar::new(total as u64).with_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} runs, {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(msg);
    bar
}

pub(crate) fn write_json(path: &std::path::Path, value: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, format!("{text}\n")).with_context(|| format!("writing {}", path.display()))
}

pub(crate) fn cpu_model() -> Option<String> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("model name"))?;
    Some(line.split(':').nth(1)?.trim().to_string())
}

/// Median, p90 (nearest rank), min, max and mean of a sample, in its unit.
pub(crate) fn summary(xs: &[f64]) -> serde_json::Value {
    let mut s = xs.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let p90 = (n > 0).then(|| s[((0.9 * n as f64).ceil() as usize).clamp(1, n) - 1]);
    json!({
        "n": n,
        "median": median(&s),
        "p90": p90,
        "min": s.first(),
        "max": s.last(),
        "mean": (n > 0).then(|| s.iter().sum::<f64>() / n as f64),
    })
}

/// GPU memory around the benchmark (`null` fields on the CPU).
#[derive(Default)]
pub(crate) struct MemoryLog {
    entries: Vec<(String, serde_json::Value)>,
}

impl MemoryLog {
    /// The snapshots by label, for the JSON.
    pub(crate) fn into_map(self) -> serde_json::Map<String, serde_json::Value> {
        self.entries.into_iter().collect()
    }

    pub(crate) fn snapshot(&mut self, dev: &Device, label: &str) {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            let _ = dev.synchronize();
            self.entries
                .push((label.into(), crate::device::gpu_memory::snapshot(dev)));
            return;
        }
        let _ = dev;
        self.entries.push((
            label.into(),
            json!({"rss_bytes": status_bytes("VmRSS:"), "peak_rss_bytes": peak_rss_bytes()}),
        ));
    }

    /// Restarts the peak counters before a phase.
    pub(crate) fn reset_peak(dev: &Device) {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            crate::device::gpu_memory::reset_peaks(dev);
            return;
        }
        let _ = dev;
        reset_peak_rss();
    }

    /// The peak since [`Self::reset_peak`]: live tensor bytes of the CUDA memory pool, or RSS.
    pub(crate) fn peak(dev: &Device) -> serde_json::Value {
        #[cfg(feature = "cuda")]
        if dev.is_cuda() {
            let _ = dev.synchronize();
            let (used, reserved) = crate::device::gpu_memory::peaks(dev);
            return json!({"pool_used_high_bytes": used, "pool_reserved_high_bytes": reserved});
        }
        let _ = dev;
        json!({"peak_rss_bytes": peak_rss_bytes()})
    }
}

/// How the memory figures are measured, for the JSON.
pub(crate) fn memory_method(dev: &Device) -> &'static str {
    #[cfg(feature = "cuda")]
    if dev.is_cuda() {
        return if crate::device::gpu_memory::pooled(dev) {
            "CUDA: free/used = cuMemGetInfo (whole device, CUDA context, cuBLAS workspace and kernels included); peaks = high-water marks of the device's default stream-ordered memory pool (CU_MEMPOOL_ATTR_USED_MEM_HIGH: bytes of live tensors at the peak; RESERVED_MEM_HIGH: pool reservation), which every candle tensor is allocated from (cuMemAllocAsync), reset before each phase"
        } else {
            "CUDA without memory pools: free/used = cuMemGetInfo snapshots after each phase (no true peak; the pool marks are not meaningful)"
        };
    }
    let _ = dev;
    "CPU: VmRSS / VmHWM from /proc/self/status (peak reset with clear_refs 5 before each phase)"
}

/// The GPU's name as `nvidia-smi` reports it (the binary may run where no Rust tooling is).
pub(crate) fn gpu_name() -> Option<String> {
    let out = std::process::Command::new("nvidia-smi")
        .args(["--query-gpu=name", "--format=csv,noheader"])
        .output()
        .ok()?;
    let name = String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()?
        .trim()
        .to_string();
    (!name.is_empty()).then_some(name)
}
