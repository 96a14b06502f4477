//! SO(3), SE(3) and Sim(3) on nalgebra: compose, inverse, exp/log, adjoint, interpolation.
//!
//! Tangent orders and the perturbation side are stated in the [module docs](super).
//!
//! SO(3): `exp(ω) = I + sin θ/θ [ω]× + (1 − cos θ)/θ² [ω]×²`, `θ = |ω|`.
//!
//! SE(3): `exp([ρ; ω]) = (exp(ω), V(ω) ρ)`, `V = I + (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×²`.
//!
//! Sim(3): `exp([ρ; ω; σ]) = (e^σ, exp(ω), W(ω, σ) ρ)`, acting as `x ↦ s R x + t`, with
//! `W = ∫₀¹ e^{σu} exp(u[ω]×) du = a I + b [ω]× + c [ω]×²` (closed form below).

use super::{Mat3, Mat6, Mat7, Quat, Vec3, Vec6, Vec7, na};
use serde::{Deserialize, Serialize};
use std::ops::Mul;

/// Angles below this are treated with Taylor expansions.
const SMALL_ANGLE: f64 = 1e-6;

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn skew(v: &Vec3) -> Mat3 {
    Mat3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) exponential: the rotation by angle `|omega|` about `omega / |omega|`.
pub fn so3_exp(omega: &Vec3) -> Quat {
    Quat::from_scaled_axis(*omega)
}

/// SO(3) logarithm: the rotation vector `omega` with `|omega| <= π`.
pub fn so3_log(q: &Quat) -> Vec3 {
    // nalgebra's scaled_axis is accurate near the identity; near π it picks the axis from the
    // quaternion's vector part, which is well conditioned there.
    let mut q = *q;
    if q.w < 0.0 {
        q = Quat::new_unchecked(-q.into_inner());
    }
    let v = q.imag();
    let n = v.norm();
    if n < SMALL_ANGLE {
        // θ ≈ 2 n; omega ≈ 2 v / w (first order), with the second-order correction of atan.
        return v * (2.0 / q.w) * (1.0 - n * n / (3.0 * q.w * q.w));
    }
    let theta = 2.0 * n.atan2(q.w);
    v * (theta / n)
}

/// Right Jacobian of SO(3): `exp(ω + δ) ≈ exp(ω) exp(J_r(ω) δ)`.
pub fn so3_right_jacobian(omega: &Vec3) -> Mat3 {
    let theta2 = omega.norm_squared();
    let w = skew(omega);
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Mat3::identity() - 0.5 * w + w * w / 6.0;
    }
    let theta = theta2.sqrt();
    Mat3::identity() - (1.0 - theta.cos()) / theta2 * w
        + (theta - theta.sin()) / (theta2 * theta) * w * w
}

/// Inverse of [`so3_right_jacobian`].
pub fn so3_right_jacobian_inv(omega: &Vec3) -> Mat3 {
    let theta2 = omega.norm_squared();
    let w = skew(omega);
    if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        return Mat3::identity() + 0.5 * w + w * w / 12.0;
    }
    let theta = theta2.sqrt();
    let coeff = 1.0 / theta2 - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Mat3::identity() + 0.5 * w + coeff * w * w
}

/// `V(ω)` of the SE(3) exponential (equal to the left Jacobian of SO(3)).
fn so3_left_jacobian(omega: &Vec3) -> Mat3 {
    so3_right_jacobian(&-omega)
}

