//! The classical baseline: FAST corners, pyramidal Lucas-Kanade tracking, 5-point essential
//! matrix with RANSAC, and scale from triangulation against the previous step.
//!
//! # Algorithm
//!
//! The backend keeps a *reference frame* and a set of tracks (corners with ids) found in it.
//! For every new frame:
//! 1. the tracks are followed from the reference into the frame with pyramidal LK,
//!    seeded with their last position (moved by the previous -> current flow of a
//!    [`FlowPrior`] when the backend has one, e.g. the learned network's: displacements
//!    beyond the pyramid's reach then start next to their answer), and kept only if
//!    tracking back lands within
//!    [`GeometricConfig::max_forward_backward_px`] of the start. The backward call starts at
//!    that start, so without a prior it runs on the finest levels only
//!    ([`GeometricConfig::lk_backward_levels`]). Each frame's pyramid is built
//!    once (on a thread of its own for a frame announced by [`Odometry::prefetch`], while the
//!    frame before it is tracked), and a track that leaves the image is dropped (module
//!    `odometry::lk`: an own LK kernel, kornia's numbers);
//! 2. with a [`FlowPrior`], the backend also keeps *flow tracks*: a grid of points (one per
//!    16 pixels) seeded at each new reference and moved by the prior's flow alone,
//!    so they reach textureless surfaces and motions where LK gives up. They are the second
//!    tier: used (beside the LK tracks) only for a frame on which fewer than
//!    [`GeometricConfig::min_inliers`] LK tracks survive or their 5-point fit fails. If
//!    fewer than [`GeometricConfig::min_inliers`] tracks survive, the tracking is lost
//!    (a motion too large for the pyramid, a blank or new view): the frame gets the last
//!    step's motion ([`ScaleSource::Predicted`], constant velocity) and becomes a fresh
//!    reference with new corners, and the scale chain goes on from the last step's length;
//!    if the median displacement is below [`GeometricConfig::min_parallax_px`] the camera has
//!    not moved enough: the reference is kept and the frame gets the reference's pose; if the
//!    tracks' median displacement since the *previous frame* is below
//!    [`GeometricConfig::standstill_px`], the camera stands still (a car waiting at a light):
//!    the frame keeps the previous frame's pose and the speed is zero, so no motion is
//!    predicted while it stands;
//! 3. otherwise `cur_from_ref` is estimated with the 5-point solver in RANSAC
//!    ([`relative_pose_5pt`]) and the inliers are triangulated with a unit baseline;
//! 4. the step's length `s` is the median ratio `|X_prev| / |X_unit|` over tracks triangulated
//!    both in the previous step (`X_prev`, expressed in the reference frame at the chain's scale)
//!    and in this one (`X_unit`). With too few such tracks the last measured speed is carried
//!    over (a predicted step does not update the speed, so predictions do not compound);
//!    with ground truth and [`GeometricConfig::ground_truth_scale`] the true length is used;
//!    then a sliding-window bundle adjustment ([`GeometricConfig::window_keyframes`]) refines
//!    the step against the landmarks of the last references, with the two oldest held, so the
//!    map carries the scale (module `odometry::window`). For a camera on a ground vehicle
//!    ([`GeometricConfig::camera_height`]) every new reference instead measures its step's
//!    length in metres from the road's image motion (module `odometry::ground`) and moves
//!    the chain's scale towards it, so the scale does not drift (the window is then off by
//!    default: measured, it no longer pays);
//! 5. the frame becomes the new reference once its median displacement from the reference
//!    reaches [`GeometricConfig::reference_parallax`] (a fraction of the image width), when
//!    the reference has no 3-D points yet, or when half of the reference's tracks are lost; a
//!    frame short of that keeps its measured pose relative to the reference, and the
//!    reference and its tracks stay. So the scale chain of step 4 links references a longer
//!    baseline apart, whose triangulated depths are more precise. At a new reference outliers
//!    are dropped and new corners are detected in cells of a grid that hold no track (kornia's
//!    cell FAST cascade, at one row scan per threshold: module `odometry::fast_cells`), up to
//!    [`GeometricConfig::max_features`].
//!
//! [`Odometry::stage_ms`] reports the time of each stage (images and pyramid, LK forward and
//! backward, 5-point, scale, detection). At a new reference the road's measurement (scale)
//! and the detection of new corners run side by side on the two cores; each stage counts its
//! own job's time.

