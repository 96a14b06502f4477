//! Rendering (image + depth) and ground-truth optical flow with occlusion masks.
//!
//! # Rays and depth
//!
//! Pixel `(u, v)` (integer coordinates are pixel centres, as in [`PinholeIntrinsics`]) casts the
//! ray `o + t R (x, y, 1)` with `(x, y)` its normalised coordinates, `R, o` the rotation and
//! centre of `world_from_cam`. Because the camera-frame direction has unit z, the ray parameter
//! of the first hit **is** the depth (z along the optical axis). Sky pixels have depth
//! [`SKY_DEPTH`] (`+inf`).
//!
//! # Image formation
//!
//! Linear radiance from [`super::shade`] is scaled by the condition's exposure, tone-mapped with
//! `1 − exp(−x)`, gamma-encoded with `sqrt`, blurred with a separable `[1 2 1] / 4` kernel
//! (a lens point-spread function that also suppresses geometric aliasing at object edges), then
//! sensor noise (read plus shot noise, deterministic per pixel from the world seed and the pose)
//! is added and the result is rounded to 8 bits.
//!
//! # Flow and occlusion
//!
//! For pixel `p` of view A with depth `z`, the point `X_a = z K⁻¹ (u, v, 1)` moves to
//! `X_b = T_ba X_a` with `T_ba = (world_from_b)⁻¹ world_from_a`; the forward flow is
//! `π(X_b) − (u, v)`, computed in `f64`. Sky pixels are points at infinity: `X_b = R_ba K⁻¹ (u, v, 1)`.
//! The mask (see [`MASK_VALID`]) marks a pixel valid iff `X_b` is in front of camera B, projects
//! inside image B (`−0.5 ≤ u' < W − 0.5`, same for `v'`), and is visible from B: the segment
//! from B's centre to the world point meets no object before it (ray cast through the BVH, with a
//! tolerance of 2 cm or 0.1 % of the distance), or, for sky pixels, B's ray in that direction
//! escapes to the sky.

use super::Condition;
use super::shade::{Lighting, sensor_noise, shade, sky};
use super::world::{NO_HINT, World, to_g};
use flowloop_geometry::{PinholeIntrinsics, Se3, Vec3};
use flowloop_io::formats::FlowField;
use parry3d::math::{Mat3 as GMat3, Vector as GVec};
use rayon::prelude::*;

/// Depth value of sky pixels.
pub const SKY_DEPTH: f32 = f32::INFINITY;
/// Mask value: the pixel's flow is valid (visible in the next frame).
pub const MASK_VALID: u8 = 255;
/// Mask value: the point projects into the next frame but is hidden there.
pub const MASK_OCCLUDED: u8 = 128;
/// Mask value: the point leaves the next image or goes behind the camera.
pub const MASK_OUT_OF_VIEW: u8 = 0;
/// Flow value written where the point is behind the next camera (Middlebury "unknown").
pub const UNKNOWN_FLOW: f32 = 1.0e10;

/// A depth map: `data[y * width + x]` is the depth (metres along the optical axis) of pixel
/// `(x, y)`, [`SKY_DEPTH`] where the ray escapes.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major depths.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// The depth at pixel `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
}

/// A rendered view: colour image and depth.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedView {
    /// 8-bit sRGB-like image.
    pub image: image::RgbImage,
    /// Depth along the optical axis.
    pub depth: DepthMap,
}

/// Ground-truth forward flow from one view to another, with its validity mask.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowGroundTruth {
    /// Forward flow in pixels; [`UNKNOWN_FLOW`] where the point is behind the other camera.
    pub flow: FlowField,
    /// One of [`MASK_VALID`], [`MASK_OCCLUDED`], [`MASK_OUT_OF_VIEW`] per pixel.
    pub mask: image::GrayImage,
}

impl FlowGroundTruth {
    /// Fraction of pixels whose flow is valid.
    pub fn valid_fraction(&self) -> f64 {
        let n = self
            .mask
            .as_raw()
            .iter()
            .filter(|&&m| m == MASK_VALID)
            .count();
        n as f64 / self.mask.as_raw().len().max(1) as f64
    }

    /// Median flow magnitude over valid pixels, pixels (`None` if no pixel is valid).
    pub fn median_magnitude(&self) -> Option<f64> {
        let mut m: Vec<f32> = self
            .mask
            .as_raw()
            .iter()
            .enumerate()
            .filter(|(_, m)| **m == MASK_VALID)
            .map(|(i, _)| self.flow.data[2 * i].hypot(self.flow.data[2 * i + 1]))
            .collect();
        if m.is_empty() {
            return None;
        }
        let mid = m.len() / 2;
        let (_, v, _) = m.select_nth_unstable_by(mid, f32::total_cmp);
        Some(f64::from(*v))
    }
}

fn rotation_g(p: &Se3) -> GMat3 {
    let r = p.rotation_matrix();
    GMat3::from_cols(
        GVec::new(r[(0, 0)] as f32, r[(1, 0)] as f32, r[(2, 0)] as f32),
        GVec::new(r[(0, 1)] as f32, r[(1, 1)] as f32, r[(2, 1)] as f32),
        GVec::new(r[(0, 2)] as f32, r[(1, 2)] as f32, r[(2, 2)] as f32),
    )
}

