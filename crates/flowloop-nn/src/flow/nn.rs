//! Small building blocks shared by the flow network and the heads.
//!
//! Everything here keeps the autograd graph intact: candle's fused `softmax_last_dim` and
//! `layer_norm` kernels have no backward pass, so they are used only when neither the input nor
//! the parameters track gradients (inference with constant weights); otherwise the composite
//! (`softmax`, `layer_norm_slow`) versions run.

use super::Activation;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Transformer weight initialisation (truncated normal 0.02 in Twins / MixVPR; plain normal here).
pub(crate) const INIT_TRANSFORMER: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// Softmax over `dim`, keeping gradients when they are tracked.
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if !x.track_op() && dim + 1 == x.rank() && x.is_contiguous() {
        candle_nn::ops::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax(x, dim)
    }
}

/// GELU (tanh approximation, which candle differentiates).
pub(crate) fn gelu(x: &Tensor) -> Result<Tensor> {
    x.gelu()
}

/// Layer normalisation over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    /// A layer norm over `dim` features, `weight` initialised to 1 and `bias` to 0 (eps 1e-5).
    ///
    /// # Errors
    /// If `vb` holds a variable of another shape under `weight` or `bias`.
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps: 1e-5,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() || self.bias.track_op() || !x.is_contiguous() {
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps)
        } else {
            candle_nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps)
        }
    }
}

/// A linear layer `y = x W^T + b` over the last dimension.
#[derive(Clone, Debug)]
pub struct Linear {
    inner: candle_nn::Linear,
}

impl Linear {
    /// With transformer initialisation (normal 0.02, zero bias).
    ///
    /// # Errors
    /// If `vb` holds a parameter of another shape under `weight` or `bias`.
    pub fn new(vb: VarBuilder, d_in: usize, d_out: usize, bias: bool) -> Result<Self> {
        Self::with_init(vb, d_in, d_out, bias, INIT_TRANSFORMER)
    }

    /// With PyTorch's default initialisation (Kaiming uniform, a = sqrt(5)).
    pub(crate) fn default_init(vb: VarBuilder, d_in: usize, d_out: usize) -> Result<Self> {
        let bound = 1.0 / (d_in as f64).sqrt();
        let weight = vb.get_with_hints(
            (d_out, d_in),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = vb.get_with_hints(
            d_out,
            "bias",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            inner: candle_nn::Linear::new(weight, Some(bias)),
        })
    }

    pub(crate) fn with_init(
        vb: VarBuilder,
        d_in: usize,
        d_out: usize,
        bias: bool,
        init: Init,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((d_out, d_in), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(d_out, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self {
            inner: candle_nn::Linear::new(weight, bias),
        })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.inner.forward(x)
    }
}

/// A 2-D convolution with a `kh x kw` kernel, zero padding `(kh/2, kw/2)` unless given.
#[derive(Clone, Debug)]
pub struct Conv {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    pad: (usize, usize),
}

impl Conv {
    /// Square kernel `k`, stride `stride`, "same"-style padding `k/2` (PyTorch default init).
    pub(crate) fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
    ) -> Result<Self> {
        Self::full(vb, c_in, c_out, (k, k), stride, (k / 2, k / 2), true)
    }

    /// Square kernel with Kaiming-normal weights (fan-in, ReLU gain) and zero bias, as TartanVO
    /// initialises its pose network.
    pub(crate) fn kaiming(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, c_in, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias: Some(bias),
            stride,
            pad: (k / 2, k / 2),
        })
    }

    /// Every option: a `k.0 x k.1` kernel, `stride`, zero padding `pad` (rows, columns), an
    /// optional bias; PyTorch's default initialisation (uniform in `±1/sqrt(fan_in)`).
    ///
    /// # Errors
    /// If `vb` holds a parameter of another shape under `weight` or `bias`.
    pub fn full(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: (usize, usize),
        stride: usize,
        pad: (usize, usize),
        bias: bool,
    ) -> Result<Self> {
        let fan_in = (c_in * k.0 * k.1) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let weight = vb.get_with_hints(
            (c_out, c_in, k.0, k.1),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(
                c_out,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            stride,
            pad,
        })
    }
}

