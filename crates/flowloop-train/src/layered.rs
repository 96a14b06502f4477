//! FlyingChairs-style flow pairs: textured layers moving by their own affine motions.
//!
//! The synthetic city gives VO pairs whose flow comes from depth and camera motion, but that flow
//! is dominated by a few large, smooth patterns (tens of pixels on the fast routes) and the
//! network learns little local matching from it. Dosovitskiy et al. (FlyingChairs) showed that
//! flow is learned from *layered* scenes: a background and a few foreground objects, each moved
//! by a random affine motion, with exact flow. Here the textures are views rendered by
//! [`flowloop_synth`] (another world position and condition per layer), so the statistics of the
//! images match the VO data.
//!
//! A pair of size `w x h`:
//! - layer 0 is a background view, placed by a similarity `src -> frame 0`; layers `1..=n` are
//!   elliptical crops of another view with their own placement;
//! - each layer `k` moves by an affine map `G_k` of frame-0 pixels to frame-1 pixels (rotation,
//!   scale, translation about the layer's centre): frame 1 shows `src_k` through
//!   `G_k o place_k`;
//! - the flow at a frame-0 pixel `p` is `G_k(p) - p` for the top layer `k` that covers `p` in
//!   frame 0 (alpha > 0.5); it is exact (no occlusion mask, as in FlyingChairs);
//! - frame 1 gets a random gain and offset, both frames a little pixel noise.
//!
//! The displacement scale is drawn per pair: small (up to 3 % of the width), medium (8 %) or
//! large (20 %), so the network sees the sub-pixel to tens-of-pixels range that real 1/8-scale
//! lookups need.

use flowloop::flow::FlowError;
use flowloop::formats::FlowField;
use flowloop::geometry::PinholeIntrinsics;
use flowloop::geometry::{Se3, Vec3, so3_exp};
use flowloop::heads::FlowSample;
use flowloop_synth::{Condition, World, render};
use kornia_image::{Image, ImageSize};
use kornia_imgproc::interpolation::InterpolationMode;
use kornia_imgproc::warp::warp_affine;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// A 2x3 affine map `[a b c; d e f]`: `(x, y) -> (a x + b y + c, d x + e y + f)`.
type Affine = [f32; 6];

fn compose(outer: &Affine, inner: &Affine) -> Affine {
    let [a, b, c, d, e, f] = *outer;
    let [p, q, r, s, t, u] = *inner;
    [
        a * p + b * s,
        a * q + b * t,
        a * r + b * u + c,
        d * p + e * s,
        d * q + e * t,
        d * r + e * u + f,
    ]
}

fn apply(m: &Affine, x: f32, y: f32) -> (f32, f32) {
    (m[0] * x + m[1] * y + m[2], m[3] * x + m[4] * y + m[5])
}

/// Rotation `theta` and scale `s` about `(cx, cy)`, then a translation `(tx, ty)`.
fn similarity(theta: f32, s: f32, cx: f32, cy: f32, tx: f32, ty: f32) -> Affine {
    let (sn, cs) = theta.sin_cos();
    let (a, b, d, e) = (s * cs, -s * sn, s * sn, s * cs);
    [
        a,
        b,
        cx - a * cx - b * cy + tx,
        d,
        e,
        cy - d * cx - e * cy + ty,
    ]
}

/// One textured layer: RGB plus alpha in source coordinates, and where frame 0 shows it.
struct Layer {
    src: Image<f32, 4>,
    /// `src -> frame 0` pixel map.
    place: Affine,
    /// `frame 0 -> frame 1` motion.
    motion: Affine,
}

fn rgba_from(img: &image::RgbImage, alpha: impl Fn(u32, u32) -> f32) -> Option<Image<f32, 4>> {
    let (w, h) = img.dimensions();
    let mut data = Vec::with_capacity(4 * (w * h) as usize);
    for (x, y, p) in img.enumerate_pixels() {
        data.extend_from_slice(&[
            f32::from(p[0]),
            f32::from(p[1]),
            f32::from(p[2]),
            alpha(x, y),
        ]);
    }
    Image::new(
        ImageSize {
            width: w as usize,
            height: h as usize,
        },
        data,
    )
    .ok()
}

