//! Colour codes: the Middlebury optical-flow colour wheel.
//!
//! # Flow colour code (Baker et al., "A Database and Evaluation Methodology for Optical Flow",
//! IJCV 2011)
//!
//! The hue encodes the direction of a flow vector `(u, v)` and the saturation its magnitude
//! relative to a normalising radius `r_max`. The wheel has 55 hues in six ramps
//! (red→yellow 15, yellow→green 6, green→cyan 4, cyan→blue 11, blue→magenta 13,
//! magenta→red 6). For `a = atan2(-v, -u) / π ∈ [-1, 1]` the wheel position is
//! `k = (a + 1) / 2 · 54`, interpolated linearly between neighbouring hues; with
//! `ρ = |(u, v)| / r_max`, each channel `c ∈ [0, 1]` becomes `1 − ρ (1 − c)` for `ρ ≤ 1`
//! (white at zero flow, full hue at `r_max`) and `0.75 c` beyond. So `+u` (rightwards) is red,
//! `+v` (downwards) orange-yellow, `−u` cyan-blue. This is the convention of Middlebury's
//! `flowToColor` and of the `flow_vis` Python package.

use crate::formats::{FlowField, UNKNOWN_FLOW_THRESHOLD};

/// Hues per ramp, in wheel order.
const RAMPS: [usize; 6] = [15, 6, 4, 11, 13, 6];

/// Number of hues on the wheel.
pub const WHEEL_SIZE: usize = 55;

/// The 55 wheel colours, channels in `[0, 1]`.
fn wheel() -> [[f32; 3]; WHEEL_SIZE] {
    let mut w = [[0.0f32; 3]; WHEEL_SIZE];
    let mut k = 0;
    // (channel that ramps, direction (+1 up / -1 down), the two fixed channels and values)
    for (ramp, &n) in RAMPS.iter().enumerate() {
        for i in 0..n {
            let t = i as f32 / n as f32;
            w[k] = match ramp {
                0 => [1.0, t, 0.0],       // red -> yellow
                1 => [1.0 - t, 1.0, 0.0], // yellow -> green
                2 => [0.0, 1.0, t],       // green -> cyan
                3 => [0.0, 1.0 - t, 1.0], // cyan -> blue
                4 => [t, 0.0, 1.0],       // blue -> magenta
                _ => [1.0, 0.0, 1.0 - t], // magenta -> red
            };
            k += 1;
        }
    }
    w
}

/// Colours flow vectors with the Middlebury wheel (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct FlowColorWheel {
    wheel: [[f32; 3]; WHEEL_SIZE],
}

impl Default for FlowColorWheel {
    fn default() -> Self {
        Self { wheel: wheel() }
    }
}

impl FlowColorWheel {
    /// The wheel.
    pub fn new() -> Self {
        Self::default()
    }

    /// RGB colour of the flow `(u, v)` normalised by `max_radius` (pixels, > 0). Non-finite or
    /// unknown flow (Middlebury's `> 1e9`) is black.
    pub fn color(&self, u: f32, v: f32, max_radius: f32) -> [u8; 3] {
        if !(u.is_finite() && v.is_finite())
            || u.abs() > UNKNOWN_FLOW_THRESHOLD
            || v.abs() > UNKNOWN_FLOW_THRESHOLD
        {
            return [0, 0, 0];
        }
        let r = u.hypot(v) / max_radius.max(f32::MIN_POSITIVE);
        let a = (-v).atan2(-u) / std::f32::consts::PI;
        let fk = (a + 1.0) / 2.0 * (WHEEL_SIZE - 1) as f32;
        let k0 = (fk.floor() as usize).min(WHEEL_SIZE - 1);
        let k1 = (k0 + 1) % WHEEL_SIZE;
        let f = fk - k0 as f32;
        let mut out = [0u8; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let col = (1.0 - f) * self.wheel[k0][c] + f * self.wheel[k1][c];
            let col = if r <= 1.0 {
                1.0 - r * (1.0 - col)
            } else {
                col * 0.75
            };
            *o = (255.0 * col).floor().clamp(0.0, 255.0) as u8;
        }
        out
    }

