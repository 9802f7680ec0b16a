//! The StrataVLA mechanism on top of the base policy.
//!
//! - [`geometry`]: the geometry memory `V3d` (paper Eq. 1) from the frozen VGGT aggregator.
//! - [`adapter`]: Geometry Adapters, the cross-attention that injects `V3d` into image tokens.
//! - [`router`]: the task-aware router and its gate α.
//! - [`cache`]: dHash keys and the LRU geometry cache.
//! - [`depth`]: the privileged depth expert of the simulator (issue 15 §2).
//! - [`expert`]: the geometry-expert trait and the expert a checkpoint names.
//! - [`config`]: [`StrataConfig`], what StrataVLA adds to π0, and its modules' checkpoint names.
//! - [`policy`]: [`StrataPolicy`], one step from observation to action chunk; [`loading`] opens
//!   its checkpoint folders.
//! - [`oft_policy`]: [`StrataOft`], StrataVLA on OpenVLA-OFT (adapters after Llama layers
//!   {4, 15, 24}).
//! - [`random`]: random-weight models (demo, tests, benchmarks) and their presets.
//!
//! Where geometry enters π0 reads in two files: π0's `PrefixHook` (`strata_models::pi0::gemma`)
//! and [`adapter::GeometryInjection`] beside the adapter math.

pub mod adapter;
pub mod cache;
pub mod config;
pub mod depth;
pub mod expert;
pub mod geometry;
pub mod loading;
pub mod oft_policy;
pub mod policy;
pub mod random;
pub mod router;

pub use adapter::{GeometryAdapter, GeometryAdapterConfig};
pub use cache::{dhash, CacheEvent, CacheKeyConfig, CacheStats, GeometryCache};
pub use config::StrataConfig;
pub use expert::GeometryExpert;
pub use geometry::{geometry_memory, GeometryEncoder};
pub use oft_policy::StrataOft;
pub use policy::{Route, RouteCounts, StrataPolicy};
pub use router::{GeometryRouter, RouterConfig, RouterOutput};
