//! The information of an odometry edge between two keyframes, propagated from the odometry's
//! per-frame estimates.
//!
//! Each [`OdometryEstimate`] states its motion `ref_from_cur` with an information matrix in the
//! right-perturbation tangent `[rho; omega]` (`ref_from_cur · exp(ξ)`), the convention of the
//! pose graph. The pipeline chains the estimates into `kf_from_cur`, from the last keyframe to
//! the current frame, through the odometry's references:
//!
//! - the covariance of a composition `a_from_c = a_from_b · b_from_c` of independent parts is
//!   `Ad(c_from_b) Σ(a_from_b) Ad(c_from_b)ᵀ + Σ(b_from_c)` (first order);
//! - the scale of a monocular chain changes at each new reference by the relative error of that
//!   step's length: the variance of `log s` grows by `σ_len² / |t|²`, with `σ_len²` the step's
//!   translation variance along `t` (`tᵀ Σ_rho t / |t|²`). A step whose length was measured
//!   (triangulation, ground truth) adds little; a predicted or held one adds up to
//!   [`MAX_LOG_SCALE_VARIANCE`].
//!
//! The edge's 7x7 information is the inverse of
//! `unmodelled_covariance() + blockdiag(Σ(kf_from_cur), var(log s))`
//! ([`unmodelled_covariance`]: the errors no estimate knows it has). So an edge across frames
//! where the odometry was weak (few inliers, a predicted or constant-speed step, a lost frame)
//! is soft, and a loop closure puts its correction there.
//!
//! Two approximations: the estimates are taken as independent, and when a keyframe is not the
//! odometry's reference the next edge starts from zero covariance (its frames are measured from
//! the older reference, whose error the new keyframe shares).
//!
//! Which of the two kinds of edge information the graph uses, and what each gave, is
//! [`OdometryEdgeInformation`].

use crate::geometry::{Mat6, Mat7, Se3};
use crate::odometry::OdometryEstimate;
use serde::{Deserialize, Serialize};

/// How the odometry edges of the keyframe graph get their information (`odometry_edges` in the
/// configuration).
///
/// On the README's two-lap demo (`run synth --laps 2 --eval`, the same 102 / 89 / 94 loops
/// accepted, all correct, over the odometry's RANSAC seeds 0, 1, 2), the loop-closed Sim(3) ATE
/// is 2.22 / 2.74 / 3.84 m with `fixed` and 5.48 / 3.38 / 4.44 m with `propagated`: the loop
/// edges' information caps (`VerifyParams::min_scale_std`, `min_length_std`) were calibrated
/// against the fixed odometry edges, and softer odometry edges let the loops' own errors bend
/// the trajectory. So `fixed` is the default until the two are calibrated together.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OdometryEdgeInformation {
    /// Propagated from the odometry's estimates since the previous keyframe (module
    /// `uncertainty`) on top of [`unmodelled_covariance`]: softer where the odometry was weak
    /// (few inliers, a predicted or constant-speed step, a lost frame).
    Propagated,
    /// One constant information for every edge ([`fixed_information`]), whatever the odometry
    /// measured.
    #[default]
    Fixed,
}

/// Largest variance of `log s` an edge states (a scale factor of about `e` at one sigma): a
/// step whose length was not measured says nothing more.
pub const MAX_LOG_SCALE_VARIANCE: f64 = 1.0;

/// Largest variance of one tangent coordinate (`rho` in the chain's units, `omega` in
/// radians²): an estimate with no information in a direction (a lost frame) becomes this, so
/// that the edge stays positive definite.
pub const MAX_TANGENT_VARIANCE: f64 = 1.0e4;

/// Smallest variance an edge states in any direction (an information of at most `1e8`).
pub const MIN_VARIANCE: f64 = 1e-8;

/// The covariance of what the per-frame estimates do not model, added to every propagated
/// edge: the inverse of [`fixed_information`] (translation 0.1 in chain units, rotation 0.01
/// rad, log scale 0.1 at one sigma). An estimate's information describes the noise of a good
/// fit; the per-frame rotation error of the synthetic route (`run synth --laps 2
/// --loop-closure none`, RPE against its ground truth) has a median of 0.04 deg but an RMS of
/// 0.5 deg, from the few frames whose fit is off by degrees, and no estimate knows it is one of
/// them. So a propagated edge is never firmer than the fixed one, and softer where the
/// odometry reported weakness.
pub fn unmodelled_covariance() -> Mat7 {
    Mat7::from_diagonal(&fixed_information().diagonal().map(|v| 1.0 / v))
}

/// The constant information of [`OdometryEdgeInformation::Fixed`]: translation 0.1 (chain
/// units), rotation 0.01 rad and log scale change 0.1 at one sigma.
pub fn fixed_information() -> Mat7 {
    Mat7::from_diagonal(&crate::geometry::Vec7::from_column_slice(&[
        1.0e2, 1.0e2, 1.0e2, 1.0e4, 1.0e4, 1.0e4, 1.0e2,
    ]))
}

