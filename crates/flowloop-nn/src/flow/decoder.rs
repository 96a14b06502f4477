//! The iterative decoder (FlowFormer's memory decoder with paper A's attention).
//!
//! Per iteration, with target coordinates `x1` (level-0 grid, detached as in RAFT):
//! 1. local cost: the `(2r+1)^2` window of every pyramid level around `x1`;
//! 2. flow token: a 1x1 MLP of the local cost, plus the sine encoding of `x1`;
//! 3. memory attention: the token attends (cross-GSA) to the pixel's latent cost memory, first
//!    refined by LSA over its `rows x cols` grid (the refinement does not depend on the
//!    iteration, so it runs once);
//! 4. motion encoder on `[attention output, local cost]` and the current flow;
//! 5. optional global motion aggregation (GMA) over the context;
//! 6. recurrent update of the hidden state, `delta = FlowHead(h)`, `x1 += delta`;
//! 7. convex x8 upsampling: every full-resolution pixel is a softmax-weighted combination of the
//!    3x3 low-resolution neighbours of its cell (`0.25 * MaskHead(h)` gives the 9 x 64 logits;
//!    the flow is edge-replicated at the border, where RAFT pads with zeros).

use super::corr::CorrPyramid;
use super::encoder::{Gsa, Lsa};
use super::nn::{
    Conv, LayerNorm, Linear, Mlp, from_tokens, gelu, sine_position_encoding, softmax, to_tokens,
};
use super::{Activation, DecoderConfig, FlowConfig, GruKind};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use candle_nn::ops::sigmoid;

/// Paper A's decoder attention over the cost memory.
#[derive(Clone, Debug)]
struct MemoryAttention {
    lsa_norm: LayerNorm,
    lsa: Lsa,
    kv_norm: LayerNorm,
    gsa: Gsa,
    q_norm: LayerNorm,
    mlp_norm: LayerNorm,
    mlp: Mlp,
    grid: [usize; 2],
}

impl MemoryAttention {
    fn new(
        vb: VarBuilder,
        d: &DecoderConfig,
        mem_dim: usize,
        mem_heads: usize,
        act: Activation,
    ) -> Result<Self> {
        Ok(Self {
            lsa_norm: LayerNorm::new(vb.pp("lsa_norm"), mem_dim)?,
            lsa: Lsa::new(
                vb.pp("lsa"),
                mem_dim,
                mem_heads,
                (d.memory_window[0], d.memory_window[1]),
            )?,
            kv_norm: LayerNorm::new(vb.pp("kv_norm"), mem_dim)?,
            gsa: Gsa::new(vb.pp("gsa"), d.query_dim, mem_dim, d.heads, d.memory_sr)?,
            q_norm: LayerNorm::new(vb.pp("q_norm"), d.query_dim)?,
            mlp_norm: LayerNorm::new(vb.pp("mlp_norm"), d.query_dim)?,
            mlp: Mlp::new(vb.pp("mlp"), d.query_dim, 2 * d.query_dim, act)?,
            grid: d.memory_grid,
        })
    }

    /// Keys and values of the memory `[N, K, D]` (computed once per pair).
    fn prepare(&self, memory: &Tensor) -> Result<(Tensor, Tensor)> {
        let [gh, gw] = self.grid;
        let m = (memory + self.lsa.forward(&self.lsa_norm.forward(memory)?, gh, gw)?)?;
        self.gsa.keys_values(&self.kv_norm.forward(&m)?, gh, gw)
    }

    /// One query token per pixel `[N, 1, Dq]` to `[N, 1, Dq]`.
    fn forward(&self, query: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let x = (query + self.gsa.attend(&self.q_norm.forward(query)?, k, v)?)?;
        &x + self.mlp.forward(&self.mlp_norm.forward(&x)?)?
    }
}

/// Motion encoder on the cost features and the current flow.
#[derive(Clone, Debug)]
struct MotionEncoder {
    corr: Vec<Conv>,
    flow: Vec<Conv>,
    out: Conv,
}

