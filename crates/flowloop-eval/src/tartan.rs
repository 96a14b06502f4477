//! The TartanAir evaluator convention (castacks/tartanair_tools `evaluation/`, used unchanged by
//! TartanVO, DROID-SLAM and paper A), for two paired trajectories of equal length.
//!
//! 1. **Shift**: both trajectories are re-expressed relative to their first pose,
//!    `P_i ← P_0⁻¹ P_i`.
//! 2. **Per-step scale** (only with `scale`): `s = 1 / mean(‖Δp_est,k‖ / ‖Δp_gt,k‖)` over the steps
//!    `Δp_k = p_{k+1} − p_k` of the shifted trajectories with `‖Δp_gt,k‖ > 1e-4`; the shifted
//!    estimate's positions are multiplied by `s`.
//! 3. **ATE** on the *unshifted* positions: Horn/Umeyama rotation `R` taking the ground truth onto
//!    the estimate; with `scale`, `s_ate = Σ‖g_i − ḡ‖² / Σ (e_i − ē)·R(g_i − ḡ)` is applied to the
//!    **estimate** ("scale the est to the gt", so a small estimate cannot earn a small ATE);
//!    `ATE = √(mean ‖R(g_i − ḡ) − s_ate (e_i − ē)‖²)`.
//! 4. **RPE** on the shifted (and scaled) poses: all `N²` ordered pairs `(i, j)` (including
//!    `i = j`) when `N < √max_pairs`, otherwise `max_pairs` pairs drawn uniformly with replacement.
//!    The reference draws them with Python's unseeded `random`; here a ChaCha8 generator with a
//!    fixed seed makes the number reproducible (and it is then a sample estimate of the same mean).
//!    `E = (est_j⁻¹ est_i)⁻¹ (gt_j⁻¹ gt_i)`; reported: mean `‖t_E‖` (m) and mean rotation angle of
//!    `R_E` (rad). The reference's `acos(clamp((tr R_E − 1)/2))` is replaced by the `atan2` form of
//!    [`rotation_angle`] (same angle, but without acos's `√ε` noise near 0: the reference returns
//!    about 1.5e-8 rad instead of 0 for the `i = j` pairs, and it tolerates raw KITTI matrices).
//! 5. **KITTI-style drift** on the shifted (and scaled) poses, step 1 frame, lengths 5, 10, …, 40 m
//!    (or 100, …, 800 m with `kittitype`): the mean per length, then the mean over the lengths that
//!    have segments. Translation as a ratio (m/m, **not** percent), rotation in deg/m (angles as in
//!    [`segment_errors`]).

use super::EvalError;
use super::io::PoseSeries;
use super::metrics::{KITTI_LENGTHS, rotation_angle, segment_errors};
use flowloop_geometry::umeyama;
use flowloop_geometry::{Mat3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The TartanAir segment lengths (metres) when `kittitype` is false.
pub const TARTAN_LENGTHS: [f64; 8] = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0];

/// Options of the TartanAir evaluator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TartanOptions {
    /// Estimate a scale (monocular track): per-step rescaling and a scaled ATE.
    pub scale: bool,
    /// KITTI segment lengths (100–800 m) instead of TartanAir's (5–40 m).
    pub kittitype: bool,
    /// Number of random RPE pairs for long trajectories (the reference uses 10,000).
    pub max_pairs: usize,
    /// Seed of the RPE pair sampler.
    pub seed: u64,
}

impl Default for TartanOptions {
    fn default() -> Self {
        Self {
            scale: true,
            kittitype: false,
            max_pairs: 10_000,
            seed: 0,
        }
    }
}

/// The scores of the TartanAir evaluator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TartanScore {
    /// ATE (RMSE of the position error, metres).
    pub ate: f64,
    /// The scale applied to the estimate in the ATE (1 without `scale`).
    pub ate_scale: f64,
    /// The per-step scale applied before RPE and drift (1 without `scale`).
    pub scale: f64,
    /// Mean RPE translation (metres).
    pub rpe_trans: f64,
    /// Mean RPE rotation (radians).
    pub rpe_rot_rad: f64,
    /// Number of RPE pairs.
    pub rpe_pairs: usize,
    /// Segment drift translation (m/m), `None` if the trajectory is shorter than every length.
    pub kitti_t_rel: Option<f64>,
    /// Segment drift rotation (deg/m), `None` if the trajectory is shorter than every length.
    pub kitti_r_rel_deg_per_m: Option<f64>,
    /// Per-pose ATE errors (metres), for plots.
    pub ate_errors: Vec<f64>,
}

fn shift0(series: &PoseSeries) -> (Vec<Mat3>, Vec<Vec3>) {
    let (r0, p0) = (series.rotations()[0], series.positions()[0]);
    let r0t = r0.transpose();
    series
        .rotations()
        .iter()
        .zip(series.positions())
        .map(|(r, p)| (r0t * r, r0t * (p - p0)))
        .unzip()
}