impl Module for Conv {
    /// Convolution as explicit matrix products (candle 0.11's CPU `conv2d` reaches a few
    /// GFLOP/s on these sizes, and its backward pass mishandles strided convolutions whose
    /// height and width leave different remainders):
    /// - kernel = stride, no padding: "patchify", one reshape/permute and one product;
    /// - otherwise im2col: the `kh * kw` shifted (and strided) views of the zero-padded input
    ///   are stacked to `[B, C_in kh kw, H_out W_out]` and multiplied by the weight matrix.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (c_out, c_in, kh, kw) = self.weight.dims4()?;
        let (b, _, h, w) = x.dims4()?;
        let s = self.stride.max(1);
        let (ph, pw) = self.pad;
        let wm = self.weight.reshape((c_out, c_in * kh * kw))?;
        // (A 1x1 convolution is a plain product below, without the two transposes.)
        if s > 1 && (ph, pw) == (0, 0) && (kh, kw) == (s, s) && h % kh == 0 && w % kw == 0 {
            let (oh, ow) = (h / kh, w / kw);
            let p = x
                .reshape(vec![b, c_in, oh, kh, ow, kw])?
                .permute(vec![0, 2, 4, 1, 3, 5])?
                .contiguous()?
                .reshape((b * oh * ow, c_in * kh * kw))?;
            let y = p.matmul(&wm.t()?)?;
            let y = match &self.bias {
                Some(bias) => y.broadcast_add(bias)?,
                None => y,
            };
            return y
                .reshape((b, oh * ow, c_out))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b, c_out, oh, ow));
        }
        let (hp, wp) = (h + 2 * ph, w + 2 * pw);
        if hp < kh || wp < kw {
            candle_core::bail!(
                "convolution input {h}x{w} (padded {hp}x{wp}) smaller than kernel {kh}x{kw}"
            );
        }
        let oh = (hp - kh) / s + 1;
        let ow = (wp - kw) / s + 1;
        if s == 1 && (kh, kw) != (1, 1) {
            return self.shifted_products(x, (oh, ow));
        }
        let cols = if (kh, kw, s, ph, pw) == (1, 1, 1, 0, 0) {
            x.reshape((b, c_in, h * w))?
        } else {
            // Pad, plus `s` extra rows/columns so that every strided view can be taken as a
            // contiguous run of `o * s` elements reshaped to `[o, s]`.
            let xp = x
                .pad_with_zeros(2, ph, ph + s)?
                .pad_with_zeros(3, pw, pw + s)?;
            let mut views = Vec::with_capacity(kh * kw);
            for dy in 0..kh {
                for dx in 0..kw {
                    let v = xp.narrow(2, dy, oh * s)?.narrow(3, dx, ow * s)?;
                    let v = if s > 1 {
                        v.reshape(vec![b, c_in, oh, s, ow * s])?
                            .narrow(3, 0, 1)?
                            .reshape(vec![b, c_in, oh, ow, s])?
                            .narrow(4, 0, 1)?
                            .reshape((b, c_in, oh, ow))?
                    } else {
                        v
                    };
                    views.push(v);
                }
            }
            Tensor::stack(&views, 2)?.reshape((b, c_in * kh * kw, oh * ow))?
        };
        let y = wm.broadcast_left(b)?.matmul(&cols)?;
        let y = match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1))?)?,
            None => y,
        };
        y.reshape((b, c_out, oh, ow))
    }
}

