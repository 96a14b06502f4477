//! Observers: visualisation and logging hooks the core never depends on.

use super::{FrameOutput, Slam, SlamResult};
use crate::input::Frame;
use serde::Serialize;

/// Wall time of each stage for one frame, milliseconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StageTimings {
    /// Odometry.
    pub odometry_ms: f64,
    /// Place recognition and loop verification (keyframes only).
    pub place_ms: f64,
    /// Pose-graph optimisation (after accepted loops only).
    pub graph_ms: f64,
    /// Everything.
    pub total_ms: f64,
}

/// Receives the pipeline's outputs. Every method has a no-op default.
pub trait Observer: Send {
    /// After each frame.
    fn on_frame(&mut self, _frame: &Frame, _output: &FrameOutput, _slam: &Slam) {}
    /// After each pose-graph optimisation (keyframe poses changed).
    fn on_graph_optimized(&mut self, _slam: &Slam) {}
    /// When the run ends.
    fn on_finish(&mut self, _result: &SlamResult) {}
}
