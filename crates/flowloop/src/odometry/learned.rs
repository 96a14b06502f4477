//! Learned odometry: the dual-task network (flow backbone + triple head, module
//! [`crate::heads`]) run on consecutive frames.
//!
//! [`PoseSource::GuidedTracks`] runs the classical backend with the network's flow as the LK
//! seeds ([`NetworkFlowPrior`], built by [`learned_odometry`]). The rest of this module is
//! the direct use of the network:
//!
//! For each new frame the network estimates the dense flow `reference -> current` and the motion
//! `ref_from_cur` (= `cam0_from_cam1`, rotation plus a unit translation direction: a monocular
//! network cannot observe scale). Two ways to turn this into a pose, [`PoseSource`]:
//! - [`PoseSource::Head`]: the triple head's regressed motion (paper A's VO output);
//! - [`PoseSource::FlowEssential`]: the predicted flow sampled on a regular grid gives
//!   correspondences `x_ref <-> x_ref + f(x_ref)`, fed to the 5-point essential RANSAC of
//!   [`relative_pose_5pt`](super::relative_pose_5pt); the head's motion is the fall-back when
//!   RANSAC fails.
//!
//! The translation length is the ground-truth step when `ground_truth_scale` is set and both
//! frames carry poses (TartanVO's evaluation convention, [`ScaleSource::GroundTruth`]),
//! otherwise 1 per step ([`ScaleSource::ConstantSpeed`]). While the median flow magnitude stays
//! below `min_parallax_px` the reference frame is kept and an identity estimate with
//! [`ScaleSource::None`] is returned.
//!
//! The default weights are the shipped `tiny` preset, `weights/tiny.safetensors`, compiled
//! into the library with `include_bytes!` (so an installed binary needs no data files).

use super::{
    Correspondence, GeometricConfig, GeometricOdometry, Odometry, OdometryError, OdometryEstimate,
    ScaleSource, TwoViewParams, relative_pose_5pt,
};
use crate::formats::FlowField;
use crate::geometry::{Mat6, PinholeIntrinsics, Se3, Vec6};
use crate::heads::{EncodedFrame, Estimator, PairEstimate};
use crate::input::{Frame, FrameImage, FrameIndex};
use candle_core::Device;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, mpsc};

/// The shipped `tiny` weights (see `weights/tiny.provenance.md`).
pub static TINY_WEIGHTS: &[u8] = include_bytes!("../../../../weights/tiny.safetensors");

/// Name used in error messages for the embedded weights.
const EMBEDDED_NAME: &str = "<embedded weights/tiny.safetensors>";

/// How the relative pose is obtained from the network output.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// The triple head's regressed motion (paper A's VO output).
    Head,
    /// 5-point essential RANSAC on correspondences sampled from the predicted flow (head as
    /// fall-back).
    FlowEssential,
    /// The classical backend guided by the flow: the flow from the previous frame seeds
    /// [`GeometricOdometry`](super::GeometricOdometry)'s LK tracks and replaces them where LK
    /// loses them ([`NetworkFlowPrior`]); its 5-point fit, triangulated scale chain and window
    /// give the pose, with the `[geometric]` parameters. Large displacements are the
    /// network's; sub-pixel accuracy and the monocular scale are the classical machinery's.
    /// The default: the most accurate of the three on real KITTI (`weights/tiny.provenance.md`).
    #[default]
    GuidedTracks,
}

