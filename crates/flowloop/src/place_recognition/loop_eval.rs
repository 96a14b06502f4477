//! Loop closures against ground truth: precision, recall and relative-pose error.
//!
//! A pair of keyframes is a *true revisit* when their ground-truth camera centres are within
//! [`LoopTruth::max_distance`] and their optical axes within [`LoopTruth::max_angle_deg`]. An
//! accepted loop is *correct* when its pair is a true revisit. Recall counts the query keyframes
//! that have at least one earlier true revisit at least [`LoopTruth::min_gap_frames`] frames
//! before them (the loops the closer is allowed to find) and got at least one correct loop.
//!
//! The relative-pose error of a loop compares `matched_from_query` with the ground truth
//! `matched_from_query_gt = world_from_matched⁻¹ · world_from_query`: rotation angle of
//! `R_gt⁻¹ R`, and the distance between the translations with the estimate in the closer's local
//! units multiplied by `metres_per_unit` (1 when the odometry is metric, e.g. ground-truth
//! scaled). The estimated relative scale is reported as well (1 is right for a metric run).

use super::LoopClosure;
use crate::geometry::Se3;
use crate::input::FrameIndex;
use std::collections::{HashMap, HashSet};

/// What counts as a true revisit.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopTruth {
    /// Largest distance of the two camera centres, metres.
    pub max_distance: f64,
    /// Largest angle between the optical axes, degrees.
    pub max_angle_deg: f64,
    /// Smallest frame gap of a loop the closer may find.
    pub min_gap_frames: usize,
}

/// Accuracy of a set of accepted loops.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopReport {
    /// Accepted loops.
    pub accepted: usize,
    /// Accepted loops that are true revisits.
    pub correct: usize,
    /// `correct / accepted`; `None` when nothing was accepted (no precision to claim).
    pub precision: Option<f64>,
    /// Query keyframes that have a findable true revisit.
    pub findable: usize,
    /// Findable queries with at least one correct loop.
    pub found: usize,
    /// `found / findable`; `None` when nothing was findable.
    pub recall: Option<f64>,
    /// Rotation errors of the correct loops, degrees.
    pub rotation_errors_deg: Vec<f64>,
    /// Translation errors of the correct loops, metres.
    pub translation_errors_m: Vec<f64>,
    /// Estimated relative scales of the correct loops.
    pub scales: Vec<f64>,
}

impl LoopReport {
    /// Median of a list (NaN when empty).
    pub fn median(v: &[f64]) -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    }

    /// Largest value of a list (NaN when empty).
    pub fn max(v: &[f64]) -> f64 {
        v.iter().copied().fold(f64::NAN, f64::max)
    }
}

fn revisit(a: &Se3, b: &Se3, t: &LoopTruth) -> bool {
    let d = (a.translation - b.translation).norm();
    let za = a.rotation * crate::geometry::Vec3::z();
    let zb = b.rotation * crate::geometry::Vec3::z();
    let ang = za.dot(&zb).clamp(-1.0, 1.0).acos().to_degrees();
    d <= t.max_distance && ang <= t.max_angle_deg
}

/// Scores `loops` against the ground-truth poses of the keyframes (`frame index → world_from_cam`,
/// every keyframe of the run).
pub fn evaluate_loops(
    loops: &[LoopClosure],
    keyframes: &[(FrameIndex, Se3)],
    truth: &LoopTruth,
    metres_per_unit: f64,
) -> LoopReport {
    let gt: HashMap<FrameIndex, Se3> = keyframes.iter().copied().collect();
    let mut r = LoopReport {
        accepted: loops.len(),
        ..LoopReport::default()
    };
    let mut found: HashSet<FrameIndex> = HashSet::new();
    for l in loops {
        let (Some(q), Some(m)) = (gt.get(&l.query), gt.get(&l.matched)) else {
            continue;
        };
        if !revisit(q, m, truth) {
            continue;
        }
        r.correct += 1;
        found.insert(l.query);
        let rel = m.inverse() * *q;
        let est = &l.matched_from_query;
        r.rotation_errors_deg
            .push((rel.rotation.inverse() * est.rotation).angle().to_degrees());
        r.translation_errors_m
            .push((est.translation * metres_per_unit - rel.translation).norm());
        r.scales.push(est.scale);
    }
    r.precision = (r.accepted > 0).then(|| r.correct as f64 / r.accepted as f64);
    for (i, (fi, pi)) in keyframes.iter().enumerate() {
        let findable = keyframes[..i].iter().any(|(fj, pj)| {
            fi.get().saturating_sub(fj.get()) >= truth.min_gap_frames && revisit(pi, pj, truth)
        });
        if findable {
            r.findable += 1;
            if found.contains(fi) {
                r.found += 1;
            }
        }
    }
    r.recall = (r.findable > 0).then(|| r.found as f64 / r.findable as f64);
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Mat7, Quat, Sim3, Vec3};

    fn at(x: f64) -> Se3 {
        Se3::new(Quat::identity(), Vec3::new(x, 0.0, 0.0))
    }

    fn closure(query: usize, matched: usize) -> LoopClosure {
        LoopClosure {
            query: FrameIndex(query),
            matched: FrameIndex(matched),
            matched_from_query: Sim3::identity(),
            information: Mat7::identity(),
            score: 1.0,
            inliers: 100,
        }
    }

    #[test]
    fn precision_and_recall_are_none_without_loops_and_ratios_with_them() {
        let truth = LoopTruth {
            max_distance: 1.0,
            max_angle_deg: 10.0,
            min_gap_frames: 10,
        };
        // Frame 20 revisits frame 0; frame 30 is 5 m from both.
        let keyframes = [
            (FrameIndex(0), at(0.0)),
            (FrameIndex(20), at(0.5)),
            (FrameIndex(30), at(5.0)),
        ];
        let none = evaluate_loops(&[], &keyframes, &truth, 1.0);
        assert_eq!((none.accepted, none.precision), (0, None));
        assert_eq!((none.findable, none.found, none.recall), (1, 0, Some(0.0)));
        // One right loop and one wrong one.
        let r = evaluate_loops(&[closure(20, 0), closure(30, 0)], &keyframes, &truth, 1.0);
        assert_eq!((r.accepted, r.correct, r.precision), (2, 1, Some(0.5)));
        assert_eq!((r.found, r.recall), (1, Some(1.0)));
        assert!((r.translation_errors_m[0] - 0.5).abs() < 1e-12);
        // Nothing findable: no recall to claim either.
        let far = evaluate_loops(&[], &keyframes[2..], &truth, 1.0);
        assert_eq!((far.findable, far.recall), (0, None));
    }
}
