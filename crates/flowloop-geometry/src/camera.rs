//! Pinhole intrinsics with optional radial-tangential distortion, resize/crop transforms and the
//! TartanVO intrinsics layer.
//!
//! Pixel coordinates follow the pixel-index convention: the centre of the top-left pixel is
//! `(0, 0)`, so a point `p_cam = (x, y, z)` projects to `u = fx x/z + cx`, `v = fy y/z + cy`.

use super::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

/// Errors of camera models.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CameraError {
    /// A parameter is non-finite or out of range.
    #[error("invalid intrinsics: {0}")]
    Invalid(String),
}

/// Brown-Conrady radial-tangential distortion (OpenCV order `k1 k2 p1 p2 k3`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Distortion {
    /// Radial coefficient r².
    pub k1: f64,
    /// Radial coefficient r⁴.
    pub k2: f64,
    /// Tangential coefficient.
    pub p1: f64,
    /// Tangential coefficient.
    pub p2: f64,
    /// Radial coefficient r⁶.
    pub k3: f64,
}

impl Distortion {
    /// True if all coefficients are zero.
    pub fn is_zero(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0 && self.p1 == 0.0 && self.p2 == 0.0 && self.k3 == 0.0
    }

    /// Distorts normalised image coordinates.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Undistorts normalised image coordinates by fixed-point iteration (as OpenCV does).
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (dx, dy) = self.distort(x, y);
            let (ex, ey) = (dx - xd, dy - yd);
            x -= ex;
            y -= ey;
            if ex.abs() < 1e-14 && ey.abs() < 1e-14 {
                break;
            }
        }
        (x, y)
    }
}

/// Pinhole camera intrinsics for an image of `width x height` pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PinholeIntrinsics {
    /// Focal length in x, pixels.
    pub fx: f64,
    /// Focal length in y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Lens distortion; zero for rectified images.
    #[serde(default)]
    pub distortion: Distortion,
}

impl PinholeIntrinsics {
    /// Pinhole intrinsics with horizontal field of view `hfov_deg`: `fx = fy = (W/2) / tan(hfov/2)`,
    /// principal point `(W/2, H/2)`; at 90° this is TartanAir's camera scaled to `W x H`.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let half = 0.5 * f64::from(width);
        // tan(45°) rounds to 1 − 1e-16 in f64; keep the common case exact.
        let f = if hfov_deg == 90.0 {
            half
        } else {
            half / (0.5 * hfov_deg.to_radians()).tan()
        };
        Self {
            fx: f,
            fy: f,
            cx: 0.5 * f64::from(width),
            cy: 0.5 * f64::from(height),
            width,
            height,
            distortion: Default::default(),
        }
    }

    /// Undistorted pinhole intrinsics.
    ///
    /// # Errors
    /// [`CameraError::Invalid`] if a focal length is not positive or a value is not finite.
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        let k = Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
            distortion: Distortion::default(),
        };
        k.validate()?;
        Ok(k)
    }

    /// The TartanAir camera: fx = fy = 320, cx = 320, cy = 240, 640x480.
    pub fn tartanair() -> Self {
        Self {
            fx: 320.0,
            fy: 320.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
            distortion: Distortion::default(),
        }
    }

    /// With distortion coefficients.
    pub fn with_distortion(mut self, distortion: Distortion) -> Self {
        self.distortion = distortion;
        self
    }

    /// Checks that every value is finite and the focal lengths and size are positive.
    ///
    /// # Errors
    /// [`CameraError::Invalid`] naming the offending value.
    pub fn validate(&self) -> Result<(), CameraError> {
        let d = &self.distortion;
        let vals = [
            self.fx, self.fy, self.cx, self.cy, d.k1, d.k2, d.p1, d.p2, d.k3,
        ];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::Invalid(format!(
                "non-finite value in {vals:?}"
            )));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(CameraError::Invalid(format!(
                "focal lengths must be positive, got fx={} fy={}",
                self.fx, self.fy
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::Invalid("image size must be positive".into()));
        }
        Ok(())
    }

    /// The calibration matrix `K`.
    pub fn k_matrix(&self) -> Mat3 {
        Mat3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a camera-frame point; `None` if it is behind the camera (`z <= 0`).
    pub fn project(&self, p_cam: &Vec3) -> Option<(f64, f64)> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let (mut x, mut y) = (p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        if !self.distortion.is_zero() {
            (x, y) = self.distortion.distort(x, y);
        }
        Some((self.fx * x + self.cx, self.fy * y + self.cy))
    }

    /// The camera-frame point at depth `z` (along the optical axis) seen at pixel `(u, v)`.
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> Vec3 {
        let (x, y) = self.normalized(u, v);
        Vec3::new(x * z, y * z, z)
    }

    /// Normalised (undistorted) image coordinates `(x/z, y/z)` of pixel `(u, v)`.
    pub fn normalized(&self, u: f64, v: f64) -> (f64, f64) {
        let (x, y) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        if self.distortion.is_zero() {
            (x, y)
        } else {
            self.distortion.undistort(x, y)
        }
    }

    /// Intrinsics after resizing the image to `width x height`.
    ///
    /// Continuous pixel coordinates map as `u' = (u + 0.5) sx − 0.5`, so
    /// `cx' = (cx + 0.5) sx − 0.5`, `fx' = fx sx`, with `sx = width / self.width`.
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
            distortion: self.distortion,
        }
    }

    /// Intrinsics after cropping the window with top-left `(x0, y0)` and size `width x height`.
    pub fn cropped(&self, x0: u32, y0: u32, width: u32, height: u32) -> Self {
        Self {
            cx: self.cx - f64::from(x0),
            cy: self.cy - f64::from(y0),
            width,
            height,
            ..*self
        }
    }

    /// Intrinsics after a centre crop to `width x height` (TartanVO crops 640x448 this way).
    pub fn center_cropped(&self, width: u32, height: u32) -> Self {
        let x0 = self.width.saturating_sub(width) / 2;
        let y0 = self.height.saturating_sub(height) / 2;
        self.cropped(x0, y0, width.min(self.width), height.min(self.height))
    }
}