use super::ground::{RoadAligner, RoadMiss, RoadParams};
use super::lk::{LkError, LkParams, LkPyramid, track as lk_track};
use super::prepare::{Prepared, Preparer, prepare};
use super::two_view::{TwoViewParams, relative_pose_5pt};
use super::window::{Window, normalized};
use super::{Correspondence, Odometry, OdometryError, OdometryEstimate, ScaleSource};
use crate::formats::FlowField;
use crate::geometry::{Mat6, PinholeIntrinsics, Se3, Vec3};
use crate::input::{Frame, FrameIndex};
use kornia_image::Image;
use kornia_imgproc::features::CellDetectConfig;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Parameters of [`GeometricOdometry`].
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometricConfig {
    /// Most tracks kept.
    pub max_features: usize,
    /// Side of the detection grid cells, pixels. 16 gives 4x the corners of 32, which a 640x194
    /// KITTI video frame (280 tracks at most with 32) needs for enough 3-D points per step.
    pub cell_size: usize,
    /// FAST thresholds tried per cell (u8 intensity scale), strongest first.
    pub fast_thresholds: Vec<f32>,
    /// Pyramid levels above the base for LK.
    pub lk_levels: usize,
    /// Pyramid levels above the base for the backward LK call of the forward-backward check
    /// (at most `lk_levels`; with a [`FlowPrior`] the call always runs on all `lk_levels`).
    /// That call starts at the reference position it must return to, so a consistent track
    /// needs no coarse level. 0 (the default) cut the backward call from 9.0 to 2.9 ms of a
    /// 1241x376 KITTI 00 frame, with the same accuracy on KITTI 00 and 07 (median over RANSAC
    /// seeds 0-4; `benches/vo_vs_opencv.sh`). With a flow prior the finest level alone passes
    /// too many wrong tracks: on the synthetic `fast` route the flow-guided ATE rose from
    /// 13.3 to 36.6 m.
    pub lk_backward_levels: usize,
    /// Largest forward-backward tracking disagreement kept, pixels.
    pub max_forward_backward_px: f32,
    /// Median displacement below which the reference is kept, pixels.
    pub min_parallax_px: f64,
    /// Median displacement of the tracks since the previous frame below which the camera
    /// stands still, pixels: the frame keeps the previous pose and the speed becomes zero (0:
    /// no standstill detection). On the synthetic `stopgo` route a car braking to a stop 2
    /// frames after a reference was taken kept 2 px of parallax to it while standing, and the
    /// carried-over speed blew the scale up to 1e14 m per frame (`tests/odometry.rs`).
    pub standstill_px: f64,
    /// Median displacement since the reference, as a fraction of the image width, from which
    /// a measured frame becomes the new reference (0: every measured frame does). A frame
    /// below it gets its pose from the 5-point fit against the reference and the reference's
    /// 3-D points, and the reference is kept: the scale chain then links references a longer
    /// baseline apart, whose triangulated depths are more precise, instead of every frame.
    pub reference_parallax: f64,
    /// RANSAC Sampson threshold, pixels.
    pub ransac_threshold_px: f64,
    /// RANSAC iteration cap.
    pub ransac_iterations: usize,
    /// Fewest inliers for an accepted estimate.
    pub min_inliers: usize,
    /// Fewest tracks shared with the previous step for a triangulated scale.
    pub min_scale_tracks: usize,
    /// Use the ground-truth step length when frames carry ground truth (evaluation only).
    pub ground_truth_scale: bool,
    /// RANSAC seed.
    pub seed: u64,
    /// References in the sliding-window bundle adjustment (0: none, the step's scale is the
    /// median depth ratio alone); see the `odometry::window` docs. Unset (the default): 8
    /// without a [`GeometricConfig::camera_height`], none with one. With the defaults' spaced
    /// references and 16-pixel cells, 8 of them take KITTI 07 frames 0-499 from a median
    /// t_rel of 14.1 % (no window, every measured frame a reference, 32-pixel cells) to 6.9 %
    /// over RANSAC seeds 0-9, but raise KITTI 00 frames 0-99's median Sim(3) ATE from 0.24 to
    /// 0.28 m. With the road's scale the window no longer pays: on RANSAC seeds 0-7, KITTI 00
    /// 0.26 m with it against 0.18 m without, KITTI 07 t_rel 2.55 % against 2.43 %, and it
    /// costs 1-2 ms per frame.
    pub window_keyframes: Option<usize>,
    /// Huber width of the window's reprojection error, pixels.
    pub window_huber_px: f64,
    /// Height of the camera above a flat road, metres, for a camera on a ground vehicle
    /// (unset or 0, the default: no road scale). With a height, every new reference measures
    /// its step's length in metres from the road's image motion (module `odometry::ground`):
    /// the first measurement sets the chain's unit to metres, and every later one moves the
    /// chain's scale towards it by [`GeometricConfig::ground_gain`], so the monocular scale
    /// does not drift. `flowloop run kitti` sets KITTI's 1.65 m unless the configuration sets
    /// a height. A negative or non-finite height is a configuration error.
    #[serde(deserialize_with = "height_in_metres")]
    pub camera_height: Option<f64>,
    /// Fraction of the log-scale error measured by the road that is corrected at each
    /// reference (0..=1; at most 10 % per reference; default 0.45). The road's measurement of
    /// one step scatters by about 7 % (KITTI 07 with ground-truth motion). Over RANSAC seeds
    /// 0-7, median KITTI 07 t_rel / KITTI 00 ATE: 0.3 gave 2.50 % / 0.175 m, 0.45 2.33 % /
    /// 0.180 m, 0.6 2.30 % / 0.187 m.
    pub ground_gain: f64,
}

/// Reads [`GeometricConfig::camera_height`]: a finite height in metres, at least 0.
fn height_in_metres<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    match Option::<f64>::deserialize(d)? {
        Some(h) if !GeometricConfig::is_camera_height(h) => Err(serde::de::Error::custom(format!(
            "a height in metres >= 0 is needed, not {h}"
        ))),
        h => Ok(h),
    }
}

/// References in the window when [`GeometricConfig::window_keyframes`] is unset and there is
/// no road scale.
const DEFAULT_WINDOW_KEYFRAMES: usize = 8;

impl GeometricConfig {
    /// Whether `h` is a [`GeometricConfig::camera_height`]: finite, in metres, at least 0.
    pub fn is_camera_height(h: f64) -> bool {
        h.is_finite() && h >= 0.0
    }

    /// The camera's height above the road when the road scale is on
    /// ([`GeometricConfig::camera_height`] set and positive).
    pub fn road_height(&self) -> Option<f64> {
        self.camera_height.filter(|h| *h > 0.0 && h.is_finite())
    }

    /// References in the sliding window ([`GeometricConfig::window_keyframes`], or its
    /// default: 8 without a road scale, 0 with one).
    pub fn window_size(&self) -> usize {
        self.window_keyframes
            .unwrap_or(if self.road_height().is_some() {
                0
            } else {
                DEFAULT_WINDOW_KEYFRAMES
            })
    }
}

impl Default for GeometricConfig {
    fn default() -> Self {
        Self {
            max_features: 1500,
            cell_size: 16,
            fast_thresholds: vec![20.0, 10.0, 5.0],
            lk_levels: 3,
            lk_backward_levels: 0,
            max_forward_backward_px: 1.0,
            min_parallax_px: 1.5,
            standstill_px: 0.15,
            reference_parallax: 0.02,
            ransac_threshold_px: 1.0,
            ransac_iterations: 1000,
            min_inliers: 30,
            min_scale_tracks: 12,
            ground_truth_scale: false,
            seed: 0,
            window_keyframes: None,
            window_huber_px: 1.5,
            camera_height: None,
            ground_gain: 0.45,
        }
    }
}

