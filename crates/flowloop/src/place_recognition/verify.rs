//! Geometric verification of loop candidates with kornia-rs ORB features, kornia-3d's 5-point
//! essential solver ([`relative_pose_5pt`]) and a 3-D/3-D fit of the scale and translation length
//! (or a full Sim(3) by Umeyama ([`crate::geometry::umeyama`]), as in ORB-SLAM's Sim3 solver,
//! when the 5-point stage is not required).
//!
//! # Keyframe features
//!
//! Each keyframe keeps only its ORB keypoints, their 256-bit descriptors and, where it could be
//! triangulated, a 3-D point per keypoint in the keyframe's camera frame, in the keyframe's
//! *local map units* (the units of its pose-graph node: odometry units divided by the node's
//! scale). Points come from matching the keyframe with the previous one along epipolar lines of
//! the two nodes' relative pose (which resolves the repeated facades that defeat a global ratio
//! test) and triangulating ([`KeyframeFeatures::triangulate_with`]). No image is kept.
//!
//! # Verification of a candidate pair (query `q`, older keyframe `m`)
//!
//! 1. ORB matching (mutual nearest neighbours, Lowe ratio, Hamming cap);
//! 2. `q_from_m` up to scale from the 5-point solver in RANSAC (Sampson threshold); with
//!    [`VerifyParams::require_essential`] (the default) the pair is rejected below
//!    [`VerifyParams::min_inliers`] inliers or [`VerifyParams::min_inlier_fraction`] of the
//!    keypoints;
//! 3. the keypoints with a 3-D point in both keyframes are matched again among themselves and
//!    give 3-D/3-D pairs `X_m ≈ s R X_q + t`. With the 5-point rotation `R` and direction `d`
//!    fixed, `t = λ d` and `(s, λ)` are fitted by linear least squares in a 2-pair RANSAC;
//!    without a 5-point fit, the full Sim(3) by a 3-point Umeyama RANSAC. A pair is an inlier when
//!    it reprojects within [`VerifyParams::reprojection_px`] in both images; the model is refitted
//!    on its inliers;
//! 4. the loop is accepted if there are at least [`VerifyParams::min_sim3_inliers`] 3-D inliers
//!    (and, for a free Sim(3), its rotation agrees with the 5-point one within
//!    [`VerifyParams::max_rotation_disagreement_deg`]);
//! 5. otherwise, with [`VerifyParams::matched_map_translation`] (the default), the translation
//!    length comes from the matched keyframe's local map alone, as a PnP against that map with
//!    the 5-point rotation and direction fixed: each 5-point inlier with a point in `m` and its
//!    pixel in `q` gives a length, a 1-point RANSAC keeps the one under which at least
//!    [`VerifyParams::min_sim3_inliers`] points reproject within
//!    [`VerifyParams::reprojection_px`] in the query. The two keyframes' local maps then need
//!    not share many points, which is what a revisit from a wide baseline (another lane, 5-10 m
//!    to the side) lacks. The relative scale then comes from the few 5-point inliers with a
//!    point in both maps (a 1-point fit of `s` alone, at least 5 agreeing), or is not measured
//!    (`s = 1` with an information of `1e-8` times the edge's largest entry on it).
//!
//! The result is `matched_from_query = (R, t, s)`. Rotation and translation direction are as
//! good as the 5-point fit (tenths of a degree on the synthetic city); translation length and
//! relative scale come from two-view local maps and are much noisier, which the information
//! matrix states: its translation and scale entries are the inverse variances propagated from the
//! scatter of the 3-D residuals. When steps 3 and 5 are impossible (too few local-map points)
//! and [`VerifyParams::allow_rotation_only`] is set, the loop carries the 5-point rotation with an
//! identity scale and a zero translation, and its information matrix says so: the rotation block
//! is informative, the translation and scale entries are `1e-6`.

use super::PlaceError;
use super::hamming;
use crate::geometry::{Mat3, Mat7, PinholeIntrinsics, Quat, Se3, Sim3, Vec3};
use crate::input::FrameIndex;
use crate::odometry::{TwoViewParams, relative_pose_5pt};
use kornia_algebra::Vec3F64;
use kornia_image::{Image, ImageSize};
use kornia_imgproc::features::{OrbDetector, hamming_distance};
use rand::Rng;
use rand::SeedableRng;

