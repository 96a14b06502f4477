//! Trajectories as the evaluators see them, reading them from pose files, and pairing two of them
//! by timestamp (evo's `nearest_time` association) or by index.
//!
//! # Why a separate pose container
//!
//! evo computes every metric on the 3x4 matrices it read, without re-orthonormalising the KITTI
//! rotations (printed with 6–9 digits, so `RᵀR` differs from `I` by about 1e-7). Replacing them
//! with the nearest rotation moves RPE statistics by up to 5e-5 relative on `KITTI_00_ORB.txt`, which
//! is more than the 1e-5 agreement this module promises. [`PoseSeries`] therefore stores each
//! rotation as the matrix in the file (rotations read from quaternions are the matrices of the
//! normalised quaternions, exactly as evo builds them), and inverts poses with `Rᵀ`, as evo's
//! `se3_inverse` does.

use super::EvalError;
use flowloop_geometry::{Mat3, Se3, Trajectory, Vec3};
use flowloop_io::formats::{
    FormatError, PoseFormat, data_lines, parse_floats, read_euroc, read_kitti_matrices,
    read_tartanair_poses, read_tum,
};
use std::path::{Path, PathBuf};

/// evo's default maximum timestamp difference for association, in seconds (`--t_max_diff`).
pub const DEFAULT_MAX_DIFF: f64 = 0.01;

/// A sequence of `world_from_cam` poses stored as rotation matrices and positions, with optional
/// timestamps (seconds) and the file they came from.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseSeries {
    stamps: Option<Vec<f64>>,
    rotations: Vec<Mat3>,
    positions: Vec<Vec3>,
    source: Option<PathBuf>,
}

impl PoseSeries {
    /// From rotation matrices, positions and optional stamps; `None` if the lengths differ.
    pub fn new(
        rotations: Vec<Mat3>,
        positions: Vec<Vec3>,
        stamps: Option<Vec<f64>>,
    ) -> Option<Self> {
        let n = rotations.len();
        (positions.len() == n && stamps.as_ref().is_none_or(|s| s.len() == n)).then_some(Self {
            stamps,
            rotations,
            positions,
            source: None,
        })
    }

    /// From a [`Trajectory`]; its stamps are kept when `stamped` is true (a trajectory read from a
    /// format without timestamps carries the frame index as its stamp, which must not be used for
    /// association).
    pub fn from_trajectory(traj: &Trajectory, stamped: bool) -> Self {
        Self::from_poses(traj.poses(), stamped.then(|| traj.stamps().to_vec()))
    }

    /// From [`Se3`] poses and optional stamps (which must have the same length, or are dropped).
    pub fn from_poses(poses: &[Se3], stamps: Option<Vec<f64>>) -> Self {
        Self {
            stamps: stamps.filter(|s| s.len() == poses.len()),
            rotations: poses.iter().map(Se3::rotation_matrix).collect(),
            positions: poses.iter().map(|p| p.translation).collect(),
            source: None,
        }
    }

    /// Records the file the poses were read from (used in error messages).
    pub fn with_source(mut self, path: &Path) -> Self {
        self.source = Some(path.to_path_buf());
        self
    }

