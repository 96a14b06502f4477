//! Twins-SVT encoder (Chu et al., "Twins: Revisiting the Design of Spatial Attention"), as
//! FlowFormer uses it: the first stages of Twins-SVT, giving 1/8-resolution features.
//!
//! A stage embeds `patch x patch` patches (convolution with kernel = stride = `patch`, then
//! LayerNorm) and runs pre-norm transformer blocks `x += Attn(LN(x)); x += MLP(LN(x))` whose
//! attention alternates between
//! - **LSA**, locally-grouped self-attention: full attention inside non-overlapping
//!   `ws x ws` windows (the map is zero-padded to a multiple of `ws`), cost `O(N ws^2 d)`;
//! - **GSA**, global sub-sampled attention: every token attends to keys/values from a
//!   `sr x sr`-strided convolution of the map (then LayerNorm), cost `O(N^2 d / sr^2)`.
//!
//! A depth-wise 3x3 convolution with a residual (the positional encoding generator, PEG) follows
//! the first block of each stage.

use super::nn::{
    Conv, LayerNorm, Linear, Mlp, attention, depthwise3x3, from_tokens, to_tokens, window_merge,
    window_partition,
};
use super::{Activation, StageConfig};
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Locally-grouped self-attention in `wh x ww` windows.
#[derive(Clone, Debug)]
pub(crate) struct Lsa {
    qkv: Linear,
    proj: Linear,
    heads: usize,
    window: (usize, usize),
}

impl Lsa {
    pub(crate) fn new(
        vb: VarBuilder,
        dim: usize,
        heads: usize,
        window: (usize, usize),
    ) -> Result<Self> {
        Ok(Self {
            qkv: Linear::new(vb.pp("qkv"), dim, 3 * dim, true)?,
            proj: Linear::new(vb.pp("proj"), dim, dim, true)?,
            heads,
            window,
        })
    }

    /// `x` is `[B, h*w, C]`.
    pub(crate) fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        debug_assert_eq!(n, h * w);
        let (wh, ww) = (self.window.0.min(h), self.window.1.min(w));
        if (wh, ww) == (h, w) {
            // One window covers the map: plain self-attention, no partition copies.
            let qkv = self.qkv.forward(x)?;
            let o = attention(
                &qkv.narrow(2, 0, c)?,
                &qkv.narrow(2, c, c)?,
                &qkv.narrow(2, 2 * c, c)?,
                self.heads,
            )?;
            return self.proj.forward(&o);
        }
        let (win, padded) = window_partition(&x.reshape((b, h, w, c))?, wh, ww)?;
        let qkv = self.qkv.forward(&win)?;
        let q = qkv.narrow(2, 0, c)?;
        let k = qkv.narrow(2, c, c)?;
        let v = qkv.narrow(2, 2 * c, c)?;
        let o = attention(&q, &k, &v, self.heads)?;
        let o = window_merge(&o, b, (h, w), padded, wh, ww)?.reshape((b, n, c))?;
        self.proj.forward(&o)
    }
}

/// Spatial reduction of keys and values: a `sr x sr` strided convolution and LayerNorm.
#[derive(Clone, Debug)]
pub(crate) struct Reduce {
    conv: Conv,
    norm: LayerNorm,
    sr: usize,
}

impl Reduce {
    pub(crate) fn new(vb: VarBuilder, dim: usize, sr: usize) -> Result<Self> {
        Ok(Self {
            conv: Conv::full(vb.pp("sr"), dim, dim, (sr, sr), sr, (0, 0), true)?,
            norm: LayerNorm::new(vb.pp("norm"), dim)?,
            sr,
        })
    }

    /// Tokens `[B, h*w, C]` to reduced tokens `[B, ceil(h/sr)*ceil(w/sr), C]` (the map is
    /// zero-padded up to a multiple of `sr`).
    pub(crate) fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let m = from_tokens(x, h, w)?;
        let (hp, wp) = (h.div_ceil(self.sr) * self.sr, w.div_ceil(self.sr) * self.sr);
        let m = if (hp, wp) != (h, w) {
            m.pad_with_zeros(2, 0, hp - h)?
                .pad_with_zeros(3, 0, wp - w)?
        } else {
            m
        };
        self.norm.forward(&to_tokens(&self.conv.forward(&m)?)?)
    }
}

/// Global sub-sampled attention; with a separate query input it is the cross-GSA of paper A
/// (learned queries summarising a token map).
#[derive(Clone, Debug)]
pub(crate) struct Gsa {
    q: Linear,
    kv: Linear,
    proj: Linear,
    reduce: Option<Reduce>,
    heads: usize,
    dim: usize,
}