/// Parameters of feature extraction and verification.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerifyParams {
    /// ORB keypoints per keyframe. The default 1500 was measured on the README's two-lap demo
    /// over the odometry's RANSAC seeds 0, 1, 2: loop-closed Sim(3) ATE 2.22, 2.74, 3.84 m, all
    /// loops correct, recall 99 / 88 / 93 %; with 2000: 2.41, 4.79, 7.18 m, one false loop on
    /// seed 1, recall 99 / 89 / 91 %, and 12 % more run time; with 1000 (seed 0): 4.13 m. On
    /// the two-lap place test at 320x240 (`tests/place.rs`, `synthetic_loop`) 2000 closes a
    /// little more: 21 of 25 revisits against 19.
    pub orb_keypoints: usize,
    /// ORB pyramid levels.
    pub orb_levels: usize,
    /// Largest Hamming distance of a match (of 256 bits).
    pub max_hamming: u32,
    /// Lowe ratio (best / second best).
    pub ratio: f32,
    /// Fewest ORB matches to try a pair.
    pub min_matches: usize,
    /// Sampson threshold of the 5-point RANSAC, pixels.
    pub essential_threshold_px: f64,
    /// RANSAC iterations of the 5-point stage, at most. A pair runs fewer when its matches
    /// leave few ways to reach the inliers it needs: with `M` matches and `n` needed inliers
    /// ([`Self::min_inliers`], [`Self::min_inlier_fraction`]), a model with `n` inliers has an
    /// inlier ratio of at least `w = n / M`, and `log(1 - c) / log(1 - w^5)` iterations draw an
    /// all-inlier sample of it with probability `c` ([`Self::essential_confidence`]); after that
    /// many a pair without one is rejected. A wrong candidate has barely the matches it needs
    /// (on the two-lap demo 120-270 for about 150 needed inliers, w > 0.55), so it is decided
    /// in 4-60 iterations instead of 500.
    pub essential_iterations: usize,
    /// Probability that the 5-point RANSAC finds a model with the needed inliers when there is
    /// one (the bound on [`Self::essential_iterations`]).
    pub essential_confidence: f64,
    /// Fewest 5-point inliers.
    pub min_inliers: usize,
    /// Fewest 5-point inliers as a fraction of the smaller keypoint count of the pair. Measured
    /// on the synthetic city (`run synth --json` lists every rejected candidate with it): true
    /// revisits in the same lane give 0.3-0.5, the end of one lap (5-10 m beside the start)
    /// 0.086-0.117, look-alike places (the same facades seen across a block) 0.027-0.068.
    pub min_inlier_fraction: f64,
    /// Reprojection threshold of the 3-D/3-D stage (both images), pixels.
    pub reprojection_px: f64,
    /// RANSAC iterations of the 3-D/3-D stage.
    pub sim3_iterations: usize,
    /// Fewest 3-D/3-D inliers for an accepted loop.
    pub min_sim3_inliers: usize,
    /// Largest angle between the 5-point and the Sim(3) rotations, degrees.
    pub max_rotation_disagreement_deg: f64,
    /// When the 3-D/3-D stage fails, measure the translation length of the 5-point motion from
    /// the matched keyframe's local map alone (2-D/3-D, see the module docs; the relative scale
    /// is then measured only where enough points are in both maps).
    pub matched_map_translation: bool,
    /// Accept loops without a 3-D/3-D or 2-D/3-D fit (rotation only, see the module docs).
    pub allow_rotation_only: bool,
    /// Reject a pair whose 5-point fit fails even when the 3-D/3-D fit succeeds.
    pub require_essential: bool,
    /// Smallest ray angle of a triangulated local-map point, degrees.
    pub min_parallax_deg: f64,
    /// Largest reprojection error of a triangulated local-map point, pixels.
    pub triangulation_px: f64,
    /// Smallest standard deviation of a measured loop scale (of `ln s`) that the loop's
    /// information may state: the scatter of a few local-map points understates what their
    /// two-view depths share (one baseline, one plane), so a loop's scale information is capped
    /// at `1 / min_scale_std^2`. 0: no cap. The default 0.05 was measured on the README's
    /// two-lap demo over the odometry's RANSAC seeds 0, 1, 2: loop-closed Sim(3) ATE 5.27,
    /// 4.23, 7.58 m without the cap, 1.55, 3.78, 3.78 m with it (0.03: 4.24 m, 0.1: 3.46 m on
    /// seed 0).
    pub min_scale_std: f64,
    /// Smallest relative standard deviation of a loop's translation length that its
    /// information may state, for the same reason: the length comes from the same two-view
    /// depths as the scale, so the translation block is scaled down until its largest
    /// diagonal entry is at most `1 / (min_length_std |t|)^2` (shape kept, so it stays
    /// positive definite). 0: no cap. The default 0.05 was measured on the README's two-lap
    /// demo over RANSAC seeds 0, 1, 2: loop-closed Sim(3) ATE 2.74, 10.39, 1.46 m without it,
    /// 1.76, 7.46, 1.89 m with it.
    pub min_length_std: f64,
    /// RANSAC seed.
    pub seed: u64,
}

impl Default for VerifyParams {
    fn default() -> Self {
        Self {
            orb_keypoints: 1500,
            orb_levels: 8,
            max_hamming: 64,
            ratio: 0.9,
            min_matches: 30,
            essential_threshold_px: 1.5,
            essential_iterations: 500,
            essential_confidence: 0.999,
            min_inliers: 30,
            min_inlier_fraction: 0.08,
            reprojection_px: 4.0,
            sim3_iterations: 200,
            min_sim3_inliers: 15,
            max_rotation_disagreement_deg: 3.0,
            matched_map_translation: true,
            allow_rotation_only: false,
            require_essential: true,
            min_parallax_deg: 1.0,
            triangulation_px: 2.0,
            min_scale_std: 0.05,
            min_length_std: 0.05,
            seed: 0,
        }
    }
}

/// What a keyframe keeps for verification (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct KeyframeFeatures {
    /// Frame index of the keyframe.
    pub frame_index: FrameIndex,
    /// Intrinsics of the keyframe's image.
    pub intrinsics: PinholeIntrinsics,
    /// Keypoints `[x, y]`, pixels.
    pub keypoints: Vec<[f32; 2]>,
    /// ORB descriptors, one per keypoint.
    pub descriptors: Vec<[u8; 32]>,
    /// Triangulated point of each keypoint in the keyframe's camera frame, local map units.
    pub points: Vec<Option<[f32; 3]>>,
}

/// Why a candidate was rejected (for logs and statistics).
#[derive(Clone, Debug, PartialEq)]
pub enum Rejection {
    /// Fewer ORB matches than [`VerifyParams::min_matches`].
    FewMatches(usize),
    /// The 5-point stage failed or had too few inliers.
    Essential(String),
    /// Too few 3-D/3-D pairs or inliers, and too few 2-D/3-D inliers against the matched map
    /// when that stage ran: the larger of the two counts.
    FewPoints(usize),
    /// Sim(3) and 5-point rotations disagree (degrees).
    RotationDisagreement(f64),
}

impl Rejection {
    /// The stage that rejected the pair: `matches`, `essential`, `points` or `rotation`.
    pub fn stage(&self) -> &'static str {
        match self {
            Self::FewMatches(_) => "matches",
            Self::Essential(_) => "essential",
            Self::FewPoints(_) => "points",
            Self::RotationDisagreement(_) => "rotation",
        }
    }
}

impl std::fmt::Display for Rejection {
    /// What failed, in a few words ("12 ORB matches", "5-point: 18 inliers (0.041 of the
    /// keypoints)").
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::FewMatches(n) => write!(f, "{n} ORB matches"),
            Self::Essential(why) => write!(f, "5-point: {why}"),
            Self::FewPoints(n) => write!(f, "{n} local-map point inliers"),
            Self::RotationDisagreement(deg) => {
                write!(f, "Sim(3) and 5-point rotations {deg:.1} deg apart")
            }
        }
    }
}

/// A verified relative pose.
#[derive(Clone, Debug)]
pub struct Verified {
    /// `matched_from_query`.
    pub matched_from_query: Sim3,
    /// Information in the Sim(3) tangent `[rho; omega; sigma]`.
    pub information: Mat7,
    /// 5-point inliers.
    pub inliers: usize,
    /// 3-D/3-D inliers (0 for a rotation-only loop).
    pub sim3_inliers: usize,
    /// True if the translation length was measured (3-D/3-D or 2-D/3-D stage).
    pub translation_measured: bool,
    /// True if translation and scale were measured (3-D/3-D stage).
    pub scale_measured: bool,
}

fn orb_detector(p: &VerifyParams) -> OrbDetector {
    OrbDetector {
        n_keypoints: p.orb_keypoints,
        n_scales: p.orb_levels,
        ..OrbDetector::default()
    }
}

