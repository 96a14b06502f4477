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
use crate::flow::FlowError;
use crate::formats::FlowField;
use crate::geometry::{Mat6, PinholeIntrinsics, Se3, Vec6};
use crate::heads::{EncodedFrame, Estimator, PairEstimate};
use crate::input::Frame;
use candle_core::Device;
use std::path::{Path, PathBuf};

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
    /// Threads of the network's own pool (`None`: one per core). On KITTI 00 at 640x192 the
    /// flow-guided backend's network takes 158 ms per frame in its own pool of 2 threads, 173
    /// ms with 1, and 200 ms in the global rayon pool that it shared with the tracking before
    /// (the same flow, bit for bit: 5.3, 4.8 and 4.3 frames/s).
    pub threads: Option<usize>,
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
    index: usize,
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
    .map_err(|e| net_err(0, e))?;
    let mut est = Estimator::new(net, &dev);
    if let Some(i) = cfg.iters {
        est = est.with_iters(i);
    }
    if let Some([w, h]) = cfg.input_size {
        est = est.with_input_size(w, h).map_err(|e| net_err(0, e))?;
    }
    let threads = cfg
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    est = est.with_threads(threads).map_err(|e| net_err(0, e))?;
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
pub struct NetworkFlowPrior {
    estimator: Estimator,
    previous: Option<EncodedFrame>,
}

impl std::fmt::Debug for NetworkFlowPrior {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetworkFlowPrior")
            .field("estimator", &self.estimator)
            .finish()
    }
}

impl NetworkFlowPrior {
    /// The prior of `cfg`'s network (`weights`, `iters`, `input_size` and `threads`; the other
    /// fields are the pose's, not the flow's).
    ///
    /// # Errors
    /// [`OdometryError::Network`] (index 0) for unreadable or mismatched weights or an invalid
    /// input size.
    pub fn new(cfg: &LearnedConfig) -> Result<Self, OdometryError> {
        Ok(Self::from_estimator(estimator(cfg)?))
    }

    /// The prior of an existing estimator.
    pub fn from_estimator(estimator: Estimator) -> Self {
        Self {
            estimator,
            previous: None,
        }
    }
}

impl super::FlowPrior for NetworkFlowPrior {
    fn flow_from_previous(&mut self, frame: &Frame) -> Result<Option<FlowField>, OdometryError> {
        let image = frame.image.to_rgb();
        let encoded = self
            .estimator
            .encode(&image, &frame.intrinsics)
            .map_err(|e| net_err(frame.index, e))?;
        let flow = match self.previous.as_ref() {
            Some(prev) => Some(
                self.estimator
                    .flow_encoded(prev, &encoded)
                    .map_err(|e| net_err(frame.index, e))?,
            ),
            None => None,
        };
        self.previous = Some(encoded);
        Ok(flow)
    }
}

fn net_err(index: usize, e: FlowError) -> OdometryError {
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
        index: usize,
    ) -> (Se3, usize, Vec<Correspondence>) {
        if self.cfg.pose_source == PoseSource::Head {
            return (pair.cam0_from_cam1, 0, Vec::new());
        }
        let (x0, x1) = flow_correspondences(&pair.flow, self.cfg.sample_stride);
        let params = TwoViewParams {
            threshold_px: self.cfg.ransac_threshold_px,
            max_iterations: self.cfg.ransac_iterations,
            min_inliers: self.cfg.min_inliers,
            seed: self.cfg.seed ^ index as u64,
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
