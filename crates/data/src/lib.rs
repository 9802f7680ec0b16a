//! Training data for strata: LeRobot datasets and the samplers of the paper's Appendix.

pub mod error;
pub mod lerobot;
pub mod sampler;
pub mod stats;
pub mod video;
pub mod writer;

pub use error::{Error, Result};
pub use lerobot::{EpisodeMeta, LeRobotDataset, VideoSegment};
pub use video::Image;
pub use writer::{DatasetWriter, ImageStorage};