impl MotionEncoder {
    fn new(vb: VarBuilder, d: &DecoderConfig, corr_in: usize) -> Result<Self> {
        let mut corr = Vec::new();
        let mut c_in = corr_in;
        for (i, &ch) in d.motion_corr.iter().enumerate() {
            let k = if i == 0 { 1 } else { 3 };
            corr.push(Conv::new(vb.pp(format!("convc.{i}")), c_in, ch, k, 1)?);
            c_in = ch;
        }
        let c_corr = c_in;
        let mut flow = Vec::new();
        let mut f_in = 2;
        for (i, &ch) in d.motion_flow.iter().enumerate() {
            let k = if i == 0 { 7 } else { 3 };
            flow.push(Conv::new(vb.pp(format!("convf.{i}")), f_in, ch, k, 1)?);
            f_in = ch;
        }
        Ok(Self {
            corr,
            flow,
            out: Conv::new(
                vb.pp("conv"),
                c_corr + f_in,
                d.motion_dim - 2,
                d.motion_kernel,
                1,
            )?,
        })
    }

    fn forward(&self, corr: &Tensor, flow: &Tensor) -> Result<Tensor> {
        let mut c = corr.clone();
        for conv in &self.corr {
            c = conv.forward(&c)?.relu()?;
        }
        let mut f = flow.clone();
        for conv in &self.flow {
            f = conv.forward(&f)?.relu()?;
        }
        let o = self.out.forward(&Tensor::cat(&[c, f], 1)?)?.relu()?;
        Tensor::cat(&[&o, flow], 1)
    }
}

/// GMA: attention over the context (computed once), applied to the motion features.
#[derive(Clone, Debug)]
struct Gma {
    to_qk: Linear,
    to_v: Linear,
    gamma: Tensor,
    dim: usize,
}

impl Gma {
    fn new(vb: VarBuilder, ctx_dim: usize, motion_dim: usize) -> Result<Self> {
        Ok(Self {
            to_qk: Linear::default_init(vb.pp("to_qk"), ctx_dim, 2 * ctx_dim)?,
            to_v: Linear::default_init(vb.pp("to_v"), motion_dim, motion_dim)?,
            gamma: vb.get_with_hints(1, "gamma", candle_nn::Init::Const(0.0))?,
            dim: ctx_dim,
        })
    }

    /// `[B, HW, HW]` attention weights from the context input `[B, C, h, w]`.
    fn attention(&self, inp: &Tensor) -> Result<Tensor> {
        let qk = self.to_qk.forward(&to_tokens(inp)?)?;
        let q = qk.narrow(2, 0, self.dim)?;
        let k = qk.narrow(2, self.dim, self.dim)?;
        let s = (q.matmul(&k.transpose(1, 2)?)? / (self.dim as f64).sqrt())?;
        softmax(&s, 2)
    }

    fn forward(&self, attn: &Tensor, motion: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = motion.dims4()?;
        let v = self.to_v.forward(&to_tokens(motion)?)?;
        let agg = from_tokens(&attn.matmul(&v)?, h, w)?;
        motion + agg.broadcast_mul(&self.gamma.reshape((1, 1, 1, 1))?)?
    }
}

/// A convolutional GRU with `kh x kw` kernels (`zr` computes both gates).
#[derive(Clone, Debug)]
struct ConvGru {
    zr: Conv,
    q: Conv,
    hidden: usize,
}

impl ConvGru {
    fn new(
        vb: VarBuilder,
        hidden: usize,
        input: usize,
        k_gates: (usize, usize),
        k_q: (usize, usize),
    ) -> Result<Self> {
        let c = hidden + input;
        Ok(Self {
            zr: Conv::full(
                vb.pp("convzr"),
                c,
                2 * hidden,
                k_gates,
                1,
                (k_gates.0 / 2, k_gates.1 / 2),
                true,
            )?,
            q: Conv::full(
                vb.pp("convq"),
                c,
                hidden,
                k_q,
                1,
                (k_q.0 / 2, k_q.1 / 2),
                true,
            )?,
            hidden,
        })
    }

