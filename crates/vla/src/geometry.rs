//! Geometry memory (paper Eq. 1): `V3d = Flatten(Stride_2(Reshape_{h×w}(Drop_special(A_L(I)))))`.
//!
//! Views are resized to the aggregator's image size (518² for VGGT-1B) with Pillow-compatible
//! bicubic resampling (what VGGT's own `load_and_preprocess_images` uses; uint8 frames follow
//! Pillow's 8-bit path, float views its float path, clamped to [0, 1]); the last
//! aggregator layer (frame ‖ global, 2C channels) loses its `patch_start_idx` special tokens, is
//! laid out on the h×w patch grid, subsampled at rows/cols 0, 2, 4, …, and flattened view-major:
//! `[B, S·n, 2C]` with n = ⌈h/2⌉·⌈w/2⌉ (361 for 37×37).

use candle_core::{DType, Tensor};
use strata_models::image::{resize, resize_u8_grid, to_float_chw, Filter};
use strata_models::vggt::Aggregator;
use strata_models::{Error, Result};

/// Grid subsampling stride of the paper's geometry memory.
pub const MEMORY_STRIDE: usize = 2;

/// Eq. 1 on an aggregator layer output `[B, S, P, 2C]` whose patch tokens start at
/// `patch_start_idx` and lie row-major on a `grid = (h, w)` patch grid.
pub fn geometry_memory(
    layer: &Tensor,
    patch_start_idx: usize,
    grid: (usize, usize),
    stride: usize,
) -> Result<Tensor> {
    let (b, s, p, c2) = layer.dims4()?;
    let (h, w) = grid;
    if stride == 0 {
        return Err(Error::Input(
            "geometry memory stride must be positive".into(),
        ));
    }
    if p != patch_start_idx + h * w {
        return Err(Error::Input(format!(
            "layer output has {p} tokens per view, expected {patch_start_idx} special + {h}x{w} patches"
        )));
    }
    let dev = layer.device();
    let pick = |n: usize| -> Result<Tensor> {
        let idx: Vec<u32> = (0..n).step_by(stride).map(|i| i as u32).collect();
        Ok(Tensor::new(idx, dev)?)
    };
    let rows = pick(h)?;
    let cols = pick(w)?;
    let (nh, nw) = (rows.dim(0)?, cols.dim(0)?);
    let patches = layer
        .narrow(2, patch_start_idx, h * w)?
        .reshape((b, s, h, w, c2))?
        .index_select(&rows, 2)?
        .index_select(&cols, 3)?;
    Ok(patches.reshape((b, s * nh * nw, c2))?)
}

/// Frozen VGGT aggregator turned into the geometry memory the Geometry Adapters attend to.
#[derive(Debug, Clone)]
pub struct GeometryEncoder {
    aggregator: Aggregator,
}

impl GeometryEncoder {
    pub fn new(aggregator: Aggregator) -> Self {
        Self { aggregator }
    }

    pub fn aggregator(&self) -> &Aggregator {
        &self.aggregator
    }

    /// Memory tokens per view (361 for VGGT-1B at 518²).
    pub fn tokens_per_view(&self) -> usize {
        let g = self.aggregator.config().grid();
        g.div_ceil(MEMORY_STRIDE).pow(2)
    }

    /// Memory channels (frame ‖ global: 2·embed_dim, 2048 for VGGT-1B).
    pub fn dim(&self) -> usize {
        2 * self.aggregator.config().embed_dim
    }

    /// Camera frames → aggregator input `[B, S, 3, img, img]` f32 in [0, 1].
    ///
    /// `views` is uint8 HWC (`[B, S, H, W, 3]`, or `[S, H, W, 3]` for one sequence) or float CHW in
    /// [0, 1] (`[B, S, 3, H, W]` or `[S, 3, H, W]`); any H×W is resized to the model size.
    pub fn prepare(&self, views: &Tensor) -> Result<Tensor> {
        let views = match views.rank() {
            4 => views.unsqueeze(0)?,
            5 => views.clone(),
            _ => {
                return Err(Error::Input(format!(
                    "views must be [B, S, H, W, 3] uint8 or [B, S, 3, H, W] float (or without B), got shape {:?}",
                    views.dims()
                )))
            }
        };
        let x = to_float_chw(&views)?;
        let size = self.aggregator.config().img_size;
        if views.dtype() == DType::U8 {
            // 8-bit frames: resize exactly as PIL would before `ToTensor`.
            resize_u8_grid(&x, size, size, Filter::Bicubic)
        } else {
            Ok(resize(&x, size, size, Filter::Bicubic)?.clamp(0f32, 1f32)?)
        }
    }

    /// The geometry memory `[B, S·n, 2C]` for the given views.
    pub fn encode(&self, views: &Tensor) -> Result<Tensor> {
        self.memory(&self.prepare(views)?)
    }

    /// The geometry memory of already prepared images (`[B, S, 3, img, img]`, see [`Self::prepare`]).
    pub fn memory(&self, images: &Tensor) -> Result<Tensor> {
        let out = self.aggregator.forward(images)?;
        geometry_memory(out.last(), out.patch_start_idx, out.grid, MEMORY_STRIDE)
    }
}
