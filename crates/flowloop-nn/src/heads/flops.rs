//! Analytic floating-point operation count of one forward pass (for GFLOP/s figures).
//!
//! Counts `2 * multiply-adds` of every convolution, linear layer, attention product
//! (`Q K^T` and `A V`), the all-pairs correlation and the resampling matrices, at the sizes the
//! implementation really uses (windows padded to full size, keys of sub-sampled attention
//! rounded up). Element-wise work (norms, activations, softmax, lookups, upsampling) is not
//! counted, so the figures are a lower bound of the arithmetic done.

use super::ModelConfig;
use crate::flow::{FlowConfig, GruKind};

fn conv(out_pixels: usize, c_in: usize, c_out: usize, k: (usize, usize)) -> f64 {
    2.0 * (out_pixels * c_in * c_out * k.0 * k.1) as f64
}

fn linear(tokens: usize, d_in: usize, d_out: usize) -> f64 {
    2.0 * (tokens * d_in * d_out) as f64
}

fn attn(queries: usize, keys: usize, d: usize) -> f64 {
    // Q K^T and A V
    4.0 * (queries * keys * d) as f64
}

/// LSA block on a `h x w` grid with windows `(wh, ww)` (clamped to the grid), dim `d`, MLP `r`.
fn lsa_block(batch: usize, h: usize, w: usize, win: (usize, usize), d: usize, r: usize) -> f64 {
    let n = batch * h * w;
    let (wh, ww) = (win.0.min(h), win.1.min(w));
    let np = batch * h.div_ceil(wh) * wh * w.div_ceil(ww) * ww;
    linear(np, d, 3 * d) + attn(np, wh * ww, d) + linear(n, d, d) + 2.0 * linear(n, d, r * d)
    // (r = 0: no MLP)
}

/// GSA block (queries of `q_dim` from `nq` tokens, keys from a `h x w` grid of `kv_dim`).
#[allow(clippy::too_many_arguments)]
fn gsa(
    batch: usize,
    nq: usize,
    h: usize,
    w: usize,
    q_dim: usize,
    kv_dim: usize,
    sr: usize,
    mlp: Option<usize>,
) -> f64 {
    let (kh, kw) = if sr > 1 {
        (h.div_ceil(sr), w.div_ceil(sr))
    } else {
        (h, w)
    };
    let nk = kh * kw;
    let mut f = linear(batch * nq, q_dim, q_dim)
        + linear(batch * nk, kv_dim, 2 * q_dim)
        + batch as f64 * attn(nq, nk, q_dim)
        + linear(batch * nq, q_dim, q_dim);
    if sr > 1 {
        f += conv(batch * nk, kv_dim, kv_dim, (sr, sr));
    }
    if let Some(r) = mlp {
        f += 2.0 * linear(batch * nq, q_dim, r * q_dim);
    }
    f
}

fn encoder_flops(cfg: &FlowConfig, images: usize, h: usize, w: usize) -> f64 {
    let mut f = 0.0;
    let (mut hh, mut ww, mut c) = (h, w, 3);
    for s in &cfg.encoder.stages {
        hh /= s.patch;
        ww /= s.patch;
        let n = images * hh * ww;
        f += conv(n, c, s.dim, (s.patch, s.patch));
        for i in 0..s.depth {
            f += if i % 2 == 0 {
                lsa_block(images, hh, ww, (s.window, s.window), s.dim, s.mlp_ratio)
            } else {
                gsa(
                    images,
                    hh * ww,
                    hh,
                    ww,
                    s.dim,
                    s.dim,
                    s.sr,
                    Some(s.mlp_ratio),
                )
            };
        }
        f += conv(n, s.dim, 1, (3, 3)); // depth-wise PEG
        c = s.dim;
    }
    f
}

/// FLOPs of encoding `images` images of `h x w` as a second frame: the feature encoder, the
/// convertor and, with a shared encoder, the context projection (what a video stream saves per
/// pair by reusing the previous frame's encoding).
pub fn encoder_forward_flops(cfg: &FlowConfig, images: usize, h: usize, w: usize) -> f64 {
    let n8 = images * (h / 8) * (w / 8);
    let last = cfg.encoder.stages[cfg.encoder.stages.len() - 1].dim;
    let mut f = encoder_flops(cfg, images, h, w) + conv(n8, last, cfg.encoder.feature_dim, (1, 1));
    if !cfg.encoder.separate_context {
        f += conv(
            n8,
            last,
            cfg.decoder.hidden_dim + cfg.decoder.input_dim,
            (1, 1),
        );
    }
    f
}

