//! Cheap, deterministic procedural texture primitives: integer hashing, value noise, fractal
//! noise with footprint-based octave cut-off, and box-filtered pulse trains.
//!
//! Every function is a pure function of its arguments (no global state), so images are
//! bit-identical across runs and thread counts.
//!
//! # Anti-aliasing
//!
//! One ray is cast per pixel, so texture frequencies above the pixel's Nyquist limit would alias
//! and flicker from frame to frame, which breaks optical flow and corner tracking. Every texture
//! function takes the pixel footprint `w` (the size of one pixel on the surface, metres) and
//! removes detail finer than it:
//! - [`fbm`] fades out octaves whose frequency `f` has `f w > 1/4` and drops those with
//!   `f w > 1/2`, replacing them by their mean;
//! - [`pulse`] returns the exact box-filtered coverage of a periodic pulse over `[x − w/2, x + w/2]`.

/// A 32-bit integer hash of a 2-D lattice point and a seed (a variant of the "lowbias32" mixer).
#[inline]
pub fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// `floor` for `|x| < 2³¹` without a libm call (the x86-64 baseline has no SSE4.1 `roundss`).
#[inline]
pub fn ffloor(x: f32) -> f32 {
    let i = x as i32 as f32;
    if i > x { i - 1.0 } else { i }
}

/// Round half up, for `|x| < 2³¹`.
#[inline]
pub fn fround(x: f32) -> f32 {
    ffloor(x + 0.5)
}

/// Maps a hash to `[0, 1)`.
#[inline]
pub fn unit(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// 2-D value noise in `[0, 1]` with C1 (smoothstep) interpolation between lattice values.
#[inline]
pub fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (ffloor(x), ffloor(y));
    // Beyond 2³¹ (a ray grazing the ground far away) the lattice index saturates: wrap its
    // neighbour and clamp the fraction, so the value stays a noise value in [0, 1].
    let (ix, iy) = (fx as i32, fy as i32);
    let (jx, jy) = (ix.wrapping_add(1), iy.wrapping_add(1));
    let (tx, ty) = ((x - fx).clamp(0.0, 1.0), (y - fy).clamp(0.0, 1.0));
    let sx = tx * tx * (3.0 - 2.0 * tx);
    let sy = ty * ty * (3.0 - 2.0 * ty);
    let a = unit(hash2(ix, iy, seed));
    let b = unit(hash2(jx, iy, seed));
    let c = unit(hash2(ix, jy, seed));
    let d = unit(hash2(jx, jy, seed));
    let ab = a + (b - a) * sx;
    let cd = c + (d - c) * sx;
    ab + (cd - ab) * sy
}

/// Weight of a texture component of spatial frequency `freq` (cycles per metre) seen with pixel
/// footprint `w` (metres): 1 below a quarter of the sampling rate, 0 above half of it.
#[inline]
pub fn band_weight(freq: f32, w: f32) -> f32 {
    let r = freq * w;
    (2.0 - 4.0 * r).clamp(0.0, 1.0)
}

/// Fractal value noise in `[0, 1]`: `octaves` octaves starting at `base_freq` cycles per metre,
/// each twice the frequency and half the amplitude of the previous one. Octaves too fine for the
/// footprint `w` are faded to their mean (see the module docs), and skipped once invisible.
#[inline]
pub fn fbm(x: f32, y: f32, seed: u32, base_freq: f32, octaves: u32, w: f32) -> f32 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    let mut freq = base_freq;
    for o in 0..octaves {
        let k = band_weight(freq, w);
        if k <= 0.0 {
            // This and all finer octaves contribute their mean.
            let rest = amp * (1.0 - 0.5f32.powi((octaves - o) as i32)) * 2.0;
            sum += 0.5 * rest;
            norm += rest;
            break;
        }
        let n = value_noise(
            x * freq,
            y * freq,
            seed.wrapping_add(o.wrapping_mul(0x9e37_79b9)),
        );
        sum += amp * (0.5 + k * (n - 0.5));
        norm += amp;
        amp *= 0.5;
        freq *= 2.0;
    }
    sum / norm
}

