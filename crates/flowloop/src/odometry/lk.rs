//! Pyramidal Lucas-Kanade: pyramids built once per frame, and an own tracking kernel.
//!
//! The tracker is Bouguet's pyramidal LK as OpenCV's `calcOpticalFlowPyrLK` and kornia's
//! `optical_flow_pyr_lk` implement it: a 21x21 window, the structure tensor of the reference
//! window, Gauss-Newton steps on the bilinearly sampled target until a step is shorter than
//! `epsilon`, coarse to fine. Its numbers are kornia's on a border-replicated pyramid (a test
//! pins them to 2e-3 px); what differs is the cost:
//!
//! - **Whole rows in vectors.** kornia's AVX2 kernel covers 16 of a window row's 21 pixels
//!   with two 8-lane vectors and the other 5 with scalar code, a third of the pixels and most
//!   of the time. Here a row is 24 lanes (three vectors), the 3 extra lanes carrying zero
//!   gradient so that they add nothing to the sums; the kernel is one generic body compiled
//!   for AVX2 + FMA (chosen at run time) and for the baseline target, with fixed-size rows
//!   so that the compiler vectorises it whole.
//! - **Borders without padding.** Outside a level the image is its replicated border. A
//!   window that reaches over the border is gathered with clamped indices into a small
//!   block (and its gradients taken there, by the same Scharr kernel as the pyramid's), and
//!   the same kernel runs on the block. Earlier versions padded every level instead (96
//!   pixels per side at level 0 of a 4-level pyramid: 1.7 times the area of a KITTI frame)
//!   because kornia's per-pixel border path took 55 % of a frame.
//! - **Own kernels** for the pyramid ([`pyrdown`]) and the Scharr gradients ([`scharr`]):
//!   kornia's are per-pixel loops with bounds checks; these are separable or written over
//!   row slices so that they vectorise, and run row-parallel.
//! - **Reuse.** A frame's pyramid and gradients are built once ([`LkPyramid::new`]) and serve as
//!   the "next" image of the forward call and the "previous" image of the backward call, then
//!   as the reference of later frames.
//!
//! A track is lost when its structure tensor is degenerate (smallest eigenvalue per pixel
//! under `min_eigen_threshold`) or when its window centre leaves a level by more than
//! `MARGIN 2^(L - l) - 10` pixels at level `l` of `L` (2 pixels at the coarsest level, about
//! `12 2^L` full-resolution pixels at every level).

use kornia_image::{Image, ImageError, ImageSize};
use rayon::prelude::*;

/// Half of the 21x21 window.
const HALF: usize = 10;
/// Window side.
const WIN: usize = 2 * HALF + 1;
/// Lanes of a window row: 21 pixels and 3 of zero weight, three 8-lane vectors.
const LANES: usize = 24;
/// Source columns that a row of bilinear samples reads.
const SPAN: usize = LANES + 1;
/// Source rows that a window of bilinear samples reads.
const ROWS: usize = WIN + 1;
/// Reach of a track outside the coarsest level: the half window plus 2 pixels (see the
/// module docs for the finer levels).
const MARGIN: usize = HALF + 2;

/// Parameters of [`track`] (OpenCV's and kornia's defaults: 30 iterations, steps of
/// 0.01 px, minimum eigenvalue 1e-4 per pixel on images in `[0, 1]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct LkParams {
    /// Pyramid levels above the base that the call uses (at most the pyramids' own).
    pub max_level: usize,
    /// Gauss-Newton iterations per level, at most.
    pub max_iter: usize,
    /// A level ends when a step is shorter than this, pixels.
    pub epsilon: f32,
    /// Smallest eigenvalue of the window's structure tensor, per pixel, below which the
    /// track is lost.
    pub min_eigen_threshold: f32,
}

impl LkParams {
    /// The defaults on `max_level` levels above the base.
    pub(crate) fn new(max_level: usize) -> Self {
        Self {
            max_level,
            max_iter: 30,
            epsilon: 0.01,
            min_eigen_threshold: 1e-4,
        }
    }
}

/// What [`track`] found for each point.
#[derive(Clone, Debug, Default)]
pub(crate) struct LkResult {
    /// Tracked positions, pixels of the target image (the point itself when lost).
    pub next_pts: Vec<[f32; 2]>,
    /// Whether each point was tracked.
    pub status: Vec<bool>,
    /// Mean absolute intensity difference over the final window (0 when lost).
    pub error: Vec<f32>,
}

/// A call of [`track`] that cannot run.
#[derive(Debug, thiserror::Error)]
pub(crate) enum LkError {
    /// The two pyramids differ in image size or levels.
    #[error(
        "LK pyramids differ: {from_w}x{from_h} with {from_levels} levels against {to_w}x{to_h} with {to_levels}"
    )]
    Mismatch {
        from_w: usize,
        from_h: usize,
        from_levels: usize,
        to_w: usize,
        to_h: usize,
        to_levels: usize,
    },
    /// One seed per point is needed.
    #[error("{points} points but {seeds} seeds")]
    Seeds { points: usize, seeds: usize },
}

/// A frame's Gaussian pyramid and its Scharr gradients.
pub(crate) struct LkPyramid {
    levels: Vec<Image<f32, 1>>,
    grad_x: Vec<Image<f32, 1>>,
    grad_y: Vec<Image<f32, 1>>,
}

impl std::fmt::Debug for LkPyramid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LkPyramid")
            .field("levels", &self.levels.len())
            .field("size", &self.image_size())
            .finish()
    }
}

