//! The road under a ground vehicle's camera, and the monocular scale it gives.
//!
//! A monocular chain knows its motion up to a scale that drifts from keyframe to keyframe
//! (the map's scale compounds every step's error). A car's camera rides at a fixed height `h`
//! above the road, so the road's image motion between two keyframes measures the step's true
//! length: a road point `X` (with `n · X = h`, `n` the road's normal in the first camera)
//! moves by the homography `H = R + t n^T / h`, in which only `rho = |t| / h` is unknown
//! once the rotation `R` and the direction of `t` are known (the 5-point fit gives both,
//! precisely). `rho` times the known height is the step in metres, measured afresh at every
//! keyframe, so its error does not compound. This is the scale of monocular driving odometry
//! (VISO2-M, Kitt et al. 2010; Song and Chandraker, CVPR 2014), from the road's pixels
//! directly, because a road has too few corners for a plane fit to tracked points.
//!
//! [`RoadAligner`] finds `rho` by minimising a robust (Huber) photometric error between the
//! reference's road region and the current image warped by `H`, over a grid in `log rho`
//! and then a golden-section refinement; around a prediction (the chain's scale) or, while
//! the chain's unit is unknown, by scanning a wide range. The normal is the camera's down axis
//! made perpendicular to the direction of motion (a car moves parallel to its road), so the
//! camera's pitch need not be calibrated. The road region is a triangle below the horizon,
//! in normalised coordinates ([`RoadParams`]): the same region at any image size.

use super::lk::LkPyramid;
use crate::geometry::{PinholeIntrinsics, Quat, Vec3};
use kornia_image::Image;

/// Parameters of [`RoadAligner`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RoadParams {
    /// The road region starts this far below the principal point, in normalised image
    /// coordinates (0.08: road points up to 12.5 camera heights ahead).
    pub min_ray_y: f64,
    /// The region holds `|x| <= half_width * y` in normalised coordinates (1: up to one
    /// camera height to either side of the camera; 2 took in more parked cars and raised
    /// KITTI 07's t_rel, measured).
    pub half_width: f64,
    /// Huber width of the photometric error, intensity (0..1).
    pub huber: f32,
    /// The finest pyramid level whose width is at most this is used (1300: KITTI's 1241
    /// columns at full resolution; 700, KITTI's half resolution, gave a Sim(3) ATE over
    /// KITTI 00 frames 14-99 of 0.120 m in the median of RANSAC seeds 0-19, full resolution
    /// 0.106 m, at the same frame rate, since at most [`Self::max_pixels`] are compared).
    pub max_width: usize,
    /// Fewest road pixels (those with an intensity gradient) for a fit.
    pub min_pixels: usize,
    /// Most road pixels compared (the textured ones, thinned evenly).
    pub max_pixels: usize,
    /// The smallest road motion that is measured: at `rho`, the nearest road row must move
    /// at least this many pixels of the level used.
    pub min_motion_px: f64,
}

impl Default for RoadParams {
    fn default() -> Self {
        Self {
            min_ray_y: 0.08,
            half_width: 1.0,
            huber: 0.04,
            max_width: 1300,
            min_pixels: 400,
            max_pixels: 4000,
            min_motion_px: 2.0,
        }
    }
}

/// Why [`RoadAligner::best_rho`] found no `rho`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum RoadMiss {
    /// The best `rho` lies on the search's edge: the answer is outside it.
    Edge,
    /// Too few pixels stay in view, or the road moves too little.
    Unmeasurable,
}

/// Width of [`RoadAligner::scan`]'s sub-ranges, as a factor of `rho`.
const SCAN_FACTOR: f64 = 3.0;
/// Spacing of the search grid in `log rho` (3 %).
const GRID_STEP: f64 = 0.03;
/// Golden-section steps in the best grid cell (the bracket shrinks to 0.8 % of a cell).
const GOLDEN_STEPS: usize = 10;

