//! The composition root: frames in; trajectory, keyframes, loop closures and pose graph out.
//!
//! ```text
//! Frame ─► Odometry ─► keyframe policy ─┬─► LoopCloser ─► verified loops ─► GraphBackend
//!                                        └────────── odometry edges ───────────┘
//! ```
//!
//! # Poses and scale
//!
//! Odometry gives `ref_from_cur` against a reference frame; the pipeline chains these into the
//! odometry trajectory `odom_world_from_cam`. Keyframes are nodes of a Sim(3) pose graph: a
//! monocular chain has one scale per keyframe, and loop closures may correct it. Every frame is
//! stored relative to its keyframe (`kf_from_cam`, rigid), so after an optimisation the corrected
//! pose of a frame is `world_from_kf (Sim3) · kf_from_cam`, returned by [`Slam::trajectory`].
//!
//! # Threads
//!
//! A keyframe's loop closing (place recognition, verification and, after accepted loops, the
//! graph optimisation) runs by default on a thread of its own while the odometry goes on with
//! the next frames; its result is applied when the next keyframe arrives, before that keyframe
//! joins the graph, so the run is the same as with the loop closing on the caller's thread
//! ([`LoopClosingThread`], module `closing`). [`Slam::flush`] applies the last one.
//!
//! `Slam` is `Send`, holds no global state and knows nothing of visualisation: [`Observer`]s
//! receive every [`FrameOutput`].

mod closing;
mod config;
mod graph;
mod observer;
mod read_ahead;
mod uncertainty;

pub use crate::pose_graph::EdgeKind;
pub use closing::LoopClosingThread;
pub use config::{ConfigError, KeyframePolicy, LoopClosureKind, OdometryKind, SlamConfig};
pub use graph::Sim3GraphBackend;
pub use observer::{Observer, StageTimings};
pub use read_ahead::ReadAhead;
pub use uncertainty::{
    MAX_LOG_SCALE_VARIANCE, MAX_TANGENT_VARIANCE, MIN_VARIANCE, OdometryEdgeInformation,
    fixed_information, unmodelled_covariance,
};

use crate::geometry::{Mat7, Se3, Sim3, Trajectory};
use crate::input::Frame;
pub use crate::input::FrameIndex;
use crate::odometry::{GeometricOdometry, Odometry, OdometryError, OdometryEstimate};
pub use crate::place_recognition::KeyframeId;
use crate::place_recognition::{
    DescriptorLoopCloser, KeyframeInfo, LoopCloser, LoopCloserParams, LoopClosure, PlaceError,
    RejectedCandidate,
};
use std::time::Instant;