/// `i` reflected into `0..n` without repeating the edge (OpenCV's `BORDER_REFLECT_101`).
fn reflect_101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let r = if i < 0 { -i } else { i };
    (if r >= n { 2 * n - 2 - r } else { r }).clamp(0, n - 1) as usize
}

/// One level up a Gaussian pyramid: kornia's [`pyrdown_f32`] (5x5 binomial kernel
/// `[1 4 6 4 1] / 16` on both axes, reflect-101 border, every second pixel kept, sides rounded
/// up), computed separably and row-parallel. kornia's version is a 25-tap loop with bounds
/// checks on one thread, 10 % of a KITTI frame.
///
/// [`pyrdown_f32`]: kornia_imgproc::pyramid::pyrdown_f32
fn pyrdown(src: &Image<f32, 1>) -> Result<Image<f32, 1>, ImageError> {
    const K: [f32; 5] = [0.0625, 0.25, 0.375, 0.25, 0.0625];
    let (w, h) = (src.width(), src.height());
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    let data = src.as_slice();
    let mut out = vec![0.0f32; dw * dh];
    out.par_chunks_mut(dw).enumerate().for_each_init(
        || vec![0.0f32; w],
        |tmp, (y, row)| {
            // Vertical pass over the full width (vectorises), then the horizontal one.
            let rows: [&[f32]; 5] = std::array::from_fn(|k| {
                let r = reflect_101(2 * y as isize + k as isize - 2, h);
                &data[r * w..][..w]
            });
            for (x, t) in tmp.iter_mut().enumerate() {
                *t = K[0] * rows[0][x]
                    + K[1] * rows[1][x]
                    + K[2] * rows[2][x]
                    + K[3] * rows[3][x]
                    + K[4] * rows[4][x];
            }
            for (x, o) in row.iter_mut().enumerate() {
                let c = 2 * x as isize;
                *o = if c >= 2 && (c as usize) + 2 < w {
                    let c = c as usize;
                    K[0] * tmp[c - 2]
                        + K[1] * tmp[c - 1]
                        + K[2] * tmp[c]
                        + K[3] * tmp[c + 1]
                        + K[4] * tmp[c + 2]
                } else {
                    (0..5)
                        .map(|k| K[k] * tmp[reflect_101(c + k as isize - 2, w)])
                        .sum()
                };
            }
        },
    );
    Image::new(
        ImageSize {
            width: dw,
            height: dh,
        },
        out,
    )
}

/// Scharr weights, normalised (kornia's `scharr_spatial_gradient_float`): 3/32 and 10/32.
const SCHARR_A: f32 = 0.09375;
const SCHARR_B: f32 = 0.3125;

/// One row of Scharr gradients, `out_x[i]` and `out_y[i]` at column `i + 1` of the rows
/// `up`, `mid`, `dn` (all `out.len() + 2` long).
#[inline(always)]
fn scharr_row(up: &[f32], mid: &[f32], dn: &[f32], ox: &mut [f32], oy: &mut [f32]) {
    let n = ox.len();
    let (ul, um, ur) = (&up[..n], &up[1..=n], &up[2..n + 2]);
    let (ml, mr) = (&mid[..n], &mid[2..n + 2]);
    let (dl, dm, dr) = (&dn[..n], &dn[1..=n], &dn[2..n + 2]);
    let oy = &mut oy[..n];
    for i in 0..n {
        ox[i] =
            SCHARR_A * (ur[i] - ul[i]) + SCHARR_B * (mr[i] - ml[i]) + SCHARR_A * (dr[i] - dl[i]);
        oy[i] =
            SCHARR_A * (dl[i] - ul[i]) + SCHARR_B * (dm[i] - um[i]) + SCHARR_A * (dr[i] - ur[i]);
    }
}

/// The normalised 3x3 Scharr gradients of `img` (kornia's
/// [`kornia_imgproc::filter::scharr_spatial_gradient_float`] kernel, replicated border), row
/// by row in parallel. kornia's version takes 15 % of a KITTI frame: it runs a generic 9-tap
/// loop with a border test per pixel.
fn scharr(img: &Image<f32, 1>) -> Result<(Image<f32, 1>, Image<f32, 1>), ImageError> {
    let (w, h) = (img.width(), img.height());
    let src = img.as_slice();
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    gx.par_chunks_mut(w)
        .zip(gy.par_chunks_mut(w))
        .enumerate()
        .for_each(|(r, (ox, oy))| {
            let up = &src[r.saturating_sub(1) * w..][..w];
            let mid = &src[r * w..][..w];
            let dn = &src[(r + 1).min(h - 1) * w..][..w];
            let at = |c: isize| c.clamp(0, w as isize - 1) as usize;
            let edge = |c: usize, ox: &mut [f32], oy: &mut [f32]| {
                let (l, m, rr) = (at(c as isize - 1), c, at(c as isize + 1));
                ox[c] = SCHARR_A * (up[rr] - up[l])
                    + SCHARR_B * (mid[rr] - mid[l])
                    + SCHARR_A * (dn[rr] - dn[l]);
                oy[c] = SCHARR_A * (dn[l] - up[l])
                    + SCHARR_B * (dn[m] - up[m])
                    + SCHARR_A * (dn[rr] - up[rr]);
            };
            edge(0, ox, oy);
            if w > 2 {
                scharr_row(up, mid, dn, &mut ox[1..w - 1], &mut oy[1..w - 1]);
            }
            if w > 1 {
                edge(w - 1, ox, oy);
            }
        });
    let size = img.size();
    Ok((Image::new(size, gx)?, Image::new(size, gy)?))
}

