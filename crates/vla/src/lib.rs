//! The StrataVLA mechanism on top of the base policy.
//!
//! - [`geometry`]: the geometry memory `V3d` (paper Eq. 1) from the frozen VGGT aggregator.
//! - [`adapter`]: Geometry Adapters, the cross-attention that injects `V3d` into image tokens.
//! - [`router`]: the task-aware router and its gate α.
//! - [`cache`]: dHash keys and the LRU geometry cache.

pub mod adapter;
pub mod cache;
pub mod depth;
pub mod geometry;
pub mod policy;
pub mod router;

pub use adapter::{GeometryAdapter, GeometryAdapterConfig};
pub use cache::{dhash, CacheEvent, CacheKeyConfig, CacheStats, GeometryCache};
pub use geometry::{geometry_memory, GeometryEncoder};
pub use policy::{GeometryExpert, Route, StrataConfig, StrataPolicy};
pub use router::{GeometryRouter, RouterConfig, RouterOutput};
