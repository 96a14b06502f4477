//! Place-recognition metrics: recall@N with a tolerance window, the precision-recall curve of the
//! top-1 matches and its area.
//!
//! # Conventions
//! - Ground truth is a [`MatchOracle`]: whether database entry `d` shows the place of query `q`, and
//!   whether query `q` has any true match at all. [`ToleranceWindow`] is the frame-aligned case
//!   (Nordland, KITTI revisits with aligned indices): `d` matches `q` when `|d − q| ≤ tolerance`.
//! - **Recall@N** (the VPR convention, e.g. Pittsburgh / MixVPR): the fraction of the queries that
//!   have a true match whose `N` best-ranked database entries contain one. Queries without any
//!   true match are left out.
//! - **Precision-recall** (the loop-closure convention): each query contributes its top-1
//!   candidate with a similarity score (higher is more similar). At threshold `τ` the accepted
//!   queries are those with `score ≥ τ`; `precision = TP / accepted`, `recall = TP / P` where TP
//!   counts accepted queries whose top-1 is a true match and `P` is the number of queries with a
//!   true match. Thresholds are the distinct scores, in decreasing order (tied scores form one
//!   point), as in scikit-learn's `precision_recall_curve`.
//! - **AUC**: trapezoidal area under precision over recall, starting from `(recall 0,
//!   precision 1)` (scikit-learn `auc(recall, precision)` on its curve). **Average precision**:
//!   `Σ (R_k − R_{k−1}) P_k` (scikit-learn `average_precision_score`), which does not interpolate.

use super::EvalError;
use serde::{Deserialize, Serialize};

/// Ground truth of a retrieval problem.
pub trait MatchOracle {
    /// True if database entry `db` shows the place of query `query`.
    fn is_match(&self, query: usize, db: usize) -> bool;
    /// True if query `query` has at least one true match in the database.
    fn has_match(&self, query: usize) -> bool;
}

/// Frame-aligned ground truth: query `q` matches database entry `d` when `|d − q| ≤ tolerance`
/// and `d < database_len`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ToleranceWindow {
    /// Half-width of the window, in entries.
    pub tolerance: usize,
    /// Number of database entries.
    pub database_len: usize,
}

impl MatchOracle for ToleranceWindow {
    fn is_match(&self, query: usize, db: usize) -> bool {
        db < self.database_len && query.abs_diff(db) <= self.tolerance
    }
    fn has_match(&self, query: usize) -> bool {
        self.database_len > 0 && query.saturating_sub(self.tolerance) < self.database_len
    }
}

/// Another oracle with some queries left out: `has_match(q)` is false where `keep[q]` is false
/// (or `q` is past its end), so [`recall_at_n`] does not count them. For queries whose true
/// match cannot be told apart from a wrong one, e.g. the frames of a vehicle standing at a
/// station, which are all the same picture.
#[derive(Clone, Copy, Debug)]
pub struct Subset<'a, O> {
    /// The ground truth.
    pub oracle: &'a O,
    /// `keep[q]`: whether query `q` counts.
    pub keep: &'a [bool],
}

impl<O: MatchOracle> MatchOracle for Subset<'_, O> {
    fn is_match(&self, query: usize, db: usize) -> bool {
        self.oracle.is_match(query, db)
    }
    fn has_match(&self, query: usize) -> bool {
        self.keep.get(query).copied().unwrap_or(false) && self.oracle.has_match(query)
    }
}

