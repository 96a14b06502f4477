//! Error statistics, APE, RPE (evo semantics) and KITTI segment drift (KITTI devkit semantics).
//!
//! # Statistics
//! For errors `e_1 … e_n`: `rmse = √(Σe²/n)`, `sse = Σe²`, `mean`, `median` (mean of the two middle
//! values for even `n`), `std` (population, `ddof = 0`), `min`, `max` — numpy's definitions, as evo
//! reports them.
//!
//! # APE (translation part)
//! `e_i = ‖p_est,i − p_ref,i‖` after alignment.
//!
//! # RPE
//! For a pair `(i, j)`: `Q = ref_i⁻¹ ref_j`, `P = est_i⁻¹ est_j`, `E = Q⁻¹ P` (inverses as
//! `[Rᵀ | −Rᵀt]`). Translation part `‖t_E‖`; rotation angle `|log R_E|`; point distance
//! `| ‖p_ref,j − p_ref,i‖ − ‖p_est,j − p_est,i‖ |`.
//!
//! Pairs (evo's `id_pairs_from_delta`), computed on the **estimate** after alignment (evo's default;
//! `pairs_from_reference` uses the reference, like evo's `--pairs_from_reference`):
//! - frames, consecutive: `(0, δ), (δ, 2δ), …`; all pairs: `(i, i + δ)` for every `i`;
//! - metres, consecutive: walk the path summing step lengths; each time the sum reaches `δ` the pose
//!   becomes the end of a pair and the start of the next, and the sum restarts at 0;
//! - metres, all pairs: for every `i`, the `j > i` whose path distance from `i` is closest to `δ`
//!   (first on ties), kept if within `rel_delta_tol · δ`. evo scans all `j` (O(n²)); the cumulative
//!   distance is non-decreasing, so a binary search finds the same `j` in O(log n).
//!
//! # KITTI segment drift
//! The devkit's `calcSequenceErrors`: distances along the **ground truth**; for every first frame
//! `f = 0, 10, 20, …` and every length `L ∈ {100, …, 800}` m, the last frame is the first `l` with
//! `d_l > d_f + L` (found by binary search; segments running past the end are skipped). With
//! `E = (est_f⁻¹ est_l)⁻¹ (gt_f⁻¹ gt_l)`: `t_err = ‖t_E‖ / L` and `r_err = angle(R_E) / L`.
//! Reported as the means over all segments: `t_rel = 100 · mean(t_err)` (%) and
//! `r_rel = 100 · (180/π) · mean(r_err)` (deg/100 m).
//!
//! The devkit takes the angle as `acos(clamp((tr R_E − 1)/2, −1, 1))`. On raw KITTI matrices, whose
//! rotation blocks are orthonormal only to about 1e-7, that formula turns the 1e-7 error of the trace
//! into an angle error of about `1e-7 / θ` (0.1 % of `r_rel` on `KITTI_00_ORB.txt`), so this module
//! uses [`rotation_angle`] (`atan2` of the antisymmetric part and the trace), which is insensitive to
//! it and equals the devkit's angle for exact rotations.

use super::EvalError;
use super::io::PoseSeries;
use flowloop_geometry::{Mat3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Summary statistics of an error sequence (numpy definitions, as evo prints them).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Root mean square.
    pub rmse: f64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// Population standard deviation.
    pub std: f64,
    /// Smallest error.
    pub min: f64,
    /// Largest error.
    pub max: f64,
    /// Sum of squares.
    pub sse: f64,
    /// Number of errors (pose pairs).
    pub pairs: usize,
}

impl Stats {
    /// Statistics of `errors`; `None` if it is empty.
    pub fn from_errors(errors: &[f64]) -> Option<Self> {
        if errors.is_empty() {
            return None;
        }
        let n = errors.len() as f64;
        let sum: f64 = errors.iter().sum();
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let mean = sum / n;
        let var = errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_unstable_by(f64::total_cmp);
        let m = sorted.len() / 2;
        let median = if sorted.len() % 2 == 1 {
            sorted[m]
        } else {
            0.5 * (sorted[m - 1] + sorted[m])
        };
        Some(Self {
            rmse: (sse / n).sqrt(),
            mean,
            median,
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            sse,
            pairs: errors.len(),
        })
    }
}

/// Per-pose (APE) or per-pair (RPE) errors with their statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorSeries {
    /// One error per pose or pair.
    pub errors: Vec<f64>,
    /// For each error, the index of the pose it belongs to (APE: the pose; RPE: the pair's end `j`).
    pub ids: Vec<usize>,
    /// Statistics of `errors`.
    pub stats: Stats,
}

