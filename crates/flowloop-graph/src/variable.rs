//! Pose variables (SE(2), SE(3), Sim(3)) and the residuals of relative-pose edges with their
//! analytic Jacobians under right perturbations `x ⊕ δ = x · exp(δ)`.
//!
//! Two residuals per edge `(i, j)` with measurement `z = x̃_i⁻¹ x̃_j`:
//!
//! - the **tangent error** `e = [t(E); log R(E) (; ln s(E))]` of `E = z⁻¹ · x_i⁻¹ · x_j`, whose
//!   information matrix is the g2o one (translation first, then rotation, then log-scale);
//! - the **chordal residual** of SE-Sync, `[√τ (t_j − t_i − R_i t̃); √κ vec(R_j − R_i R̃)]`, whose
//!   squared norm is the edge's term of the SE-Sync objective (SE(2) folds the 2x2 rotation
//!   difference into `√(2κ) [cos φ − 1, sin φ]`, the same norm).

use flowloop_geometry::{Mat3, Quat, Se3, Sim3, Vec3, na, skew, so3_log, so3_right_jacobian_inv};

/// Most rows any residual of this module has (the SE(3) chordal residual: 3 + 9).
pub const MAX_ROWS: usize = 12;

/// A residual (rows `0..rows`, the rest zero) with its Jacobians with respect to right
/// perturbations of the `from` and `to` poses.
#[derive(Clone, Copy, Debug)]
pub struct ResidualJacobians<const D: usize> {
    /// Number of used rows.
    pub rows: usize,
    /// Residual vector, zero below `rows`.
    pub residual: na::SVector<f64, MAX_ROWS>,
    /// `∂r/∂δ_from`.
    pub jac_from: na::SMatrix<f64, MAX_ROWS, D>,
    /// `∂r/∂δ_to`.
    pub jac_to: na::SMatrix<f64, MAX_ROWS, D>,
}

impl<const D: usize> ResidualJacobians<D> {
    fn zeros(rows: usize) -> Self {
        Self {
            rows,
            residual: na::SVector::zeros(),
            jac_from: na::SMatrix::zeros(),
            jac_to: na::SMatrix::zeros(),
        }
    }

    /// Left-multiplies residual and Jacobians by `w` (a `D x D` square-root information).
    pub fn whiten(&mut self, w: &na::SMatrix<f64, D, D>) {
        let r = w * self.residual.fixed_rows::<D>(0);
        self.residual.fixed_rows_mut::<D>(0).copy_from(&r);
        let jf = w * self.jac_from.fixed_rows::<D>(0);
        self.jac_from.fixed_rows_mut::<D>(0).copy_from(&jf);
        let jt = w * self.jac_to.fixed_rows::<D>(0);
        self.jac_to.fixed_rows_mut::<D>(0).copy_from(&jt);
    }
}

/// A pose type the graph optimiser works on. `D` is the tangent dimension.
pub trait PoseVariable<const D: usize>:
    Copy + Clone + std::fmt::Debug + PartialEq + Send + Sync + 'static
{
    /// Human-readable group name.
    const NAME: &'static str;
    /// Dimension of the rotation matrices (2 or 3).
    const ROT_DIM: usize;

    /// The identity.
    fn identity() -> Self;
    /// `self · other`.
    fn compose(&self, other: &Self) -> Self;
    /// The inverse.
    fn inverse(&self) -> Self;
    /// `self · exp(δ)`.
    fn retract(&self, delta: &na::SVector<f64, D>) -> Self;
    /// `log(self⁻¹ · other)`.
    fn local(&self, other: &Self) -> na::SVector<f64, D>;
    /// Rotation as a 3x3 matrix (SE(2): embedded in the upper-left block, 1 at (2, 2)).
    fn rotation3(&self) -> Mat3;
    /// Translation as a 3-vector (SE(2): z = 0).
    fn translation3(&self) -> Vec3;
    /// Builds a pose from a rotation (already in SO(d), padded as in [`Self::rotation3`]) and a
    /// translation; `None` where the group has more parts (Sim(3) scale).
    fn from_rotation_translation(r: &Mat3, t: &Vec3) -> Option<Self>;
    /// True if every component is finite.
    fn is_finite(&self) -> bool;

    /// The tangent error `e` of `z⁻¹ x_i⁻¹ x_j` and its Jacobians (rows `0..D`).
    fn between_error(xi: &Self, xj: &Self, z: &Self) -> ResidualJacobians<D>;

    /// The SE-Sync chordal residual weighted by `√κ`, `√τ`, and its Jacobians; `None` where
    /// the objective is not defined (Sim(3)).
    fn chordal_residual(
        xi: &Self,
        xj: &Self,
        z: &Self,
        kappa: f64,
        tau: f64,
    ) -> Option<ResidualJacobians<D>>;

    /// SE-Sync's isotropic weights `(κ, τ)` from an information matrix (see the module docs of
    /// [`crate`]); `None` for Sim(3).
    fn isotropic_weights(information: &na::SMatrix<f64, D, D>) -> Option<(f64, f64)>;
}