/// A dense motion prior for [`GeometricOdometry`]: the flow from the previous frame into the
/// current one, which moves every track's LK seed (step 1 of the module docs) and stands in
/// for LK where LK loses the tracks (step 2).
///
/// The learned network's flow is one ([`crate::odometry::NetworkFlowPrior`], feature
/// `learned`); any dense flow (a ground-truth field in a test, another estimator) can be.
pub trait FlowPrior: Send {
    /// Called once per frame, in order, before the frame is tracked. Returns the flow
    /// `previous -> frame` (`None` for the first frame): a field over the whole frame, at the
    /// frame's size or coarser (the network's input size), its vectors in the field's own
    /// pixels; the backend scales it to the frame.
    ///
    /// # Errors
    /// [`OdometryError`] naming the frame when the flow cannot be computed.
    fn flow_from_previous(&mut self, frame: &Frame) -> Result<Option<FlowField>, OdometryError>;

    /// A hint that `frame` will be given to [`FlowPrior::flow_from_previous`] after the frames
    /// given or hinted so far, so that a prior that computes its flow on other threads starts
    /// on it now (see [`Odometry::prefetch`]). The default ignores it.
    fn prefetch(&mut self, _frame: &Frame) {}

    /// How many frames ahead [`FlowPrior::prefetch`] is worth calling (0: not at all, the
    /// default).
    fn lookahead(&self) -> usize {
        0
    }
}

/// A [`FlowPrior`]'s field, which may be coarser than the frame, read at frame pixels.
struct ScaledFlow<'a> {
    flow: &'a FlowField,
    /// Field pixels per frame pixel, along x and y.
    scale: [f32; 2],
    /// The frame's size.
    size: [f32; 2],
}

impl<'a> ScaledFlow<'a> {
    fn new(flow: &'a FlowField, k: &PinholeIntrinsics) -> Self {
        let size = [k.width as f32, k.height as f32];
        Self {
            flow,
            scale: [flow.width as f32 / size[0], flow.height as f32 / size[1]],
            size,
        }
    }

    /// The displacement at frame pixel `p`, in frame pixels (bilinear, half-pixel centres as
    /// the network's resampling, clamped to the field); `None` outside the frame or where the
    /// flow is unknown.
    fn sample(&self, p: [f32; 2]) -> Option<(f32, f32)> {
        if !(0.0..self.size[0]).contains(&p[0]) || !(0.0..self.size[1]).contains(&p[1]) {
            return None;
        }
        let [sx, sy] = self.scale;
        if (sx, sy) == (1.0, 1.0) {
            return self.flow.sample(p[0], p[1]);
        }
        let at = |x: f32, s: f32, n: usize| ((x + 0.5) * s - 0.5).clamp(0.0, (n - 1) as f32);
        let (u, v) = self.flow.sample(
            at(p[0], sx, self.flow.width),
            at(p[1], sy, self.flow.height),
        )?;
        Some((u / sx, v / sy))
    }
}

#[derive(Clone, Copy, Debug)]
struct Track {
    id: u64,
    /// Position in the reference frame.
    at_ref: [f32; 2],
    /// Last tracked position (seed for the next LK call).
    last: [f32; 2],
}

struct Reference {
    index: FrameIndex,
    /// The reference frame's LK pyramid (built once, see [`super::lk`]).
    pyramid: LkPyramid,
    world_from_cam_gt: Option<Se3>,
}

/// FAST + LK + 5-point odometry (algorithm in the `odometry::geometric` module docs).
pub struct GeometricOdometry {
    cfg: GeometricConfig,
    reference: Option<Reference>,
    intrinsics: Option<PinholeIntrinsics>,
    tracks: Vec<Track>,
    /// 3-D points of tracks, in the reference camera frame at the chain's scale.
    points: HashMap<u64, Vec3>,
    /// Length of the last measured motion per frame (index step), the constant-speed
    /// prediction of a step without enough shared 3-D points.
    speed: f64,
    /// A step's length has been measured: the chain's unit is defined.
    unit_defined: bool,
    /// `prev_from_cur` of the last measured frame, the prediction for a frame on which the
    /// tracking is lost.
    last_motion: Se3,
    /// `ref_from_cur` of the last frame (identity when it is the reference).
    ref_from_last: Se3,
    /// LK tracks when the reference was made.
    tracks_at_reference: usize,
    next_id: u64,
    window: Option<Window>,
    /// The dense motion prior of the LK seeds, if any.
    prior: Option<Box<dyn FlowPrior>>,
    /// The prior's grid of flow tracks since the reference (second tier, module docs step 2).
    flow_tracks: Vec<Track>,
    /// Frames whose motion was measured with the flow tracks (the LK tracks alone failed).
    flow_track_frames: usize,
    /// The road scale ([`GeometricConfig::camera_height`]).
    road: RoadScale,
    /// Milliseconds per stage so far, in the order of [`STAGES`].
    stage_ms: [f64; STAGES.len()],
    /// The thread that prepares announced frames ([`Odometry::prefetch`]).
    preparer: Preparation,
}

/// Where [`GeometricOdometry`] prepares its frames.
enum Preparation {
    /// No frame announced yet: the thread starts at the first announcement.
    NotStarted,
    /// The thread prepares the announced frames.
    Running(Preparer),
    /// No thread could be started, or it ended: every frame is prepared in `track`.
    Unavailable,
}

/// The stages that [`GeometricOdometry`] times ([`Odometry::stage_ms`]), in pipeline order.
#[derive(Clone, Copy)]
enum Stage {
    /// The grey images, the pyramid and its gradients (for a frame announced ahead
    /// ([`Odometry::prefetch`]), the wait for the thread that built them).
    Pyramid,
    /// The [`FlowPrior`]'s flow (not reported without one).
    FlowPrior,
    /// LK from the reference into the frame.
    LkForward,
    /// LK back, for the forward-backward check.
    LkBackward,
    /// The 5-point RANSAC.
    FivePoint,
    /// The step's scale (and the window).
    Scale,
    /// FAST corners for new tracks.
    Detect,
}

/// The names of the [`Stage`]s, in their order.
const STAGES: [&str; 7] = [
    "pyramid",
    "flow_prior",
    "lk_forward",
    "lk_backward",
    "five_point",
    "scale",
    "detect",
];

/// Spacing of the flow tracks' grid, pixels (module docs, step 2).
const FLOW_TRACK_SPACING_PX: usize = 16;