/// Configuration of [`LearnedOdometry`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnedConfig {
    /// Weight file written by `flowloop train`; `None`: the embedded `tiny` weights.
    pub weights: Option<PathBuf>,
    /// Network input size `[w, h]` (multiples of 8) the frames are resized to; `None`: frames
    /// are padded to multiples of 8 and run at full resolution.
    pub input_size: Option<[u32; 2]>,
    /// Decoder iterations (`None`: the preset's).
    pub iters: Option<usize>,
    /// Threads of the network's own pool (`None`: one per core; for
    /// [`PoseSource::GuidedTracks`], the threads of each of its `workers`, `None`: 1).
    pub threads: Option<usize>,
    /// Frames in flight of [`PoseSource::GuidedTracks`]'s network ([`NetworkFlowPrior`]), each
    /// on a thread of its own (`None`: one per core). Frames announced ahead
    /// ([`Odometry::prefetch`]) are encoded and matched while the current one is tracked.
    pub workers: Option<usize>,
    /// Pose from the head or from the flow.
    pub pose_source: PoseSource,
    /// Grid spacing of the flow samples for [`PoseSource::FlowEssential`], pixels of the frame.
    pub sample_stride: usize,
    /// RANSAC Sampson threshold, pixels.
    pub ransac_threshold_px: f64,
    /// RANSAC iteration cap.
    pub ransac_iterations: usize,
    /// Fewest RANSAC inliers for a flow-based pose.
    pub min_inliers: usize,
    /// Median flow magnitude below which the reference is kept, pixels.
    pub min_parallax_px: f64,
    /// Use the ground-truth step length when frames carry ground truth (evaluation only).
    pub ground_truth_scale: bool,
    /// Standard deviation assumed for the rotation, radians (information = 1/sigma^2).
    pub rotation_sigma: f64,
    /// Standard deviation assumed for the translation, as a fraction of the step length.
    pub translation_sigma: f64,
    /// RANSAC seed.
    pub seed: u64,
}

impl Default for LearnedConfig {
    fn default() -> Self {
        Self {
            weights: None,
            input_size: None,
            iters: None,
            threads: None,
            workers: None,
            pose_source: PoseSource::GuidedTracks,
            sample_stride: 8,
            ransac_threshold_px: 1.0,
            ransac_iterations: 500,
            min_inliers: 30,
            min_parallax_px: 0.5,
            ground_truth_scale: false,
            rotation_sigma: 0.01,
            translation_sigma: 0.2,
            seed: 0,
        }
    }
}

struct Reference {
    index: FrameIndex,
    /// The reference frame through the encoder (each frame is encoded once).
    encoded: EncodedFrame,
    intrinsics: PinholeIntrinsics,
    world_from_cam_gt: Option<Se3>,
}

/// Odometry from the learned dual-task network (see the module documentation), with the pose
/// from the head or the 5-point fit on the flow ([`PoseSource::GuidedTracks`] is a
/// [`GeometricOdometry`] instead, see [`learned_odometry`]; given here it runs as
/// [`PoseSource::FlowEssential`]).
pub struct LearnedOdometry {
    estimator: Estimator,
    cfg: LearnedConfig,
    reference: Option<Reference>,
    last: Option<PairEstimate>,
}

impl std::fmt::Debug for LearnedOdometry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LearnedOdometry")
            .field("cfg", &self.cfg)
            .field("estimator", &self.estimator)
            .finish()
    }
}

/// The network of `cfg` (its weights, or the embedded `tiny` ones) on the CPU, with its
/// iterations, input size and threads.
fn estimator(cfg: &LearnedConfig) -> Result<Estimator, OdometryError> {
    let threads = cfg
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    network(cfg)?
        .with_threads(threads)
        .map_err(|e| net_err(FrameIndex(0), e))
}

/// [`estimator`] without a pool of its own: it runs on the caller's.
fn network(cfg: &LearnedConfig) -> Result<Estimator, OdometryError> {
    let dev = Device::Cpu;
    let net = match &cfg.weights {
        Some(p) => crate::heads::DualTaskNet::load(p, None, &dev),
        None => crate::heads::DualTaskNet::from_safetensors_bytes(
            TINY_WEIGHTS,
            Path::new(EMBEDDED_NAME),
            None,
            &dev,
        ),
    }
    .map_err(|e| net_err(FrameIndex(0), e))?;
    let mut est = Estimator::new(net, &dev);
    if let Some(i) = cfg.iters {
        est = est.with_iters(i);
    }
    if let Some([w, h]) = cfg.input_size {
        est = est
            .with_input_size(w, h)
            .map_err(|e| net_err(FrameIndex(0), e))?;
    }
    Ok(est)
}