impl ErrorSeries {
    fn new(errors: Vec<f64>, ids: Vec<usize>) -> Result<Self, EvalError> {
        let stats = Stats::from_errors(&errors)
            .ok_or_else(|| EvalError::Degenerate("no errors to summarise".into()))?;
        Ok(Self { errors, ids, stats })
    }
}

fn check_paired(reference: &PoseSeries, estimate: &PoseSeries) -> Result<(), EvalError> {
    if reference.len() != estimate.len() {
        return Err(EvalError::Mismatch(format!(
            "reference has {} poses and estimate {}; pair them first (io::pair_up)",
            reference.len(),
            estimate.len()
        )));
    }
    if reference.is_empty() {
        return Err(EvalError::Degenerate("no poses to compare".into()));
    }
    Ok(())
}

/// APE, translation part: `‖p_est,i − p_ref,i‖` for paired, aligned poses.
///
/// # Errors
/// [`EvalError::Mismatch`] if the series are not paired, [`EvalError::Degenerate`] if empty.
pub fn ape_translation(
    reference: &PoseSeries,
    estimate: &PoseSeries,
) -> Result<ErrorSeries, EvalError> {
    check_paired(reference, estimate)?;
    let errors = reference
        .positions()
        .iter()
        .zip(estimate.positions())
        .map(|(r, e)| (e - r).norm())
        .collect();
    ErrorSeries::new(errors, (0..reference.len()).collect())
}

/// Unit of the RPE delta.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeltaUnit {
    /// Poses (frames).
    #[default]
    Frames,
    /// Metres travelled.
    Meters,
}

impl std::str::FromStr for DeltaUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "frames" | "f" => Ok(Self::Frames),
            "m" | "meters" | "metres" => Ok(Self::Meters),
            other => Err(format!("unknown delta unit '{other}' (frames, m)")),
        }
    }
}

/// Which quantity of the relative error pose `E` RPE reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RpeRelation {
    /// `‖t_E‖` (metres), evo `-r trans_part` (the default).
    #[default]
    Translation,
    /// Rotation angle of `R_E` in degrees, evo `-r angle_deg`.
    AngleDeg,
    /// Rotation angle of `R_E` in radians, evo `-r angle_rad`.
    AngleRad,
    /// Difference of the travelled straight-line distances, evo `-r point_distance` (uses no
    /// rotation at all).
    PointDistance,
}

impl std::str::FromStr for RpeRelation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "trans" | "trans_part" | "translation" => Ok(Self::Translation),
            "angle_deg" | "deg" => Ok(Self::AngleDeg),
            "angle_rad" | "rad" => Ok(Self::AngleRad),
            "point_distance" => Ok(Self::PointDistance),
            other => Err(format!(
                "unknown RPE relation '{other}' (trans, angle_deg, angle_rad, point_distance)"
            )),
        }
    }
}

/// RPE options, defaulting to evo's (`--delta 1 --delta_unit f`, consecutive pairs, pairs from
/// the estimate, `--delta_tol 0.1`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RpeOptions {
    /// The delta between the poses of a pair.
    pub delta: f64,
    /// Its unit.
    pub unit: DeltaUnit,
    /// The reported quantity.
    pub relation: RpeRelation,
    /// Every start pose instead of consecutive, non-overlapping pairs.
    pub all_pairs: bool,
    /// Choose pairs along the reference path instead of the (aligned) estimate.
    pub pairs_from_reference: bool,
    /// Relative tolerance on the delta in metres for `all_pairs` (evo `--delta_tol`).
    pub rel_delta_tol: f64,
}

impl Default for RpeOptions {
    fn default() -> Self {
        Self {
            delta: 1.0,
            unit: DeltaUnit::Frames,
            relation: RpeRelation::Translation,
            all_pairs: false,
            pairs_from_reference: false,
            rel_delta_tol: 0.1,
        }
    }
}

