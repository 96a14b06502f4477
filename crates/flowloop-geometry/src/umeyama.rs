//! Umeyama's least-squares similarity between two point sets (Umeyama 1991), the one
//! implementation that trajectory alignment (`flowloop-eval`), loop verification and the
//! recordings' running ATE use.
//!
//! For points `x_i` and `y_i`, `i = 1..n`, it finds `R, t, c` minimising `Σ ‖y_i − (c R x_i + t)‖²`:
//! `Σ_xy = (1/n) Σ (y_i − ȳ)(x_i − x̄)ᵀ = U D Vᵀ`, `S = diag(1, 1, ±1)` (−1 on the smallest singular
//! value if `det U · det V < 0`), `R = U S Vᵀ`, `c = tr(D S) / σ_x²` with
//! `σ_x² = (1/n) Σ ‖x_i − x̄‖²` (`c = 1` for a rigid fit), `t = ȳ − c R x̄`. It fails (as evo's
//! does) when fewer than two singular values of `Σ_xy` exceed machine epsilon, i.e. when the
//! points are (nearly) collinear or coincide.

use crate::{Mat3, Vec3};

/// Why an Umeyama fit is impossible.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct UmeyamaError(pub String);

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
/// points `x` onto `y`: minimises `Σ ‖y_i − (c R x_i + t)‖²` with `R = U S Vᵀ` from the SVD of the
/// cross-covariance (`S` flips the smallest axis when `U Vᵀ` would be a reflection),
/// `c = tr(D S) / σ_x²`, `t = ȳ − c R x̄`.
///
/// # Errors
/// [`UmeyamaError`] if the point sets differ in length, are empty, or their covariance has rank
/// below 2.
pub fn umeyama(x: &[Vec3], y: &[Vec3], with_scale: bool) -> Result<Umeyama, UmeyamaError> {
    if x.len() != y.len() || x.is_empty() {
        return Err(UmeyamaError(format!(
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
        return Err(UmeyamaError("SVD of the covariance failed".into()));
    };
    let d = svd.singular_values;
    if d.iter().filter(|&&s| s > f64::EPSILON).count() < 2 {
        return Err(UmeyamaError(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Quat;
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
        assert!(matches!(umeyama(&x, &x, true), Err(UmeyamaError(_))));
    }
}