    /// The file the poses were read from, if any.
    pub fn source(&self) -> Option<&Path> {
        self.source.as_deref()
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True if there are no poses.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Timestamps in seconds, if the source had them.
    pub fn stamps(&self) -> Option<&[f64]> {
        self.stamps.as_deref()
    }

    /// Rotation blocks (`world_from_cam`), as read.
    pub fn rotations(&self) -> &[Mat3] {
        &self.rotations
    }

    /// Camera positions in the world frame.
    pub fn positions(&self) -> &[Vec3] {
        &self.positions
    }

    /// Mutable rotations and positions together (for alignment in place).
    pub(crate) fn parts_mut(&mut self) -> (&mut [Mat3], &mut [Vec3]) {
        (&mut self.rotations, &mut self.positions)
    }

    /// The poses at `ids`, in that order (ids may repeat); `None` if an id is out of range.
    pub fn select(&self, ids: &[usize]) -> Option<Self> {
        ids.iter()
            .all(|&i| i < self.len())
            .then(|| self.select_valid(ids))
    }

    /// [`Self::select`] for ids known to be in range (from this module's own pairing).
    fn select_valid(&self, ids: &[usize]) -> Self {
        Self {
            stamps: self
                .stamps
                .as_ref()
                .map(|s| ids.iter().map(|&i| s[i]).collect()),
            rotations: ids.iter().map(|&i| self.rotations[i]).collect(),
            positions: ids.iter().map(|&i| self.positions[i]).collect(),
            source: self.source.clone(),
        }
    }

    /// Cumulative path length at each pose, starting at 0 (evo's `accumulated_distances`).
    pub fn distances(&self) -> Vec<f64> {
        let mut acc = 0.0;
        let mut out = Vec::with_capacity(self.len());
        for (i, p) in self.positions.iter().enumerate() {
            if i > 0 {
                acc += (self.positions[i - 1] - p).norm();
            }
            out.push(acc);
        }
        out
    }

    /// Total path length in metres.
    pub fn path_length(&self) -> f64 {
        self.distances().last().copied().unwrap_or(0.0)
    }

    /// Seconds (or frame indices where there are no stamps) since the first pose, for plots.
    pub fn times_from_start(&self) -> Vec<f64> {
        match &self.stamps {
            Some(s) => s.iter().map(|t| t - s[0]).collect(),
            None => (0..self.len()).map(|i| i as f64).collect(),
        }
    }

    /// As a [`Trajectory`] (rotations re-orthonormalised to the nearest rotation; stamps are the
    /// frame indices where there are none).
    pub fn to_trajectory(&self) -> Trajectory {
        let poses: Vec<Se3> = self
            .rotations
            .iter()
            .zip(&self.positions)
            .map(|(r, p)| Se3::from_rotation_matrix(r, *p))
            .collect();
        match &self.stamps {
            Some(s) => Trajectory::from_parts(s.clone(), poses).unwrap_or_default(),
            None => Trajectory::from_poses(poses),
        }
    }
}

/// Reads a pose file in `format` (see [`flowloop_io::formats`]); TartanAir poses are converted from NED
/// to camera axes, which changes no metric of this module (all are invariant to a common change of
/// world and body axes).
///
/// # Errors
/// [`EvalError::Format`] naming the file and line of the first malformed line.
pub fn read_poses(path: &Path, format: PoseFormat) -> Result<PoseSeries, EvalError> {
    let series = match format {
        PoseFormat::Kitti => {
            let rows = read_kitti_matrices(path)?;
            let rotations = rows
                .iter()
                .map(|(_, m)| Mat3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]))
                .collect();
            let positions = rows
                .iter()
                .map(|(_, m)| Vec3::new(m[3], m[7], m[11]))
                .collect();
            PoseSeries {
                stamps: None,
                rotations,
                positions,
                source: None,
            }
        }
        PoseFormat::Tum => PoseSeries::from_trajectory(&read_tum(path)?, true),
        PoseFormat::Euroc => PoseSeries::from_trajectory(&read_euroc(path)?, true),
        PoseFormat::TartanAir => PoseSeries::from_poses(&read_tartanair_poses(path)?, None),
    };
    Ok(series.with_source(path))
}

/// Guesses a pose file's format: `.csv` is EuRoC; otherwise the number of values on the first data
/// line decides (12 KITTI, 8 TUM, 7 TartanAir).
///
/// # Errors
/// [`EvalError::Format`] for an unreadable or empty file, or a first line with another count.
pub fn detect_format(path: &Path) -> Result<PoseFormat, EvalError> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("csv"))
    {
        return Ok(PoseFormat::Euroc);
    }
    let lines = data_lines(path)?;
    let (n, line) = lines
        .first()
        .ok_or_else(|| FormatError::file(path, "no poses in file"))?;
    let v = parse_floats(path, *n, line, None)?;
    match v.len() {
        12 => Ok(PoseFormat::Kitti),
        8 => Ok(PoseFormat::Tum),
        7 => Ok(PoseFormat::TartanAir),
        k => Err(FormatError::line(
            path,
            *n,
            format!("cannot tell the pose format from {k} values (12 kitti, 8 tum, 7 tartanair); pass --format"),
        )
        .into()),
    }
}

/// How to pair the poses of two stamped trajectories.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Association {
    /// Largest accepted `|t_ref − (t_est + offset)|`, seconds (evo `--t_max_diff`, default 0.01).
    pub max_diff: f64,
    /// Added to the estimate's stamps before matching (evo `--t_offset`, default 0).
    pub offset: f64,
}

impl Default for Association {
    fn default() -> Self {
        Self {
            max_diff: DEFAULT_MAX_DIFF,
            offset: 0.0,
        }
    }
}

/// evo's `matching_time_indices`: for every stamp of `short`, the index of the closest stamp of
/// `long + offset` if it is within `max_diff`. A binary search when `long` is sorted (ties go to
/// the earlier stamp), a linear scan otherwise. Returns `(short_ids, long_ids)`.
fn matching_time_indices(
    short: &[f64],
    long: &[f64],
    max_diff: f64,
    offset: f64,
) -> (Vec<usize>, Vec<usize>) {
    let long: Vec<f64> = long.iter().map(|t| t + offset).collect();
    let (mut ids_s, mut ids_l) = (Vec::new(), Vec::new());
    if long.is_empty() {
        return (ids_s, ids_l);
    }
    let sorted = long.windows(2).all(|w| w[1] - w[0] >= 0.0);
    for (i, &t) in short.iter().enumerate() {
        if sorted {
            if t < long[0] - max_diff || t > long[long.len() - 1] + max_diff {
                continue;
            }
            // numpy.searchsorted(side="right"), clamped to the last index.
            let k = long.partition_point(|&s| s <= t).min(long.len() - 1);
            let diff_ub = long[k] - t;
            let diff_lb = if k > 0 {
                t - long[k - 1]
            } else {
                f64::INFINITY
            };
            let best = if diff_ub <= max_diff && diff_ub < diff_lb {
                k
            } else if diff_lb <= max_diff && diff_lb <= diff_ub {
                k - 1
            } else {
                continue;
            };
            ids_s.push(i);
            ids_l.push(best);
        } else {
            let mut best = 0;
            for (j, s) in long.iter().enumerate() {
                if (s - t).abs() < (long[best] - t).abs() {
                    best = j;
                }
            }
            if (long[best] - t).abs() <= max_diff {
                ids_s.push(i);
                ids_l.push(best);
            }
        }
    }
    (ids_s, ids_l)
}

