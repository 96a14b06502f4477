//! Calibrated two-view relative pose on kornia-3d (5-point essential + RANSAC beside a homography
//! RANSAC, cheirality vote, triangulation, Levenberg-Marquardt refinement), converted to this
//! crate's types. Shared by odometry and loop verification.
//!
//! The steps are those of kornia-3d's `TwoViewEstimator::estimate` with the Nistér 5-point
//! solver, composed here from kornia's public parts, with two changes: the winner's inliers are
//! triangulated by the same linear (DLT) method on a stack-allocated 4x4 SVD (nalgebra) instead
//! of a heap-allocated one (faer), 1.1 against 3.5 us per point (with 1,000-2,000 inliers, as
//! a KITTI frame or a verified loop has, that was most of the estimate's time after its
//! RANSAC), and on the other core while the pose is refined.

use crate::geometry::{Mat3, PinholeIntrinsics, Se3, Vec3};
use kornia_3d::pose::{
    LmRefiner, PoseRefiner, RansacParams, RefineContext, TriangulationConfig,
    TwoViewError as KorniaError, TwoViewModel, decompose_essential, decompose_homography,
    ransac_essential_5pt, ransac_homography,
};
use kornia_algebra::{Mat3F64, Vec2F64, Vec3F64};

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
    /// Triangulate the inliers under the pose ([`TwoViewPose::points`]); off where only the
    /// pose is wanted (the loop verification has its keyframes' own maps), which saves about
    /// 1 us per inlier.
    pub triangulate: bool,
}