/// A planar rigid transform `b_from_a` in SE(2): `p_b = R(θ) p_a + t`.
///
/// Tangent order `[x, y, θ]` (translation first, as for [`Se3`]), right perturbation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se2 {
    /// Rotation angle in radians.
    pub angle: f64,
    /// Translation.
    pub translation: na::Vector2<f64>,
}

/// Wraps an angle into `(−π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

fn rot2(a: f64) -> na::Matrix2<f64> {
    let (s, c) = a.sin_cos();
    na::Matrix2::new(c, -s, s, c)
}

/// `J = [[0, −1], [1, 0]]`, the generator of SO(2).
fn j2() -> na::Matrix2<f64> {
    na::Matrix2::new(0.0, -1.0, 1.0, 0.0)
}

/// `V(θ)` of the SE(2) exponential.
fn se2_v(theta: f64) -> na::Matrix2<f64> {
    let (a, b) = if theta.abs() < 1e-8 {
        (1.0 - theta * theta / 6.0, theta / 2.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / theta)
    };
    na::Matrix2::new(a, -b, b, a)
}

impl Se2 {
    /// From an angle and a translation.
    pub fn new(angle: f64, x: f64, y: f64) -> Self {
        Self {
            angle,
            translation: na::Vector2::new(x, y),
        }
    }

    /// The rotation matrix.
    pub fn rotation_matrix(&self) -> na::Matrix2<f64> {
        rot2(self.angle)
    }

    /// Exponential of `[x, y, θ]`.
    pub fn exp(xi: &na::Vector3<f64>) -> Self {
        let t = se2_v(xi[2]) * na::Vector2::new(xi[0], xi[1]);
        Self {
            angle: xi[2],
            translation: t,
        }
    }

    /// Logarithm to `[x, y, θ]` with `θ ∈ (−π, π]`.
    pub fn log(&self) -> na::Vector3<f64> {
        let th = wrap_angle(self.angle);
        let rho = se2_v(th)
            .try_inverse()
            .map_or(self.translation, |v| v * self.translation);
        na::Vector3::new(rho.x, rho.y, th)
    }
}

impl PoseVariable<3> for Se2 {
    const NAME: &'static str = "SE(2)";
    const ROT_DIM: usize = 2;

    fn identity() -> Self {
        Self::new(0.0, 0.0, 0.0)
    }
    fn compose(&self, o: &Self) -> Self {
        Self {
            angle: wrap_angle(self.angle + o.angle),
            translation: self.translation + self.rotation_matrix() * o.translation,
        }
    }
    fn inverse(&self) -> Self {
        Self {
            angle: -self.angle,
            translation: -(rot2(-self.angle) * self.translation),
        }
    }
    fn retract(&self, d: &na::Vector3<f64>) -> Self {
        self.compose(&Self::exp(d))
    }
    fn local(&self, o: &Self) -> na::Vector3<f64> {
        self.inverse().compose(o).log()
    }
    fn rotation3(&self) -> Mat3 {
        let r = self.rotation_matrix();
        Mat3::new(
            r[(0, 0)],
            r[(0, 1)],
            0.0,
            r[(1, 0)],
            r[(1, 1)],
            0.0,
            0.0,
            0.0,
            1.0,
        )
    }
    fn translation3(&self) -> Vec3 {
        Vec3::new(self.translation.x, self.translation.y, 0.0)
    }
    fn from_rotation_translation(r: &Mat3, t: &Vec3) -> Option<Self> {
        Some(Self::new(r[(1, 0)].atan2(r[(0, 0)]), t.x, t.y))
    }
    fn is_finite(&self) -> bool {
        self.angle.is_finite() && self.translation.iter().all(|v| v.is_finite())
    }

