//! Pyramidal Lucas-Kanade on pyramids built once per frame, on border-padded images.
//!
//! kornia's sparse LK ([`kornia_imgproc::optical_flow_pyr_lk`]) has a fast interior kernel and a
//! per-pixel slow path for any 21x21 window that is not fully inside a pyramid level. On a
//! 370-row KITTI image the levels 2-3 are 93 and 47 rows high, so most windows straddle a border
//! and the slow path took 55 % of a frame (`perf`, 1226x370). Two changes remove that cost:
//!
//! - **Padding.** Each pyramid level is padded by replicating its border, by `(10 + 2)` pixels
//!   at the coarsest level and twice that per level below (`(10 + 2) 2^(L - l)` at level `l`
//!   of `L`: one padding in level-0 pixels, as kornia's coordinates scale by 2 per level), so
//!   that every window around a point of the original image (and up to 2 pixels beyond it) is
//!   interior at every level. The levels are smoothed and decimated before they are padded:
//!   the level-0 padding of a 3-level pyramid is 96 pixels per side, and would double the
//!   area of a KITTI image. Tracking uses [`BorderMode::Reject`]: a window that leaves the
//!   padded level is a track leaving the image, and it stops there (with `Clamp` such a track
//!   ran its remaining iterations on kornia's per-pixel slow path, 20 % of a KITTI frame).
//! - **Own kernels** for the pyramid ([`pyrdown`]) and the Scharr gradients ([`scharr`]):
//!   kornia's are per-pixel loops with bounds checks; these are separable or written over
//!   row slices so that they vectorise, and run row-parallel.
//! - **Reuse.** A frame's pyramid and gradients are built once ([`LkPyramid::new`]) and serve as
//!   the "next" image of the forward call and the "previous" image of the backward call, then
//!   as the reference of later frames; kornia's `build_lk_precomputed` builds two pyramids and
//!   one gradient pyramid per call, i.e. four pyramids and two gradient pyramids per frame.

use kornia_image::{Image, ImageError, ImageSize};
use kornia_imgproc::optical_flow_pyr_lk::{
    BorderMode, PyrLKError, PyrLKParams, PyrLKPrecomputed, PyrLKResult,
    calc_optical_flow_pyr_lk_with_precomputed,
};

/// Half of kornia's fixed 21x21 LK window, plus the 1-pixel margin of its fast path and one
/// pixel of slack for points just outside the image.
const MARGIN: usize = 12;

/// A frame's padded Gaussian pyramid and its Scharr gradients.
pub(crate) struct LkPyramid {
    /// Padding at level 0, pixels (added to coordinates before tracking).
    pad: usize,
    levels: Vec<Image<f32, 1>>,
    grad_x: Vec<Image<f32, 1>>,
    grad_y: Vec<Image<f32, 1>>,
}

impl std::fmt::Debug for LkPyramid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LkPyramid")
            .field("pad", &self.pad)
            .field("levels", &self.levels.len())
            .field("size", &self.image_size())
            .finish()
    }
}

/// `img` with `pad` pixels of replicated border on every side.
fn pad_replicate(img: &Image<f32, 1>, pad: usize) -> Result<Image<f32, 1>, ImageError> {
    let (w, h) = (img.width(), img.height());
    let (pw, ph) = (w + 2 * pad, h + 2 * pad);
    let src = img.as_slice();
    let mut out = Vec::with_capacity(pw * ph);
    for y in 0..ph {
        let row = &src[y.saturating_sub(pad).min(h - 1) * w..][..w];
        out.extend(std::iter::repeat_n(row[0], pad));
        out.extend_from_slice(row);
        out.extend(std::iter::repeat_n(row[w - 1], pad));
    }
    Image::new(
        ImageSize {
            width: pw,
            height: ph,
        },
        out,
    )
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
fn pyrdown(src: &Image<f32, 1>) -> Result<Image<f32, 1>, ImageError> {
    use rayon::prelude::*;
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

/// The normalised 3x3 Scharr gradients of `img` (kornia's
/// [`kornia_imgproc::filter::scharr_spatial_gradient_float`] kernel, weights 3/32 and 10/32,
/// replicated border), row by row in parallel. kornia's version takes 15 % of a KITTI frame:
/// it runs a generic 9-tap loop with a border test per pixel.
fn scharr(img: &Image<f32, 1>) -> Result<(Image<f32, 1>, Image<f32, 1>), ImageError> {
    use rayon::prelude::*;
    let (w, h) = (img.width(), img.height());
    let src = img.as_slice();
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    const A: f32 = 0.09375;
    const B: f32 = 0.3125;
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
                ox[c] = A * (up[rr] - up[l]) + B * (mid[rr] - mid[l]) + A * (dn[rr] - dn[l]);
                oy[c] = A * (dn[l] - up[l]) + B * (dn[m] - up[m]) + A * (dn[rr] - up[rr]);
            };
            edge(0, ox, oy);
            if w > 2 {
                // The interior, written over shifted slices so that it vectorises.
                let n = w - 2;
                let (ul, um, ur) = (&up[..n], &up[1..=n], &up[2..]);
                let (ml, mr) = (&mid[..n], &mid[2..]);
                let (dl, dm, dr) = (&dn[..n], &dn[1..=n], &dn[2..]);
                for i in 0..n {
                    ox[i + 1] = A * (ur[i] - ul[i]) + B * (mr[i] - ml[i]) + A * (dr[i] - dl[i]);
                    oy[i + 1] = A * (dl[i] - ul[i]) + B * (dm[i] - um[i]) + A * (dr[i] - ur[i]);
                }
            }
            if w > 1 {
                edge(w - 1, ox, oy);
            }
        });
    let size = img.size();
    Ok((Image::new(size, gx)?, Image::new(size, gy)?))
}