/// The backend that `learned.pose_source` names: [`LearnedOdometry`] for
/// [`PoseSource::Head`] and [`PoseSource::FlowEssential`], [`GeometricOdometry`] with `geometric`
/// and a [`NetworkFlowPrior`] for [`PoseSource::GuidedTracks`] (its ground-truth scale is set
/// when either configuration asks for it).
///
/// # Errors
/// [`OdometryError::Network`] (index 0) when the network cannot be loaded.
pub fn learned_odometry(
    learned: LearnedConfig,
    geometric: GeometricConfig,
) -> Result<Box<dyn Odometry>, OdometryError> {
    Ok(match learned.pose_source {
        PoseSource::GuidedTracks => {
            let prior = NetworkFlowPrior::new(&learned)?;
            let geometric = GeometricConfig {
                ground_truth_scale: geometric.ground_truth_scale || learned.ground_truth_scale,
                ..geometric
            };
            Box::new(GeometricOdometry::new(geometric).with_flow_prior(Box::new(prior)))
        }
        PoseSource::Head | PoseSource::FlowEssential => Box::new(LearnedOdometry::new(learned)?),
    })
}

/// The network's flow from the previous frame into the current one, as the LK seeds of
/// [`GeometricOdometry`](super::GeometricOdometry) ([`PoseSource::GuidedTracks`]). Each frame
/// goes through the encoder once, and the pose and place heads do not run
/// ([`Estimator::flow_encoded`]).
///
/// The network runs on [`LearnedConfig::workers`] threads of its own, one frame per thread.
/// Frames announced with [`FlowPrior::prefetch`](super::FlowPrior::prefetch) (by [`Odometry::prefetch`] and
/// `Slam::prefetch`, e.g. `flowloop run` reading its source ahead) start as soon as they are
/// announced, so the flow of the next frames is computed while the current one is tracked, and
/// several frames are encoded and matched at once. A frame that was not announced is computed
/// when it is tracked; the flow is the same either way.
pub struct NetworkFlowPrior {
    /// Jobs for the workers (`None` once dropped, which ends them).
    jobs: Option<mpsc::Sender<Job>>,
    workers: Vec<std::thread::JoinHandle<()>>,
    /// Announced frames in order: index, their encoding's slot and the flow's receiver.
    pending: VecDeque<(FrameIndex, Arc<EncodedSlot>, mpsc::Receiver<FlowResult>)>,
    /// The slot of the last frame sent to the workers: the next job's first frame.
    tail: Option<Arc<EncodedSlot>>,
    /// The index and slot of the last frame whose flow was returned.
    served: Option<(FrameIndex, Arc<EncodedSlot>)>,
}

/// Announced frames queued per worker at most; later announcements are ignored (a frame
/// beyond the queue is computed when it is tracked).
const ANNOUNCED_PER_WORKER: usize = 2;

/// The flow of a job (`None` for a first frame), or the error text naming the stage.
type FlowResult = Result<Option<FlowField>, String>;

/// One frame for the workers: encode it and match it against the previous frame's encoding.
struct Job {
    frame: Frame,
    slot: Arc<EncodedSlot>,
    previous: Option<Arc<EncodedSlot>>,
    reply: mpsc::Sender<FlowResult>,
}

/// A frame's encoding, filled by the worker that encodes it and awaited by the worker that
/// matches the next frame against it.
#[derive(Default)]
struct EncodedSlot {
    value: Mutex<Option<Result<Arc<EncodedFrame>, String>>>,
    ready: Condvar,
}

