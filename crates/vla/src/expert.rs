//! The geometry experts: what turns an observation's views into the geometry memory the adapters
//! read. VGGT ([`GeometryEncoder`], the paper's expert) or the simulator's privileged depth
//! expert ([`DepthGeometry`], issue 15 §2); [`Expert`] is whichever a checkpoint names.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use strata_models::{Error, Result};

use crate::depth::{DepthGeometry, DepthGeometryConfig, DepthView};
use crate::geometry::GeometryEncoder;

/// Where geometry comes from. VGGT ([`GeometryEncoder`]) reads the camera frames; the
/// privileged depth expert ([`DepthGeometry`], issue 15 §2) reads the simulator's depth render
/// of the same cameras instead. Either way the frames also give the router's image-quality
/// score and the cache key.
pub trait GeometryExpert {
    /// The geometry memory `[1, S·n, dim]` of one observation's views (uint8 HWC `[H, W, 3]`
    /// or float CHW `[3, H, W]` in [0, 1], any sizes).
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor>;
    /// Memory width.
    fn dim(&self) -> usize;
    /// Whether the memory comes from the views' metric depth ([`Self::encode_depth`]) rather
    /// than their pixels.
    fn reads_depth(&self) -> bool {
        false
    }
    /// The memory from the same views' metric depth; for an expert that [`Self::reads_depth`].
    fn encode_depth(&self, _depth: &[DepthView]) -> Result<Tensor> {
        Err(Error::Input(
            "this geometry expert reads camera frames, not depth".into(),
        ))
    }
}

impl GeometryExpert for DepthGeometry {
    fn encode_views(&self, _views: &[Tensor]) -> Result<Tensor> {
        Err(Error::Input(
            "the depth geometry expert reads the cameras' metric depth: send the depth views \
             (the robot profile's depth keys)"
                .into(),
        ))
    }

    fn dim(&self) -> usize {
        DepthGeometry::dim(self)
    }

    fn reads_depth(&self) -> bool {
        true
    }

    fn encode_depth(&self, depth: &[DepthView]) -> Result<Tensor> {
        self.memory(depth, &Device::Cpu)
    }
}

impl GeometryExpert for GeometryEncoder {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        let prepared = views
            .iter()
            .map(|v| self.prepare(&v.unsqueeze(0)?))
            .collect::<Result<Vec<_>>>()?;
        GeometryEncoder::memory(self, &Tensor::cat(&prepared, 1)?)
    }

    fn dim(&self) -> usize {
        GeometryEncoder::dim(self)
    }
}

/// The geometry expert a checkpoint loads: VGGT from its own checkpoint, or the privileged
/// depth expert its `strata_config.json` describes (see [`crate::policy::StrataPolicy::open`]).
#[derive(Debug, Clone)]
pub enum Expert {
    Vggt(Box<GeometryEncoder>),
    Depth(DepthGeometry),
}

impl GeometryExpert for Expert {
    fn encode_views(&self, views: &[Tensor]) -> Result<Tensor> {
        match self {
            Expert::Vggt(e) => e.encode_views(views),
            Expert::Depth(e) => GeometryExpert::encode_views(e, views),
        }
    }

    fn dim(&self) -> usize {
        match self {
            Expert::Vggt(e) => GeometryExpert::dim(e.as_ref()),
            Expert::Depth(e) => GeometryExpert::dim(e),
        }
    }

    fn reads_depth(&self) -> bool {
        matches!(self, Expert::Depth(_))
    }

    fn encode_depth(&self, depth: &[DepthView]) -> Result<Tensor> {
        match self {
            Expert::Vggt(e) => e.encode_depth(depth),
            Expert::Depth(e) => e.encode_depth(depth),
        }
    }
}

/// Which geometry expert a StrataVLA was trained with (`strata_config.json`
/// `"geometry_expert"`; absent means VGGT, the paper's expert, loaded from the `vggt` folder).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ExpertConfig {
    #[default]
    Vggt,
    /// The privileged depth expert of the simulator ([`DepthGeometry`]): parameter-free, so its
    /// settings are all it needs.
    Depth(DepthGeometryConfig),
}

impl ExpertConfig {
    pub(crate) fn is_vggt(&self) -> bool {
        *self == ExpertConfig::Vggt
    }
}
