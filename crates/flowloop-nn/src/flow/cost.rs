//! Latent cost encoding: FlowFormer's cost memory with paper A's attention.
//!
//! Each source pixel's `h x w` cost map is cut into `p x p` patches (zero-padded to a multiple of
//! `p`) and embedded as tokens: stride-2 kernel-6 convolutions (or a linear projection of the
//! patch), a sine encoding of the patch centre, a two-layer FFN over `[features, encoding]` and
//! LayerNorm (the FFN's first layer is split into its feature and position parts, so the position
//! part is computed once per grid). Paper A then
//! runs locally-grouped self-attention (LSA) over the patch grid and summarises it into `K`
//! learned latent tokens with a cross global sub-sampled attention (the latents are the queries,
//! keys/values come from a `sr x sr`-strided convolution of the patch grid). Encoder layers follow:
//! self-attention among the `K` tokens of a pixel, then "vertical" Twins attention (LSA + GSA)
//! across source pixels for each latent index. A residual connects the encoder's input to its
//! output. The result is the cost memory `[B*h*w, K, D]`.

use super::encoder::{AttnKind, BlockCfg, Gsa, TwinsBlock};
use super::nn::{Conv, LayerNorm, Linear, Mlp, coords_grid, sine_position_encoding, to_tokens};
use super::{Activation, CostConfig};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Clone, Debug)]
struct CostPatchEmbed {
    /// FlowFormer's stride-2 convolutions (empty: a linear projection of each patch).
    convs: Vec<Conv>,
    /// Patch features to tokens: the first FFN layer's feature part (with the convolutions) or
    /// the whole linear patch projection (without them).
    proj: Linear,
    /// The first FFN layer's position part (its input is the fixed sine encoding, so it is
    /// computed once per grid and broadcast).
    pe_proj: Linear,
    ffn: Linear,
    norm: LayerNorm,
    patch: usize,
    pe_dim: usize,
}

impl CostPatchEmbed {
    fn new(vb: VarBuilder, c: &CostConfig) -> Result<Self> {
        let mut convs = Vec::new();
        let d = c.token_dim;
        let proj = if c.patch_convs.is_empty() {
            Linear::default_init(vb.pp("proj"), c.patch * c.patch, d)?
        } else {
            let mut c_in = 1;
            for (i, &ch) in c.patch_convs.iter().enumerate() {
                convs.push(Conv::full(
                    vb.pp(format!("convs.{i}")),
                    c_in,
                    ch,
                    (6, 6),
                    2,
                    (2, 2),
                    true,
                )?);
                c_in = ch;
            }
            Linear::default_init(vb.pp("proj"), c_in, d)?
        };
        Ok(Self {
            convs,
            proj,
            pe_proj: Linear::with_init(
                vb.pp("pe_proj"),
                c.pe_dim,
                d,
                false,
                candle_nn::Init::Uniform {
                    lo: -1.0 / (c.pe_dim as f64).sqrt(),
                    up: 1.0 / (c.pe_dim as f64).sqrt(),
                },
            )?,
            ffn: Linear::default_init(vb.pp("ffn"), d, d)?,
            norm: LayerNorm::new(vb.pp("norm"), d)?,
            patch: c.patch,
            pe_dim: c.pe_dim,
        })
    }

    /// Cost maps `[N, 1, H, W]` to tokens `[N, ph*pw, D]` and the patch grid `(ph, pw)`:
    /// `LN(FFN2(ReLU(W_f f + W_pe PE(centre) + b)))` with `f` the patch features.
    fn forward(&self, cost: &Tensor) -> Result<(Tensor, usize, usize)> {
        let (n, _, h, w) = cost.dims4()?;
        let p = self.patch;
        let (hp, wp) = (h.div_ceil(p) * p, w.div_ceil(p) * p);
        let x = if (hp, wp) != (h, w) {
            cost.pad_with_zeros(2, 0, hp - h)?
                .pad_with_zeros(3, 0, wp - w)?
        } else {
            cost.clone()
        };
        let (ph, pw) = (hp / p, wp / p);
        let feats = if self.convs.is_empty() {
            // [N, 1, ph p, pw p] -> [N ph pw, p p]
            x.reshape((n, ph, p, pw, p))?
                .permute((0, 1, 3, 2, 4))?
                .contiguous()?
                .reshape((n, ph * pw, p * p))?
        } else {
            let mut x = x;
            for (i, conv) in self.convs.iter().enumerate() {
                x = conv.forward(&x)?;
                if i + 1 < self.convs.len() {
                    x = x.relu()?;
                }
            }
            to_tokens(&x)?
        };
        let centres = ((coords_grid(ph, pw, cost.device())? * p as f64)? + (p as f64 / 2.0))?;
        let pe = sine_position_encoding(&centres, self.pe_dim)?.to_dtype(feats.dtype())?;
        let pe = self.pe_proj.forward(&pe)?.unsqueeze(0)?;
        let t = self.proj.forward(&feats)?.broadcast_add(&pe)?.relu()?;
        Ok((self.norm.forward(&self.ffn.forward(&t)?)?, ph, pw))
    }
}

/// One encoder layer over the latent tokens.
#[derive(Clone, Debug)]
struct CostLayer {
    latent: TwinsBlock,
    vert_local: TwinsBlock,
    vert_global: TwinsBlock,
}