/// The photometric alignment of the road between a reference and a current frame, for a
/// known rotation and direction of motion `cur_from_ref`.
pub(crate) struct RoadAligner<'a> {
    current: &'a Image<f32, 1>,
    camera: LevelCamera,
    /// Per road pixel: `R ray` and `t (n · ray)` (unit `t`): its image at `rho` is the
    /// projection of `a + rho b`.
    a: Vec<Vec3>,
    b: Vec<Vec3>,
    /// The reference's intensities of the road pixels.
    values: Vec<f32>,
    params: RoadParams,
}

impl<'a> RoadAligner<'a> {
    /// The reference's textured road pixels at the finest level no wider than
    /// [`RoadParams::max_width`]; `None` when there are fewer than
    /// [`RoadParams::min_pixels`], the frames' sizes differ or the motion is (nearly)
    /// vertical.
    pub(crate) fn new(
        reference: &LkPyramid,
        current: &'a LkPyramid,
        k: &PinholeIntrinsics,
        rotation: &Quat,
        direction: &Vec3,
        params: &RoadParams,
    ) -> Option<Self> {
        let level = (0..=reference.max_level())
            .find(|&l| reference.level(l).width() <= params.max_width)
            .unwrap_or(reference.max_level());
        let (img0, img1) = (reference.level(level), current.level(level));
        if (img0.width(), img0.height()) != (img1.width(), img1.height()) {
            return None;
        }
        let camera = LevelCamera::new(k, level);
        // The road's normal: the down axis made perpendicular to the motion (in the
        // reference frame the camera moves along `-R^T t`).
        let motion = -(rotation.inverse() * direction);
        let normal = (Vec3::y() - motion * motion.y).try_normalize(1e-9)?;
        let (rays, values) = road_pixels(img0, reference.grad_level(level), &camera, params);
        let (mut a, mut b, mut kept) = (Vec::new(), Vec::new(), Vec::new());
        for (ray, v) in rays.iter().zip(values) {
            let nd = normal.dot(ray);
            if nd > 0.0 {
                a.push(rotation * ray);
                b.push(direction * nd);
                kept.push(v);
            }
        }
        (kept.len() >= params.min_pixels).then_some(Self {
            current: img1,
            camera,
            a,
            b,
            values: kept,
            params: *params,
        })
    }

    /// The best `rho` within a `factor` of `prediction`: a grid in `log rho` ([`GRID_STEP`]
    /// apart) over the pixels in view at both ends of the search (so every `rho` is costed
    /// over the same pixels), then a golden-section search in the best cell.
    ///
    /// # Errors
    /// [`RoadMiss::Edge`] when the best `rho` lies on the search's edge,
    /// [`RoadMiss::Unmeasurable`] when fewer than [`RoadParams::min_pixels`] pixels stay in
    /// view or the nearest road pixel moves less than [`RoadParams::min_motion_px`].
    pub(crate) fn best_rho(&self, prediction: f64, factor: f64) -> Result<f64, RoadMiss> {
        let grid = self.grid(prediction / factor, prediction * factor)?;
        let mut pairs = Vec::with_capacity(grid.keep.len());
        let rho = golden(
            grid.at(grid.best - 1),
            grid.at(grid.best + 1),
            GOLDEN_STEPS,
            |l| self.cost(&grid.keep, l.exp(), &mut pairs),
        )
        .exp();
        // The nearest road pixel must move enough for `rho` to be measured: its image
        // moves by about `rho |b| f / z(a)`.
        let motion_px = grid
            .keep
            .iter()
            .map(|&i| rho * self.b[i].norm() / self.a[i].z.max(1e-9))
            .fold(0.0, f64::max)
            * self.camera.fx.max(self.camera.fy);
        if motion_px < self.params.min_motion_px {
            return Err(RoadMiss::Unmeasurable);
        }
        Ok(rho)
    }

