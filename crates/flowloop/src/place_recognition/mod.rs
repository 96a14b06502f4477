//! Place recognition and loop closure: keyframe descriptors, retrieval of earlier keyframes that
//! look alike, and geometric verification of each candidate into a [`LoopClosure`].
//!
//! The pipeline talks to this stage through the [`LoopCloser`] trait, so any recognizer (the raw
//! thumbnail baseline, the distilled student, the triple head's mixer) plugs in.

pub mod closer;
pub mod database;
mod eval;
mod fused;
mod hamming;
pub mod index;
#[cfg(feature = "learned")]
pub mod learned;
mod loop_eval;
mod raw;
mod topk;
pub mod verify;

pub use closer::{CloserStats, CloserTimings, DescriptorLoopCloser, LoopCloserParams};
pub use fused::FusedDescriber;
pub use raw::{RawDescriptor, thumbnail};
pub use verify::{KeyframeFeatures, Rejection, Verified, VerifyParams, verify_pair};

pub use database::{
    BATCH_BLOCK_ROWS, DescriptorDatabase, EntryMeta, QueryOptions, SpatialGate, TemporalWindow,
    dot, l2_normalize,
};
pub use eval::{
    DUPLICATE_GRAY_LEVELS, RecallReport, distinguishable_queries, evaluate_recall,
    evaluate_recall_on, image_files, load_images,
};
pub use index::{CompressedIndex, IndexParams};
pub use loop_eval::{LoopReport, LoopTruth, evaluate_loops};
pub use topk::Match;

use crate::geometry::{Mat7, Se3, Sim3};
use crate::input::{Frame, FrameImage, FrameIndex};

/// Errors of the place-recognition stage.
#[derive(Debug, thiserror::Error)]
pub enum PlaceError {
    /// A frame cannot be described (wrong size, empty image).
    #[error("frame {index}: {message}")]
    BadFrame {
        /// Frame index.
        index: FrameIndex,
        /// What is wrong.
        message: String,
    },
    /// A descriptor has the wrong dimension for the database.
    #[error("descriptor has dimension {found}, the database holds {expected}")]
    Dimension {
        /// Expected dimension.
        expected: usize,
        /// Found dimension.
        found: usize,
    },
    /// A network backend failed.
    #[error("network: {0}")]
    Network(String),
    /// Reading or writing a file failed.
    #[error(transparent)]
    Format(#[from] crate::formats::FormatError),
    /// A descriptor is zero or not finite.
    #[error("descriptor {label}: {message}")]
    BadDescriptor {
        /// Label of the entry (or query number).
        label: u64,
        /// What is wrong.
        message: String,
    },
    /// A binary file (database, index) is malformed.
    #[error("{path}: byte {offset}: {message}")]
    Corrupt {
        /// The file.
        path: std::path::PathBuf,
        /// Byte offset of the bad field.
        offset: u64,
        /// What is wrong.
        message: String,
    },
    /// An image operation inside kornia failed.
    #[error("frame {index}: image operation failed: {message}")]
    Image {
        /// Frame index.
        index: FrameIndex,
        /// kornia's message.
        message: String,
    },
    /// Parameters that cannot work (empty training set, zero dimension).
    #[error("invalid parameters: {0}")]
    Params(String),
}

pub use crate::ids::KeyframeId;

/// A keyframe handed to the loop closer.
#[derive(Clone, Copy, Debug)]
pub struct KeyframeInfo {
    /// Keyframe number.
    pub id: KeyframeId,
    /// Frame index in the sequence.
    pub frame_index: FrameIndex,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Current estimate of `world_from_cam` (odometry, or optimised after earlier loops).
    pub world_from_cam: Se3,
    /// Scale of the keyframe's pose-graph node `world_from_kf` (world units per local map
    /// unit; 1 until a loop correction changes it). With `world_from_cam` it gives the node's
    /// Sim(3) pose, see [`KeyframeInfo::world_from_kf`].
    pub local_scale: f64,
}

impl KeyframeInfo {
    /// The node pose `world_from_kf` as a Sim(3): rotation and translation of
    /// `world_from_cam`, scale [`KeyframeInfo::local_scale`].
    pub fn world_from_kf(&self) -> Sim3 {
        let s = if self.local_scale.is_finite() && self.local_scale > 0.0 {
            self.local_scale
        } else {
            1.0
        };
        Sim3::new(
            self.world_from_cam.rotation,
            self.world_from_cam.translation,
            s,
        )
    }
}

/// Turns an image into a global place descriptor (any length, normalised by the database).
pub trait Describer: Send + Sync {
    /// Short name (`raw`, `student`, `teacher0`, ...).
    fn name(&self) -> &str;

