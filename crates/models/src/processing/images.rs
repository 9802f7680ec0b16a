//! Camera views: `openpi_client.image_tools.resize_with_pad` and the three camera slots of
//! `src/openpi/models/model.py`, as π0's `[-1, 1]` CHW inputs.

use candle_core::{DType, Device, Tensor, D};

use crate::error::bail_input;
use crate::image::{resize_u8_grid, to_float_chw, Filter};
use crate::{Error, Result};

/// pi0's camera slots, in the order the model consumes them (`IMAGE_KEYS` in
/// `src/openpi/models/model.py`).
pub const IMAGE_KEYS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// pi0's view size, `(height, width)` (`IMAGE_RESOLUTION` in `src/openpi/models/model.py`).
pub const IMAGE_RESOLUTION: (usize, usize) = (224, 224);

/// Where a resized view lands inside the padded canvas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PadGeometry {
    pub resized_height: usize,
    pub resized_width: usize,
    /// Zero rows above the view (the odd row, if any, goes below).
    pub pad_top: usize,
    /// Zero columns left of the view (the odd column, if any, goes right).
    pub pad_left: usize,
}

/// The size and offset openpi's `_resize_with_pad_pil` computes
/// (`packages/openpi-client/src/openpi_client/image_tools.py`), with the same f64 arithmetic:
/// `ratio = max(w / width, h / height)`, sizes `int(h / ratio)`, `int(w / ratio)` (truncated),
/// offsets `int((height - resized_height) / 2)`.
pub fn resize_with_pad_geometry(
    in_height: usize,
    in_width: usize,
    height: usize,
    width: usize,
) -> Result<PadGeometry> {
    if in_height == 0 || in_width == 0 || height == 0 || width == 0 {
        bail_input!("cannot resize {in_height}x{in_width} to {height}x{width}");
    }
    if (in_height, in_width) == (height, width) {
        return Ok(PadGeometry {
            resized_height: height,
            resized_width: width,
            pad_top: 0,
            pad_left: 0,
        });
    }
    let ratio = (in_width as f64 / width as f64).max(in_height as f64 / height as f64);
    // `as usize` truncates toward zero like Python's `int`; the quotients are at most the target.
    let resized_height = ((in_height as f64 / ratio) as usize).min(height);
    let resized_width = ((in_width as f64 / ratio) as usize).min(width);
    if resized_height == 0 || resized_width == 0 {
        bail_input!(
            "a {in_height}x{in_width} image shrinks to {resized_height}x{resized_width} when fitted into {height}x{width}"
        );
    }
    Ok(PadGeometry {
        resized_height,
        resized_width,
        pad_top: (height - resized_height) / 2,
        pad_left: (width - resized_width) / 2,
    })
}

/// One uint8 HWC frame `[H, W, 3]` as an openpi client sends it: [`resize_with_pad`] to n×n,
/// back on the uint8 HWC grid (`image_tools.convert_to_uint8(resize_with_pad(...))`).
pub fn resize_with_pad_u8(frame: &Tensor, n: usize) -> Result<Tensor> {
    let chw = resize_with_pad(frame, n, n)?;
    Ok((chw * 255.0)?
        .round()?
        .to_dtype(DType::U8)?
        .permute((1, 2, 0))?
        .contiguous()?)
}

/// Fits uint8 HWC frames `[..., H, W, 3]` into `height`x`width` without distortion: bilinear
/// resize to [`resize_with_pad_geometry`]'s size, then zero (black) padding around it.
///
/// Mirrors `openpi_client.image_tools.resize_with_pad` (PIL `Image.resize(..., BILINEAR)` on the
/// uint8 image, pasted onto a black canvas), which openpi's `ResizeImages` transform uses. The
/// uint8 resize is [`resize_u8_grid`]: Pillow's two passes, each rounded to 8 bits. Bilinear taps
/// are small-denominator rationals, so some sums are exact ties that Pillow's 22-bit fixed point
/// and the f32 GEMM round apart: about 0.1-1% of pixels differ by one level. Returns f32
/// `[..., 3, height, width]` in [0, 1], on the uint8 grid.
pub fn resize_with_pad(images: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let dims = images.dims();
    if images.dtype() != DType::U8 || dims.len() < 3 || dims[dims.len() - 1] != 3 {
        bail_input!(
            "resize_with_pad expects uint8 HWC frames [..., H, W, 3], got {:?} {dims:?}",
            images.dtype()
        );
    }
    let (h, w) = (dims[dims.len() - 3], dims[dims.len() - 2]);
    let g = resize_with_pad_geometry(h, w, height, width)?;
    let x = to_float_chw(images)?;
    let x = resize_u8_grid(&x, g.resized_height, g.resized_width, Filter::Bilinear)?;
    let x = x.pad_with_zeros(D::Minus2, g.pad_top, height - g.resized_height - g.pad_top)?;
    let x = x.pad_with_zeros(D::Minus1, g.pad_left, width - g.resized_width - g.pad_left)?;
    Ok(x)
}