/// Recall@N for each `n` in `ns`: `ranked[q]` lists database indices for query `q`, best first.
///
/// # Errors
/// [`EvalError::Degenerate`] if no query has a true match; [`EvalError::InvalidOption`] for `N = 0`.
pub fn recall_at_n(
    ranked: &[Vec<usize>],
    oracle: &impl MatchOracle,
    ns: &[usize],
) -> Result<Vec<f64>, EvalError> {
    if ns.contains(&0) {
        return Err(EvalError::InvalidOption("recall@N needs N >= 1".into()));
    }
    // For every query with a match: the rank (0-based) of its first true match, if any.
    let mut first_hit = Vec::new();
    for (q, list) in ranked.iter().enumerate() {
        if oracle.has_match(q) {
            first_hit.push(list.iter().position(|&d| oracle.is_match(q, d)));
        }
    }
    if first_hit.is_empty() {
        return Err(EvalError::Degenerate(
            "no query has a true match: recall is undefined".into(),
        ));
    }
    let total = first_hit.len() as f64;
    Ok(ns
        .iter()
        .map(|&n| {
            first_hit
                .iter()
                .filter(|h| h.is_some_and(|r| r < n))
                .count() as f64
                / total
        })
        .collect())
}

/// One point of a precision-recall curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrPoint {
    /// Score threshold (accept `score >= threshold`).
    pub threshold: f64,
    /// Precision at this threshold.
    pub precision: f64,
    /// Recall at this threshold.
    pub recall: f64,
}

/// A precision-recall curve, points in order of decreasing threshold (increasing recall).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrCurve {
    /// The curve's points.
    pub points: Vec<PrPoint>,
}

impl PrCurve {
    /// Trapezoidal area under precision over recall, from `(0, 1)` (see the [module docs](self)).
    pub fn auc(&self) -> f64 {
        let mut area = 0.0;
        let (mut r0, mut p0) = (0.0, 1.0);
        for pt in &self.points {
            area += (pt.recall - r0) * 0.5 * (pt.precision + p0);
            (r0, p0) = (pt.recall, pt.precision);
        }
        area
    }

    /// Average precision `Σ (R_k − R_{k−1}) P_k`.
    pub fn average_precision(&self) -> f64 {
        let mut ap = 0.0;
        let mut r0 = 0.0;
        for pt in &self.points {
            ap += (pt.recall - r0) * pt.precision;
            r0 = pt.recall;
        }
        ap
    }

    /// The largest recall reached at precision 1 (0 if the best-scored candidate is wrong).
    pub fn recall_at_full_precision(&self) -> f64 {
        self.points
            .iter()
            .filter(|p| p.precision >= 1.0)
            .map(|p| p.recall)
            .fold(0.0, f64::max)
    }
}

