//! Absolute trajectory error after Sim(3) alignment, updated in O(1) per frame.
//!
//! # Math (Umeyama, "Least-squares estimation of transformation parameters between two point
//! patterns", PAMI 1991)
//!
//! For estimated positions `x_i` and ground truth `y_i`, `i = 1..n`, the similarity
//! `(s, R, t)` minimising `e² = (1/n) Σ |y_i − (s R x_i + t)|²` leaves the residual
//!
//! ```text
//! e² = σ_y² − tr(D S)² / σ_x²
//! ```
//!
//! where `σ_x² = (1/n) Σ |x_i − μ_x|²`, `σ_y²` likewise, `Σ_xy = (1/n) Σ (y_i − μ_y)(x_i − μ_x)ᵀ
//! = U D Vᵀ` (SVD) and `S = diag(1, 1, det(U) det(V))`. All of these are functions of the sums
//! `n, Σx, Σy, Σ y xᵀ, Σ|x|², Σ|y|²`, so the RMS ATE "so far" of a growing trajectory costs a
//! 3×3 SVD per frame. The sums are taken relative to the first pair (the residual does not
//! depend on where either set's origin is), which keeps the cancellation in `σ²` small for
//! trajectories far from the origin; the result is accurate to about `√ε` times the ground
//! truth's spread. When the estimated trajectory changes (a loop closure moved earlier
//! frames), the sums are rebuilt from the new positions.

use crate::geometry::{Mat3, Vec3};

/// Running sums for the Sim(3)-aligned RMS absolute trajectory error (see the
/// [module docs](self)).
#[derive(Clone, Debug, Default)]
pub struct RunningSim3Ate {
    n: usize,
    /// The first pair; every sum is over offsets from it.
    origin: (Vec3, Vec3),
    sum_x: Vec3,
    sum_y: Vec3,
    sum_yx: Mat3,
    sum_xx: f64,
    sum_yy: f64,
}