/// Maps uint8-grid values in [0, 1] to the model's [-1, 1] with `Observation.from_dict`'s f32
/// arithmetic for uint8 images, `u / 255 * 2 - 1` (a true division: candle's `x / 255.0` is a
/// multiply by the reciprocal, one ulp off for some levels).
fn to_signed_unit(x: &Tensor) -> Result<Tensor> {
    let levels = x.affine(255.0, 0.0)?.round()?;
    let denom = Tensor::new(255f32, x.device())?;
    Ok(levels.broadcast_div(&denom)?.affine(2.0, -1.0)?)
}

/// One frame per pi0 camera slot, each an optional uint8 HWC `[H, W, 3]` tensor of any size.
#[derive(Debug, Clone, Default)]
pub struct CameraFrames {
    pub base_0_rgb: Option<Tensor>,
    pub left_wrist_0_rgb: Option<Tensor>,
    pub right_wrist_0_rgb: Option<Tensor>,
}

impl CameraFrames {
    /// The frames in [`IMAGE_KEYS`] order.
    pub fn slots(&self) -> [(&'static str, Option<&Tensor>); 3] {
        [
            (IMAGE_KEYS[0], self.base_0_rgb.as_ref()),
            (IMAGE_KEYS[1], self.left_wrist_0_rgb.as_ref()),
            (IMAGE_KEYS[2], self.right_wrist_0_rgb.as_ref()),
        ]
    }
}

/// The model's image input: views and which of them are real.
#[derive(Debug, Clone)]
pub struct Pi0Images {
    /// f32 `[3 (slots), 3, height, width]` in [-1, 1], slots in [`IMAGE_KEYS`] order.
    pub images: Tensor,
    /// `false` for a slot that had no frame (the model ignores its tokens).
    pub masks: [bool; 3],
}

impl Pi0Images {
    /// π0's inputs for one observation (batch 1): the three slots as cameras `[1, 3, H, W]`
    /// with `[1]` masks, plus the prompt (`[1, L]` tokens and mask) and the state `[1, D]`.
    pub fn to_inputs(
        &self,
        lang_tokens: Tensor,
        lang_masks: Tensor,
        state: Tensor,
    ) -> Result<crate::pi0::Pi0Inputs> {
        let device = self.images.device();
        Ok(crate::pi0::Pi0Inputs {
            images: (0..self.masks.len())
                .map(|i| self.images.narrow(0, i, 1))
                .collect::<candle_core::Result<_>>()?,
            image_masks: self
                .masks
                .iter()
                .map(|&m| Tensor::new(&[m as u8], device))
                .collect::<candle_core::Result<_>>()?,
            lang_tokens,
            lang_masks,
            state,
        })
    }

    /// The masks as u8 `[3]` (1 = real view).
    pub fn mask_tensor(&self, device: &Device) -> Result<Tensor> {
        let m: Vec<u8> = self.masks.iter().map(|&m| m as u8).collect();
        Ok(Tensor::from_vec(m, 3, device)?)
    }
}

/// Builds the three views for pi0 from whatever cameras the robot has.
///
/// Each frame goes through [`resize_with_pad`] to `resolution` and then to [-1, 1]. A missing
/// slot is what openpi's policies feed for pi0 (`src/openpi/policies/libero_policy.py`): a
/// uint8 zeros image, i.e. -1 everywhere after `Observation.from_dict`, with mask `false` (pi0
/// masks padding views; pi0-FAST would keep them `true`). At least one frame is required, and all
/// frames must be on one device.
pub fn preprocess_cameras(frames: &CameraFrames, resolution: (usize, usize)) -> Result<Pi0Images> {
    let (height, width) = resolution;
    let slots = frames.slots();
    let Some(device) = slots
        .iter()
        .find_map(|(_, f)| f.map(|t| t.device().clone()))
    else {
        bail_input!("no camera frame given: pi0 needs at least one of {IMAGE_KEYS:?}");
    };
    let mut views = Vec::with_capacity(3);
    let mut masks = [false; 3];
    for (i, (slot, frame)) in slots.iter().enumerate() {
        let view = match frame {
            Some(frame) => {
                masks[i] = true;
                let prefix = |e: Error| match e {
                    Error::Input(msg) => Error::Input(format!("camera slot `{slot}`: {msg}")),
                    e => e,
                };
                check_frame(slot, frame, &device)?;
                let x = resize_with_pad(frame, height, width).map_err(prefix)?;
                to_signed_unit(&x)?
            }
            None => Tensor::full(-1f32, (3, height, width), &device)?,
        };
        views.push(view);
    }
    Ok(Pi0Images {
        images: Tensor::stack(&views, 0)?,
        masks,
    })
}

fn check_frame(slot: &str, frame: &Tensor, device: &Device) -> Result<()> {
    let dims = frame.dims();
    if frame.dtype() != DType::U8 {
        bail_input!(
            "camera slot `{slot}`: expected a uint8 HWC frame [H, W, 3], got dtype {:?} (shape {dims:?})",
            frame.dtype()
        );
    }
    if dims.len() != 3 || dims[2] != 3 {
        bail_input!(
            "camera slot `{slot}`: expected a uint8 HWC frame [H, W, 3], got shape {dims:?}"
        );
    }
    if dims[0] == 0 || dims[1] == 0 {
        bail_input!("camera slot `{slot}`: empty frame (shape {dims:?})");
    }
    if !frame.device().same_device(device) {
        bail_input!(
            "camera slot `{slot}`: frame is on {:?}, other frames on {device:?}",
            frame.device()
        );
    }
    Ok(())
}