/// Per-pixel normalised coordinates of a row (distortion-aware).
fn row_normalized(k: &PinholeIntrinsics, v: usize, out: &mut Vec<(f32, f32)>) {
    out.clear();
    let w = k.width as usize;
    if k.distortion.is_zero() {
        let y = ((v as f64 - k.cy) / k.fy) as f32;
        out.extend((0..w).map(|u| (((u as f64 - k.cx) / k.fx) as f32, y)));
    } else {
        out.extend((0..w).map(|u| {
            let (x, y) = k.normalized(u as f64, v as f64);
            (x as f32, y as f32)
        }));
    }
}

/// A hash of the world seed and the pose bits, salting the sensor noise of one view.
fn view_salt(world: &World, pose: &Se3) -> u32 {
    let mut h = world.seed() ^ 0x9e37_79b9_7f4a_7c15;
    let q = pose.rotation.coords;
    for v in [
        pose.translation.x,
        pose.translation.y,
        pose.translation.z,
        q.x,
        q.y,
        q.z,
        q.w,
    ] {
        h = (h ^ v.to_bits())
            .wrapping_mul(0x100_0000_01b3)
            .rotate_left(23);
    }
    (h ^ (h >> 32)) as u32
}

/// Renders the image and depth seen by a camera at `world_from_cam` with intrinsics `k` under
/// `condition`. Rows are rendered in parallel on rayon's current pool; the result does not
/// depend on the number of threads.
pub fn render(
    world: &World,
    world_from_cam: &Se3,
    k: &PinholeIntrinsics,
    condition: Condition,
) -> RenderedView {
    let (w, h) = (k.width as usize, k.height as usize);
    let light = Lighting::new(condition);
    let rot = rotation_g(world_from_cam);
    let origin = to_g(&world_from_cam.translation);
    let inv_fx = (1.0 / k.fx) as f32;
    let pixel_angle = inv_fx.min((1.0 / k.fy) as f32);
    let mut tone = vec![[0.0f32; 3]; w * h];
    let mut depth = vec![SKY_DEPTH; w * h];
    tone.par_chunks_mut(w)
        .zip(depth.par_chunks_mut(w))
        .enumerate()
        .for_each_init(Vec::new, |norm, (v, (trow, drow))| {
            row_normalized(k, v, norm);
            let mut hint = NO_HINT;
            for (u, &(x, y)) in norm.iter().enumerate() {
                let dir = rot * GVec::new(x, y, 1.0);
                let len = dir.length();
                let radiance = match world.trace(origin, dir, &mut hint) {
                    Some(hit) => {
                        drow[u] = hit.t;
                        let cos = (hit.normal.dot(dir) / len).abs().max(0.05);
                        let fp = hit.t * inv_fx / cos.sqrt();
                        shade(world, &hit, fp, hit.t * len, &light)
                    }
                    None => sky(dir / len, pixel_angle, &light),
                };
                trow[u] = [
                    tone_map(radiance[0] * light.exposure),
                    tone_map(radiance[1] * light.exposure),
                    tone_map(radiance[2] * light.exposure),
                ];
            }
        });
    let blurred = blur121(&tone, w, h);
    let salt = view_salt(world, world_from_cam);
    let mut pixels = vec![0u8; 3 * w * h];
    pixels
        .par_chunks_mut(3 * w)
        .enumerate()
        .for_each(|(v, row)| {
            for u in 0..w {
                let c = blurred[v * w + u];
                for ch in 0..3 {
                    let dn = 255.0 * c[ch];
                    let n = sensor_noise(dn, &light, (3 * u + ch) as i32, v as i32, salt);
                    row[3 * u + ch] = (dn + n).round().clamp(0.0, 255.0) as u8;
                }
            }
        });
    let image = image::RgbImage::from_raw(k.width, k.height, pixels)
        .unwrap_or_else(|| image::RgbImage::new(k.width, k.height));
    RenderedView {
        image,
        depth: DepthMap {
            width: w,
            height: h,
            data: depth,
        },
    }
}

/// Depth only (no shading): the depth map [`render`] would produce, several times cheaper.
/// Useful to check the overlap of two views before rendering them.
pub fn render_depth(world: &World, world_from_cam: &Se3, k: &PinholeIntrinsics) -> DepthMap {
    let (w, h) = (k.width as usize, k.height as usize);
    let rot = rotation_g(world_from_cam);
    let origin = to_g(&world_from_cam.translation);
    let mut depth = vec![SKY_DEPTH; w * h];
    depth
        .par_chunks_mut(w)
        .enumerate()
        .for_each_init(Vec::new, |norm, (v, drow)| {
            row_normalized(k, v, norm);
            let mut hint = NO_HINT;
            for (u, &(x, y)) in norm.iter().enumerate() {
                if let Some(hit) = world.trace(origin, rot * GVec::new(x, y, 1.0), &mut hint) {
                    drow[u] = hit.t;
                }
            }
        });
    DepthMap {
        width: w,
        height: h,
        data: depth,
    }
}

