//! The StrataVLA mechanism on top of the base policy.
//!
//! - [`geometry`]: the geometry memory `V3d` (paper Eq. 1) from the frozen VGGT aggregator.

pub mod geometry;

pub use geometry::{geometry_memory, GeometryEncoder};