impl LkPyramid {
    /// Builds `max_level` levels above `img` and the Scharr gradients of every level.
    ///
    /// # Errors
    /// An empty image.
    pub(crate) fn new(img: Image<f32, 1>, max_level: usize) -> Result<Self, ImageError> {
        if img.width() == 0 || img.height() == 0 {
            return Err(ImageError::InvalidImageSize(
                img.width(),
                img.height(),
                1,
                1,
            ));
        }
        let mut levels = Vec::with_capacity(max_level + 1);
        levels.push(img);
        for l in 1..=max_level {
            let next = pyrdown(&levels[l - 1])?;
            levels.push(next);
        }
        let mut grad_x = Vec::with_capacity(levels.len());
        let mut grad_y = Vec::with_capacity(levels.len());
        for lvl in &levels {
            let (ix, iy) = scharr(lvl)?;
            grad_x.push(ix);
            grad_y.push(iy);
        }
        Ok(Self {
            levels,
            grad_x,
            grad_y,
        })
    }

    /// Pyramid levels above the base.
    pub(crate) fn max_level(&self) -> usize {
        self.levels.len() - 1
    }

    /// Level `l` (0: the base image; clamped to the top level).
    pub(crate) fn level(&self, l: usize) -> &Image<f32, 1> {
        &self.levels[l.min(self.levels.len() - 1)]
    }

    /// The Scharr gradients `(x, y)` of level `l` (clamped to the top level).
    pub(crate) fn grad_level(&self, l: usize) -> (&Image<f32, 1>, &Image<f32, 1>) {
        let l = l.min(self.levels.len() - 1);
        (&self.grad_x[l], &self.grad_y[l])
    }

    /// Width and height of the base image.
    pub(crate) fn image_size(&self) -> (usize, usize) {
        (self.levels[0].width(), self.levels[0].height())
    }
}

/// One pyramid level seen as a plane of pixels.
#[derive(Clone, Copy)]
struct Plane<'a> {
    data: &'a [f32],
    width: usize,
    height: usize,
}

impl<'a> Plane<'a> {
    fn of(img: &'a Image<f32, 1>) -> Self {
        Self {
            data: img.as_slice(),
            width: img.width(),
            height: img.height(),
        }
    }

    /// Whether the `cols x rows` block whose top-left pixel is `(x0, y0)` lies inside.
    #[inline(always)]
    fn contains(self, x0: isize, y0: isize, cols: usize, rows: usize) -> bool {
        x0 >= 0
            && y0 >= 0
            && x0 + cols as isize <= self.width as isize
            && y0 + rows as isize <= self.height as isize
    }

    /// The `cols x rows` block whose top-left pixel is `(x0, y0)`, as a slice and its row
    /// stride: the plane itself when the block lies inside it, else a copy into `buf` with
    /// the indices clamped (the replicated border).
    fn block<'b>(
        self,
        x0: isize,
        y0: isize,
        cols: usize,
        rows: usize,
        buf: &'b mut [f32],
    ) -> (&'b [f32], usize)
    where
        'a: 'b,
    {
        let (w, h) = (self.width as isize, self.height as isize);
        if self.contains(x0, y0, cols, rows) {
            let start = y0 as usize * self.width + x0 as usize;
            return (&self.data[start..], self.width);
        }
        // Per row: the edge pixel repeated left of the plane, the plane's part, the other
        // edge pixel repeated right of it.
        let left = ((-x0).max(0) as usize).min(cols);
        let inside = (w - x0.max(0)).clamp(0, (cols - left) as isize) as usize;
        let first = x0.clamp(0, w - 1) as usize;
        for r in 0..rows {
            let y = (y0 + r as isize).clamp(0, h - 1) as usize;
            let src = &self.data[y * self.width..][..self.width];
            let out = &mut buf[r * cols..][..cols];
            out[..left].fill(src[0]);
            out[left..left + inside].copy_from_slice(&src[first..first + inside]);
            out[left + inside..].fill(src[self.width - 1]);
        }
        (&buf[..cols * rows], cols)
    }
}

/// `a * b + c`, fused where the kernel is compiled with FMA.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// Bilinear weights of the sub-pixel part of a window centre, and its integer part.
#[derive(Clone, Copy)]
struct Bilinear {
    x0: isize,
    y0: isize,
    w: [f32; 4],
}

impl Bilinear {
    /// For the window centred at `(x, y)`: `x0, y0` is its top-left source pixel.
    #[inline(always)]
    fn at(x: f32, y: f32) -> Self {
        let (fx, fy) = (x.floor(), y.floor());
        let (ax, ay) = (x - fx, y - fy);
        Self {
            x0: fx as isize - HALF as isize,
            y0: fy as isize - HALF as isize,
            w: [
                (1.0 - ax) * (1.0 - ay),
                ax * (1.0 - ay),
                (1.0 - ax) * ay,
                ax * ay,
            ],
        }
    }

    /// Row `r` of the window's samples from a block read by [`Plane::block`] at
    /// `(x0, y0)` with row stride `stride`.
    #[inline(always)]
    fn row<const FMA: bool>(&self, src: &[f32], stride: usize, r: usize) -> [f32; LANES] {
        // Slices of exactly SPAN, so that the indexing below needs no checks.
        let top = &src[r * stride..][..SPAN];
        let bot = &src[(r + 1) * stride..][..SPAN];
        let [w00, w01, w10, w11] = self.w;
        // A plain loop, not `array::from_fn`: that is not inlined into the AVX2 build.
        let mut out = [0.0f32; LANES];
        for (k, o) in out.iter_mut().enumerate() {
            let v = top[k] * w00;
            let v = madd::<FMA>(top[k + 1], w01, v);
            let v = madd::<FMA>(bot[k], w10, v);
            *o = madd::<FMA>(bot[k + 1], w11, v);
        }
        out
    }
}