/// Largest change of the chain's scale by one reference's road measurement.
const MAX_ROAD_FACTOR: f64 = 1.1;
/// References in a row whose road lies outside the wide search around the chain's scale,
/// after which the unit is measured afresh.
const ROAD_REANCHOR_MISSES: usize = 4;
/// Once the unit is set, the road's `rho` is searched within this factor of the chain's
/// ([`ROAD_WIDE_SEARCH_FACTOR`] where the answer lies outside).
const ROAD_SEARCH_FACTOR: f64 = 1.4;
/// The second search's factor.
const ROAD_WIDE_SEARCH_FACTOR: f64 = 2.5;
/// The range of `rho` (step over camera height) scanned while the unit is unknown.
const ROAD_SCAN: (f64, f64) = (0.01, 4.0);

/// The road scale's state ([`GeometricConfig::camera_height`], module `odometry::ground`).
#[derive(Debug, Default)]
struct RoadScale {
    /// The chain is in metres.
    anchored: bool,
    /// References in a row whose road lay outside the searches around the chain's scale.
    misses: usize,
    /// References whose scale the road measured.
    measured: usize,
}

impl RoadScale {
    /// The factor by which to scale the chain at a new reference with the step
    /// `cur_from_ref` (chain units), for a camera `height` metres above the road: the first
    /// measurement sets the unit (the chain is then in metres), every later one moves the
    /// scale by `(metric step / chain step)^gain`, at most [`MAX_ROAD_FACTOR`]. 1 when the
    /// road gives no measurement.
    #[allow(clippy::too_many_arguments)]
    fn correction(
        &mut self,
        reference: &LkPyramid,
        current: &LkPyramid,
        k: &PinholeIntrinsics,
        cur_from_ref: &Se3,
        height: f64,
        gain: f64,
    ) -> f64 {
        let step = cur_from_ref.translation.norm();
        if !(step > 1e-12 && step.is_finite()) {
            return 1.0;
        }
        let direction = cur_from_ref.translation / step;
        let Some(road) = RoadAligner::new(
            reference,
            current,
            k,
            &cur_from_ref.rotation,
            &direction,
            &RoadParams::default(),
        ) else {
            return 1.0;
        };
        let fit = if self.anchored {
            // Around the chain's scale; where the road lies outside that, a wider search.
            let prediction = step / height;
            match road.best_rho(prediction, ROAD_SEARCH_FACTOR) {
                Err(RoadMiss::Edge) => road.best_rho(prediction, ROAD_WIDE_SEARCH_FACTOR),
                fit => fit,
            }
        } else {
            // The unit is unknown: a scan of a wide range, then a search around its answer.
            road.scan(ROAD_SCAN.0, ROAD_SCAN.1)
                .and_then(|rho| road.best_rho(rho, ROAD_SEARCH_FACTOR))
        };
        let rho = match fit {
            Ok(rho) => rho,
            Err(RoadMiss::Edge) if self.anchored => {
                // The chain's scale is more than the wide search's factor off: after a few
                // such references in a row, the unit is measured afresh.
                self.misses += 1;
                if self.misses >= ROAD_REANCHOR_MISSES {
                    self.anchored = false;
                    self.misses = 0;
                }
                return 1.0;
            }
            Err(_) => return 1.0,
        };
        self.misses = 0;
        let ratio = rho * height / step;
        if !(ratio.is_finite() && ratio > 0.0) {
            return 1.0;
        }
        self.measured += 1;
        if !self.anchored {
            self.anchored = true;
            return ratio;
        }
        let max = MAX_ROAD_FACTOR.ln();
        (gain.clamp(0.0, 1.0) * ratio.ln()).clamp(-max, max).exp()
    }
}

/// Adds the milliseconds since `*t` to `acc`, and restarts `*t`.
fn lap(acc: &mut f64, t: &mut std::time::Instant) {
    let now = std::time::Instant::now();
    *acc += (now - *t).as_secs_f64() * 1e3;
    *t = now;
}

impl GeometricOdometry {
    /// A backend with the given parameters.
    pub fn new(cfg: GeometricConfig) -> Self {
        Self {
            reference: None,
            intrinsics: None,
            tracks: Vec::new(),
            points: HashMap::new(),
            speed: 1.0,
            unit_defined: false,
            last_motion: Se3::identity(),
            ref_from_last: Se3::identity(),
            tracks_at_reference: 0,
            next_id: 0,
            window: Some(cfg.window_size())
                .filter(|&n| n > 0)
                .map(|n| Window::new(n, cfg.window_huber_px)),
            prior: None,
            flow_tracks: Vec::new(),
            flow_track_frames: 0,
            road: RoadScale::default(),
            cfg,
            stage_ms: [0.0; STAGES.len()],
            preparer: Preparation::NotStarted,
        }
    }

    /// Seeds the LK tracks with `prior`'s flow (module docs, steps 1-2).
    pub fn with_flow_prior(mut self, prior: Box<dyn FlowPrior>) -> Self {
        self.prior = Some(prior);
        self
    }

    /// Frames so far whose motion was measured with the [`FlowPrior`]'s flow tracks because
    /// the LK tracks alone failed (module docs, step 2).
    pub fn flow_track_frames(&self) -> usize {
        self.flow_track_frames
    }

    /// References so far whose step length the road measured ([`GeometricConfig::camera_height`]).
    pub fn road_measurements(&self) -> usize {
        self.road.measured
    }

    /// Number of live tracks.
    pub fn track_count(&self) -> usize {
        self.tracks.len()
    }

    /// Makes `frame` the reference with fresh corners and no 3-D points (the first frame, and
    /// a frame on which the tracking was lost); the window restarts from it.
    fn restart(
        &mut self,
        frame: &Frame,
        pyramid: LkPyramid,
        img: &Image<u8, 1>,
        k: &PinholeIntrinsics,
    ) {
        self.reference = Some(Reference {
            index: frame.index,
            pyramid,
            world_from_cam_gt: frame.world_from_cam,
        });
        self.tracks.clear();
        self.points.clear();
        self.replenish(img);
        self.tracks_at_reference = self.tracks.len();
        self.ref_from_last = Se3::identity();
        self.seed_flow_tracks(k);
        if let Some(w) = self.window.as_mut() {
            w.start(self.tracks.iter().map(|t| (t.id, normalized(k, t.at_ref))));
        }
    }

