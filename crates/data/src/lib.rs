//! Training data for strata: LeRobot datasets and the samplers of the paper's Appendix.

pub mod error;
pub mod inspect;
pub mod lerobot;
pub mod libero_tasks;
pub mod norm_stats;
pub mod sampler;
pub mod stats;
pub mod validate;
pub mod video;
pub mod writer;

pub use error::{Error, Result};
pub use lerobot::{EpisodeMeta, LeRobotDataset, VideoSegment};
pub use video::Image;
pub use writer::{DatasetWriter, ImageStorage};
