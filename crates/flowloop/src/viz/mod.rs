//! Rerun recordings of a run (feature `rerun`): a [`RerunObserver`] that logs what the pipeline
//! sees and estimates, saved to an `.rrd` file or streamed to a viewer.
//!
//! # Recording layout
//!
//! Two timelines: `frame` (sequence, the frame index) and `time` (duration, the frame
//! timestamp in seconds). The entity paths are the constants of [`paths`]; the top-level
//! `viz/README.md` lists them with their archetypes and when they are logged (a test reads that
//! list back from a recording). World coordinates are the pipeline's `world` frame; cameras are
//! RDF (x right, y down, z forward), the crate's camera convention.
//!
//! - Each frame: the camera pose (`world/camera`, `Transform3D` world_from_cam), its position on
//!   the top-down map (`map/camera`) and scalars: the Sim(3)-aligned RMS ATE so far
//!   ([`RunningSim3Ate`]), milliseconds per stage, keyframe and loop counts, inliers and
//!   parallax; with ground truth and a loop closer, at each keyframe the precision and recall
//!   of the loops so far ([`crate::eval::RunningLoopEvaluation`]). Scalars are buffered and sent as columns ([`rerun::RecordingStream::send_columns`])
//!   every [`RerunOptions::scalar_batch`] frames and at the end.
//! - Every [`RerunOptions::images_every`] frames: the image (`world/camera/image`, `Pinhole` +
//!   JPEG-encoded image, downscaled so that its longer side is at most
//!   [`RerunOptions::max_image_side`]) and the odometry's evidence on it (sparse tracks coloured
//!   with the Middlebury flow wheel, and the dense flow field colour-coded when the backend has
//!   one).
//! - Every [`RerunOptions::trajectory_every`] keyframes (a graph optimisation in between is
//!   shown then) and at the end: the estimated, ground-truth and odometry-only trajectories in 3-D (`world/trajectory/*`)
//!   and on the map (`map/*`), and the keyframe positions.
//! - Each keyframe with a descriptor adds a row to the keyframe similarity matrix (logged as a
//!   `Tensor` every [`RerunOptions::similarity_every`] keyframes and at the end).
//! - Each accepted loop and each graph optimisation: loop edges from the query's odometry-only
//!   position to the matched keyframe (green accepted, red rejected by the robust solver), a text
//!   event and the loop's retrieval score.
//!
//! The blueprint ([`review_layout`]) depends on what the run has ([`RunContents`]). It is sent
//! once, as the active and default blueprint: at the end of the run for a file sink (framing the
//! map and the 3-D view on the whole route), at the first odometry estimate when streaming.
//!
//! The recording is written by Rerun's background threads; call [`RerunHandle::finish`] after
//! [`crate::pipeline::Slam::finish`] to flush it and learn of any logging error.

pub mod ate;
pub mod blueprint;
pub mod color;
mod convert;
mod observer;

pub use ate::RunningSim3Ate;
pub use blueprint::{
    Layout, RunContents, SceneBounds, ViewClass, ViewSpec, review_layout, send_blueprint,
};
pub use color::{FlowColorWheel, WHEEL_SIZE};
pub use convert::{pinhole, pixel_to_rerun, positions, quat, transform_se3, vec3};
pub use observer::{RerunHandle, RerunObserver};

use std::path::PathBuf;

/// The address `rerun` viewers listen on by default (`rerun --serve` / the native viewer).
pub const DEFAULT_CONNECT_URL: &str = rerun::DEFAULT_CONNECT_URL;

/// Errors of the visualisation module.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// Creating the recording stream failed (the `.rrd` file cannot be created, a bad URL).
    #[error("rerun: cannot open {target}")]
    Open {
        /// The file or URL.
        target: String,
        /// Rerun's error.
        #[source]
        source: rerun::RecordingStreamError,
    },
    /// The application id is not valid (empty).
    #[error("rerun: invalid application id {id:?}: {message}")]
    ApplicationId {
        /// The id.
        id: String,
        /// Rerun's message.
        message: String,
    },
    /// Logging an entity failed (serialisation of a component).
    #[error("rerun: logging {entity}: {message}")]
    Log {
        /// Entity path.
        entity: String,
        /// Rerun's message.
        message: String,
    },
    /// Flushing the recording to its sink failed or timed out.
    #[error("rerun: flushing the recording to {target}: {message}")]
    Flush {
        /// The file or URL.
        target: String,
        /// Rerun's message.
        message: String,
    },
}

