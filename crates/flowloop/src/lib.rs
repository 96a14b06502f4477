#![doc = include_str!("../../../README.md")]

// The concept crates below `flowloop`, re-exported under the module names the pipeline uses, so an
// embedder needs one dependency and one set of paths (`flowloop::geometry::Se3`, ...).
pub use flowloop_eval as eval;
pub use flowloop_geometry as geometry;
pub use flowloop_graph as pose_graph;
pub use flowloop_io::{formats, input};
#[cfg(feature = "learned")]
pub use flowloop_nn::{flow, heads};

pub mod odometry;
pub mod output;
pub mod pipeline;
pub mod place_recognition;
#[cfg(feature = "rerun")]
pub mod viz;
