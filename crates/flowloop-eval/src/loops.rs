//! Loop-closure evaluation against ground truth: were the accepted loops right, and were the
//! places that the run revisited closed?
//!
//! # Conventions
//! - Two frames show **the same place** when their true camera centres are at most
//!   [`LoopCriteria::max_distance_m`] apart and their optical axes (the cameras' `+z`) differ by
//!   at most [`LoopCriteria::max_angle_deg`], and they are at least
//!   [`LoopCriteria::min_frame_gap`] frames apart (nearby frames always look alike; they are not
//!   a loop).
//! - **Precision**: the fraction of the accepted loops (query, matched) whose two frames show the
//!   same place. `None` when no loop was accepted: a precision of nothing proves nothing.
//! - **Recall**: over the **true revisits**, the keyframes that show the place of some earlier
//!   keyframe, the fraction for which at least one correct loop was accepted (a loop closes the
//!   revisit of its query). `None` when the run has no revisit.
//! - A revisit that was not closed is **rejected** when retrieval proposed a keyframe of the same
//!   place and geometric verification rejected it, and **not retrieved** otherwise: the first
//!   is the verifier's miss, the second the place recognizer's.

use super::EvalError;
use flowloop_geometry::{Se3, Vec3};
use serde::{Deserialize, Serialize};

/// When two frames show the same place.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopCriteria {
    /// Largest distance between the true camera centres, in ground-truth units (metres).
    pub max_distance_m: f64,
    /// Largest angle between the true optical axes, degrees.
    pub max_angle_deg: f64,
    /// Fewest frames between the two frames.
    pub min_frame_gap: usize,
}

impl Default for LoopCriteria {
    /// 10 m, 30 degrees, 100 frames: a revisit of a street from the same direction, as a loop
    /// closer with a 60-90 degree field of view can verify it, and well after the camera left.
    fn default() -> Self {
        Self {
            max_distance_m: 10.0,
            max_angle_deg: 30.0,
            min_frame_gap: 100,
        }
    }
}

impl LoopCriteria {
    /// True if frames `a` and `b` (indices into `gt`, `world_from_cam`) show the same place.
    fn same_place(&self, gt: &[Se3], a: usize, b: usize) -> bool {
        self.same_place_poses((a, &gt[a]), (b, &gt[b]))
    }

    /// True if frames `a` and `b` (frame index, true `world_from_cam`) show the same place.
    fn same_place_poses(&self, (a, pa): (usize, &Se3), (b, pb): (usize, &Se3)) -> bool {
        if a.abs_diff(b) < self.min_frame_gap {
            return false;
        }
        let axis = |p: &Se3| p.rotation * Vec3::z();
        let cos = axis(pa).dot(&axis(pb)).clamp(-1.0, 1.0);
        (pa.translation - pb.translation).norm() <= self.max_distance_m
            && cos.acos().to_degrees() <= self.max_angle_deg
    }
}

/// What [`evaluate_loops`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopEvaluation {
    /// The criteria used.
    pub criteria: LoopCriteria,
    /// Loops accepted by the run.
    pub accepted: usize,
    /// Accepted loops whose frames show the same place.
    pub correct: usize,
    /// `correct / accepted`; `None` without accepted loops.
    pub precision: Option<f64>,
    /// Keyframes that show the place of an earlier keyframe.
    pub revisits: usize,
    /// Revisits with at least one correct accepted loop.
    pub revisits_closed: usize,
    /// `revisits_closed / revisits`; `None` without revisits.
    pub recall: Option<f64>,
    /// Revisits not closed for which verification rejected a candidate of the same place.
    pub revisits_rejected: usize,
    /// The accepted loops that were wrong, `(query, matched)` frame indices.
    pub wrong: Vec<(usize, usize)>,
}

