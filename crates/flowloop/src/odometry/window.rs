//! The sliding window of [`super::GeometricOdometry`]: the last keyframes, the landmarks their
//! tracks triangulate, and a local bundle adjustment ([`super::bundle`]) after every new
//! keyframe, as ORB-SLAM's local mapping and DSO's window do.
//!
//! - A keyframe is every frame that becomes the odometry's reference. It stores the undistorted
//!   normalised position of each inlier track (by track id) and its pose `cam_from_world` in the
//!   chain's world (the first keyframe is the origin) at the chain's scale.
//! - A landmark is created for an inlier track without one from the step's two-view
//!   triangulation, and is then re-observed by the later keyframes that still track it.
//! - After the new keyframe is added, the window's poses and every landmark seen at least twice
//!   are refined together with the Huber reprojection error; the two oldest keyframes are held
//!   (they fix the gauge and the scale, so the scale of a step comes from the map instead of a
//!   per-step median ratio). Observations the solve flags as outliers are dropped.
//! - When the window holds more than `size` keyframes the oldest leaves, with the landmarks no
//!   remaining keyframe observes.

use super::bundle::{BundleParams, BundleProblem, Observation, solve};
use crate::geometry::{PinholeIntrinsics, Se3, Vec3};
use std::collections::{HashMap, VecDeque};

#[derive(Clone, Debug)]
struct Keyframe {
    cam_from_world: Se3,
    /// Track id -> undistorted normalised image point.
    obs: HashMap<u64, [f64; 2]>,
}

/// Fewest landmarks the new keyframe must observe for the window to be adjusted.
const MIN_MAP_POINTS: usize = 30;
/// Largest change of the new step's direction by the adjustment that is applied, degrees.
const MAX_DIRECTION_CHANGE_DEG: f64 = 3.0;
/// Largest factor by which the adjustment may change the new step's length.
const MAX_STEP_RATIO: f64 = 1.5;

/// The window's state.
#[derive(Clone, Debug, Default)]
pub(crate) struct Window {
    size: usize,
    keyframes: VecDeque<Keyframe>,
    landmarks: HashMap<u64, Vec3>,
    params: BundleParams,
}

/// What one keyframe update did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct WindowUpdate {
    /// `ref_from_cur` between the previous and the new keyframe after the solve.
    pub ref_from_cur: Se3,
    /// Landmarks observed by the new keyframe before the solve.
    pub map_points: usize,
    /// Observations dropped as outliers.
    pub outliers: usize,
}

/// Undistorted normalised coordinates of a pixel.
pub(crate) fn normalized(k: &PinholeIntrinsics, p: [f32; 2]) -> [f64; 2] {
    let (x, y) = k.normalized(f64::from(p[0]), f64::from(p[1]));
    [x, y]
}

impl Window {
    /// A window of at most `size` keyframes (at least 3).
    pub(crate) fn new(size: usize, huber_px: f64) -> Self {
        Self {
            size: size.max(3),
            params: BundleParams {
                huber_px,
                outlier_px: 2.0 * huber_px,
                ..BundleParams::default()
            },
            ..Self::default()
        }
    }

    /// The first keyframe: the world origin, with the tracks detected in it.
    pub(crate) fn start(&mut self, tracks: impl Iterator<Item = (u64, [f64; 2])>) {
        self.keyframes.clear();
        self.landmarks.clear();
        self.keyframes.push_back(Keyframe {
            cam_from_world: Se3::identity(),
            obs: tracks.collect(),
        });
    }

    /// Whether the window has a keyframe to attach the next one to.
    pub(crate) fn is_started(&self) -> bool {
        !self.keyframes.is_empty()
    }

    /// Adds a keyframe `cur_from_ref` (at the chain's scale) after the newest one.
    ///
    /// `inliers` are `(track id, position in the previous keyframe, position in the new one)`
    /// as normalised points; `triangulated` the step's new 3-D points in the previous
    /// keyframe's camera frame at the chain's scale, by track id. Returns the refined motion
    /// of the step.
    pub(crate) fn add(
        &mut self,
        cur_from_ref: Se3,
        inliers: &[(u64, [f64; 2], [f64; 2])],
        triangulated: &HashMap<u64, Vec3>,
        focal: [f64; 2],
    ) -> WindowUpdate {
        let Some(prev) = self.keyframes.back_mut() else {
            return WindowUpdate {
                ref_from_cur: cur_from_ref.inverse(),
                ..WindowUpdate::default()
            };
        };
        let prev_pose = prev.cam_from_world;
        let world_from_prev = prev_pose.inverse();
        let mut obs = HashMap::with_capacity(inliers.len());
        for &(id, at_prev, at_cur) in inliers {
            prev.obs.entry(id).or_insert(at_prev);
            obs.insert(id, at_cur);
        }
        let map_points = obs
            .keys()
            .filter(|id| self.landmarks.contains_key(id))
            .count();
        for (id, x_prev) in triangulated {
            if obs.contains_key(id) {
                self.landmarks
                    .entry(*id)
                    .or_insert_with(|| world_from_prev.transform_point(x_prev));
            }
        }
        self.keyframes.push_back(Keyframe {
            cam_from_world: cur_from_ref * prev_pose,
            obs,
        });
        while self.keyframes.len() > self.size {
            self.keyframes.pop_front();
        }
        let outliers = if map_points >= MIN_MAP_POINTS {
            self.adjust(focal)
        } else {
            0
        };
        self.forget_unobserved();
        let n = self.keyframes.len();
        let ref_from_cur =
            self.keyframes[n - 2].cam_from_world * self.keyframes[n - 1].cam_from_world.inverse();
        WindowUpdate {
            ref_from_cur,
            map_points,
            outliers,
        }
    }