impl EncodedSlot {
    fn set(&self, value: Result<Arc<EncodedFrame>, String>) {
        let mut v = self
            .value
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if v.is_none() {
            *v = Some(value);
        }
        self.ready.notify_all();
    }

    fn wait(&self) -> Result<Arc<EncodedFrame>, String> {
        let mut v = self
            .value
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        loop {
            if let Some(r) = v.as_ref() {
                return r.clone();
            }
            v = self
                .ready
                .wait(v)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }
}

/// Fills a job's slot with an error if the job ends without filling it (a panic), so that the
/// job waiting for it does not wait forever.
struct SlotGuard(Arc<EncodedSlot>);

impl Drop for SlotGuard {
    fn drop(&mut self) {
        self.0.set(Err("the encoding thread panicked".into()));
    }
}

impl std::fmt::Debug for NetworkFlowPrior {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetworkFlowPrior")
            .field("workers", &self.workers.len())
            .field("pending", &self.pending.len())
            .finish()
    }
}

impl NetworkFlowPrior {
    /// The prior of `cfg`'s network (`weights`, `iters`, `input_size`, `workers` and
    /// `threads`; the other fields are the pose's, not the flow's).
    ///
    /// # Errors
    /// [`OdometryError::Network`] (index 0) for unreadable or mismatched weights, an invalid
    /// input size or a thread that cannot be started.
    pub fn new(cfg: &LearnedConfig) -> Result<Self, OdometryError> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let workers = cfg.workers.unwrap_or(cores).max(1);
        // Each worker runs its frames on a pool of its own (the `tiny` network's operations
        // are too small to gain from threads inside one frame).
        let estimator = Arc::new(network(cfg)?);
        Self::with_workers(estimator, workers, cfg.threads.unwrap_or(1))
    }

    /// The prior of an existing estimator, on `workers` threads each running the network on a
    /// pool of `threads` threads (the estimator's own pool, if it has one, is used instead).
    ///
    /// # Errors
    /// [`OdometryError::Network`] (index 0) when a thread cannot be started.
    pub fn from_estimator(
        estimator: Estimator,
        workers: usize,
        threads: usize,
    ) -> Result<Self, OdometryError> {
        Self::with_workers(Arc::new(estimator), workers.max(1), threads)
    }

    fn with_workers(
        estimator: Arc<Estimator>,
        workers: usize,
        threads: usize,
    ) -> Result<Self, OdometryError> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let spawn_err = |e: &dyn std::fmt::Display| OdometryError::Network {
            index: FrameIndex(0),
            message: format!("cannot start the flow prior's threads: {e}"),
        };
        let mut handles = Vec::with_capacity(workers);
        for i in 0..workers {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .thread_name(move |t| format!("flow-prior-{i}.{t}"))
                .build()
                .map_err(|e| spawn_err(&e))?;
            let (est, rx) = (Arc::clone(&estimator), Arc::clone(&rx));
            let handle = std::thread::Builder::new()
                .name(format!("flow-prior-{i}"))
                .spawn(move || work(&est, &pool, &rx))
                .map_err(|e| spawn_err(&e))?;
            handles.push(handle);
        }
        Ok(Self {
            jobs: Some(tx),
            workers: handles,
            pending: VecDeque::new(),
            tail: None,
            served: None,
        })
    }

    /// Sends `frame` to the workers after the last frame sent, and queues its result.
    fn submit(&mut self, frame: &Frame) -> Result<(), OdometryError> {
        let slot = Arc::new(EncodedSlot::default());
        let (reply, result) = mpsc::channel();
        let job = Job {
            frame: frame.clone(),
            slot: Arc::clone(&slot),
            previous: self.tail.replace(Arc::clone(&slot)),
            reply,
        };
        let sent = self.jobs.as_ref().is_some_and(|j| j.send(job).is_ok());
        if !sent {
            return Err(net_err(
                frame.index,
                "the flow prior's threads have stopped",
            ));
        }
        self.pending.push_back((frame.index, slot, result));
        Ok(())
    }
}