/// The precision-recall curve of top-1 candidates `(query, db, score)` (see the [module docs](self)).
/// `queries` is the number of queries (those absent from `top1` count as rejected).
///
/// # Errors
/// [`EvalError::Degenerate`] if no query has a true match or a score is NaN.
pub fn pr_curve(
    top1: &[(usize, usize, f64)],
    oracle: &impl MatchOracle,
    queries: usize,
) -> Result<PrCurve, EvalError> {
    let positives = (0..queries).filter(|&q| oracle.has_match(q)).count();
    if positives == 0 {
        return Err(EvalError::Degenerate(
            "no query has a true match: recall is undefined".into(),
        ));
    }
    if top1.iter().any(|c| c.2.is_nan()) {
        return Err(EvalError::Degenerate("a candidate score is NaN".into()));
    }
    let mut cands: Vec<(f64, bool)> = top1
        .iter()
        .map(|&(q, d, s)| (s, oracle.is_match(q, d)))
        .collect();
    cands.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut points = Vec::new();
    let (mut tp, mut accepted) = (0usize, 0usize);
    let mut k = 0;
    while k < cands.len() {
        let threshold = cands[k].0;
        while k < cands.len() && cands[k].0 == threshold {
            accepted += 1;
            tp += usize::from(cands[k].1);
            k += 1;
        }
        points.push(PrPoint {
            threshold,
            precision: tp as f64 / accepted as f64,
            recall: tp as f64 / positives as f64,
        });
    }
    Ok(PrCurve { points })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn recall_at_n_counts_first_true_match_within_tolerance() {
        let oracle = ToleranceWindow {
            tolerance: 1,
            database_len: 10,
        };
        let ranked = vec![
            vec![0, 5, 6], // q0: hit at rank 0
            vec![7, 3, 2], // q1: 2 is within 1 of 1 → rank 2
            vec![9, 8, 7], // q2: miss
            vec![5, 4, 0], // q3: 4 within 1 → rank 1
        ];
        let r = recall_at_n(&ranked, &oracle, &[1, 2, 3, 10]).unwrap();
        assert_eq!(r, vec![0.25, 0.5, 0.75, 0.75]);
    }

    #[test]
    fn a_subset_counts_only_the_kept_queries() {
        let oracle = ToleranceWindow {
            tolerance: 1,
            database_len: 10,
        };
        let ranked = vec![vec![0, 5], vec![7, 2], vec![9, 8], vec![5, 4]];
        // q2 (a miss) and q3 (a hit at rank 1) left out: q0 hits at rank 0, q1 at rank 1.
        let keep = [true, true, false, false];
        let subset = Subset {
            oracle: &oracle,
            keep: &keep,
        };
        assert_eq!(
            recall_at_n(&ranked, &subset, &[1, 2]).unwrap(),
            vec![0.5, 1.0]
        );
        // A mask shorter than the queries leaves the rest out; an empty one leaves nothing.
        let subset = Subset {
            oracle: &oracle,
            keep: &[true],
        };
        assert_eq!(recall_at_n(&ranked, &subset, &[1]).unwrap(), vec![1.0]);
        let subset = Subset {
            oracle: &oracle,
            keep: &[],
        };
        assert!(matches!(
            recall_at_n(&ranked, &subset, &[1]),
            Err(EvalError::Degenerate(_))
        ));
    }

    #[test]
    fn queries_without_a_match_are_left_out_of_recall() {
        let oracle = ToleranceWindow {
            tolerance: 0,
            database_len: 2,
        };
        // Query 2 and 3 have no database entry within the window.
        let ranked = vec![vec![0], vec![0], vec![1], vec![1]];
        assert_eq!(recall_at_n(&ranked, &oracle, &[1]).unwrap(), vec![0.5]);
    }

    #[test]
    fn pr_curve_and_areas_by_hand() {
        let oracle = ToleranceWindow {
            tolerance: 0,
            database_len: 4,
        };
        // Scores 0.9 (correct), 0.8 (wrong), 0.8 (correct), 0.3 (correct).
        let top1 = [(0, 0, 0.9), (1, 3, 0.8), (2, 2, 0.8), (3, 3, 0.3)];
        let c = pr_curve(&top1, &oracle, 4).unwrap();
        let pr: Vec<(f64, f64)> = c.points.iter().map(|p| (p.precision, p.recall)).collect();
        assert_eq!(pr, vec![(1.0, 0.25), (2.0 / 3.0, 0.5), (0.75, 0.75)]);
        // Trapezoids: 0.25·(1+1)/2 + 0.25·(1+2/3)/2 + 0.25·(2/3+3/4)/2.
        let auc = 0.25 + 0.25 * (5.0 / 6.0) + 0.25 * (17.0 / 24.0);
        assert_relative_eq!(c.auc(), auc, epsilon = 1e-15);
        assert_relative_eq!(
            c.average_precision(),
            0.25 + 0.25 * 2.0 / 3.0 + 0.25 * 0.75,
            epsilon = 1e-15
        );
        assert_eq!(c.recall_at_full_precision(), 0.25);
    }

    #[test]
    fn perfect_retrieval_has_unit_area() {
        let oracle = ToleranceWindow {
            tolerance: 0,
            database_len: 5,
        };
        let top1: Vec<_> = (0..5).map(|q| (q, q, 1.0 - q as f64 * 0.1)).collect();
        let c = pr_curve(&top1, &oracle, 5).unwrap();
        assert_relative_eq!(c.auc(), 1.0, epsilon = 1e-15);
        assert_relative_eq!(c.average_precision(), 1.0, epsilon = 1e-15);
    }
}