impl RunningSim3Ate {
    /// No pairs yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sums over the pairs `(estimated, ground_truth)`.
    pub fn from_pairs<'a>(pairs: impl IntoIterator<Item = (&'a Vec3, &'a Vec3)>) -> Self {
        let mut s = Self::new();
        for (x, y) in pairs {
            s.push(x, y);
        }
        s
    }

    /// Adds one pair: estimated position `x`, ground-truth position `y`.
    pub fn push(&mut self, x: &Vec3, y: &Vec3) {
        if self.n == 0 {
            self.origin = (*x, *y);
        }
        let (x, y) = (&(x - self.origin.0), &(y - self.origin.1));
        self.n += 1;
        self.sum_x += x;
        self.sum_y += y;
        self.sum_yx += y * x.transpose();
        self.sum_xx += x.norm_squared();
        self.sum_yy += y.norm_squared();
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True with no pairs.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// RMS position error after the best Sim(3) alignment of the estimate onto the ground truth,
    /// in ground-truth units; `None` with fewer than two pairs. If the estimated positions all
    /// coincide, no scale can be fitted and the error is the ground truth's RMS spread.
    pub fn rmse(&self) -> Option<f64> {
        if self.n < 2 {
            return None;
        }
        let n = self.n as f64;
        let mu_x = self.sum_x / n;
        let mu_y = self.sum_y / n;
        let var_x = (self.sum_xx / n - mu_x.norm_squared()).max(0.0);
        let var_y = (self.sum_yy / n - mu_y.norm_squared()).max(0.0);
        if var_x <= 1e-12 * (1.0 + self.sum_xx / n) {
            return Some(var_y.sqrt());
        }
        let cov = self.sum_yx / n - mu_y * mu_x.transpose();
        let svd = cov.svd(true, true);
        let (u, v_t) = (svd.u?, svd.v_t?);
        let d = svd.singular_values;
        let sign = if u.determinant() * v_t.determinant() < 0.0 {
            -1.0
        } else {
            1.0
        };
        // Singular values are sorted in decreasing order; the reflection fix flips the smallest.
        let mut sv: Vec<f64> = d.iter().copied().collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        let tr = sv[0] + sv[1] + sign * sv[2];
        Some((var_y - tr * tr / var_x).max(0.0).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Sim3, so3_exp};

    /// The aligned residual computed the explicit way: Umeyama's (s, R, t), then the RMS of
    /// `y − (s R x + t)`.
    fn explicit(xs: &[Vec3], ys: &[Vec3]) -> f64 {
        let n = xs.len() as f64;
        let mx = xs.iter().sum::<Vec3>() / n;
        let my = ys.iter().sum::<Vec3>() / n;
        let var_x = xs.iter().map(|x| (x - mx).norm_squared()).sum::<f64>() / n;
        let cov = xs
            .iter()
            .zip(ys)
            .map(|(x, y)| (y - my) * (x - mx).transpose())
            .sum::<Mat3>()
            / n;
        let svd = cov.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let mut s = Mat3::identity();
        if u.determinant() * vt.determinant() < 0.0 {
            s[(2, 2)] = -1.0;
        }
        let r = u * s * vt;
        let c = (Mat3::from_diagonal(&svd.singular_values) * s).trace() / var_x;
        let t = my - c * r * mx;
        let e2 = xs
            .iter()
            .zip(ys)
            .map(|(x, y)| (y - (c * r * x + t)).norm_squared())
            .sum::<f64>()
            / n;
        e2.sqrt()
    }

    fn points(n: usize, seed: u64) -> Vec<Vec3> {
        // A deterministic wiggly path (no RNG needed).
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.37 + seed as f64;
                Vec3::new(t.sin() * 10.0 + t, (1.3 * t).cos() * 3.0, 0.2 * t * t)
            })
            .collect()
    }

    #[test]
    fn an_exact_similarity_has_zero_error() {
        let xs = points(50, 1);
        let s = Sim3::new(
            so3_exp(&Vec3::new(0.3, -1.1, 0.7)),
            Vec3::new(5.0, -2.0, 40.0),
            3.7,
        );
        let ys: Vec<Vec3> = xs.iter().map(|x| s.transform_point(x)).collect();
        let ate = RunningSim3Ate::from_pairs(xs.iter().zip(&ys))
            .rmse()
            .unwrap();
        // The ground truth spreads over ~300 m and the residual comes out of a difference of
        // squares: sqrt(eps) * 300 ~ 5e-6.
        assert!(ate < 1e-5, "ate {ate}");
    }

    #[test]
    fn closed_form_matches_explicit_alignment_at_every_length() {
        let xs = points(80, 2);
        let s = Sim3::new(
            so3_exp(&Vec3::new(-0.4, 0.2, 2.0)),
            Vec3::new(1.0, 2.0, 3.0),
            0.5,
        );
        // Ground truth = transformed estimate plus a deterministic disturbance.
        let ys: Vec<Vec3> = xs
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let d = Vec3::new(
                    (i as f64).sin(),
                    (2.0 * i as f64).cos(),
                    0.3 * (i % 7) as f64,
                );
                s.transform_point(x) + d
            })
            .collect();
        let mut run = RunningSim3Ate::new();
        for k in 0..xs.len() {
            run.push(&xs[k], &ys[k]);
            if k >= 3 {
                let a = run.rmse().unwrap();
                let b = explicit(&xs[..=k], &ys[..=k]);
                assert!(
                    (a - b).abs() < 1e-6 * (1.0 + b),
                    "n={} closed {a} explicit {b}",
                    k + 1
                );
            }
        }
        assert!(run.rmse().unwrap() > 0.1);
    }

    #[test]
    fn a_reflected_estimate_is_not_fitted_by_a_reflection() {
        // Mirror image of a non-planar set: the best proper rotation cannot undo it, so the
        // residual must stay large (a reflection would give zero).
        let xs = points(40, 3);
        let ys: Vec<Vec3> = xs.iter().map(|x| Vec3::new(-x.x, x.y, x.z)).collect();
        let a = RunningSim3Ate::from_pairs(xs.iter().zip(&ys))
            .rmse()
            .unwrap();
        let b = explicit(&xs, &ys);
        assert!((a - b).abs() < 1e-6 * (1.0 + b), "closed {a} explicit {b}");
        assert!(a > 0.5, "{a}");
    }

    #[test]
    fn degenerate_inputs() {
        let mut r = RunningSim3Ate::new();
        assert!(r.rmse().is_none());
        r.push(&Vec3::zeros(), &Vec3::new(1.0, 0.0, 0.0));
        assert!(r.rmse().is_none());
        // Estimate stuck at one point: error is the ground truth's RMS spread about its mean.
        r.push(&Vec3::zeros(), &Vec3::new(-1.0, 0.0, 0.0));
        assert!((r.rmse().unwrap() - 1.0).abs() < 1e-12);
    }
}