impl KeyframeFeatures {
    /// Extracts ORB features from a gray image.
    ///
    /// # Errors
    /// [`PlaceError::Image`] if kornia rejects the image.
    pub fn extract(
        frame_index: FrameIndex,
        gray: &image::GrayImage,
        intrinsics: PinholeIntrinsics,
        params: &VerifyParams,
    ) -> Result<Self, PlaceError> {
        let size = ImageSize {
            width: gray.width() as usize,
            height: gray.height() as usize,
        };
        let err = |e: kornia_image::ImageError| PlaceError::Image {
            index: frame_index,
            message: e.to_string(),
        };
        let img = Image::<u8, 1>::new(size, gray.as_raw().clone()).map_err(err)?;
        let f = orb_detector(params)
            .detect_and_extract_u8(&img)
            .map_err(err)?;
        let n = f.descriptors.len().min(f.keypoints_xy.len());
        Ok(Self {
            frame_index,
            intrinsics,
            keypoints: f.keypoints_xy[..n].to_vec(),
            descriptors: f.descriptors[..n].to_vec(),
            points: vec![None; n],
        })
    }

    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True if no keypoint was found.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Keypoints with a 3-D point.
    pub fn point_count(&self) -> usize {
        self.points.iter().filter(|p| p.is_some()).count()
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        self.len() * (8 + 32 + std::mem::size_of::<Option<[f32; 3]>>())
    }

    /// Triangulates points shared with the previous keyframe `prev`, given
    /// `prev_from_self` (the relative pose of the two nodes in `prev`'s local units: `p_prev =
    /// s R p_self + t`). New points are stored in both keyframes (in each one's local units);
    /// points a keypoint already has are kept. Returns the number of points triangulated.
    pub fn triangulate_with(
        &mut self,
        prev: &mut KeyframeFeatures,
        prev_from_self: &Sim3,
        params: &VerifyParams,
    ) -> usize {
        // Camera 1 = prev (units of prev), camera 2 = self: p_self' = R^T (p_prev - t) in prev
        // units, p_self = p_self' / s in self units.
        let r = prev_from_self.rotation_matrix();
        let t = prev_from_self.translation;
        let s = prev_from_self.scale;
        let r21 = r.transpose();
        let t21 = -(r21 * t);
        let matches = epipolar_matches(prev, self, &r21, &t21, params);
        let r21k = mat3_to_kornia(&r21);
        let t21k = Vec3F64::new(t21.x, t21.y, t21.z);
        let (k1, k2) = (prev.intrinsics, self.intrinsics);
        let min_cos = params.min_parallax_deg.to_radians().cos();
        let mut count = 0;
        for (i, j) in matches {
            let (u1, v1) = (
                f64::from(prev.keypoints[i][0]),
                f64::from(prev.keypoints[i][1]),
            );
            let (u2, v2) = (
                f64::from(self.keypoints[j][0]),
                f64::from(self.keypoints[j][1]),
            );
            let (x1, y1) = k1.normalized(u1, v1);
            let (x2, y2) = k2.normalized(u2, v2);
            let ray1 = Vec3F64::new(x1, y1, 1.0);
            let ray2 = Vec3F64::new(x2, y2, 1.0);
            let Some((p, _gap)) =
                kornia_3d::pose::triangulate_midpoint_known_pose(&ray1, &ray2, &r21k, &t21k)
            else {
                continue;
            };
            let p1 = Vec3::new(p.x, p.y, p.z);
            let p2 = r21 * p1 + t21;
            if p1.z <= 0.0 || p2.z <= 0.0 {
                continue;
            }
            // Parallax: angle between the two viewing rays at the point.
            let c2 = -(r21.transpose() * t21); // camera-2 centre in camera-1 frame
            let a = p1.normalize();
            let b = (p1 - c2).normalize();
            if a.dot(&b) > min_cos {
                continue;
            }
            let ok1 = reprojection(&k1, &p1, u1, v1).is_some_and(|e| e <= params.triangulation_px);
            let ok2 = reprojection(&k2, &p2, u2, v2).is_some_and(|e| e <= params.triangulation_px);
            if !(ok1 && ok2) {
                continue;
            }
            if prev.points[i].is_none() {
                prev.points[i] = Some(to_f32(&p1));
            }
            if self.points[j].is_none() {
                self.points[j] = Some(to_f32(&(p2 / s)));
            }
            count += 1;
        }
        count
    }
}

/// Mutual nearest-neighbour matching of ORB descriptors `a` against `b` with a distance cap and
/// Lowe's ratio test: the matches of kornia's `match_descriptors(a, b, Some(max_hamming), true,
/// Some(ratio))`, in the same order and with the same ties (first minimum), in one pass over
/// the distance matrix instead of kornia's two (a forward and a cross-check pass), one
/// [`hamming::scan_row`] per row. Row blocks run in parallel; each keeps the best row of every
/// column, merged in row order. Descriptors past the first `2^23` of `a` or `b` are not
/// matched (no keyframe holds that many).
fn mutual_matches(
    a: &[[u8; 32]],
    b: &[[u8; 32]],
    max_hamming: u32,
    ratio: f32,
) -> Vec<(usize, usize)> {
    use rayon::prelude::*;
    const ROWS: usize = 64;
    let a = &a[..a.len().min(hamming::MAX_INDEX + 1)];
    let b = &b[..b.len().min(hamming::MAX_INDEX + 1)];
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    // Per block: each row's best and second best, and each column's best row (packed).
    type Block = (Vec<hamming::RowBest>, Vec<u32>);
    let blocks: Vec<Block> = a
        .par_chunks(ROWS)
        .enumerate()
        .map(|(c, rows)| {
            let mut cols = vec![u32::MAX; b.len()];
            let mut scratch = vec![0; b.len()];
            let best = rows
                .iter()
                .enumerate()
                .map(|(r, da)| hamming::scan_row(da, c * ROWS + r, b, &mut cols, &mut scratch))
                .collect();
            (best, cols)
        })
        .collect();
    // The packed minimum of the blocks' column bests is the first best row over all rows.
    let mut col_best = vec![u32::MAX; b.len()];
    for (_, cols) in &blocks {
        for (m, &c) in col_best.iter_mut().zip(cols) {
            *m = (*m).min(c);
        }
    }
    blocks
        .iter()
        .flat_map(|(best, _)| best)
        .enumerate()
        .filter_map(|(i, r)| {
            let (j, d) = (
                hamming::unpack_index(r.best),
                hamming::unpack_distance(r.best),
            );
            let second = hamming::unpack_distance(r.second);
            let denom = if second == 0 {
                f32::EPSILON
            } else {
                second as f32
            };
            let mutual = hamming::unpack_index(col_best[j]) == i;
            (d <= max_hamming && mutual && (ratio >= 1.0 || (d as f32) / denom < ratio))
                .then_some((i, j))
        })
        .collect()
}