    /// The best `rho` in a wide range `[lo, hi]`, where the near road leaves the view for the
    /// larger `rho` tried: the range is scanned in overlapping sub-ranges of a factor
    /// [`SCAN_FACTOR`], each over the pixels in view across it, and the sub-range whose
    /// interior minimum dips deepest below its median cost wins (a true match dips to the
    /// image noise, a wrong one only to the texture's variance; costs over different pixels
    /// are compared only through that ratio).
    ///
    /// # Errors
    /// [`RoadMiss::Unmeasurable`] when no sub-range has an interior minimum.
    pub(crate) fn scan(&self, lo: f64, hi: f64) -> Result<f64, RoadMiss> {
        let mut best: Option<(f64, f64)> = None;
        let mut start = lo;
        while start < hi {
            let end = (start * SCAN_FACTOR).min(hi);
            if let Ok(grid) = self.grid(start, end) {
                let mut sorted = grid.costs.clone();
                sorted.sort_by(f64::total_cmp);
                let median = sorted[sorted.len() / 2];
                let dip = grid.costs[grid.best] / median;
                if median > 0.0 && best.is_none_or(|(_, d)| dip < d) {
                    best = Some((grid.at(grid.best).exp(), dip));
                }
            }
            start *= SCAN_FACTOR.sqrt();
        }
        best.map(|(rho, _)| rho).ok_or(RoadMiss::Unmeasurable)
    }

    /// The cost on a grid in `log rho` over `[lo, hi]`, over the pixels in view at both
    /// ends.
    ///
    /// # Errors
    /// [`RoadMiss::Unmeasurable`] for an empty range, fewer than [`RoadParams::min_pixels`]
    /// pixels or no finite cost; [`RoadMiss::Edge`] when the minimum is at an end.
    fn grid(&self, lo: f64, hi: f64) -> Result<Grid, RoadMiss> {
        if !(lo > 0.0 && hi > lo && hi.is_finite()) {
            return Err(RoadMiss::Unmeasurable);
        }
        let keep: Vec<usize> = (0..self.a.len())
            .filter(|&i| self.warp(i, lo).is_some() && self.warp(i, hi).is_some())
            .collect();
        if keep.len() < self.params.min_pixels {
            return Err(RoadMiss::Unmeasurable);
        }
        let (llo, lhi) = (lo.ln(), hi.ln());
        let steps = (((lhi - llo) / GRID_STEP).ceil() as usize).clamp(6, 300);
        let mut grid = Grid {
            keep,
            llo,
            lhi,
            steps,
            costs: Vec::with_capacity(steps + 1),
            best: 0,
        };
        let mut pairs = Vec::with_capacity(grid.keep.len());
        for i in 0..=steps {
            let c = self.cost(&grid.keep, grid.at(i).exp(), &mut pairs);
            grid.costs.push(c);
        }
        grid.best = (0..=steps)
            .min_by(|&a, &b| grid.costs[a].total_cmp(&grid.costs[b]))
            .ok_or(RoadMiss::Unmeasurable)?;
        if !grid.costs[grid.best].is_finite() {
            return Err(RoadMiss::Unmeasurable);
        }
        if grid.best == 0 || grid.best == steps {
            return Err(RoadMiss::Edge);
        }
        Ok(grid)
    }

    /// Where road pixel `i` lands at `rho`, in the level's pixels, if inside the image with
    /// a pixel to spare for the bilinear read.
    fn warp(&self, i: usize, rho: f64) -> Option<(f64, f64)> {
        let (u, v) = self.camera.project(&(self.a[i] + self.b[i] * rho))?;
        let (w, h) = (self.current.width(), self.current.height());
        (u >= 0.0 && v >= 0.0 && u < (w - 1) as f64 && v < (h - 1) as f64).then_some((u, v))
    }

