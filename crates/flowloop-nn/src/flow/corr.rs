//! All-pairs correlation at 1/8 resolution and its local lookup.
//!
//! For features `f0, f1` of `C` channels on an `h x w` grid, the cost volume is
//! `corr[i, j] = <f0[i], f1[j]> / sqrt(C)` for every source pixel `i` and target pixel `j`
//! (FlowFormer / RAFT). It is stored as one `h x w` cost map per source pixel,
//! `[B*h*w, 1, h, w]`. The lookup pyramid average-pools the target dimensions by 2 per level
//! (RAFT); level `l` is sampled around `coords / 2^l` on a `(2r+1) x (2r+1)` window with unit
//! spacing, bilinearly, with zeros outside the map (`grid_sample(align_corners=True)`).
//! Window entry `k = iy (2r+1) + ix` is the offset `(dx, dy) = (ix - r, iy - r)`.

use candle_core::{Result, Tensor};

/// 2x2 average pooling of `[B, C, h, w]` that drops a trailing odd row or column, as
/// `avg_pool2d(2)` does, but crops first. candle 0.11's `avg_pool2d` backward pass is
/// `upsample_nearest2d` of the output gradient, which on an odd side spreads it over the wrong
/// rows (a finite-difference check of the lookup had relative error 1.9); on even sides it is
/// exact. The forward values are identical.
pub(crate) fn avg_pool2x2(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (he, we) = (h & !1, w & !1);
    if he == h && we == w {
        return x.avg_pool2d(2);
    }
    x.narrow(2, 0, he)?.narrow(3, 0, we)?.avg_pool2d(2)
}

/// All-pairs correlation: `f0` is `[B, C, h, w]`, `f1` `[B, C, h1, w1]`; returns
/// `[B*h*w, 1, h1, w1]`.
pub(crate) fn all_pairs_correlation(f0: &Tensor, f1: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = f0.dims4()?;
    let (_, _, h1, w1) = f1.dims4()?;
    // The 1/sqrt(C) scale is applied to the small factor, not to the h w x h1 w1 product.
    let a = (f0.reshape((b, c, h * w))?.transpose(1, 2)? / (c as f64).sqrt())?;
    let bm = f1.reshape((b, c, h1 * w1))?.contiguous()?;
    a.matmul(&bm)?.reshape((b * h * w, 1, h1, w1))
}

/// The correlation pyramid for the local lookup.
#[derive(Clone, Debug)]
pub(crate) struct CorrPyramid {
    /// Level `l`: `[N, h_l * w_l]` with its size.
    levels: Vec<(Tensor, usize, usize)>,
}

impl CorrPyramid {
    /// `corr` is `[N, 1, h, w]`; `levels` levels, each 2x average-pooled from the previous one
    /// (a level stops the pyramid when a side would drop below 1). The reference for
    /// [`CorrPyramid::from_features`], which the network uses.
    #[cfg(test)]
    pub(crate) fn new(corr: &Tensor, levels: usize) -> Result<Self> {
        let (n, _, h, w) = corr.dims4()?;
        let mut out = vec![(corr.reshape((n, h * w))?, h, w)];
        let mut cur = corr.clone();
        let (mut hh, mut ww) = (h, w);
        for _ in 1..levels {
            if hh < 2 || ww < 2 {
                break;
            }
            cur = avg_pool2x2(&cur)?;
            hh /= 2;
            ww /= 2;
            out.push((cur.reshape((n, hh * ww))?, hh, ww));
        }
        Ok(Self { levels: out })
    }

    /// The same pyramid as [`CorrPyramid::new`] from the features: level `l > 0` is the
    /// correlation of `f0` with `f1` average-pooled `l` times by 2 (pooling the target side of
    /// the cost volume is linear, so it commutes with the product), which costs `4^-l` of the
    /// level-0 product instead of a pass over the whole volume. `corr` is level 0, as returned
    /// by [`all_pairs_correlation`].
    pub(crate) fn from_features(
        f0: &Tensor,
        f1: &Tensor,
        corr: &Tensor,
        levels: usize,
    ) -> Result<Self> {
        let (n, _, h, w) = corr.dims4()?;
        let mut out = vec![(corr.reshape((n, h * w))?, h, w)];
        let mut f = f1.clone();
        let (mut hh, mut ww) = (h, w);
        for _ in 1..levels {
            if hh < 2 || ww < 2 {
                break;
            }
            f = avg_pool2x2(&f)?;
            hh /= 2;
            ww /= 2;
            out.push((
                all_pairs_correlation(f0, &f)?.reshape((n, hh * ww))?,
                hh,
                ww,
            ));
        }
        Ok(Self { levels: out })
    }