impl std::fmt::Display for LoopEvaluation {
    /// One line: precision, recall (with the misses split into rejected and not retrieved) and
    /// the criteria.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pct =
            |x: Option<f64>| x.map_or_else(|| "n/a".to_owned(), |x| format!("{:.0} %", 100.0 * x));
        let c = &self.criteria;
        write!(
            f,
            "loops vs ground truth: precision {} ({} of {} accepted correct), recall {} ({} of {} \
             revisited keyframes closed",
            pct(self.precision),
            self.correct,
            self.accepted,
            pct(self.recall),
            self.revisits_closed,
            self.revisits,
        )?;
        let missed = self.revisits - self.revisits_closed;
        if missed > 0 {
            write!(
                f,
                "; of the {missed} missed, {} rejected by verification, {} not retrieved",
                self.revisits_rejected,
                missed - self.revisits_rejected
            )?;
        }
        write!(
            f,
            "; same place: within {} m and {} deg, at least {} frames apart)",
            c.max_distance_m, c.max_angle_deg, c.min_frame_gap
        )
    }
}

/// Precision of the accepted `loops` (`(query, matched)` frame indices) and recall over the true
/// revisits among `keyframes` (frame indices, in order), against the ground truth `gt`
/// (`world_from_cam` of every frame), by `criteria`; `rejected` are the candidates that
/// verification rejected (`(query, matched)`), which split the missed revisits (see the module
/// docs).
///
/// # Errors
/// [`EvalError::Mismatch`] if a keyframe or loop frame index is outside `gt`.
pub fn evaluate_loops(
    gt: &[Se3],
    keyframes: &[usize],
    loops: &[(usize, usize)],
    rejected: &[(usize, usize)],
    criteria: &LoopCriteria,
) -> Result<LoopEvaluation, EvalError> {
    let check = |what: &str, i: usize| {
        if i < gt.len() {
            Ok(())
        } else {
            Err(EvalError::Mismatch(format!(
                "{what} frame {i} is beyond the {} ground-truth poses",
                gt.len()
            )))
        }
    };
    for &k in keyframes {
        check("keyframe", k)?;
    }
    for &(q, m) in loops {
        check("loop query", q)?;
        check("loop match", m)?;
    }
    for &(q, m) in rejected {
        check("rejected query", q)?;
        check("rejected match", m)?;
    }
    let mut correct = 0;
    let mut wrong = Vec::new();
    for &(q, m) in loops {
        if criteria.same_place(gt, q, m) {
            correct += 1;
        } else {
            wrong.push((q, m));
        }
    }
    let mut revisits = 0;
    let mut revisits_closed = 0;
    let mut revisits_rejected = 0;
    let closes = |pairs: &[(usize, usize)], q: usize| {
        pairs
            .iter()
            .any(|&(pq, pm)| pq == q && criteria.same_place(gt, pq, pm))
    };
    for (i, &q) in keyframes.iter().enumerate() {
        if keyframes[..i]
            .iter()
            .any(|&m| criteria.same_place(gt, q, m))
        {
            revisits += 1;
            if closes(loops, q) {
                revisits_closed += 1;
            } else if closes(rejected, q) {
                revisits_rejected += 1;
            }
        }
    }
    let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
    Ok(LoopEvaluation {
        criteria: *criteria,
        accepted: loops.len(),
        correct,
        precision: ratio(correct, loops.len()),
        revisits,
        revisits_closed,
        recall: ratio(revisits_closed, revisits),
        revisits_rejected,
        wrong,
    })
}

/// [`evaluate_loops`] as a run goes, for plots of precision and recall over time: the
/// keyframes arrive in order, each with its true pose and the frames of the loops and of the
/// rejected candidates whose query it is. After each keyframe, [`Self::evaluation`] equals
/// `evaluate_loops` over the keyframes so far (at O(keyframes) per keyframe).
#[derive(Clone, Debug)]
pub struct RunningLoopEvaluation {
    criteria: LoopCriteria,
    /// Frame index and true `world_from_cam` of the keyframes so far.
    keyframes: Vec<(usize, Se3)>,
    accepted: usize,
    correct: usize,
    wrong: Vec<(usize, usize)>,
    revisits: usize,
    revisits_closed: usize,
    revisits_rejected: usize,
}

impl RunningLoopEvaluation {
    /// An empty run judged by `criteria`.
    pub fn new(criteria: LoopCriteria) -> Self {
        Self {
            criteria,
            keyframes: Vec::new(),
            accepted: 0,
            correct: 0,
            wrong: Vec::new(),
            revisits: 0,
            revisits_closed: 0,
            revisits_rejected: 0,
        }
    }