/// The index pairs evo's `id_pairs_from_delta` selects on `positions` (see the module docs).
///
/// # Errors
/// [`EvalError::InvalidOption`] for a negative or (in frames) non-integer or zero delta.
pub fn rpe_pairs(
    positions: &[Vec3],
    delta: f64,
    unit: DeltaUnit,
    rel_tol: f64,
    all_pairs: bool,
) -> Result<Vec<(usize, usize)>, EvalError> {
    if !(delta.is_finite() && delta >= 0.0) {
        return Err(EvalError::InvalidOption(format!(
            "delta must be a non-negative number, got {delta}"
        )));
    }
    let n = positions.len();
    match unit {
        DeltaUnit::Frames => {
            if delta.fract() != 0.0 || delta < 1.0 {
                return Err(EvalError::InvalidOption(format!(
                    "delta in frames must be a positive integer, got {delta}"
                )));
            }
            let d = delta as usize;
            Ok(if all_pairs {
                (0..n.saturating_sub(d)).map(|i| (i, i + d)).collect()
            } else {
                let ids: Vec<usize> = (0..n).step_by(d).collect();
                ids.windows(2).map(|w| (w[0], w[1])).collect()
            })
        }
        DeltaUnit::Meters if all_pairs => {
            let tol = delta * rel_tol;
            let dist = cumulative(positions);
            Ok((0..n.saturating_sub(1))
                .into_par_iter()
                .filter_map(|i| {
                    let key = |j: usize| (dist[j] - dist[i]) - delta;
                    // First j > i with key(j) >= 0; keys are non-decreasing in j.
                    let tail = &dist[i + 1..];
                    let k = i + 1 + tail.partition_point(|&d| (d - dist[i]) - delta < 0.0);
                    let mut best: Option<usize> = None;
                    if k > i + 1 {
                        // The closest from below: the first index whose key equals key(k − 1).
                        let v = key(k - 1);
                        let first = i + 1 + tail.partition_point(|&d| (d - dist[i]) - delta < v);
                        best = Some(first);
                    }
                    if k < n && best.is_none_or(|b| key(k).abs() < key(b).abs()) {
                        best = Some(k);
                    }
                    best.filter(|&j| key(j).abs() <= tol).map(|j| (i, j))
                })
                .collect())
        }
        DeltaUnit::Meters => {
            let mut ids = vec![0];
            let mut current = 0.0;
            for i in 1..n {
                current += (positions[i] - positions[i - 1]).norm();
                if current >= delta {
                    ids.push(i);
                    current = 0.0;
                }
            }
            Ok(ids.windows(2).map(|w| (w[0], w[1])).collect())
        }
    }
}

fn cumulative(positions: &[Vec3]) -> Vec<f64> {
    let mut acc = 0.0;
    let mut out = Vec::with_capacity(positions.len());
    for (i, p) in positions.iter().enumerate() {
        if i > 0 {
            acc += (positions[i - 1] - p).norm();
        }
        out.push(acc);
    }
    out
}

/// `a⁻¹ b` for poses given as (rotation, translation), with `a⁻¹ = [Rᵀ | −Rᵀt]`.
#[inline]
fn relative(ra: &Mat3, ta: &Vec3, rb: &Mat3, tb: &Vec3) -> (Mat3, Vec3) {
    let rt = ra.transpose();
    (rt * rb, rt * (tb - ta))
}

/// Rotation angle of a (near-)rotation matrix in radians, accurate at all angles:
/// `atan2(‖vee(R − Rᵀ)‖ / 2, (tr R − 1) / 2)`.
pub fn rotation_angle(r: &Mat3) -> f64 {
    let s = 0.5
        * Vec3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        )
        .norm();
    let c = 0.5 * (r.trace() - 1.0);
    s.atan2(c)
}

/// RPE of paired, aligned trajectories (see the module docs).
///
/// # Errors
/// [`EvalError::InvalidOption`] for a bad delta, [`EvalError::NoPairs`] if the delta selects no
/// pair, [`EvalError::Mismatch`] if the series are not paired.
pub fn rpe(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    opts: &RpeOptions,
) -> Result<ErrorSeries, EvalError> {
    check_paired(reference, estimate)?;
    let source = if opts.pairs_from_reference {
        reference
    } else {
        estimate
    };
    let pairs = rpe_pairs(
        source.positions(),
        opts.delta,
        opts.unit,
        opts.rel_delta_tol,
        opts.all_pairs,
    )?;
    if pairs.is_empty() {
        return Err(EvalError::NoPairs {
            delta: opts.delta,
            unit: match opts.unit {
                DeltaUnit::Frames => "frames",
                DeltaUnit::Meters => "m",
            },
            poses: source.len(),
        });
    }
    let (rr, rp) = (reference.rotations(), reference.positions());
    let (er, ep) = (estimate.rotations(), estimate.positions());
    let errors: Vec<f64> = pairs
        .par_iter()
        .map(|&(i, j)| {
            let error_pose = || {
                let (qr, qt) = relative(&rr[i], &rp[i], &rr[j], &rp[j]);
                let (pr, pt) = relative(&er[i], &ep[i], &er[j], &ep[j]);
                relative(&qr, &qt, &pr, &pt)
            };
            match opts.relation {
                RpeRelation::PointDistance => {
                    ((rp[j] - rp[i]).norm() - (ep[j] - ep[i]).norm()).abs()
                }
                RpeRelation::Translation => error_pose().1.norm(),
                RpeRelation::AngleRad => rotation_angle(&error_pose().0),
                RpeRelation::AngleDeg => rotation_angle(&error_pose().0).to_degrees(),
            }
        })
        .collect();
    ErrorSeries::new(errors, pairs.iter().map(|&(_, j)| j).collect())
}

