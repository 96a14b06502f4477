//! Visual odometry: relative camera motion from consecutive frames.
//!
//! Two backends implement [`Odometry`]:
//! - [`GeometricOdometry`]: kornia-rs FAST corners tracked by pyramidal Lucas-Kanade, relative
//!   pose from kornia-3d's 5-point essential solver with RANSAC, scale from triangulation against
//!   the previous step. It is the baseline every learned claim is measured against.
//! - [`LearnedOdometry`] (feature `learned`): the dual-task network of module `heads` (flow
//!   backbone + triple head), with the pose from the head or from the predicted flow; or
//!   [`GeometricOdometry`] with the network's flow as a [`FlowPrior`] of its tracks
//!   ([`learned_odometry`], [`PoseSource::GuidedTracks`]).
//!
//! Each call reports the motion of the new frame relative to a *reference frame* that the backend
//! names (the last frame at which it measured motion), so a backend can hold its reference while
//! the camera barely moves and the pipeline chains `world_from_cur = world_from_ref · ref_from_cur`.

mod bundle;
mod fast_cells;
mod geometric;
mod ground;
#[cfg(feature = "learned")]
mod learned;
mod lk;
mod prepare;
mod two_view;
mod window;

pub use geometric::{FlowPrior, GeometricConfig, GeometricOdometry};
#[cfg(feature = "learned")]
pub use learned::{
    LearnedConfig, LearnedOdometry, NetworkFlowPrior, PoseSource, TINY_WEIGHTS,
    flow_correspondences, learned_odometry,
};
pub use two_view::{TwoViewError, TwoViewParams, TwoViewPose, relative_pose_5pt};

use crate::formats::FlowField;
use crate::geometry::{Mat6, Se3};
use crate::input::{Frame, FrameIndex};

/// Errors of the odometry backends.
#[derive(Debug, thiserror::Error)]
pub enum OdometryError {
    /// The frame's image or intrinsics do not fit the backend (size change, bad intrinsics).
    #[error("frame {index}: {message}")]
    BadFrame {
        /// Frame index.
        index: FrameIndex,
        /// What is wrong.
        message: String,
    },
    /// An image operation failed inside kornia.
    #[error("frame {index}: image operation failed: {message}")]
    Image {
        /// Frame index.
        index: FrameIndex,
        /// kornia's message.
        message: String,
    },
    /// A network backend failed.
    #[error("frame {index}: network: {message}")]
    Network {
        /// Frame index.
        index: FrameIndex,
        /// The message.
        message: String,
    },
}

/// How the translation of an estimate is scaled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleSource {
    /// Metric, from ground truth (TartanVO's evaluation convention).
    GroundTruth,
    /// Consistent along the chain, from triangulation against the previous step; the unit is the
    /// first step's length.
    Triangulation,
    /// Assumed: the previous step's length carried over (constant speed), because the scale could
    /// not be measured.
    ConstantSpeed,
    /// No translation measured (the camera did not move enough, or the motion estimate failed):
    /// the pose is held at the reference's.
    None,
    /// Nothing measured: the tracking was lost, the motion is the last measured step's
    /// (constant velocity) and the backend restarted from this frame. Counted as a lost frame
    /// ([`crate::pipeline::SlamResult::odometry_lost`]).
    Predicted,
}

/// A feature seen in the reference frame and found again in the current frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    /// Pixel position `(x, y)` in the reference frame.
    pub reference: [f32; 2],
    /// Pixel position `(x, y)` in the current frame.
    pub current: [f32; 2],
    /// True if it supported the accepted motion estimate (a RANSAC inlier); false for outliers
    /// and for frames where no motion was estimated.
    pub inlier: bool,
}

/// One odometry measurement.
#[derive(Clone, Debug)]
pub struct OdometryEstimate {
    /// Index of the reference frame the motion is measured from.
    pub reference: FrameIndex,
    /// `ref_from_cur`: the pose of the current camera in the reference camera's frame.
    pub ref_from_cur: Se3,
    /// Information matrix of `ref_from_cur` in its tangent space `[rho; omega]`.
    pub information: Mat6,
    /// Where the translation's scale came from.
    pub scale: ScaleSource,
    /// Median feature displacement (or flow magnitude) from the reference, pixels.
    pub parallax_px: f64,
    /// Number of inlier correspondences behind the estimate (0 if not measured).
    pub inliers: usize,
    /// True if this frame became the backend's new reference.
    pub new_reference: bool,
    /// Dense optical flow into the current frame, for backends that compute it: from the
    /// reference ([`LearnedOdometry`]) or from the previous frame (the [`FlowPrior`] of a
    /// flow-guided [`GeometricOdometry`]). The field may be coarser than the image; its vectors
    /// are in the field's own pixel units. `None` for sparse backends.
    pub flow: Option<FlowField>,
    /// Sparse correspondences from the reference to the current frame behind the estimate (the
    /// geometric backend's tracks); empty for dense backends.
    pub correspondences: Vec<Correspondence>,
}

/// A visual-odometry backend.
pub trait Odometry: Send {
    /// Short name for logs ("geometric", "learned").
    fn name(&self) -> &'static str;

    /// Processes the next frame. Returns `None` for the first frame (which becomes the reference).
    ///
    /// # Errors
    /// [`OdometryError`] if the frame cannot be processed at all; tracking failures are not errors
    /// but estimates with [`ScaleSource::None`] and low information.
    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError>;

    /// A hint that `frame` will be tracked after the frames tracked or hinted so far. A backend
    /// that runs part of its work on other threads (the network of the flow-guided backend,
    /// feature `learned`) starts on it now, so that it overlaps the tracking of the frames
    /// before it. Hints are only hints: a frame that is tracked without one, or out of the
    /// hinted order, is processed as if there had been none. The default ignores them.
    fn prefetch(&mut self, _frame: &Frame) {}

    /// How many frames ahead of the one being tracked [`Odometry::prefetch`] pays off (0: it
    /// does nothing, the default).
    fn lookahead(&self) -> usize {
        0
    }

    /// Time spent in each stage of the backend since it was created, in milliseconds, in
    /// pipeline order (for profiles and benchmarks; empty for backends that do not time their
    /// stages).
    fn stage_ms(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}
