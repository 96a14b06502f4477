//! Fused CPU kernels for inference.
//!
//! Two steps of the decoder are gathers and small per-pixel reductions that candle can only
//! express as a chain of full-size element-wise operations (gather, mask, four shifted products
//! for the bilinear lookup; nine exponentials, sums and a transpose for the convex upsampling).
//! When no input tracks gradients (inference with constant weights) and the tensors are `f32` on
//! the CPU, [`super::corr`] and [`super::decoder`] run these direct loops instead; training keeps
//! the composed candle operations and their backward passes. Tests check both paths agree.

use candle_core::{DType, Result, Tensor};

/// `exp(x)` for `f32`, branch-free so that loops over it vectorise: range reduction
/// `x = n ln2 + r` with `|r| <= ln2 / 2` (Cody-Waite split of `ln2`), a degree-6 polynomial for
/// `exp(r)` (Cephes `expf` coefficients) and `2^n` through the exponent bits. Relative error
/// below `3e-7` on `[-87, 88]`; inputs below `-87` give about `1.6e-38` instead of a denormal,
/// which is what a softmax needs.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5 * 2^23 trick (vectorises on SSE2, unlike `round`).
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + MAGIC) - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = (p * r * r + r) + 1.0;
    let bits = ((n as i32 + 127) as u32) << 23;
    e * f32::from_bits(bits)
}

/// Whether the fused inference kernels apply to these tensors: all `f32` on the CPU and none
/// tracking gradients.
pub(crate) fn inference_only(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op())
}

/// The lookup of [`super::corr::CorrPyramid::lookup`] for one level, computed directly: `map`
/// holds `n` cost maps of `h x w` (row-major), `coords` `n` points `(x, y)` already scaled to
/// the level; writes `(2r+1)^2` bilinear samples per point (zero outside the map) into
/// `out[p * stride + offset ..]`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn lookup_level(
    map: &[f32],
    h: usize,
    w: usize,
    coords: &[f32],
    scale: f32,
    radius: usize,
    out: &mut [f32],
    stride: usize,
    offset: usize,
) {
    let side = 2 * radius + 1;
    let (hi, wi) = (h as i64, w as i64);
    // Serial on purpose: a few hundred thousand multiply-adds, and the estimator overlaps whole
    // pairs across cores instead (a rayon call here would queue on the shared pool).
    out.chunks_mut(stride)
        .zip(map.chunks(h * w))
        .enumerate()
        .for_each(|(p, (o, m))| {
            let o = &mut o[offset..offset + side * side];
            let x = coords[2 * p] * scale;
            let y = coords[2 * p + 1] * scale;
            if !(x.is_finite() && y.is_finite()) {
                o.fill(0.0);
                return;
            }
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = (x - x0, y - y0);
            let wts = [
                (1.0 - fx) * (1.0 - fy),
                fx * (1.0 - fy),
                (1.0 - fx) * fy,
                fx * fy,
            ];
            let (bx, by) = (x0 as i64 - radius as i64, y0 as i64 - radius as i64);
            let at = |xi: i64, yi: i64| -> f32 {
                if xi >= 0 && yi >= 0 && xi < wi && yi < hi {
                    m[(yi * wi + xi) as usize]
                } else {
                    0.0
                }
            };
            let interior = bx >= 0 && by >= 0 && bx + (side as i64) < wi && by + (side as i64) < hi;
            for iy in 0..side {
                for ix in 0..side {
                    let (xi, yi) = (bx + ix as i64, by + iy as i64);
                    o[iy * side + ix] = if interior {
                        let r0 = (yi * wi + xi) as usize;
                        let r1 = r0 + w;
                        wts[0] * m[r0] + wts[1] * m[r0 + 1] + wts[2] * m[r1] + wts[3] * m[r1 + 1]
                    } else {
                        wts[0] * at(xi, yi)
                            + wts[1] * at(xi + 1, yi)
                            + wts[2] * at(xi, yi + 1)
                            + wts[3] * at(xi + 1, yi + 1)
                    };
                }
            }
        });
}