/// The covariance of the odometry chain from the last keyframe to the odometry's reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Chain {
    /// Covariance of `kf_from_ref` in its right-perturbation tangent `[rho; omega]`.
    kf_from_ref: Mat6,
    /// Variance of the log scale change from the keyframe to the reference.
    log_scale: f64,
}

impl Default for Chain {
    fn default() -> Self {
        Self {
            kf_from_ref: Mat6::zeros(),
            log_scale: 0.0,
        }
    }
}

/// `V diag(1 / clamp(λ, lo, hi)) Vᵀ` for the symmetric part `V diag(λ) Vᵀ` of `m`: the inverse
/// of a covariance or an information matrix with its eigenvalues bounded, so that a singular,
/// indefinite matrix still gives a positive definite one (a non-finite one gives `I / hi`).
fn bounded_inverse(m: &Mat6, lo: f64, hi: f64) -> Mat6 {
    if !m.iter().all(|v| v.is_finite()) {
        return Mat6::identity() / hi;
    }
    let eig = ((m + m.transpose()) * 0.5).symmetric_eigen();
    let inv = eig.eigenvalues.map(|l| 1.0 / l.clamp(lo, hi));
    eig.eigenvectors * Mat6::from_diagonal(&inv) * eig.eigenvectors.transpose()
}

/// The covariance of one estimate: its information inverted, each direction's variance at most
/// [`MAX_TANGENT_VARIANCE`] (all of them when it is not finite).
pub(super) fn covariance_of(information: &Mat6) -> Mat6 {
    if !information.iter().all(|v| v.is_finite()) {
        return Mat6::identity() * MAX_TANGENT_VARIANCE;
    }
    bounded_inverse(information, 1.0 / MAX_TANGENT_VARIANCE, f64::MAX)
}

/// The variance of `log s` that a step `ref_from_cur` with translation covariance
/// `cov` (the `rho` block) adds: its relative length error squared, at most
/// [`MAX_LOG_SCALE_VARIANCE`]. A step too short to have a direction changes no scale.
fn step_log_scale_variance(ref_from_cur: &Se3, cov: &Mat6) -> f64 {
    let t = ref_from_cur.translation;
    let n2 = t.norm_squared();
    if n2 < 1e-18 {
        return 0.0;
    }
    let along = (t.transpose() * cov.fixed_view::<3, 3>(0, 0) * t)[(0, 0)] / n2;
    (along / n2).clamp(0.0, MAX_LOG_SCALE_VARIANCE)
}

impl Chain {
    /// The covariance of `kf_from_cur` for the estimate `est` of the current frame (relative to
    /// the odometry's reference this chain ends at), and the variance of its log scale.
    pub(super) fn through(&self, est: &OdometryEstimate) -> Self {
        let step = covariance_of(&est.information);
        let ad = est.ref_from_cur.inverse().adjoint();
        let kf_from_ref = ad * self.kf_from_ref * ad.transpose() + step;
        Self {
            kf_from_ref: (kf_from_ref + kf_from_ref.transpose()) * 0.5,
            log_scale: (self.log_scale + step_log_scale_variance(&est.ref_from_cur, &step))
                .min(MAX_LOG_SCALE_VARIANCE),
        }
    }