impl Conv {
    /// Stride-1 convolution without im2col: on the zero-padded input flattened per channel
    /// (`[B, C_in, Hp Wp]`), the inputs of kernel tap `(dy, dx)` for all outputs `(y, x)`,
    /// `x < Wp`, are the contiguous run starting at `dy Wp + dx`. Each tap is one product of
    /// the `[C_out, C_in]` tap weights with that strided view (no copy); the `Wp - W_out`
    /// wrapped-around columns are cropped at the end.
    fn shifted_products(&self, x: &Tensor, (oh, ow): (usize, usize)) -> Result<Tensor> {
        let (c_out, c_in, kh, kw) = self.weight.dims4()?;
        let (b, _, h, w) = x.dims4()?;
        let (ph, pw) = self.pad;
        // One extra zero row keeps the last tap's run inside the buffer.
        let xp = x.pad_with_zeros(2, ph, ph + 1)?.pad_with_zeros(3, pw, pw)?;
        let (rows, wp) = (h + 2 * ph + 1, w + 2 * pw);
        let flat = xp.reshape((b, c_in, rows * wp))?;
        let taps = self.weight.permute((2, 3, 0, 1))?.contiguous()?;
        let len = oh * wp;
        let mut acc: Option<Tensor> = None;
        for dy in 0..kh {
            for dx in 0..kw {
                let wk = taps.get(dy)?.get(dx)?; // [C_out, C_in]
                let xs = flat.narrow(2, dy * wp + dx, len)?;
                let y = wk.broadcast_left(b)?.matmul(&xs)?;
                acc = Some(match acc {
                    None => y,
                    Some(a) => (a + y)?,
                });
            }
        }
        let Some(y) = acc else {
            candle_core::bail!("convolution with an empty kernel");
        };
        let y = y.reshape((b, c_out, oh, wp))?.narrow(3, 0, ow)?;
        match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, c_out, 1, 1))?),
            None => y.contiguous(),
        }
    }
}

/// Two linear layers with a non-linearity in between (transformer feed-forward).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl Mlp {
    pub(crate) fn new(vb: VarBuilder, dim: usize, hidden: usize, act: Activation) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(vb.pp("fc1"), dim, hidden, true)?,
            fc2: Linear::new(vb.pp("fc2"), hidden, dim, true)?,
            act,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(x)?;
        let h = match self.act {
            Activation::Gelu => gelu(&h)?,
            Activation::Relu => h.relu()?,
        };
        self.fc2.forward(&h)
    }
}

/// Scaled dot-product attention with `heads` heads: `q` is `[B, Nq, C]`, `k` and `v` are
/// `[B, Nk, C]`; returns `[B, Nq, C]` (before the output projection).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, nq, c) = q.dims3()?;
    let nk = k.dim(1)?;
    let hd = c / heads;
    let scale = 1.0 / (hd as f64).sqrt();
    // The scale goes on the queries: fewer values than the scores whenever Nk > C / heads.
    let q = (q * scale)?;
    if heads == 1 {
        let s = q.matmul(&k.transpose(1, 2)?)?;
        let a = softmax(&s, 2)?;
        return a.matmul(&v.contiguous()?);
    }
    let split = |t: &Tensor, n: usize| -> Result<Tensor> {
        t.reshape((b, n, heads, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * heads, n, hd))
    };
    let (qh, kh, vh) = (split(&q, nq)?, split(k, nk)?, split(v, nk)?);
    let s = qh.matmul(&kh.transpose(1, 2)?)?;
    let a = softmax(&s, 2)?;
    a.matmul(&vh)?
        .reshape((b, heads, nq, hd))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, nq, c))
}

/// Largest absolute element-wise difference of two tensors of one shape (tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    a.sub(b)
        .and_then(|d| d.abs())
        .and_then(|d| d.max_all())
        .and_then(|d| d.to_scalar::<f32>())
        .unwrap_or(f32::INFINITY)
}