    fn between_error(xi: &Self, xj: &Self, z: &Self) -> ResidualJacobians<3> {
        let ri_t = rot2(-xi.angle);
        let rz_t = rot2(-z.angle);
        let a = ri_t * (xj.translation - xi.translation);
        let et = rz_t * (a - z.translation);
        let phi = xj.angle - xi.angle - z.angle;
        let mut out = ResidualJacobians::zeros(3);
        out.residual[0] = et.x;
        out.residual[1] = et.y;
        out.residual[2] = wrap_angle(phi);
        // ∂e_t/∂ρ_j = R(φ), ∂e_t/∂ρ_i = −R̃ᵀ, ∂e_t/∂ω_i = −R̃ᵀ J a; ∂e_θ/∂ω = ±1.
        out.jac_to
            .fixed_view_mut::<2, 2>(0, 0)
            .copy_from(&rot2(phi));
        out.jac_to[(2, 2)] = 1.0;
        out.jac_from
            .fixed_view_mut::<2, 2>(0, 0)
            .copy_from(&(-rz_t));
        out.jac_from
            .fixed_view_mut::<2, 1>(0, 2)
            .copy_from(&(-(rz_t * j2() * a)));
        out.jac_from[(2, 2)] = -1.0;
        out
    }

    fn chordal_residual(
        xi: &Self,
        xj: &Self,
        z: &Self,
        kappa: f64,
        tau: f64,
    ) -> Option<ResidualJacobians<3>> {
        let st = tau.sqrt();
        let sk = (2.0 * kappa).sqrt();
        let ri = xi.rotation_matrix();
        let rt = xj.translation - xi.translation - ri * z.translation;
        let phi = xj.angle - xi.angle - z.angle;
        let (s, c) = phi.sin_cos();
        let mut out = ResidualJacobians::zeros(4);
        out.residual[0] = st * rt.x;
        out.residual[1] = st * rt.y;
        out.residual[2] = sk * (c - 1.0);
        out.residual[3] = sk * s;
        out.jac_to
            .fixed_view_mut::<2, 2>(0, 0)
            .copy_from(&(st * xj.rotation_matrix()));
        out.jac_from
            .fixed_view_mut::<2, 2>(0, 0)
            .copy_from(&(-st * ri));
        out.jac_from
            .fixed_view_mut::<2, 1>(0, 2)
            .copy_from(&(-st * ri * j2() * z.translation));
        out.jac_to[(2, 2)] = -sk * s;
        out.jac_to[(3, 2)] = sk * c;
        out.jac_from[(2, 2)] = sk * s;
        out.jac_from[(3, 2)] = -sk * c;
        Some(out)
    }

    fn isotropic_weights(info: &na::Matrix3<f64>) -> Option<(f64, f64)> {
        let itt = info.fixed_view::<2, 2>(0, 0).into_owned();
        let tau = 2.0 / itt.try_inverse()?.trace();
        Some((info[(2, 2)], tau))
    }
}

/// Rotation matrix of a quaternion.
fn rmat(q: &Quat) -> Mat3 {
    q.to_rotation_matrix().into_inner()
}

/// `vec(M)` column-major into `dst[offset..offset + 9]`, scaled.
fn put_vec9<const R: usize>(dst: &mut na::SVector<f64, R>, offset: usize, m: &Mat3, scale: f64) {
    for c in 0..3 {
        for r in 0..3 {
            dst[offset + 3 * c + r] = scale * m[(r, c)];
        }
    }
}

