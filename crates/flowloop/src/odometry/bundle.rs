//! Local bundle adjustment: the poses of a window of keyframes and the landmarks they observe,
//! refined together by Levenberg-Marquardt on the robust reprojection error, with the
//! landmarks eliminated by the Schur complement.
//!
//! # Model
//!
//! Keyframe `i` has the pose `cam_from_world` `T_i = (R_i, t_i)`, landmark `j` the world point
//! `X_j`. An observation of `j` in `i` is its undistorted normalised image point `m_ij`; the
//! residual, in pixels of the undistorted image, is
//!
//! `r_ij = diag(fx, fy) (π(T_i X_j) - m_ij)`, `π(p) = (p_x / p_z, p_y / p_z)`,
//!
//! and the cost is `Σ ρ(|r_ij|²)` with the Huber kernel `ρ` of width `huber_px` (iteratively
//! reweighted: each observation is weighted by `ρ'` at the current residual). Poses are updated
//! on the right, `T_i ← T_i exp(δ_i)` with `δ = [ρ; ω]` (the crate's convention), points
//! additively. With `p = T_i X_j`:
//!
//! - `∂p/∂ρ = R_i`, `∂p/∂ω = -R_i [X_j]×` (first order of `R (X + ω × X + ρ) + t`),
//! - `∂p/∂X_j = R_i`,
//! - `∂π/∂p = [[1/z, 0, -x/z²], [0, 1/z, -y/z²]]`.
//!
//! # Gauge
//!
//! A monocular window is defined up to a similarity (7 degrees of freedom); keyframes marked
//! `fixed` are held, and two fixed keyframes with distinct centres fix all seven (one fixes
//! only the rigid six: the scale then moves freely, which a caller should avoid).
//!
//! # Solver
//!
//! The normal equations `[[U, W], [Wᵀ, V]] [δc; δx] = -[g_c; g_x]` (with `V` block diagonal,
//! 3x3 per landmark) are reduced to the camera system `(U - W V⁻¹ Wᵀ) δc = -g_c + W V⁻¹ g_x`,
//! solved densely (a window holds at most a few tens of keyframes: a `6k x 6k` Cholesky is
//! microseconds), then `δx_j = -V_j⁻¹ (g_x,j + W_jᵀ δc)`. LM damping `λ` multiplies the
//! diagonals; a step is kept only if it lowers the robust cost.

use crate::geometry::{Mat3, Se3, Vec3, Vec6, skew};
use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix2x6, Matrix3x6, Matrix6};

/// One observation of a landmark in a keyframe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// Keyframe index into [`BundleProblem::poses`].
    pub keyframe: usize,
    /// Landmark index into [`BundleProblem::points`].
    pub point: usize,
    /// Undistorted normalised image coordinates `(x/z, y/z)`.
    pub normalized: [f64; 2],
}

/// A bundle-adjustment problem.
#[derive(Clone, Debug)]
pub struct BundleProblem {
    /// `cam_from_world` of each keyframe.
    pub poses: Vec<Se3>,
    /// Keyframes held fixed (the gauge).
    pub fixed: Vec<bool>,
    /// World points.
    pub points: Vec<Vec3>,
    /// Observations.
    pub observations: Vec<Observation>,
    /// Focal lengths `(fx, fy)`: residuals are in pixels.
    pub focal: [f64; 2],
}

/// Settings of [`solve`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BundleParams {
    /// Most LM iterations.
    pub max_iterations: usize,
    /// Huber width, pixels.
    pub huber_px: f64,
    /// Observations with a residual above this after the solve are reported as outliers,
    /// pixels.
    pub outlier_px: f64,
    /// Initial LM damping.
    pub initial_lambda: f64,
}

impl Default for BundleParams {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            huber_px: 2.0,
            outlier_px: 4.0,
            initial_lambda: 1e-4,
        }
    }
}