    /// The Huber error of the zero-mean intensity differences between the pixels `keep` and
    /// their images at `rho` (the mean of each side removed, for exposure changes);
    /// `pairs` is scratch.
    fn cost(&self, keep: &[usize], rho: f64, pairs: &mut Vec<(f32, f32)>) -> f64 {
        let w = self.current.width();
        let data = self.current.as_slice();
        pairs.clear();
        for &i in keep {
            let Some((u, v)) = self.warp(i, rho) else {
                return f64::INFINITY;
            };
            let (c, r) = (u as usize, v as usize);
            let (fx, fy) = ((u - c as f64) as f32, (v - r as f64) as f32);
            let j = r * w + c;
            let top = data[j] + fx * (data[j + 1] - data[j]);
            let bottom = data[j + w] + fx * (data[j + w + 1] - data[j + w]);
            pairs.push((self.values[i], top + fy * (bottom - top)));
        }
        let n = pairs.len() as f32;
        let (sa, sb) = pairs
            .iter()
            .fold((0.0, 0.0), |(sa, sb), (a, b)| (sa + a, sb + b));
        let (ma, mb) = (sa / n, sb / n);
        let huber = self.params.huber;
        let sum: f64 = pairs
            .iter()
            .map(|(a, b)| {
                let r = ((a - ma) - (b - mb)).abs();
                f64::from(if r <= huber {
                    0.5 * r * r
                } else {
                    huber * (r - 0.5 * huber)
                })
            })
            .sum();
        sum / f64::from(n)
    }
}

/// The camera at a pyramid level: `PinholeIntrinsics` with its pixels mapped to the level's
/// (`u_l = (u + 0.5) / 2^l - 0.5`).
struct LevelCamera {
    k: PinholeIntrinsics,
    level_scale: f64,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

impl LevelCamera {
    fn new(k: &PinholeIntrinsics, level: usize) -> Self {
        let s = f64::from(1u32 << level.min(16));
        Self {
            k: *k,
            level_scale: s,
            fx: k.fx / s,
            fy: k.fy / s,
            cx: (k.cx + 0.5) / s - 0.5,
            cy: (k.cy + 0.5) / s - 0.5,
        }
    }