/// The SE(3) chordal residual from rotation matrices and translations of `x_i`, `x_j`, `z`.
#[allow(clippy::too_many_arguments)]
fn chordal3<const D: usize>(
    ri: &Mat3,
    ti: &Vec3,
    rj: &Mat3,
    tj: &Vec3,
    rz: &Mat3,
    tz: &Vec3,
    kappa: f64,
    tau: f64,
) -> ResidualJacobians<D> {
    let st = tau.sqrt();
    let sk = kappa.sqrt();
    let mut out = ResidualJacobians::<D>::zeros(12);
    let rt = tj - ti - ri * tz;
    out.residual.fixed_rows_mut::<3>(0).copy_from(&(st * rt));
    let dr = rj - ri * rz;
    put_vec9(&mut out.residual, 3, &dr, sk);
    out.jac_to
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(st * rj));
    out.jac_from
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-st * ri));
    out.jac_from
        .fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(st * ri * skew(tz)));
    for k in 0..3 {
        let ek = skew(&Vec3::ith(k, 1.0));
        let mut col = na::SVector::<f64, MAX_ROWS>::zeros();
        put_vec9(&mut col, 3, &(rj * ek), sk);
        out.jac_to
            .fixed_view_mut::<9, 1>(3, 3 + k)
            .copy_from(&col.fixed_rows::<9>(3));
        put_vec9(&mut col, 3, &(ri * ek * rz), -sk);
        out.jac_from
            .fixed_view_mut::<9, 1>(3, 3 + k)
            .copy_from(&col.fixed_rows::<9>(3));
    }
    out
}

fn isotropic3(info: &na::SMatrix<f64, 6, 6>) -> Option<(f64, f64)> {
    let itt = info.fixed_view::<3, 3>(0, 0).into_owned();
    let irr = info.fixed_view::<3, 3>(3, 3).into_owned();
    let tau = 3.0 / itt.try_inverse()?.trace();
    let kappa = 3.0 / (2.0 * irr.try_inverse()?.trace());
    Some((kappa, tau))
}

impl PoseVariable<6> for Se3 {
    const NAME: &'static str = "SE(3)";
    const ROT_DIM: usize = 3;

    fn identity() -> Self {
        Se3::identity()
    }
    fn compose(&self, o: &Self) -> Self {
        *self * *o
    }
    fn inverse(&self) -> Self {
        Se3::inverse(self)
    }
    fn retract(&self, d: &na::SVector<f64, 6>) -> Self {
        let mut p = Se3::retract(self, d);
        p.rotation.renormalize_fast();
        p
    }
    fn local(&self, o: &Self) -> na::SVector<f64, 6> {
        Se3::local(self, o)
    }
    fn rotation3(&self) -> Mat3 {
        self.rotation_matrix()
    }
    fn translation3(&self) -> Vec3 {
        self.translation
    }
    fn from_rotation_translation(r: &Mat3, t: &Vec3) -> Option<Self> {
        Some(Se3::from_rotation_matrix(r, *t))
    }
    fn is_finite(&self) -> bool {
        Se3::is_finite(self)
    }

    fn between_error(xi: &Self, xj: &Self, z: &Self) -> ResidualJacobians<6> {
        let ri = rmat(&xi.rotation);
        let rj = rmat(&xj.rotation);
        let rz_t = rmat(&z.rotation).transpose();
        let a = ri.transpose() * (xj.translation - xi.translation);
        let et = rz_t * (a - z.translation);
        let re = rz_t * ri.transpose() * rj;
        let er = so3_log(&(z.rotation.inverse() * xi.rotation.inverse() * xj.rotation));
        let jinv = so3_right_jacobian_inv(&er);
        let mut out = ResidualJacobians::zeros(6);
        out.residual.fixed_rows_mut::<3>(0).copy_from(&et);
        out.residual.fixed_rows_mut::<3>(3).copy_from(&er);
        out.jac_to.fixed_view_mut::<3, 3>(0, 0).copy_from(&re);
        out.jac_to.fixed_view_mut::<3, 3>(3, 3).copy_from(&jinv);
        out.jac_from
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-rz_t));
        out.jac_from
            .fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(rz_t * skew(&a)));
        out.jac_from
            .fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(-jinv * rj.transpose() * ri));
        out
    }

    fn chordal_residual(
        xi: &Self,
        xj: &Self,
        z: &Self,
        kappa: f64,
        tau: f64,
    ) -> Option<ResidualJacobians<6>> {
        Some(chordal3(
            &rmat(&xi.rotation),
            &xi.translation,
            &rmat(&xj.rotation),
            &xj.translation,
            &rmat(&z.rotation),
            &z.translation,
            kappa,
            tau,
        ))
    }

    fn isotropic_weights(info: &na::SMatrix<f64, 6, 6>) -> Option<(f64, f64)> {
        isotropic3(info)
    }
}