/// A rigid transform `b_from_a` in SE(3): `p_b = R p_a + t`.
///
/// Stored as a unit quaternion and a translation. Tangent order `[rho; omega]`, right
/// perturbation (see the [module docs](super)).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Se3 {
    /// Rotation part.
    pub rotation: Quat,
    /// Translation part.
    pub translation: Vec3,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: Quat::identity(),
            translation: Vec3::zeros(),
        }
    }

    /// From a rotation and a translation.
    pub fn new(rotation: Quat, translation: Vec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// From a pure translation.
    pub fn from_translation(translation: Vec3) -> Self {
        Self {
            rotation: Quat::identity(),
            translation,
        }
    }

    /// From a rotation matrix and a translation. The matrix is re-orthonormalised to the nearest
    /// rotation; use [`crate::Se3::try_from_matrix3x4`] to reject bad input instead.
    pub fn from_rotation_matrix(r: &Mat3, translation: Vec3) -> Self {
        let rot = na::Rotation3::from_matrix(r);
        Self {
            rotation: Quat::from_rotation_matrix(&rot),
            translation,
        }
    }

    /// From a row-major 3x4 `[R | t]` (KITTI's 12 floats), checking that `R` is a rotation.
    ///
    /// # Errors
    /// A message if `R` is not orthonormal within `tol` (Frobenius norm of `RᵀR − I`) or has
    /// determinant −1.
    pub fn try_from_matrix3x4(m: &[f64; 12], tol: f64) -> Result<Self, String> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err("non-finite value in pose".into());
        }
        let r = Mat3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let err = (r.transpose() * r - Mat3::identity()).norm();
        if err > tol {
            return Err(format!(
                "rotation is not orthonormal (|RᵀR − I| = {err:.3e})"
            ));
        }
        if r.determinant() < 0.0 {
            return Err("rotation has determinant −1 (a reflection)".into());
        }
        Ok(Self::from_rotation_matrix(&r, Vec3::new(m[3], m[7], m[11])))
    }

    /// The row-major 3x4 `[R | t]`.
    pub fn to_matrix3x4(&self) -> [f64; 12] {
        let r = self.rotation_matrix();
        let t = self.translation;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
        ]
    }

    /// The 4x4 homogeneous matrix.
    pub fn to_homogeneous(&self) -> na::Matrix4<f64> {
        self.to_isometry().to_homogeneous()
    }

    /// The rotation as a 3x3 matrix.
    pub fn rotation_matrix(&self) -> Mat3 {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// As a nalgebra isometry.
    pub fn to_isometry(&self) -> na::Isometry3<f64> {
        na::Isometry3::from_parts(na::Translation3::from(self.translation), self.rotation)
    }

    /// The inverse `a_from_b` of `b_from_a`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self {
            rotation: r_inv,
            translation: -(r_inv * self.translation),
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// Rotates a vector (no translation).
    pub fn transform_vector(&self, v: &Vec3) -> Vec3 {
        self.rotation * v
    }

    /// Exponential map of `[rho; omega]`.
    pub fn exp(xi: &Vec6) -> Self {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let omega = Vec3::new(xi[3], xi[4], xi[5]);
        Self {
            rotation: so3_exp(&omega),
            translation: so3_left_jacobian(&omega) * rho,
        }
    }

    /// Logarithm map to `[rho; omega]`, with `|omega| <= π`.
    pub fn log(&self) -> Vec6 {
        let omega = so3_log(&self.rotation);
        let v_inv = so3_right_jacobian_inv(&-omega);
        let rho = v_inv * self.translation;
        Vec6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
    }

    /// Adjoint matrix: `self · exp(ξ) · self⁻¹ = exp(Ad · ξ)`.
    pub fn adjoint(&self) -> Mat6 {
        let r = self.rotation_matrix();
        let mut ad = Mat6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        ad.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(skew(&self.translation) * r));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad
    }

    /// Right-perturbation retraction `self · exp(δ)`.
    pub fn retract(&self, delta: &Vec6) -> Self {
        *self * Self::exp(delta)
    }

    /// Local coordinates of `other` around `self`: `log(self⁻¹ · other)`.
    pub fn local(&self, other: &Self) -> Vec6 {
        (self.inverse() * *other).log()
    }

    /// Geodesic interpolation `self · exp(α · log(self⁻¹ · other))`; `α = 0` gives `self`,
    /// `α = 1` gives `other`.
    pub fn interpolate(&self, other: &Self, alpha: f64) -> Self {
        self.retract(&(self.local(other) * alpha))
    }

    /// Rotation angle in radians, in `[0, π]`.
    pub fn angle(&self) -> f64 {
        self.rotation.angle()
    }

    /// True if every component is finite.
    pub fn is_finite(&self) -> bool {
        self.translation.iter().all(|v| v.is_finite())
            && self.rotation.coords.iter().all(|v| v.is_finite())
    }
}

impl Mul for Se3 {
    type Output = Se3;
    /// `c_from_a = c_from_b * b_from_a`.
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation * rhs.translation + self.translation,
        }
    }
}