/// FLOPs of one flow forward pass on `batch` pairs of `h x w` images with `iters` iterations
/// (upsampling mask only at the last one, as in inference).
pub fn flow_forward_flops(cfg: &FlowConfig, batch: usize, h: usize, w: usize, iters: usize) -> f64 {
    let (h8, w8) = (h / 8, w / 8);
    let n8 = batch * h8 * w8;
    let last = cfg.encoder.stages[cfg.encoder.stages.len() - 1].dim;
    let d = &cfg.decoder;
    let c = &cfg.cost;
    let ctx = d.hidden_dim + d.input_dim;
    // Encoder on both frames, convertor, context.
    let mut f = encoder_flops(cfg, 2 * batch, h, w);
    f += conv(2 * n8, last, cfg.encoder.feature_dim, (1, 1));
    f += if cfg.encoder.separate_context {
        encoder_flops(cfg, batch, h, w)
    } else {
        conv(2 * n8, last, ctx, (1, 1))
    };
    // Correlation.
    f += 2.0 * (batch * (h8 * w8) * (h8 * w8) * cfg.encoder.feature_dim) as f64;
    // Cost patch embedding (per source pixel's map).
    let (ph, pw) = (h8.div_ceil(c.patch), w8.div_ceil(c.patch));
    let p = ph * pw;
    let feat = if c.patch_convs.is_empty() {
        c.patch * c.patch
    } else {
        let (mut sh, mut sw, mut ci) = (
            h8.div_ceil(c.patch) * c.patch,
            w8.div_ceil(c.patch) * c.patch,
            1,
        );
        for &co in &c.patch_convs {
            sh /= 2;
            sw /= 2;
            f += conv(n8 * sh * sw, ci, co, (6, 6));
            ci = co;
        }
        ci
    };
    let dd = c.token_dim;
    f += linear(n8 * p, feat, dd) + linear(p, c.pe_dim, dd) + linear(n8 * p, dd, dd);
    f += lsa_block(
        n8,
        ph,
        pw,
        (c.lsa_window, c.lsa_window),
        dd,
        c.patch_mlp_ratio,
    );
    f += gsa(
        n8,
        c.latent_tokens,
        ph,
        pw,
        dd,
        dd,
        c.gsa_sr,
        Some(c.mlp_ratio),
    );
    for _ in 0..c.encoder_depth {
        let k = c.latent_tokens;
        f += gsa(n8, k, 1, k, dd, dd, 1, Some(c.mlp_ratio));
        f += lsa_block(
            batch * k,
            h8,
            w8,
            (c.vert_window, c.vert_window),
            dd,
            c.mlp_ratio,
        );
        f += gsa(
            batch * k,
            h8 * w8,
            h8,
            w8,
            dd,
            dd,
            c.vert_sr,
            Some(c.mlp_ratio),
        );
    }
    // Decoder: memory preparation once.
    let [gh, gw] = d.memory_grid;
    f += lsa_block(n8, gh, gw, (d.memory_window[0], d.memory_window[1]), dd, 0);
    let (kh, kw) = if d.memory_sr > 1 {
        (gh.div_ceil(d.memory_sr), gw.div_ceil(d.memory_sr))
    } else {
        (gh, gw)
    };
    let nk = kh * kw;
    if d.memory_sr > 1 {
        f += conv(n8 * nk, dd, dd, (d.memory_sr, d.memory_sr));
    }
    f += linear(n8 * nk, dd, 2 * d.query_dim);
    let lookup = cfg.lookup_channels();
    if d.gma {
        f += linear(n8, d.input_dim, 2 * d.input_dim)
            + 2.0 * (batch * (h8 * w8).pow(2) * d.input_dim) as f64;
    }
    let gru_in = d.input_dim + d.motion_dim * if d.gma { 2 } else { 1 };
    let mut per_iter = linear(n8, lookup, d.query_dim) + linear(n8, d.query_dim, d.query_dim);
    per_iter += linear(n8, d.query_dim, d.query_dim) * 2.0
        + n8 as f64 * attn(1, nk, d.query_dim)
        + 2.0 * linear(n8, d.query_dim, 2 * d.query_dim);
    let mut ci = d.query_dim + lookup;
    for (i, &co) in d.motion_corr.iter().enumerate() {
        let k = if i == 0 { 1 } else { 3 };
        per_iter += conv(n8, ci, co, (k, k));
        ci = co;
    }
    let mut fi = 2;
    for (i, &co) in d.motion_flow.iter().enumerate() {
        let k = if i == 0 { 7 } else { 3 };
        per_iter += conv(n8, fi, co, (k, k));
        fi = co;
    }
    per_iter += conv(
        n8,
        ci + fi,
        d.motion_dim - 2,
        (d.motion_kernel, d.motion_kernel),
    );
    if d.gma {
        per_iter += linear(n8, d.motion_dim, d.motion_dim)
            + 2.0 * (batch * (h8 * w8).pow(2) * d.motion_dim) as f64;
    }
    let hx = d.hidden_dim + gru_in;
    per_iter += match d.gru {
        GruKind::SepConv => {
            2.0 * (conv(n8, hx, 2 * d.hidden_dim, (1, 5)) + conv(n8, hx, d.hidden_dim, (1, 5)))
        }
        GruKind::Conv3 => {
            conv(n8, hx, 2 * d.hidden_dim, (3, 3)) + conv(n8, hx, d.hidden_dim, (3, 3))
        }
        GruKind::Light => {
            conv(n8, hx, 2 * d.hidden_dim, (1, 1)) + conv(n8, hx, d.hidden_dim, (3, 3))
        }
    };
    per_iter +=
        conv(n8, d.hidden_dim, d.flow_head_dim, (3, 3)) + conv(n8, d.flow_head_dim, 2, (3, 3));
    f += per_iter * iters as f64;
    f += conv(n8, d.hidden_dim, d.mask_dim, (3, 3)) + conv(n8, d.mask_dim, 576, (1, 1));
    f
}