    /// A fresh grid of flow tracks in the reference (with a [`FlowPrior`] only): one point per
    /// [`FLOW_TRACK_SPACING_PX`] square, at the square centres.
    fn seed_flow_tracks(&mut self, k: &PinholeIntrinsics) {
        self.flow_tracks.clear();
        if self.prior.is_none() {
            return;
        }
        let step = FLOW_TRACK_SPACING_PX;
        for y in (step / 2..k.height as usize).step_by(step) {
            for x in (step / 2..k.width as usize).step_by(step) {
                let xy = [x as f32, y as f32];
                self.flow_tracks.push(Track {
                    id: self.next_id,
                    at_ref: xy,
                    last: xy,
                });
                self.next_id += 1;
            }
        }
    }

    /// Detects corners in grid cells that hold no track, up to the feature budget.
    fn replenish(&mut self, img: &Image<u8, 1>) {
        let corners = new_corners(img, &self.tracks, &self.cfg);
        self.add_tracks(corners);
    }

    /// New tracks at `corners` (fresh ids).
    fn add_tracks(&mut self, corners: Vec<[f32; 2]>) {
        for xy in corners {
            self.tracks.push(Track {
                id: self.next_id,
                at_ref: xy,
                last: xy,
            });
            self.next_id += 1;
        }
    }
}

/// FAST corners in the grid cells of `img` that hold none of `tracks`, strongest first, as
/// many as the feature budget leaves room for.
fn new_corners(img: &Image<u8, 1>, tracks: &[Track], cfg: &GeometricConfig) -> Vec<[f32; 2]> {
    if tracks.len() >= cfg.max_features {
        return Vec::new();
    }
    let cell = cfg.cell_size.max(8);
    let (nx, ny) = (img.width().div_ceil(cell), img.height().div_ceil(cell));
    let mut occupied = vec![false; nx * ny];
    for t in tracks {
        let (cx, cy) = (t.at_ref[0] as usize / cell, t.at_ref[1] as usize / cell);
        if cx < nx && cy < ny {
            occupied[cy * nx + cx] = true;
        }
    }
    let detect = CellDetectConfig {
        cell_size: cell,
        threshold_cascade: cfg.fast_thresholds.clone(),
        target_per_cell: 2,
        arc_length: 9,
        border: 12,
    };
    let mut corners = super::fast_cells::fast_cells(img, &detect, Some(&occupied));
    corners.sort_by(|a, b| b.response.total_cmp(&a.response));
    let room = cfg.max_features - tracks.len();
    corners.into_iter().take(room).map(|c| c.xy).collect()
}

fn lk_params(cfg: &GeometricConfig) -> LkParams {
    LkParams::new(cfg.lk_levels)
}

/// Tracks every track from the reference into the current frame (forward, then back on the
/// levels `0..=backward_levels` for the forward-backward check); returns the surviving tracks
/// with their new positions.
fn follow(
    tracks: &[Track],
    cfg: &GeometricConfig,
    backward_levels: usize,
    reference: &LkPyramid,
    cur: &LkPyramid,
    index: FrameIndex,
    lk_ms: &mut [f64],
) -> Result<Vec<(Track, [f32; 2])>, OdometryError> {
    let err = |e: LkError| OdometryError::Image {
        index,
        message: e.to_string(),
    };
    if tracks.is_empty() {
        return Ok(Vec::new());
    }
    let params = lk_params(cfg);
    let prev_pts: Vec<[f32; 2]> = tracks.iter().map(|t| t.at_ref).collect();
    let seeds: Vec<[f32; 2]> = tracks.iter().map(|t| t.last).collect();
    let mut t = std::time::Instant::now();
    let fwd = lk_track(reference, cur, &prev_pts, &seeds, &params).map_err(err)?;
    lap(&mut lk_ms[0], &mut t); // Stage::LkForward
    // The backward call starts where it should end (module docs, step 1).
    let back_params = LkParams {
        max_level: backward_levels,
        ..params
    };
    let bwd = lk_track(cur, reference, &fwd.next_pts, &prev_pts, &back_params).map_err(err)?;
    lap(&mut lk_ms[1], &mut t); // Stage::LkBackward
    let (w, h) = cur.image_size();
    let (w, h) = (w as f32, h as f32);
    let max_fb2 = cfg.max_forward_backward_px * cfg.max_forward_backward_px;
    Ok(tracks
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let p = fwd.next_pts[i];
            let back = bwd.next_pts[i];
            let fb2 = (back[0] - t.at_ref[0]).powi(2) + (back[1] - t.at_ref[1]).powi(2);
            (fwd.status[i] && bwd.status[i] && fb2 <= max_fb2 && inside(p, w, h)).then_some((*t, p))
        })
        .collect())
}

/// True if `p` lies in a `w x h` image.
fn inside(p: [f32; 2], w: f32, h: f32) -> bool {
    p[0] >= 0.0 && p[1] >= 0.0 && p[0] < w && p[1] < h
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(v[mid])
}

/// The followed tracks as reference -> current correspondences, flagged with the RANSAC inlier
/// mask when a motion was estimated.
fn correspondences(
    followed: &[(Track, [f32; 2])],
    inliers: Option<&[bool]>,
) -> Vec<Correspondence> {
    followed
        .iter()
        .enumerate()
        .map(|(i, (t, p))| Correspondence {
            reference: t.at_ref,
            current: *p,
            inlier: inliers.is_some_and(|m| m.get(i).copied().unwrap_or(false)),
        })
        .collect()
}

/// Standard deviation of a step's length relative to the step, by where its scale came from:
/// the variance the pose graph's odometry edges give the monocular scale (pipeline module
/// `uncertainty`).
fn relative_length_sigma(scale: ScaleSource) -> f64 {
    match scale {
        ScaleSource::GroundTruth => 1e-3,
        ScaleSource::Triangulation => 0.05,
        ScaleSource::ConstantSpeed => 0.2,
        ScaleSource::None | ScaleSource::Predicted => 1.0,
    }
}

/// Shortest step length the translation's standard deviations are taken relative to (chain
/// units; a held pose has none).
const MIN_STEP_LENGTH: f64 = 1e-3;