    /// Bundle adjustment of the window; returns the number of observations dropped.
    fn adjust(&mut self, focal: [f64; 2]) -> usize {
        let n = self.keyframes.len();
        if n < 3 {
            return 0;
        }
        // Landmarks seen at least twice in the window.
        let mut count: HashMap<u64, usize> = HashMap::new();
        for kf in &self.keyframes {
            for id in kf.obs.keys() {
                if self.landmarks.contains_key(id) {
                    *count.entry(*id).or_default() += 1;
                }
            }
        }
        let mut ids: Vec<u64> = count
            .into_iter()
            .filter(|&(_, c)| c >= 2)
            .map(|(id, _)| id)
            .collect();
        ids.sort_unstable();
        let index: HashMap<u64, usize> = ids.iter().enumerate().map(|(i, id)| (*id, i)).collect();
        let mut observations = Vec::new();
        let mut keys = Vec::new();
        for (k, kf) in self.keyframes.iter().enumerate() {
            let mut obs: Vec<(&u64, &[f64; 2])> = kf.obs.iter().collect();
            obs.sort_unstable_by_key(|(id, _)| **id);
            for (id, m) in obs {
                if let Some(&j) = index.get(id) {
                    observations.push(Observation {
                        keyframe: k,
                        point: j,
                        normalized: *m,
                    });
                    keys.push((k, *id));
                }
            }
        }
        if observations.is_empty() {
            return 0;
        }
        let mut pb = BundleProblem {
            poses: self.keyframes.iter().map(|k| k.cam_from_world).collect(),
            fixed: (0..n).map(|i| i < 2).collect(),
            points: ids.iter().map(|id| self.landmarks[id]).collect(),
            observations,
            focal,
        };
        let report = solve(&mut pb, &self.params);
        if !(report.final_cost.is_finite() && report.final_cost <= report.initial_cost) {
            return 0;
        }
        // The new keyframe's step must stay close to the two-view estimate, whose rotation and
        // direction are accurate: a solve that turns it or changes its length a lot comes from
        // a badly conditioned window (few, far landmarks), and is not applied.
        let step = |poses: &[Se3]| poses[n - 2] * poses[n - 1].inverse();
        let initial: Vec<Se3> = self.keyframes.iter().map(|k| k.cam_from_world).collect();
        let (a, b) = (step(&initial).translation, step(&pb.poses).translation);
        let ratio = b.norm() / a.norm().max(1e-12);
        if a.angle(&b).to_degrees() > MAX_DIRECTION_CHANGE_DEG
            || !(1.0 / MAX_STEP_RATIO..=MAX_STEP_RATIO).contains(&ratio)
        {
            return 0;
        }
        for (kf, pose) in self.keyframes.iter_mut().zip(&pb.poses) {
            kf.cam_from_world = *pose;
        }
        for (id, x) in ids.iter().zip(&pb.points) {
            self.landmarks.insert(*id, *x);
        }
        let mut dropped = 0;
        for ((k, id), out) in keys.iter().zip(&report.outliers) {
            if *out {
                self.keyframes[*k].obs.remove(id);
                dropped += 1;
            }
        }
        dropped
    }

    /// Scales the window's world (keyframe positions and landmarks) by `factor` about its
    /// origin: every reprojection stays the same, and the next steps measured against the map
    /// are `factor` times longer.
    pub(crate) fn rescale(&mut self, factor: f64) {
        for kf in &mut self.keyframes {
            kf.cam_from_world.translation *= factor;
        }
        for x in self.landmarks.values_mut() {
            *x *= factor;
        }
    }

    fn forget_unobserved(&mut self) {
        let kfs = &self.keyframes;
        self.landmarks
            .retain(|id, _| kfs.iter().any(|k| k.obs.contains_key(id)));
    }
}