/// Where the recording goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RerunSink {
    /// Save to an `.rrd` file (created or truncated).
    File(PathBuf),
    /// Stream over gRPC to a viewer, e.g. [`DEFAULT_CONNECT_URL`].
    Connect(String),
}

impl RerunSink {
    /// The file path or URL, for messages.
    pub fn target(&self) -> String {
        match self {
            Self::File(p) => p.display().to_string(),
            Self::Connect(u) => u.clone(),
        }
    }
}

/// Options of a [`RerunObserver`].
#[derive(Clone, Debug)]
pub struct RerunOptions {
    /// Rerun application id (the viewer groups recordings and blueprints by it).
    pub application_id: String,
    /// Recording name shown in the viewer.
    pub recording_name: Option<String>,
    /// Camera images (and dense flow) are downscaled so that the longer side is at most this
    /// many pixels; 0 keeps the full size.
    pub max_image_side: u32,
    /// JPEG quality (1-100) of logged images; `None` logs raw pixels (large files).
    pub jpeg_quality: Option<u8>,
    /// Log the image, its tracks and the dense flow every this many frames (the first frame
    /// always); 0 logs no images.
    pub images_every: usize,
    /// Re-log the trajectories and keyframes every this many keyframes (showing the graph
    /// optimisations since the last time) and at the end.
    pub trajectory_every: usize,
    /// Scalars are sent as columns every this many frames (and at the end).
    pub scalar_batch: usize,
    /// Log the similarity matrix every this many keyframes with descriptors (and at the end).
    pub similarity_every: usize,
    /// The similarity matrix is subsampled to at most this many rows and columns when logged.
    pub max_similarity_side: usize,
    /// How long [`RerunHandle::finish`] waits for a streaming sink, seconds.
    pub flush_timeout_s: f64,
    /// When a loop is right, for the precision and recall plot (the criteria of `--eval`).
    pub loop_criteria: crate::eval::LoopCriteria,
}

impl Default for RerunOptions {
    fn default() -> Self {
        Self {
            application_id: "flowloop".into(),
            recording_name: None,
            max_image_side: 320,
            jpeg_quality: Some(75),
            images_every: 2,
            trajectory_every: 5,
            scalar_batch: 50,
            similarity_every: 10,
            max_similarity_side: 128,
            flush_timeout_s: 10.0,
            loop_criteria: crate::eval::LoopCriteria::default(),
        }
    }
}