/// Splits `[B, H, W, C]` into non-overlapping `wh x ww` windows after zero-padding `H` and `W`
/// up to multiples of the window: returns `[B * nh * nw, wh * ww, C]` and the padded size.
pub(crate) fn window_partition(
    x: &Tensor,
    wh: usize,
    ww: usize,
) -> Result<(Tensor, (usize, usize))> {
    let (b, h, w, c) = x.dims4()?;
    let hp = h.div_ceil(wh) * wh;
    let wp = w.div_ceil(ww) * ww;
    let x = if hp != h || wp != w {
        x.pad_with_zeros(1, 0, hp - h)?
            .pad_with_zeros(2, 0, wp - w)?
    } else {
        x.clone()
    };
    let (nh, nw) = (hp / wh, wp / ww);
    let t = x
        .reshape((b, nh, wh, nw, ww, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((b * nh * nw, wh * ww, c))?;
    Ok((t, (hp, wp)))
}

/// Inverse of [`window_partition`]: `[B * nh * nw, wh * ww, C]` back to `[B, H, W, C]`
/// (cropping the padding).
pub(crate) fn window_merge(
    t: &Tensor,
    b: usize,
    (h, w): (usize, usize),
    (hp, wp): (usize, usize),
    wh: usize,
    ww: usize,
) -> Result<Tensor> {
    let c = t.dim(2)?;
    let (nh, nw) = (hp / wh, wp / ww);
    let x = t
        .reshape((b, nh, nw, wh, ww, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((b, hp, wp, c))?;
    if hp != h || wp != w {
        x.narrow(1, 0, h)?.narrow(2, 0, w)?.contiguous()
    } else {
        Ok(x)
    }
}

/// FlowFormer's `LinearPositionEmbeddingSine`: for coordinates `(x, y)` (last dimension 2),
/// `[sin(pi f x / 200), cos(pi f x / 200), sin(pi f y / 200), cos(pi f y / 200)]` with
/// `f = 0..dim/4`. Returns `[..., dim]`.
pub(crate) fn sine_position_encoding(coords: &Tensor, dim: usize) -> Result<Tensor> {
    let n4 = dim / 4;
    let dev = coords.device();
    let freqs: Vec<f32> = (0..n4)
        .map(|f| std::f32::consts::PI * f as f32 / 200.0)
        .collect();
    let freqs = Tensor::from_vec(freqs, n4, dev)?;
    let last = coords.rank() - 1;
    let x = coords.narrow(last, 0, 1)?.broadcast_mul(&freqs)?;
    let y = coords.narrow(last, 1, 1)?.broadcast_mul(&freqs)?;
    Tensor::cat(&[x.sin()?, x.cos()?, y.sin()?, y.cos()?], last)
}

/// Row-major `[n_out, n_in]` resampling weights along one axis: adaptive average pooling
/// (PyTorch's bin edges `floor(i n/m)`..`ceil((i+1) n/m)`) when shrinking, bilinear
/// interpolation with half-pixel centres (`align_corners = false`) when growing.
pub(crate) fn resample_weights(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0.0f32; n_out * n_in];
    if n_out <= n_in {
        for i in 0..n_out {
            let s = i * n_in / n_out;
            let e = ((i + 1) * n_in).div_ceil(n_out);
            let wgt = 1.0 / (e - s) as f32;
            for j in s..e {
                m[i * n_in + j] = wgt;
            }
        }
    } else {
        let scale = n_in as f64 / n_out as f64;
        for i in 0..n_out {
            let src = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
            let j0 = (src.floor() as usize).min(n_in - 1);
            let j1 = (j0 + 1).min(n_in - 1);
            let f = (src - j0 as f64) as f32;
            m[i * n_in + j0] += 1.0 - f;
            m[i * n_in + j1] += f;
        }
    }
    m
}

/// Resamples `[B, C, H, W]` to `[B, C, out_h, out_w]` by adaptive average pooling when
/// shrinking and bilinear interpolation (half-pixel centres) when growing, as two matrix
/// products (differentiable).
pub fn resample2d(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let dev = x.device();
    let mw = Tensor::from_vec(resample_weights(w, out_w), (out_w, w), dev)?.to_dtype(x.dtype())?;
    let mh = Tensor::from_vec(resample_weights(h, out_h), (out_h, h), dev)?.to_dtype(x.dtype())?;
    // [B*C*H, W] x [W, out_w]
    let y = x.reshape((b * c * h, w))?.matmul(&mw.t()?)?;
    // [B*C, H, out_w] -> [B*C, out_w, H] x [H, out_h] -> [B*C, out_w, out_h]
    let y = y
        .reshape((b * c, h, out_w))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b * c * out_w, h))?
        .matmul(&mh.t()?)?;
    y.reshape((b * c, out_w, out_h))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, c, out_h, out_w))
}

