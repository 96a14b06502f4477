//! Calibrated two-view relative pose on kornia-3d (5-point essential + RANSAC, cheirality check,
//! triangulation), converted to this crate's types. Shared by odometry and loop verification.

use crate::geometry::{Mat3, PinholeIntrinsics, Se3, Vec3};
use kornia_3d::pose::{
    EssentialNister5ptSolver, LmRefiner, RansacParams, TwoViewEstimator, TwoViewModel,
};
use kornia_algebra::{Mat3F64, Vec2F64};

/// Why no relative pose could be estimated.
#[derive(Debug, thiserror::Error)]
pub enum TwoViewError {
    /// Too few correspondences.
    #[error("{found} correspondences, at least {needed} needed")]
    TooFew {
        /// Correspondences given.
        found: usize,
        /// Minimum required.
        needed: usize,
    },
    /// kornia-3d found no model (RANSAC failure, ambiguous cheirality, degenerate motion).
    #[error("two-view estimation failed: {0}")]
    Estimation(String),
}

/// A calibrated relative pose with its support.
#[derive(Clone, Debug)]
pub struct TwoViewPose {
    /// `cam2_from_cam1` with a unit-length translation.
    pub cam2_from_cam1: Se3,
    /// Inlier mask over the input correspondences.
    pub inliers: Vec<bool>,
    /// True if kornia-3d preferred a homography (dominant plane or near-pure rotation) and the
    /// pose comes from its decomposition.
    pub from_homography: bool,
    /// Triangulated inlier points in camera-1 coordinates (unit baseline) with their input index.
    pub points: Vec<(usize, Vec3)>,
}

impl TwoViewPose {
    /// Number of inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// A homography model is used only if it has more than this fraction of the essential model's
/// inliers (kornia's default 0.8 picks it too often on road scenes with a dominant ground plane).
const HOMOGRAPHY_PREFERENCE: f64 = 0.95;

fn k_to_kornia(k: &PinholeIntrinsics) -> Mat3F64 {
    // Column-major.
    Mat3F64::from_cols_array(&[k.fx, 0.0, 0.0, 0.0, k.fy, 0.0, k.cx, k.cy, 1.0])
}

fn mat_from_kornia(m: &Mat3F64) -> Mat3 {
    let a = m.0.to_cols_array();
    Mat3::from_column_slice(&a)
}

/// RANSAC settings of [`relative_pose_5pt`].
#[derive(Clone, Copy, Debug)]
pub struct TwoViewParams {
    /// Sampson-distance inlier threshold, pixels.
    pub threshold_px: f64,
    /// RANSAC iteration cap.
    pub max_iterations: usize,
    /// Fewest inliers for an accepted model.
    pub min_inliers: usize,
    /// RANSAC seed (runs are deterministic).
    pub seed: u64,
}

/// Estimates `cam2_from_cam1` (unit translation) from pixel correspondences `x1[i] <-> x2[i]` of
/// two views with intrinsics `k1`, `k2` (undistorted pixels), with kornia-3d's Nistér 5-point
/// solver inside RANSAC, its cheirality vote and its Levenberg-Marquardt refinement.
///
/// # Errors
/// [`TwoViewError`] if there are fewer than `params.min_inliers` correspondences or no model is
/// found.
pub fn relative_pose_5pt(
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
    k1: &PinholeIntrinsics,
    k2: &PinholeIntrinsics,
    params: &TwoViewParams,
) -> Result<TwoViewPose, TwoViewError> {
    let TwoViewParams {
        threshold_px,
        max_iterations,
        min_inliers,
        seed,
    } = *params;
    let needed = min_inliers.max(8);
    if x1.len() < needed || x1.len() != x2.len() {
        return Err(TwoViewError::TooFew {
            found: x1.len().min(x2.len()),
            needed,
        });
    }
    let p1: Vec<Vec2F64> = x1.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let p2: Vec<Vec2F64> = x2.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let ransac = RansacParams {
        max_iterations,
        threshold: threshold_px,
        min_inliers,
        random_seed: Some(seed),
        refit: false,
    };
    let estimator = TwoViewEstimator::builder()
        .epipolar_solver(EssentialNister5ptSolver { ransac })
        .homography_ransac(RansacParams {
            random_seed: Some(seed),
            ..RansacParams::default()
        })
        // Prefer the essential matrix unless a homography explains clearly more points.
        .homography_inlier_ratio(HOMOGRAPHY_PREFERENCE)
        .refiner(LmRefiner::default())
        .build();
    let res = estimator
        .estimate(&p1, &p2, &k_to_kornia(k1), &k_to_kornia(k2))
        .map_err(|e| TwoViewError::Estimation(e.to_string()))?;
    let from_homography = matches!(res.model, TwoViewModel::Homography(_));
    let r = mat_from_kornia(&res.rotation);
    let t = Vec3::new(res.translation.x, res.translation.y, res.translation.z);
    let n = t.norm();
    if !(n.is_finite() && n > 0.0) {
        return Err(TwoViewError::Estimation("zero translation".into()));
    }
    let points = res
        .inlier_indices
        .iter()
        .zip(&res.points3d)
        .map(|(&i, p)| (i, Vec3::new(p.x, p.y, p.z) / n))
        .collect();
    Ok(TwoViewPose {
        cam2_from_cam1: Se3::from_rotation_matrix(&r, t / n),
        inliers: res.inliers,
        from_homography,
        points,
    })
}