    fn forward(&self, h: &Tensor, x: &Tensor) -> Result<Tensor> {
        let hx = Tensor::cat(&[h, x], 1)?;
        let zr = sigmoid(&self.zr.forward(&hx)?)?;
        let z = zr.narrow(1, 0, self.hidden)?;
        let r = zr.narrow(1, self.hidden, self.hidden)?;
        let q = self.q.forward(&Tensor::cat(&[&(&r * h)?, x], 1)?)?.tanh()?;
        // h' = (1 - z) h + z q = h + z (q - h)
        h + (z * (q - h)?)?
    }
}

#[derive(Clone, Debug)]
enum Gru {
    Single(ConvGru),
    Sep(ConvGru, ConvGru),
}

impl Gru {
    fn new(vb: VarBuilder, kind: GruKind, hidden: usize, input: usize) -> Result<Self> {
        Ok(match kind {
            GruKind::SepConv => Self::Sep(
                ConvGru::new(vb.pp("horizontal"), hidden, input, (1, 5), (1, 5))?,
                ConvGru::new(vb.pp("vertical"), hidden, input, (5, 1), (5, 1))?,
            ),
            GruKind::Conv3 => Self::Single(ConvGru::new(vb, hidden, input, (3, 3), (3, 3))?),
            GruKind::Light => Self::Single(ConvGru::new(vb, hidden, input, (1, 1), (3, 3))?),
        })
    }

    fn forward(&self, h: &Tensor, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Single(g) => g.forward(h, x),
            Self::Sep(a, b) => b.forward(&a.forward(h, x)?, x),
        }
    }
}

/// What one decoder run returns.
#[derive(Clone, Debug)]
pub(crate) struct DecoderOutput {
    /// Upsampled flow `[B, 2, 8h, 8w]` per iteration (only the last one unless all were asked for).
    pub(crate) predictions: Vec<Tensor>,
    /// Final 1/8-resolution flow `[B, 2, h, w]` in 1/8-grid pixels.
    pub(crate) flow_low: Tensor,
}

/// The iterative decoder.
#[derive(Clone, Debug)]
pub(crate) struct Decoder {
    token1: Conv,
    token2: Conv,
    memory_attn: MemoryAttention,
    motion: MotionEncoder,
    gma: Option<Gma>,
    gru: Gru,
    flow1: Conv,
    flow2: Conv,
    mask1: Conv,
    mask2: Conv,
    radius: usize,
    levels: usize,
    query_dim: usize,
}

impl Decoder {
    pub(crate) fn new(vb: VarBuilder, cfg: &FlowConfig) -> Result<Self> {
        let d = &cfg.decoder;
        let lookup = cfg.lookup_channels();
        let gru_in = d.input_dim + d.motion_dim * if d.gma { 2 } else { 1 };
        Ok(Self {
            token1: Conv::new(vb.pp("flow_token.0"), lookup, d.query_dim, 1, 1)?,
            token2: Conv::new(vb.pp("flow_token.1"), d.query_dim, d.query_dim, 1, 1)?,
            memory_attn: MemoryAttention::new(
                vb.pp("memory_attn"),
                d,
                cfg.cost.token_dim,
                cfg.cost.heads,
                cfg.activation,
            )?,
            motion: MotionEncoder::new(vb.pp("update.encoder"), d, d.query_dim + lookup)?,
            gma: if d.gma {
                Some(Gma::new(vb.pp("update.gma"), d.input_dim, d.motion_dim)?)
            } else {
                None
            },
            gru: Gru::new(vb.pp("update.gru"), d.gru, d.hidden_dim, gru_in)?,
            flow1: Conv::new(
                vb.pp("update.flow_head.0"),
                d.hidden_dim,
                d.flow_head_dim,
                3,
                1,
            )?,
            flow2: Conv::new(vb.pp("update.flow_head.1"), d.flow_head_dim, 2, 3, 1)?,
            mask1: Conv::new(vb.pp("update.mask.0"), d.hidden_dim, d.mask_dim, 3, 1)?,
            mask2: Conv::new(vb.pp("update.mask.1"), d.mask_dim, 64 * 9, 1, 1)?,
            radius: d.radius,
            levels: d.corr_levels,
            query_dim: d.query_dim,
        })
    }

