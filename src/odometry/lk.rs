//! Pyramidal Lucas-Kanade on pyramids built once per frame, on border-padded images.
//!
//! kornia's sparse LK ([`kornia_imgproc::optical_flow_pyr_lk`]) has a fast interior kernel and a
//! per-pixel slow path for any 21x21 window that is not fully inside a pyramid level. On a
//! 370-row KITTI image the levels 2-3 are 93 and 47 rows high, so most windows straddle a border
//! and the slow path took 55 % of a frame (`perf`, 1226x370). Two changes remove that cost:
//!
//! - **Padding.** Each frame is padded by replicating its border, by `(10 + 2) 2^L` pixels at
//!   level 0 for `L` pyramid levels above the base, so that every window around a point of the
//!   original image (and up to 2 pixels beyond it) is interior at every level. kornia's
//!   default [`BorderMode::Clamp`] samples a clamped coordinate, which is exactly what a
//!   replicated border holds, so the samples of the image are unchanged; only the Scharr
//!   gradients at the original border and the pyramid's border values differ (the padded
//!   image is smoothed across its true border instead of a clamped one).
//! - **Reuse.** A frame's pyramid and gradients are built once ([`LkPyramid::new`]) and serve as
//!   the "next" image of the forward call and the "previous" image of the backward call, then
//!   as the reference of later frames; kornia's `build_lk_precomputed` builds two pyramids and
//!   one gradient pyramid per call, i.e. four pyramids and two gradient pyramids per frame.

use kornia_image::{Image, ImageError, ImageSize};
use kornia_imgproc::filter::scharr_spatial_gradient_float;
use kornia_imgproc::optical_flow_pyr_lk::{
    BorderMode, PyrLKError, PyrLKParams, PyrLKPrecomputed, PyrLKResult,
    calc_optical_flow_pyr_lk_with_precomputed,
};
use kornia_imgproc::pyramid::pyrdown_f32;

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

impl LkPyramid {
    /// Pads `img` and builds `max_level` levels above it with their gradients.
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
        let pad = MARGIN << max_level;
        let mut levels = vec![pad_replicate(img, pad)?];
        for l in 1..=max_level {
            let src = &levels[l - 1];
            let size = ImageSize {
                width: src.width().div_ceil(2),
                height: src.height().div_ceil(2),
            };
            let mut dst = Image::from_size_val(size, 0.0f32)?;
            pyrdown_f32(src, &mut dst)?;
            levels.push(dst);
        }
        let mut grad_x = Vec::with_capacity(levels.len());
        let mut grad_y = Vec::with_capacity(levels.len());
        for lvl in &levels {
            let mut ix = Image::from_size_val(lvl.size(), 0.0f32)?;
            let mut iy = Image::from_size_val(lvl.size(), 0.0f32)?;
            scharr_spatial_gradient_float(lvl, &mut ix, &mut iy)?;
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
/// `to`), with kornia's LK and `params` (its `max_level` and border mode are set from the
/// pyramids). Returns kornia's result in unpadded pixels.
///
/// The pyramids are moved into kornia's precomputed structure for the call and moved back, so
/// nothing is copied.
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
    let off = from.pad as f32;
    let shift =
        |p: &[[f32; 2]]| -> Vec<[f32; 2]> { p.iter().map(|q| [q[0] + off, q[1] + off]).collect() };
    let (p, s) = (shift(pts), shift(seeds));
    let pre = PyrLKPrecomputed {
        prev_pyr: std::mem::take(&mut from.levels),
        next_pyr: std::mem::take(&mut to.levels),
        grad_x_pyr: std::mem::take(&mut from.grad_x),
        grad_y_pyr: std::mem::take(&mut from.grad_y),
    };
    let params = PyrLKParams {
        max_level: pre.prev_pyr.len().saturating_sub(1),
        use_initial_flow: true,
        border_mode: BorderMode::Clamp,
        ..params.clone()
    };
    let result = if from.pad == to.pad {
        calc_optical_flow_pyr_lk_with_precomputed(&pre, &p, Some(&s), &params)
    } else {
        Err(PyrLKError::InvalidPrecomputedLevels {
            expected_levels: pre.prev_pyr.len(),
            prev_levels: pre.prev_pyr.len(),
            next_levels: pre.next_pyr.len(),
            grad_x_levels: pre.grad_x_pyr.len(),
            grad_y_levels: pre.grad_y_pyr.len(),
        })
    };
    from.levels = pre.prev_pyr;
    to.levels = pre.next_pyr;
    from.grad_x = pre.grad_x_pyr;
    from.grad_y = pre.grad_y_pyr;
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