impl Mul<&Se3> for &Se3 {
    type Output = Se3;
    fn mul(self, rhs: &Se3) -> Se3 {
        *self * *rhs
    }
}

impl From<na::Isometry3<f64>> for Se3 {
    fn from(iso: na::Isometry3<f64>) -> Self {
        Self {
            rotation: iso.rotation,
            translation: iso.translation.vector,
        }
    }
}

impl From<Se3> for na::Isometry3<f64> {
    fn from(p: Se3) -> Self {
        p.to_isometry()
    }
}

/// A similarity transform in Sim(3): `p_b = s R p_a + t`.
///
/// Tangent order `[rho; omega; sigma]` with `sigma = ln s`, right perturbation. Used for
/// monocular loop closures, where scale drifts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sim3 {
    /// Rotation part.
    pub rotation: Quat,
    /// Translation part.
    pub translation: Vec3,
    /// Scale, strictly positive.
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

/// `M_k(σ) = ∫₀¹ e^{σu} uᵏ du = Σ_j σʲ / (j! (k + j + 1))`, summed until the terms vanish.
fn exp_moment(k: u32, sigma: f64) -> f64 {
    let mut term = 1.0; // σʲ / j!
    let mut sum = 0.0;
    for j in 0..200u32 {
        let add = term / f64::from(k + j + 1);
        sum += add;
        if add.abs() <= 1e-17 * sum.abs() {
            break;
        }
        term *= sigma / f64::from(j + 1);
    }
    sum
}

/// Coefficients `(a, b, c)` of `W(ω, σ) = a I + b [ω]× + c [ω]×²`, `θ = |ω|`.
///
/// `a = ∫ e^{σu} du`, `b = ∫ e^{σu} sin(θu)/θ du`, `c = ∫ e^{σu} (1 − cos θu)/θ² du` over `[0, 1]`.
/// Closed forms are used for `θ ≥ 0.01`; below, the integrands' Taylor series in `θ` (to `θ⁴`)
/// with the moments [`exp_moment`], which avoids the cancellation of the closed forms.
fn sim3_w_coefficients(theta: f64, sigma: f64) -> (f64, f64, f64) {
    let a = if sigma.abs() < 1e-12 {
        1.0
    } else {
        sigma.exp_m1() / sigma
    };
    if theta < 1e-2 {
        let t2 = theta * theta;
        let m = |k| exp_moment(k, sigma);
        let b = m(1) - t2 / 6.0 * m(3) + t2 * t2 / 120.0 * m(5);
        let c = m(2) / 2.0 - t2 / 24.0 * m(4) + t2 * t2 / 720.0 * m(6);
        return (a, b, c);
    }
    let theta2 = theta * theta;
    if sigma.abs() < 1e-12 {
        return (
            1.0,
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        );
    }
    let es = sigma.exp();
    let (st, ct) = theta.sin_cos();
    let denom = sigma * sigma + theta2;
    let int_sin = (es * (sigma * st - theta * ct) + theta) / denom;
    let int_cos = (es * (sigma * ct + theta * st) - sigma) / denom;
    (a, int_sin / theta, (a - int_cos) / theta2)
}