/// Estimates `cam2_from_cam1` (unit translation) from pixel correspondences `x1[i] <-> x2[i]` of
/// two views with intrinsics `k1`, `k2` (undistorted pixels): kornia-3d's Nistér 5-point solver
/// in RANSAC and, in parallel, its homography RANSAC; the homography's decomposition when it
/// explains clearly more points (more than 0.95 of the essential matrix's inliers); the
/// cheirality vote over the candidate poses; kornia's Levenberg-Marquardt refinement. The
/// points are triangulated by the DLT under the voted pose, beside the refinement, on
/// nalgebra's stack 4x4 SVD.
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
        triangulate,
    } = *params;
    let needed = min_inliers.max(8);
    if x1.len() < needed || x1.len() != x2.len() {
        return Err(TwoViewError::TooFew {
            found: x1.len().min(x2.len()),
            needed,
        });
    }
    let estimation = |e: KorniaError| TwoViewError::Estimation(e.to_string());
    let p1: Vec<Vec2F64> = x1.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let p2: Vec<Vec2F64> = x2.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let (kk1, kk2) = (k_to_kornia(k1), k_to_kornia(k2));
    let essential_ransac = RansacParams {
        max_iterations,
        threshold: threshold_px,
        min_inliers,
        random_seed: Some(seed),
        refit: false,
    };
    let homography_ransac = RansacParams {
        random_seed: Some(seed),
        ..RansacParams::default()
    };
    let (essential, homography) = rayon::join(
        || ransac_essential_5pt(&p1, &p2, &kk1, &kk2, &essential_ransac),
        || ransac_homography(&p1, &p2, &homography_ransac),
    );
    let (essential, homography) = (
        essential.map_err(estimation)?,
        homography.map_err(estimation)?,
    );
    let from_homography =
        homography.inlier_count as f64 > HOMOGRAPHY_PREFERENCE * essential.inlier_count as f64;
    let (candidates, inliers, inlier_count, residual_threshold, model) = if from_homography {
        (
            decompose_homography(&homography.model, &kk1, &kk2),
            homography.inliers,
            homography.inlier_count,
            homography_ransac.threshold,
            TwoViewModel::Homography(homography.model),
        )
    } else {
        (
            decompose_essential(&essential.model)
                .ok_or(KorniaError::NumericalFailure)
                .map_err(estimation)?
                .to_vec(),
            essential.inliers,
            essential.inlier_count,
            essential_ransac.threshold,
            TwoViewModel::Essential(essential.model),
        )
    };

    // The cheirality vote: the candidate that puts the most inliers in front of both cameras
    // (closed-form midpoint depths), refused when the runner-up comes close.
    let config = TriangulationConfig::default();
    let (n1, n2) = (pinhole(k1, x1), pinhole(k2, x2));
    let ray = |&(x, y): &(f64, f64)| Vec3::new(x, y, 1.0).normalize();
    let rays1: Vec<Vec3> = n1.iter().map(ray).collect();
    let rays2: Vec<Vec3> = n2.iter().map(ray).collect();
    let min_parallax_sin2 = config.min_parallax_deg.to_radians().sin().powi(2);
    let (mut best, mut best_count, mut second_count) = (None, 0, 0);
    for (idx, (r, t)) in candidates.iter().enumerate() {
        let (r, t) = (mat_from_kornia(r), Vec3::new(t.x, t.y, t.z));
        let count = in_front_count(&rays1, &rays2, &inliers, &r, &t, min_parallax_sin2);
        if count >= config.min_cheirality_count && count > best_count {
            second_count = best_count;
            best_count = count;
            best = Some(idx);
        } else if count > second_count {
            second_count = count;
        }
    }
    let Some(best) = best else {
        return Err(estimation(KorniaError::RansacFailure));
    };
    let max_ratio = config.cheirality_ambiguity_max;
    if max_ratio < 1.0 && best_count > 0 {
        let ratio = second_count as f64 / best_count as f64;
        if ratio > max_ratio {
            return Err(estimation(KorniaError::AmbiguousCheirality {
                best: best_count,
                second: second_count,
                ratio,
                max_ratio,
            }));
        }
    }
    let (r_k, t_k) = candidates[best];
    let (r, t) = (mat_from_kornia(&r_k), Vec3::new(t_k.x, t_k.y, t_k.z));
    // The points are triangulated under the voted pose, beside its refinement.
    let refine = || {
        LmRefiner::default().refine(
            r_k,
            t_k,
            &RefineContext {
                x1: &p1,
                x2: &p2,
                k1: &kk1,
                k2: &kk2,
                inliers: &inliers,
                inlier_count,
                residual_threshold,
                model,
            },
        )
    };
    let (points, (r_k, t_k)): (_, (Mat3F64, Vec3F64)) = if triangulate {
        rayon::join(
            || triangulate_inliers(&n1, &n2, &inliers, &r, &t, config.min_parallax_deg),
            refine,
        )
    } else {
        (Vec::new(), refine())
    };
    let r = mat_from_kornia(&r_k);
    let t = Vec3::new(t_k.x, t_k.y, t_k.z);
    let n = t.norm();
    if !(n.is_finite() && n > 0.0) {
        return Err(TwoViewError::Estimation("zero translation".into()));
    }
    Ok(TwoViewPose {
        cam2_from_cam1: Se3::from_rotation_matrix(&r, t / n),
        inliers,
        from_homography,
        points: points.into_iter().map(|(i, p)| (i, p / n)).collect(),
    })
}

/// Normalised coordinates of undistorted pixels (the distortion of `k` is not applied: the
/// correspondences are undistorted pixels, as kornia's pinhole matrix takes them).
fn pinhole(k: &PinholeIntrinsics, pixels: &[[f64; 2]]) -> Vec<(f64, f64)> {
    pixels
        .iter()
        .map(|p| ((p[0] - k.cx) / k.fx, (p[1] - k.cy) / k.fy))
        .collect()
}

/// Inliers whose two rays meet in front of both cameras of `x2 = r x1 + t` (closed-form
/// midpoint depths; rays closer than `sin^2` of the smallest parallax are not counted).
fn in_front_count(
    rays1: &[Vec3],
    rays2: &[Vec3],
    inliers: &[bool],
    r: &Mat3,
    t: &Vec3,
    min_parallax_sin2: f64,
) -> usize {
    let r_t = r.transpose();
    // Camera 2's centre in camera 1 is -w.
    let w = r_t * t;
    rays1
        .iter()
        .zip(rays2)
        .zip(inliers)
        .filter(|&((d1, d2), &inlier)| {
            if !inlier {
                return false;
            }
            let d2 = r_t * d2;
            let b = d1.dot(&d2);
            let denom = 1.0 - b * b;
            if denom < min_parallax_sin2 {
                return false;
            }
            let (d, e) = (d1.dot(&w), d2.dot(&w));
            let s1 = (b * e - d) / denom;
            let s2 = (e - b * d) / denom;
            s1 > 1e-8 && s2 > 1e-8
        })
        .count()
}