impl LkPyramid {
    /// Builds `max_level` levels above `img`, pads every level by [`MARGIN`] pixels at the
    /// coarsest level (`MARGIN << (max_level - l)` at level `l`, one padding in level-0 pixels)
    /// and takes the Scharr gradients of the padded levels.
    ///
    /// # Errors
    /// An empty image.
    pub(crate) fn new(img: &Image<f32, 1>, max_level: usize) -> Result<Self, ImageError> {
        if img.width() == 0 || img.height() == 0 {
            return Err(ImageError::InvalidImageSize(
                img.width(),
                img.height(),
                1,
                1,
            ));
        }
        // Each level is smoothed from the unpadded level below it, then padded: smoothing
        // the padding would cost more than the image (96 pixels per side at level 0 for 3
        // levels).
        let pad = MARGIN << max_level;
        let mut levels = Vec::with_capacity(max_level + 1);
        levels.push(pad_replicate(img, pad)?);
        let mut below: Option<Image<f32, 1>> = None;
        for l in 1..=max_level {
            let next = pyrdown(below.as_ref().unwrap_or(img))?;
            levels.push(pad_replicate(&next, pad >> l)?);
            below = Some(next);
        }
        let mut grad_x = Vec::with_capacity(levels.len());
        let mut grad_y = Vec::with_capacity(levels.len());
        for lvl in &levels {
            let (ix, iy) = scharr(lvl)?;
            grad_x.push(ix);
            grad_y.push(iy);
        }
        Ok(Self {
            pad,
            levels,
            grad_x,
            grad_y,
        })
    }

    /// Pyramid levels above the base.
    #[cfg(test)]
    pub(crate) fn max_level(&self) -> usize {
        self.levels.len() - 1
    }

    /// Width and height of the unpadded image.
    pub(crate) fn image_size(&self) -> (usize, usize) {
        (
            self.levels[0].width() - 2 * self.pad,
            self.levels[0].height() - 2 * self.pad,
        )
    }
}

