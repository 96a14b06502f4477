//! Observers: visualisation and logging hooks the core never depends on.

use super::{FrameOutput, Slam, SlamResult};
use crate::input::{Frame, FrameIndex};
use crate::place_recognition::{LoopClosure, RejectedCandidate};
use serde::Serialize;

/// Wall time of each stage for one frame, milliseconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StageTimings {
    /// Odometry.
    pub odometry_ms: f64,
    /// Place recognition and loop verification of the keyframe whose loop closing was applied
    /// at this frame ([`FrameOutput::closed_keyframe`]; in the background mode it ran beside
    /// the odometry of the frames before).
    pub place_ms: f64,
    /// Pose-graph optimisation (after accepted loops only; in the background, like
    /// `place_ms`).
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
    /// When the loop closing of the keyframe at frame `keyframe` is applied, in keyframe order:
    /// the loops accepted for it and the candidates verification rejected. In the background
    /// mode this comes with the next keyframe's frame (before its [`Observer::on_frame`]) or
    /// from [`Slam::flush`] / [`Slam::finish`] for the last keyframe.
    fn on_loop_closing(
        &mut self,
        _keyframe: FrameIndex,
        _loops: &[LoopClosure],
        _rejected: &[RejectedCandidate],
        _slam: &Slam,
    ) {
    }
    /// When the run ends.
    fn on_finish(&mut self, _result: &SlamResult) {}
}