    /// The edge information of a keyframe whose chain is `self`: the inverse of
    /// `floor + blockdiag(Σ, var(log s))`, where `floor` is the covariance of what the
    /// estimates do not model (module docs), every variance at least [`MIN_VARIANCE`].
    pub(super) fn information(&self, floor: &Mat7) -> Mat7 {
        let cov6 = self.kf_from_ref + floor.fixed_view::<6, 6>(0, 0);
        let mut info = Mat7::zeros();
        info.fixed_view_mut::<6, 6>(0, 0)
            .copy_from(&bounded_inverse(&cov6, MIN_VARIANCE, MAX_TANGENT_VARIANCE));
        // `through` keeps `log_scale` at most `MAX_LOG_SCALE_VARIANCE`.
        let scale = self.log_scale + floor[(6, 6)];
        info[(6, 6)] = 1.0 / scale.max(MIN_VARIANCE);
        info
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec6;
    use crate::odometry::ScaleSource;

    fn estimate(ref_from_cur: Se3, information: Mat6) -> OdometryEstimate {
        OdometryEstimate {
            reference: crate::input::FrameIndex(0),
            ref_from_cur,
            information,
            scale: ScaleSource::Triangulation,
            parallax_px: 10.0,
            inliers: 100,
            new_reference: true,
            flow: None,
            correspondences: Vec::new(),
        }
    }

    fn motion(rho: [f64; 3], omega: [f64; 3]) -> Se3 {
        Se3::exp(&Vec6::new(
            rho[0], rho[1], rho[2], omega[0], omega[1], omega[2],
        ))
    }

    /// A random-looking symmetric positive definite covariance.
    fn spd(seed: f64, scale: f64) -> Mat6 {
        let a = Mat6::from_fn(|i, j| ((i * 7 + j * 3) as f64 * 0.37 + seed).sin());
        (a * a.transpose() + Mat6::identity() * 0.5) * scale
    }

    /// The chain's covariance of `kf_from_cur = a · b` is `J Σ Jᵀ` with the Jacobian of
    /// `log((a b)⁻¹ · (a exp(ξa)) (b exp(ξb)))` with respect to `(ξa, ξb)`, taken here by
    /// central finite differences: the adjoint transport and the right-perturbation convention
    /// agree with the geometry crate's `exp`/`log`.
    #[test]
    fn composes_covariances_as_finite_differences_of_the_composition() {
        let a = motion([0.3, -0.1, 1.2], [0.05, -0.2, 0.1]);
        let b = motion([-0.4, 0.2, 0.9], [0.1, 0.3, -0.05]);
        let (sa, sb) = (spd(0.3, 1e-3), spd(1.1, 2e-3));
        let first = Chain::default().through(&estimate(a, covariance_of(&sa)));
        let both = first.through(&estimate(b, covariance_of(&sb)));
        let nominal = a * b;
        let h = 1e-6;
        let mut ja = Mat6::zeros();
        let mut jb = Mat6::zeros();
        for k in 0..6 {
            let mut d = Vec6::zeros();
            d[k] = h;
            let f = |da: &Vec6, db: &Vec6| {
                (nominal.inverse() * (a * Se3::exp(da)) * (b * Se3::exp(db))).log()
            };
            ja.set_column(
                k,
                &((f(&d, &Vec6::zeros()) - f(&-d, &Vec6::zeros())) / (2.0 * h)),
            );
            jb.set_column(
                k,
                &((f(&Vec6::zeros(), &d) - f(&Vec6::zeros(), &-d)) / (2.0 * h)),
            );
        }
        let expected = ja * sa * ja.transpose() + jb * sb * jb.transpose();
        let err = (both.kf_from_ref - expected).abs().max();
        assert!(
            err < 1e-6 * expected.abs().max(),
            "max |Σ - JΣJᵀ| = {err:e} of {:e}",
            expected.abs().max()
        );
    }

    /// The scale variance of a step is its relative length error squared: a step of length 2
    /// with a standard deviation 0.1 along it adds 0.05², one across it adds nothing; an
    /// unmeasured length is capped; a standstill changes no scale.
    #[test]
    fn a_step_adds_its_relative_length_error_to_the_scale_variance() {
        let step = motion([0.0, 0.0, 2.0], [0.0; 3]);
        let mut info = Mat6::identity() * 1e6;
        info[(2, 2)] = 1.0 / 0.01; // sigma 0.1 along z
        let c = Chain::default().through(&estimate(step, info));
        assert!((c.log_scale - 0.0025).abs() < 1e-9, "{}", c.log_scale);
        let mut across = Mat6::identity() * 1e6;
        across[(0, 0)] = 1.0 / 0.01;
        let c = Chain::default().through(&estimate(step, across));
        assert!(c.log_scale < 1e-6, "{}", c.log_scale);
        let c = Chain::default().through(&estimate(step, Mat6::identity() * 1e-3));
        assert_eq!(c.log_scale, MAX_LOG_SCALE_VARIANCE);
        let c = Chain::default().through(&estimate(Se3::identity(), Mat6::identity() * 1e-3));
        assert_eq!(c.log_scale, 0.0);
    }

    /// An edge across a weak step is softer than one across a strong step, in every direction,
    /// and both are symmetric positive definite; a singular or NaN information still gives a
    /// bounded positive definite edge.
    #[test]
    fn weak_odometry_gives_a_soft_edge_and_bad_information_a_bounded_one() {
        let step = motion([0.0, 0.1, 1.0], [0.01, 0.02, 0.0]);
        let strong = Chain::default()
            .through(&estimate(step, Mat6::identity() * 1e4))
            .information(&Mat7::zeros());
        let weak = Chain::default()
            .through(&estimate(step, Mat6::identity() * 1e-1))
            .information(&Mat7::zeros());
        for k in 0..7 {
            assert!(weak[(k, k)] < strong[(k, k)], "direction {k}");
        }
        let mut singular = Mat6::identity() * 1e4;
        singular[(1, 1)] = 0.0;
        singular[(4, 4)] = f64::NAN;
        for info in [strong, weak] {
            assert!((info - info.transpose()).abs().max() <= 1e-9 * info.abs().max());
            assert!(info.cholesky().is_some());
        }
        let nan = Chain::default()
            .through(&estimate(step, singular))
            .information(&Mat7::zeros());
        assert!(nan.iter().all(|v| v.is_finite()));
        assert!(nan.cholesky().is_some());
        for k in 0..6 {
            assert!(nan[(k, k)] >= 1.0 / MAX_TANGENT_VARIANCE * 0.999);
        }
    }
}
