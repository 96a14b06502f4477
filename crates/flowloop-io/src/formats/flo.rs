//! Middlebury `.flo` optical flow: `f32` magic 202021.25 (`PIEH`), `i32` width, `i32` height,
//! then `width * height` interleaved `(u, v)` `f32` values, little-endian, row-major.

use super::text::FormatError;
use std::io::Write;
use std::path::Path;

const MAGIC: f32 = 202_021.25;
/// Flow components above this magnitude mean "unknown" in the Middlebury convention.
pub const UNKNOWN_FLOW_THRESHOLD: f32 = 1e9;

/// A dense flow field: `data[2 * (y * width + x)]` is `u`, the next value is `v` (pixels).
#[derive(Clone, Debug, PartialEq)]
pub struct FlowField {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Interleaved `(u, v)` values, row-major.
    pub data: Vec<f32>,
}

impl FlowField {
    /// A zero flow field.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; 2 * width * height],
        }
    }

    /// The flow `(u, v)` at pixel `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> (f32, f32) {
        let i = 2 * (y * self.width + x);
        (self.data[i], self.data[i + 1])
    }

    /// Sets the flow at pixel `(x, y)`.
    pub fn set(&mut self, x: usize, y: usize, uv: (f32, f32)) {
        let i = 2 * (y * self.width + x);
        self.data[i] = uv.0;
        self.data[i + 1] = uv.1;
    }

    /// The flow at the sub-pixel position `(x, y)` (pixel centres at integers), bilinearly
    /// interpolated over the four neighbours; `None` outside the field, or where a neighbour is
    /// not finite or is unknown (`.flo`'s marker).
    pub fn sample(&self, x: f32, y: f32) -> Option<(f32, f32)> {
        if !(x >= 0.0 && y >= 0.0) || self.width == 0 || self.height == 0 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        if x0 >= self.width || y0 >= self.height {
            return None;
        }
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let mut acc = (0.0f32, 0.0f32);
        for (xi, yi, w) in [
            (x0, y0, (1.0 - ax) * (1.0 - ay)),
            (x1, y0, ax * (1.0 - ay)),
            (x0, y1, (1.0 - ax) * ay),
            (x1, y1, ax * ay),
        ] {
            let (u, v) = self.get(xi, yi);
            let known = |c: f32| c.is_finite() && c.abs() <= UNKNOWN_FLOW_THRESHOLD;
            if !(known(u) && known(v)) {
                return None;
            }
            acc.0 += w * u;
            acc.1 += w * v;
        }
        Some(acc)
    }

    /// Average end-point error against `gt` over pixels whose ground truth is known (and where
    /// `mask`, if given, is true). `None` if the sizes differ or no pixel counts.
    pub fn epe(&self, gt: &FlowField, mask: Option<&[bool]>) -> Option<f64> {
        if self.width != gt.width || self.height != gt.height {
            return None;
        }
        let (mut sum, mut n) = (0.0f64, 0usize);
        for i in 0..self.width * self.height {
            let (gu, gv) = (gt.data[2 * i], gt.data[2 * i + 1]);
            if gu.abs() > UNKNOWN_FLOW_THRESHOLD || gv.abs() > UNKNOWN_FLOW_THRESHOLD {
                continue;
            }
            if mask.is_some_and(|m| !m[i]) {
                continue;
            }
            let du = f64::from(self.data[2 * i] - gu);
            let dv = f64::from(self.data[2 * i + 1] - gv);
            sum += (du * du + dv * dv).sqrt();
            n += 1;
        }
        (n > 0).then(|| sum / n as f64)
    }
}

/// Reads a Middlebury `.flo` file.
///
/// # Errors
/// [`FormatError`] for a wrong magic number, an implausible size, or a truncated file.
pub fn read_flo(path: &Path) -> Result<FlowField, FormatError> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    if bytes.len() < 12 {
        return Err(FormatError::file(
            path,
            format!("truncated header ({} bytes)", bytes.len()),
        ));
    }
    let word = |i: usize| [bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]];
    let magic = f32::from_le_bytes(word(0));
    if magic != MAGIC {
        return Err(FormatError::file(
            path,
            format!("bad magic {magic} (expected {MAGIC})"),
        ));
    }
    let w = i32::from_le_bytes(word(4));
    let h = i32::from_le_bytes(word(8));
    if !(1..=1 << 16).contains(&w) || !(1..=1 << 16).contains(&h) {
        return Err(FormatError::file(path, format!("implausible size {w}x{h}")));
    }
    let (w, h) = (w as usize, h as usize);
    let need = 12 + 8 * w * h;
    if bytes.len() < need {
        return Err(FormatError::file(
            path,
            format!(
                "truncated at byte {}: {w}x{h} flow needs {need} bytes",
                bytes.len()
            ),
        ));
    }
    let data = bytes[12..need]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(FlowField {
        width: w,
        height: h,
        data,
    })
}

/// Writes a Middlebury `.flo` file.
///
/// # Errors
/// [`FormatError::Io`] if the file cannot be written.
pub fn write_flo(path: &Path, flow: &FlowField) -> Result<(), FormatError> {
    let mut buf = Vec::with_capacity(12 + 4 * flow.data.len());
    buf.extend_from_slice(&MAGIC.to_le_bytes());
    buf.extend_from_slice(&(flow.width as i32).to_le_bytes());
    buf.extend_from_slice(&(flow.height as i32).to_le_bytes());
    for v in &flow.data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = super::text::create_file(path)?;
    f.write_all(&buf).map_err(|e| FormatError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field whose flow is an affine function of the pixel: bilinear sampling must reproduce
    /// it exactly between pixel centres.
    fn affine(w: usize, h: usize) -> FlowField {
        let mut f = FlowField::zeros(w, h);
        for y in 0..h {
            for x in 0..w {
                f.set(
                    x,
                    y,
                    (0.5 * x as f32 - 2.0, 0.25 * y as f32 + 0.1 * x as f32),
                );
            }
        }
        f
    }

    #[test]
    fn sample_interpolates_an_affine_field_exactly() {
        let f = affine(7, 5);
        for &(x, y) in &[(0.0f32, 0.0f32), (2.5, 1.25), (5.9, 3.999), (3.0, 2.0)] {
            let (u, v) = f.sample(x, y).unwrap();
            assert!((u - (0.5 * x - 2.0)).abs() < 1e-5, "u at ({x}, {y}): {u}");
            assert!(
                (v - (0.25 * y + 0.1 * x)).abs() < 1e-5,
                "v at ({x}, {y}): {v}"
            );
        }
        // The last row and column clamp their missing neighbour (weight 0 at the centre).
        assert_eq!(f.sample(6.0, 4.0), Some(f.get(6, 4)));
    }

    #[test]
    fn sample_refuses_outside_points_and_unknown_neighbours() {
        let mut f = affine(4, 3);
        assert_eq!(f.sample(-0.1, 1.0), None);
        assert_eq!(f.sample(1.0, 3.0), None);
        assert_eq!(f.sample(f32::NAN, 1.0), None);
        f.set(2, 1, (2e9, 0.0));
        assert_eq!(f.sample(1.5, 0.5), None);
        assert!(f.sample(0.5, 0.5).is_some());
        f.set(0, 0, (f32::NAN, 0.0));
        assert_eq!(f.sample(0.2, 0.2), None);
    }
}