/// The reference window of a track at one level: intensities and gradients, rows of
/// [`LANES`] with zero gradient past column [`WIN`].
struct Template {
    i: [[f32; LANES]; WIN],
    gx: [[f32; LANES]; WIN],
    gy: [[f32; LANES]; WIN],
}

/// Blocks gathered over a level's border, reused from window to window.
struct Scratch {
    i: [f32; SPAN * ROWS],
    gx: [f32; SPAN * ROWS],
    gy: [f32; SPAN * ROWS],
    /// The image block one pixel wider on every side, for the gradients.
    ring: [f32; (SPAN + 2) * (ROWS + 2)],
}

impl Scratch {
    fn new() -> Box<Self> {
        Box::new(Self {
            i: [0.0; SPAN * ROWS],
            gx: [0.0; SPAN * ROWS],
            gy: [0.0; SPAN * ROWS],
            ring: [0.0; (SPAN + 2) * (ROWS + 2)],
        })
    }
}

/// Sum of the lanes.
#[inline(always)]
fn hsum(v: &[f32; LANES]) -> f32 {
    let mut s = [0.0f32; 8];
    for c in v.chunks_exact(8) {
        for (a, b) in s.iter_mut().zip(c) {
            *a += b;
        }
    }
    s.iter().sum()
}

/// Builds the template of the window centred at `(x, y)` of `img` (gradients `gx`, `gy`)
/// and returns its structure tensor `(sum gx^2, sum gx gy, sum gy^2)`.
#[inline(always)]
fn template<const FMA: bool>(
    img: Plane,
    gx: Plane,
    gy: Plane,
    x: f32,
    y: f32,
    t: &mut Template,
    scratch: &mut Scratch,
) -> (f32, f32, f32) {
    let b = Bilinear::at(x, y);
    let Scratch {
        i: buf_i,
        gx: buf_x,
        gy: buf_y,
        ring,
    } = scratch;
    let (si, stride_i) = img.block(b.x0, b.y0, SPAN, ROWS, buf_i);
    let (sx, stride_x, sy, stride_y);
    if img.contains(b.x0, b.y0, SPAN, ROWS) {
        // Inside the level: the precomputed gradients.
        (sx, stride_x) = gx.block(b.x0, b.y0, SPAN, ROWS, buf_x);
        (sy, stride_y) = gy.block(b.x0, b.y0, SPAN, ROWS, buf_y);
    } else {
        // Over the border: the gradients of the replicated image, from a block one pixel
        // wider on every side, as the pyramid's Scharr kernel would give on a padded level.
        const RING_COLS: usize = SPAN + 2;
        let (src, _) = img.block(b.x0 - 1, b.y0 - 1, RING_COLS, ROWS + 2, ring);
        for r in 0..ROWS {
            let [up, mid, dn] = [r, r + 1, r + 2].map(|k| &src[k * RING_COLS..][..RING_COLS]);
            scharr_row(
                up,
                mid,
                dn,
                &mut buf_x[r * SPAN..][..SPAN],
                &mut buf_y[r * SPAN..][..SPAN],
            );
        }
        (sx, stride_x, sy, stride_y) = (&buf_x[..], SPAN, &buf_y[..], SPAN);
    }
    let mut a = [0.0f32; LANES];
    let mut bb = [0.0f32; LANES];
    let mut c = [0.0f32; LANES];
    for r in 0..WIN {
        t.i[r] = b.row::<FMA>(si, stride_i, r);
        let mut rx = b.row::<FMA>(sx, stride_x, r);
        let mut ry = b.row::<FMA>(sy, stride_y, r);
        rx[WIN..].fill(0.0);
        ry[WIN..].fill(0.0);
        for k in 0..LANES {
            a[k] = madd::<FMA>(rx[k], rx[k], a[k]);
            bb[k] = madd::<FMA>(rx[k], ry[k], bb[k]);
            c[k] = madd::<FMA>(ry[k], ry[k], c[k]);
        }
        t.gx[r] = rx;
        t.gy[r] = ry;
    }
    (hsum(&a), hsum(&bb), hsum(&c))
}

/// The Gauss-Newton right-hand side `(-sum gx it, -sum gy it)` of the window centred at
/// `(x, y)` of `img`, `it` the difference to the template.
#[inline(always)]
fn residual<const FMA: bool>(
    img: Plane,
    x: f32,
    y: f32,
    t: &Template,
    buf: &mut [f32; SPAN * ROWS],
) -> (f32, f32) {
    let b = Bilinear::at(x, y);
    let (src, stride) = img.block(b.x0, b.y0, SPAN, ROWS, buf);
    let mut d = [0.0f32; LANES];
    let mut e = [0.0f32; LANES];
    for r in 0..WIN {
        let j = b.row::<FMA>(src, stride, r);
        for k in 0..LANES {
            let it = j[k] - t.i[r][k];
            d[k] = madd::<FMA>(-t.gx[r][k], it, d[k]);
            e[k] = madd::<FMA>(-t.gy[r][k], it, e[k]);
        }
    }
    (hsum(&d), hsum(&e))
}