    /// Largest finite, known flow magnitude in `flow` (0 if there is none).
    pub fn max_radius(flow: &FlowField) -> f32 {
        flow.data
            .chunks_exact(2)
            .filter(|uv| {
                uv[0].is_finite()
                    && uv[1].is_finite()
                    && uv[0].abs() <= UNKNOWN_FLOW_THRESHOLD
                    && uv[1].abs() <= UNKNOWN_FLOW_THRESHOLD
            })
            .map(|uv| uv[0].hypot(uv[1]))
            .fold(0.0, f32::max)
    }

    /// The colour-coded field as an RGB image, normalised by its largest magnitude (so the
    /// strongest motion is fully saturated).
    pub fn render(&self, flow: &FlowField) -> image::RgbImage {
        let r = Self::max_radius(flow).max(1e-6);
        let mut img = image::RgbImage::new(flow.width as u32, flow.height as u32);
        for (i, px) in img.pixels_mut().enumerate() {
            let (u, v) = (flow.data[2 * i], flow.data[2 * i + 1]);
            px.0 = self.color(u, v, r);
        }
        img
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wheel_has_55_hues_with_pure_primaries() {
        let w = wheel();
        assert_eq!(w.len(), 55);
        assert_eq!(w[0], [1.0, 0.0, 0.0]); // red
        assert_eq!(w[15], [1.0, 1.0, 0.0]); // yellow
        assert_eq!(w[21], [0.0, 1.0, 0.0]); // green
        assert_eq!(w[25], [0.0, 1.0, 1.0]); // cyan
        assert_eq!(w[36], [0.0, 0.0, 1.0]); // blue
        assert_eq!(w[49], [1.0, 0.0, 1.0]); // magenta
    }

    #[test]
    fn colours_follow_the_middlebury_convention() {
        let c = FlowColorWheel::new();
        // Zero flow is white.
        assert_eq!(c.color(0.0, 0.0, 1.0), [255, 255, 255]);
        // Rightward flow at the normalising radius: a = atan2(-0.0, -2)/pi = -1 -> hue 0, red.
        assert_eq!(c.color(2.0, 0.0, 2.0), [255, 0, 0]);
        // From just below the axis (v < 0) the angle is +pi: the last hue (magenta->red ramp
        // step 5, blue 255 * (1 - 5/6) = 42.5 -> 42), the wheel's seam.
        assert_eq!(c.color(2.0, -1e-6, 2.0), [255, 0, 42]);
        // Half the radius: halfway to white, 255 * (1 - 0.5) = 127.5 -> 127.
        assert_eq!(c.color(1.0, 0.0, 2.0), [255, 127, 127]);
        // Leftward: a = 0 -> k = 27 = cyan->blue ramp step 2: (0, 1 - 2/11, 1).
        let g = (255.0 * (1.0 - 2.0 / 11.0_f32)).floor() as u8;
        assert_eq!(c.color(-1.0, 0.0, 1.0), [0, g, 255]);
        // Beyond the radius the hue darkens to 0.75.
        assert_eq!(c.color(3.0, 0.0, 1.0), [191, 0, 0]);
        // Unknown flow is black.
        assert_eq!(c.color(2e9, 0.0, 1.0), [0, 0, 0]);
        assert_eq!(c.color(f32::NAN, 0.0, 1.0), [0, 0, 0]);
    }

    #[test]
    fn render_normalises_by_the_largest_vector() {
        let mut f = FlowField::zeros(3, 1);
        f.set(1, 0, (1.0, 0.0));
        f.set(2, 0, (4.0, 0.0));
        f.set(0, 0, (3e9, 0.0)); // unknown: ignored by the normalisation
        assert_eq!(FlowColorWheel::max_radius(&f), 4.0);
        let img = FlowColorWheel::new().render(&f);
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(2, 0).0, [255, 0, 0]);
        // 1/4 of the radius: 255 * (1 - 0.25) = 191.25 -> 191.
        assert_eq!(img.get_pixel(1, 0).0, [255, 191, 191]);
    }
}