/// Tracks `pts` (pixels of `from`'s unpadded image) into `to`, starting at `seeds` (pixels of
/// `to`), with kornia's LK and `params` on the pyramids' levels `0..=params.max_level` (at most
/// all of them; the border mode is set here). Returns kornia's result in unpadded pixels.
///
/// The pyramids' levels are moved into kornia's precomputed structure for the call and moved
/// back, so nothing is copied.
///
/// # Errors
/// Mismatched pyramids (different sizes or levels) or kornia's errors.
pub(crate) fn track(
    from: &mut LkPyramid,
    to: &mut LkPyramid,
    pts: &[[f32; 2]],
    seeds: &[[f32; 2]],
    params: &PyrLKParams,
) -> Result<PyrLKResult, PyrLKError> {
    if from.pad != to.pad || from.levels.len() != to.levels.len() {
        return Err(PyrLKError::InvalidPrecomputedLevels {
            expected_levels: from.levels.len(),
            prev_levels: from.levels.len(),
            next_levels: to.levels.len(),
            grad_x_levels: from.grad_x.len(),
            grad_y_levels: from.grad_y.len(),
        });
    }
    let off = from.pad as f32;
    let shift =
        |p: &[[f32; 2]]| -> Vec<[f32; 2]> { p.iter().map(|q| [q[0] + off, q[1] + off]).collect() };
    let (p, s) = (shift(pts), shift(seeds));
    // Levels `0..n` go to kornia, the coarser ones wait in `rest`.
    let n = (params.max_level + 1).min(from.levels.len());
    let mut pre = PyrLKPrecomputed {
        prev_pyr: std::mem::take(&mut from.levels),
        next_pyr: std::mem::take(&mut to.levels),
        grad_x_pyr: std::mem::take(&mut from.grad_x),
        grad_y_pyr: std::mem::take(&mut from.grad_y),
    };
    let rest = [
        pre.prev_pyr.split_off(n),
        pre.next_pyr.split_off(n),
        pre.grad_x_pyr.split_off(n),
        pre.grad_y_pyr.split_off(n),
    ];
    let params = PyrLKParams {
        max_level: n.saturating_sub(1),
        use_initial_flow: true,
        border_mode: BorderMode::Reject,
        ..params.clone()
    };
    let result = calc_optical_flow_pyr_lk_with_precomputed(&pre, &p, Some(&s), &params);
    let [prev_rest, next_rest, gx_rest, gy_rest] = rest;
    from.levels = pre.prev_pyr;
    from.levels.extend(prev_rest);
    to.levels = pre.next_pyr;
    to.levels.extend(next_rest);
    from.grad_x = pre.grad_x_pyr;
    from.grad_x.extend(gx_rest);
    from.grad_y = pre.grad_y_pyr;
    from.grad_y.extend(gy_rest);
    let mut r = result?;
    for q in &mut r.next_pts {
        q[0] -= off;
        q[1] -= off;
    }
    Ok(r)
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

    #[test]
    fn padding_replicates_the_border() {
        let img = texture(7, 5, 0.0, 0.0);
        let p = pad_replicate(&img, 3).unwrap();
        assert_eq!((p.width(), p.height()), (13, 11));
        let (s, q) = (img.as_slice(), p.as_slice());
        assert_eq!(q[0], s[0]);
        assert_eq!(q[12], s[6]);
        assert_eq!(q[10 * 13], s[4 * 7]);
        assert_eq!(q[4 * 13 + 5], s[7 + 2]);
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

    /// A call on the finest levels only (the backward call of the forward-backward check)
    /// recovers a small shift from a seed next to it, and leaves every level in place.
    #[test]
    fn a_call_on_fewer_levels_keeps_the_pyramid() {
        let (w, h) = (320, 240);
        let (dx, dy) = (0.6f32, -0.4f32);
        let mut pa = LkPyramid::new(&texture(w, h, 0.0, 0.0), 3).unwrap();
        let mut pb = LkPyramid::new(&texture(w, h, dx, dy), 3).unwrap();
        let pts = [[160.0f32, 120.0], [80.5, 60.2]];
        let fine = PyrLKParams {
            max_level: 0,
            ..PyrLKParams::default()
        };
        let r = track(&mut pa, &mut pb, &pts, &pts, &fine).unwrap();
        for (p, q) in pts.iter().zip(&r.next_pts) {
            let e = (q[0] - p[0] - dx).hypot(q[1] - p[1] - dy);
            assert!(e < 0.05, "{p:?} -> {q:?}: error {e}");
        }
        assert_eq!((pa.max_level(), pb.max_level()), (3, 3));
        assert_eq!((pa.grad_x.len(), pa.grad_y.len()), (4, 4));
        // The coarse levels are back: a full call recovers a shift beyond level 0's reach.
        let mut pc = LkPyramid::new(&texture(w, h, 12.0, 7.0), 3).unwrap();
        let full = PyrLKParams {
            max_level: 3,
            ..PyrLKParams::default()
        };
        let r = track(&mut pa, &mut pc, &pts, &pts, &full).unwrap();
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
        let mut pa = LkPyramid::new(&a, 3).unwrap();
        let mut pb = LkPyramid::new(&b, 3).unwrap();
        let pts = [[100.0f32, 100.0], [100.0, 100.0]];
        let seeds = [[100.0f32, 100.0], [-400.0, 100.0]];
        let params = PyrLKParams {
            max_level: 3,
            ..PyrLKParams::default()
        };
        let r = track(&mut pa, &mut pb, &pts, &seeds, &params).unwrap();
        assert_eq!(r.status, vec![1, 0]);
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
        let mut pa = LkPyramid::new(&a, 3).unwrap();
        let mut pb = LkPyramid::new(&b, 3).unwrap();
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
        let params = PyrLKParams {
            max_level: 3,
            ..PyrLKParams::default()
        };
        let ours = track(&mut pa, &mut pb, &pts, &pts, &params).unwrap();
        let err = |q: [f32; 2], p: &[f32; 2]| {
            ((q[0] - p[0] - dx).powi(2) + (q[1] - p[1] - dy).powi(2)).sqrt()
        };
        for (i, p) in pts.iter().enumerate() {
            assert_eq!(ours.status[i], 1, "point {i}");
            let e = err(ours.next_pts[i], p);
            assert!(
                e < if i < 3 { 0.05 } else { 0.3 },
                "point {i} {p:?}: {:?}, error {e}",
                ours.next_pts[i]
            );
        }
        // The pyramids are back in place: a second, backward call works.
        let back = track(&mut pb, &mut pa, &ours.next_pts, &pts, &params).unwrap();
        for (i, (p, q)) in pts.iter().zip(&back.next_pts).enumerate() {
            // Back from the border into the replicated padding: measured 0.54 px.
            let bound = if i < 3 { 0.05 } else { 0.75 };
            let e = (p[0] - q[0]).hypot(p[1] - q[1]);
            assert!(e < bound, "back-tracked point {i}: {p:?} vs {q:?}");
        }
    }
}