/// Mean absolute difference between the template and the window centred at `(x, y)`.
#[inline(always)]
fn window_error<const FMA: bool>(
    img: Plane,
    x: f32,
    y: f32,
    t: &Template,
    buf: &mut [f32; SPAN * ROWS],
) -> f32 {
    let b = Bilinear::at(x, y);
    let (src, stride) = img.block(b.x0, b.y0, SPAN, ROWS, buf);
    let mut s = [0.0f32; LANES];
    for r in 0..WIN {
        let j = b.row::<FMA>(src, stride, r);
        for k in 0..WIN {
            s[k] += (j[k] - t.i[r][k]).abs();
        }
    }
    hsum(&s) / (WIN * WIN) as f32
}

/// Tracks one point; `None` when it is lost.
#[inline(always)]
fn track_point<const FMA: bool>(
    from: &LkPyramid,
    to: &LkPyramid,
    pt: [f32; 2],
    seed: [f32; 2],
    params: &LkParams,
    scratch: &mut Scratch,
) -> Option<([f32; 2], f32)> {
    let top = from.levels.len() - 1;
    let max_level = params.max_level.min(top);
    let first = 0.5f32.powi(max_level as i32);
    let (mut dx, mut dy) = ((seed[0] - pt[0]) * first, (seed[1] - pt[1]) * first);
    let mut t = Template {
        i: [[0.0; LANES]; WIN],
        gx: [[0.0; LANES]; WIN],
        gy: [[0.0; LANES]; WIN],
    };
    let mut error = 0.0;
    for l in (0..=max_level).rev() {
        if l < max_level {
            dx *= 2.0;
            dy *= 2.0;
        }
        let scale = 0.5f32.powi(l as i32);
        let (x, y) = (pt[0] * scale, pt[1] * scale);
        let img = Plane::of(&from.levels[l]);
        let next = Plane::of(&to.levels[l]);
        let reach = (MARGIN << (top - l)) as f32 - HALF as f32;
        let within = |x: f32, y: f32| {
            x >= -reach
                && y >= -reach
                && x < img.width as f32 + reach
                && y < img.height as f32 + reach
        };
        if !within(x, y) {
            return None;
        }
        let gx = Plane::of(&from.grad_x[l]);
        let gy = Plane::of(&from.grad_y[l]);
        let (a, b, c) = template::<FMA>(img, gx, gy, x, y, &mut t, scratch);
        let det = a * c - b * b;
        if det.abs() < 1e-7 {
            return None;
        }
        let lambda_min = 0.5 * (a + c - ((a - c) * (a - c) + 4.0 * b * b).sqrt());
        if lambda_min < params.min_eigen_threshold * (WIN * WIN) as f32 {
            return None;
        }
        let inv_det = 1.0 / det;
        let eps = params.epsilon;
        for _ in 0..params.max_iter {
            let (xn, yn) = (x + dx, y + dy);
            if !within(xn, yn) {
                return None;
            }
            let (d, e) = residual::<FMA>(next, xn, yn, &t, &mut scratch.i);
            let step_x = inv_det * (c * d - b * e);
            let step_y = inv_det * (a * e - b * d);
            dx += step_x;
            dy += step_y;
            if step_x * step_x + step_y * step_y < eps * eps {
                break;
            }
        }
        if l == 0 {
            error = window_error::<FMA>(next, x + dx, y + dy, &t, &mut scratch.i);
        }
    }
    Some(([pt[0] + dx, pt[1] + dy], error))
}

/// [`track_point`] compiled with AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn track_point_avx2(
    from: &LkPyramid,
    to: &LkPyramid,
    pt: [f32; 2],
    seed: [f32; 2],
    params: &LkParams,
    scratch: &mut Scratch,
) -> Option<([f32; 2], f32)> {
    track_point::<true>(from, to, pt, seed, params, scratch)
}