fn warp(src: &Image<f32, 4>, m: &Affine, w: usize, h: usize) -> Option<Image<f32, 4>> {
    let mut dst = Image::from_size_val(
        ImageSize {
            width: w,
            height: h,
        },
        0.0,
    )
    .ok()?;
    warp_affine(src, &mut dst, m, InterpolationMode::Bilinear).ok()?;
    Some(dst)
}

/// Composites the layers (back to front) into an RGB image; `top[i]` receives the index of the
/// top layer with alpha > 0.5 at pixel `i` (when asked).
fn composite(
    layers: &[Image<f32, 4>],
    w: usize,
    h: usize,
    mut top: Option<&mut [usize]>,
) -> Vec<[f32; 3]> {
    let mut out = vec![[0.0f32; 3]; w * h];
    for (k, l) in layers.iter().enumerate() {
        for (i, px) in l.as_slice().chunks_exact(4).enumerate() {
            let a = px[3].clamp(0.0, 1.0);
            if a <= 0.0 {
                continue;
            }
            let o = &mut out[i];
            for c in 0..3 {
                o[c] = o[c] * (1.0 - a) + px[c] * a;
            }
            if a > 0.5
                && let Some(t) = top.as_deref_mut()
            {
                t[i] = k;
            }
        }
    }
    out
}

