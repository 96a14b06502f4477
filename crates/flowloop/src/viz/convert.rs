//! Conversions from the crate's geometry (nalgebra, `f64`) to Rerun archetypes (glam, `f32`).
//!
//! Rerun's Rust SDK takes `glam` types; this crate computes in nalgebra. The conversion happens
//! here and only here.
//!
//! - A pose `a_from_b` becomes a [`rerun::Transform3D`] ([`transform_se3`]) logged at entity `b`
//!   under parent `a` (Rerun's default relation is parent-from-child, the same direction).
//! - A [`Trajectory`] becomes the camera centres of a [`rerun::LineStrips3D`] ([`positions`]).
//! - Pixel coordinates: this crate puts pixel *centres* at integer coordinates (OpenCV); Rerun's
//!   image space puts the top-left *corner* of the first pixel at `(0, 0)`, so points and the
//!   principal point move by `+0.5` ([`pixel_to_rerun`], [`pinhole`]).

use crate::geometry::{PinholeIntrinsics, Quat, Se3, Trajectory, Vec3};
use rerun::external::glam;

/// A position in `f32` glam.
pub fn vec3(v: &Vec3) -> glam::Vec3 {
    glam::Vec3::new(v.x as f32, v.y as f32, v.z as f32)
}

/// A rotation in `f32` glam (renormalised after the cast).
pub fn quat(q: &Quat) -> glam::Quat {
    let c = q.quaternion().coords; // nalgebra stores [i, j, k, w]
    glam::Quat::from_xyzw(c.x as f32, c.y as f32, c.z as f32, c.w as f32).normalize()
}

/// An image point of this crate (pixel centres at integers) in Rerun's image space.
pub fn pixel_to_rerun(p: [f32; 2]) -> [f32; 2] {
    [p[0] + 0.5, p[1] + 0.5]
}

/// The Rerun transform of a rigid pose `parent_from_child`.
pub fn transform_se3(t: &Se3) -> rerun::Transform3D {
    rerun::Transform3D::from_translation_rotation(vec3(&t.translation), quat(&t.rotation))
}

/// Camera centres of a trajectory.
pub fn positions(t: &Trajectory) -> Vec<glam::Vec3> {
    t.poses().iter().map(|p| vec3(&p.translation)).collect()
}

/// A Rerun pinhole for intrinsics `k` (distortion is not represented), camera axes RDF.
pub fn pinhole(k: &PinholeIntrinsics) -> rerun::Pinhole {
    let (fx, fy) = (k.fx as f32, k.fy as f32);
    let [cx, cy] = pixel_to_rerun([k.cx as f32, k.cy as f32]);
    // Column-major 3x3: columns (fx, 0, 0), (0, fy, 0), (cx, cy, 1).
    rerun::Pinhole::new([[fx, 0.0, 0.0], [0.0, fy, 0.0], [cx, cy, 1.0]])
        .with_resolution([k.width as f32, k.height as f32])
        .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::so3_exp;

    #[test]
    fn glam_rotation_acts_like_nalgebra() {
        let q = so3_exp(&Vec3::new(0.3, -0.8, 1.9));
        let g = quat(&q);
        for v in [Vec3::x(), Vec3::y(), Vec3::z(), Vec3::new(1.0, 2.0, -3.0)] {
            let a = q * v;
            let b = g * vec3(&v);
            assert!((vec3(&a) - b).length() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn principal_point_moves_half_a_pixel() {
        assert_eq!(pixel_to_rerun([0.0, 10.0]), [0.5, 10.5]);
        // A centred principal point in this crate's convention, (w - 1) / 2, lands on Rerun's
        // image centre w / 2.
        let k = PinholeIntrinsics::new(500.0, 500.0, 319.5, 239.5, 640, 480).unwrap();
        let c = pixel_to_rerun([k.cx as f32, k.cy as f32]);
        assert_eq!(c, [320.0, 240.0]);
    }
}