/// Whether the AVX2 + FMA kernel runs on this CPU.
fn simd() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Tracks `pts` (pixels of `from`) into `to`, starting at `seeds` (pixels of `to`), on the
/// levels `0..=params.max_level` (at most the pyramids' own), in parallel over the points.
///
/// # Errors
/// Pyramids of different sizes or levels, or not one seed per point.
pub(crate) fn track(
    from: &LkPyramid,
    to: &LkPyramid,
    pts: &[[f32; 2]],
    seeds: &[[f32; 2]],
    params: &LkParams,
) -> Result<LkResult, LkError> {
    let same_sizes = from
        .levels
        .iter()
        .zip(&to.levels)
        .all(|(a, b)| a.size() == b.size());
    if from.levels.len() != to.levels.len() || !same_sizes {
        let ((from_w, from_h), (to_w, to_h)) = (from.image_size(), to.image_size());
        return Err(LkError::Mismatch {
            from_w,
            from_h,
            from_levels: from.levels.len(),
            to_w,
            to_h,
            to_levels: to.levels.len(),
        });
    }
    if pts.len() != seeds.len() {
        return Err(LkError::Seeds {
            points: pts.len(),
            seeds: seeds.len(),
        });
    }
    let simd = simd();
    // Points in image order (bands of rows, then columns), so that the windows one thread
    // tracks one after the other share cache lines of the levels.
    let mut order: Vec<u32> = (0..pts.len() as u32).collect();
    order.sort_unstable_by_key(|&i| {
        let p = pts[i as usize];
        ((p[1].max(0.0) as u32 / 16) << 16) | (p[0].max(0.0) as u32).min(0xffff)
    });
    let sorted: Vec<Option<([f32; 2], f32)>> = order
        .par_iter()
        .with_min_len(16)
        .map_init(Scratch::new, |scratch, &i| {
            let (pt, seed) = (pts[i as usize], seeds[i as usize]);
            #[cfg(target_arch = "x86_64")]
            if simd {
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                #[allow(unsafe_code)]
                return unsafe { track_point_avx2(from, to, pt, seed, params, scratch) };
            }
            let _ = simd;
            track_point::<false>(from, to, pt, seed, params, scratch)
        })
        .collect();
    let mut found = vec![None; pts.len()];
    for (&i, f) in order.iter().zip(sorted) {
        found[i as usize] = f;
    }
    let mut out = LkResult {
        next_pts: Vec::with_capacity(pts.len()),
        status: Vec::with_capacity(pts.len()),
        error: Vec::with_capacity(pts.len()),
    };
    for (f, &pt) in found.into_iter().zip(pts) {
        let (p, e, ok) = f.map_or((pt, 0.0, false), |(p, e)| (p, e, true));
        out.next_pts.push(p);
        out.error.push(e);
        out.status.push(ok);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture `w x h` (periods of 70 px and more, so the coarse levels do not alias)
    /// shifted by `(dx, dy)`.
    fn texture(w: usize, h: usize, dx: f32, dy: f32) -> Image<f32, 1> {
        let v: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - dx, (i / w) as f32 - dy);
                0.5 + 0.2 * (0.05 * x + 0.03 * y).sin() * (0.04 * y - 0.02 * x).cos()
                    + 0.1 * (0.09 * x).sin() * (0.07 * y + 1.0).sin()
                    + 0.15 * (0.3 * x).sin() * (0.25 * y).sin()
            })
            .collect();
        Image::new(
            ImageSize {
                width: w,
                height: h,
            },
            v,
        )
        .unwrap()
    }

    /// `img` with `pad` pixels of replicated border on every side (the padded pyramids of
    /// the kornia reference).
    fn pad_replicate(img: &Image<f32, 1>, pad: usize) -> Image<f32, 1> {
        let (w, h) = (img.width(), img.height());
        let src = img.as_slice();
        let mut out = Vec::with_capacity((w + 2 * pad) * (h + 2 * pad));
        for y in 0..h + 2 * pad {
            let row = &src[y.saturating_sub(pad).min(h - 1) * w..][..w];
            out.extend(std::iter::repeat_n(row[0], pad));
            out.extend_from_slice(row);
            out.extend(std::iter::repeat_n(row[w - 1], pad));
        }
        let size = ImageSize {
            width: w + 2 * pad,
            height: h + 2 * pad,
        };
        Image::new(size, out).unwrap()
    }

    /// kornia's LK (`BorderMode::Reject`) on pyramids whose every level is padded by
    /// replicating its border, `MARGIN 2^(L - l)` pixels at level `l`: the definition that
    /// [`track`] implements without the padding.
    fn kornia_reference(
        a: &Image<f32, 1>,
        b: &Image<f32, 1>,
        levels: usize,
        pts: &[[f32; 2]],
        seeds: &[[f32; 2]],
        max_level: usize,
    ) -> (Vec<[f32; 2]>, Vec<bool>, Vec<f32>) {
        use kornia_imgproc::optical_flow_pyr_lk::{
            BorderMode, PyrLKParams, PyrLKPrecomputed, calc_optical_flow_pyr_lk_with_precomputed,
        };
        let pad = MARGIN << levels;
        let padded = |img: &Image<f32, 1>| -> Vec<Image<f32, 1>> {
            let mut out = vec![pad_replicate(img, pad)];
            let mut below = img.clone();
            for l in 1..=max_level {
                below = pyrdown(&below).unwrap();
                out.push(pad_replicate(&below, pad >> l));
            }
            out
        };
        let (pa, pb) = (padded(a), padded(b));
        let (grad_x_pyr, grad_y_pyr) = pa.iter().map(|l| scharr(l).unwrap()).unzip();
        let pre = PyrLKPrecomputed {
            prev_pyr: pa,
            next_pyr: pb,
            grad_x_pyr,
            grad_y_pyr,
        };
        let off = pad as f32;
        let shift = |p: &[[f32; 2]]| -> Vec<[f32; 2]> {
            p.iter().map(|q| [q[0] + off, q[1] + off]).collect()
        };
        let params = PyrLKParams {
            max_level,
            use_initial_flow: true,
            border_mode: BorderMode::Reject,
            ..PyrLKParams::default()
        };
        let r = calc_optical_flow_pyr_lk_with_precomputed(
            &pre,
            &shift(pts),
            Some(&shift(seeds)),
            &params,
        )
        .unwrap();
        let next = r
            .next_pts
            .iter()
            .map(|q| [q[0] - off, q[1] - off])
            .collect();
        (next, r.status.iter().map(|&s| s == 1).collect(), r.error)
    }

    /// The tracker is kornia's LK on border-padded pyramids, inside and over the border,
    /// on every level count, with the SIMD and the portable kernel alike.
    #[test]
    fn matches_kornia_on_padded_pyramids() {
        let (w, h) = (200, 90);
        let a = texture(w, h, 0.0, 0.0);
        let b = texture(w, h, 4.3, -2.6);
        let mut pts = Vec::new();
        let mut seeds = Vec::new();
        for i in 0..120 {
            // Points over the whole image and up to 6 px beyond it, seeds near the truth.
            let x = -6.0 + (i * 37 % 211) as f32 + 0.13 * (i % 7) as f32;
            let y = -6.0 + (i * 53 % 101) as f32 + 0.29 * (i % 5) as f32;
            pts.push([x, y]);
            seeds.push([x + 4.3 + 0.5 * ((i % 3) as f32 - 1.0), y - 2.6]);
        }
        for (levels, max_level) in [(3, 3), (3, 0), (2, 1), (0, 0)] {
            let pa = LkPyramid::new(a.clone(), levels).unwrap();
            let pb = LkPyramid::new(b.clone(), levels).unwrap();
            let params = LkParams::new(max_level);
            let ours = track(&pa, &pb, &pts, &seeds, &params).unwrap();
            let (next, status, error) = kornia_reference(&a, &b, levels, &pts, &seeds, max_level);
            let portable: Vec<_> = pts
                .iter()
                .zip(&seeds)
                .map(|(&p, &s)| track_point::<false>(&pa, &pb, p, s, &params, &mut Scratch::new()))
                .collect();
            let mut tracked = 0;
            for i in 0..pts.len() {
                let case = format!("levels {levels}/{max_level}, point {i} {:?}", pts[i]);
                assert_eq!(ours.status[i], status[i], "{case}");
                assert_eq!(portable[i].is_some(), status[i], "{case}: portable kernel");
                if !status[i] {
                    continue;
                }
                tracked += 1;
                let (q, r) = (ours.next_pts[i], next[i]);
                let e = (q[0] - r[0]).hypot(q[1] - r[1]);
                // The sums run in a different order (kornia: 16 lanes and a scalar tail per
                // row); a point past the border that converges slowly moves by 1.2e-3 px.
                assert!(e < 2e-3, "{case}: {q:?} vs kornia {r:?}");
                let (qp, ep) = portable[i].unwrap();
                assert!(
                    (qp[0] - r[0]).hypot(qp[1] - r[1]) < 2e-3,
                    "{case}: portable"
                );
                assert!((ours.error[i] - error[i]).abs() < 1e-4, "{case}: error");
                assert!((ep - error[i]).abs() < 1e-4, "{case}: portable error");
            }
            assert!(
                tracked > 60,
                "levels {levels}/{max_level}: {tracked} tracked"
            );
        }
    }

    /// The pyramid levels are kornia's `pyrdown_f32`, borders and odd sides included.
    #[test]
    fn pyrdown_matches_kornia() {
        use kornia_imgproc::pyramid::pyrdown_f32;
        for (w, h) in [(37, 23), (40, 30), (5, 4), (3, 3), (2, 1), (1, 1)] {
            let img = texture(w, h, 0.3, -1.1);
            let ours = pyrdown(&img).unwrap();
            let size = ImageSize {
                width: w.div_ceil(2),
                height: h.div_ceil(2),
            };
            let mut theirs = Image::from_size_val(size, 0.0f32).unwrap();
            pyrdown_f32(&img, &mut theirs).unwrap();
            assert_eq!(ours.size(), theirs.size());
            for (a, b) in ours.as_slice().iter().zip(theirs.as_slice()) {
                assert!((a - b).abs() < 1e-6, "{w}x{h}: {a} vs {b}");
            }
        }
    }

    /// The Scharr gradients are kornia's, borders included, on sizes down to 1x1.
    #[test]
    fn scharr_matches_kornia() {
        use kornia_imgproc::filter::scharr_spatial_gradient_float;
        for (w, h) in [(37, 23), (3, 2), (1, 1), (2, 5)] {
            let img = texture(w, h, 0.3, -1.1);
            let (ix, iy) = scharr(&img).unwrap();
            let mut kx = Image::from_size_val(img.size(), 0.0f32).unwrap();
            let mut ky = Image::from_size_val(img.size(), 0.0f32).unwrap();
            scharr_spatial_gradient_float(&img, &mut kx, &mut ky).unwrap();
            for (a, b) in ix.as_slice().iter().zip(kx.as_slice()) {
                assert!((a - b).abs() < 1e-6, "{w}x{h}: Ix {a} vs {b}");
            }
            for (a, b) in iy.as_slice().iter().zip(ky.as_slice()) {
                assert!((a - b).abs() < 1e-6, "{w}x{h}: Iy {a} vs {b}");
            }
        }
    }

    /// A KITTI image in `[0, 1]`.
    fn kitti(seq: &str, frame: usize) -> Image<f32, 1> {
        let root = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
            || std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
            std::path::PathBuf::from,
        );
        let path = root.join(format!("kitti/{seq}/image_0/{frame:06}.png"));
        let Ok(img) = image::open(&path) else {
            panic!("fixture {} missing", path.display());
        };
        let g = img.to_luma8();
        let size = ImageSize {
            width: g.width() as usize,
            height: g.height() as usize,
        };
        Image::new(
            size,
            g.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
        )
        .unwrap()
    }

    /// On real frames (KITTI 00 0 -> 3 and 07 0 -> 4, a grid of points up to the border), the
    /// tracker agrees with kornia on padded pyramids point for point.
    #[test]
    fn matches_kornia_on_kitti_pairs() {
        for (seq, a, b) in [("00-first100", 0, 3), ("07-video-0-499", 0, 4)] {
            let (ia, ib) = (kitti(seq, a), kitti(seq, b));
            let (w, h) = (ia.width(), ia.height());
            let pts: Vec<[f32; 2]> = (0..h / 7)
                .flat_map(|r| {
                    (0..w / 7).map(move |c| [(7 * c) as f32 + 0.5, (7 * r) as f32 + 0.25])
                })
                .collect();
            let pa = LkPyramid::new(ia.clone(), 3).unwrap();
            let pb = LkPyramid::new(ib.clone(), 3).unwrap();
            let ours = track(&pa, &pb, &pts, &pts, &LkParams::new(3)).unwrap();
            let (next, status, _) = kornia_reference(&ia, &ib, 3, &pts, &pts, 3);
            let mut diff_status = 0;
            let mut worst = 0.0f32;
            let mut far = 0;
            let mut n = 0;
            for i in 0..pts.len() {
                if ours.status[i] != status[i] {
                    diff_status += 1;
                    continue;
                }
                if status[i] {
                    n += 1;
                    let (q, r) = (ours.next_pts[i], next[i]);
                    let e = (q[0] - r[0]).hypot(q[1] - r[1]);
                    worst = worst.max(e);
                    if e > 1e-2 {
                        far += 1;
                    }
                }
            }
            // Measured: 9381 and 2457 points, 4074 and 1079 tracked by both, no status
            // differs; 5 and 2 points differ by more than 0.01 px (at most 0.11 px, windows
            // that converge slowly, where the order of the sums shows).
            assert!(n > pts.len() / 3, "{seq}: {n} of {} tracked", pts.len());
            assert!(
                diff_status * 1000 <= pts.len(),
                "{seq}: {diff_status} statuses differ"
            );
            assert!(far * 200 <= n, "{seq}: {far} of {n} points beyond 0.01 px");
            assert!(worst < 0.5, "{seq}: worst difference {worst} px");
        }
    }

    /// A call on the finest levels only (the backward call of the forward-backward check)
    /// recovers a small shift from a seed next to it, and the same pyramids then serve a
    /// call on all levels.
    #[test]
    fn a_call_on_fewer_levels_keeps_the_pyramid() {
        let (w, h) = (320, 240);
        let (dx, dy) = (0.6f32, -0.4f32);
        let pa = LkPyramid::new(texture(w, h, 0.0, 0.0), 3).unwrap();
        let pb = LkPyramid::new(texture(w, h, dx, dy), 3).unwrap();
        let pts = [[160.0f32, 120.0], [80.5, 60.2]];
        let fine = LkParams::new(0);
        let r = track(&pa, &pb, &pts, &pts, &fine).unwrap();
        for (p, q) in pts.iter().zip(&r.next_pts) {
            let e = (q[0] - p[0] - dx).hypot(q[1] - p[1] - dy);
            assert!(e < 0.05, "{p:?} -> {q:?}: error {e}");
        }
        assert_eq!((pa.max_level(), pb.max_level()), (3, 3));
        assert_eq!((pa.grad_x.len(), pa.grad_y.len()), (4, 4));
        // A full call recovers a shift beyond level 0's reach.
        let pc = LkPyramid::new(texture(w, h, 12.0, 7.0), 3).unwrap();
        let full = LkParams::new(3);
        let r = track(&pa, &pc, &pts, &pts, &full).unwrap();
        let e = (r.next_pts[0][0] - 172.0).hypot(r.next_pts[0][1] - 127.0);
        assert!(e < 0.05, "full call: {:?}, error {e}", r.next_pts[0]);
    }

    /// A point tracked out of the image is lost, and a point whose seed is far outside is
    /// lost without sampling (the window leaves the padded level).
    #[test]
    fn a_track_that_leaves_the_image_is_lost() {
        let (w, h) = (320, 240);
        let a = texture(w, h, 0.0, 0.0);
        let b = texture(w, h, 0.0, 0.0);
        let pa = LkPyramid::new(a, 3).unwrap();
        let pb = LkPyramid::new(b, 3).unwrap();
        let pts = [[100.0f32, 100.0], [100.0, 100.0]];
        let seeds = [[100.0f32, 100.0], [-400.0, 100.0]];
        let params = LkParams::new(3);
        let r = track(&pa, &pb, &pts, &seeds, &params).unwrap();
        assert_eq!(r.status, vec![true, false]);
        assert!((r.next_pts[0][0] - 100.0).abs() < 0.05);
    }

    /// A known shift is recovered to 0.05 px inside and to 0.3 px at the border (where the
    /// replicated padding is not the shifted texture).
    #[test]
    fn tracks_a_known_shift_inside_and_at_the_border() {
        let (w, h) = (320, 240);
        let (dx, dy) = (3.4f32, -2.2f32);
        let a = texture(w, h, 0.0, 0.0);
        let b = texture(w, h, dx, dy);
        let pa = LkPyramid::new(a, 3).unwrap();
        let pb = LkPyramid::new(b, 3).unwrap();
        assert_eq!(pa.image_size(), (w, h));
        assert_eq!(pa.max_level(), 3);
        let pts: Vec<[f32; 2]> = [
            [160.0, 120.0],
            [80.5, 60.2],
            [240.0, 180.0],
            [5.0, 120.0],
            [310.0, 4.0],
        ]
        .to_vec();
        let params = LkParams::new(3);
        let ours = track(&pa, &pb, &pts, &pts, &params).unwrap();
        let err = |q: [f32; 2], p: &[f32; 2]| {
            ((q[0] - p[0] - dx).powi(2) + (q[1] - p[1] - dy).powi(2)).sqrt()
        };
        for (i, p) in pts.iter().enumerate() {
            assert!(ours.status[i], "point {i}");
            let e = err(ours.next_pts[i], p);
            assert!(
                e < if i < 3 { 0.05 } else { 0.3 },
                "point {i} {p:?}: {:?}, error {e}",
                ours.next_pts[i]
            );
        }
        // The pyramids are back in place: a second, backward call works.
        let back = track(&pb, &pa, &ours.next_pts, &pts, &params).unwrap();
        for (i, (p, q)) in pts.iter().zip(&back.next_pts).enumerate() {
            // Back from the border into the replicated padding: measured 0.54 px.
            let bound = if i < 3 { 0.05 } else { 0.75 };
            let e = (p[0] - q[0]).hypot(p[1] - q[1]);
            assert!(e < bound, "back-tracked point {i}: {p:?} vs {q:?}");
        }
    }
}