/// A worker: takes the next job, encodes its frame and matches it against the previous one.
fn work(est: &Estimator, pool: &rayon::ThreadPool, jobs: &Mutex<mpsc::Receiver<Job>>) {
    loop {
        let job = {
            let Ok(rx) = jobs.lock() else { return };
            match rx.recv() {
                Ok(job) => job,
                Err(_) => return,
            }
        };
        let Job {
            frame,
            slot,
            previous,
            reply,
        } = job;
        let guard = SlotGuard(slot);
        let result = pool.install(|| {
            let (image, camera) = network_input(est, &frame);
            let encoded = est
                .encode(&image, &camera)
                .map(Arc::new)
                .map_err(|e| format!("encoder: {e}"));
            guard.0.set(encoded.clone());
            let Some(previous) = previous else {
                return encoded.map(|_| None);
            };
            let a = previous
                .wait()
                .map_err(|e| format!("previous frame: {e}"))?;
            let b = encoded?;
            est.flow_encoded(&a, &b)
                .map(Some)
                .map_err(|e| format!("flow: {e}"))
        });
        drop(guard);
        // The receiver is gone when the frame's result is no longer wanted.
        let _ = reply.send(result);
    }
}

/// `frame` as the network's RGB input with its camera: resized to the estimator's input size,
/// if it has one, before a grey frame is expanded to RGB (the same pixels as resizing the
/// expanded image, at a third of the work). The flow then comes at the input size, which the
/// geometric backend reads at its frame's pixels; resampling it to the frame would cost more
/// than the few thousand points it is read at.
fn network_input(est: &Estimator, frame: &Frame) -> (image::RgbImage, PinholeIntrinsics) {
    use image::imageops::{FilterType, resize};
    let size = (frame.image.width(), frame.image.height());
    match est.input_size() {
        Some((w, h)) if (w, h) != size => {
            let image = match &frame.image {
                FrameImage::Gray(g) => {
                    image::DynamicImage::ImageLuma8(resize(g, w, h, FilterType::Triangle)).to_rgb8()
                }
                FrameImage::Rgb(c) => resize(c, w, h, FilterType::Triangle),
            };
            (image, frame.intrinsics.resized(w, h))
        }
        _ => (frame.image.to_rgb(), frame.intrinsics),
    }
}

impl Drop for NetworkFlowPrior {
    fn drop(&mut self) {
        self.jobs = None;
        self.pending.clear();
        for h in self.workers.drain(..) {
            let _ = h.join();
        }
    }
}

impl super::FlowPrior for NetworkFlowPrior {
    fn flow_from_previous(&mut self, frame: &Frame) -> Result<Option<FlowField>, OdometryError> {
        if self.pending.front().is_none_or(|p| p.0 != frame.index) {
            // Not announced, or out of the announced order: what was announced is dropped,
            // and the frame is matched against the last frame returned.
            self.pending.clear();
            self.tail = self.served.as_ref().map(|s| Arc::clone(&s.1));
            self.submit(frame)?;
        }
        let Some((_, slot, result)) = self.pending.pop_front() else {
            return Err(net_err(frame.index, "no flow was queued for the frame"));
        };
        self.served = Some((frame.index, slot));
        match result.recv() {
            Ok(flow) => flow.map_err(|e| net_err(frame.index, e)),
            Err(_) => Err(net_err(frame.index, "a flow prior thread panicked")),
        }
    }

    fn prefetch(&mut self, frame: &Frame) {
        let last = self
            .pending
            .back()
            .map(|p| p.0)
            .or(self.served.as_ref().map(|s| s.0));
        let ordered = last.is_none_or(|i| frame.index > i);
        if ordered && self.pending.len() < ANNOUNCED_PER_WORKER * self.workers.len() {
            // A failure to send is reported when the frame is tracked.
            let _ = self.submit(frame);
        }
    }