/// The KITTI benchmark's segment lengths in metres.
pub const KITTI_LENGTHS: [f64; 8] = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0];
/// The KITTI devkit's step between first frames.
pub const KITTI_STEP: usize = 10;

/// One evaluated segment.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// First frame.
    pub first: usize,
    /// Last frame (first frame more than `length` metres further along the ground truth).
    pub last: usize,
    /// Segment length in metres.
    pub length: f64,
    /// Translation error divided by the length (m/m).
    pub t_err: f64,
    /// Rotation error divided by the length (rad/m).
    pub r_err: f64,
}

/// Segment errors for every first frame `0, step, 2·step, …` and every length (see the module
/// docs). Segments are ordered by first frame, then by length as given.
///
/// # Errors
/// [`EvalError::Mismatch`] if the series are not paired, [`EvalError::InvalidOption`] for a zero
/// step.
pub fn segment_errors(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    lengths: &[f64],
    step: usize,
) -> Result<Vec<Segment>, EvalError> {
    check_paired(reference, estimate)?;
    if step == 0 {
        return Err(EvalError::InvalidOption(
            "segment step must be at least 1".into(),
        ));
    }
    let dist = reference.distances();
    let (rr, rp) = (reference.rotations(), reference.positions());
    let (er, ep) = (estimate.rotations(), estimate.positions());
    let firsts: Vec<usize> = (0..reference.len()).step_by(step).collect();
    let per_first: Vec<Vec<Segment>> = firsts
        .par_iter()
        .map(|&f| {
            lengths
                .iter()
                .filter_map(|&len| {
                    let target = dist[f] + len;
                    let l = dist.partition_point(|&d| d <= target);
                    if l >= dist.len() {
                        return None;
                    }
                    let (gr, gt) = relative(&rr[f], &rp[f], &rr[l], &rp[l]);
                    let (pr, pt) = relative(&er[f], &ep[f], &er[l], &ep[l]);
                    let (e_r, e_t) = relative(&pr, &pt, &gr, &gt);
                    Some(Segment {
                        first: f,
                        last: l,
                        length: len,
                        t_err: e_t.norm() / len,
                        r_err: rotation_angle(&e_r) / len,
                    })
                })
                .collect()
        })
        .collect();
    Ok(per_first.into_iter().flatten().collect())
}

/// Drift over the segments of one length.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LengthDrift {
    /// Segment length in metres.
    pub length: f64,
    /// Number of segments of this length.
    pub segments: usize,
    /// Mean translation error, percent of the length.
    pub t_rel_percent: f64,
    /// Mean rotation error, degrees per 100 m.
    pub r_rel_deg_per_100m: f64,
}

/// KITTI segment drift: the means over all segments, and per length.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KittiDrift {
    /// Mean translation error over all segments, percent.
    pub t_rel_percent: f64,
    /// Mean rotation error over all segments, degrees per 100 m.
    pub r_rel_deg_per_100m: f64,
    /// Number of segments.
    pub segments: usize,
    /// The same per segment length (lengths without any segment are left out).
    pub per_length: Vec<LengthDrift>,
    /// Every segment, for plots.
    pub all: Vec<Segment>,
}

fn means(segs: &[&Segment]) -> (f64, f64) {
    let n = segs.len() as f64;
    let t = segs.iter().map(|s| s.t_err).sum::<f64>() / n;
    let r = segs.iter().map(|s| s.r_err).sum::<f64>() / n;
    (t * 100.0, r.to_degrees() * 100.0)
}