/// Information of an estimate `ref_from_cur` in its right-perturbation tangent `[rho; omega]`
/// (`rho` in the current camera's frame):
///
/// - rotation: `(32 mrad / sqrt(n))^-2` for `n` inliers (none for a predicted motion);
/// - translation, relative to the step length `L`: along the step `σ = L ·`
///   [`relative_length_sigma`] (the scale), across it `σ = L · 0.3 / sqrt(n)` rad (the
///   5-point direction; 1 rad without inliers). So the information does not depend on the
///   chain's arbitrary monocular unit. When the step was not measured (`ScaleSource::None` or
///   `Predicted`), `L` is at least `speed`, the last measured step per frame: a held pose
///   says the camera may have moved that far.
fn information(inliers: usize, scale: ScaleSource, ref_from_cur: &Se3, speed: f64) -> Mat6 {
    use crate::geometry::Mat3;
    let n = inliers.max(1) as f64;
    // A predicted motion measured no rotation either.
    let rot = if scale == ScaleSource::Predicted {
        1.0
    } else {
        n * 1.0e3
    };
    let t_cur = ref_from_cur.rotation.inverse() * ref_from_cur.translation;
    let norm = t_cur.norm();
    let unmeasured = matches!(scale, ScaleSource::None | ScaleSource::Predicted);
    let length = norm
        .max(if unmeasured { speed } else { 0.0 })
        .max(MIN_STEP_LENGTH);
    // A step too short for a direction: the optical axis.
    let dir = if norm >= MIN_STEP_LENGTH {
        t_cur / norm
    } else {
        crate::geometry::Vec3::z()
    };
    let along = (relative_length_sigma(scale) * length).powi(2);
    let across = if inliers == 0 {
        length.powi(2)
    } else {
        (0.3 / n.sqrt() * length).powi(2)
    };
    let p = dir * dir.transpose();
    let trans = p / along + (Mat3::identity() - p) / across;
    let mut info = Mat6::zeros();
    info.fixed_view_mut::<3, 3>(0, 0).copy_from(&trans);
    for k in 3..6 {
        info[(k, k)] = rot;
    }
    info
}

