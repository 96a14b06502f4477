//! Transformer building blocks of the place-recognition networks.
//!
//! The same shapes as the flow backbone's Twins-SVT blocks (pre-norm `x += Attn(LN(x));
//! x += MLP(LN(x))`, attention either locally grouped in windows (LSA) or global with
//! sub-sampled keys (GSA)). Layer norm, attention, the token reshapes and the softmax are the
//! backbone's own (`crate::flow::nn`); they keep the autograd graph whenever gradients are
//! tracked (candle's fused kernels have no backward pass).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Softmax over the last dimension, differentiable when gradients are tracked.
pub(crate) fn softmax_last(x: &Tensor) -> Result<Tensor> {
    crate::flow::nn::softmax(x, x.rank().saturating_sub(1))
}

/// A `k x k` convolution with stride `k` and no padding (a patch embedding or a key
/// sub-sampling), PyTorch's default initialisation.
pub(crate) fn patchify(vb: VarBuilder, c_in: usize, c_out: usize, k: usize) -> Result<Conv> {
    Conv::full(vb, c_in, c_out, (k, k), k, (0, 0), true)
}

/// Attention of a block: windows (LSA) or sub-sampled global keys (GSA).
#[derive(Clone, Debug)]
enum Attn {
    /// Locally grouped: full attention inside `window x window` tiles.
    Local {
        qkv: Linear,
        proj: Linear,
        window: usize,
    },
    /// Global: keys and values from an `sr x sr` strided convolution of the map.
    Global {
        q: Linear,
        kv: Linear,
        proj: Linear,
        reduce: Option<(Conv, LayerNorm)>,
        sr: usize,
    },
}

/// A pre-norm transformer block with LSA or GSA attention.
#[derive(Clone, Debug)]
pub(crate) struct Block {
    norm1: LayerNorm,
    attn: Attn,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl Block {
    /// `local`: LSA with `window`; otherwise GSA with sub-sampling `sr` (1 = full attention).
    pub(crate) fn new(
        vb: VarBuilder,
        dim: usize,
        heads: usize,
        mlp_ratio: usize,
        local: bool,
        window: usize,
        sr: usize,
    ) -> Result<Self> {
        let a = vb.pp("attn");
        let attn = if local {
            Attn::Local {
                qkv: Linear::new(a.pp("qkv"), dim, 3 * dim, true)?,
                proj: Linear::new(a.pp("proj"), dim, dim, true)?,
                window,
            }
        } else {
            Attn::Global {
                q: Linear::new(a.pp("q"), dim, dim, true)?,
                kv: Linear::new(a.pp("kv"), dim, 2 * dim, true)?,
                proj: Linear::new(a.pp("proj"), dim, dim, true)?,
                reduce: if sr > 1 {
                    Some((
                        patchify(a.pp("sr"), dim, dim, sr)?,
                        LayerNorm::new(a.pp("norm"), dim)?,
                    ))
                } else {
                    None
                },
                sr,
            }
        };
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), dim)?,
            attn,
            norm2: LayerNorm::new(vb.pp("norm2"), dim)?,
            fc1: Linear::new(vb.pp("mlp.fc1"), dim, dim * mlp_ratio, true)?,
            fc2: Linear::new(vb.pp("mlp.fc2"), dim * mlp_ratio, dim, true)?,
            heads,
        })
    }

    fn attend(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        match &self.attn {
            Attn::Local { qkv, proj, window } => {
                let (wh, ww) = ((*window).min(h), (*window).min(w));
                if !h.is_multiple_of(wh) || !w.is_multiple_of(ww) {
                    candle_core::bail!("LSA: map {h}x{w} is not a multiple of window {wh}x{ww}");
                }
                let (nh, nw) = (h / wh, w / ww);
                let win = x
                    .reshape((b, nh, wh, nw, ww, c))?
                    .permute((0, 1, 3, 2, 4, 5))?
                    .contiguous()?
                    .reshape((b * nh * nw, wh * ww, c))?;
                let t = qkv.forward(&win)?;
                let o = attention(
                    &t.narrow(2, 0, c)?,
                    &t.narrow(2, c, c)?,
                    &t.narrow(2, 2 * c, c)?,
                    self.heads,
                )?;
                let o = o
                    .reshape((b, nh, nw, wh, ww, c))?
                    .permute((0, 1, 3, 2, 4, 5))?
                    .contiguous()?
                    .reshape((b, n, c))?;
                proj.forward(&o)
            }
            Attn::Global {
                q,
                kv,
                proj,
                reduce,
                sr,
            } => {
                let src = match reduce {
                    Some((conv, norm)) if h.is_multiple_of(*sr) && w.is_multiple_of(*sr) => {
                        norm.forward(&to_tokens(&conv.forward(&from_tokens(x, h, w)?)?)?)?
                    }
                    _ => x.clone(),
                };
                let kvt = kv.forward(&src)?;
                let o = attention(
                    &q.forward(x)?,
                    &kvt.narrow(2, 0, c)?,
                    &kvt.narrow(2, c, c)?,
                    self.heads,
                )?;
                proj.forward(&o)
            }
        }
    }

    /// `x` is `[B, h*w, C]`.
    pub(crate) fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let a = self.attend(&self.norm1.forward(x)?, h, w)?;
        let x = (x + a)?;
        let m = self
            .fc2
            .forward(&self.fc1.forward(&self.norm2.forward(&x)?)?.gelu()?)?;
        x + m
    }
}

/// Separable linear resampling, shared with the flow backbone (area average when shrinking,
/// bilinear with half-pixel centres when growing; differentiable).
pub(crate) use crate::flow::nn::{
    Conv, LayerNorm, Linear, attention, from_tokens, resample2d, to_tokens,
};