/// Depth-wise 3x3 convolution with zero padding: the 9 shifted views are stacked to
/// `[B*C, 9, H*W]` and each channel's `[1, 9]` kernel multiplies its own block (candle's grouped
/// convolution runs one convolution per channel). `x` is `[B, C, H, W]`, `w` is `[C, 1, 3, 3]`.
pub(crate) fn depthwise3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (bs, c, h, wd) = x.dims4()?;
    let xp = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut views = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            views.push(xp.narrow(2, dy, h)?.narrow(3, dx, wd)?);
        }
    }
    let cols = Tensor::stack(&views, 2)?.reshape((bs * c, 9, h * wd))?;
    let k = w
        .reshape((1, c, 1, 9))?
        .broadcast_as((bs, c, 1, 9))?
        .contiguous()?
        .reshape((bs * c, 1, 9))?;
    let y = k.matmul(&cols)?.reshape((bs, c, h, wd))?;
    y.broadcast_add(&b.reshape((1, c, 1, 1))?)
}

/// `[B, C, H, W]` to tokens `[B, H*W, C]`.
pub fn to_tokens(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h * w))?.transpose(1, 2)?.contiguous()
}

/// Tokens `[B, H*W, C]` to `[B, C, H, W]`.
pub fn from_tokens(t: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, _, c) = t.dims3()?;
    t.transpose(1, 2)?.contiguous()?.reshape((b, c, h, w))
}