/// Errors of the pipeline.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Odometry failed on a frame.
    #[error(transparent)]
    Odometry(#[from] OdometryError),
    /// Place recognition failed on a keyframe.
    #[error(transparent)]
    Place(#[from] PlaceError),
    /// The pose graph could not be optimised.
    #[error("pose graph: {0}")]
    Graph(#[source] GraphError),
    /// The background loop-closing thread stopped.
    #[error("loop closing: {0}")]
    Closing(String),
    /// Frames must arrive with increasing indices.
    #[error("frame {got} arrived after frame {last}")]
    OutOfOrder {
        /// The previous frame index.
        last: FrameIndex,
        /// The offending index.
        got: FrameIndex,
    },
    /// The configuration cannot be read or asks for something this build cannot do.
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
    /// Writing a result file failed.
    #[error(transparent)]
    Write(#[from] crate::pose_graph::PoseGraphError),
}

/// Result alias of this module.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;

/// An edge of the keyframe graph.
#[derive(Clone, Debug)]
pub struct GraphEdge {
    /// The first node.
    pub from: KeyframeId,
    /// The second node.
    pub to: KeyframeId,
    /// `from_from_to`: node `to` in node `from`'s frame.
    pub measurement: Sim3,
    /// Information in the Sim(3) tangent `[rho; omega; sigma]`.
    pub information: Mat7,
    /// A loop closure or an odometry edge.
    pub kind: EdgeKind,
}

impl GraphEdge {
    /// Whether this edge is a loop closure.
    pub fn is_loop(&self) -> bool {
        self.kind == EdgeKind::Loop
    }
}

/// What an optimisation of the keyframe graph did.
#[derive(Clone, Debug, Default)]
pub struct GraphReport {
    /// Indices (into the edge list) of loop edges the robust solver rejected.
    pub rejected_edges: Vec<usize>,
    /// Solver iterations.
    pub iterations: usize,
    /// Objective before and after.
    pub initial_cost: f64,
    /// Final objective.
    pub final_cost: f64,
}

/// Why a [`GraphBackend`] could not optimise the keyframe graph.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    /// The pose-graph module refused the graph or its solver failed.
    #[error(transparent)]
    PoseGraph(#[from] crate::pose_graph::PoseGraphError),
    /// Another backend's error.
    #[error(transparent)]
    Backend(Box<dyn std::error::Error + Send + Sync>),
    /// A backend that reports a message only ([`GraphBackend::optimize`]).
    #[error("{0}")]
    Message(String),
}

/// A pose-graph optimiser for the keyframe graph (the `pose_graph` module implements it).
pub trait GraphBackend: Send {
    /// Optimises keyframe poses `world_from_kf` in place, given all edges; keyframe 0 is fixed.
    ///
    /// # Errors
    /// A message if the solver fails.
    fn optimize(&mut self, poses: &mut [Sim3], edges: &[GraphEdge]) -> Result<GraphReport, String>;

    /// [`Self::optimize`] with a typed error; the pipeline calls this one. The default wraps the
    /// message of [`Self::optimize`]; backends with a typed error override it (and implement
    /// `optimize` through it).
    ///
    /// # Errors
    /// [`GraphError`] if the solver fails. On error `poses` must be left as they were.
    fn try_optimize(
        &mut self,
        poses: &mut [Sim3],
        edges: &[GraphEdge],
    ) -> Result<GraphReport, GraphError> {
        self.optimize(poses, edges).map_err(GraphError::Message)
    }
}

/// Output of [`Slam::process`] for one frame.
#[derive(Clone, Debug)]
pub struct FrameOutput {
    /// Frame index.
    pub index: FrameIndex,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Current best `world_from_cam` of this frame.
    pub world_from_cam: Se3,
    /// `world_from_cam` of this frame from odometry alone (no loop correction).
    pub odometry_world_from_cam: Se3,
    /// Ground truth, when the frame carried it.
    pub ground_truth: Option<Se3>,
    /// True if the frame became a keyframe.
    pub is_keyframe: bool,
    /// Frame index of the keyframe whose loop closing finished at this frame: this keyframe
    /// when the loop closer runs on the caller's thread ([`LoopClosingThread::Caller`]), the
    /// previous keyframe in the background mode (its result is applied when the next keyframe
    /// arrives); `None` on other frames.
    pub closed_keyframe: Option<FrameIndex>,
    /// Loop closures accepted for [`Self::closed_keyframe`] (their `query`).
    pub loop_closures: Vec<LoopClosure>,
    /// Retrieval candidates of [`Self::closed_keyframe`] that verification rejected, with the
    /// reasons.
    pub rejected_candidates: Vec<RejectedCandidate>,
    /// True if the pose graph was re-optimised at this frame (earlier poses changed).
    pub graph_updated: bool,
    /// The odometry estimate, if any.
    pub odometry: Option<OdometryEstimate>,
    /// Wall time per stage.
    pub timings: StageTimings,
}

#[derive(Clone, Copy, Debug)]
struct FrameRecord {
    index: FrameIndex,
    timestamp: f64,
    keyframe: KeyframeId,
    kf_from_cam: Se3,
    odom_world_from_cam: Se3,
    ground_truth: Option<Se3>,
    /// The odometry measured no translation at this frame and held the pose (no motion, or
    /// the motion estimate failed).
    held: bool,
    /// The odometry lost the tracking at this frame and predicted its motion.
    lost: bool,
}

#[derive(Clone, Copy, Debug)]
struct KeyframeRecord {
    frame_index: FrameIndex,
    timestamp: f64,
    odom_world_from_cam: Se3,
    world_from_kf: Sim3,
}

/// Everything a run produced, returned by [`Slam::finish`].
#[derive(Clone, Debug)]
pub struct SlamResult {
    /// Corrected `world_from_cam` of every frame.
    pub trajectory: Trajectory,
    /// Odometry-only trajectory (before any loop closure).
    pub odometry_trajectory: Trajectory,
    /// Ground truth of the frames that had it, `None` if some frame lacked it.
    pub ground_truth: Option<Trajectory>,
    /// Frame index of each pose of `trajectory` (increasing; not necessarily from 0).
    pub frame_indices: Vec<FrameIndex>,
    /// Frame index of each keyframe, in [`KeyframeId`] order.
    pub keyframes: Vec<FrameIndex>,
    /// Keyframe poses `world_from_kf` after the last optimisation.
    pub keyframe_poses: Vec<Sim3>,
    /// The keyframe graph.
    pub edges: Vec<GraphEdge>,
    /// Accepted loop closures, in the order they were found.
    pub loop_closures: Vec<LoopClosure>,
    /// Retrieval candidates that verification rejected, in the order they were tried.
    pub rejected_candidates: Vec<RejectedCandidate>,
    /// Edges rejected by the last optimisation.
    pub rejected_edges: Vec<usize>,
    /// Frames after the first at which the odometry measured no translation
    /// ([`crate::odometry::ScaleSource::None`]: it held the pose because the camera did not move
    /// or the motion estimate failed).
    pub odometry_held: usize,
    /// Frames at which the odometry lost the tracking and predicted the motion from the last
    /// one, restarting from the frame ([`crate::odometry::ScaleSource::Predicted`]).
    pub odometry_lost: usize,
    /// The odometry backend's time per stage over the run, milliseconds
    /// ([`Odometry::stage_ms`]).
    pub odometry_stage_ms: Vec<(&'static str, f64)>,
    /// Wall time of the loop closer on each keyframe it processed (description, features,
    /// retrieval and verification), milliseconds, in keyframe order.
    pub place_ms: Vec<f64>,
    /// Wall time of each pose-graph optimisation, milliseconds, in order.
    pub graph_ms: Vec<f64>,
    /// Wall time of [`Slam::process`] for each frame of the trajectory, milliseconds: the
    /// caller's latency, which the loop closing adds to only on the caller's thread
    /// ([`LoopClosingThread`]) or when the background job is not done by the next keyframe.
    pub frame_ms: Vec<f64>,
}

impl SlamResult {
    /// A sentence in the user's terms when the odometry measured no motion on most frames
    /// ("odometry lost on 99 of 100 frames ..."), the usual reason a run's trajectory is
    /// unusable; `None` when it measured motion on at least half of the frames.
    pub fn odometry_warning(&self) -> Option<String> {
        let n = self.trajectory.len();
        let measured = n.saturating_sub(1);
        let unmeasured = self.odometry_held + self.odometry_lost;
        (measured > 0 && 2 * unmeasured > measured).then(|| {
            let what = match (self.odometry_held, self.odometry_lost) {
                (h, 0) => format!("no motion measured, pose held on {h}"),
                (0, l) => format!("tracking lost, motion predicted on {l}"),
                (h, l) => format!("pose held on {h}, tracking lost and motion predicted on {l}"),
            };
            format!(
                "odometry lost ({what}) on {unmeasured} of {measured} frames: the trajectory {}",
                if unmeasured == measured {
                    "stays at the first pose"
                } else if self.odometry_lost == 0 {
                    "is mostly held in place"
                } else {
                    "is mostly dead reckoning"
                }
            )
        })
    }

    /// How many retrieval candidates verification rejected, per stage ("verification rejected
    /// 37 candidates: matches 20, essential 10, points 7"); `None` when it rejected none.
    pub fn rejection_summary(&self) -> Option<String> {
        let all = &self.rejected_candidates;
        if all.is_empty() {
            return None;
        }
        let stages = ["matches", "essential", "points", "rotation"].map(|stage| {
            let n = all.iter().filter(|c| c.reason.stage() == stage).count();
            (stage, n)
        });
        let parts: Vec<String> = stages
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(stage, n)| format!("{stage} {n}"))
            .collect();
        let n = all.len();
        Some(format!(
            "verification rejected {n} candidate{}: {}",
            if n == 1 { "" } else { "s" },
            parts.join(", ")
        ))
    }
}

/// Builds a [`Slam`] from a configuration and optional stage backends.
///
/// ```
/// use flowloop::pipeline::SlamBuilder;
///
/// // A TOML configuration (the keys of `SlamConfig`): the raw-thumbnail loop closer and a fixed
/// // RANSAC seed for the classical odometry.
/// let slam = SlamBuilder::from_toml("loop_closure = \"raw\"\n[geometric]\nseed = 3\n")?.build()?;
/// assert_eq!(slam.odometry_name(), "geometric");
/// assert!(slam.has_loop_closer());
/// // An unknown key is an error, not a silently ignored setting.
/// assert!(SlamBuilder::from_toml("loop_closing = \"raw\"").is_err());
/// # Ok::<(), flowloop::pipeline::PipelineError>(())
/// ```
pub struct SlamBuilder {
    config: SlamConfig,
    odometry: Option<Box<dyn Odometry>>,
    loop_closer: Option<Box<dyn LoopCloser>>,
    graph: Option<Box<dyn GraphBackend>>,
    observers: Vec<Box<dyn Observer>>,
}

impl SlamBuilder {
    /// A builder with `config`.
    pub fn new(config: SlamConfig) -> Self {
        Self {
            config,
            odometry: None,
            loop_closer: None,
            graph: None,
            observers: Vec::new(),
        }
    }

    /// A builder from a TOML configuration file's text.
    ///
    /// # Errors
    /// [`PipelineError::Config`] with the TOML parser's message (an unknown key is an error).
    pub fn from_toml(text: &str) -> Result<Self> {
        Ok(Self::new(SlamConfig::from_toml_str(text, "<string>")?))
    }

    /// A builder from a TOML configuration file.
    ///
    /// # Errors
    /// [`PipelineError::Config`] naming the file, and the key, line and column of the problem.
    pub fn from_toml_file(path: &std::path::Path) -> Result<Self> {
        Ok(Self::new(SlamConfig::from_toml_file(path)?))
    }

    /// Uses this odometry backend instead of the one the configuration names.
    pub fn odometry(mut self, odometry: Box<dyn Odometry>) -> Self {
        self.odometry = Some(odometry);
        self
    }

    /// Enables loop closure with this backend.
    pub fn loop_closer(mut self, loop_closer: Box<dyn LoopCloser>) -> Self {
        self.loop_closer = Some(loop_closer);
        self
    }

    /// Uses this pose-graph optimiser after each accepted loop.
    pub fn graph_backend(mut self, graph: Box<dyn GraphBackend>) -> Self {
        self.graph = Some(graph);
        self
    }

    /// Adds an observer (visualisation, logging).
    pub fn observer(mut self, observer: Box<dyn Observer>) -> Self {
        self.observers.push(observer);
        self
    }

    /// Builds the pipeline.
    ///
    /// # Errors
    /// [`PipelineError::Config`] if the configuration names a backend this build lacks (the
    /// learned odometry without the `learned` feature); [`PipelineError::Odometry`] if the
    /// learned network's weights cannot be loaded.
    pub fn build(self) -> Result<Slam> {
        let odometry = match self.odometry {
            Some(o) => o,
            None => match self.config.odometry {
                OdometryKind::Geometric => {
                    let mut g = self.config.geometric.clone();
                    g.ground_truth_scale |= self.config.ground_truth_scale;
                    Box::new(GeometricOdometry::new(g)) as Box<dyn Odometry>
                }
                #[cfg(feature = "learned")]
                OdometryKind::Learned => {
                    let mut c = self.config.learned.clone();
                    c.ground_truth_scale |= self.config.ground_truth_scale;
                    crate::odometry::learned_odometry(c, self.config.geometric.clone())?
                }
                #[cfg(not(feature = "learned"))]
                OdometryKind::Learned => {
                    return Err(ConfigError::MissingFeature {
                        what: "the learned odometry",
                        feature: "learned",
                    }
                    .into());
                }
            },
        };
        let loop_closer = match self.loop_closer {
            Some(l) => Some(l),
            None => loop_closer_of(self.config.loop_closure, &self.config.loop_closer)?,
        };
        // Loops need a graph to act on: the Sim(3) keyframe graph unless one is supplied.
        let graph = self
            .graph
            .unwrap_or_else(|| Box::new(Sim3GraphBackend::default()));
        let closing =
            closing::Stage::new(loop_closer.map(|closer| closing::Closer { closer, graph }));
        Ok(Slam {
            config: self.config,
            odometry,
            closing,
            checkpoint: Checkpoint::default(),
            observers: self.observers,
            frames: Vec::new(),
            keyframes: Vec::new(),
            edges: Vec::new(),
            loops: Vec::new(),
            rejected_candidates: Vec::new(),
            place_ms: Vec::new(),
            graph_ms: Vec::new(),
            frame_ms: Vec::new(),
            rejected: Vec::new(),
            parallax_since_keyframe: 0.0,
            reference: None,
            chain: uncertainty::Chain::default(),
        })
    }
}

/// The streaming SLAM front end. Feed frames with [`Slam::process`], end with [`Slam::finish`].
pub struct Slam {
    config: SlamConfig,
    odometry: Box<dyn Odometry>,
    /// The loop closer and the graph optimiser, idle or closing a keyframe in the background.
    closing: closing::Stage,
    /// What [`Slam::process`] restores when a frame fails.
    checkpoint: Checkpoint,
    observers: Vec<Box<dyn Observer>>,
    frames: Vec<FrameRecord>,
    keyframes: Vec<KeyframeRecord>,
    edges: Vec<GraphEdge>,
    loops: Vec<LoopClosure>,
    rejected_candidates: Vec<RejectedCandidate>,
    /// [`SlamResult::place_ms`] so far.
    place_ms: Vec<f64>,
    /// [`SlamResult::graph_ms`] so far.
    graph_ms: Vec<f64>,
    /// [`SlamResult::frame_ms`] so far.
    frame_ms: Vec<f64>,
    rejected: Vec<usize>,
    /// Parallax accumulated since the last keyframe, pixels.
    parallax_since_keyframe: f64,
    /// The odometry's current reference frame and its odometry pose.
    reference: Option<(FrameIndex, Se3)>,
    /// The covariance from the last keyframe to the odometry's reference (module
    /// `uncertainty`).
    chain: uncertainty::Chain,
}

/// The lengths of the pipeline's lists (and the parallax) before a frame, restored if it fails.
#[derive(Clone, Copy, Debug, Default)]
struct Checkpoint {
    keyframes: usize,
    edges: usize,
    loops: usize,
    rejected_candidates: usize,
    parallax_since_keyframe: f64,
    chain: uncertainty::Chain,
}

/// The loop-closing results a frame's output carries.
#[derive(Default)]
struct Applied {
    keyframe: Option<FrameIndex>,
    loops: Vec<LoopClosure>,
    rejected: Vec<RejectedCandidate>,
    graph_updated: bool,
    place_ms: f64,
    graph_ms: f64,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Sim(3) pose applied to a rigid pose: `S · T`, returned as a rigid pose (scale folded into the
/// translation).
fn sim3_times_se3(s: &Sim3, t: &Se3) -> Se3 {
    Se3::new(s.rotation * t.rotation, s.transform_point(&t.translation))
}

impl Slam {
    /// The configuration in use.
    pub fn config(&self) -> &SlamConfig {
        &self.config
    }

    /// Name of the odometry backend.
    pub fn odometry_name(&self) -> &'static str {
        self.odometry.name()
    }

    /// Announces that `frame` will be processed after the frames processed or announced so
    /// far, so that the odometry starts on it in the background ([`Odometry::prefetch`]: the
    /// flow-guided backend's network runs on the next frames while the current one is
    /// tracked). A caller that has frames ahead, e.g. a file source, announces up to
    /// [`Slam::lookahead`] of them before each [`Slam::process`] ([`ReadAhead`] does that for
    /// an iterator of frames); the results are the same with or without announcements.
    pub fn prefetch(&mut self, frame: &Frame) {
        self.odometry.prefetch(frame);
    }

    /// How many frames ahead of the next [`Slam::process`] are worth announcing with
    /// [`Slam::prefetch`] (0 for a backend that does nothing with them).
    pub fn lookahead(&self) -> usize {
        self.odometry.lookahead()
    }

    /// Number of keyframes so far.
    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    /// Accepted loop closures so far.
    pub fn loop_closures(&self) -> &[LoopClosure] {
        &self.loops
    }

    /// True if the pipeline has a loop closer.
    pub fn has_loop_closer(&self) -> bool {
        self.closing.is_on()
    }

    /// The loop closer's place descriptor of keyframe `id` (0-based keyframe number), if there is
    /// a loop closer and it exposes descriptors ([`LoopCloser::descriptor`]). `None` while the
    /// loop closer works in the background ([`LoopClosingThread::Background`]): the newest
    /// keyframe's descriptor is there once its result is applied.
    pub fn keyframe_descriptor(&self, id: KeyframeId) -> Option<&[f32]> {
        self.closing.idle()?.closer.descriptor(id)
    }

    /// Edges (indices into the keyframe graph's edge list) the last optimisation rejected.
    pub fn rejected_edges(&self) -> &[usize] {
        &self.rejected
    }

    /// The keyframe graph's edges so far.
    pub fn edges(&self) -> &[GraphEdge] {
        &self.edges
    }

    fn world_from_cam(&self, f: &FrameRecord) -> Se3 {
        sim3_times_se3(
            &self.keyframes[f.keyframe.get()].world_from_kf,
            &f.kf_from_cam,
        )
    }

    /// Current best trajectory of all frames so far.
    pub fn trajectory(&self) -> Trajectory {
        let mut t = Trajectory::new();
        for f in &self.frames {
            t.push(f.timestamp, self.world_from_cam(f));
        }
        t
    }

    /// The keyframe policy: enough accumulated parallax, enough rotation, or enough time since
    /// the last keyframe.
    fn is_keyframe(&self, odom_pose: &Se3, parallax_since: f64, timestamp: f64) -> bool {
        let Some(last) = self.keyframes.last() else {
            return true;
        };
        let p = &self.config.keyframes;
        let rotation = (last.odom_world_from_cam.inverse() * *odom_pose)
            .angle()
            .to_degrees();
        rotation >= p.max_rotation_deg
            || parallax_since >= p.min_parallax_px
            || timestamp - last.timestamp >= p.max_interval_s
    }

    /// `odom_world_from_cam` of the estimate's reference frame chained with its motion.
    fn odom_pose_for(&self, est: &OdometryEstimate) -> Se3 {
        let reference = match self.reference {
            Some((i, pose)) if i == est.reference => pose,
            _ => self
                .frames
                .iter()
                .rev()
                .find(|f| f.index == est.reference)
                .map_or(Se3::identity(), |f| f.odom_world_from_cam),
        };
        reference * est.ref_from_cur
    }

    /// Processes one frame.
    ///
    /// ```
    /// use flowloop::input::KittiSequence;
    /// use flowloop::pipeline::{SlamBuilder, SlamConfig};
    /// # let data = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
    /// #     || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    /// #     std::path::PathBuf::from,
    /// # );
    ///
    /// let mut slam = SlamBuilder::new(SlamConfig::default()).build()?;
    /// for frame in KittiSequence::open(&data.join("kitti/00-first100"), 0)?.take(3) {
    ///     let out = slam.process(&frame?)?;
    ///     println!("frame {}: world_from_cam t = {:?}", out.index, out.world_from_cam.translation);
    /// }
    /// assert_eq!(slam.trajectory().len(), 3);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// A frame is applied completely or not at all: on error the trajectory, keyframes, graph
    /// edges, loop closures and keyframe-policy state are those before the call, no observer was
    /// called, and the caller may go on with the next frame. Only the stage backends' own state
    /// cannot be rolled back: the odometry has seen the frame (so its pose stays available as the
    /// odometry's reference for the next frames), and a loop closer that succeeded before the
    /// graph optimisation failed keeps the keyframe in its database (its loops to that frame
    /// are then skipped, as it is not a keyframe of the graph).
    ///
    /// # Errors
    /// [`PipelineError`] if a stage fails or frames arrive out of order.
    pub fn process(&mut self, frame: &Frame) -> Result<FrameOutput> {
        self.checkpoint = self.checkpoint_now();
        let result = self.process_inner(frame);
        if result.is_err() {
            let c = self.checkpoint;
            self.keyframes.truncate(c.keyframes);
            self.edges.truncate(c.edges);
            self.loops.truncate(c.loops);
            self.rejected_candidates.truncate(c.rejected_candidates);
            self.parallax_since_keyframe = c.parallax_since_keyframe;
            self.chain = c.chain;
            // `self.reference` is deliberately kept: it mirrors the odometry backend, which has
            // already moved on to this frame.
        }
        result
    }

    fn checkpoint_now(&self) -> Checkpoint {
        Checkpoint {
            keyframes: self.keyframes.len(),
            edges: self.edges.len(),
            loops: self.loops.len(),
            rejected_candidates: self.rejected_candidates.len(),
            parallax_since_keyframe: self.parallax_since_keyframe,
            chain: self.chain,
        }
    }

    /// Waits for the loop closing running in the background ([`LoopClosingThread::Background`])
    /// and applies its result: its loops, the optimised keyframe poses, the observers'
    /// [`Observer::on_loop_closing`]. [`Slam::finish`] calls it; call it first to see its error,
    /// or to have the last keyframe's loops applied before reading the state.
    ///
    /// # Errors
    /// [`PipelineError`] if the last keyframe's place recognition or the graph optimisation
    /// failed, or the loop-closing thread panicked (the pipeline then has no loop closer).
    pub fn flush(&mut self) -> Result<()> {
        let mut applied = Applied::default();
        if let Some(closed) = self.closing.join()? {
            self.apply(closed, &mut applied);
        }
        Ok(())
    }

    /// Calls `f` on every observer with the pipeline's current state.
    fn notify(&mut self, mut f: impl FnMut(&mut dyn Observer, &Slam)) {
        let mut observers = std::mem::take(&mut self.observers);
        for o in &mut observers {
            f(o.as_mut(), self);
        }
        self.observers = observers;
    }

    /// Adds the result of a keyframe's loop closing to the graph (in keyframe order).
    fn apply(&mut self, closed: closing::Closed, applied: &mut Applied) {
        let closing::Closed {
            keyframe,
            loops,
            loop_edges,
            rejected,
            place_ms,
            optimized,
        } = closed;
        self.place_ms.push(place_ms);
        applied.place_ms += place_ms;
        self.rejected_candidates.extend(rejected.iter().cloned());
        self.edges.extend(loop_edges);
        self.loops.extend(loops.iter().cloned());
        if let Some((poses, rejected_edges, ms)) = optimized {
            // The snapshot has every keyframe: none is added while a job runs.
            for (k, p) in self.keyframes.iter_mut().zip(poses) {
                k.world_from_kf = p;
            }
            self.rejected = rejected_edges;
            self.graph_ms.push(ms);
            applied.graph_ms += ms;
            applied.graph_updated = true;
            self.notify(|o, slam| o.on_graph_optimized(slam));
        }
        self.notify(|o, slam| o.on_loop_closing(keyframe, &loops, &rejected, slam));
        // Applied results belong to an earlier frame or were checked: a later failure of this
        // frame keeps them.
        self.checkpoint = Checkpoint {
            parallax_since_keyframe: self.checkpoint.parallax_since_keyframe,
            chain: self.checkpoint.chain,
            ..self.checkpoint_now()
        };
        applied.keyframe = Some(keyframe);
        applied.loops.extend(loops);
        applied.rejected.extend(rejected);
    }

    fn process_inner(&mut self, frame: &Frame) -> Result<FrameOutput> {
        if let Some(last) = self.frames.last()
            && frame.index <= last.index
        {
            return Err(PipelineError::OutOfOrder {
                last: last.index,
                got: frame.index,
            });
        }
        let mut timings = StageTimings::default();
        let t0 = Instant::now();
        let est = self.odometry.track(frame)?;
        timings.odometry_ms = ms_since(t0);

        let odom_pose = match &est {
            // The first frame anchors the trajectory (at its ground truth when known, so that
            // odometry and ground truth share a frame).
            None => frame.world_from_cam.unwrap_or_default(),
            Some(e) => self.odom_pose_for(e),
        };
        let mut parallax_since = self.parallax_since_keyframe;
        if let Some(e) = &est
            && e.new_reference
        {
            parallax_since += e.parallax_px;
        }
        // The covariance from the last keyframe to this frame (only the propagated edges read
        // it).
        let chain = match (&est, self.config.odometry_edges) {
            (Some(e), OdometryEdgeInformation::Propagated) => self.chain.through(e),
            _ => uncertainty::Chain::default(),
        };
        if est.as_ref().is_none_or(|e| e.new_reference) {
            self.reference = Some((frame.index, odom_pose));
            self.chain = chain;
        }
        let make_keyframe = self.is_keyframe(&odom_pose, parallax_since, frame.timestamp);
        self.parallax_since_keyframe = if make_keyframe { 0.0 } else { parallax_since };

        let mut applied = Applied::default();
        if make_keyframe {
            // The previous keyframe's loop closing is applied before this keyframe joins the
            // graph, so that the graph goes through the same states in both modes.
            if let Some(closed) = self.closing.join()? {
                self.apply(closed, &mut applied);
            }
            self.add_keyframe(frame, odom_pose, &chain);
            // The next edge starts here (module `uncertainty`: when this frame is not the
            // odometry's reference, its share of the reference's error is not carried on).
            self.chain = uncertainty::Chain::default();
            if self.closing.is_on() {
                let kf_id = KeyframeId(self.keyframes.len() - 1);
                let world_from_kf = self.keyframes[kf_id.get()].world_from_kf;
                let job = closing::Job {
                    info: KeyframeInfo {
                        id: kf_id,
                        frame_index: frame.index,
                        timestamp: frame.timestamp,
                        world_from_cam: sim3_times_se3(&world_from_kf, &Se3::identity()),
                        local_scale: world_from_kf.scale,
                    },
                    frame: frame.clone(),
                    keyframe_frames: self.keyframes.iter().map(|k| k.frame_index).collect(),
                    poses: self.keyframes.iter().map(|k| k.world_from_kf).collect(),
                    edges: self.edges.clone(),
                };
                if let Some(closed) = self.closing.start(job, self.config.loop_closing_thread)? {
                    self.apply(closed, &mut applied);
                }
            }
        }
        timings.place_ms = applied.place_ms;
        timings.graph_ms = applied.graph_ms;
        let kf = KeyframeId(self.keyframes.len() - 1);
        let kf_odom = self.keyframes[kf.get()].odom_world_from_cam;
        self.frames.push(FrameRecord {
            index: frame.index,
            timestamp: frame.timestamp,
            keyframe: kf,
            kf_from_cam: kf_odom.inverse() * odom_pose,
            odom_world_from_cam: odom_pose,
            ground_truth: frame.world_from_cam,
            held: est
                .as_ref()
                .is_some_and(|e| e.scale == crate::odometry::ScaleSource::None),
            lost: est
                .as_ref()
                .is_some_and(|e| e.scale == crate::odometry::ScaleSource::Predicted),
        });
        timings.total_ms = ms_since(t0);
        self.frame_ms.push(timings.total_ms);
        let out = FrameOutput {
            index: frame.index,
            timestamp: frame.timestamp,
            world_from_cam: self
                .frames
                .last()
                .map_or(odom_pose, |f| self.world_from_cam(f)),
            odometry_world_from_cam: odom_pose,
            ground_truth: frame.world_from_cam,
            is_keyframe: make_keyframe,
            closed_keyframe: applied.keyframe,
            loop_closures: applied.loops,
            rejected_candidates: applied.rejected,
            graph_updated: applied.graph_updated,
            odometry: est,
            timings,
        };
        self.notify(|o, slam| o.on_frame(frame, &out, slam));
        Ok(out)
    }

    fn add_keyframe(&mut self, frame: &Frame, odom_pose: Se3, chain: &uncertainty::Chain) {
        let world_from_kf = match self.keyframes.last() {
            // Propagate the previous keyframe's correction to the new one.
            Some(prev) => {
                let rel = prev.odom_world_from_cam.inverse() * odom_pose;
                let id = self.keyframes.len();
                self.edges.push(GraphEdge {
                    from: KeyframeId(id - 1),
                    to: KeyframeId(id),
                    measurement: Sim3::from(rel),
                    information: match self.config.odometry_edges {
                        OdometryEdgeInformation::Propagated => {
                            chain.information(&uncertainty::unmodelled_covariance())
                        }
                        OdometryEdgeInformation::Fixed => fixed_information(),
                    },
                    kind: EdgeKind::Odometry,
                });
                prev.world_from_kf * Sim3::from(rel)
            }
            None => Sim3::from(odom_pose),
        };
        self.keyframes.push(KeyframeRecord {
            frame_index: frame.index,
            timestamp: frame.timestamp,
            odom_world_from_cam: odom_pose,
            world_from_kf,
        });
    }

    /// Keyframe poses `world_from_kf` (frame index, pose) as currently estimated.
    pub fn keyframe_poses(&self) -> Vec<(FrameIndex, Sim3)> {
        self.keyframes
            .iter()
            .map(|k| (k.frame_index, k.world_from_kf))
            .collect()
    }

    /// Ends the run and returns everything it produced, after the loop closing of the last
    /// keyframe ([`Slam::flush`]; its error, if any, leaves that keyframe without loops).
    pub fn finish(mut self) -> SlamResult {
        // The error is the caller's to see through `flush`; the result stands without it.
        let _ = self.flush();
        let trajectory = self.trajectory();
        let mut odometry_trajectory = Trajectory::new();
        let mut gt = Trajectory::new();
        let mut all_gt = true;
        for f in &self.frames {
            odometry_trajectory.push(f.timestamp, f.odom_world_from_cam);
            match f.ground_truth {
                Some(g) => gt.push(f.timestamp, g),
                None => all_gt = false,
            }
        }
        let result = SlamResult {
            trajectory,
            odometry_trajectory,
            ground_truth: (all_gt && !gt.is_empty()).then_some(gt),
            frame_indices: self.frames.iter().map(|f| f.index).collect(),
            keyframes: self.keyframes.iter().map(|k| k.frame_index).collect(),
            keyframe_poses: self.keyframes.iter().map(|k| k.world_from_kf).collect(),
            edges: std::mem::take(&mut self.edges),
            loop_closures: std::mem::take(&mut self.loops),
            rejected_candidates: std::mem::take(&mut self.rejected_candidates),
            rejected_edges: std::mem::take(&mut self.rejected),
            odometry_held: self.frames.iter().filter(|f| f.held).count(),
            odometry_lost: self.frames.iter().filter(|f| f.lost).count(),
            odometry_stage_ms: self.odometry.stage_ms(),
            place_ms: std::mem::take(&mut self.place_ms),
            graph_ms: std::mem::take(&mut self.graph_ms),
            frame_ms: std::mem::take(&mut self.frame_ms),
        };
        for o in &mut self.observers {
            o.on_finish(&result);
        }
        result
    }
}

/// Writes the keyframe graph of a run as a g2o file (`VERTEX_SE3:QUAT` / `EDGE_SE3:QUAT`).
///
/// g2o has no Sim(3) vertex in its text format that other tools read, so this is the SE(3)
/// projection: each node is `world_from_kf` after the last optimisation with its scale dropped
/// (rotation and translation kept), each edge the rotation and translation of its Sim(3)
/// measurement with the `[rho; omega]` block of its information, in the order the edges were
/// added.
///
/// # Errors
/// [`PipelineError::Write`] if the file cannot be written or an edge names a missing node.
pub fn write_graph_g2o(path: &std::path::Path, result: &SlamResult) -> Result<()> {
    use crate::pose_graph::{Edge, G2oGraph, NodeId, PoseGraph, write_g2o};
    let se3 = |s: &Sim3| Se3::new(s.rotation, s.translation);
    let mut graph = PoseGraph::<Se3, 6>::new();
    for (i, p) in result.keyframe_poses.iter().enumerate() {
        graph.add_node(NodeId(i as u64), se3(p))?;
    }
    for e in &result.edges {
        graph.add_edge(Edge {
            from: NodeId(e.from.get() as u64),
            to: NodeId(e.to.get() as u64),
            measurement: se3(&e.measurement),
            information: e.information.fixed_view::<6, 6>(0, 0).into_owned(),
            kind: e.kind,
        })?;
    }
    write_g2o(path, &G2oGraph::Se3(graph))?;
    Ok(())
}

/// The loop closer of `kind` with `params`; `None` for [`LoopClosureKind::None`].
fn loop_closer_of(
    kind: LoopClosureKind,
    params: &LoopCloserParams,
) -> Result<Option<Box<dyn LoopCloser>>> {
    let params = params.clone();
    Ok(Some(match kind {
        LoopClosureKind::None => return Ok(None),
        LoopClosureKind::Raw => Box::new(DescriptorLoopCloser::raw(params)),
        #[cfg(feature = "learned")]
        LoopClosureKind::Student => Box::new(DescriptorLoopCloser::student(None, params)?),
        #[cfg(feature = "learned")]
        LoopClosureKind::StudentRaw => {
            Box::new(DescriptorLoopCloser::student_with_raw(None, params)?)
        }
        #[cfg(feature = "learned")]
        LoopClosureKind::Triple => Box::new(DescriptorLoopCloser::new(
            Box::new(crate::place_recognition::learned::TripleHeadDescriber::shipped()?),
            params,
        )),
        #[cfg(not(feature = "learned"))]
        LoopClosureKind::Student | LoopClosureKind::StudentRaw | LoopClosureKind::Triple => {
            return Err(ConfigError::MissingFeature {
                what: "a learned place descriptor",
                feature: "learned",
            }
            .into());
        }
    }))
}

/// The ground-truth evaluation of a run ([`evaluate_run`]).
#[derive(Clone, Debug)]
pub struct RunEvaluation {
    /// The alignment used: Sim(3), or none when Sim(3) was not possible.
    pub alignment: crate::eval::Alignment,
    /// Why the Sim(3) alignment was not possible (then the errors are unaligned), e.g. the
    /// estimated positions are constant because the odometry held the pose on every frame.
    pub sim3_failure: Option<String>,
    /// APE of the odometry-only trajectory.
    pub odometry: crate::eval::Evaluation,
    /// APE of the loop-corrected trajectory.
    pub corrected: crate::eval::Evaluation,
    /// Precision of the accepted loops and recall over the true revisits, by
    /// [`crate::eval::LoopCriteria::default`].
    pub loops: crate::eval::LoopEvaluation,
}

/// APE of the odometry-only and the corrected trajectories of a run against the ground truth the
/// frames carried, Sim(3)-aligned (monocular scale); when the estimate is degenerate for
/// Umeyama (constant or collinear positions) the unaligned errors instead, with the reason; and
/// the loop closures against the true revisits ([`crate::eval::evaluate_loops`]).
/// `None` without ground truth (or with fewer than 3 frames).
///
/// # Errors
/// [`crate::eval::EvalError`] for failures other than a degenerate alignment.
pub fn evaluate_run(r: &SlamResult) -> Result<Option<RunEvaluation>, crate::eval::EvalError> {
    use crate::eval::{
        Alignment, EvalConfig, EvalError, LoopCriteria, evaluate_loops, evaluate_trajectories,
    };
    let Some(gt) = &r.ground_truth else {
        return Ok(None);
    };
    if gt.len() < 3 {
        return Ok(None);
    }
    let with = |alignment| -> Result<_, EvalError> {
        let cfg = EvalConfig {
            alignment,
            ..EvalConfig::default()
        };
        Ok((
            evaluate_trajectories(gt, &r.odometry_trajectory, &cfg)?,
            evaluate_trajectories(gt, &r.trajectory, &cfg)?,
        ))
    };
    let (alignment, sim3_failure, (odometry, corrected)) = match with(Alignment::Sim3) {
        Ok(e) => (Alignment::Sim3, None, e),
        Err(EvalError::Degenerate(why)) => (Alignment::None, Some(why), with(Alignment::None)?),
        Err(e) => return Err(e),
    };
    // Frame indices to positions in the trajectory (and its ground truth).
    let position = |frame: FrameIndex| {
        r.frame_indices.binary_search(&frame).map_err(|_| {
            EvalError::Mismatch(format!("frame {frame} is not in the run's trajectory"))
        })
    };
    let keyframes = r
        .keyframes
        .iter()
        .map(|&k| position(k))
        .collect::<Result<Vec<_>, _>>()?;
    let loops = r
        .loop_closures
        .iter()
        .map(|l| Ok((position(l.query)?, position(l.matched)?)))
        .collect::<Result<Vec<_>, EvalError>>()?;
    let rejected = r
        .rejected_candidates
        .iter()
        .map(|c| Ok((position(c.query)?, position(c.matched)?)))
        .collect::<Result<Vec<_>, EvalError>>()?;
    let loops = evaluate_loops(
        gt.poses(),
        &keyframes,
        &loops,
        &rejected,
        &LoopCriteria::default(),
    )?;
    Ok(Some(RunEvaluation {
        alignment,
        sim3_failure,
        odometry,
        corrected,
        loops,
    }))
}