/// Epipolar-guided matching of two keyframes with a known relative pose (`x2 = R21 x1 + t21`):
/// among the pairs within [`VerifyParams::triangulation_px`] of each other's epipolar line and
/// within [`VerifyParams::max_hamming`], each keypoint of `b` takes its nearest descriptor in
/// `a`, kept when that choice is mutual and passes the ratio test among the epipolar-consistent
/// candidates. Restricting the search to the epipolar band resolves the repeated textures
/// (windows, tiles) that defeat a global ratio test.
fn epipolar_matches(
    a: &KeyframeFeatures,
    b: &KeyframeFeatures,
    r21: &Mat3,
    t21: &Vec3,
    params: &VerifyParams,
) -> Vec<(usize, usize)> {
    if t21.norm() <= 0.0 || a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let e = crate::geometry::skew(t21) * r21;
    let f = 0.5 * (b.intrinsics.fx + b.intrinsics.fy);
    let thr = params.triangulation_px / f;
    let xb: Vec<Vec3> = b
        .keypoints
        .iter()
        .map(|k| {
            let (x, y) = b.intrinsics.normalized(f64::from(k[0]), f64::from(k[1]));
            Vec3::new(x, y, 1.0)
        })
        .collect();
    // best[j] = (i, distance, second distance) over the epipolar-consistent i.
    let mut best_b = vec![(usize::MAX, u32::MAX, u32::MAX); b.len()];
    let mut best_a = vec![(usize::MAX, u32::MAX); a.len()];
    for (i, ka) in a.keypoints.iter().enumerate() {
        let (x, y) = a.intrinsics.normalized(f64::from(ka[0]), f64::from(ka[1]));
        let line = e * Vec3::new(x, y, 1.0);
        let norm = line.x.hypot(line.y);
        // Also skips a NaN norm.
        if norm.is_nan() || norm <= 0.0 {
            continue;
        }
        for (j, x2) in xb.iter().enumerate() {
            if (line.dot(x2) / norm).abs() > thr {
                continue;
            }
            let d = hamming_distance(&a.descriptors[i], &b.descriptors[j]);
            if d > params.max_hamming {
                continue;
            }
            let bj = &mut best_b[j];
            if d < bj.1 {
                *bj = (i, d, bj.1);
            } else if d < bj.2 {
                bj.2 = d;
            }
            if d < best_a[i].1 {
                best_a[i] = (j, d);
            }
        }
    }
    best_b
        .iter()
        .enumerate()
        .filter(|(j, (i, d, second))| {
            *i != usize::MAX
                && best_a[*i].0 == *j
                && (*second == u32::MAX || (*d as f32) < params.ratio * *second as f32)
        })
        .map(|(j, (i, _, _))| (*i, j))
        .collect()
}

fn to_f32(p: &Vec3) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

fn to_f64(p: &[f32; 3]) -> Vec3 {
    Vec3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn mat3_to_kornia(m: &Mat3) -> kornia_algebra::Mat3F64 {
    // Column-major.
    kornia_algebra::Mat3F64::from_cols_array(&[
        m[(0, 0)],
        m[(1, 0)],
        m[(2, 0)],
        m[(0, 1)],
        m[(1, 1)],
        m[(2, 1)],
        m[(0, 2)],
        m[(1, 2)],
        m[(2, 2)],
    ])
}

/// Pixel distance between the projection of `p` and `(u, v)`; `None` behind the camera.
fn reprojection(k: &PinholeIntrinsics, p: &Vec3, u: f64, v: f64) -> Option<f64> {
    let (pu, pv) = k.project(p)?;
    Some((pu - u).hypot(pv - v))
}

/// `X_m ≈ s R X_q + λ d` with `R` and the unit direction `d` known: linear least squares in
/// `(s, λ)` over `pairs`; `None` if degenerate or `s, λ` are not positive.
fn fit_scale_and_length<'a>(
    rot: &Quat,
    dir: &Vec3,
    pairs: impl Iterator<Item = &'a Pair3>,
) -> Option<Sim3> {
    // Normal equations of min Σ |s a_i + λ d - b_i|² with a_i = R X_q,i, b_i = X_m,i.
    let (mut aa, mut ad, mut dd, mut ab, mut db) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pairs {
        let a = rot * p.xq;
        aa += a.dot(&a);
        ad += a.dot(dir);
        dd += dir.dot(dir);
        ab += a.dot(&p.xm);
        db += dir.dot(&p.xm);
    }
    let det = aa * dd - ad * ad;
    if det.is_nan() || det.abs() <= 1e-12 * (aa * dd).max(1e-300) {
        return None;
    }
    let s = (ab * dd - ad * db) / det;
    let lambda = (aa * db - ad * ab) / det;
    (s.is_finite() && s > 0.0 && lambda.is_finite() && lambda >= 0.0)
        .then(|| Sim3::new(*rot, dir * lambda, s))
}

/// Sim(3) `dst ≈ s R src + t` by Umeyama.
fn umeyama_sim3(src: &[Vec3], dst: &[Vec3]) -> Option<Sim3> {
    let fit = crate::geometry::umeyama(src, dst, true).ok()?;
    if !(fit.scale.is_finite() && fit.scale > 0.0) {
        return None;
    }
    let rot = Quat::from_matrix(&fit.rotation);
    let sim = Sim3::new(rot, fit.translation, fit.scale);
    sim.translation.iter().all(|x| x.is_finite()).then_some(sim)
}

struct Pair3 {
    xq: Vec3,
    xm: Vec3,
    uq: [f64; 2],
    um: [f64; 2],
}

/// Both-image reprojection test of a 3-D/3-D pair under `m_from_q`.
fn sim3_inlier(
    m_from_q: &Sim3,
    q_from_m: &Sim3,
    p: &Pair3,
    kq: &PinholeIntrinsics,
    km: &PinholeIntrinsics,
    thr: f64,
) -> bool {
    let in_m = m_from_q.transform_point(&p.xq);
    let in_q = q_from_m.transform_point(&p.xm);
    reprojection(km, &in_m, p.um[0], p.um[1]).is_some_and(|e| e <= thr)
        && reprojection(kq, &in_q, p.uq[0], p.uq[1]).is_some_and(|e| e <= thr)
}

