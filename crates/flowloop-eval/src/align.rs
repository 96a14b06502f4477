//! Aligning an estimate to the reference before computing errors, with evo's exact semantics.
//!
//! - **None**: poses as given.
//! - **Origin** (`--align_origin`): `T = ref₀ · est₀⁻¹` (with `est₀⁻¹ = [Rᵀ | −Rᵀt]`) is applied on
//!   the left of every estimated pose, so the first poses coincide.
//! - **SE(3)** (`-a`) and **Sim(3)** (`-as`): Umeyama (1991) on the *positions only*, finding
//!   `R, t, c` minimising `Σ ‖y_i − (c R x_i + t)‖²` with `x` the estimate and `y` the reference:
//!   `Σ_xy = (1/n) Σ (y_i − ȳ)(x_i − x̄)ᵀ = U D Vᵀ`, `S = diag(1, 1, ±1)` (−1 if `det U · det V < 0`),
//!   `R = U S Vᵀ`, `c = tr(D S) / σ_x²` with `σ_x² = (1/n) Σ ‖x_i − x̄‖²` (`c = 1` for SE(3)),
//!   `t = ȳ − c R x̄`. The estimate is then scaled about the world origin (`p ← c p`, rotations
//!   unchanged) and transformed rigidly (`R_i ← R R_i`, `p ← R p + t`), which is what evo's
//!   `traj.scale(c); traj.transform(se3(R, t))` does.
//! - **Scale only** (`-s` without `-a`): the same Umeyama fit with scale, of which only `c` is
//!   applied (`p ← c p`).
//!
//! Umeyama fails (as in evo) when fewer than two singular values of `Σ_xy` exceed machine epsilon,
//! i.e. when the positions are (nearly) collinear or coincide.

use super::EvalError;
use super::io::PoseSeries;
use flowloop_geometry::{Mat3, Quat, Sim3, Vec3, na};

/// Which alignment to apply to the estimate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// No alignment.
    #[default]
    None,
    /// Make the first estimated pose equal the first reference pose.
    Origin,
    /// Rigid Umeyama alignment of the positions.
    Se3,
    /// Similarity Umeyama alignment of the positions (rigid plus scale).
    Sim3,
    /// Scale only, from the similarity Umeyama fit.
    Scale,
}

impl Alignment {
    /// The lowercase name (`none`, `origin`, `se3`, `sim3`, `scale`).
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Origin => "origin",
            Self::Se3 => "se3",
            Self::Sim3 => "sim3",
            Self::Scale => "scale",
        }
    }

    /// True if the alignment estimates a scale (Sim(3) or scale only).
    pub fn corrects_scale(self) -> bool {
        matches!(self, Self::Sim3 | Self::Scale)
    }
}

impl std::str::FromStr for Alignment {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "none" => Ok(Self::None),
            "origin" => Ok(Self::Origin),
            "se3" => Ok(Self::Se3),
            "sim3" => Ok(Self::Sim3),
            "scale" => Ok(Self::Scale),
            other => Err(format!(
                "unknown alignment '{other}' (none, origin, se3, sim3, scale)"
            )),
        }
    }
}

/// A transform `p ↦ R (s p) + t` applied to the estimate (`rotation` may be a slightly
/// non-orthonormal matrix for origin alignment of raw KITTI poses, as in evo).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignmentTransform {
    /// Rotation block.
    pub rotation: Mat3,
    /// Translation.
    pub translation: Vec3,
    /// Scale applied to the estimate's positions before the rigid part.
    pub scale: f64,
}

impl AlignmentTransform {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rotation: Mat3::identity(),
            translation: Vec3::zeros(),
            scale: 1.0,
        }
    }

    /// As a [`Sim3`] (`x ↦ s R x + t`; the rotation is projected to the nearest rotation).
    pub fn to_sim3(&self) -> Sim3 {
        let rot = na::Rotation3::from_matrix(&self.rotation);
        Sim3::new(
            Quat::from_rotation_matrix(&rot),
            self.translation,
            self.scale,
        )
    }

    /// Applies the transform to every pose of `series`.
    pub fn apply(&self, series: &mut PoseSeries) {
        let (rotations, positions) = series.parts_mut();
        for (r, p) in rotations.iter_mut().zip(positions.iter_mut()) {
            *r = self.rotation * *r;
            *p = self.rotation * (*p * self.scale) + self.translation;
        }
    }
}

/// The result of an Umeyama fit `y ≈ c R x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Umeyama {
    /// Rotation `R`.
    pub rotation: Mat3,
    /// Translation `t`.
    pub translation: Vec3,
    /// Scale `c` (1 when fitted without scale).
    pub scale: f64,
}

impl Umeyama {
    /// The fitted transform of one point: `c R x + t`.
    pub fn transform_point(&self, x: &Vec3) -> Vec3 {
        self.rotation * (x * self.scale) + self.translation
    }
}