/// Entity paths of a recording (listed with their archetypes in `viz/README.md`).
pub mod paths {
    /// World frame: `ViewCoordinates` RDF, static.
    pub const WORLD: &str = "world";
    /// Current camera: `Transform3D` world_from_cam.
    pub const CAMERA: &str = "world/camera";
    /// Camera image plane: `Pinhole` (RDF) + `EncodedImage` (or `Image`).
    pub const IMAGE: &str = "world/camera/image";
    /// Sparse flow: `LineStrips2D` from each track's reference position to its current one.
    pub const TRACKS: &str = "world/camera/image/tracks";
    /// Dense flow, colour-coded: `EncodedImage` (or `Image`).
    pub const FLOW: &str = "world/camera/image/flow";
    /// Current best trajectory: `LineStrips3D`.
    pub const ESTIMATED: &str = "world/trajectory/estimated";
    /// Ground truth: `LineStrips3D`.
    pub const GROUND_TRUTH: &str = "world/trajectory/ground_truth";
    /// Odometry-only trajectory (at the end): `LineStrips3D`.
    pub const ODOMETRY: &str = "world/trajectory/odometry";
    /// Keyframe positions: `Points3D`.
    pub const KEYFRAMES: &str = "world/keyframes";
    /// Loop closures: `Points3D`, a marker at each loop edge's query keyframe (its current
    /// position), green accepted, red rejected by the robust solver.
    pub const LOOPS: &str = "world/loops";
    /// Loop edges: `LineStrips3D` from the query keyframe's odometry-only position to the
    /// matched keyframe's current position (how far odometry alone had drifted); not in the
    /// default views, a reviewer adds it on demand.
    pub const LOOP_EDGES: &str = "world/loop_edges";
    /// Keyframe descriptor similarity matrix: `Tensor`.
    pub const SIMILARITY: &str = "place/similarity";
    /// Loops and graph optimisations: `TextLog`.
    pub const EVENTS: &str = "events";
    /// Sim(3)-aligned RMS ATE of the frames so far, metres: `Scalars`.
    pub const ATE: &str = "plots/error/ate_sim3_m";
    /// Odometry milliseconds: `Scalars`.
    pub const ODOMETRY_MS: &str = "plots/timing/odometry_ms";
    /// Place recognition milliseconds: `Scalars`.
    pub const PLACE_MS: &str = "plots/timing/place_ms";
    /// Pose-graph milliseconds: `Scalars`.
    pub const GRAPH_MS: &str = "plots/timing/graph_ms";
    /// Total milliseconds per frame: `Scalars`.
    pub const TOTAL_MS: &str = "plots/timing/total_ms";
    /// Keyframes so far: `Scalars`.
    pub const KEYFRAME_COUNT: &str = "plots/count/keyframes";
    /// Accepted loops so far: `Scalars`.
    pub const LOOP_COUNT: &str = "plots/count/loops";
    /// Odometry inliers: `Scalars`.
    pub const INLIERS: &str = "plots/odometry/inliers";
    /// Odometry parallax, pixels: `Scalars`.
    pub const PARALLAX: &str = "plots/odometry/parallax_px";
    /// Retrieval score of each accepted loop: `Scalars`.
    pub const LOOP_SCORE: &str = "plots/place/loop_score";
    /// Precision of the loops accepted so far against the ground truth
    /// ([`crate::eval::RunningLoopEvaluation`] by [`super::RerunOptions::loop_criteria`]), from
    /// the first accepted loop: `Scalars`.
    pub const LOOP_PRECISION: &str = "plots/loops/precision";
    /// Recall of the true revisits so far, from the first revisit: `Scalars`.
    pub const LOOP_RECALL: &str = "plots/loops/recall";
    /// Root of the top-down map (the origin of the map view; nothing is logged here): the
    /// ground plane of the first camera, metres, `x` its right and `y` its backward direction
    /// (so that its forward direction is up on the screen).
    pub const MAP: &str = "map";
    /// Current best trajectory on the map: `LineStrips2D`.
    pub const MAP_ESTIMATED: &str = "map/estimated";
    /// Ground truth on the map: `LineStrips2D`.
    pub const MAP_GROUND_TRUTH: &str = "map/ground_truth";
    /// Odometry-only trajectory on the map: `LineStrips2D`.
    pub const MAP_ODOMETRY: &str = "map/odometry";
    /// Current camera position on the map: `Points2D`.
    pub const MAP_CAMERA: &str = "map/camera";
    /// Loop closures on the map: `Points2D`, the markers of [`LOOPS`].
    pub const MAP_LOOPS: &str = "map/loops";
    /// Loop edges on the map: `LineStrips2D`, the segments of [`LOOP_EDGES`] (on demand).
    pub const MAP_LOOP_EDGES: &str = "map/loop_edges";
    /// The map's legend: `Points2D`, one labelled marker per colour of the map (at the end of
    /// a saved run).
    pub const MAP_LEGEND: &str = "map/legend";

    /// Paths that no default view shows, so that they do not cover the map: a reviewer adds
    /// them to a view on demand.
    pub const ON_DEMAND: [&str; 3] = [KEYFRAMES, LOOP_EDGES, MAP_LOOP_EDGES];

    /// Every path above that is logged (all but [`MAP`]).
    pub const ALL: [&str; 32] = [
        WORLD,
        CAMERA,
        IMAGE,
        TRACKS,
        FLOW,
        ESTIMATED,
        GROUND_TRUTH,
        ODOMETRY,
        KEYFRAMES,
        LOOPS,
        LOOP_EDGES,
        SIMILARITY,
        EVENTS,
        ATE,
        ODOMETRY_MS,
        PLACE_MS,
        GRAPH_MS,
        TOTAL_MS,
        KEYFRAME_COUNT,
        LOOP_COUNT,
        INLIERS,
        PARALLAX,
        LOOP_SCORE,
        LOOP_PRECISION,
        LOOP_RECALL,
        MAP_ESTIMATED,
        MAP_GROUND_TRUTH,
        MAP_ODOMETRY,
        MAP_CAMERA,
        MAP_LOOPS,
        MAP_LOOP_EDGES,
        MAP_LEGEND,
    ];
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Entity paths listed in the table of `viz/README.md` (first column, in backticks).
    fn readme_paths() -> Vec<String> {
        include_str!("../../../../viz/README.md")
            .lines()
            .filter_map(|l| {
                let cell = l.strip_prefix('|')?.split('|').next()?.trim();
                let path = cell.strip_prefix('`')?.strip_suffix('`')?;
                Some(path.to_string())
            })
            .collect()
    }

    #[test]
    fn readme_lists_exactly_the_entity_paths() {
        let mut listed = readme_paths();
        listed.sort();
        let mut known: Vec<String> = paths::ALL.iter().map(|s| s.to_string()).collect();
        known.sort();
        assert_eq!(listed, known);
    }
}