fn to_rgb(
    px: &[[f32; 3]],
    w: usize,
    h: usize,
    gain: f32,
    offset: f32,
    noise: &Normal<f32>,
    rng: &mut ChaCha8Rng,
) -> image::RgbImage {
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for (i, p) in img.pixels_mut().enumerate() {
        for c in 0..3 {
            let v = px[i][c] * gain + offset + noise.sample(rng);
            p[c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    img
}

/// A random street view of `world` (tilted up or down a little more than a driving camera, to
/// vary the share of ground and facade) under a random condition, rendered at `w x h`.
fn random_view(world: &World, rng: &mut ChaCha8Rng, w: u32, h: u32) -> image::RgbImage {
    let pitch = rng.random_range(-0.3..0.2);
    let pose = world.sample_street_pose(rng)
        * Se3::new(so3_exp(&Vec3::new(pitch, 0.0, 0.0)), Vec3::zeros());
    let cond = Condition::ALL[rng.random_range(0..Condition::ALL.len())];
    let k = PinholeIntrinsics::from_hfov(w, h, rng.random_range(60.0..100.0));
    render(world, &pose, &k, cond).image
}

/// Where the textures of a layered pair come from.
#[derive(Clone, Copy, Debug)]
pub enum Textures<'a> {
    /// Views rendered on demand from these worlds (exact, slow: two ray-cast views per pair).
    Worlds(&'a [std::sync::Arc<World>]),
    /// Random crops (and mirror images) of pre-rendered views, see [`texture_bank`]. Each view
    /// must be at least 1.5x the pair's size on both sides.
    Bank(&'a [image::RgbImage]),
}

impl Textures<'_> {
    fn is_empty(&self) -> bool {
        match self {
            Textures::Worlds(w) => w.is_empty(),
            Textures::Bank(b) => b.is_empty(),
        }
    }

    /// A `w x h` texture.
    fn view(&self, rng: &mut ChaCha8Rng, w: u32, h: u32) -> Option<image::RgbImage> {
        match self {
            Textures::Worlds(worlds) => {
                let world = &worlds[rng.random_range(0..worlds.len())];
                Some(random_view(world, rng, w, h))
            }
            Textures::Bank(bank) => {
                let src = &bank[rng.random_range(0..bank.len())];
                let (sw, sh) = src.dimensions();
                if sw < w || sh < h {
                    return None;
                }
                let x = rng.random_range(0..=sw - w);
                let y = rng.random_range(0..=sh - h);
                let mut crop = image::imageops::crop_imm(src, x, y, w, h).to_image();
                if rng.random::<bool>() {
                    image::imageops::flip_horizontal_in_place(&mut crop);
                }
                Some(crop)
            }
        }
    }
}

/// `n` random street views of `worlds` at `w x h` (random world, pose, tilt, field of view and
/// condition per view), deterministic for `seed`: the texture bank of [`Textures::Bank`].
pub fn texture_bank(
    worlds: &[std::sync::Arc<World>],
    seed: u64,
    n: usize,
    w: u32,
    h: u32,
) -> Vec<image::RgbImage> {
    use rand::SeedableRng;
    if worlds.is_empty() {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e87_ba4c);
    (0..n)
        .map(|_| {
            let world = &worlds[rng.random_range(0..worlds.len())];
            random_view(world, &mut rng, w, h)
        })
        .collect()
}

/// The images of `dirs` (png, jpg, ppm, pgm, bmp; grey ones in all three channels) as
/// textures of [`Textures::Bank`]: each image at full size and at half size, wherever that is
/// at least `w x h`, in the order of the directories and of the file names.
///
/// Photographs give the layered pairs the texture statistics of real cameras (sensor noise,
/// blur, JPEG and natural surfaces) that rendered views lack.
///
/// # Errors
/// [`FlowError::Input`] naming the directory or file that cannot be listed or decoded, or a
/// directory none of whose images is at least `w x h`.
pub fn photo_bank(
    dirs: &[std::path::PathBuf],
    w: u32,
    h: u32,
) -> Result<Vec<image::RgbImage>, FlowError> {
    let mut bank = Vec::new();
    for dir in dirs {
        let before = bank.len();
        let files = flowloop::input::list_images(dir)
            .map_err(|e| FlowError::Input(format!("layered photos: {e}")))?;
        for f in files {
            let img = flowloop::input::FrameImage::open(&f)
                .map_err(|e| FlowError::Input(format!("layered photos: {e}")))?
                .to_rgb();
            let (iw, ih) = img.dimensions();
            if iw / 2 >= w && ih / 2 >= h {
                bank.push(image::imageops::resize(
                    &img,
                    iw / 2,
                    ih / 2,
                    image::imageops::FilterType::Triangle,
                ));
            }
            if iw >= w && ih >= h {
                bank.push(img);
            }
        }
        if bank.len() == before {
            return Err(FlowError::Input(format!(
                "layered photos: {}: no image is at least {w}x{h}",
                dir.display()
            )));
        }
    }
    Ok(bank)
}

/// Draws one layered pair of size `w x h` whose textures are views of `worlds`.
///
/// Returns `None` only if an image buffer cannot be built (zero size).
pub fn layered_pair(
    worlds: &[std::sync::Arc<World>],
    rng: &mut ChaCha8Rng,
    w: u32,
    h: u32,
) -> Option<FlowSample> {
    layered_pair_from(Textures::Worlds(worlds), rng, w, h, 1.0)
}

/// [`layered_pair`] with every displacement range multiplied by `scale` (`0.5`: half the
/// motion, closer to FlyingChairs' displacements relative to the image size).
///
/// Returns `None` if an image buffer cannot be built (zero size) or `scale` is not finite and
/// positive.
pub fn layered_pair_scaled(
    worlds: &[std::sync::Arc<World>],
    rng: &mut ChaCha8Rng,
    w: u32,
    h: u32,
    scale: f32,
) -> Option<FlowSample> {
    layered_pair_from(Textures::Worlds(worlds), rng, w, h, scale)
}

/// A layered pair of size `w x h` with textures from `textures` and displacement ranges
/// multiplied by `scale`.
///
/// Returns `None` if an image buffer cannot be built (zero size), `scale` is not finite and
/// positive, or a bank view is smaller than 1.5x the pair.
pub fn layered_pair_from(
    textures: Textures<'_>,
    rng: &mut ChaCha8Rng,
    w: u32,
    h: u32,
    scale: f32,
) -> Option<FlowSample> {
    if textures.is_empty() || w == 0 || h == 0 || !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let (wf, hf) = (w as f32, h as f32);
    let (wu, hu) = (w as usize, h as usize);
    let u: f32 = rng.random();
    let disp = wf
        * scale
        * if u < 0.4 {
            0.03
        } else if u < 0.75 {
            0.08
        } else {
            0.2
        };
    let motion = |rng: &mut ChaCha8Rng, cx: f32, cy: f32, amount: f32| -> Affine {
        let r = disp * amount * rng.random::<f32>().sqrt();
        let phi = rng.random_range(0.0..std::f32::consts::TAU);
        let theta = rng.random_range(-0.04..0.04) * amount;
        let s = 1.0 + rng.random_range(-0.04..0.04) * amount;
        similarity(theta, s, cx, cy, r * phi.cos(), r * phi.sin())
    };
    let mut layers = Vec::new();
    // Background: a view 1.5x the output size, scaled to cover the frame with margin.
    let (bw, bh) = (w * 3 / 2, h * 3 / 2);
    let bg = textures.view(rng, bw, bh)?;
    let s = rng.random_range(0.75..1.0f32);
    let place = similarity(
        rng.random_range(-0.1..0.1),
        s,
        bw as f32 / 2.0,
        bh as f32 / 2.0,
        (wf - bw as f32) / 2.0,
        (hf - bh as f32) / 2.0,
    );
    layers.push(Layer {
        src: rgba_from(&bg, |_, _| 1.0)?,
        place,
        motion: motion(rng, wf / 2.0, hf / 2.0, 1.0),
    });
    // Foreground objects: elliptical crops of another view.
    let n = rng.random_range(1..=4);
    let fg = textures.view(rng, w, h)?;
    for _ in 0..n {
        let (rx, ry) = (
            rng.random_range(0.08..0.25) * wf,
            rng.random_range(0.08..0.25) * wf,
        );
        let (ox, oy) = (
            rng.random_range(rx..(wf - rx).max(rx + 1.0)),
            rng.random_range(ry..(hf - ry).max(ry + 1.0)),
        );
        let src = rgba_from(&fg, |x, y| {
            let dx = (x as f32 - ox) / rx;
            let dy = (y as f32 - oy) / ry;
            // Soft 1-pixel edge.
            ((1.0 - (dx * dx + dy * dy).sqrt()) * rx.min(ry)).clamp(0.0, 1.0)
        })?;
        let (cx, cy) = (rng.random_range(0.0..wf), rng.random_range(0.0..hf));
        let place = similarity(
            rng.random_range(-0.5..0.5),
            rng.random_range(0.8..1.2),
            ox,
            oy,
            cx - ox,
            cy - oy,
        );
        layers.push(Layer {
            src,
            place,
            motion: motion(rng, cx, cy, 1.5),
        });
    }
    let frame0: Vec<Image<f32, 4>> = layers
        .iter()
        .map(|l| warp(&l.src, &l.place, wu, hu))
        .collect::<Option<_>>()?;
    let frame1: Vec<Image<f32, 4>> = layers
        .iter()
        .map(|l| warp(&l.src, &compose(&l.motion, &l.place), wu, hu))
        .collect::<Option<_>>()?;
    let mut top = vec![0usize; wu * hu];
    let c0 = composite(&frame0, wu, hu, Some(&mut top));
    let c1 = composite(&frame1, wu, hu, None);
    let mut flow = FlowField::zeros(wu, hu);
    for y in 0..hu {
        for x in 0..wu {
            let i = y * wu + x;
            let (px, py) = (x as f32, y as f32);
            let (qx, qy) = apply(&layers[top[i]].motion, px, py);
            flow.data[2 * i] = qx - px;
            flow.data[2 * i + 1] = qy - py;
        }
    }
    let noise = Normal::new(0.0f32, 1.5).ok()?;
    let img0 = to_rgb(&c0, wu, hu, 1.0, 0.0, &noise, rng);
    let gain = rng.random_range(0.9..1.1);
    let offset = rng.random_range(-8.0..8.0);
    let img1 = to_rgb(&c1, wu, hu, gain, offset, &noise, rng);
    Some(FlowSample { img0, img1, flow })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use std::sync::Arc;

    fn bilinear(img: &image::RgbImage, x: f32, y: f32) -> Option<[f32; 3]> {
        let (w, h) = img.dimensions();
        if x < 0.0 || y < 0.0 || x >= (w - 1) as f32 || y >= (h - 1) as f32 {
            return None;
        }
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let mut out = [0.0; 3];
        for (dx, dy, wgt) in [
            (0, 0, (1.0 - fx) * (1.0 - fy)),
            (1, 0, fx * (1.0 - fy)),
            (0, 1, (1.0 - fx) * fy),
            (1, 1, fx * fy),
        ] {
            let p = img.get_pixel(x0 + dx, y0 + dy);
            for c in 0..3 {
                out[c] += wgt * f32::from(p[c]);
            }
        }
        Some(out)
    }

    #[test]
    fn affine_helpers_compose_like_functions() {
        let a = similarity(0.3, 1.2, 5.0, 7.0, 1.0, -2.0);
        let b = similarity(-0.1, 0.9, 2.0, 1.0, 3.0, 0.5);
        let (x, y) = (4.0, -3.0);
        let (bx, by) = apply(&b, x, y);
        let want = apply(&a, bx, by);
        let got = apply(&compose(&a, &b), x, y);
        assert!((want.0 - got.0).abs() < 1e-4 && (want.1 - got.1).abs() < 1e-4);
        // The similarity fixes its centre up to the translation.
        let (cx, cy) = apply(&a, 5.0, 7.0);
        assert!((cx - 6.0).abs() < 1e-4 && (cy - 5.0).abs() < 1e-4);
    }

    /// Frame 1 sampled at `p + flow(p)` matches frame 0 at `p` (photometric consistency of the
    /// exact flow), far better than at `p` itself, once the gain and offset are undone.
    #[test]
    fn flow_warps_frame1_onto_frame0() {
        let worlds = vec![Arc::new(World::new(3))];
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut checked = 0;
        for _ in 0..6 {
            let s = layered_pair(&worlds, &mut rng, 96, 64).expect("pair");
            assert_eq!((s.flow.width, s.flow.height), (96, 64));
            let (mut warped, mut zero, mut n) = (0.0f64, 0.0f64, 0usize);
            let mean = |img: &image::RgbImage| {
                img.pixels()
                    .map(|p| f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2]))
                    .sum::<f64>()
                    / (3.0 * img.pixels().len() as f64)
            };
            let shift = (mean(&s.img1) - mean(&s.img0)) as f32;
            let mut max_flow = 0.0f32;
            for y in 2..62u32 {
                for x in 2..94u32 {
                    let (u, v) = s.flow.get(x as usize, y as usize);
                    max_flow = max_flow.max(u.hypot(v));
                    let Some(q) = bilinear(&s.img1, x as f32 + u, y as f32 + v) else {
                        continue;
                    };
                    let Some(z) = bilinear(&s.img1, x as f32, y as f32) else {
                        continue;
                    };
                    let p = s.img0.get_pixel(x, y);
                    for c in 0..3 {
                        let p0 = f32::from(p[c]);
                        warped += f64::from((q[c] - shift - p0).abs());
                        zero += f64::from((z[c] - shift - p0).abs());
                    }
                    n += 3;
                }
            }
            if max_flow < 1.5 {
                continue;
            }
            let (warped, zero) = (warped / n as f64, zero / n as f64);
            // Object boundaries (occlusions) and the 10 % gain keep the residual above zero.
            assert!(
                warped < 0.5 * zero,
                "residual {warped:.2} with the flow vs {zero:.2} without"
            );
            checked += 1;
        }
        assert!(checked >= 3, "only {checked} pairs had a visible motion");
    }

    #[test]
    fn pairs_are_a_function_of_the_seed_and_cover_the_displacement_range() {
        let worlds = vec![Arc::new(World::new(3))];
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            layered_pair(&worlds, &mut rng, 64, 48).expect("pair")
        };
        assert_eq!(draw(5).flow.data, draw(5).flow.data);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mags: Vec<f32> = (0..12)
            .map(|_| {
                let s = layered_pair(&worlds, &mut rng, 64, 48).expect("pair");
                let f = &s.flow.data;
                f.chunks_exact(2).map(|p| p[0].hypot(p[1])).sum::<f32>() / (f.len() / 2) as f32
            })
            .collect();
        let max = mags.iter().cloned().fold(0.0, f32::max);
        let min = mags.iter().cloned().fold(f32::MAX, f32::min);
        assert!(min < 2.0 && max > 4.0, "mean flows {mags:?}");
        assert!(max < 0.4 * 64.0, "mean flows {mags:?}");
    }
}