/// KITTI segment drift with the benchmark's lengths and step ([`KITTI_LENGTHS`], [`KITTI_STEP`])
/// or others.
///
/// # Errors
/// [`EvalError::NoPairs`]-like [`EvalError::Degenerate`] if the ground truth is shorter than every
/// length, plus the errors of [`segment_errors`].
pub fn kitti_drift(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    lengths: &[f64],
    step: usize,
) -> Result<KittiDrift, EvalError> {
    let all = segment_errors(reference, estimate, lengths, step)?;
    if all.is_empty() {
        return Err(EvalError::Degenerate(format!(
            "the ground truth ({:.1} m) is shorter than every segment length {lengths:?}",
            reference.path_length()
        )));
    }
    let refs: Vec<&Segment> = all.iter().collect();
    let (t_rel_percent, r_rel_deg_per_100m) = means(&refs);
    let per_length = lengths
        .iter()
        .filter_map(|&len| {
            let segs: Vec<&Segment> = all.iter().filter(|s| s.length == len).collect();
            (!segs.is_empty()).then(|| {
                let (t, r) = means(&segs);
                LengthDrift {
                    length: len,
                    segments: segs.len(),
                    t_rel_percent: t,
                    r_rel_deg_per_100m: r,
                }
            })
        })
        .collect();
    Ok(KittiDrift {
        t_rel_percent,
        r_rel_deg_per_100m,
        segments: all.len(),
        per_length,
        all,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn stats_match_numpy_definitions() {
        let s = Stats::from_errors(&[3.0, 1.0, 4.0, 1.0, 5.0, 9.0]).unwrap();
        assert_eq!(s.pairs, 6);
        assert_eq!(s.median, 3.5);
        assert_eq!((s.min, s.max), (1.0, 9.0));
        assert_relative_eq!(s.mean, 23.0 / 6.0, epsilon = 1e-15);
        assert_relative_eq!(s.sse, 133.0, epsilon = 1e-12);
        assert_relative_eq!(s.rmse, (133.0f64 / 6.0).sqrt(), epsilon = 1e-15);
        // python3 -c "import numpy; print(numpy.std([3,1,4,1,5,9]))" → 2.733536577809454
        assert_relative_eq!(s.std, 2.733536577809454, epsilon = 1e-14);
        assert!(Stats::from_errors(&[]).is_none());
    }

    #[test]
    fn frame_pairs_follow_evo() {
        let p: Vec<Vec3> = (0..7).map(|i| Vec3::new(i as f64, 0.0, 0.0)).collect();
        let c = rpe_pairs(&p, 3.0, DeltaUnit::Frames, 0.1, false).unwrap();
        assert_eq!(c, vec![(0, 3), (3, 6)]);
        let a = rpe_pairs(&p, 3.0, DeltaUnit::Frames, 0.1, true).unwrap();
        assert_eq!(a, vec![(0, 3), (1, 4), (2, 5), (3, 6)]);
        assert!(rpe_pairs(&p, 1.5, DeltaUnit::Frames, 0.1, false).is_err());
    }

    #[test]
    fn metre_pairs_match_a_brute_force_search() {
        // Irregular steps including zero-length ones (repeated positions).
        let steps = [
            0.4, 0.0, 0.9, 0.3, 0.0, 0.0, 1.7, 0.2, 0.8, 0.5, 1.1, 0.0, 0.6,
        ];
        let mut p = vec![Vec3::zeros()];
        for s in steps {
            let last = p[p.len() - 1];
            p.push(last + Vec3::new(s, 0.0, 0.0));
        }
        let dist = cumulative(&p);
        for delta in [0.5, 1.0, 1.3, 2.0, 3.7] {
            let tol = 0.3 * delta;
            let mut brute = Vec::new();
            for i in 0..p.len() - 1 {
                let mut best = i + 1;
                for j in i + 1..p.len() {
                    let d = ((dist[j] - dist[i]) - delta).abs();
                    if d < ((dist[best] - dist[i]) - delta).abs() {
                        best = j;
                    }
                }
                if ((dist[best] - dist[i]) - delta).abs() <= tol {
                    brute.push((i, best));
                }
            }
            let fast = rpe_pairs(&p, delta, DeltaUnit::Meters, 0.3, true).unwrap();
            assert_eq!(fast, brute, "delta {delta}");
        }
        let consecutive = rpe_pairs(&p, 1.0, DeltaUnit::Meters, 0.1, false).unwrap();
        // Path 0.4, 0.4, 1.3 (>= 1 at index 3) → restart; 0.3, 0.3, 0.3, 2.0 (index 7) → …
        assert_eq!(consecutive[0], (0, 3));
        assert_eq!(consecutive[1], (3, 7));
    }

    #[test]
    fn rotation_angle_is_accurate_for_small_and_large_angles() {
        use flowloop_geometry::Quat;
        for a in [1e-9, 1e-5, 0.3, 2.0, 3.1] {
            let r = Quat::from_axis_angle(&Vec3::y_axis(), a)
                .to_rotation_matrix()
                .into_inner();
            assert_relative_eq!(rotation_angle(&r), a, max_relative = 1e-9);
        }
    }
}
