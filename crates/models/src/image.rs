//! View preprocessing shared by the vision models.
//!
//! Resampling follows Pillow's `Image.resize` (`libImaging/Resample.c`): a separable filter whose
//! support widens by the scale factor when downsampling (antialiasing), taps normalised to sum to
//! one, pixel centres at `i + 0.5`. VGGT's own `load_and_preprocess_images` resizes with Pillow
//! BICUBIC, so [`Filter::Bicubic`] is what the geometry memory uses. The filter is applied as two
//! small dense matrices, `out = Wy · img · Wxᵀ`, which runs as GEMMs on any device.

use candle_core::{DType, Device, Tensor};

use crate::error::bail_input;
use crate::Result;

/// Resampling filters, with Pillow's definitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    /// Triangle filter, support 1 (`Image.BILINEAR`).
    Bilinear,
    /// Keys cubic with a = -0.5, support 2 (`Image.BICUBIC`).
    Bicubic,
}

impl Filter {
    fn support(self) -> f64 {
        match self {
            Filter::Bilinear => 1.0,
            Filter::Bicubic => 2.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        let x = x.abs();
        match self {
            Filter::Bilinear => (1.0 - x).max(0.0),
            Filter::Bicubic => {
                const A: f64 = -0.5;
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
        }
    }
}

/// The `[out_size, in_size]` matrix that resamples one axis (Pillow's `precompute_coeffs`).
pub fn resample_matrix(in_size: usize, out_size: usize, filter: Filter) -> Vec<f32> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let mut m = vec![0f32; out_size * in_size];
    for o in 0..out_size {
        let center = (o as f64 + 0.5) * scale;
        // Pillow truncates toward zero here, then clamps to the image.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let taps: Vec<f64> = (xmin..xmax)
            .map(|x| filter.weight((x as f64 - center + 0.5) / filterscale))
            .collect();
        let total: f64 = taps.iter().sum();
        for (i, w) in taps.iter().enumerate() {
            m[o * in_size + xmin + i] = if total != 0.0 {
                (w / total) as f32
            } else {
                0.0
            };
        }
    }
    m
}

/// Resizes float images `[..., C, H, W]` to `[..., C, out_h, out_w]` like Pillow's float mode
/// (no rounding, no clamping: bicubic overshoots slightly).
pub fn resize(images: &Tensor, out_h: usize, out_w: usize, filter: Filter) -> Result<Tensor> {
    resample(images, out_h, out_w, filter, false)
}

/// Resizes images that came from 8-bit frames (float in [0, 1], multiples of 1/255) like Pillow's
/// uint8 path: width pass, round and clip to the 8-bit grid, height pass, round and clip again.
/// This is what a PyTorch pipeline that resizes a PIL image and then calls `ToTensor` sees.
pub fn resize_u8_grid(
    images: &Tensor,
    out_h: usize,
    out_w: usize,
    filter: Filter,
) -> Result<Tensor> {
    resample(images, out_h, out_w, filter, true)
}

fn to_u8_grid(x: &Tensor) -> Result<Tensor> {
    Ok(((x * 255.0)?.round()?.clamp(0f32, 255f32)? / 255.0)?)
}

fn resample(
    images: &Tensor,
    out_h: usize,
    out_w: usize,
    filter: Filter,
    u8_grid: bool,
) -> Result<Tensor> {
    let dims = images.dims();
    if dims.len() < 3 {
        bail_input!("resize expects [..., C, H, W], got shape {dims:?}");
    }
    let (h, w) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    if (h, w) == (out_h, out_w) {
        return Ok(images.clone());
    }
    if h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        bail_input!("cannot resize {h}x{w} to {out_h}x{out_w}");
    }
    let dev = images.device();
    let dtype = images.dtype();
    let lead: usize = dims[..dims.len() - 2].iter().product();
    let mut x = images.reshape((lead, h, w))?;
    // Width first, as Pillow does: one GEMM over all rows, [lead*h, w] · Wxᵀ.
    if w != out_w {
        let wx = Tensor::from_vec(resample_matrix(w, out_w, filter), (out_w, w), dev)?
            .to_dtype(dtype)?;
        x = x
            .reshape((lead * h, w))?
            .matmul(&wx.t()?)?
            .reshape((lead, h, out_w))?;
        if u8_grid {
            x = to_u8_grid(&x)?;
        }
    }
    // Height: Wy [out_h, h] · x[i] for every image.
    if h != out_h {
        let wy = Tensor::from_vec(resample_matrix(h, out_h, filter), (out_h, h), dev)?
            .to_dtype(dtype)?;
        x = wy.broadcast_left(lead)?.matmul(&x.contiguous()?)?;
        if u8_grid {
            x = to_u8_grid(&x)?;
        }
    }
    let mut out = dims[..dims.len() - 2].to_vec();
    out.extend([out_h, out_w]);
    Ok(x.reshape(out)?)
}

/// Converts camera frames to float CHW in [0, 1].
///
/// - `u8` tensors are HWC: `[..., H, W, 3]`, values 0..=255 (what cameras and simulators give);
/// - float tensors are CHW: `[..., 3, H, W]`, values in [0, 1] (what PyTorch pipelines give);
///   non-finite values or values outside [0, 1] (beyond 1e-3 of slack) are rejected.
///
/// The result is f32 `[..., 3, H, W]`.
pub fn to_float_chw(images: &Tensor) -> Result<Tensor> {
    let dims = images.dims().to_vec();
    if dims.len() < 3 {
        bail_input!("images need at least 3 dims (HWC uint8 or CHW float), got shape {dims:?}");
    }
    let n = dims.len();
    match images.dtype() {
        DType::U8 => {
            let c = dims[n - 1];
            if c != 3 {
                bail_input!(
                    "uint8 images must be HWC with 3 (RGB) channels in the last dim, got {c} channels (shape {dims:?})"
                );
            }
            let mut perm: Vec<usize> = (0..n - 3).collect();
            perm.extend([n - 1, n - 3, n - 2]);
            let x = images.permute(perm)?.to_dtype(DType::F32)?;
            Ok((x / 255.0)?.contiguous()?)
        }
        dt if dt.is_float() => {
            let c = dims[n - 3];
            if c != 3 {
                bail_input!(
                    "float images must be CHW with 3 (RGB) channels at dim -3, got {c} channels (shape {dims:?})"
                );
            }
            let x = images.to_dtype(DType::F32)?;
            let flat = x.flatten_all()?;
            let lo = flat.min(0)?.to_scalar::<f32>()?;
            let hi = flat.max(0)?.to_scalar::<f32>()?;
            let finite =
                flat.sum_all()?.to_scalar::<f32>()?.is_finite() && lo.is_finite() && hi.is_finite();
            if !finite {
                bail_input!("float images contain NaN or infinite values");
            }
            if lo < -1e-3 || hi > 1.0 + 1e-3 {
                bail_input!(
                    "float images must be in [0, 1], got values in [{lo}, {hi}] (pass uint8 HWC frames, or divide by 255)"
                );
            }
            Ok(x)
        }
        dt => bail_input!("images must be uint8 (HWC) or float (CHW), got {dt:?}"),
    }
}

/// Builds a `[H, W, 3]` uint8 tensor from interleaved RGB bytes, checking the length.
pub fn rgb_u8(data: Vec<u8>, height: usize, width: usize, device: &Device) -> Result<Tensor> {
    if data.len() != height * width * 3 {
        bail_input!(
            "RGB buffer holds {} bytes, expected {height}x{width}x3 = {}",
            data.len(),
            height * width * 3
        );
    }
    Ok(Tensor::from_vec(data, (height, width, 3), device)?)
}