impl Gsa {
    /// Queries of `q_dim`, keys/values from tokens of `kv_dim`, attention width `q_dim`.
    pub(crate) fn new(
        vb: VarBuilder,
        q_dim: usize,
        kv_dim: usize,
        heads: usize,
        sr: usize,
    ) -> Result<Self> {
        Ok(Self {
            q: Linear::new(vb.pp("q"), q_dim, q_dim, true)?,
            kv: Linear::new(vb.pp("kv"), kv_dim, 2 * q_dim, true)?,
            proj: Linear::new(vb.pp("proj"), q_dim, q_dim, true)?,
            reduce: if sr > 1 {
                Some(Reduce::new(vb, kv_dim, sr)?)
            } else {
                None
            },
            heads,
            dim: q_dim,
        })
    }

    /// Keys and values `[B, Nk, q_dim]` from tokens `[B, h*w, kv_dim]`.
    pub(crate) fn keys_values(&self, x: &Tensor, h: usize, w: usize) -> Result<(Tensor, Tensor)> {
        let src = match &self.reduce {
            Some(r) => r.forward(x, h, w)?,
            None => x.clone(),
        };
        let kv = self.kv.forward(&src)?;
        Ok((
            kv.narrow(2, 0, self.dim)?,
            kv.narrow(2, self.dim, self.dim)?,
        ))
    }

    /// Attention of queries `[B, Nq, q_dim]` to precomputed keys and values.
    pub(crate) fn attend(&self, queries: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let q = self.q.forward(queries)?;
        self.proj.forward(&attention(&q, k, v, self.heads)?)
    }

    /// Self-attention (queries = the tokens themselves), `x` is `[B, h*w, C]`.
    pub(crate) fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let (k, v) = self.keys_values(x, h, w)?;
        self.attend(x, &k, &v)
    }
}

#[derive(Clone, Debug)]
enum Attn {
    Local(Lsa),
    Global(Gsa),
}

/// Sizes of a transformer block.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BlockCfg {
    /// Token dimension.
    pub(crate) dim: usize,
    /// Attention heads.
    pub(crate) heads: usize,
    /// MLP hidden size / `dim` (0: no MLP).
    pub(crate) mlp_ratio: usize,
    /// MLP non-linearity.
    pub(crate) act: Activation,
}

/// The attention of a block.
#[derive(Clone, Copy, Debug)]
pub(crate) enum AttnKind {
    /// LSA in square windows of this size.
    Local(usize),
    /// GSA with this sub-sampling ratio (1: plain global attention).
    Global(usize),
}

/// A pre-norm transformer block with LSA or GSA.
#[derive(Clone, Debug)]
pub(crate) struct TwinsBlock {
    norm1: LayerNorm,
    attn: Attn,
    mlp: Option<(LayerNorm, Mlp)>,
}

impl TwinsBlock {
    pub(crate) fn new(vb: VarBuilder, c: BlockCfg, kind: AttnKind) -> Result<Self> {
        let attn = match kind {
            AttnKind::Local(win) => {
                Attn::Local(Lsa::new(vb.pp("attn"), c.dim, c.heads, (win, win))?)
            }
            AttnKind::Global(sr) => {
                Attn::Global(Gsa::new(vb.pp("attn"), c.dim, c.dim, c.heads, sr)?)
            }
        };
        let mlp = if c.mlp_ratio > 0 {
            Some((
                LayerNorm::new(vb.pp("norm2"), c.dim)?,
                Mlp::new(vb.pp("mlp"), c.dim, c.dim * c.mlp_ratio, c.act)?,
            ))
        } else {
            None
        };
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), c.dim)?,
            attn,
            mlp,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let n = self.norm1.forward(x)?;
        let a = match &self.attn {
            Attn::Local(l) => l.forward(&n, h, w)?,
            Attn::Global(g) => g.forward(&n, h, w)?,
        };
        let x = (x + a)?;
        match &self.mlp {
            Some((norm, mlp)) => &x + mlp.forward(&norm.forward(&x)?)?,
            None => Ok(x),
        }
    }
}

/// Depth-wise 3x3 convolution with a residual (Twins' PEG).
#[derive(Clone, Debug)]
struct PosConv {
    weight: Tensor,
    bias: Tensor,
}

impl PosConv {
    fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let bound = 1.0 / 3.0;
        Ok(Self {
            weight: vb.get_with_hints(
                (dim, 1, 3, 3),
                "weight",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        })
    }

    fn forward(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let m = from_tokens(x, h, w)?;
        let y = depthwise3x3(&m, &self.weight, &self.bias)?;
        x + to_tokens(&y)?
    }
}

#[derive(Clone, Debug)]
struct Stage {
    embed: Conv,
    embed_norm: LayerNorm,
    blocks: Vec<TwinsBlock>,
    pos: PosConv,
    patch: usize,
}