    fn lookahead(&self) -> usize {
        self.workers.len()
    }
}

fn net_err(index: FrameIndex, e: impl std::fmt::Display) -> OdometryError {
    OdometryError::Network {
        index,
        message: e.to_string(),
    }
}

/// Median of the flow magnitudes (0 for an empty field).
fn median_magnitude(f: &FlowField) -> f64 {
    let mut m: Vec<f64> = f
        .data
        .chunks_exact(2)
        .map(|uv| f64::from(uv[0]).hypot(f64::from(uv[1])))
        .filter(|v| v.is_finite())
        .collect();
    if m.is_empty() {
        return 0.0;
    }
    let mid = m.len() / 2;
    m.select_nth_unstable_by(mid, f64::total_cmp);
    m[mid]
}

/// Grid samples `x_ref <-> x_ref + f(x_ref)` of a flow field (pixel centres at integer
/// coordinates), skipping targets outside the image.
pub fn flow_correspondences(f: &FlowField, stride: usize) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let s = stride.max(1);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let half = s / 2;
    for y in (half..f.height).step_by(s) {
        for x in (half..f.width).step_by(s) {
            let i = 2 * (y * f.width + x);
            let (u, v) = (f64::from(f.data[i]), f64::from(f.data[i + 1]));
            let (x1, y1) = (x as f64 + u, y as f64 + v);
            if u.is_finite()
                && v.is_finite()
                && x1 >= 0.0
                && y1 >= 0.0
                && x1 <= (f.width - 1) as f64
                && y1 <= (f.height - 1) as f64
            {
                a.push([x as f64, y as f64]);
                b.push([x1, y1]);
            }
        }
    }
    (a, b)
}

impl LearnedOdometry {
    /// Builds the backend: loads `cfg.weights` (or the embedded `tiny` weights) on the CPU.
    ///
    /// # Errors
    /// [`OdometryError::Network`] (index 0) for unreadable or mismatched weights or an invalid
    /// input size.
    pub fn new(cfg: LearnedConfig) -> Result<Self, OdometryError> {
        Ok(Self::from_estimator(estimator(&cfg)?, cfg))
    }

