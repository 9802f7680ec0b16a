//! Device-wide memory of a CUDA device (`cuMemGetInfo`) and the high-water marks of its default
//! stream-ordered memory pool, which candle allocates every tensor from (cudarc uses
//! `cuMemAllocAsync` where the device supports memory pools).

use candle_core::cuda_backend::cudarc::driver::sys;
use candle_core::Device;
use serde_json::{json, Value};

fn ctx(
    dev: &Device,
) -> Option<std::sync::Arc<candle_core::cuda_backend::cudarc::driver::CudaContext>> {
    Some(dev.as_cuda_device().ok()?.cuda_stream().context().clone())
}

/// (free, total) bytes on the whole device, every process included.
pub fn info(dev: &Device) -> Option<(usize, usize)> {
    ctx(dev)?.mem_get_info().ok()
}

fn pool(dev: &Device) -> Option<sys::CUmemoryPool> {
    let ctx = ctx(dev)?;
    ctx.bind_to_thread().ok()?;
    let mut pool: sys::CUmemoryPool = std::ptr::null_mut();
    unsafe { sys::cuDeviceGetDefaultMemPool(&mut pool, ctx.cu_device()) }
        .result()
        .ok()?;
    Some(pool)
}

fn attr(dev: &Device, a: sys::CUmemPool_attribute) -> Option<u64> {
    let pool = pool(dev)?;
    let mut v: u64 = 0;
    unsafe { sys::cuMemPoolGetAttribute(pool, a, &mut v as *mut u64 as *mut std::ffi::c_void) }
        .result()
        .ok()?;
    Some(v)
}

/// Whether candle's allocations come from the pool (else the pool marks stay at 0).
pub fn pooled(dev: &Device) -> bool {
    ctx(dev).is_some_and(|c| c.has_async_alloc())
}

/// Restarts both high-water marks (only resets to 0 are allowed by the driver).
pub fn reset_peaks(dev: &Device) {
    let Some(pool) = pool(dev) else { return };
    for a in [
        sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_HIGH,
        sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH,
    ] {
        let mut zero: u64 = 0;
        let _ = unsafe {
            sys::cuMemPoolSetAttribute(pool, a, &mut zero as *mut u64 as *mut std::ffi::c_void)
        };
    }
}

/// Bytes held by live tensors at the peak since the last reset, and reserved by the pool then.
pub fn peaks(dev: &Device) -> (Option<u64>, Option<u64>) {
    (
        attr(dev, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_HIGH),
        attr(
            dev,
            sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH,
        ),
    )
}

/// One snapshot: device free/used (cuMemGetInfo) and the pool's current use.
pub fn snapshot(dev: &Device) -> Value {
    let (free, total) = info(dev).unwrap_or((0, 0));
    json!({
        "free_bytes": free,
        "used_bytes": total.saturating_sub(free),
        "pool_used_bytes": attr(dev, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_CURRENT),
        "pool_reserved_bytes": attr(dev, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RESERVED_MEM_CURRENT),
    })
}