/// Stage 5 (see the [module docs](self)): the translation length `λ` of the 5-point motion
/// `X_q = R X_m + λ t̂` from the matched keyframe's local map. Each 5-point inlier whose keypoint
/// in `m` carries a point `X_m` gives `λ` by least squares over its two image equations in the
/// query (normalised coordinates `x, y`: `(t̂_x - x t̂_z) λ = x P_z - P_x` and the same in `y`,
/// `P = R X_m`); a 1-point RANSAC keeps the `λ` under which most points reproject within
/// [`VerifyParams::reprojection_px`] in the query, refitted on its inliers. Accepted with at
/// least [`VerifyParams::min_sim3_inliers`] inliers; the relative scale by [`relative_scale`]
/// where enough points are in both maps, else not measured (`s = 1`, information
/// [`UNMEASURED`] times the largest entry).
///
/// # Errors
/// The number of inliers found when they are too few.
fn translation_from_matched_map(
    q: &KeyframeFeatures,
    m: &KeyframeFeatures,
    matches: &[(usize, usize)],
    tv: &crate::odometry::TwoViewPose,
    params: &VerifyParams,
) -> Result<Verified, usize> {
    let q_from_m = tv.cam2_from_cam1;
    let (rot, dir) = (q_from_m.rotation, q_from_m.translation.normalize());
    let k = &q.intrinsics;
    // (P = R X_m, observed query pixel, equation rows (a, b) of a λ = b).
    let obs: Vec<(Vec3, [f64; 2], [[f64; 2]; 2])> = matches
        .iter()
        .zip(&tv.inliers)
        .filter(|(_, inlier)| **inlier)
        .filter_map(|(&(i, j), _)| {
            let p = rot * to_f64(&m.points[i]?);
            let u = [f64::from(q.keypoints[j][0]), f64::from(q.keypoints[j][1])];
            let (x, y) = ((u[0] - k.cx) / k.fx, (u[1] - k.cy) / k.fy);
            let rows = [
                [dir.x - x * dir.z, x * p.z - p.x],
                [dir.y - y * dir.z, y * p.z - p.y],
            ];
            Some((p, u, rows))
        })
        .collect();
    let thr = params.reprojection_px;
    let inliers_of = |lambda: f64| -> Vec<bool> {
        obs.iter()
            .map(|(p, u, _)| {
                reprojection(k, &(p + dir * lambda), u[0], u[1]).is_some_and(|e| e <= thr)
            })
            .collect()
    };
    let fit = |mask: &[bool]| -> Option<f64> {
        let (mut aa, mut ab) = (0.0, 0.0);
        for ((_, _, rows), _) in obs.iter().zip(mask).filter(|(_, m)| **m) {
            for [a, b] in rows {
                aa += a * a;
                ab += a * b;
            }
        }
        let lambda = ab / aa;
        (aa > 1e-12 && lambda.is_finite() && lambda > 0.0).then_some(lambda)
    };
    // Hypotheses: the λ of single points (at most 200, evenly spread over the observations).
    let stride = obs.len().div_ceil(200).max(1);
    let hypotheses = obs.iter().step_by(stride).filter_map(|(_, _, rows)| {
        let (aa, ab) = rows
            .iter()
            .fold((0.0, 0.0), |(aa, ab), [a, b]| (aa + a * a, ab + a * b));
        // A point on the line of the translation has no length information.
        let lambda = ab / aa;
        (aa >= 1e-6 && lambda.is_finite() && lambda > 0.0).then_some(lambda)
    });
    let Some((lambda, mask, n)) = ransac_1d(hypotheses, inliers_of, fit) else {
        return Err(0);
    };
    if n < params.min_sim3_inliers {
        return Err(n);
    }
    // Information: var(λ) from the residuals of the inliers' equations; rotation from the pixel
    // noise over the 5-point inliers, as in the 3-D/3-D stage; the scale below.
    let (mut aa, mut rr) = (0.0, 0.0);
    for ((_, _, rows), _) in obs.iter().zip(&mask).filter(|(_, m)| **m) {
        for [a, b] in rows {
            aa += a * a;
            rr += (a * lambda - b).powi(2);
        }
    }
    // Floors: 0.1 % of the length and of the scale (exact synthetic pixels give residuals near
    // zero, and the graph needs a bounded condition number).
    let var_lambda =
        (rr / (2.0 * n as f64 - 1.0).max(1.0) / aa.max(1e-300)).max((1e-3 * lambda).powi(2));
    let five_point = tv.inlier_count();
    let f = 0.5 * (k.fx + k.fy);
    let rot_info = five_point as f64 * f * f * 1e-2;
    let trans_info = 1.0 / var_lambda.max(1e-12);
    let mut info = Mat7::zeros();
    for i in 0..3 {
        info[(i, i)] = trans_info;
        info[(i + 3, i + 3)] = rot_info;
    }
    let m_from_q = Se3::new(rot, dir * lambda).inverse();
    // The 5-point inliers with a point in both maps give the relative scale when enough of
    // them agree (too few for the 3-D/3-D stage's free fit, but here only `s` is unknown).
    let both: Vec<Pair3> = matches
        .iter()
        .zip(&tv.inliers)
        .filter(|(_, inlier)| **inlier)
        .filter_map(|(&(i, j), _)| {
            Some(Pair3 {
                xq: to_f64(&q.points[j]?),
                xm: to_f64(&m.points[i]?),
                uq: [f64::from(q.keypoints[j][0]), f64::from(q.keypoints[j][1])],
                um: [f64::from(m.keypoints[i][0]), f64::from(m.keypoints[i][1])],
            })
        })
        .collect();
    let (scale, scale_measured) = match relative_scale(&m_from_q, &both, q, m, thr) {
        Some((s, var_s)) => {
            info[(6, 6)] = s * s / var_s.max((1e-3 * s).powi(2));
            (s, true)
        }
        None => {
            // Not measured: negligible against the other entries (and against the odometry
            // edges' scale information), yet a condition number the solver accepts.
            info[(6, 6)] = UNMEASURED * trans_info.max(rot_info);
            (1.0, false)
        }
    };
    Ok(Verified {
        matched_from_query: Sim3::new(m_from_q.rotation, m_from_q.translation, scale),
        information: info,
        inliers: five_point,
        sim3_inliers: n,
        translation_measured: true,
        scale_measured,
    })
}

/// Information of an unmeasured entry of a 2-D/3-D loop edge, relative to its largest entry.
const UNMEASURED: f64 = 1e-8;

/// Fewest agreeing pairs for [`relative_scale`].
const MIN_SCALE_PAIRS: usize = 5;