impl Odometry for GeometricOdometry {
    fn name(&self) -> &'static str {
        if self.prior.is_some() {
            "flow-guided geometric"
        } else {
            "geometric"
        }
    }

    fn prefetch(&mut self, frame: &Frame) {
        if let Some(p) = self.prior.as_mut() {
            p.prefetch(frame);
        }
        if matches!(self.preparer, Preparation::NotStarted) {
            self.preparer = Preparer::start(self.cfg.lk_levels)
                .map_or(Preparation::Unavailable, Preparation::Running);
        }
        if let Preparation::Running(p) = &mut self.preparer
            && !p.announce(frame)
        {
            self.preparer = Preparation::Unavailable;
        }
    }

    fn lookahead(&self) -> usize {
        // One frame ahead for its pyramid, more if the prior wants them.
        self.prior.as_ref().map_or(0, |p| p.lookahead()).max(1)
    }

    fn stage_ms(&self) -> Vec<(&'static str, f64)> {
        // The flow prior's stage only where there is one.
        STAGES
            .iter()
            .copied()
            .zip(self.stage_ms)
            .filter(|(name, _)| self.prior.is_some() || *name != STAGES[Stage::FlowPrior as usize])
            .collect()
    }

    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        let k = frame.intrinsics;
        if let Some(k0) = self.intrinsics
            && (k0.width, k0.height) != (k.width, k.height)
        {
            return Err(OdometryError::BadFrame {
                index: frame.index,
                message: format!(
                    "image size changed from {}x{} to {}x{}",
                    k0.width, k0.height, k.width, k.height
                ),
            });
        }
        self.intrinsics = Some(k);
        let mut t = std::time::Instant::now();
        let announced = match &mut self.preparer {
            Preparation::Running(p) => p.take(frame.index),
            Preparation::NotStarted | Preparation::Unavailable => None,
        };
        let Prepared {
            gray: u8img,
            pyramid,
        } = match announced {
            Some(prepared) => prepared?,
            None => prepare(frame, self.cfg.lk_levels)?,
        };
        lap(&mut self.stage_ms[Stage::Pyramid as usize], &mut t);
        let prior = match self.prior.as_mut() {
            Some(p) => p.flow_from_previous(frame)?,
            None => None,
        };
        lap(&mut self.stage_ms[Stage::FlowPrior as usize], &mut t);
        // Where the tracks were seen in the previous frame, kept only when a prior is about to
        // move their seeds (`last`); without one, `last` is that position.
        let seen: Option<HashMap<u64, [f32; 2]>> = prior
            .as_ref()
            .map(|_| self.tracks.iter().map(|t| (t.id, t.last)).collect());
        if let Some(flow) = &prior {
            if flow.width == 0 || flow.height == 0 {
                return Err(OdometryError::BadFrame {
                    index: frame.index,
                    message: "the flow prior is empty".into(),
                });
            }
            let scaled = ScaledFlow::new(flow, &k);
            for t in &mut self.tracks {
                if let Some((u, v)) = scaled.sample(t.last) {
                    t.last = [t.last[0] + u, t.last[1] + v];
                }
            }
            // A flow track lives on the prior alone: it ends where the flow is unknown.
            self.flow_tracks
                .retain_mut(|t| match scaled.sample(t.last) {
                    Some((u, v)) => {
                        t.last = [t.last[0] + u, t.last[1] + v];
                        true
                    }
                    None => false,
                });
        }
        let Some(reference) = self.reference.as_mut() else {
            self.restart(frame, pyramid, &u8img, &k);
            lap(&mut self.stage_ms[Stage::Detect as usize], &mut t);
            return Ok(None);
        };
        let ref_index = reference.index;
        let ref_gt = reference.world_from_cam_gt;
        // A prior's seeds can start the forward call next to a wrong minimum, which a
        // backward call on the finest level alone passes: with a prior it runs on all levels.
        let backward_levels = match prior {
            Some(_) => self.cfg.lk_levels,
            None => self.cfg.lk_backward_levels.min(self.cfg.lk_levels),
        };
        let mut followed = follow(
            &self.tracks,
            &self.cfg,
            backward_levels,
            &reference.pyramid,
            &pyramid,
            frame.index,
            &mut self.stage_ms[Stage::LkForward as usize..=Stage::LkBackward as usize],
        )?;
        t = std::time::Instant::now();
        // The LK tracks are `followed[..lk_count]`; the flow tracks, once added, follow them.
        let lk_count = followed.len();
        let (w, h) = (k.width as f32, k.height as f32);
        let add_flow_tracks = |followed: &mut Vec<(Track, [f32; 2])>, flow_tracks: &[Track]| {
            followed.extend(
                flow_tracks
                    .iter()
                    .filter(|t| inside(t.last, w, h))
                    .map(|t| (*t, t.last)),
            );
        };
        if followed.len() < self.cfg.min_inliers && prior.is_some() {
            add_flow_tracks(&mut followed, &self.flow_tracks);
        }
        let parallax = median(
            followed
                .iter()
                .map(|(t, p)| f64::from((p[0] - t.at_ref[0]).hypot(p[1] - t.at_ref[1])))
                .collect(),
        )
        .unwrap_or(0.0);

        let hold = |this: &mut Self, followed: Vec<(Track, [f32; 2])>| {
            // Keep the reference; remember where the LK tracks are now as LK seeds (the flow
            // tracks went on with the prior).
            this.tracks = followed
                .into_iter()
                .take(lk_count)
                .map(|(t, p)| Track { last: p, ..t })
                .collect();
        };
        if followed.len() < self.cfg.min_inliers {
            // Lost: too few tracks survived (a motion too large for the pyramid, a blank or
            // changed view). Holding the reference would lose more of them on every frame, so
            // the frame gets the last step's motion and becomes a fresh reference.
            let correspondences = correspondences(&followed, None);
            let ref_from_cur = self.ref_from_last * self.last_motion;
            self.restart(frame, pyramid, &u8img, &k);
            lap(&mut self.stage_ms[Stage::Detect as usize], &mut t);
            return Ok(Some(OdometryEstimate {
                reference: ref_index,
                ref_from_cur,
                information: information(0, ScaleSource::Predicted, &ref_from_cur, self.speed),
                scale: ScaleSource::Predicted,
                parallax_px: parallax,
                inliers: 0,
                new_reference: true,
                flow: prior.clone(),
                correspondences,
            }));
        }
        // The LK tracks' median motion since the previous frame: below `standstill_px` the
        // camera stands still.
        let frame_motion = median(
            followed[..lk_count]
                .iter()
                .filter_map(|(t, p)| {
                    let q = match &seen {
                        Some(seen) => *seen.get(&t.id)?,
                        None => t.last,
                    };
                    Some(f64::from((p[0] - q[0]).hypot(p[1] - q[1])))
                })
                .collect(),
        );
        let standing = frame_motion.is_some_and(|m| m < self.cfg.standstill_px);
        if parallax < self.cfg.min_parallax_px || standing {
            if standing {
                // No speed to carry over once the camera moves again.
                self.speed = 0.0;
                self.last_motion = Se3::identity();
            }
            let correspondences = correspondences(&followed, None);
            hold(self, followed);
            return Ok(Some(OdometryEstimate {
                reference: ref_index,
                ref_from_cur: self.ref_from_last,
                information: information(0, ScaleSource::None, &self.ref_from_last, self.speed),
                scale: ScaleSource::None,
                parallax_px: parallax,
                inliers: 0,
                new_reference: false,
                flow: prior.clone(),
                correspondences,
            }));
        }

        let seed = self.cfg.seed ^ frame.index.get() as u64;
        let params = TwoViewParams {
            threshold_px: self.cfg.ransac_threshold_px,
            max_iterations: self.cfg.ransac_iterations,
            min_inliers: self.cfg.min_inliers,
            seed,
            triangulate: true,
        };
        let five_point = |followed: &[(Track, [f32; 2])]| {
            let x1: Vec<[f64; 2]> = followed
                .iter()
                .map(|(t, _)| [f64::from(t.at_ref[0]), f64::from(t.at_ref[1])])
                .collect();
            let x2: Vec<[f64; 2]> = followed
                .iter()
                .map(|(_, p)| [f64::from(p[0]), f64::from(p[1])])
                .collect();
            relative_pose_5pt(&x1, &x2, &k, &k, &params)
        };
        let mut fit = five_point(&followed);
        if fit.is_err() && followed.len() == lk_count && prior.is_some() {
            // The LK tracks alone give no motion: the second tier, with the flow tracks.
            add_flow_tracks(&mut followed, &self.flow_tracks);
            fit = five_point(&followed);
        }
        let two_view = match fit {
            Ok(tv) => tv,
            Err(_) => {
                let correspondences = correspondences(&followed, None);
                hold(self, followed);
                return Ok(Some(OdometryEstimate {
                    reference: ref_index,
                    ref_from_cur: self.ref_from_last,
                    information: information(0, ScaleSource::None, &self.ref_from_last, self.speed),
                    scale: ScaleSource::None,
                    parallax_px: parallax,
                    inliers: 0,
                    new_reference: false,
                    flow: prior.clone(),
                    correspondences,
                }));
            }
        };
        lap(&mut self.stage_ms[Stage::FivePoint as usize], &mut t);
        if followed.len() > lk_count {
            self.flow_track_frames += 1;
        }
        let cur_from_ref_unit = two_view.cam2_from_cam1;
        let correspondences = correspondences(&followed, Some(&two_view.inliers));

        // Scale of this step.
        let gt_step = match (ref_gt, frame.world_from_cam) {
            (Some(a), Some(b)) if self.cfg.ground_truth_scale => {
                Some((a.inverse() * b).translation.norm())
            }
            _ => None,
        };
        let ratios: Vec<f64> = two_view
            .points
            .iter()
            .filter_map(|(i, x_unit)| {
                let prev = self.points.get(&followed[*i].0.id)?;
                let n = x_unit.norm();
                (n > 1e-9 && x_unit.z > 0.0).then(|| prev.norm() / n)
            })
            .collect();
        let frames_since_reference =
            frame.index.get().saturating_sub(ref_index.get()).max(1) as f64;
        let predicted_step = self.speed * frames_since_reference;
        let (step, scale) = if let Some(s) = gt_step {
            (s, ScaleSource::GroundTruth)
        } else if ratios.len() >= self.cfg.min_scale_tracks {
            (
                median(ratios).unwrap_or(predicted_step),
                ScaleSource::Triangulation,
            )
        } else if !self.unit_defined {
            // The very first measured step defines the unit.
            (1.0, ScaleSource::Triangulation)
        } else {
            (predicted_step, ScaleSource::ConstantSpeed)
        };
        let mut cur_from_ref = Se3::new(
            cur_from_ref_unit.rotation,
            cur_from_ref_unit.translation * step,
        );
        // The frame becomes the reference once it has moved far enough from it, when the
        // reference has no 3-D points to measure the next step's scale with, or when half of
        // its tracks are gone. (Also when too few of its points are still seen to measure this
        // step's scale: measured, that raised KITTI 07's median t_rel over RANSAC seeds 0-9
        // from 6.9 to 9.0 %.)
        let becomes_reference = self.points.is_empty()
            || parallax >= self.cfg.reference_parallax * f64::from(k.width)
            || 2 * lk_count.min(followed.len()) < self.tracks_at_reference;
        if !becomes_reference {
            let ref_from_cur = cur_from_ref.inverse();
            self.last_motion = self.ref_from_last.inverse() * ref_from_cur;
            // A predicted step (constant speed) keeps the speed it came from: taken as the new
            // speed, `speed * frames_since_reference` would compound on every predicted frame.
            if scale != ScaleSource::ConstantSpeed {
                self.speed = self.last_motion.translation.norm();
            }
            self.ref_from_last = ref_from_cur;
            let inliers = two_view.inlier_count();
            hold(self, followed);
            lap(&mut self.stage_ms[Stage::Scale as usize], &mut t);
            return Ok(Some(OdometryEstimate {
                reference: ref_index,
                ref_from_cur,
                information: information(inliers, scale, &ref_from_cur, self.speed),
                scale,
                parallax_px: parallax,
                inliers,
                new_reference: false,
                flow: prior,
                correspondences,
            }));
        }
        // The window refines the step against the map (not with ground-truth steps).
        if let Some(w) = self
            .window
            .as_mut()
            .filter(|w| w.is_started() && gt_step.is_none())
        {
            let inliers: Vec<(u64, [f64; 2], [f64; 2])> = followed
                .iter()
                .zip(&two_view.inliers)
                .filter(|(_, inl)| **inl)
                .map(|((t, p), _)| (t.id, normalized(&k, t.at_ref), normalized(&k, *p)))
                .collect();
            let triangulated: HashMap<u64, Vec3> = two_view
                .points
                .iter()
                .filter(|(_, x)| x.z > 0.0)
                .map(|(i, x)| (followed[*i].0.id, x * step))
                .collect();
            let update = w.add(cur_from_ref, &inliers, &triangulated, [k.fx, k.fy]);
            let refined = update.ref_from_cur.inverse();
            if refined.is_finite() && refined.translation.norm() > 1e-9 {
                cur_from_ref = refined;
            }
        }
        // The frame becomes the reference; it keeps the inlier LK tracks only.
        let tracks: Vec<Track> = followed[..lk_count]
            .iter()
            .zip(&two_view.inliers)
            .filter(|(_, inl)| **inl)
            .map(|((t, p), _)| Track {
                id: t.id,
                at_ref: *p,
                last: *p,
            })
            .collect();
        // The road's scale (not with ground-truth steps) and the new reference's corners,
        // one on each core: they are independent. Each stage gets its own job's time.
        lap(&mut self.stage_ms[Stage::Scale as usize], &mut t);
        let road_height = self.cfg.road_height().filter(|_| gt_step.is_none());
        let (road, reference, cfg) = (&mut self.road, self.reference.as_ref(), &self.cfg);
        let ((factor, road_ms), (corners, detect_ms)) = rayon::join(
            || {
                let t = std::time::Instant::now();
                let factor = match (road_height, reference) {
                    (Some(height), Some(reference)) => road.correction(
                        &reference.pyramid,
                        &pyramid,
                        &k,
                        &cur_from_ref,
                        height,
                        cfg.ground_gain,
                    ),
                    _ => 1.0,
                };
                (factor, t.elapsed().as_secs_f64() * 1e3)
            },
            || {
                let t = std::time::Instant::now();
                let corners = new_corners(&u8img, &tracks, cfg);
                (corners, t.elapsed().as_secs_f64() * 1e3)
            },
        );
        self.stage_ms[Stage::Scale as usize] += road_ms;
        self.stage_ms[Stage::Detect as usize] += detect_ms;
        t = std::time::Instant::now();
        if factor != 1.0 {
            if let Some(w) = self.window.as_mut() {
                w.rescale(factor);
            }
            cur_from_ref.translation *= factor;
        }
        let step = cur_from_ref.translation.norm();
        self.unit_defined = true;
        self.last_motion = self.ref_from_last.inverse() * cur_from_ref.inverse();
        self.speed = step / frames_since_reference;
        self.ref_from_last = Se3::identity();

        // New 3-D points in the current frame, at the chain's scale.
        self.points = two_view
            .points
            .iter()
            .filter(|(_, x)| x.z > 0.0)
            .map(|(i, x)| (followed[*i].0.id, cur_from_ref.transform_point(&(x * step))))
            .collect();
        lap(&mut self.stage_ms[Stage::Scale as usize], &mut t);
        self.tracks = tracks;
        let inliers = two_view.inlier_count();
        self.reference = Some(Reference {
            index: frame.index,
            pyramid,
            world_from_cam_gt: frame.world_from_cam,
        });
        self.add_tracks(corners);
        self.tracks_at_reference = self.tracks.len();
        self.seed_flow_tracks(&k);
        lap(&mut self.stage_ms[Stage::Detect as usize], &mut t);

        Ok(Some(OdometryEstimate {
            reference: ref_index,
            ref_from_cur: cur_from_ref.inverse(),
            information: information(inliers, scale, &cur_from_ref.inverse(), self.speed),
            scale,
            parallax_px: parallax,
            inliers,
            new_reference: true,
            flow: prior,
            correspondences,
        }))
    }
}
