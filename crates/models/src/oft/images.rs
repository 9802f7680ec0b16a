//! OFT's camera frames as its LIBERO evaluation feeds them (moojink/openvla-oft
//! `experiments/robot/openvla_utils.py` `prepare_images_for_vla`): resized to the backbones' size
//! (Prismatic's `resize-naive`, PIL bicubic) when they are not, then the center crop of the
//! released settings. Serving and training (`strata_train::oft_data`) use the same function.

use candle_core::{DType, Tensor};

use crate::Result;

/// `center_crop_image`'s crop: the central 90 % of the area (`crop_scale = 0.9`).
const CROP_AREA: f64 = 0.9;

/// One camera frame (uint8 `[H, W, 3]`) as the OFT backbones take it: resized to `size` with
/// PIL's bicubic filter when it is not `size × size` (the processor's `resize-naive`), then
/// [`center_crop`].
pub fn policy_image(frame: &Tensor, size: usize) -> Result<Tensor> {
    let (h, w, _) = frame.dims3()?;
    let resized = if (h, w) == (size, size) {
        frame.clone()
    } else {
        use crate::image::{resize_u8_grid, to_float_chw, Filter};
        let chw = resize_u8_grid(&to_float_chw(frame)?, size, size, Filter::Bicubic)?;
        (chw * 255.0)?
            .round()?
            .to_dtype(DType::U8)?
            .permute((1, 2, 0))?
            .contiguous()?
    };
    center_crop(&resized)
}

/// `center_crop_image` of OFT's LIBERO evaluation: `tf.image.crop_and_resize` of the central
/// box of side `sqrt(0.9)` (90 % of the area) back to the same size, bilinear on `[0, 1]`
/// floats, then `convert_image_dtype` to uint8 (`⌊x · 255.5⌋`, saturated). TF's sample
/// positions: `y = y1·(H − 1) + i·(y2 − y1)·(H − 1)/(H_out − 1)`.
pub fn center_crop(frame: &Tensor) -> Result<Tensor> {
    let (h, w, c) = frame.dims3()?;
    let src = frame.flatten_all()?.to_vec1::<u8>()?;
    let side = CROP_AREA.sqrt();
    let (lo, hi) = ((1.0 - side) / 2.0, (1.0 + side) / 2.0);
    let coords = |n: usize| -> Vec<(usize, usize, f64)> {
        (0..n)
            .map(|i| {
                let step = if n > 1 {
                    (hi - lo) * (n - 1) as f64 / (n - 1) as f64
                } else {
                    0.0
                };
                let p = lo * (n - 1) as f64 + i as f64 * step;
                let p0 = p.floor().clamp(0.0, (n - 1) as f64) as usize;
                let p1 = (p0 + 1).min(n - 1);
                (p0, p1, p - p0 as f64)
            })
            .collect()
    };
    let (ys, xs) = (coords(h), coords(w));
    let at = |y: usize, x: usize, k: usize| src[(y * w + x) * c + k] as f64 / 255.0;
    let mut out = Vec::with_capacity(h * w * c);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            for k in 0..c {
                let top = at(y0, x0, k) + (at(y0, x1, k) - at(y0, x0, k)) * fx;
                let bottom = at(y1, x0, k) + (at(y1, x1, k) - at(y1, x0, k)) * fx;
                let v = (top + (bottom - top) * fy).clamp(0.0, 1.0);
                out.push((v * 255.5).floor().min(255.0) as u8);
            }
        }
    }
    Ok(Tensor::from_vec(out, (h, w, c), frame.device())?)
}