    /// The level pixel of a camera-frame point (`None` behind the camera).
    fn project(&self, p: &Vec3) -> Option<(f64, f64)> {
        if self.k.distortion.is_zero() {
            if p.z <= 0.0 {
                return None;
            }
            return Some((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy));
        }
        let (u, v) = self.k.project(p)?;
        let s = self.level_scale;
        Some(((u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5))
    }

    /// The normalised ray `(x, y, 1)` of a level pixel (undistorted).
    fn ray(&self, c: usize, r: usize) -> Vec3 {
        let s = self.level_scale;
        let (x, y) = self
            .k
            .normalized((c as f64 + 0.5) * s - 0.5, (r as f64 + 0.5) * s - 0.5);
        Vec3::new(x, y, 1.0)
    }
}

/// The photometric cost of a `rho` range on a grid ([`RoadAligner::grid`]).
struct Grid {
    /// The road pixels in view over the whole range.
    keep: Vec<usize>,
    /// `log rho` of the range's ends.
    llo: f64,
    lhi: f64,
    /// Grid intervals.
    steps: usize,
    /// The cost at each of the `steps + 1` grid points.
    costs: Vec<f64>,
    /// The grid point of the least cost.
    best: usize,
}

impl Grid {
    /// `log rho` of grid point `i`.
    fn at(&self, i: usize) -> f64 {
        self.llo + (self.lhi - self.llo) * i as f64 / self.steps as f64
    }
}

/// The minimum of `f` on `[a, b]` by `iterations` golden-section steps.
fn golden(mut a: f64, mut b: f64, iterations: usize, mut f: impl FnMut(f64) -> f64) -> f64 {
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut m1, mut m2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (f(m1), f(m2));
    for _ in 0..iterations {
        if f1 < f2 {
            b = m2;
            (m2, f2) = (m1, f1);
            m1 = b - g * (b - a);
            f1 = f(m1);
        } else {
            a = m1;
            (m1, f1) = (m2, f2);
            m2 = a + g * (b - a);
            f2 = f(m2);
        }
    }
    0.5 * (a + b)
}

/// The rays and intensities of the reference's textured road pixels: those in the road
/// region ([`RoadParams::min_ray_y`], [`RoadParams::half_width`]) whose gradient is at least
/// the region's median, thinned evenly to at most [`RoadParams::max_pixels`].
fn road_pixels(
    img: &Image<f32, 1>,
    (gx, gy): (&Image<f32, 1>, &Image<f32, 1>),
    camera: &LevelCamera,
    params: &RoadParams,
) -> (Vec<Vec3>, Vec<f32>) {
    let (w, h) = (img.width(), img.height());
    let (data, gx, gy) = (img.as_slice(), gx.as_slice(), gy.as_slice());
    let mut cand: Vec<(usize, Vec3, f32)> = Vec::new();
    for r in 1..h.saturating_sub(1) {
        // Without distortion a row's ray height is that of any of its pixels: skip the rows
        // above the region at once.
        if camera.k.distortion.is_zero() && camera.ray(0, r).y < params.min_ray_y {
            continue;
        }
        for c in 1..w.saturating_sub(1) {
            let ray = camera.ray(c, r);
            if ray.y < params.min_ray_y || ray.x.abs() > params.half_width * ray.y {
                continue;
            }
            let i = r * w + c;
            cand.push((i, ray, gx[i].hypot(gy[i])));
        }
    }
    let mut mags: Vec<f32> = cand.iter().map(|c| c.2).collect();
    let threshold = if mags.is_empty() {
        0.0
    } else {
        let mid = mags.len() / 2;
        *mags.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    cand.retain(|c| c.2 >= threshold && c.2 > 0.0);
    let stride = cand.len().div_ceil(params.max_pixels.max(1)).max(1);
    cand.into_iter()
        .step_by(stride)
        .map(|(i, ray, _)| (ray, data[i]))
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A textured road: smooth random blobs of intensity on the plane `y = height` of the
    /// first camera (texture coordinates: the plane's x and z, metres), and a sky above.
    struct Road {
        blobs: Vec<(f64, f64, f64, f64)>,
        height: f64,
    }

    impl Road {
        fn new(height: f64, seed: u64) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let blobs = (0..1500)
                .map(|_| {
                    (
                        rng.random_range(-8.0..8.0),
                        rng.random_range(0.0..60.0),
                        rng.random_range(0.05..0.25),
                        rng.random_range(-0.4..0.4),
                    )
                })
                .collect();
            Self { blobs, height }
        }

        fn intensity(&self, x: f64, z: f64) -> f32 {
            let v: f64 = self
                .blobs
                .iter()
                .map(|&(bx, bz, r, a)| {
                    let d2 = (x - bx).powi(2) + (z - bz).powi(2);
                    if d2 > 9.0 * r * r {
                        0.0
                    } else {
                        a * (-d2 / (r * r)).exp()
                    }
                })
                .sum();
            (0.5 + v).clamp(0.0, 1.0) as f32
        }

        /// The image of camera `cam_from_first` (the road's frame is the first camera's).
        fn render(&self, k: &PinholeIntrinsics, cam_from_first: &Se3) -> Image<f32, 1> {
            let first_from_cam = cam_from_first.inverse();
            let (w, h) = (k.width as usize, k.height as usize);
            let mut data = vec![0.2f32; w * h];
            let centre = first_from_cam.translation;
            for r in 0..h {
                for c in 0..w {
                    let (x, y) = k.normalized(c as f64, r as f64);
                    let dir = first_from_cam.rotation * Vec3::new(x, y, 1.0);
                    if dir.y <= 1e-6 {
                        continue;
                    }
                    let t = (self.height - centre.y) / dir.y;
                    let p = centre + dir * t;
                    data[r * w + c] = self.intensity(p.x, p.z);
                }
            }
            Image::new([w, h].into(), data).unwrap_or_else(|_| unreachable!())
        }
    }

    fn camera() -> PinholeIntrinsics {
        PinholeIntrinsics::new(300.0, 300.0, 160.0, 100.0, 320, 200)
            .unwrap_or_else(|_| unreachable!())
    }

    /// `cam_from_first` of a second camera `step` metres ahead (and a tenth of that to the
    /// right), turned by `yaw` radians.
    fn motion(step: f64, yaw: f64) -> Se3 {
        let rot = Quat::from_axis_angle(&Vec3::y_axis(), yaw);
        let first_from_cam = Se3::new(rot, Vec3::new(0.1 * step, 0.0, step));
        first_from_cam.inverse()
    }

    fn aligner_for<'a>(
        ref_pyr: &LkPyramid,
        cur_pyr: &'a LkPyramid,
        cam_from_first: &Se3,
    ) -> Option<RoadAligner<'a>> {
        let t = cam_from_first.translation;
        RoadAligner::new(
            ref_pyr,
            cur_pyr,
            &camera(),
            &cam_from_first.rotation,
            &(t / t.norm()),
            &RoadParams::default(),
        )
    }