    /// Adds keyframe `frame` with its true pose `world_from_cam`, the matched frames of the
    /// loops accepted for it (`loops`) and of the candidates verification rejected for it
    /// (`rejected`).
    ///
    /// # Errors
    /// [`EvalError::Mismatch`] if frames do not increase or a matched frame is not an earlier
    /// keyframe; the evaluation is then unchanged.
    pub fn push_keyframe(
        &mut self,
        frame: usize,
        world_from_cam: Se3,
        loops: &[usize],
        rejected: &[usize],
    ) -> Result<(), EvalError> {
        if let Some(&(last, _)) = self.keyframes.last()
            && frame <= last
        {
            return Err(EvalError::Mismatch(format!(
                "keyframe {frame} does not follow keyframe {last}"
            )));
        }
        let pose_of = |m: usize| {
            self.keyframes
                .binary_search_by_key(&m, |k| k.0)
                .map(|i| &self.keyframes[i].1)
                .map_err(|_| {
                    EvalError::Mismatch(format!(
                        "frame {m}, matched by keyframe {frame}, is not an earlier keyframe"
                    ))
                })
        };
        let same = |m: usize| -> Result<bool, EvalError> {
            Ok(self
                .criteria
                .same_place_poses((frame, &world_from_cam), (m, pose_of(m)?)))
        };
        let loops_right: Vec<bool> = loops.iter().map(|&m| same(m)).collect::<Result<_, _>>()?;
        let rejected_right = rejected
            .iter()
            .map(|&m| same(m))
            .collect::<Result<Vec<bool>, _>>()?;
        let revisit = self.keyframes.iter().any(|(m, p)| {
            self.criteria
                .same_place_poses((frame, &world_from_cam), (*m, p))
        });
        self.accepted += loops.len();
        for (&m, &right) in loops.iter().zip(&loops_right) {
            if right {
                self.correct += 1;
            } else {
                self.wrong.push((frame, m));
            }
        }
        if revisit {
            self.revisits += 1;
            if loops_right.contains(&true) {
                self.revisits_closed += 1;
            } else if rejected_right.contains(&true) {
                self.revisits_rejected += 1;
            }
        }
        self.keyframes.push((frame, world_from_cam));
        Ok(())
    }

