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
use flowloop_geometry::{Mat3, Quat, Sim3, Vec3, na, umeyama};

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
    use approx::assert_relative_eq;
    use flowloop_geometry::Se3;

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