/// FLOPs of the triple head (pose + descriptor of frame 0) on `batch` pairs of `h x w`.
pub fn head_forward_flops(cfg: &ModelConfig, batch: usize, h: usize, w: usize) -> f64 {
    let p = &cfg.heads.pose;
    let (mut hh, mut ww) = (h / p.input_stride, w / p.input_stride);
    let mut f = 0.0;
    let mut c = 4;
    for (i, &ch) in p.stem.iter().enumerate() {
        if i == 0 && p.input_stride == 1 {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
        }
        f += conv(batch * hh * ww, c, ch, (3, 3));
        c = ch;
    }
    for &[n, ch] in &p.stages {
        for i in 0..n {
            if i == 0 {
                hh = hh.div_ceil(2);
                ww = ww.div_ceil(2);
                f += conv(batch * hh * ww, c, ch, (3, 3)) + conv(batch * hh * ww, c, ch, (1, 1));
            } else {
                f += conv(batch * hh * ww, c, ch, (3, 3));
            }
            f += conv(batch * hh * ww, ch, ch, (3, 3));
            c = ch;
        }
    }
    let dd = cfg.heads.descriptor_dim();
    let mut fc_in = dd;
    for &hd in p.fc.iter().chain(std::iter::once(&3)) {
        f += 2.0 * linear(batch, fc_in, hd);
        fc_in = hd;
    }
    let m = &cfg.heads.mixer;
    let hw = m.grid[0] * m.grid[1];
    let cf = cfg.flow.encoder.feature_dim;
    f += m.depth as f64 * 2.0 * linear(batch * cf, hw, hw * m.mlp_ratio);
    f += linear(batch * hw, cf, m.out_channels) + linear(batch * m.out_channels, hw, m.out_rows);
    f
}

impl ModelConfig {
    /// FLOPs of one inference forward pass (flow with `iters` iterations, pose, descriptor) on
    /// `batch` pairs of `h x w` images; see the module docs for what is counted.
    pub fn forward_flops(&self, batch: usize, h: usize, w: usize, iters: usize) -> f64 {
        flow_forward_flops(&self.flow, batch, h, w, iters) + head_forward_flops(self, batch, h, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_scale_with_the_batch_and_are_plausible() {
        let t = ModelConfig::tiny();
        let one = t.forward_flops(1, 320, 320, 4);
        let two = t.forward_flops(2, 320, 320, 4);
        // Everything but the batch-independent position term scales with the batch.
        assert!((two / one - 2.0).abs() < 1e-3);
        // A few GFLOP for tiny at 320x320, tens to hundreds for the paper preset.
        assert!(one > 0.5e9 && one < 10e9, "{one}");
        let p = ModelConfig::paper().forward_flops(1, 320, 320, 12);
        assert!(p > 20.0 * one, "{p} vs {one}");
    }
}