/// The scale `s` of `X_m = s R X_q + t` with the rotation and translation of `m_from_q` fixed:
/// one `s` per pair, a 1-point RANSAC under the both-image reprojection test `thr`, refitted by
/// least squares on its inliers; `(s, var(s))`, or `None` with fewer than [`MIN_SCALE_PAIRS`]
/// inliers.
fn relative_scale(
    m_from_q: &Se3,
    pairs: &[Pair3],
    q: &KeyframeFeatures,
    m: &KeyframeFeatures,
    thr: f64,
) -> Option<(f64, f64)> {
    let (rot, t) = (m_from_q.rotation, m_from_q.translation);
    let model = |s: f64| Sim3::new(rot, t, s);
    let inliers_of = |s: f64| -> Vec<bool> {
        let (fwd, inv) = (model(s), model(s).inverse());
        pairs
            .iter()
            .map(|p| sim3_inlier(&fwd, &inv, p, &q.intrinsics, &m.intrinsics, thr))
            .collect()
    };
    let fit = |mask: &[bool]| -> Option<f64> {
        let (mut aa, mut ab) = (0.0, 0.0);
        for (p, _) in pairs.iter().zip(mask).filter(|(_, b)| **b) {
            let a = rot * p.xq;
            aa += a.dot(&a);
            ab += a.dot(&(p.xm - t));
        }
        let s = ab / aa;
        (aa > 1e-12 && s.is_finite() && s > 0.0).then_some(s)
    };
    let hypotheses = pairs.iter().filter_map(|p| fit_one(&rot, &t, p));
    let (s, mask, n) = ransac_1d(hypotheses, inliers_of, fit)?;
    if n < MIN_SCALE_PAIRS {
        return None;
    }
    let (mut aa, mut rr) = (0.0, 0.0);
    for (p, _) in pairs.iter().zip(&mask).filter(|(_, b)| **b) {
        let a = rot * p.xq;
        aa += a.dot(&a);
        rr += (a * s + t - p.xm).norm_squared();
    }
    let var_s = rr / (3.0 * n as f64 - 1.0) / aa.max(1e-300);
    Some((s, var_s))
}

/// A RANSAC over one parameter: of the `hypotheses`, the one with the most inliers by
/// `inliers_of`, then up to two least-squares refits by `fit` on its inliers, each kept while the
/// inlier count does not drop. `(parameter, inlier mask, inlier count)`; `None` without a
/// hypothesis.
fn ransac_1d(
    hypotheses: impl Iterator<Item = f64>,
    inliers_of: impl Fn(f64) -> Vec<bool>,
    fit: impl Fn(&[bool]) -> Option<f64>,
) -> Option<(f64, Vec<bool>, usize)> {
    let count = |mask: &[bool]| mask.iter().filter(|&&b| b).count();
    let mut best: Option<(f64, Vec<bool>, usize)> = None;
    for x in hypotheses {
        let mask = inliers_of(x);
        let n = count(&mask);
        if best.as_ref().is_none_or(|(_, _, bn)| n > *bn) {
            best = Some((x, mask, n));
        }
    }
    let (mut x, mut mask, mut n) = best?;
    for _ in 0..2 {
        let Some(refit) = fit(&mask) else { break };
        let new_mask = inliers_of(refit);
        let new_n = count(&new_mask);
        if new_n < n {
            break;
        }
        (x, mask, n) = (refit, new_mask, new_n);
    }
    Some((x, mask, n))
}

/// The scale of one pair (see [`relative_scale`]); `None` unless positive and finite.
fn fit_one(rot: &Quat, t: &Vec3, p: &Pair3) -> Option<f64> {
    let a = rot * p.xq;
    let s = a.dot(&(p.xm - t)) / a.dot(&a);
    (s.is_finite() && s > 0.0).then_some(s)
}

/// Verifies the pair (query `q`, matched `m`) as described in the [module docs](self).
///
/// # Errors
/// The [`Rejection`] reason.
pub fn verify_pair(
    q: &KeyframeFeatures,
    m: &KeyframeFeatures,
    params: &VerifyParams,
) -> Result<Verified, Rejection> {
    let mut v = verify_pair_uncapped(q, m, params)?;
    if v.scale_measured && params.min_scale_std > 0.0 {
        let cap = params.min_scale_std.powi(2).recip();
        v.information[(6, 6)] = v.information[(6, 6)].min(cap);
    }
    let len = v.matched_from_query.translation.norm();
    if params.min_length_std > 0.0 && len > 0.0 {
        let cap = (params.min_length_std * len).powi(2).recip();
        let top = (0..3).map(|i| v.information[(i, i)]).fold(0.0, f64::max);
        if top > cap {
            let f = cap / top;
            for i in 0..3 {
                for j in 0..3 {
                    v.information[(i, j)] *= f;
                }
            }
        }
    }
    Ok(v)
}

/// RANSAC iterations that draw at least one all-inlier 5-point sample with probability
/// `confidence` when the inlier ratio is `w` (at least 10; `usize::MAX` when `w` or `confidence`
/// give no bound).
fn ransac_iterations_for(w: f64, confidence: f64) -> usize {
    const MIN: usize = 10;
    if !(w > 0.0 && confidence > 0.0 && confidence < 1.0) {
        return usize::MAX;
    }
    let all_inliers = w.min(1.0).powi(5);
    if all_inliers >= 1.0 {
        return MIN;
    }
    let n = (1.0 - confidence).ln() / (1.0 - all_inliers).ln();
    if n.is_finite() {
        (n.ceil() as usize).max(MIN)
    } else {
        usize::MAX
    }
}