/// Runs the TartanAir evaluator on paired trajectories (see the [module docs](self)).
///
/// # Errors
/// [`EvalError::Mismatch`] for different lengths, [`EvalError::Degenerate`] for fewer than two
/// poses, a ground truth that never moves more than 1e-4 per step (no scale), or a degenerate ATE
/// alignment.
pub fn tartanair(
    reference: &PoseSeries,
    estimate: &PoseSeries,
    opts: &TartanOptions,
) -> Result<TartanScore, EvalError> {
    if reference.len() != estimate.len() {
        return Err(EvalError::Mismatch(format!(
            "the TartanAir evaluator needs trajectories of equal length ({} and {})",
            reference.len(),
            estimate.len()
        )));
    }
    let n = reference.len();
    if n < 2 {
        return Err(EvalError::Degenerate(format!(
            "the TartanAir evaluator needs at least 2 poses, got {n}"
        )));
    }
    let (gr, gp) = shift0(reference);
    let (er, mut ep) = shift0(estimate);
    let mut scale = 1.0;
    if opts.scale {
        let (mut sum, mut count) = (0.0, 0usize);
        for k in 0..n - 1 {
            let speed_gt = (gp[k + 1] - gp[k]).norm();
            if speed_gt > 1e-4 {
                sum += (ep[k + 1] - ep[k]).norm() / speed_gt;
                count += 1;
            }
        }
        if count == 0 || sum == 0.0 {
            return Err(EvalError::Degenerate(
                "no ground-truth step longer than 1e-4 m (or a static estimate): the per-step \
                 scale is undefined"
                    .into(),
            ));
        }
        scale = 1.0 / (sum / count as f64);
        for p in &mut ep {
            *p *= scale;
        }
    }

    // ATE on the raw positions: R maps the ground truth onto the estimate.
    let fit = umeyama(reference.positions(), estimate.positions(), true)?;
    let ate_scale = if opts.scale { 1.0 / fit.scale } else { 1.0 };
    let nf = n as f64;
    let mean_g = reference
        .positions()
        .iter()
        .fold(Vec3::zeros(), |a, p| a + p)
        / nf;
    let mean_e = estimate
        .positions()
        .iter()
        .fold(Vec3::zeros(), |a, p| a + p)
        / nf;
    let ate_errors: Vec<f64> = reference
        .positions()
        .iter()
        .zip(estimate.positions())
        .map(|(g, e)| (fit.rotation * (g - mean_g) - (e - mean_e) * ate_scale).norm())
        .collect();
    let ate = (ate_errors.iter().map(|e| e * e).sum::<f64>() / nf).sqrt();

    // RPE over all or sampled pairs.
    let pairs: Vec<(usize, usize)> =
        if opts.max_pairs == 0 || (n as f64) < (opts.max_pairs as f64).sqrt() {
            (0..n).flat_map(|i| (0..n).map(move |j| (i, j))).collect()
        } else {
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
            (0..opts.max_pairs)
                .map(|_| (rng.random_range(0..n), rng.random_range(0..n)))
                .collect()
        };
    let (t_sum, r_sum) = pairs
        .par_iter()
        .map(|&(i, j)| {
            // est_j⁻¹ est_i and gt_j⁻¹ gt_i.
            let a_r = er[j].transpose() * er[i];
            let a_t = er[j].transpose() * (ep[i] - ep[j]);
            let b_r = gr[j].transpose() * gr[i];
            let b_t = gr[j].transpose() * (gp[i] - gp[j]);
            let e_r = a_r.transpose() * b_r;
            let e_t = a_r.transpose() * (b_t - a_t);
            (e_t.norm(), rotation_angle(&e_r))
        })
        .collect::<Vec<_>>()
        .iter()
        .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    let np = pairs.len() as f64;

    // KITTI-style drift on the shifted, scaled poses.
    let shifted_gt = PoseSeries::new(gr, gp, None)
        .ok_or_else(|| EvalError::Degenerate("inconsistent shifted ground truth".into()))?;
    let shifted_est = PoseSeries::new(er, ep, None)
        .ok_or_else(|| EvalError::Degenerate("inconsistent shifted estimate".into()))?;
    let lengths: &[f64] = if opts.kittitype {
        &KITTI_LENGTHS
    } else {
        &TARTAN_LENGTHS
    };
    let segments = segment_errors(&shifted_gt, &shifted_est, lengths, 1)?;
    let (mut t_means, mut r_means) = (Vec::new(), Vec::new());
    for &len in lengths {
        let segs: Vec<_> = segments.iter().filter(|s| s.length == len).collect();
        if !segs.is_empty() {
            let k = segs.len() as f64;
            t_means.push(segs.iter().map(|s| s.t_err).sum::<f64>() / k);
            r_means.push(segs.iter().map(|s| s.r_err).sum::<f64>() / k);
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    Ok(TartanScore {
        ate,
        ate_scale,
        scale,
        rpe_trans: t_sum / np,
        rpe_rot_rad: r_sum / np,
        rpe_pairs: pairs.len(),
        kitti_t_rel: mean(&t_means),
        kitti_r_rel_deg_per_m: mean(&r_means).map(f64::to_degrees),
        ate_errors,
    })
}