fn sim3_w(omega: &Vec3, sigma: f64) -> Mat3 {
    let (a, b, c) = sim3_w_coefficients(omega.norm(), sigma);
    let w = skew(omega);
    a * Mat3::identity() + b * w + c * w * w
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rotation: Quat::identity(),
            translation: Vec3::zeros(),
            scale: 1.0,
        }
    }

    /// From parts; `scale` must be positive.
    pub fn new(rotation: Quat, translation: Vec3, scale: f64) -> Self {
        Self {
            rotation,
            translation,
            scale,
        }
    }

    /// The rigid part with scale dropped.
    pub fn to_se3(&self) -> Se3 {
        Se3::new(self.rotation, self.translation)
    }

    /// The inverse.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Self {
            rotation: r_inv,
            translation: -(r_inv * self.translation) * s_inv,
            scale: s_inv,
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vec3) -> Vec3 {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Exponential map of `[rho; omega; sigma]`.
    pub fn exp(xi: &Vec7) -> Self {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let omega = Vec3::new(xi[3], xi[4], xi[5]);
        let sigma = xi[6];
        Self {
            rotation: so3_exp(&omega),
            translation: sim3_w(&omega, sigma) * rho,
            scale: sigma.exp(),
        }
    }

    /// Logarithm map to `[rho; omega; sigma]`.
    pub fn log(&self) -> Vec7 {
        let omega = so3_log(&self.rotation);
        let sigma = self.scale.ln();
        let w = sim3_w(&omega, sigma);
        // W is invertible for every |ω| < 2π; fall back to the pseudo-solution otherwise.
        let rho = w.lu().solve(&self.translation).unwrap_or(self.translation);
        Vec7::from_column_slice(&[rho.x, rho.y, rho.z, omega.x, omega.y, omega.z, sigma])
    }

    /// Adjoint matrix: `self · exp(ξ) · self⁻¹ = exp(Ad · ξ)`.
    pub fn adjoint(&self) -> Mat7 {
        let r = self.rotation_matrix();
        let mut ad = Mat7::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.scale * r));
        ad.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(skew(&self.translation) * r));
        ad.fixed_view_mut::<3, 1>(0, 6)
            .copy_from(&(-self.translation));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad[(6, 6)] = 1.0;
        ad
    }

    /// The rotation as a 3x3 matrix.
    pub fn rotation_matrix(&self) -> Mat3 {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// Right-perturbation retraction `self · exp(δ)`.
    pub fn retract(&self, delta: &Vec7) -> Self {
        *self * Self::exp(delta)
    }

    /// Local coordinates `log(self⁻¹ · other)`.
    pub fn local(&self, other: &Self) -> Vec7 {
        (self.inverse() * *other).log()
    }

    /// Geodesic interpolation, `α ∈ [0, 1]`.
    pub fn interpolate(&self, other: &Self, alpha: f64) -> Self {
        self.retract(&(self.local(other) * alpha))
    }
}

impl Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        Sim3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.scale * (self.rotation * rhs.translation) + self.translation,
            scale: self.scale * rhs.scale,
        }
    }
}

impl From<Se3> for Sim3 {
    fn from(p: Se3) -> Self {
        Self {
            rotation: p.rotation,
            translation: p.translation,
            scale: 1.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn se3_exp_of_pure_rotation_about_z() {
        let p = Se3::exp(&Vec6::new(
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
        ));
        let x = p.transform_point(&Vec3::x());
        assert_relative_eq!(x, Vec3::y(), epsilon = 1e-12);
    }

    #[test]
    fn so3_log_near_pi() {
        let omega = Vec3::new(0.0, 0.0, std::f64::consts::PI - 1e-9);
        let back = so3_log(&so3_exp(&omega));
        assert_relative_eq!(back.norm(), omega.norm(), epsilon = 1e-8);
    }

    #[test]
    fn sim3_w_limits_are_continuous() {
        // Either side of every branch switch (θ = 0.01, σ = 1e-12) the coefficients agree.
        let pairs = [
            ((1e-2 - 1e-14, 0.3), (1e-2 + 1e-14, 0.3)),
            ((1e-2 - 1e-14, -2.0), (1e-2 + 1e-14, -2.0)),
            ((1e-2 - 1e-14, 0.0), (1e-2 + 1e-14, 0.0)),
            ((0.5, 0.5e-12), (0.5, 2e-12)),
            ((1e-3, 0.5e-12), (1e-3, 2e-12)),
        ];
        for ((t1, s1), (t2, s2)) in pairs {
            let (a, b, c) = sim3_w_coefficients(t1, s1);
            let (a2, b2, c2) = sim3_w_coefficients(t2, s2);
            let d = [(a - a2).abs(), (b - b2).abs(), (c - c2).abs()];
            assert!(d.iter().all(|&x| x < 1e-11), "θ={t1} σ={s1}: {d:?}");
        }
    }

    #[test]
    fn sim3_w_matches_quadrature() {
        let omega = Vec3::new(0.3, -0.5, 0.9);
        let sigma = 0.4;
        let n = 20000;
        let mut acc = Mat3::zeros();
        for k in 0..n {
            let u = (k as f64 + 0.5) / n as f64;
            acc += (sigma * u).exp() * so3_exp(&(omega * u)).to_rotation_matrix().into_inner();
        }
        acc /= n as f64;
        assert_relative_eq!(acc, sim3_w(&omega, sigma), epsilon = 1e-7);
    }
}