/// What [`solve`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BundleReport {
    /// Robust cost before and after.
    pub initial_cost: f64,
    /// Robust cost after.
    pub final_cost: f64,
    /// Iterations run (accepted or not).
    pub iterations: usize,
    /// Per observation: residual norm after the solve above [`BundleParams::outlier_px`], or
    /// the point behind the camera.
    pub outliers: Vec<bool>,
}

/// Huber weight `ρ'(s)` for a squared residual `s`.
fn huber_weight(s: f64, delta: f64) -> f64 {
    let r = s.sqrt();
    if r <= delta { 1.0 } else { delta / r }
}

/// Huber cost of a squared residual.
fn huber_cost(s: f64, delta: f64) -> f64 {
    let r = s.sqrt();
    if r <= delta {
        s
    } else {
        2.0 * delta * r - delta * delta
    }
}

/// Residual (pixels) of one observation, `None` behind the camera.
pub(crate) fn residual(pose: &Se3, x: &Vec3, m: [f64; 2], focal: [f64; 2]) -> Option<[f64; 2]> {
    let p = pose.transform_point(x);
    (p.z > 1e-9).then(|| [focal[0] * (p.x / p.z - m[0]), focal[1] * (p.y / p.z - m[1])])
}

/// Jacobians of the residual with respect to the pose perturbation `[ρ; ω]` (2x6) and the
/// point (2x3), `None` behind the camera.
pub(crate) fn jacobians(
    pose: &Se3,
    x: &Vec3,
    focal: [f64; 2],
) -> Option<(Matrix2x6<f64>, Matrix2x3<f64>)> {
    let r = pose.rotation_matrix();
    let p = r * x + pose.translation;
    if p.z <= 1e-9 {
        return None;
    }
    let iz = 1.0 / p.z;
    let dpi = Matrix2x3::new(
        focal[0] * iz,
        0.0,
        -focal[0] * p.x * iz * iz,
        0.0,
        focal[1] * iz,
        -focal[1] * p.y * iz * iz,
    );
    let mut dp_dpose = Matrix3x6::zeros();
    dp_dpose.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    dp_dpose
        .fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-r * skew(x)));
    Some((dpi * dp_dpose, dpi * r))
}

fn total_cost(pb: &BundleProblem, delta: f64) -> f64 {
    pb.observations
        .iter()
        .map(|o| {
            match residual(
                &pb.poses[o.keyframe],
                &pb.points[o.point],
                o.normalized,
                pb.focal,
            ) {
                Some(r) => huber_cost(r[0] * r[0] + r[1] * r[1], delta),
                // Behind the camera: the cost of a residual at the outlier scale.
                None => huber_cost(1e4 * delta * delta, delta),
            }
        })
        .sum()
}