/// Integral over `[0, x]` of the periodic pulse that is 1 on `[k p, k p + d p)` and 0 elsewhere.
#[inline]
fn pulse_integral(x: f32, period: f32, duty: f32) -> f32 {
    let q = ffloor(x / period);
    let r = x - q * period;
    q * duty * period + r.min(duty * period)
}

/// Box-filtered periodic pulse: the fraction of `[x − w/2, x + w/2]` covered by the pulses
/// `[k period + offset, k period + offset + duty period)`, in `[0, 1]`.
#[inline]
pub fn pulse(x: f32, period: f32, duty: f32, offset: f32, w: f32) -> f32 {
    let x = x - offset;
    if w < 1e-5 * period {
        let r = x - ffloor(x / period) * period;
        return if r < duty * period { 1.0 } else { 0.0 };
    }
    let h = 0.5 * w;
    ((pulse_integral(x + h, period, duty) - pulse_integral(x - h, period, duty)) / w)
        .clamp(0.0, 1.0)
}

/// Box-filtered indicator of the interval `[a, b]` at `x` for footprint `w`, in `[0, 1]`.
#[inline]
pub fn band(x: f32, a: f32, b: f32, w: f32) -> f32 {
    let w = w.max(1e-6);
    let lo = (x - 0.5 * w).max(a);
    let hi = (x + 0.5 * w).min(b);
    ((hi - lo) / w).clamp(0.0, 1.0)
}

/// Linear interpolation `a + (b − a) t`.
#[inline]
pub fn mix3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Component-wise scale.
#[inline]
pub fn scale3(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Component-wise product.
#[inline]
pub fn mul3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

/// Component-wise sum.
#[inline]
pub fn add3(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ray that grazes the ground far away samples the noise at coordinates beyond `i32`: the
    /// lattice index saturates, and its neighbour must not overflow (it did in debug builds,
    /// found by the README's demo run).
    #[test]
    fn value_noise_far_away_stays_in_range() {
        for x in [3.0e9f32, -3.0e9, f32::MAX, i32::MAX as f32] {
            let v = value_noise(x, x, 7);
            assert!((0.0..=1.0).contains(&v), "{x}: {v}");
            let f = fbm(x, 1.0, 7, 0.5, 4, 0.01);
            assert!(f.is_finite(), "{x}: {f}");
        }
    }

    #[test]
    fn pulse_is_box_filter_of_indicator() {
        // Numerical box filter of the indicator vs the closed form.
        let (p, d, off) = (1.3f32, 0.3f32, 0.2f32);
        for &(x, w) in &[
            (0.1f32, 0.05f32),
            (0.55, 0.4),
            (2.0, 1.7),
            (-3.3, 0.9),
            (7.77, 5.0),
        ] {
            let n = 20_000;
            let mut acc = 0.0f64;
            for i in 0..n {
                let xi = x - 0.5 * w + w * (i as f32 + 0.5) / n as f32;
                acc += f64::from(pulse(xi, p, d, off, 0.0));
            }
            let num = (acc / f64::from(n)) as f32;
            assert!((num - pulse(x, p, d, off, w)).abs() < 2e-3, "x={x} w={w}");
        }
        // Wide footprints converge to the duty cycle.
        assert!((pulse(0.123, 1.0, 0.25, 0.0, 100.0) - 0.25).abs() < 0.01);
    }

    #[test]
    fn noise_is_bounded_and_band_limited() {
        for i in 0..1000 {
            let (x, y) = (i as f32 * 0.37, i as f32 * 0.91 - 50.0);
            let n = fbm(x, y, 7, 0.5, 5, 0.01);
            assert!((0.0..=1.0).contains(&n));
            // A footprint wider than every octave gives the mean exactly.
            assert!((fbm(x, y, 7, 0.5, 5, 100.0) - 0.5).abs() < 1e-6);
        }
        assert_eq!(hash2(3, -4, 9), hash2(3, -4, 9));
        assert_ne!(hash2(3, -4, 9), hash2(3, -4, 10));
    }
}