    /// Runs `iters` iterations. `pyramid` is the lookup pyramid of the `[B*h*w, 1, h, w]` cost
    /// volume (with at least the decoder's levels), `memory` the `[B*h*w, K, D]` cost memory,
    /// `net`/`inp` the `[B, *, h, w]` hidden state and context input.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        &self,
        pyramid: &CorrPyramid,
        memory: &Tensor,
        net: &Tensor,
        inp: &Tensor,
        b: usize,
        h: usize,
        w: usize,
        iters: usize,
        all_predictions: bool,
    ) -> Result<DecoderOutput> {
        let dev = memory.device();
        let (mk, mv) = self.memory_attn.prepare(memory)?;
        let gma_attn = match &self.gma {
            Some(g) => Some(g.attention(inp)?),
            None => None,
        };
        let n = b * h * w;
        let mut grid = Vec::with_capacity(n * 2);
        for _ in 0..b {
            for y in 0..h {
                for x in 0..w {
                    grid.push(x as f32);
                    grid.push(y as f32);
                }
            }
        }
        // coords1 on the host (N x 2), and the flow as a tensor for the gradient path.
        let mut coords1 = grid.clone();
        let mut flow = Tensor::zeros((b, 2, h, w), memory.dtype(), dev)?;
        let mut net = net.clone();
        let mut predictions = Vec::new();
        for it in 0..iters {
            let flow_in = flow.detach();
            let local = pyramid.lookup(&coords1, self.radius, self.levels)?;
            let local = local
                .reshape((b, h * w, ()))?
                .transpose(1, 2)?
                .contiguous()?;
            let local = local.reshape((b, (), h, w))?;
            let tok = self.token2.forward(&gelu(&self.token1.forward(&local)?)?)?;
            let pos = Tensor::from_vec(coords1.clone(), (n, 2), dev)?;
            let pe = sine_position_encoding(&pos, self.query_dim)?.to_dtype(tok.dtype())?;
            let q = (to_tokens(&tok)?.reshape((n, 1, self.query_dim))? + pe.unsqueeze(1)?)?;
            let ctx = self.memory_attn.forward(&q, &mk, &mv)?;
            let ctx = from_tokens(&ctx.reshape((b, h * w, self.query_dim))?, h, w)?;
            let motion = self
                .motion
                .forward(&Tensor::cat(&[&ctx, &local], 1)?, &flow_in)?;
            let x = match (&self.gma, &gma_attn) {
                (Some(g), Some(a)) => {
                    let glob = g.forward(a, &motion)?;
                    Tensor::cat(&[inp, &motion, &glob], 1)?
                }
                _ => Tensor::cat(&[inp, &motion], 1)?,
            };
            net = self.gru.forward(&net, &x)?;
            let delta = self.flow2.forward(&self.flow1.forward(&net)?.relu()?)?;
            flow = (flow_in + delta)?;
            let last = it + 1 == iters;
            if all_predictions || last {
                let mask = (self.mask2.forward(&self.mask1.forward(&net)?.relu()?)? * 0.25)?;
                predictions.push(convex_upsample(&flow, &mask)?);
            }
            if !last {
                let fv = flow
                    .permute((0, 2, 3, 1))?
                    .flatten_all()?
                    .to_vec1::<f32>()?;
                for (c, (g, f)) in coords1.iter_mut().zip(grid.iter().zip(fv.iter())) {
                    *c = g + f;
                }
            }
        }
        Ok(DecoderOutput {
            predictions,
            flow_low: flow,
        })
    }
}

/// Convex x8 upsampling of `flow` `[B, 2, h, w]` with `mask` `[B, 9*64, h, w]` (RAFT).
///
/// Mask channel `k * 64 + s` is the logit of neighbour `k = 3 dy + dx` for sub-pixel
/// `s = 8 sy + sx`; the softmax over the nine neighbours and the weighted sum are unrolled over
/// `k` on contiguous `[B, 64, h w]` slices (element-wise work only: candle's reductions over a
/// middle axis are several times slower).
///
/// In inference (see [`super::kernels::inference_only`]) a direct loop computes the same.
pub(crate) fn convex_upsample(flow: &Tensor, mask: &Tensor) -> Result<Tensor> {
    if super::kernels::inference_only(&[flow, mask]) {
        return super::kernels::convex_upsample(flow, mask);
    }
    convex_upsample_composed(flow, mask)
}

