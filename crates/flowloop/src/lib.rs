#![doc = include_str!("../../../README.md")]

// The concept crates below `flowloop`, re-exported under the module names the pipeline uses, so an
// embedder needs one dependency and one set of paths (`flowloop::geometry::Se3`, ...).
pub use flowloop_eval as eval;
pub use flowloop_geometry as geometry;
pub use flowloop_graph as pose_graph;
pub use flowloop_io::{formats, ids, input};
#[cfg(feature = "learned")]
pub use flowloop_nn::{flow, heads};
/// The `image` crate of [`input::FrameImage`], so that an embedder builds frames with the same
/// version.
pub use image;

pub mod odometry;
pub mod output;
pub mod pipeline;
pub mod place_recognition;
#[cfg(feature = "rerun")]
pub mod viz;

/// What a robot stack needs to push frames and read poses:
/// `use flowloop::prelude::*;`.
pub mod prelude {
    pub use crate::geometry::{PinholeIntrinsics, Se3, Sim3, Trajectory};
    pub use crate::input::{Frame, FrameImage, FrameIndex, FrameSource};
    pub use crate::odometry::{Odometry, OdometryEstimate};
    pub use crate::pipeline::{
        FrameOutput, KeyframeId, Observer, PipelineError, Slam, SlamBuilder, SlamConfig, SlamResult,
    };
    pub use crate::place_recognition::{LoopCloser, LoopClosure};
}