/// The pixel grid `(x, y)` of `h x w` as `[h*w, 2]` (`x` first), `f32`.
pub(crate) fn coords_grid(h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(h * w * 2);
    for y in 0..h {
        for x in 0..w {
            v.push(x as f32);
            v.push(y as f32);
        }
    }
    Tensor::from_vec(v, (h * w, 2), dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_partition_merge_round_trip_with_padding() {
        let dev = Device::Cpu;
        for &(h, w, wh, ww) in &[(8usize, 8usize, 4usize, 4usize), (7, 5, 3, 2), (5, 9, 4, 4)] {
            let n = 2 * h * w * 3;
            let x = Tensor::arange(0f32, n as f32, &dev)
                .unwrap()
                .reshape((2, h, w, 3))
                .unwrap();
            let (t, padded) = window_partition(&x, wh, ww).unwrap();
            let (hp, wp) = padded;
            assert_eq!(hp % wh, 0);
            assert_eq!(wp % ww, 0);
            assert_eq!(t.dims(), &[2 * (hp / wh) * (wp / ww), wh * ww, 3]);
            // Window 0 of batch 0 holds the top-left block in row-major order.
            let t0 = t.get(0).unwrap().to_vec2::<f32>().unwrap();
            let x0 = x.get(0).unwrap();
            for (i, row) in t0.iter().enumerate() {
                let (yy, xx) = (i / ww, i % ww);
                let expect = if yy < h && xx < w {
                    x0.get(yy)
                        .unwrap()
                        .get(xx)
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                } else {
                    vec![0.0; 3]
                };
                assert_eq!(row, &expect);
            }
            let back = window_merge(&t, 2, (h, w), padded, wh, ww).unwrap();
            let d = (back - &x)
                .unwrap()
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert_eq!(d, 0.0);
        }
    }

    #[test]
    fn resample_weights_rows_sum_to_one_and_pool_exactly() {
        for &(a, b) in &[(40usize, 10usize), (15, 4), (3, 7), (5, 5)] {
            let m = resample_weights(a, b);
            for i in 0..b {
                let s: f32 = m[i * a..(i + 1) * a].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "{a}->{b} row {i} sums to {s}");
            }
        }
        // 4 -> 2 is a plain 2x average.
        assert_eq!(
            resample_weights(4, 2),
            vec![0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]
        );
        let dev = Device::Cpu;
        let x = Tensor::arange(0f32, 16.0, &dev)
            .unwrap()
            .reshape((1, 1, 4, 4))
            .unwrap();
        let y = resample2d(&x, 2, 2).unwrap();
        let p = x.avg_pool2d(2).unwrap();
        let d = (y - p).unwrap().abs().unwrap().sum_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn depthwise_matches_grouped_convolution() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 6), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 1, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 3, &dev).unwrap();
        let ours = depthwise3x3(&x, &w, &b).unwrap();
        let reference = x
            .conv2d(&w, 1, 1, 1, 3)
            .unwrap()
            .broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap())
            .unwrap();
        let d = crate::flow::nn::max_abs_diff(&ours, &reference);
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn im2col_convolution_equals_candle_convolution() {
        let dev = Device::Cpu;
        let ps = crate::flow::ParamStore::new(0, &dev);
        type Case = ((usize, usize), usize, (usize, usize), (usize, usize));
        let cases: [Case; 7] = [
            ((3, 3), 1, (1, 1), (7, 9)),
            ((3, 3), 2, (1, 1), (7, 10)),
            ((3, 3), 2, (1, 1), (6, 8)),
            ((7, 7), 1, (3, 3), (9, 8)),
            ((1, 1), 2, (0, 0), (5, 6)),
            ((6, 6), 2, (2, 2), (16, 8)),
            ((1, 5), 1, (0, 2), (4, 7)),
        ];
        for (i, (k, s, p, (h, w))) in cases.into_iter().enumerate() {
            let conv =
                Conv::full(ps.var_builder().pp(format!("c{i}")), 3, 4, k, s, p, true).unwrap();
            let x = Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap();
            let ours = conv.forward(&x).unwrap();
            let xp = x
                .pad_with_zeros(2, p.0, p.0)
                .unwrap()
                .pad_with_zeros(3, p.1, p.1)
                .unwrap();
            let reference = xp
                .conv2d(&conv.weight, 0, s, 1, 1)
                .unwrap()
                .broadcast_add(&conv.bias.as_ref().unwrap().reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(ours.dims(), reference.dims(), "case {i}");
            let d = (ours - reference)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap();
            assert!(d.to_scalar::<f32>().unwrap() < 1e-4, "case {i}");
        }
    }

    #[test]
    fn patchify_path_equals_candle_convolution() {
        let dev = Device::Cpu;
        let ps = crate::flow::ParamStore::new(0, &dev);
        let conv = Conv::full(ps.var_builder().pp("c"), 3, 5, (4, 4), 4, (0, 0), true).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 8, 12), &dev).unwrap();
        let ours = conv.forward(&x).unwrap();
        let reference = x
            .conv2d(&conv.weight, 0, 4, 1, 1)
            .unwrap()
            .broadcast_add(&conv.bias.as_ref().unwrap().reshape((1, 5, 1, 1)).unwrap())
            .unwrap();
        assert_eq!(ours.dims(), &[2, 5, 2, 3]);
        let d = (ours - reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn sine_encoding_matches_formula() {
        let dev = Device::Cpu;
        let c = Tensor::new(&[[3.0f32, 7.0]], &dev).unwrap();
        let pe = sine_position_encoding(&c, 8)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let f = std::f32::consts::PI / 200.0;
        let expect = [
            0.0,
            (3.0 * f).sin(),
            1.0,
            (3.0 * f).cos(),
            0.0,
            (7.0 * f).sin(),
            1.0,
            (7.0 * f).cos(),
        ];
        for (a, b) in pe[0].iter().zip(expect) {
            assert!((a - b).abs() < 1e-6);
        }
    }
}