/// Triangulates the inliers (normalised coordinates `n1[i] <-> n2[i]`) under `x2 = r x1 + t` by
/// the linear (DLT) method, keeping the points in front of both cameras whose rays are at least
/// `min_parallax_deg` apart: `(index, point in camera 1)`.
fn triangulate_inliers(
    n1: &[(f64, f64)],
    n2: &[(f64, f64)],
    inliers: &[bool],
    r: &Mat3,
    t: &Vec3,
    min_parallax_deg: f64,
) -> Vec<(usize, Vec3)> {
    let min_cos = min_parallax_deg.to_radians().cos();
    (0..n1.len())
        .filter(|&i| inliers[i])
        .filter_map(|i| {
            let p = triangulate_dlt(n1[i], n2[i], r, t)?;
            let p2 = r * p + t;
            if p.z <= 0.0 || p2.z <= 0.0 {
                return None;
            }
            // The ray from camera 2's centre, in camera 1's orientation.
            let from2 = r.transpose() * p2;
            let (n1, n2) = (p.norm(), from2.norm());
            if n1 <= 1e-12 || n2 <= 1e-12 {
                return None;
            }
            ((p.dot(&from2) / (n1 * n2)).clamp(-1.0, 1.0) <= min_cos).then_some((i, p))
        })
        .collect()
}