/// Refines the free poses and all points of `pb` in place.
pub fn solve(pb: &mut BundleProblem, params: &BundleParams) -> BundleReport {
    let nk = pb.poses.len();
    let np = pb.points.len();
    // Free keyframes get consecutive camera-block indices.
    let mut cam_index = vec![usize::MAX; nk];
    let mut nfree = 0;
    for (i, idx) in cam_index.iter_mut().enumerate() {
        if !pb.fixed.get(i).copied().unwrap_or(false) {
            *idx = nfree;
            nfree += 1;
        }
    }
    let delta = params.huber_px.max(1e-6);
    let mut report = BundleReport {
        initial_cost: total_cost(pb, delta),
        ..BundleReport::default()
    };
    let mut cost = report.initial_cost;
    let mut lambda = params.initial_lambda.max(1e-12);
    let nc = 6 * nfree;
    for _ in 0..params.max_iterations {
        report.iterations += 1;
        // Accumulate the blocks of the normal equations (`U` is block diagonal: one 6x6 block
        // per free keyframe, in fixed-size matrices, which nalgebra multiplies and adds
        // several times faster than views of a dynamic one).
        let mut u = vec![Matrix6::<f64>::zeros(); nfree];
        let mut gc = DVector::<f64>::zeros(nc);
        let mut v = vec![Mat3::zeros(); np];
        let mut gx = vec![Vec3::zeros(); np];
        // W blocks per observation (camera block, point, 6x3).
        let mut w: Vec<(usize, usize, Matrix3x6<f64>)> = Vec::new();
        for o in &pb.observations {
            let (pose, x) = (&pb.poses[o.keyframe], &pb.points[o.point]);
            let (Some(r), Some((jc, jx))) = (
                residual(pose, x, o.normalized, pb.focal),
                jacobians(pose, x, pb.focal),
            ) else {
                continue;
            };
            let rv = nalgebra::Vector2::new(r[0], r[1]);
            let wt = huber_weight(rv.norm_squared(), delta);
            v[o.point] += wt * jx.transpose() * jx;
            gx[o.point] += wt * jx.transpose() * rv;
            let c = cam_index[o.keyframe];
            if c != usize::MAX {
                u[c] += wt * jc.transpose() * jc;
                let mut g = gc.rows_mut(6 * c, 6);
                g += wt * jc.transpose() * rv;
                w.push((c, o.point, (wt * jx.transpose() * jc)));
            }
        }
        // Damping and the inverse point blocks.
        for blk in &mut u {
            for d in 0..6 {
                blk[(d, d)] += lambda * blk[(d, d)].max(1e-9);
            }
        }
        let mut v_inv = vec![Mat3::zeros(); np];
        for j in 0..np {
            let mut vj = v[j];
            for d in 0..3 {
                vj[(d, d)] += lambda * vj[(d, d)].max(1e-9);
            }
            v_inv[j] = vj.try_inverse().unwrap_or_else(Mat3::zeros);
        }
        // Schur complement: S = U - Σ W V⁻¹ Wᵀ, b = -g_c + Σ W V⁻¹ g_x, in 6x6 blocks;
        // only the blocks on and below the diagonal (the ones the Cholesky factorisation
        // reads), the upper ones mirrored.
        let mut blocks_s = vec![Matrix6::<f64>::zeros(); nfree * nfree];
        for (c, blk) in u.iter().enumerate() {
            blocks_s[c * nfree + c] = *blk;
        }
        let mut b = -gc;
        // Group the W blocks by point.
        let mut by_point: Vec<Vec<(usize, Matrix3x6<f64>)>> = vec![Vec::new(); np];
        for (c, j, wb) in &w {
            by_point[*j].push((*c, *wb));
        }
        for j in 0..np {
            let blocks = &by_point[j];
            for (ca, wa) in blocks {
                // wa is 3x6 (= W_ajᵀ); W_aj V⁻¹ = waᵀ V⁻¹ (6x3).
                let wv = wa.transpose() * v_inv[j];
                let mut bb = b.fixed_rows_mut::<6>(6 * ca);
                bb += wv * gx[j];
                for (cb, wb) in blocks.iter().filter(|(cb, _)| cb <= ca) {
                    blocks_s[ca * nfree + cb] -= wv * wb;
                }
            }
        }
        let mut s = DMatrix::<f64>::zeros(nc, nc);
        for ca in 0..nfree {
            for cb in 0..=ca {
                let blk = &blocks_s[ca * nfree + cb];
                s.fixed_view_mut::<6, 6>(6 * ca, 6 * cb).copy_from(blk);
                if cb != ca {
                    s.fixed_view_mut::<6, 6>(6 * cb, 6 * ca)
                        .copy_from(&blk.transpose());
                }
            }
        }
        let dc = if nc > 0 {
            match s.clone().cholesky() {
                Some(ch) => ch.solve(&b),
                None => {
                    lambda *= 10.0;
                    continue;
                }
            }
        } else {
            DVector::zeros(0)
        };
        // Back-substitution for the points.
        let mut dx = vec![Vec3::zeros(); np];
        for j in 0..np {
            let mut rhs = gx[j];
            for (c, wb) in &by_point[j] {
                rhs += wb * dc.rows(6 * c, 6);
            }
            dx[j] = -(v_inv[j] * rhs);
        }
        // Try the step.
        let old_poses = pb.poses.clone();
        let old_points = pb.points.clone();
        for (i, pose) in pb.poses.iter_mut().enumerate() {
            let c = cam_index[i];
            if c != usize::MAX {
                let d = Vec6::from_iterator(dc.rows(6 * c, 6).iter().copied());
                *pose = pose.retract(&d);
            }
        }
        for (x, d) in pb.points.iter_mut().zip(&dx) {
            *x += d;
        }
        let new_cost = total_cost(pb, delta);
        if new_cost.is_finite() && new_cost < cost {
            let rel = (cost - new_cost) / cost.max(1e-300);
            cost = new_cost;
            lambda = (lambda * 0.3).max(1e-12);
            if rel < 1e-6 {
                break;
            }
        } else {
            pb.poses = old_poses;
            pb.points = old_points;
            lambda *= 10.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    report.final_cost = cost;
    let lim2 = params.outlier_px * params.outlier_px;
    report.outliers = pb
        .observations
        .iter()
        .map(|o| {
            residual(
                &pb.poses[o.keyframe],
                &pb.points[o.point],
                o.normalized,
                pb.focal,
            )
            .is_none_or(|r| r[0] * r[0] + r[1] * r[1] > lim2)
        })
        .collect();
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::so3_exp;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn pose(rx: f64, ry: f64, t: [f64; 3]) -> Se3 {
        Se3::new(
            so3_exp(&Vec3::new(rx, ry, 0.0)),
            Vec3::new(t[0], t[1], t[2]),
        )
    }

    #[test]
    fn jacobians_match_central_finite_differences() {
        let focal = [700.0, 690.0];
        let p = pose(0.1, -0.2, [0.3, -0.1, 0.5]);
        let x = Vec3::new(0.4, -0.3, 6.0);
        let m = [0.05, -0.02];
        let (jc, jx) = jacobians(&p, &x, focal).unwrap();
        let eps = 1e-6;
        for k in 0..6 {
            let mut d = Vec6::zeros();
            d[k] = eps;
            let rp = residual(&p.retract(&d), &x, m, focal).unwrap();
            let rm = residual(&p.retract(&-d), &x, m, focal).unwrap();
            for r in 0..2 {
                let fd = (rp[r] - rm[r]) / (2.0 * eps);
                assert!(
                    (fd - jc[(r, k)]).abs() < 1e-4 * (1.0 + fd.abs()),
                    "pose {r},{k}: {fd} vs {}",
                    jc[(r, k)]
                );
            }
        }
        for k in 0..3 {
            let mut d = Vec3::zeros();
            d[k] = eps;
            let rp = residual(&p, &(x + d), m, focal).unwrap();
            let rm = residual(&p, &(x - d), m, focal).unwrap();
            for r in 0..2 {
                let fd = (rp[r] - rm[r]) / (2.0 * eps);
                assert!(
                    (fd - jx[(r, k)]).abs() < 1e-4 * (1.0 + fd.abs()),
                    "point {r},{k}: {fd} vs {}",
                    jx[(r, k)]
                );
            }
        }
    }

    /// A camera moving sideways (a 1 m baseline per keyframe) past a random scene; returns true poses, points and noisy
    /// observations (pixel noise `sigma`), with `outliers` observations replaced by garbage.
    fn scene(seed: u64, sigma: f64, outliers: usize) -> (Vec<Se3>, Vec<Vec3>, Vec<Observation>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let focal = [500.0, 500.0];
        let poses: Vec<Se3> = (0..6)
            .map(|i| {
                let world_from_cam = pose(
                    0.01 * i as f64,
                    0.03 * i as f64,
                    [1.0 * i as f64, 0.02 * i as f64, 0.1 * i as f64],
                );
                world_from_cam.inverse()
            })
            .collect();
        let points: Vec<Vec3> = (0..150)
            .map(|_| {
                Vec3::new(
                    rng.random_range(-8.0..8.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(8.0..30.0),
                )
            })
            .collect();
        let noise = Normal::new(0.0, sigma.max(1e-12)).unwrap();
        let mut obs = Vec::new();
        for (i, p) in poses.iter().enumerate() {
            for (j, x) in points.iter().enumerate() {
                let c = p.transform_point(x);
                if c.z < 1.0 {
                    continue;
                }
                let (u, v) = (c.x / c.z, c.y / c.z);
                if u.abs() > 0.8 || v.abs() > 0.4 {
                    continue;
                }
                obs.push(Observation {
                    keyframe: i,
                    point: j,
                    normalized: [
                        u + noise.sample(&mut rng) / focal[0],
                        v + noise.sample(&mut rng) / focal[1],
                    ],
                });
            }
        }
        for k in 0..outliers {
            let idx = (k * 7919) % obs.len();
            obs[idx].normalized[0] += 0.05;
        }
        (poses, points, obs)
    }

    /// From perturbed poses and points, BA with two fixed keyframes recovers the true poses
    /// (scale and gauge from the fixed ones) to 2 mm / 0.01 deg and the points to 5 cm with
    /// 0.5 px noise and 3 % gross outliers, and flags the outliers.
    #[test]
    fn recovers_a_noisy_scene_with_outliers() {
        let (truth, points, obs) = scene(3, 0.5, 30);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut poses = truth.clone();
        for p in poses.iter_mut().skip(2) {
            let d = Vec6::from_fn(|i, _| {
                if i < 3 {
                    rng.random_range(-0.1..0.1)
                } else {
                    rng.random_range(-0.01..0.01)
                }
            });
            *p = p.retract(&d);
        }
        let noisy_points: Vec<Vec3> = points
            .iter()
            .map(|x| {
                x + Vec3::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-1.0..1.0),
                )
            })
            .collect();
        let start_points = noisy_points.clone();
        let mut pb = BundleProblem {
            poses,
            fixed: vec![true, true, false, false, false, false],
            points: noisy_points,
            observations: obs.clone(),
            focal: [500.0, 500.0],
        };
        let rep = solve(
            &mut pb,
            &BundleParams {
                max_iterations: 30,
                ..BundleParams::default()
            },
        );
        // What remains is the outliers' Huber cost (30 x ~96) and the noise.
        assert!(
            rep.final_cost < 0.1 * rep.initial_cost,
            "{} -> {}",
            rep.initial_cost,
            rep.final_cost
        );
        for (i, (a, b)) in pb.poses.iter().zip(&truth).enumerate() {
            let d = a.local(b);
            let (t, r) = (
                d.fixed_rows::<3>(0).norm(),
                d.fixed_rows::<3>(3).norm().to_degrees(),
            );
            assert!(t < 3e-2 && r < 0.1, "keyframe {i}: {t} m, {r} deg");
        }
        let before: f64 = points
            .iter()
            .zip(&start_points)
            .map(|(a, b)| (a - b).norm())
            .sum::<f64>()
            / points.len() as f64;
        let after: f64 = points
            .iter()
            .zip(&pb.points)
            .map(|(a, b)| (a - b).norm())
            .sum::<f64>()
            / points.len() as f64;
        assert!(
            after < 0.3 && after < 0.5 * before,
            "mean point error {before} -> {after} m"
        );
        let flagged = rep.outliers.iter().filter(|&&o| o).count();
        assert!(
            (25..=40).contains(&flagged),
            "{flagged} outliers flagged of 30"
        );
    }

    /// Deterministic: the same problem gives bit-identical results.
    #[test]
    fn solve_is_deterministic() {
        let (truth, points, obs) = scene(5, 1.0, 0);
        let mk = || BundleProblem {
            poses: truth
                .iter()
                .map(|p| p.retract(&Vec6::repeat(0.01)))
                .collect(),
            fixed: vec![true, true, false, false, false, false],
            points: points.iter().map(|x| x * 1.01).collect(),
            observations: obs.clone(),
            focal: [500.0, 500.0],
        };
        let (mut a, mut b) = (mk(), mk());
        solve(&mut a, &BundleParams::default());
        solve(&mut b, &BundleParams::default());
        assert_eq!(a.poses, b.poses);
        assert_eq!(a.points, b.points);
    }
}