    /// Number of levels actually built.
    #[cfg(test)]
    pub(crate) fn num_levels(&self) -> usize {
        self.levels.len()
    }

    /// Samples the `(2r+1)^2` window of every level around `coords` (`N` points `(x, y)` in
    /// level-0 pixels, row-major `[x0, y0, x1, y1, ...]`, one per cost map). Returns
    /// `[N, L (2r+1)^2]` (levels concatenated in order); missing levels are zero-filled.
    ///
    /// The window offsets are integers, so all its samples share one pair of bilinear weights:
    /// the `(2r+2)^2` integer neighbourhood is gathered once (zero outside the map) and the window
    /// is the weighted sum of its four shifted `(2r+1)^2` sub-blocks.
    pub(crate) fn lookup(&self, coords: &[f32], radius: usize, levels: usize) -> Result<Tensor> {
        let maps: Vec<&Tensor> = self.levels.iter().map(|l| &l.0).collect();
        if super::kernels::inference_only(&maps) {
            return self.lookup_direct(coords, radius, levels);
        }
        self.lookup_composed(coords, radius, levels)
    }

    /// [`CorrPyramid::lookup`] computed by the direct kernel (inference).
    fn lookup_direct(&self, coords: &[f32], radius: usize, levels: usize) -> Result<Tensor> {
        let side = 2 * radius + 1;
        let n = coords.len() / 2;
        let stride = levels * side * side;
        let mut out = vec![0f32; n * stride];
        for (l, (map, h, w)) in self.levels.iter().take(levels).enumerate() {
            let map = map.contiguous()?;
            let (storage, layout) = map.storage_and_layout();
            let candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) = &*storage else {
                candle_core::bail!("lookup: the cost maps must be f32 on the CPU");
            };
            let Some((a, b)) = layout.contiguous_offsets() else {
                candle_core::bail!("lookup: the cost maps must be contiguous");
            };
            let scale = 1.0 / (1u32 << l) as f32;
            super::kernels::lookup_level(
                &v[a..b],
                *h,
                *w,
                coords,
                scale,
                radius,
                &mut out,
                stride,
                l * side * side,
            );
        }
        Tensor::from_vec(out, (n, stride), self.levels[0].0.device())
    }

    /// [`CorrPyramid::lookup`] as candle operations (differentiable).
    fn lookup_composed(&self, coords: &[f32], radius: usize, levels: usize) -> Result<Tensor> {
        let side = 2 * radius + 1;
        let s2 = side + 1;
        let mut parts = Vec::with_capacity(levels);
        let n = coords.len() / 2;
        for l in 0..levels {
            let Some((map, h, w)) = self.levels.get(l) else {
                let dev = self.levels[0].0.device();
                parts.push(Tensor::zeros(
                    (n, side * side),
                    self.levels[0].0.dtype(),
                    dev,
                )?);
                continue;
            };
            let (h, w) = (*h as i64, *w as i64);
            let scale = 1.0 / (1u32 << l) as f32;
            let mut idx = Vec::with_capacity(n * s2 * s2);
            let mut valid = Vec::with_capacity(n * s2 * s2);
            let mut wts = Vec::with_capacity(n * 4);
            for p in 0..n {
                let x = coords[2 * p] * scale;
                let y = coords[2 * p + 1] * scale;
                let finite = x.is_finite() && y.is_finite();
                let (x0, y0) = if finite {
                    (x.floor(), y.floor())
                } else {
                    (-1e6, -1e6)
                };
                let (fx, fy) = if finite { (x - x0, y - y0) } else { (0.0, 0.0) };
                wts.extend_from_slice(&[
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ]);
                let (bx, by) = (x0 as i64 - radius as i64, y0 as i64 - radius as i64);
                for iy in 0..s2 as i64 {
                    let yi = by + iy;
                    for ix in 0..s2 as i64 {
                        let xi = bx + ix;
                        if xi >= 0 && yi >= 0 && xi < w && yi < h {
                            idx.push((yi * w + xi) as u32);
                            valid.push(1.0f32);
                        } else {
                            idx.push(0);
                            valid.push(0.0);
                        }
                    }
                }
            }
            let dev = map.device();
            let idx = Tensor::from_vec(idx, (n, s2 * s2), dev)?;
            let valid = Tensor::from_vec(valid, (n, s2, s2), dev)?.to_dtype(map.dtype())?;
            let wts = Tensor::from_vec(wts, (n, 4, 1), dev)?.to_dtype(map.dtype())?;
            let patch = (map.gather(&idx, 1)?.reshape((n, s2, s2))? * valid)?;
            let mut acc: Option<Tensor> = None;
            for (k, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                let term = patch
                    .narrow(1, dy, side)?
                    .narrow(2, dx, side)?
                    .broadcast_mul(&wts.narrow(1, k, 1)?)?;
                acc = Some(match acc {
                    None => term,
                    Some(a) => (a + term)?,
                });
            }
            match acc {
                Some(a) => parts.push(a.reshape((n, side * side))?),
                None => candle_core::bail!("unreachable: no bilinear terms"),
            }
        }
        Tensor::cat(&parts, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn correlation_matches_naive_loop() {
        let dev = Device::Cpu;
        let (b, c, h, w) = (2, 5, 3, 4);
        let f0 = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let f1 = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let corr = all_pairs_correlation(&f0, &f1).unwrap();
        assert_eq!(corr.dims(), &[b * h * w, 1, h, w]);
        let corr = corr.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let a = f0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let bb = f1.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let at = |t: &[f32], bi: usize, ci: usize, y: usize, x: usize| {
            t[((bi * c + ci) * h + y) * w + x]
        };
        for bi in 0..b {
            for y0 in 0..h {
                for x0 in 0..w {
                    for y1 in 0..h {
                        for x1 in 0..w {
                            let mut s = 0.0f32;
                            for ci in 0..c {
                                s += at(&a, bi, ci, y0, x0) * at(&bb, bi, ci, y1, x1);
                            }
                            s /= (c as f32).sqrt();
                            let i = ((bi * h + y0) * w + x0) * h * w + y1 * w + x1;
                            assert!((corr[i] - s).abs() < 1e-5, "{} vs {s}", corr[i]);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn lookup_interpolates_and_zero_pads() {
        let dev = Device::Cpu;
        // One cost map 3x4 with value = 10 y + x.
        let vals: Vec<f32> = (0..12).map(|i| (10 * (i / 4) + i % 4) as f32).collect();
        let corr = Tensor::from_vec(vals, (1, 1, 3, 4), &dev).unwrap();
        let pyr = CorrPyramid::new(&corr, 1).unwrap();
        let out = pyr
            .lookup(&[1.25, 0.5], 1, 1)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        // Offsets (dx, dy) in row-major order over dy then dx.
        let f = |x: f32, y: f32| -> f32 {
            // bilinear of 10 y + x inside the map, zero outside
            let (x0, y0) = (x.floor(), y.floor());
            let mut s = 0.0;
            for (xi, yi, wgt) in [
                (x0, y0, (1.0 - (x - x0)) * (1.0 - (y - y0))),
                (x0 + 1.0, y0, (x - x0) * (1.0 - (y - y0))),
                (x0, y0 + 1.0, (1.0 - (x - x0)) * (y - y0)),
                (x0 + 1.0, y0 + 1.0, (x - x0) * (y - y0)),
            ] {
                if (0.0..=3.0).contains(&xi) && (0.0..=2.0).contains(&yi) {
                    s += wgt * (10.0 * yi + xi);
                }
            }
            s
        };
        let mut k = 0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                let e = f(1.25 + dx as f32, 0.5 + dy as f32);
                assert!((out[0][k] - e).abs() < 1e-5, "k={k}: {} vs {e}", out[0][k]);
                k += 1;
            }
        }
        // Centre value: 10 * 0.5 + 1.25.
        assert!((out[0][4] - 6.25).abs() < 1e-5);
    }

    #[test]
    fn direct_lookup_matches_the_composed_operations() {
        let dev = Device::Cpu;
        let (n, h, w) = (40, 9, 11);
        let corr = Tensor::randn(0f32, 1.0, (n, 1, h, w), &dev).unwrap();
        let pyr = CorrPyramid::new(&corr, 3).unwrap();
        // Points inside, on the border, far outside and non-finite.
        let mut coords = Vec::new();
        for p in 0..n {
            let t = p as f32;
            coords.push(-3.0 + 0.37 * t);
            coords.push(-2.0 + 0.29 * t);
        }
        coords[0] = f32::NAN;
        coords[3] = 1e6;
        for radius in [0, 1, 3] {
            for levels in [1, 2, 4] {
                let a = pyr.lookup_direct(&coords, radius, levels).unwrap();
                let b = pyr.lookup_composed(&coords, radius, levels).unwrap();
                assert_eq!(a.dims(), b.dims());
                let d = crate::flow::nn::max_abs_diff(&a, &b);
                assert!(d < 1e-5, "radius {radius}, levels {levels}: {d}");
            }
        }
    }

    #[test]
    fn pyramid_from_features_equals_the_pooled_volume() {
        let dev = Device::Cpu;
        // Odd sides: pooling drops the last row/column at every level, in both constructions.
        let (b, c, h, w) = (2, 6, 9, 7);
        let f0 = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let f1 = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).unwrap();
        let corr = all_pairs_correlation(&f0, &f1).unwrap();
        let a = CorrPyramid::new(&corr, 4).unwrap();
        let f = CorrPyramid::from_features(&f0, &f1, &corr, 4).unwrap();
        assert_eq!(a.num_levels(), 3);
        assert_eq!(f.num_levels(), a.num_levels());
        for ((x, xh, xw), (y, yh, yw)) in a.levels.iter().zip(&f.levels) {
            assert_eq!((xh, xw), (yh, yw));
            let d = crate::flow::nn::max_abs_diff(x, y);
            assert!(d < 1e-5, "level {xh}x{xw}: {d}");
        }
    }

    /// `sum(R * lookup)` of the pyramid built from features `f0`, `f1` (f64), for a fixed
    /// random weighting `R` and fixed coordinates.
    fn lookup_objective(f0: &Tensor, f1: &Tensor, coords: &[f32], r: &Tensor) -> Tensor {
        let corr = all_pairs_correlation(f0, f1).unwrap();
        let pyr = CorrPyramid::from_features(f0, f1, &corr, 3).unwrap();
        let out = pyr.lookup(coords, 2, 3).unwrap();
        (out * r).unwrap().sum_all().unwrap()
    }

    /// The analytic gradient of the lookup through the correlation pyramid with respect to
    /// both frames' features equals central finite differences (f64), on even and odd sides
    /// (candle 0.11's `avg_pool2d` backward is wrong on odd sides; `avg_pool2x2` crops first).
    #[test]
    fn lookup_gradient_matches_finite_differences_on_odd_and_even_sides() {
        use candle_core::Var;
        let dev = Device::Cpu;
        for (h, w) in [(6, 4), (5, 4), (5, 7), (4, 3)] {
            let c = 3;
            let f0 =
                Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, c, h, w), &dev).unwrap()).unwrap();
            let f1 =
                Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, c, h, w), &dev).unwrap()).unwrap();
            let n = h * w;
            let coords: Vec<f32> = (0..n)
                .flat_map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    [
                        x + 0.3 + 0.1 * (i % 3) as f32,
                        y - 0.4 + 0.2 * (i % 2) as f32,
                    ]
                })
                .collect();
            let r = Tensor::randn(0f64, 1.0, (n, 3 * 25), &dev).unwrap();
            let obj = lookup_objective(f0.as_tensor(), f1.as_tensor(), &coords, &r);
            let grads = obj.backward().unwrap();
            for (name, var, other) in [("f0", &f0, &f1), ("f1", &f1, &f0)] {
                let rel = crate::flow::grad_check::max_relative_error(var, &grads, 1, |t| {
                    let o = if name == "f0" {
                        lookup_objective(t, other.as_tensor(), &coords, &r)
                    } else {
                        lookup_objective(other.as_tensor(), t, &coords, &r)
                    };
                    o.to_scalar::<f64>().unwrap()
                });
                assert!(rel < 1e-6, "{h}x{w} d/d{name}: relative error {rel:.3e}");
            }
        }
    }

    #[test]
    fn pyramid_levels_are_average_pooled() {
        let dev = Device::Cpu;
        let corr = Tensor::randn(0f32, 1.0, (3, 1, 8, 6), &dev).unwrap();
        let pyr = CorrPyramid::new(&corr, 3).unwrap();
        assert_eq!(pyr.num_levels(), 3);
        // At level 1, integer position (1, 1) is the mean of the 2x2 block at (2..4, 2..4).
        let out = pyr.lookup(&[2.0, 2.0, 0.0, 0.0, 0.0, 0.0], 0, 2).unwrap();
        let v = out.to_vec2::<f32>().unwrap();
        let m = corr
            .get(0)
            .unwrap()
            .get(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let mean = (m[2][2] + m[2][3] + m[3][2] + m[3][3]) / 4.0;
        assert!((v[0][1] - mean).abs() < 1e-5);
        assert!((v[0][0] - m[2][2]).abs() < 1e-6);
    }
}