impl PoseVariable<7> for Sim3 {
    const NAME: &'static str = "Sim(3)";
    const ROT_DIM: usize = 3;

    fn identity() -> Self {
        Sim3::identity()
    }
    fn compose(&self, o: &Self) -> Self {
        *self * *o
    }
    fn inverse(&self) -> Self {
        Sim3::inverse(self)
    }
    fn retract(&self, d: &na::SVector<f64, 7>) -> Self {
        let mut p = Sim3::retract(self, d);
        p.rotation.renormalize_fast();
        p
    }
    fn local(&self, o: &Self) -> na::SVector<f64, 7> {
        Sim3::local(self, o)
    }
    fn rotation3(&self) -> Mat3 {
        self.rotation_matrix()
    }
    fn translation3(&self) -> Vec3 {
        self.translation
    }
    fn from_rotation_translation(_r: &Mat3, _t: &Vec3) -> Option<Self> {
        None
    }
    fn is_finite(&self) -> bool {
        self.translation.iter().all(|v| v.is_finite())
            && self.rotation.coords.iter().all(|v| v.is_finite())
            && self.scale.is_finite()
            && self.scale > 0.0
    }

    fn between_error(xi: &Self, xj: &Self, z: &Self) -> ResidualJacobians<7> {
        let ri = rmat(&xi.rotation);
        let rj = rmat(&xj.rotation);
        let rz_t = rmat(&z.rotation).transpose();
        let a = ri.transpose() * (xj.translation - xi.translation) / xi.scale;
        let et = rz_t * (a - z.translation) / z.scale;
        let re = rz_t * ri.transpose() * rj;
        let er = so3_log(&(z.rotation.inverse() * xi.rotation.inverse() * xj.rotation));
        let es = xj.scale.ln() - xi.scale.ln() - z.scale.ln();
        let jinv = so3_right_jacobian_inv(&er);
        let s_e = xj.scale / (xi.scale * z.scale);
        let mut out = ResidualJacobians::zeros(7);
        out.residual.fixed_rows_mut::<3>(0).copy_from(&et);
        out.residual.fixed_rows_mut::<3>(3).copy_from(&er);
        out.residual[6] = es;
        out.jac_to
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(s_e * re));
        out.jac_to.fixed_view_mut::<3, 3>(3, 3).copy_from(&jinv);
        out.jac_to[(6, 6)] = 1.0;
        out.jac_from
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-rz_t / z.scale));
        out.jac_from
            .fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(rz_t * skew(&a) / z.scale));
        out.jac_from
            .fixed_view_mut::<3, 1>(0, 6)
            .copy_from(&(-(rz_t * a) / z.scale));
        out.jac_from
            .fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(-jinv * rj.transpose() * ri));
        out.jac_from[(6, 6)] = -1.0;
        out
    }

    fn chordal_residual(
        _xi: &Self,
        _xj: &Self,
        _z: &Self,
        _kappa: f64,
        _tau: f64,
    ) -> Option<ResidualJacobians<7>> {
        None
    }

    fn isotropic_weights(_info: &na::SMatrix<f64, 7, 7>) -> Option<(f64, f64)> {
        None
    }
}

/// Nearest rotation (Frobenius norm) to a 3x3 matrix, by SVD with the determinant fixed to +1.
pub fn project_to_so3(m: &Mat3) -> Mat3 {
    let svd = m.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let d = (u * v_t).determinant();
            let fix = Mat3::from_diagonal(&Vec3::new(1.0, 1.0, d.signum()));
            u * fix * v_t
        }
        _ => Mat3::identity(),
    }
}

/// Nearest rotation to the upper-left 2x2 block, embedded as in [`PoseVariable::rotation3`].
pub fn project_to_so2(m: &Mat3) -> Mat3 {
    let a = (m[(1, 0)] - m[(0, 1)]).atan2(m[(0, 0)] + m[(1, 1)]);
    Se2::new(a, 0.0, 0.0).rotation3()
}