/// The point seen at normalised coordinates `a` by camera `[I | 0]` and `b` by `[R | t]`: the
/// null vector of the 4x4 DLT system, `None` at infinity.
fn triangulate_dlt(a: (f64, f64), b: (f64, f64), r: &Mat3, t: &Vec3) -> Option<Vec3> {
    let row = |k: usize| [r[(k, 0)], r[(k, 1)], r[(k, 2)], t[k]];
    let (p0, p1, p2) = (row(0), row(1), row(2));
    let mut m = nalgebra::Matrix4::<f64>::zeros();
    m[(0, 0)] = -1.0;
    m[(0, 2)] = a.0;
    m[(1, 1)] = -1.0;
    m[(1, 2)] = a.1;
    for j in 0..4 {
        m[(2, j)] = b.0 * p2[j] - p0[j];
        m[(3, j)] = b.1 * p2[j] - p1[j];
    }
    let svd = m.svd_unordered(false, true);
    let v_t = svd.v_t?;
    let k = svd.singular_values.imin();
    let w = v_t[(k, 3)];
    // Also refuses a NaN.
    if w.is_nan() || w.abs() < 1e-12 {
        return None;
    }
    Some(Vec3::new(v_t[(k, 0)] / w, v_t[(k, 1)] / w, v_t[(k, 2)] / w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Quat;
    use rand::{Rng, SeedableRng};

    fn rotation(roll: f64, pitch: f64, yaw: f64) -> Mat3 {
        Quat::from_euler_angles(roll, pitch, yaw)
            .to_rotation_matrix()
            .into_inner()
    }

    #[test]
    fn dlt_triangulation_recovers_the_point_and_refuses_infinity() {
        let r = rotation(0.02, -0.05, 0.01);
        let t = Vec3::new(-0.3, 0.05, -0.9);
        for p in [
            Vec3::new(0.4, -0.2, 5.0),
            Vec3::new(-3.0, 1.0, 40.0),
            Vec3::new(0.0, 0.0, 1.5),
        ] {
            let q = r * p + t;
            let got = triangulate_dlt((p.x / p.z, p.y / p.z), (q.x / q.z, q.y / q.z), &r, &t)
                .expect("a finite point");
            assert!((got - p).norm() < 1e-9 * p.norm(), "{got} vs {p}");
        }
        // Without a baseline both rays are the same line: the point is at infinity (or, with
        // rounding, absurdly far).
        let p = Vec3::new(0.2, 0.1, 1.0);
        let q = r * p;
        let got = triangulate_dlt((p.x, p.y), (q.x / q.z, q.y / q.z), &r, &Vec3::zeros());
        assert!(got.is_none_or(|x| x.norm() > 1e6), "{got:?}");
    }

    /// Intrinsics, pixels in views 1 and 2, scene points in camera 1.
    type Scene = (PinholeIntrinsics, Vec<[f64; 2]>, Vec<[f64; 2]>, Vec<Vec3>);

    /// 400 correspondences of a random scene (a wall at 12 m with `planar`) under `truth`
    /// (0.2 px noise), every fifth an outlier.
    fn scene(truth: &Se3, seed: u64, planar: bool) -> Scene {
        let k = PinholeIntrinsics::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (mut x1, mut x2, mut scene) = (Vec::new(), Vec::new(), Vec::new());
        while x1.len() < 400 {
            let p = Vec3::new(
                rng.random_range(-8.0..8.0),
                rng.random_range(-3.0..3.0),
                if planar {
                    12.0
                } else {
                    rng.random_range(6.0..40.0)
                },
            );
            let inside =
                |(u, v): (f64, f64)| (0.0..640.0).contains(&u) && (0.0..480.0).contains(&v);
            let (Some(a), Some(b)) = (k.project(&p), k.project(&truth.transform_point(&p))) else {
                continue;
            };
            if inside(a) && inside(b) {
                x1.push([a.0 + rng.random_range(-0.2..0.2), a.1]);
                x2.push([b.0, b.1 + rng.random_range(-0.2..0.2)]);
                scene.push(p);
            }
        }
        for i in (0..400).step_by(5) {
            x2[i] = [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)];
        }
        (k, x1, x2, scene)
    }

    fn forward() -> Se3 {
        Se3::from_rotation_matrix(&rotation(0.01, 0.04, -0.02), Vec3::new(0.2, -0.05, -1.0))
    }

    #[test]
    fn recovers_a_known_motion_and_its_points_among_outliers() {
        let truth = forward();
        let (k, x1, x2, scene) = scene(&truth, 7, false);
        let params = TwoViewParams {
            threshold_px: 1.0,
            max_iterations: 500,
            min_inliers: 30,
            seed: 1,
            triangulate: true,
        };
        let tv = relative_pose_5pt(&x1, &x2, &k, &k, &params).expect("a motion");
        let rot_err = (tv.cam2_from_cam1.rotation.inverse() * truth.rotation).angle();
        let dir_err = tv.cam2_from_cam1.translation.angle(&truth.translation);
        assert!(
            rot_err.to_degrees() < 0.05,
            "rotation {} deg",
            rot_err.to_degrees()
        );
        assert!(
            dir_err.to_degrees() < 0.5,
            "direction {} deg",
            dir_err.to_degrees()
        );
        assert!(!tv.from_homography);
        let n = tv.inlier_count();
        assert!((300..=330).contains(&n), "{n} inliers, 320 true");
        let outliers_in = tv.inliers.iter().step_by(5).filter(|&&b| b).count();
        assert!(outliers_in < 5, "{outliers_in} outliers taken");
        // The points are the scene's, in units of the baseline; those with under 1 degree of
        // parallax (most of the far ones of this forward motion) are left out.
        assert!(
            (60..=320).contains(&tv.points.len()),
            "{} points",
            tv.points.len()
        );
        let baseline = truth.translation.norm();
        let mut errors: Vec<f64> = tv
            .points
            .iter()
            .map(|&(i, p)| (p * baseline - scene[i]).norm() / scene[i].norm())
            .collect();
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        assert!(median < 0.02, "median relative point error {median}");
        // Without the triangulation: the same pose and inliers, bit for bit, and no points.
        let pose_only = TwoViewParams {
            triangulate: false,
            ..params
        };
        let po = relative_pose_5pt(&x1, &x2, &k, &k, &pose_only).expect("a motion");
        assert_eq!(po.cam2_from_cam1, tv.cam2_from_cam1);
        assert_eq!(po.inliers, tv.inliers);
        assert!(po.points.is_empty());
    }

    /// The composition gives what kornia's `TwoViewEstimator` (5-point solver, the same
    /// homography RANSAC, preference and refiner) gives: the same model, inliers and pose, the
    /// same points up to the SVD's rounding, and the same error where there is no motion.
    #[test]
    fn gives_kornias_two_view_estimate() {
        use kornia_3d::pose::{EssentialNister5ptSolver, TwoViewEstimator};
        let turn = Se3::from_rotation_matrix(&rotation(0.0, 0.3, 0.0), Vec3::new(0.6, 0.0, -0.2));
        let sideways =
            Se3::from_rotation_matrix(&rotation(0.0, 0.1, 0.0), Vec3::new(0.02, 0.0, 0.0));
        let (mut homographies, mut errors) = (0, 0);
        // A forward drive, a turn, a wall in the turn, then two walls from short baselines.
        for (truth, seed, planar) in [
            (forward(), 3, false),
            (turn, 4, false),
            (turn, 5, true),
            (forward(), 6, true),
            (sideways, 8, true),
        ] {
            let (k, x1, x2, _) = scene(&truth, seed, planar);
            let params = TwoViewParams {
                threshold_px: 1.0,
                max_iterations: 300,
                min_inliers: 30,
                seed,
                triangulate: true,
            };
            let ours = relative_pose_5pt(&x1, &x2, &k, &k, &params);
            let ransac = RansacParams {
                max_iterations: params.max_iterations,
                threshold: params.threshold_px,
                min_inliers: params.min_inliers,
                random_seed: Some(seed),
                refit: false,
            };
            let estimator = TwoViewEstimator::builder()
                .epipolar_solver(EssentialNister5ptSolver { ransac })
                .homography_ransac(RansacParams {
                    random_seed: Some(seed),
                    ..RansacParams::default()
                })
                .homography_inlier_ratio(HOMOGRAPHY_PREFERENCE)
                .refiner(LmRefiner::default())
                .build();
            let p = |x: &[[f64; 2]]| -> Vec<Vec2F64> {
                x.iter().map(|p| Vec2F64::new(p[0], p[1])).collect()
            };
            let theirs = estimator.estimate(&p(&x1), &p(&x2), &k_to_kornia(&k), &k_to_kornia(&k));
            let (ours, theirs) = match (ours, theirs) {
                (Ok(a), Ok(b)) => (a, b),
                (Err(a), Err(b)) => {
                    assert_eq!(
                        a.to_string(),
                        TwoViewError::Estimation(b.to_string()).to_string()
                    );
                    errors += 1;
                    continue;
                }
                (a, b) => panic!("seed {seed}: ours {a:?}, kornia's {b:?}"),
            };
            assert_eq!(ours.inliers, theirs.inliers);
            assert_eq!(
                ours.from_homography,
                matches!(theirs.model, TwoViewModel::Homography(_))
            );
            homographies += usize::from(ours.from_homography);
            let r = mat_from_kornia(&theirs.rotation);
            let t = Vec3::new(
                theirs.translation.x,
                theirs.translation.y,
                theirs.translation.z,
            );
            let n = t.norm();
            assert!((ours.cam2_from_cam1.rotation_matrix() - r).norm() < 1e-12);
            assert!((ours.cam2_from_cam1.translation - t / n).norm() < 1e-12);
            let our_points: Vec<usize> = ours.points.iter().map(|(i, _)| *i).collect();
            assert_eq!(our_points, theirs.inlier_indices);
            for ((_, a), b) in ours.points.iter().zip(&theirs.points3d) {
                let b = Vec3::new(b.x, b.y, b.z) / n;
                assert!((a - b).norm() < 1e-9 * b.norm(), "{a} vs {b}");
            }
        }
        // The two walls seen from a short baseline are fitted better by the homography (308 and
        // 320 of its inliers against the essential matrix's 323), and its decomposition leaves
        // two poses in front of the cameras: an ambiguous vote, the same error from both.
        assert_eq!((homographies, errors), (0, 2));
    }
}