    /// Precision and recall over the keyframes so far.
    pub fn evaluation(&self) -> LoopEvaluation {
        let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
        LoopEvaluation {
            criteria: self.criteria,
            accepted: self.accepted,
            correct: self.correct,
            precision: ratio(self.correct, self.accepted),
            revisits: self.revisits,
            revisits_closed: self.revisits_closed,
            recall: ratio(self.revisits_closed, self.revisits),
            revisits_rejected: self.revisits_rejected,
            wrong: self.wrong.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowloop_geometry::Quat;

    /// A camera at `(x, 0, 0)` looking along `+z` turned by `yaw_deg` about `y`.
    fn cam(x: f64, yaw_deg: f64) -> Se3 {
        Se3::new(
            Quat::from_axis_angle(&Vec3::y_axis(), yaw_deg.to_radians()),
            Vec3::new(x, 0.0, 0.0),
        )
    }

    fn criteria() -> LoopCriteria {
        LoopCriteria {
            max_distance_m: 5.0,
            max_angle_deg: 20.0,
            min_frame_gap: 10,
        }
    }

    /// Frames 0..40 on a line out and back: frame `i` and frame `39 - i` are at the same spot,
    /// the way back turned by 180 degrees except for the last ten frames, which turn again.
    fn out_and_back() -> Vec<Se3> {
        (0..40)
            .map(|i| {
                let x = if i < 20 { i as f64 } else { (39 - i) as f64 };
                let yaw = if (20..30).contains(&i) { 180.0 } else { 0.0 };
                cam(x, yaw)
            })
            .collect()
    }

    #[test]
    fn precision_and_recall_count_by_distance_angle_and_gap() {
        let gt = out_and_back();
        // Keyframes every 3rd frame. Frames 30..39 sit at x 9..0 facing +z like frames 0..9.
        let keyframes: Vec<usize> = (0..40).step_by(3).collect();
        // Frame 33 (x 6) vs 6 (x 6): correct. 36 (x 3) vs 0 (x 0): correct (3 m). 21 (x 18, facing
        // back) vs 18 (x 18): wrong (angle, gap). 39 (x 0) vs 27 (x 12): wrong (distance).
        let loops = [(33, 6), (36, 0), (21, 18), (39, 27)];
        // Rejected candidates: 30 (x 9) vs 9 (x 9) is the same place, 39 (x 0) vs 27 (x 12) not.
        let rejected = [(30, 9), (39, 27)];
        let e = evaluate_loops(&gt, &keyframes, &loops, &rejected, &criteria()).unwrap();
        assert_eq!((e.accepted, e.correct), (4, 2));
        assert_eq!(e.precision, Some(0.5));
        assert_eq!(e.wrong, vec![(21, 18), (39, 27)]);
        // Revisits: keyframes 30, 33, 36, 39 (x 9, 6, 3, 0, facing +z) each have an earlier
        // keyframe within 5 m facing +z (0, 3, 6, 9); 21..27 face back. Closed: 33 and 36.
        assert_eq!(e.revisits, 4);
        assert_eq!(e.revisits_closed, 2);
        assert_eq!(e.recall, Some(0.5));
        // Of the missed 30 and 39, verification rejected a right candidate of 30 only.
        assert_eq!(e.revisits_rejected, 1);
        assert!(
            e.to_string().starts_with(
                "loops vs ground truth: precision 50 % (2 of 4 accepted correct), recall 50 % (2 of 4 \
                 revisited keyframes closed; of the 2 missed, 1 rejected by verification, 1 not \
                 retrieved;"
            ),
            "{e}"
        );
    }

    #[test]
    fn the_running_evaluation_equals_the_evaluation_of_the_keyframes_so_far() {
        let gt = out_and_back();
        let keyframes: Vec<usize> = (0..40).step_by(3).collect();
        let loops = [(33, 6), (36, 0), (21, 18), (39, 27)];
        let rejected = [(30, 9), (39, 27)];
        let mut running = RunningLoopEvaluation::new(criteria());
        assert_eq!(running.evaluation().precision, None);
        for (i, &k) in keyframes.iter().enumerate() {
            let of = |pairs: &[(usize, usize)]| -> Vec<usize> {
                pairs.iter().filter(|p| p.0 == k).map(|p| p.1).collect()
            };
            running
                .push_keyframe(k, gt[k], &of(&loops), &of(&rejected))
                .unwrap();
            let so_far = &keyframes[..=i];
            let on = |pairs: &[(usize, usize)]| -> Vec<(usize, usize)> {
                pairs.iter().filter(|p| p.0 <= k).copied().collect()
            };
            let batch = evaluate_loops(&gt, so_far, &on(&loops), &on(&rejected), &criteria());
            assert_eq!(running.evaluation(), batch.unwrap(), "after keyframe {k}");
        }
        assert_eq!(running.evaluation().precision, Some(0.5));
        assert_eq!(running.evaluation().recall, Some(0.5));
        // A match that is not an earlier keyframe, or a keyframe out of order, is refused and
        // changes nothing.
        let before = running.evaluation();
        let e = running.push_keyframe(45, gt[0], &[7], &[]).unwrap_err();
        assert!(e.to_string().contains("frame 7"), "{e}");
        let e = running.push_keyframe(39, gt[0], &[], &[]).unwrap_err();
        assert!(e.to_string().contains("keyframe 39"), "{e}");
        assert_eq!(running.evaluation(), before);
    }

    #[test]
    fn nothing_accepted_has_no_precision_and_no_revisit_has_no_recall() {
        let gt: Vec<Se3> = (0..50).map(|i| cam(i as f64 * 2.0, 0.0)).collect();
        let e = evaluate_loops(&gt, &[0, 10, 20, 30, 40], &[], &[], &criteria()).unwrap();
        assert_eq!(e.precision, None);
        assert_eq!(e.recall, None);
        assert_eq!(e.revisits, 0);
        assert!(e.to_string().contains("precision n/a (0 of 0"), "{e}");
    }

    #[test]
    fn a_frame_beyond_the_ground_truth_is_an_error() {
        let gt = out_and_back();
        let e = evaluate_loops(&gt, &[0, 5], &[(40, 0)], &[], &criteria()).unwrap_err();
        assert!(e.to_string().contains("frame 40"), "{e}");
    }
}