impl CostLayer {
    fn new(vb: VarBuilder, c: &CostConfig, act: Activation) -> Result<Self> {
        let b = BlockCfg {
            dim: c.token_dim,
            heads: c.heads,
            mlp_ratio: c.mlp_ratio,
            act,
        };
        Ok(Self {
            latent: TwinsBlock::new(vb.pp("latent"), b, AttnKind::Global(1))?,
            vert_local: TwinsBlock::new(vb.pp("vertical.0"), b, AttnKind::Local(c.vert_window))?,
            vert_global: TwinsBlock::new(vb.pp("vertical.1"), b, AttnKind::Global(c.vert_sr))?,
        })
    }

    /// `z` is `[B*h*w, K, D]`.
    fn forward(&self, z: &Tensor, b: usize, h: usize, w: usize) -> Result<Tensor> {
        let (_, k, d) = z.dims3()?;
        let z = self.latent.forward(z, 1, k)?;
        let v = z
            .reshape((b, h * w, k, d))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * k, h * w, d))?;
        let v = self.vert_local.forward(&v, h, w)?;
        let v = self.vert_global.forward(&v, h, w)?;
        v.reshape((b, k, h * w, d))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * h * w, k, d))
    }
}

/// Cost volume to cost memory.
#[derive(Clone, Debug)]
pub(crate) struct LatentCostEncoder {
    embed: CostPatchEmbed,
    patch_block: TwinsBlock,
    latents: Tensor,
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    cross: Gsa,
    norm_mlp: LayerNorm,
    mlp: Mlp,
    layers: Vec<CostLayer>,
}

impl LatentCostEncoder {
    pub(crate) fn new(vb: VarBuilder, c: &CostConfig, act: Activation) -> Result<Self> {
        let d = c.token_dim;
        let patch = BlockCfg {
            dim: d,
            heads: c.heads,
            mlp_ratio: c.patch_mlp_ratio,
            act,
        };
        Ok(Self {
            embed: CostPatchEmbed::new(vb.pp("patch_embed"), c)?,
            patch_block: TwinsBlock::new(vb.pp("patch_lsa"), patch, AttnKind::Local(c.lsa_window))?,
            latents: vb.get_with_hints(
                (c.latent_tokens, d),
                "latent_tokens",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )?,
            norm_q: LayerNorm::new(vb.pp("cross.norm_q"), d)?,
            norm_kv: LayerNorm::new(vb.pp("cross.norm_kv"), d)?,
            cross: Gsa::new(vb.pp("cross.attn"), d, d, c.heads, c.gsa_sr)?,
            norm_mlp: LayerNorm::new(vb.pp("cross.norm_mlp"), d)?,
            mlp: Mlp::new(vb.pp("cross.mlp"), d, d * c.mlp_ratio, act)?,
            layers: (0..c.encoder_depth)
                .map(|i| CostLayer::new(vb.pp(format!("layers.{i}")), c, act))
                .collect::<Result<Vec<_>>>()?,
        })
    }

    /// `cost` is `[B*h*w, 1, h, w]`; returns the memory `[B*h*w, K, D]`.
    pub(crate) fn forward(&self, cost: &Tensor, b: usize, h: usize, w: usize) -> Result<Tensor> {
        let z = self.per_pixel(cost)?;
        let mut m = z.clone();
        for layer in &self.layers {
            m = layer.forward(&m, b, h, w)?;
        }
        if self.layers.is_empty() { Ok(m) } else { m + z }
    }

    /// Patch embedding, LSA over the patches and the latent summary of `[N, 1, h, w]` cost
    /// maps: `[N, K, D]`.
    fn per_pixel(&self, cost: &Tensor) -> Result<Tensor> {
        let (tokens, ph, pw) = self.embed.forward(cost)?;
        let tokens = self.patch_block.forward(&tokens, ph, pw)?;
        let n = tokens.dim(0)?;
        let (k, d) = self.latents.dims2()?;
        let q = self
            .latents
            .unsqueeze(0)?
            .broadcast_as((n, k, d))?
            .contiguous()?;
        let (kk, vv) = self
            .cross
            .keys_values(&self.norm_kv.forward(&tokens)?, ph, pw)?;
        let z = (&q + self.cross.attend(&self.norm_q.forward(&q)?, &kk, &vv)?)?;
        &z + self.mlp.forward(&self.norm_mlp.forward(&z)?)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::{FlowConfig, ParamStore};
    use candle_core::Device;

    #[test]
    fn memory_has_k_tokens_per_pixel_for_both_presets() {
        let dev = Device::Cpu;
        for cfg in [FlowConfig::tiny(), FlowConfig::paper()] {
            let ps = ParamStore::new(1, &dev);
            let enc = LatentCostEncoder::new(ps.var_builder(), &cfg.cost, cfg.activation).unwrap();
            let (b, h, w) = (1, 5, 6);
            let cost = Tensor::randn(0f32, 1.0, (b * h * w, 1, h, w), &dev).unwrap();
            let m = enc.forward(&cost, b, h, w).unwrap();
            assert_eq!(
                m.dims(),
                &[b * h * w, cfg.cost.latent_tokens, cfg.cost.token_dim]
            );
            let (t, ph, pw) = enc.embed.forward(&cost).unwrap();
            // 5x6 padded to 8x8, one patch.
            assert_eq!((ph, pw), (1, 1));
            assert_eq!(t.dims(), &[b * h * w, 1, cfg.cost.token_dim]);
        }
    }
}
