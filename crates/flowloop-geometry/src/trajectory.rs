//! A timestamped sequence of `world_from_cam` poses.

use super::{Se3, Vec3};
use serde::{Deserialize, Serialize};

/// A trajectory: `poses[i]` is `world_from_cam` at time `stamps[i]` (seconds).
///
/// The two vectors always have equal length; use [`Trajectory::push`] to grow it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    stamps: Vec<f64>,
    poses: Vec<Se3>,
}

impl Trajectory {
    /// An empty trajectory.
    pub fn new() -> Self {
        Self::default()
    }

    /// From stamps and poses; `None` if their lengths differ.
    pub fn from_parts(stamps: Vec<f64>, poses: Vec<Se3>) -> Option<Self> {
        (stamps.len() == poses.len()).then_some(Self { stamps, poses })
    }

    /// From poses at unit spacing (stamp = index), for formats without timestamps (KITTI).
    pub fn from_poses(poses: Vec<Se3>) -> Self {
        Self {
            stamps: (0..poses.len()).map(|i| i as f64).collect(),
            poses,
        }
    }

    /// Appends a pose.
    pub fn push(&mut self, stamp: f64, world_from_cam: Se3) {
        self.stamps.push(stamp);
        self.poses.push(world_from_cam);
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True if there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Timestamps in seconds.
    pub fn stamps(&self) -> &[f64] {
        &self.stamps
    }

    /// The `world_from_cam` poses.
    pub fn poses(&self) -> &[Se3] {
        &self.poses
    }

    /// Mutable access to the poses (for alignment in place).
    pub fn poses_mut(&mut self) -> &mut [Se3] {
        &mut self.poses
    }

    /// Camera centres in the world frame.
    pub fn positions(&self) -> Vec<Vec3> {
        self.poses.iter().map(|p| p.translation).collect()
    }

    /// Cumulative path length at each pose (metres), starting at 0.
    pub fn distances(&self) -> Vec<f64> {
        let mut acc = 0.0;
        let mut out = Vec::with_capacity(self.len());
        for (i, p) in self.poses.iter().enumerate() {
            if i > 0 {
                acc += (p.translation - self.poses[i - 1].translation).norm();
            }
            out.push(acc);
        }
        out
    }

    /// Total path length (metres).
    pub fn path_length(&self) -> f64 {
        self.distances().last().copied().unwrap_or(0.0)
    }

    /// Iterates over `(stamp, pose)`.
    pub fn iter(&self) -> impl Iterator<Item = (f64, &Se3)> {
        self.stamps.iter().copied().zip(self.poses.iter())
    }

    /// The same trajectory with every pose left-multiplied: `world2_from_cam = world2_from_world * pose`.
    pub fn transformed(&self, world2_from_world: &Se3) -> Self {
        Self {
            stamps: self.stamps.clone(),
            poses: self.poses.iter().map(|p| *world2_from_world * *p).collect(),
        }
    }
}