/// [`verify_pair`] without the cap on the scale information.
fn verify_pair_uncapped(
    q: &KeyframeFeatures,
    m: &KeyframeFeatures,
    params: &VerifyParams,
) -> Result<Verified, Rejection> {
    let matches = mutual_matches(
        &m.descriptors,
        &q.descriptors,
        params.max_hamming,
        params.ratio,
    );
    let seed = params.seed ^ ((q.frame_index.get() as u64) << 32) ^ m.frame_index.get() as u64;
    // Stage 2: the 5-point fit on all matches. It checks the rotation of the 3-D/3-D fit and
    // gives the rotation-only fallback; it is required only with `require_essential`.
    let enough = params.min_matches.max(8);
    // A 5-point fit cannot have more inliers than there are matches: a pair with fewer matches
    // than the inliers it would need is decided without the RANSAC (the same outcome, most of
    // the verification time of a wrong candidate).
    let smaller = q.len().min(m.len()).max(1);
    let enough_inliers = |n: usize| {
        n >= params.min_inliers && n as f64 / smaller as f64 >= params.min_inlier_fraction
    };
    // The fewest inliers a model needs, hence the fewest RANSAC draws that find one when it
    // exists (see `VerifyParams::essential_iterations`).
    let needed_inliers = params
        .min_inliers
        .max((params.min_inlier_fraction * smaller as f64).ceil() as usize);
    let iterations = ransac_iterations_for(
        needed_inliers as f64 / matches.len().max(1) as f64,
        params.essential_confidence,
    )
    .min(params.essential_iterations);
    let two_view = if !enough_inliers(matches.len()) {
        Err(format!(
            "{} matches, fewer than the inliers needed ({} and {:.3} of the keypoints)",
            matches.len(),
            params.min_inliers,
            params.min_inlier_fraction
        ))
    } else if matches.len() >= enough {
        let x1: Vec<[f64; 2]> = matches
            .iter()
            .map(|&(i, _)| [f64::from(m.keypoints[i][0]), f64::from(m.keypoints[i][1])])
            .collect();
        let x2: Vec<[f64; 2]> = matches
            .iter()
            .map(|&(_, j)| [f64::from(q.keypoints[j][0]), f64::from(q.keypoints[j][1])])
            .collect();
        relative_pose_5pt(
            &x1,
            &x2,
            &m.intrinsics,
            &q.intrinsics,
            &TwoViewParams {
                threshold_px: params.essential_threshold_px,
                max_iterations: iterations,
                min_inliers: params.min_inliers,
                seed,
                triangulate: false,
            },
        )
        .map_err(|e| format!("{e} ({} matches)", matches.len()))
        .and_then(|tv| {
            let n = tv.inlier_count();
            let fraction = n as f64 / smaller as f64;
            if !enough_inliers(n) {
                Err(format!(
                    "{n} inliers of {} matches ({fraction:.3} of the keypoints)",
                    matches.len()
                ))
            } else {
                Ok(tv)
            }
        })
    } else {
        Err(format!("{} matches", matches.len()))
    };
    if params.require_essential {
        if matches.len() < enough {
            return Err(Rejection::FewMatches(matches.len()));
        }
        if let Err(e) = &two_view {
            return Err(Rejection::Essential(e.clone()));
        }
    }
    let five_point: Option<(Se3, usize)> = two_view
        .as_ref()
        .ok()
        .map(|tv| (tv.cam2_from_cam1, tv.inlier_count()));
    let inliers = five_point.map_or(0, |(_, n)| n);

    // Stage 3 candidates: matches among the keypoints that carry a local-map point in both
    // keyframes (a smaller set, so the ratio test is less often defeated by repeated texture).
    let with_points = |f: &KeyframeFeatures| -> Vec<usize> {
        (0..f.len()).filter(|&i| f.points[i].is_some()).collect()
    };
    let (im, iq) = (with_points(m), with_points(q));
    let dm: Vec<[u8; 32]> = im.iter().map(|&i| m.descriptors[i]).collect();
    let dq: Vec<[u8; 32]> = iq.iter().map(|&j| q.descriptors[j]).collect();
    let point_matches = mutual_matches(&dm, &dq, params.max_hamming, params.ratio);
    let pairs: Vec<Pair3> = point_matches
        .iter()
        .filter_map(|&(a, b)| {
            let (i, j) = (im[a], iq[b]);
            let (pm, pq) = (m.points[i]?, q.points[j]?);
            Some(Pair3 {
                xq: to_f64(&pq),
                xm: to_f64(&pm),
                uq: [f64::from(q.keypoints[j][0]), f64::from(q.keypoints[j][1])],
                um: [f64::from(m.keypoints[i][0]), f64::from(m.keypoints[i][1])],
            })
        })
        .collect();

    let rotation_only = |why: Rejection| -> Result<Verified, Rejection> {
        let Some((q_from_m_rot, inliers)) = five_point else {
            return Err(why);
        };
        if !params.allow_rotation_only {
            return Err(why);
        }
        let rot = q_from_m_rot.rotation.inverse();
        let n = inliers as f64;
        let mut info = Mat7::identity() * 1e-6;
        for k in 3..6 {
            info[(k, k)] = n * 1e2;
        }
        Ok(Verified {
            matched_from_query: Sim3::new(rot, Vec3::zeros(), 1.0),
            information: info,
            inliers,
            sim3_inliers: 0,
            translation_measured: false,
            scale_measured: false,
        })
    };
    // The fallback of a failed 3-D/3-D stage: the translation length from the matched
    // keyframe's map (2-D/3-D), else rotation only (when allowed), else the rejection.
    let fallback = |why: Rejection| -> Result<Verified, Rejection> {
        let (Ok(tv), true) = (&two_view, params.matched_map_translation) else {
            return rotation_only(why);
        };
        match translation_from_matched_map(q, m, &matches, tv, params) {
            Ok(v) => Ok(v),
            Err(n) => {
                let best = match why {
                    Rejection::FewPoints(k) => Rejection::FewPoints(k.max(n)),
                    other => other,
                };
                rotation_only(best)
            }
        }
    };
    if pairs.len() < params.min_sim3_inliers.max(3) {
        return fallback(Rejection::FewPoints(pairs.len()));
    }

    // 3-point RANSAC over the 3-D/3-D pairs.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (kq, km) = (&q.intrinsics, &m.intrinsics);
    let thr = params.reprojection_px;
    let count_inliers = |model: &Sim3| -> Vec<bool> {
        let inv = model.inverse();
        pairs
            .iter()
            .map(|p| sim3_inlier(model, &inv, p, kq, km, thr))
            .collect()
    };
    // With a 5-point fit the rotation and the translation direction are fixed and only the
    // scale `s` and the translation length `λ` are fitted (2 pairs per sample); without one, the
    // full Sim(3) is fitted from 3 pairs by Umeyama.
    let direction = five_point.map(|(q_from_m, _)| {
        let m_from_q = q_from_m.inverse();
        (m_from_q.rotation, m_from_q.translation.normalize())
    });
    let fit = |idx: &[usize]| -> Option<Sim3> {
        match direction {
            Some((rot, dir)) => fit_scale_and_length(&rot, &dir, idx.iter().map(|&i| &pairs[i])),
            None => {
                let src: Vec<Vec3> = idx.iter().map(|&i| pairs[i].xq).collect();
                let dst: Vec<Vec3> = idx.iter().map(|&i| pairs[i].xm).collect();
                umeyama_sim3(&src, &dst)
            }
        }
    };
    let sample = if direction.is_some() { 2 } else { 3 };
    let mut best: Option<(Vec<bool>, usize)> = None;
    for _ in 0..params.sim3_iterations {
        let idx: Vec<usize> = (0..sample)
            .map(|_| rng.random_range(0..pairs.len()))
            .collect();
        if (1..idx.len()).any(|a| idx[..a].contains(&idx[a])) {
            continue;
        }
        let Some(model) = fit(&idx) else {
            continue;
        };
        let mask = count_inliers(&model);
        let n = mask.iter().filter(|&&b| b).count();
        if best.as_ref().is_none_or(|(_, bn)| n > *bn) {
            best = Some((mask, n));
        }
    }
    let Some((mut mask, mut n)) = best else {
        return fallback(Rejection::FewPoints(0));
    };
    // Refit on the inliers, twice (the inlier set may grow).
    let mut model = None;
    for _ in 0..2 {
        if n < 3 {
            break;
        }
        let idx: Vec<usize> = (0..pairs.len()).filter(|&i| mask[i]).collect();
        let Some(mm) = fit(&idx) else {
            break;
        };
        let new_mask = count_inliers(&mm);
        let new_n = new_mask.iter().filter(|&&b| b).count();
        model = Some(mm);
        if new_n < n {
            break;
        }
        mask = new_mask;
        n = new_n;
    }
    let Some(model) = model else {
        return fallback(Rejection::FewPoints(n));
    };
    if n < params.min_sim3_inliers {
        return fallback(Rejection::FewPoints(n));
    }
    // Rotation agreement with the 5-point fit, when there is one.
    if let Some((q_from_m_rot, _)) = five_point {
        let r_5pt = q_from_m_rot.rotation.inverse();
        let disagreement = r_5pt.angle_to(&model.rotation).to_degrees();
        if disagreement > params.max_rotation_disagreement_deg {
            return Err(Rejection::RotationDisagreement(disagreement));
        }
    }
    // Information: rotation from the pixel noise over the inliers; translation and scale from
    // the scatter of the 3-D residuals `s R X_q + t - X_m` of the inliers (per-coordinate
    // variance σ²), propagated through the least-squares fit: with the 5-point direction fixed,
    // cov(s, λ) = σ² N⁻¹ of the 2 x 2 normal matrix; for the free Umeyama fit, var(t) = σ² / n
    // and var(s) = σ² / Σ|R X_q - mean|². Local-map points are noisy, so these are the weak
    // entries of the loop edge.
    let inl: Vec<&Pair3> = pairs
        .iter()
        .zip(&mask)
        .filter(|(_, b)| **b)
        .map(|(p, _)| p)
        .collect();
    let nf = inl.len().max(1) as f64;
    let dof = if direction.is_some() { 2.0 } else { 7.0 };
    let rot = model.rotation;
    let sigma2 = inl
        .iter()
        .map(|p| (model.transform_point(&p.xq) - p.xm).norm_squared())
        .sum::<f64>()
        / (3.0 * nf - dof).max(1.0);
    let (var_s, var_t) = match direction {
        Some((_, dir)) => {
            let (mut aa, mut ad) = (0.0, 0.0);
            for p in &inl {
                let a = rot * p.xq;
                aa += a.dot(&a);
                ad += a.dot(&dir);
            }
            let det = (aa * nf - ad * ad).max(1e-300);
            (sigma2 * nf / det, sigma2 * aa / det)
        }
        None => {
            let mean = inl.iter().map(|p| rot * p.xq).sum::<Vec3>() / nf;
            let spread: f64 = inl.iter().map(|p| (rot * p.xq - mean).norm_squared()).sum();
            (sigma2 / spread.max(1e-300), sigma2 / nf)
        }
    };
    let f = 0.5 * (km.fx + km.fy);
    let pixel_sigma = 1.0 / f; // radians per pixel
    let rot_info = nf / (pixel_sigma * pixel_sigma) * 1e-2;
    let trans_info = 1.0 / (var_t + sigma2 / nf).max(1e-12);
    let scale_info = model.scale.powi(2) / var_s.max(1e-12);
    let mut info = Mat7::zeros();
    for k in 0..3 {
        info[(k, k)] = trans_info;
        info[(k + 3, k + 3)] = rot_info;
    }
    info[(6, 6)] = scale_info;
    Ok(Verified {
        matched_from_query: model,
        information: info,
        inliers: if inliers > 0 { inliers } else { n },
        sim3_inliers: n,
        translation_measured: true,
        scale_measured: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use kornia_imgproc::features::match_descriptors;
    use rand_chacha::ChaCha8Rng;

    /// `n` descriptors: random ones, and copies of `base` with a few bits flipped (true
    /// matches), exact duplicates (ties) among them.
    fn descriptors(n: usize, base: &[[u8; 32]], seed: u64) -> Vec<[u8; 32]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|k| {
                if k % 3 == 0 || base.is_empty() {
                    std::array::from_fn(|_| rng.random())
                } else if k % 7 == 1 && k > 0 {
                    base[(k - 1) % base.len()]
                } else {
                    let mut d = base[k % base.len()];
                    for _ in 0..rng.random_range(0..40) {
                        let bit = rng.random_range(0..256);
                        d[bit / 8] ^= 1 << (bit % 8);
                    }
                    d
                }
            })
            .collect()
    }

    #[test]
    fn ransac_iterations_follow_the_all_inlier_sample_probability() {
        // log(1 - 0.999) / log(1 - 0.5^5) = 217.6.
        assert_eq!(ransac_iterations_for(0.5, 0.999), 218);
        // The check: 218 draws miss an all-inlier sample with probability <= 0.001.
        assert!((1.0f64 - 0.5f64.powi(5)).powi(218) <= 1e-3);
        assert!((1.0f64 - 0.5f64.powi(5)).powi(217) > 1e-3);
        // A candidate whose matches must nearly all be inliers is decided at once.
        assert_eq!(ransac_iterations_for(0.89, 0.999), 10);
        assert_eq!(ransac_iterations_for(1.5, 0.999), 10);
        // A low needed ratio leaves the cap in charge; no bound without a ratio or confidence.
        assert!(ransac_iterations_for(0.1, 0.999) > 500_000);
        assert_eq!(ransac_iterations_for(0.0, 0.999), usize::MAX);
        assert_eq!(ransac_iterations_for(0.5, 1.0), usize::MAX);
        assert_eq!(ransac_iterations_for(f64::NAN, 0.999), usize::MAX);
    }

    /// The one-pass matcher returns kornia's two-pass matches exactly, ties and edge sizes
    /// included.
    #[test]
    fn mutual_matches_are_kornias_matches() {
        let base = descriptors(500, &[], 1);
        for (na, nb, max_h, ratio) in [
            (500, 700, 64, 0.9),
            (700, 500, 80, 0.8),
            (130, 129, 256, 1.0),
            (1, 40, 64, 0.9),
            (40, 1, 64, 0.9),
            (0, 10, 64, 0.9),
        ] {
            let a: Vec<[u8; 32]> = base.iter().copied().take(na).collect();
            let b = descriptors(nb, &base, 2 + na as u64);
            let ours = mutual_matches(&a, &b, max_h, ratio);
            let theirs = match_descriptors(&a, &b, Some(max_h), true, Some(ratio));
            assert_eq!(ours, theirs, "{na} x {nb}, max {max_h}, ratio {ratio}");
            if na >= 100 {
                assert!(ours.len() > na / 10, "{na} x {nb}: {} matches", ours.len());
            }
        }
    }
}