/// The host data of a contiguous `f32` CPU tensor.
fn host_f32(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Convex x8 upsampling (see [`super::decoder::convex_upsample`]) directly into
/// `[B, 2, 8h, 8w]`: for each of the 64 sub-pixels, the nine-neighbour softmax and the weighted
/// sum of the edge-replicated neighbours, in loops over the contiguous low-resolution cells.
pub(crate) fn convex_upsample(flow: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, _, h, w) = flow.dims4()?;
    let hw = h * w;
    let f = host_f32(flow)?;
    let m = host_f32(mask)?;
    if m.len() != b * 9 * 64 * hw {
        candle_core::bail!(
            "convex upsampling: mask {:?} for flow {:?}",
            mask.shape(),
            flow.shape()
        );
    }
    let (oh, ow) = (8 * h, 8 * w);
    let mut out = vec![0f32; b * 2 * oh * ow];
    // Neighbour k = 3 dy + dx of every cell, times 8 (full-resolution pixels): [2][9][hw].
    let mut nb = vec![0f32; 2 * 9 * hw];
    let (mut mx, mut den, mut su, mut sv) = (
        vec![0f32; hw],
        vec![0f32; hw],
        vec![0f32; hw],
        vec![0f32; hw],
    );
    for bi in 0..b {
        let fb = &f[bi * 2 * hw..(bi + 1) * 2 * hw];
        let mb = &m[bi * 9 * 64 * hw..(bi + 1) * 9 * 64 * hw];
        for ch in 0..2 {
            for k in 0..9 {
                let row = &mut nb[(ch * 9 + k) * hw..(ch * 9 + k + 1) * hw];
                for y in 0..h {
                    let yy = (y + k / 3).saturating_sub(1).min(h - 1);
                    for x in 0..w {
                        let xx = (x + k % 3).saturating_sub(1).min(w - 1);
                        row[y * w + x] = 8.0 * fb[ch * hw + yy * w + xx];
                    }
                }
            }
        }
        let (ou, ov) = out[bi * 2 * oh * ow..(bi + 1) * 2 * oh * ow].split_at_mut(oh * ow);
        for s in 0..64 {
            let logit = |k: usize| &mb[(k * 64 + s) * hw..(k * 64 + s + 1) * hw];
            mx.copy_from_slice(logit(0));
            for k in 1..9 {
                for (a, &l) in mx.iter_mut().zip(logit(k)) {
                    *a = a.max(l);
                }
            }
            den.fill(0.0);
            su.fill(0.0);
            sv.fill(0.0);
            for k in 0..9 {
                let (nu, nv) = (&nb[k * hw..(k + 1) * hw], &nb[(9 + k) * hw..(10 + k) * hw]);
                let lk = logit(k);
                for c in 0..hw {
                    let e = fast_exp(lk[c] - mx[c]);
                    den[c] += e;
                    su[c] += e * nu[c];
                    sv[c] += e * nv[c];
                }
            }
            let (sy, sx) = (s / 8, s % 8);
            for y in 0..h {
                let o = (8 * y + sy) * ow + sx;
                for x in 0..w {
                    let c = y * w + x;
                    ou[o + 8 * x] = su[c] / den[c];
                    ov[o + 8 * x] = sv[c] / den[c];
                }
            }
        }
    }
    Tensor::from_vec(out, (b, 2, oh, ow), flow.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_exp_matches_exp() {
        let mut worst = 0.0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (fast_exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(fast_exp(0.0), 1.0);
        assert!(fast_exp(-1000.0) < 1e-37 && fast_exp(-1000.0) >= 0.0);
        assert!(fast_exp(f32::NEG_INFINITY) < 1e-37);
    }

    #[test]
    fn direct_convex_upsampling_matches_the_composed_operations() {
        let dev = Device::Cpu;
        let flow = Tensor::randn(0f32, 3.0, (2, 2, 3, 5), &dev).unwrap();
        let mask = Tensor::randn(0f32, 2.0, (2, 576, 3, 5), &dev).unwrap();
        let a = convex_upsample(&flow, &mask).unwrap();
        let b = super::super::decoder::convex_upsample_composed(&flow, &mask).unwrap();
        assert_eq!(a.dims(), b.dims());
        let d = crate::flow::nn::max_abs_diff(&a, &b);
        assert!(d < 1e-4, "max difference {d}");
    }
}