#[inline]
fn tone_map(x: f32) -> f32 {
    (1.0 - (-x.max(0.0)).exp()).sqrt()
}

/// Separable `[1 2 1] / 4` blur with clamped borders.
fn blur121(src: &[[f32; 3]], w: usize, h: usize) -> Vec<[f32; 3]> {
    let mut tmp = vec![[0.0f32; 3]; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let s = &src[v * w..(v + 1) * w];
        for u in 0..w {
            let a = s[u.saturating_sub(1)];
            let b = s[u];
            let c = s[(u + 1).min(w - 1)];
            row[u] = [
                0.25 * (a[0] + 2.0 * b[0] + c[0]),
                0.25 * (a[1] + 2.0 * b[1] + c[1]),
                0.25 * (a[2] + 2.0 * b[2] + c[2]),
            ];
        }
    });
    let mut out = vec![[0.0f32; 3]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let a = &tmp[v.saturating_sub(1) * w..][..w];
        let b = &tmp[v * w..][..w];
        let c = &tmp[(v + 1).min(h - 1) * w..][..w];
        for u in 0..w {
            row[u] = [
                0.25 * (a[u][0] + 2.0 * b[u][0] + c[u][0]),
                0.25 * (a[u][1] + 2.0 * b[u][1] + c[u][1]),
                0.25 * (a[u][2] + 2.0 * b[u][2] + c[u][2]),
            ];
        }
    });
    out
}

/// Ground-truth forward flow from view A (`world_from_a`, with depth `depth_a`) to view B, and
/// its occlusion mask (see the module docs). Both views use intrinsics `k`, and `depth_a` must
/// have its size.
pub fn flow_between(
    world: &World,
    k: &PinholeIntrinsics,
    world_from_a: &Se3,
    depth_a: &DepthMap,
    world_from_b: &Se3,
) -> FlowGroundTruth {
    let (w, h) = (k.width as usize, k.height as usize);
    let b_from_a = world_from_b.inverse() * *world_from_a;
    let r_ba = b_from_a.rotation_matrix();
    let rot_wb = rotation_g(world_from_b);
    let origin_b = world_from_b.translation;
    let origin_bg = to_g(&origin_b);
    let (wf, hf) = (w as f64 - 0.5, h as f64 - 0.5);
    let mut flow = vec![0.0f32; 2 * w * h];
    let mut mask = vec![MASK_OUT_OF_VIEW; w * h];
    flow.par_chunks_mut(2 * w)
        .zip(mask.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, (frow, mrow))| {
            let mut hint = NO_HINT;
            for u in 0..w {
                let z = depth_a.data.get(v * w + u).copied().unwrap_or(SKY_DEPTH);
                let (uf, vf) = (u as f64, v as f64);
                let (x, y) = k.normalized(uf, vf);
                let (p_b, finite) = if z.is_finite() {
                    let p_a = Vec3::new(x * f64::from(z), y * f64::from(z), f64::from(z));
                    (b_from_a.transform_point(&p_a), true)
                } else {
                    (r_ba * Vec3::new(x, y, 1.0), false)
                };
                let Some((u2, v2)) = k.project(&p_b).filter(|_| p_b.z > 1e-9) else {
                    frow[2 * u] = UNKNOWN_FLOW;
                    frow[2 * u + 1] = UNKNOWN_FLOW;
                    mrow[u] = MASK_OUT_OF_VIEW;
                    continue;
                };
                frow[2 * u] = (u2 - uf) as f32;
                frow[2 * u + 1] = (v2 - vf) as f32;
                if !(-0.5..wf).contains(&u2) || !(-0.5..hf).contains(&v2) {
                    mrow[u] = MASK_OUT_OF_VIEW;
                    continue;
                }
                let visible = if finite {
                    let p_w = world_from_a.transform_point(&Vec3::new(
                        x * f64::from(z),
                        y * f64::from(z),
                        f64::from(z),
                    ));
                    let seg = p_w - origin_b;
                    let dist = seg.norm();
                    let tol = (0.02 / dist).max(1e-3);
                    world
                        .nearest_object(origin_bg, to_g(&seg), (1.0 - tol) as f32, &mut hint)
                        .is_none()
                } else {
                    let d = rot_wb * to_g(&p_b);
                    world.trace(origin_bg, d, &mut hint).is_none()
                };
                mrow[u] = if visible { MASK_VALID } else { MASK_OCCLUDED };
            }
        });
    let mask = image::GrayImage::from_raw(k.width, k.height, mask)
        .unwrap_or_else(|| image::GrayImage::new(k.width, k.height));
    FlowGroundTruth {
        flow: FlowField {
            width: w,
            height: h,
            data: flow,
        },
        mask,
    }
}

/// The world point seen at pixel `(u, v)` with depth `z` by a camera at `world_from_cam`.
pub fn backproject(k: &PinholeIntrinsics, world_from_cam: &Se3, u: f64, v: f64, z: f64) -> Vec3 {
    world_from_cam.transform_point(&k.unproject(u, v, z))
}