    /// Descriptor length.
    fn dim(&self) -> usize;

    /// The descriptor of one image.
    ///
    /// # Errors
    /// [`PlaceError`] if the image cannot be described.
    fn describe(&self, image: &FrameImage) -> Result<Vec<f32>, PlaceError>;

    /// Descriptors of several images (networks override this to batch).
    ///
    /// # Errors
    /// As [`Describer::describe`].
    fn describe_batch(&self, images: &[FrameImage]) -> Result<Vec<Vec<f32>>, PlaceError> {
        images.iter().map(|i| self.describe(i)).collect()
    }
}

/// A verified loop closure between two keyframes.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopClosure {
    /// Frame index of the newer keyframe (the query).
    pub query: FrameIndex,
    /// Frame index of the older keyframe it matched.
    pub matched: FrameIndex,
    /// `matched_from_query`: the query camera in the matched camera's frame. The scale part is the
    /// ratio of the two keyframes' local map scales (1 when the verifier cannot measure it, with
    /// a correspondingly small information on `sigma`).
    pub matched_from_query: Sim3,
    /// Information matrix in the Sim(3) tangent `[rho; omega; sigma]`.
    pub information: Mat7,
    /// Retrieval similarity (cosine) of the pair.
    pub score: f32,
    /// Inlier correspondences of the geometric verification.
    pub inliers: usize,
}

/// A retrieval candidate that geometric verification rejected.
#[derive(Clone, Debug, PartialEq)]
pub struct RejectedCandidate {
    /// Frame index of the newer keyframe (the query).
    pub query: FrameIndex,
    /// Frame index of the older keyframe that retrieval proposed.
    pub matched: FrameIndex,
    /// Retrieval similarity (cosine) of the pair.
    pub score: f32,
    /// Why verification rejected it.
    pub reason: Rejection,
}

impl std::fmt::Display for RejectedCandidate {
    /// `frame 512 -> 31 (score 0.84): 12 ORB matches`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frame {} -> {} (score {:.2}): {}",
            self.query, self.matched, self.score, self.reason
        )
    }
}

/// Proposes and verifies loop closures, one keyframe at a time.
pub trait LoopCloser: Send {
    /// Short name for logs.
    fn name(&self) -> &'static str;

    /// Adds `frame` (a new keyframe) to the database and returns the loop closures it verified
    /// against earlier keyframes, sorted by `(matched, query)`.
    ///
    /// # Errors
    /// [`PlaceError`] if the frame cannot be described.
    fn process_keyframe(
        &mut self,
        keyframe: &KeyframeInfo,
        frame: &Frame,
    ) -> Result<Vec<LoopClosure>, PlaceError>;

    /// The place descriptor stored for keyframe `id` (a [`KeyframeInfo::id`]), for
    /// visualisation of the keyframe similarity matrix. `None` if the recognizer keeps no
    /// descriptor for it or does not expose descriptors (the default).
    fn descriptor(&self, _id: KeyframeId) -> Option<&[f32]> {
        None
    }

    /// The candidates that the last [`LoopCloser::process_keyframe`] call retrieved and
    /// verification rejected, with the reasons; the call empties the list. Recognizers without
    /// a separate verification stage report none (the default).
    fn take_rejected(&mut self) -> Vec<RejectedCandidate> {
        Vec::new()
    }
}