/// Umeyama's least-squares similarity (or rigid, `with_scale = false`) transform taking the
/// points `x` onto `y` (see the [module docs](self)).
///
/// # Errors
/// [`EvalError::Degenerate`] if the point sets differ in length, are empty, or their covariance has
/// rank below 2.
pub fn umeyama(x: &[Vec3], y: &[Vec3], with_scale: bool) -> Result<Umeyama, EvalError> {
    if x.len() != y.len() || x.is_empty() {
        return Err(EvalError::Degenerate(format!(
            "Umeyama needs two equally long, non-empty point sets ({} and {} points)",
            x.len(),
            y.len()
        )));
    }
    let n = x.len() as f64;
    let mean_x = x.iter().fold(Vec3::zeros(), |a, p| a + p) / n;
    let mean_y = y.iter().fold(Vec3::zeros(), |a, p| a + p) / n;
    let mut sigma_x = 0.0;
    let mut cov = Mat3::zeros();
    for (px, py) in x.iter().zip(y) {
        let dx = px - mean_x;
        let dy = py - mean_y;
        sigma_x += dx.norm_squared();
        cov += dy * dx.transpose();
    }
    sigma_x /= n;
    cov /= n;
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(EvalError::Degenerate("SVD of the covariance failed".into()));
    };
    let d = svd.singular_values;
    if d.iter().filter(|&&s| s > f64::EPSILON).count() < 2 {
        return Err(EvalError::Degenerate(
            "covariance rank below 2 (positions collinear or constant): Umeyama alignment is not \
             possible"
                .into(),
        ));
    }
    // S flips the axis of the smallest singular value when U Vᵀ would be a reflection.
    let mut s = [1.0; 3];
    if u.determinant() * v_t.determinant() < 0.0 {
        s[d.imin()] = -1.0;
    }
    let s_mat = Mat3::from_diagonal(&Vec3::new(s[0], s[1], s[2]));
    let rotation = u * s_mat * v_t;
    let scale = if with_scale {
        (d[0] * s[0] + d[1] * s[1] + d[2] * s[2]) / sigma_x
    } else {
        1.0
    };
    let translation = mean_y - rotation * mean_x * scale;
    Ok(Umeyama {
        rotation,
        translation,
        scale,
    })
}

/// Aligns `estimate` to `reference` in place (the two must be paired already) and returns the
/// transform that was applied.
///
/// # Errors
/// [`EvalError::Degenerate`] if Umeyama is impossible, or either series is empty.
pub fn align(
    reference: &PoseSeries,
    estimate: &mut PoseSeries,
    alignment: Alignment,
) -> Result<AlignmentTransform, EvalError> {
    let transform = match alignment {
        Alignment::None => AlignmentTransform::identity(),
        Alignment::Origin => {
            if reference.is_empty() || estimate.is_empty() {
                return Err(EvalError::Degenerate(
                    "cannot align the origin of an empty trajectory".into(),
                ));
            }
            let (r_ref, t_ref) = (reference.rotations()[0], reference.positions()[0]);
            let (r_est, t_est) = (estimate.rotations()[0], estimate.positions()[0]);
            let r_inv = r_est.transpose();
            let t_inv = -(r_inv * t_est);
            AlignmentTransform {
                rotation: r_ref * r_inv,
                translation: r_ref * t_inv + t_ref,
                scale: 1.0,
            }
        }
        Alignment::Se3 | Alignment::Sim3 | Alignment::Scale => {
            let fit = umeyama(
                estimate.positions(),
                reference.positions(),
                alignment.corrects_scale(),
            )?;
            if alignment == Alignment::Scale {
                AlignmentTransform {
                    scale: fit.scale,
                    ..AlignmentTransform::identity()
                }
            } else {
                AlignmentTransform {
                    rotation: fit.rotation,
                    translation: fit.translation,
                    scale: fit.scale,
                }
            }
        }
    };
    transform.apply(estimate);
    Ok(transform)
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowloop_geometry::Se3;
    use approx::assert_relative_eq;

    fn helix(n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let a = i as f64 * 0.3;
                Vec3::new(a.cos() * 3.0, a.sin() * 2.0, 0.1 * i as f64)
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let x = helix(50);
        let q = Quat::from_euler_angles(0.3, -0.7, 1.9);
        let (s, t) = (2.5, Vec3::new(1.0, -4.0, 0.5));
        let y: Vec<Vec3> = x.iter().map(|p| q * p * s + t).collect();
        let fit = umeyama(&x, &y, true).unwrap();
        assert_relative_eq!(
            fit.rotation,
            q.to_rotation_matrix().into_inner(),
            epsilon = 1e-12
        );
        assert_relative_eq!(fit.translation, t, epsilon = 1e-11);
        assert_relative_eq!(fit.scale, s, epsilon = 1e-12);
        let rigid = umeyama(&x, &y, false).unwrap();
        assert_eq!(rigid.scale, 1.0);
        assert_relative_eq!(rigid.rotation, fit.rotation, epsilon = 1e-12);
    }

    #[test]
    fn umeyama_never_returns_a_reflection() {
        let x = helix(30);
        let y: Vec<Vec3> = x.iter().map(|p| Vec3::new(p.x, p.y, -p.z)).collect();
        let fit = umeyama(&x, &y, false).unwrap();
        assert_relative_eq!(fit.rotation.determinant(), 1.0, epsilon = 1e-12);
    }

    #[test]
    fn umeyama_rejects_collinear_points() {
        let x: Vec<Vec3> = (0..10).map(|i| Vec3::new(i as f64, 0.0, 0.0)).collect();
        assert!(matches!(
            umeyama(&x, &x, true),
            Err(EvalError::Degenerate(_))
        ));
    }

    #[test]
    fn origin_alignment_makes_first_poses_equal() {
        let reference = PoseSeries::from_poses(
            &[
                Se3::new(
                    Quat::from_euler_angles(0.1, 0.2, 0.3),
                    Vec3::new(1.0, 2.0, 3.0),
                ),
                Se3::identity(),
            ],
            None,
        );
        let mut estimate = PoseSeries::from_poses(
            &[
                Se3::new(
                    Quat::from_euler_angles(-0.4, 0.0, 0.9),
                    Vec3::new(-1.0, 0.5, 0.0),
                ),
                Se3::identity(),
            ],
            None,
        );
        align(&reference, &mut estimate, Alignment::Origin).unwrap();
        assert_relative_eq!(
            estimate.rotations()[0],
            reference.rotations()[0],
            epsilon = 1e-12
        );
        assert_relative_eq!(
            estimate.positions()[0],
            reference.positions()[0],
            epsilon = 1e-12
        );
    }
}