    #[test]
    fn recovers_the_step_over_height_of_a_rendered_road() {
        let k = camera();
        for (seed, height, step, yaw) in [
            (0, 1.65, 1.0, 0.0),
            (1, 1.5, 2.2, 0.03),
            (2, 1.2, 0.5, -0.05),
        ] {
            let road = Road::new(height, seed);
            let cam_from_first = motion(step, yaw);
            let reference = LkPyramid::new(road.render(&k, &Se3::identity()), 2)
                .unwrap_or_else(|_| unreachable!());
            let current = LkPyramid::new(road.render(&k, &cam_from_first), 2)
                .unwrap_or_else(|_| unreachable!());
            let aligner = aligner_for(&reference, &current, &cam_from_first)
                .unwrap_or_else(|| panic!("no road pixels, seed {seed}"));
            let truth = cam_from_first.translation.norm() / height;
            // Around a prediction 20 % off.
            let rho = aligner
                .best_rho(truth * 1.2, 1.4)
                .unwrap_or_else(|e| panic!("seed {seed}: {e:?}"));
            assert!(
                (rho / truth - 1.0).abs() < 0.01,
                "seed {seed}: {rho} vs {truth}"
            );
            // Without a prediction: the wide scan.
            let scanned = aligner
                .scan(0.01, 4.0)
                .unwrap_or_else(|e| panic!("seed {seed}: {e:?}"));
            assert!(
                (scanned / truth - 1.0).abs() < 0.04,
                "seed {seed}: {scanned} vs {truth}"
            );
        }
    }

    #[test]
    fn a_prediction_too_far_off_is_an_edge_and_a_blank_road_is_refused() {
        let k = camera();
        let road = Road::new(1.65, 3);
        let cam_from_first = motion(1.5, 0.0);
        let reference =
            LkPyramid::new(road.render(&k, &Se3::identity()), 2).unwrap_or_else(|_| unreachable!());
        let current =
            LkPyramid::new(road.render(&k, &cam_from_first), 2).unwrap_or_else(|_| unreachable!());
        let aligner = aligner_for(&reference, &current, &cam_from_first)
            .unwrap_or_else(|| panic!("no road pixels"));
        let truth = cam_from_first.translation.norm() / 1.65;
        // The truth is 2x the prediction: beyond a factor 1.4, inside 2.5.
        assert_eq!(aligner.best_rho(truth / 2.0, 1.4), Err(RoadMiss::Edge));
        let rho = aligner
            .best_rho(truth / 2.0, 2.5)
            .unwrap_or_else(|e| panic!("{e:?}"));
        assert!((rho / truth - 1.0).abs() < 0.01, "{rho} vs {truth}");
        // A blank image has no textured road pixels.
        let blank = LkPyramid::new(
            Image::new([320, 200].into(), vec![0.5f32; 320 * 200])
                .unwrap_or_else(|_| unreachable!()),
            2,
        )
        .unwrap_or_else(|_| unreachable!());
        assert!(aligner_for(&blank, &current, &cam_from_first).is_none());
        // The same image twice: no motion to measure.
        let still = aligner_for(&reference, &reference, &cam_from_first)
            .unwrap_or_else(|| panic!("no road pixels"));
        assert!(still.best_rho(1e-4, 1.4).is_err());
    }

    #[test]
    fn golden_section_finds_a_parabola_minimum() {
        let x = golden(-1.0, 3.0, 30, |x| (x - 1.234).powi(2));
        assert!((x - 1.234).abs() < 1e-4, "{x}");
    }
}