impl Stage {
    fn new(vb: VarBuilder, c_in: usize, s: &StageConfig, act: Activation) -> Result<Self> {
        let c = BlockCfg {
            dim: s.dim,
            heads: s.heads,
            mlp_ratio: s.mlp_ratio,
            act,
        };
        let blocks = (0..s.depth)
            .map(|i| {
                let kind = if i % 2 == 0 {
                    AttnKind::Local(s.window)
                } else {
                    AttnKind::Global(s.sr)
                };
                TwinsBlock::new(vb.pp(format!("blocks.{i}")), c, kind)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed: Conv::full(
                vb.pp("patch_embed.proj"),
                c_in,
                s.dim,
                (s.patch, s.patch),
                s.patch,
                (0, 0),
                true,
            )?,
            embed_norm: LayerNorm::new(vb.pp("patch_embed.norm"), s.dim)?,
            blocks,
            pos: PosConv::new(vb.pp("pos_block"), s.dim)?,
            patch: s.patch,
        })
    }

    /// `[B, C, H, W]` to `[B, dim, H/patch, W/patch]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, hh, ww) = x.dims4()?;
        let (h, w) = (hh / self.patch, ww / self.patch);
        let mut t = self
            .embed_norm
            .forward(&to_tokens(&self.embed.forward(x)?)?)?;
        for (i, blk) in self.blocks.iter().enumerate() {
            t = blk.forward(&t, h, w)?;
            if i == 0 {
                t = self.pos.forward(&t, h, w)?;
            }
        }
        from_tokens(&t, h, w)
    }
}

/// The Twins-SVT stages: images `[B, 3, H, W]` (H, W multiples of 8) to `[B, C, H/8, W/8]`.
#[derive(Clone, Debug)]
pub(crate) struct TwinsEncoder {
    stages: Vec<Stage>,
}

impl TwinsEncoder {
    pub(crate) fn new(vb: VarBuilder, stages: &[StageConfig], act: Activation) -> Result<Self> {
        let mut c_in = 3;
        let mut out = Vec::with_capacity(stages.len());
        for (i, s) in stages.iter().enumerate() {
            out.push(Stage::new(vb.pp(format!("stages.{i}")), c_in, s, act)?);
            c_in = s.dim;
        }
        Ok(Self { stages: out })
    }
}

impl Module for TwinsEncoder {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for s in &self.stages {
            x = s.forward(&x)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::{FlowConfig, ParamStore};
    use candle_core::{DType, Device};

    #[test]
    fn encoder_gives_one_eighth_resolution() {
        let dev = Device::Cpu;
        let cfg = FlowConfig::tiny();
        let ps = ParamStore::new(0, &dev);
        let enc = TwinsEncoder::new(ps.var_builder(), &cfg.encoder.stages, cfg.activation).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 48, 40), &dev).unwrap();
        let y = enc.forward(&x).unwrap();
        let last = cfg.encoder.stages[cfg.encoder.stages.len() - 1].dim;
        assert_eq!(y.dims(), &[2, last, 6, 5]);
        assert_eq!(y.dtype(), DType::F32);
    }

    #[test]
    fn blocks_keep_token_shapes_and_gsa_reduces_keys() {
        let dev = Device::Cpu;
        let ps = ParamStore::new(0, &dev);
        let vb = ps.var_builder();
        let x = Tensor::randn(0f32, 1.0, (2, 7 * 5, 8), &dev).unwrap();
        let c = BlockCfg {
            dim: 8,
            heads: 2,
            mlp_ratio: 2,
            act: Activation::Gelu,
        };
        let lsa = TwinsBlock::new(vb.pp("l"), c, AttnKind::Local(4)).unwrap();
        assert_eq!(lsa.forward(&x, 7, 5).unwrap().dims(), &[2, 35, 8]);
        let gsa = Gsa::new(vb.pp("g"), 8, 8, 2, 3).unwrap();
        let (k, v) = gsa.keys_values(&x, 7, 5).unwrap();
        // ceil(7/3) * ceil(5/3) = 3 * 2 reduced tokens.
        assert_eq!(k.dims(), &[2, 6, 8]);
        assert_eq!(v.dims(), &[2, 6, 8]);
        assert_eq!(gsa.forward(&x, 7, 5).unwrap().dims(), &[2, 35, 8]);
    }

    #[test]
    fn lsa_equals_full_attention_when_the_window_covers_the_map() {
        // With one window, LSA is plain self-attention over all tokens.
        let dev = Device::Cpu;
        let ps = ParamStore::new(3, &dev);
        let vb = ps.var_builder();
        let lsa = Lsa::new(vb.pp("a"), 8, 2, (4, 4)).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 16, 8), &dev).unwrap();
        let y = lsa.forward(&x, 4, 4).unwrap();
        let qkv = lsa.qkv.forward(&x).unwrap();
        let (q, k, v) = (
            qkv.narrow(2, 0, 8).unwrap(),
            qkv.narrow(2, 8, 8).unwrap(),
            qkv.narrow(2, 16, 8).unwrap(),
        );
        let full = lsa
            .proj
            .forward(&attention(&q, &k, &v, 2).unwrap())
            .unwrap();
        let d = (y - full).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }
}