/// The TartanVO intrinsics layer: two channels, `((u − cx + 0.5)/fx, (v − cy + 0.5)/fy)` for every
/// pixel, channel-major (`[2][height][width]`), as `make_intrinsics_layer` in TartanVO.
pub fn intrinsics_layer(k: &PinholeIntrinsics) -> Vec<f32> {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut out = vec![0.0f32; 2 * w * h];
    let (xs, ys) = out.split_at_mut(w * h);
    for v in 0..h {
        for u in 0..w {
            xs[v * w + u] = ((u as f64 - k.cx + 0.5) / k.fx) as f32;
            ys[v * w + u] = ((v as f64 - k.cy + 0.5) / k.fy) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn project_unproject_round_trip_with_distortion() {
        let k = PinholeIntrinsics::new(500.0, 510.0, 320.0, 240.0, 640, 480)
            .unwrap()
            .with_distortion(Distortion {
                k1: -0.2,
                k2: 0.05,
                p1: 1e-3,
                p2: -5e-4,
                k3: 0.0,
            });
        let p = Vec3::new(0.4, -0.3, 2.0);
        let (u, v) = k.project(&p).unwrap();
        assert_relative_eq!(k.unproject(u, v, 2.0), p, epsilon = 1e-9);
    }

    #[test]
    fn resize_maps_pixel_grid_consistently() {
        let k = PinholeIntrinsics::tartanair();
        let r = k.resized(320, 240);
        assert_relative_eq!(r.fx, 160.0);
        assert_relative_eq!(r.cx, 159.75);
        // A 3-D point projects to the same continuous location in both images.
        let p = Vec3::new(0.3, 0.2, 1.5);
        let (u, v) = k.project(&p).unwrap();
        let (u2, v2) = r.project(&p).unwrap();
        assert_relative_eq!((u + 0.5) * 0.5 - 0.5, u2, epsilon = 1e-12);
        assert_relative_eq!((v + 0.5) * 0.5 - 0.5, v2, epsilon = 1e-12);
    }

    #[test]
    fn intrinsics_layer_matches_formula() {
        let k = PinholeIntrinsics::new(100.0, 200.0, 3.0, 2.0, 8, 4).unwrap();
        let layer = intrinsics_layer(&k);
        assert_relative_eq!(layer[0], ((0.0 - 3.0 + 0.5) / 100.0) as f32);
        assert_relative_eq!(layer[8 * 4 + 3 * 8 + 5], ((3.0 - 2.0 + 0.5) / 200.0) as f32);
    }

    #[test]
    fn rejects_bad_values() {
        assert!(PinholeIntrinsics::new(f64::NAN, 1.0, 0.0, 0.0, 1, 1).is_err());
        assert!(PinholeIntrinsics::new(-1.0, 1.0, 0.0, 0.0, 1, 1).is_err());
    }
}