    /// The backend around an existing estimator (`cfg.weights`, `iters`, `input_size` and
    /// `threads` are then ignored: the estimator's own settings apply).
    pub fn from_estimator(estimator: Estimator, cfg: LearnedConfig) -> Self {
        Self {
            estimator,
            cfg,
            reference: None,
            last: None,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &LearnedConfig {
        &self.cfg
    }

    /// The network's full output for the last tracked frame (flow, head motion, descriptor of
    /// the reference frame).
    pub fn last_pair(&self) -> Option<&PairEstimate> {
        self.last.as_ref()
    }

    fn information(&self, scale: ScaleSource) -> Mat6 {
        let rot = 1.0 / self.cfg.rotation_sigma.max(1e-9).powi(2);
        let trans = match scale {
            ScaleSource::None => 1e-3,
            ScaleSource::ConstantSpeed => 1.0,
            _ => 1.0 / self.cfg.translation_sigma.max(1e-9).powi(2),
        };
        Mat6::from_diagonal(&Vec6::new(trans, trans, trans, rot, rot, rot))
    }

    /// The motion `ref_from_cur` (unit translation) and the RANSAC inlier count.
    fn unit_motion(
        &self,
        pair: &PairEstimate,
        k: &PinholeIntrinsics,
        index: FrameIndex,
    ) -> (Se3, usize, Vec<Correspondence>) {
        if self.cfg.pose_source == PoseSource::Head {
            return (pair.cam0_from_cam1, 0, Vec::new());
        }
        let (x0, x1) = flow_correspondences(&pair.flow, self.cfg.sample_stride);
        let params = TwoViewParams {
            threshold_px: self.cfg.ransac_threshold_px,
            max_iterations: self.cfg.ransac_iterations,
            min_inliers: self.cfg.min_inliers,
            seed: self.cfg.seed ^ index.get() as u64,
            triangulate: true,
        };
        match relative_pose_5pt(&x0, &x1, k, k, &params) {
            Ok(tv) => {
                let corr = x0
                    .iter()
                    .zip(&x1)
                    .zip(&tv.inliers)
                    .map(|((a, b), &inlier)| Correspondence {
                        reference: [a[0] as f32, a[1] as f32],
                        current: [b[0] as f32, b[1] as f32],
                        inlier,
                    })
                    .collect();
                (tv.cam2_from_cam1.inverse(), tv.inlier_count(), corr)
            }
            Err(_) => (pair.cam0_from_cam1, 0, Vec::new()),
        }
    }
}

impl Odometry for LearnedOdometry {
    fn name(&self) -> &'static str {
        "learned"
    }

    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        let k = frame.intrinsics;
        let image = frame.image.to_rgb();
        let Some(reference) = self.reference.as_ref() else {
            let encoded = self
                .estimator
                .encode(&image, &k)
                .map_err(|e| net_err(frame.index, e))?;
            self.reference = Some(Reference {
                index: frame.index,
                encoded,
                intrinsics: k,
                world_from_cam_gt: frame.world_from_cam,
            });
            return Ok(None);
        };
        let k0 = reference.intrinsics;
        if (k0.width, k0.height) != (k.width, k.height) || image.dimensions() != (k.width, k.height)
        {
            return Err(OdometryError::BadFrame {
                index: frame.index,
                message: format!(
                    "image {}x{} (camera {}x{}) does not match the reference's {}x{}",
                    image.width(),
                    image.height(),
                    k.width,
                    k.height,
                    k0.width,
                    k0.height
                ),
            });
        }
        let encoded = self
            .estimator
            .encode(&image, &k)
            .map_err(|e| net_err(frame.index, e))?;
        let pair = self
            .estimator
            .estimate_encoded(&reference.encoded, &encoded)
            .map_err(|e| net_err(frame.index, e))?;
        let parallax = median_magnitude(&pair.flow);
        let ref_index = reference.index;
        if parallax < self.cfg.min_parallax_px {
            let est = OdometryEstimate {
                reference: ref_index,
                ref_from_cur: Se3::identity(),
                information: self.information(ScaleSource::None),
                scale: ScaleSource::None,
                parallax_px: parallax,
                inliers: 0,
                new_reference: false,
                flow: Some(pair.flow.clone()),
                correspondences: Vec::new(),
            };
            self.last = Some(pair);
            return Ok(Some(est));
        }
        let (unit, inliers, correspondences) = self.unit_motion(&pair, &k0, frame.index);
        let gt_step = match (reference.world_from_cam_gt, frame.world_from_cam) {
            (Some(a), Some(b)) if self.cfg.ground_truth_scale => {
                Some((a.inverse() * b).translation.norm())
            }
            _ => None,
        };
        let (step, scale) = match gt_step {
            Some(s) => (s, ScaleSource::GroundTruth),
            None => (1.0, ScaleSource::ConstantSpeed),
        };
        let t = unit.translation;
        let t = if t.norm() > 1e-12 { t / t.norm() } else { t };
        let ref_from_cur = Se3::new(unit.rotation, t * step);
        let est = OdometryEstimate {
            reference: ref_index,
            ref_from_cur,
            information: self.information(scale),
            scale,
            parallax_px: parallax,
            inliers,
            new_reference: true,
            flow: Some(pair.flow.clone()),
            correspondences,
        };
        self.last = Some(pair);
        self.reference = Some(Reference {
            index: frame.index,
            encoded,
            intrinsics: k,
            world_from_cam_gt: frame.world_from_cam,
        });
        Ok(Some(est))
    }
}