/// evo's `associate_trajectories` (nearest time): every pose of the trajectory with fewer poses
/// (the estimate on a tie) is matched to the closest stamp of the other, `offset` being added to
/// the estimate's stamps. Returns `(ref_ids, est_ids)` in the order of the shorter trajectory;
/// an index of the longer one may appear twice.
pub fn associate(
    ref_stamps: &[f64],
    est_stamps: &[f64],
    assoc: &Association,
) -> (Vec<usize>, Vec<usize>) {
    if est_stamps.len() > ref_stamps.len() {
        matching_time_indices(ref_stamps, est_stamps, assoc.max_diff, assoc.offset)
    } else {
        let (est_ids, ref_ids) =
            matching_time_indices(est_stamps, ref_stamps, assoc.max_diff, -assoc.offset);
        (ref_ids, est_ids)
    }
}

fn describe(series: &PoseSeries, fallback: &str) -> String {
    series
        .source()
        .map_or_else(|| fallback.to_string(), |p| p.display().to_string())
}

/// Pairs the reference (ground truth) and the estimate: by timestamp ([`associate`]) when both have
/// stamps, by index otherwise (then both must have the same number of poses).
///
/// # Errors
/// [`EvalError::NoMatches`] if no stamps match; for unstamped input of different lengths, an error
/// naming the longer file and the line of its first pose without a counterpart.
pub fn pair_up(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    assoc: &Association,
) -> Result<(PoseSeries, PoseSeries), EvalError> {
    if let (Some(rs), Some(es)) = (reference.stamps(), estimate.stamps()) {
        let (ri, ei) = associate(rs, es, assoc);
        if ri.is_empty() {
            return Err(EvalError::NoMatches {
                reference: describe(reference, "reference"),
                estimate: describe(estimate, "estimate"),
                max_diff: assoc.max_diff,
                offset: assoc.offset,
            });
        }
        return Ok((reference.select_valid(&ri), estimate.select_valid(&ei)));
    }
    if reference.len() != estimate.len() {
        let (longer, shorter) = if reference.len() > estimate.len() {
            (reference, estimate)
        } else {
            (estimate, reference)
        };
        let message = format!(
            "pose {} has no counterpart: {} has {} poses and {} has {}, and without timestamps on \
             both sides poses are paired by index",
            shorter.len() + 1,
            describe(reference, "reference"),
            reference.len(),
            describe(estimate, "estimate"),
            estimate.len()
        );
        if let Some(path) = longer.source() {
            let lines = data_lines(path)?;
            if let Some((line, _)) = lines.get(shorter.len()) {
                return Err(FormatError::line(path, *line, message).into());
            }
        }
        return Err(EvalError::Mismatch(message));
    }
    Ok((reference.clone(), estimate.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matching_follows_evo_tie_and_window_rules() {
        let long = [0.0, 1.0, 2.0, 3.0];
        // 0.5 is equally far from 0 and 1: evo keeps the lower one (diff_lb <= diff_ub).
        let (s, l) = matching_time_indices(&[0.5, 1.004, 2.02, 3.005, -0.7], &long, 0.6, 0.0);
        assert_eq!(s, vec![0, 1, 2, 3]);
        assert_eq!(l, vec![0, 1, 2, 3]);
        let (s, l) = matching_time_indices(&[0.5, 1.004, 2.02, 3.005], &long, 0.01, 0.0);
        assert_eq!((s, l), (vec![1, 3], vec![1, 3]));
        // Offset shifts the long stamps.
        let (s, l) = matching_time_indices(&[10.0, 11.0], &long, 0.01, 10.0);
        assert_eq!((s, l), (vec![0, 1], vec![0, 1]));
        // Unsorted: linear search.
        let (s, l) = matching_time_indices(&[2.001], &[3.0, 2.0, 1.0], 0.01, 0.0);
        assert_eq!((s, l), (vec![0], vec![1]));
    }

    #[test]
    fn associate_starts_from_the_shorter_trajectory() {
        let reference = [0.0, 0.1, 0.2, 0.3, 0.4];
        let estimate = [0.101, 0.301];
        let (r, e) = associate(&reference, &estimate, &Association::default());
        assert_eq!((r, e), (vec![1, 3], vec![0, 1]));
        let (r, e) = associate(&estimate, &reference, &Association::default());
        assert_eq!((r, e), (vec![0, 1], vec![1, 3]));
    }
}