/// [`convex_upsample`] as candle operations (differentiable).
pub(crate) fn convex_upsample_composed(flow: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, _, h, w) = flow.dims4()?;
    let hw = h * w;
    let m = mask.reshape((b, 9, 64, hw))?;
    let logits = (0..9)
        .map(|k| m.narrow(1, k, 1))
        .collect::<Result<Vec<_>>>()?;
    // The softmax does not depend on a common shift: the max is only for range (no gradient).
    let mut mx = logits[0].clone();
    for l in &logits[1..] {
        mx = mx.maximum(l)?;
    }
    let mx = mx.detach();
    let f8 = (flow * 8.0)?;
    // Edge replication (RAFT's `unfold` pads with zeros, which pulls border pixels towards zero
    // flow until the mask learns to avoid the padding; at the small sizes the tiny preset runs
    // at, half of the cells touch the border).
    let fp = f8.pad_with_same(2, 1, 1)?.pad_with_same(3, 1, 1)?;
    let mut num: Option<Tensor> = None;
    let mut den: Option<Tensor> = None;
    for (k, logit) in logits.iter().enumerate() {
        let (dy, dx) = (k / 3, k % 3);
        let e = logit.broadcast_sub(&mx)?.exp()?; // [B, 1, 64, hw]
        let nb = fp
            .narrow(2, dy, h)?
            .narrow(3, dx, w)?
            .contiguous()?
            .reshape((b, 2, 1, hw))?;
        let t = e.broadcast_mul(&nb)?; // [B, 2, 64, hw]
        num = Some(match num {
            None => t,
            Some(a) => (a + t)?,
        });
        den = Some(match den {
            None => e,
            Some(a) => (a + e)?,
        });
    }
    let (Some(num), Some(den)) = (num, den) else {
        candle_core::bail!("unreachable: nine neighbours");
    };
    let up = num.broadcast_div(&den)?; // [B, 2, 64, hw]
    up.reshape((b, 2, 8, 8, h, w))?
        .permute((0, 1, 4, 2, 5, 3))?
        .contiguous()?
        .reshape((b, 2, 8 * h, 8 * w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The differentiable convex upsampling has the gradient of central finite differences
    /// (f64) with respect to both the flow and the mask logits.
    #[test]
    fn convex_upsampling_gradient_matches_finite_differences() {
        use candle_core::Var;
        let dev = Device::Cpu;
        let (h, w) = (3, 2);
        let flow =
            Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 2, h, w), &dev).unwrap()).unwrap();
        let mask =
            Var::from_tensor(&Tensor::randn(0f64, 1.0, (1, 576, h, w), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f64, 1.0, (1, 2, 8 * h, 8 * w), &dev).unwrap();
        let obj = |f: &Tensor, m: &Tensor| {
            (convex_upsample_composed(f, m).unwrap() * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let grads = (convex_upsample_composed(flow.as_tensor(), mask.as_tensor()).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (is_flow, var) in [(true, &flow), (false, &mask)] {
            // Every flow entry; every 7th mask logit (576 x 6 of them).
            let stride = if is_flow { 1 } else { 7 };
            let rel = crate::flow::grad_check::max_relative_error(var, &grads, stride, |t| {
                if is_flow {
                    obj(t, mask.as_tensor())
                } else {
                    obj(flow.as_tensor(), t)
                }
            });
            assert!(rel < 1e-6, "flow={is_flow}: relative error {rel:.3e}");
        }
    }

    #[test]
    fn convex_upsampling_of_constant_flow_is_constant() {
        let dev = Device::Cpu;
        let flow = Tensor::ones((1, 2, 3, 4), DType::F32, &dev).unwrap();
        let mask = Tensor::randn(0f32, 1.0, (1, 576, 3, 4), &dev).unwrap();
        let up = convex_upsample(&flow, &mask).unwrap();
        assert_eq!(up.dims(), &[1, 2, 24, 32]);
        // With edge replication every neighbour is 8 (the flow in full-resolution pixels), so
        // every convex combination is 8, borders included.
        for c in 0..2 {
            let v = up.get(0).unwrap().get(c).unwrap().to_vec2::<f32>().unwrap();
            for row in &v {
                for &x in row {
                    assert!((x - 8.0).abs() < 1e-5, "{x}");
                }
            }
        }
    }

    /// Random flow and logits (large ones included) against a per-pixel loop of RAFT's formula
    /// with edge replication.
    #[test]
    fn convex_upsampling_matches_a_naive_loop() {
        let dev = Device::Cpu;
        let (b, h, w) = (2, 3, 5);
        let flow = Tensor::randn(0f32, 2.0, (b, 2, h, w), &dev).unwrap();
        let mask = Tensor::randn(0f32, 30.0, (b, 576, h, w), &dev).unwrap();
        let up = convex_upsample(&flow, &mask).unwrap();
        assert_eq!(up.dims(), &[b, 2, 8 * h, 8 * w]);
        let fl: Vec<f32> = flow.flatten_all().unwrap().to_vec1().unwrap();
        let ml: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
        let ul: Vec<f32> = up.flatten_all().unwrap().to_vec1().unwrap();
        let fv = |bi: usize, c: usize, y: i64, x: i64| {
            let (y, x) = (
                y.clamp(0, h as i64 - 1) as usize,
                x.clamp(0, w as i64 - 1) as usize,
            );
            8.0 * f64::from(fl[((bi * 2 + c) * h + y) * w + x])
        };
        let mut worst = 0.0f64;
        for bi in 0..b {
            for y in 0..h {
                for x in 0..w {
                    for s in 0..64 {
                        let lg: Vec<f64> = (0..9)
                            .map(|k| f64::from(ml[((bi * 576 + k * 64 + s) * h + y) * w + x]))
                            .collect();
                        let mx = lg.iter().copied().fold(f64::MIN, f64::max);
                        let e: Vec<f64> = lg.iter().map(|l| (l - mx).exp()).collect();
                        let z: f64 = e.iter().sum();
                        for c in 0..2 {
                            let want: f64 = (0..9)
                                .map(|k| {
                                    let (dy, dx) = ((k / 3) as i64 - 1, (k % 3) as i64 - 1);
                                    e[k] / z * fv(bi, c, y as i64 + dy, x as i64 + dx)
                                })
                                .sum();
                            let (yy, xx) = (8 * y + s / 8, 8 * x + s % 8);
                            let got = f64::from(ul[((bi * 2 + c) * 8 * h + yy) * 8 * w + xx]);
                            worst = worst.max((got - want).abs());
                        }
                    }
                }
            }
        }
        assert!(worst < 1e-4, "{worst}");
    }

    #[test]
    fn convex_upsampling_with_centre_mask_repeats_the_cell() {
        let dev = Device::Cpu;
        let flow = Tensor::randn(0f32, 1.0, (1, 2, 2, 2), &dev).unwrap();
        // Large logit on neighbour 4 (the centre) for every sub-pixel.
        let mut m = vec![0f32; 576 * 4];
        for s in 0..64 {
            for p in 0..4 {
                m[(4 * 64 + s) * 4 + p] = 50.0;
            }
        }
        let mask = Tensor::from_vec(m, (1, 576, 2, 2), &dev).unwrap();
        let up = convex_upsample(&flow, &mask).unwrap();
        let u = up.get(0).unwrap().to_vec3::<f32>().unwrap();
        for (c, uc) in u.iter().enumerate() {
            let ff = flow.get(0).unwrap().get(c).unwrap();
            let ff = ff.to_vec2::<f32>().unwrap();
            for (y, row) in uc.iter().enumerate() {
                for (x, &val) in row.iter().enumerate() {
                    assert!((val - 8.0 * ff[y / 8][x / 8]).abs() < 1e-4);
                }
            }
        }
    }
}
