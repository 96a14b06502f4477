//! APFormer (teacher) and DSFormer (student), paper B section III.F.
//!
//! Both start with the same down-sampling pyramid: a `patch x patch` patch embedding
//! (convolution, LayerNorm), then stages of transformer blocks (LSA and GSA alternate; a
//! one-block stage uses GSA for global context) separated by 2 x 2 patch merging, so stage `i`
//! has `H / (patch 2^i) x W / (patch 2^i)` tokens (eq. 15).
//!
//! - **APFormer** adds the fully symmetric up-sampling path of eq. 16: the deepest map goes
//!   through a feed-forward layer, then each up stage doubles the resolution (bilinear), concatenates
//!   the down-stage map of the same size (the skip), fuses with a linear layer (the MPL) and runs
//!   one transformer block; the output map has stage 0's size.
//! - **DSFormer** has no up path: one resizing layer (a linear projection and bilinear
//!   up-sampling) brings the deepest map to stage 0's size.
//!
//! The descriptor head is MixVPR's aggregator (as in the triple head): feature-mixer layers over
//! the `h w` token axis (LayerNorm, Linear, ReLU, Linear, residual), a channel projection, a row
//! projection, flatten and L2 normalisation.
//!
//! Input: RGB `[B, 3, H, W]` in `[0, 1]`, standardised per image and channel inside the network
//! (removes global brightness and contrast, the first thing night changes).
//!
//! The maps distilled (the layer set `χ` of eq. 5) are the output of every down stage and the
//! final map (APFormer's last up stage, DSFormer's resized map): [`NetOutput::features`].

use super::blocks::{Block, Conv, LayerNorm, Linear, from_tokens, patchify, resample2d, to_tokens};
use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// Which architecture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// Teacher: down- and up-sampling pyramid with symmetric skip fusion.
    ApFormer,
    /// Student: down-sampling pyramid and one resizing layer.
    DsFormer,
}

/// Configuration of a network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VprNetConfig {
    /// Architecture.
    pub arch: Arch,
    /// Input height (images are resized to it).
    pub input_height: usize,
    /// Input width.
    pub input_width: usize,
    /// Patch size of the embedding.
    pub patch: usize,
    /// Channels per down stage.
    pub dims: Vec<usize>,
    /// Blocks per down stage.
    pub depths: Vec<usize>,
    /// Attention heads per down stage.
    pub heads: Vec<usize>,
    /// GSA key sub-sampling per down stage.
    pub sr: Vec<usize>,
    /// LSA window.
    pub window: usize,
    /// MLP expansion.
    pub mlp_ratio: usize,
    /// Feature-mixer layers of the head.
    pub mix_depth: usize,
    /// Channels after the head's channel projection.
    pub out_channels: usize,
    /// Rows after the head's row projection (descriptor = `out_channels x out_rows`).
    pub out_rows: usize,
}

impl VprNetConfig {
    /// The teacher preset (APFormer).
    pub fn teacher() -> Self {
        Self {
            arch: Arch::ApFormer,
            input_height: 32,
            input_width: 64,
            patch: 4,
            dims: vec![32, 64, 128],
            depths: vec![2, 2, 2],
            heads: vec![1, 2, 4],
            sr: vec![4, 2, 1],
            window: 4,
            mlp_ratio: 2,
            mix_depth: 2,
            out_channels: 32,
            out_rows: 8,
        }
    }

    /// The student preset (DSFormer).
    pub fn student() -> Self {
        Self {
            arch: Arch::DsFormer,
            dims: vec![16, 32, 64],
            depths: vec![1, 1, 1],
            heads: vec![1, 1, 2],
            mix_depth: 1,
            ..Self::teacher()
        }
    }

    /// Descriptor length.
    pub fn descriptor_dim(&self) -> usize {
        self.out_channels * self.out_rows
    }

    /// Token grid of down stage `i`.
    pub fn stage_size(&self, i: usize) -> (usize, usize) {
        let f = self.patch << i;
        (self.input_height / f, self.input_width / f)
    }

    /// Channels of the distilled maps (every down stage, then the final map).
    pub fn feature_dims(&self) -> Vec<usize> {
        let mut v = self.dims.clone();
        v.push(self.dims.first().copied().unwrap_or(0));
        v
    }

    /// Checks the sizes.
    ///
    /// # Errors
    /// A message naming the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let n = self.dims.len();
        if n == 0 || self.depths.len() != n || self.heads.len() != n || self.sr.len() != n {
            return Err("dims, depths, heads and sr must have the same non-zero length".into());
        }
        // Every size below comes from outside (a weight file's metadata): a zero or huge value
        // must be an error here, never a division by zero or a shift overflow later.
        if n > 8 {
            return Err(format!("{n} stages (at most 8)"));
        }
        const MAX: usize = 1 << 16;
        let small = [
            ("window", self.window),
            ("mlp_ratio", self.mlp_ratio),
            ("mix_depth", self.mix_depth),
            ("out_channels", self.out_channels),
            ("out_rows", self.out_rows),
        ];
        let lists = [
            ("dims", &self.dims),
            ("depths", &self.depths),
            ("heads", &self.heads),
            ("sr", &self.sr),
        ];
        if let Some((name, v)) = small.iter().find(|(_, v)| *v > MAX) {
            return Err(format!("{name} = {v} is too large (at most {MAX})"));
        }
        for (name, l) in lists {
            if let Some(v) = l.iter().find(|&&v| v > MAX) {
                return Err(format!("{name} holds {v}, too large (at most {MAX})"));
            }
        }
        if self.window == 0 {
            return Err("window must be positive".into());
        }
        if self.mlp_ratio == 0 {
            return Err("mlp_ratio must be positive".into());
        }
        if let Some(i) = self.sr.iter().position(|&s| s == 0) {
            return Err(format!("stage {i}: sr must be positive"));
        }
        if self.input_height == 0 || self.input_width == 0 || self.input_height > 1 << 16 {
            return Err(format!(
                "input {}x{} must be positive (and at most 65536 high)",
                self.input_height, self.input_width
            ));
        }
        if self.input_width > 1 << 16 || self.patch > 1 << 16 {
            return Err("input_width and patch must be at most 65536".into());
        }
        let f = self.patch << (n - 1);
        if self.patch == 0
            || !self.input_height.is_multiple_of(f)
            || !self.input_width.is_multiple_of(f)
        {
            return Err(format!(
                "input {}x{} must be a multiple of patch * 2^(stages-1) = {f}",
                self.input_height, self.input_width
            ));
        }
        for i in 0..n {
            if self.heads[i] == 0 || !self.dims[i].is_multiple_of(self.heads[i]) {
                return Err(format!("stage {i}: dims must be a multiple of heads"));
            }
            let (h, w) = self.stage_size(i);
            if h == 0
                || w == 0
                || !h.is_multiple_of(self.window.min(h))
                || !w.is_multiple_of(self.window.min(w))
            {
                return Err(format!(
                    "stage {i}: {h}x{w} tokens do not tile by window {}",
                    self.window
                ));
            }
        }
        if self.out_channels == 0 || self.out_rows == 0 {
            return Err("out_channels and out_rows must be positive".into());
        }
        Ok(())
    }
}

/// Outputs of a forward pass.
#[derive(Clone, Debug)]
pub struct NetOutput {
    /// Unit global descriptors `[B, D]`.
    pub descriptor: Tensor,
    /// Distilled maps `[B, C_j, h_j, w_j]`: every down stage, then the final map.
    pub features: Vec<Tensor>,
}

impl NetOutput {
    /// The final map (local features), `[B, C, h, w]`.
    pub fn final_map(&self) -> Option<&Tensor> {
        self.features.last()
    }
}

#[derive(Clone, Debug)]
struct Stage {
    embed: Conv,
    norm: LayerNorm,
    blocks: Vec<Block>,
}

impl Stage {
    fn new(vb: VarBuilder, c_in: usize, i: usize, cfg: &VprNetConfig) -> Result<Self> {
        let (dim, depth) = (cfg.dims[i], cfg.depths[i]);
        let k = if i == 0 { cfg.patch } else { 2 };
        let blocks = (0..depth)
            .map(|b| {
                let local = depth > 1 && b % 2 == 0;
                Block::new(
                    vb.pp(format!("blocks.{b}")),
                    dim,
                    cfg.heads[i],
                    cfg.mlp_ratio,
                    local,
                    cfg.window,
                    cfg.sr[i],
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed: patchify(vb.pp("embed"), c_in, dim, k)?,
            norm: LayerNorm::new(vb.pp("norm"), dim)?,
            blocks,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let m = self.embed.forward(x)?;
        let (_, _, h, w) = m.dims4()?;
        let mut t = self.norm.forward(&to_tokens(&m)?)?;
        for b in &self.blocks {
            t = b.forward(&t, h, w)?;
        }
        from_tokens(&t, h, w)
    }
}

#[derive(Clone, Debug)]
struct UpStage {
    fuse: Linear,
    block: Block,
}

#[derive(Clone, Debug)]
struct Mixer {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// MixVPR aggregator over a `[B, C, h, w]` map.
#[derive(Clone, Debug)]
struct Head {
    mix: Vec<Mixer>,
    channel_proj: Linear,
    row_proj: Linear,
}

impl Head {
    fn new(vb: VarBuilder, c: usize, n: usize, cfg: &VprNetConfig) -> Result<Self> {
        let mix = (0..cfg.mix_depth)
            .map(|k| {
                let v = vb.pp(format!("mix.{k}"));
                Ok(Mixer {
                    norm: LayerNorm::new(v.pp("norm"), n)?,
                    fc1: Linear::new(v.pp("fc1"), n, n, true)?,
                    fc2: Linear::new(v.pp("fc2"), n, n, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            mix,
            channel_proj: Linear::new(vb.pp("channel_proj"), c, cfg.out_channels, true)?,
            row_proj: Linear::new(vb.pp("row_proj"), n, cfg.out_rows, true)?,
        })
    }

    fn forward(&self, map: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = map.dims4()?;
        let mut x = map.reshape((b, c, h * w))?; // [B, C, N]
        for m in &self.mix {
            let y = m
                .fc2
                .forward(&m.fc1.forward(&m.norm.forward(&x)?)?.relu()?)?;
            x = (x + y)?;
        }
        let x = self
            .channel_proj
            .forward(&x.transpose(1, 2)?.contiguous()?)?; // [B, N, out_c]
        let x = self.row_proj.forward(&x.transpose(1, 2)?.contiguous()?)?; // [B, out_c, rows]
        let x = x.flatten_from(1)?;
        l2_normalize_rows(&x)
    }
}

/// Divides each row of `[B, D]` by its L2 norm (differentiable).
pub fn l2_normalize_rows(x: &Tensor) -> Result<Tensor> {
    let n = (x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    x.broadcast_div(&n)
}

/// Standardises each image and channel of `[B, C, H, W]` to zero mean, unit variance.
pub fn standardize(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let f = x.reshape((b, c, h * w))?;
    let mean = f.mean_keepdim(2)?;
    let d = f.broadcast_sub(&mean)?;
    let std = (d.sqr()?.mean_keepdim(2)? + 1e-4)?.sqrt()?;
    d.broadcast_div(&std)?.reshape((b, c, h, w))
}

/// An APFormer or DSFormer (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct VprNet {
    cfg: VprNetConfig,
    stages: Vec<Stage>,
    /// APFormer: bottleneck FFN and up stages (deepest first).
    bottleneck: Option<(Linear, Linear)>,
    up: Vec<UpStage>,
    /// DSFormer: the resizing layer's projection.
    resize: Option<Linear>,
    head: Head,
}

impl VprNet {
    /// Builds the network with weights from `vb` (names are module paths: `stages.0.embed.weight`,
    /// `up.0.fuse.weight`, `head.row_proj.bias`, ...).
    ///
    /// # Errors
    /// A candle error if `cfg` is invalid or a weight is missing or mis-shaped.
    pub fn new(vb: VarBuilder, cfg: &VprNetConfig) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let n = cfg.dims.len();
        let mut stages = Vec::with_capacity(n);
        let mut c_in = 3;
        for i in 0..n {
            stages.push(Stage::new(vb.pp(format!("stages.{i}")), c_in, i, cfg)?);
            c_in = cfg.dims[i];
        }
        let d0 = cfg.dims[0];
        let (bottleneck, up, resize) = match cfg.arch {
            Arch::ApFormer => {
                let dl = cfg.dims[n - 1];
                let bn = (
                    Linear::new(vb.pp("bottleneck.fc1"), dl, dl * cfg.mlp_ratio, true)?,
                    Linear::new(vb.pp("bottleneck.fc2"), dl * cfg.mlp_ratio, dl, true)?,
                );
                let mut ups = Vec::new();
                // Up stage k goes from level n-1-k to level n-2-k.
                for k in 0..n - 1 {
                    let (from, to) = (n - 1 - k, n - 2 - k);
                    let v = vb.pp(format!("up.{k}"));
                    ups.push(UpStage {
                        fuse: Linear::new(
                            v.pp("fuse"),
                            cfg.dims[from] + cfg.dims[to],
                            cfg.dims[to],
                            true,
                        )?,
                        block: Block::new(
                            v.pp("block"),
                            cfg.dims[to],
                            cfg.heads[to],
                            cfg.mlp_ratio,
                            false,
                            cfg.window,
                            cfg.sr[to],
                        )?,
                    });
                }
                (Some(bn), ups, None)
            }
            Arch::DsFormer => (
                None,
                Vec::new(),
                Some(Linear::new(vb.pp("resize"), cfg.dims[n - 1], d0, true)?),
            ),
        };
        let (h0, w0) = cfg.stage_size(0);
        let head = Head::new(vb.pp("head"), d0, h0 * w0, cfg)?;
        Ok(Self {
            cfg: cfg.clone(),
            stages,
            bottleneck,
            up,
            resize,
            head,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &VprNetConfig {
        &self.cfg
    }

    /// Forward pass on `[B, 3, H, W]` images in `[0, 1]` at the configured input size.
    ///
    /// # Errors
    /// A candle error on a shape mismatch.
    pub fn forward(&self, images: &Tensor) -> Result<NetOutput> {
        let (_, c, h, w) = images.dims4()?;
        if (c, h, w) != (3, self.cfg.input_height, self.cfg.input_width) {
            candle_core::bail!(
                "expected [B, 3, {}, {}] images, got [B, {c}, {h}, {w}]",
                self.cfg.input_height,
                self.cfg.input_width
            );
        }
        let mut x = standardize(images)?;
        let mut features = Vec::with_capacity(self.stages.len() + 1);
        for s in &self.stages {
            x = s.forward(&x)?;
            features.push(x.clone());
        }
        let (h0, w0) = self.cfg.stage_size(0);
        let final_map = if let Some((fc1, fc2)) = &self.bottleneck {
            let (_, _, hl, wl) = x.dims4()?;
            let t = to_tokens(&x)?;
            let t = (&t + fc2.forward(&fc1.forward(&t)?.gelu()?)?)?;
            let mut u = from_tokens(&t, hl, wl)?;
            let n = self.stages.len();
            for (k, up) in self.up.iter().enumerate() {
                let skip = &features[n - 2 - k];
                let (_, _, hs, ws) = skip.dims4()?;
                let upsampled = resample2d(&u, hs, ws)?;
                let cat = Tensor::cat(&[&upsampled, skip], 1)?;
                let t = up.fuse.forward(&to_tokens(&cat)?)?;
                let t = up.block.forward(&t, hs, ws)?;
                u = from_tokens(&t, hs, ws)?;
            }
            u
        } else if let Some(r) = &self.resize {
            let (_, _, hl, wl) = x.dims4()?;
            let t = r.forward(&to_tokens(&x)?)?;
            resample2d(&from_tokens(&t, hl, wl)?, h0, w0)?
        } else {
            candle_core::bail!("network has neither an up path nor a resizing layer")
        };
        let descriptor = self.head.forward(&final_map)?;
        features.push(final_map);
        Ok(NetOutput {
            descriptor,
            features,
        })
    }
}

/// RGB images (any size) to a `[B, 3, h, w]` tensor in `[0, 1]` (triangle-filter resize).
///
/// # Errors
/// A candle error if the tensor cannot be built.
pub fn images_to_tensor(
    images: &[&image::RgbImage],
    h: usize,
    w: usize,
    device: &Device,
) -> Result<Tensor> {
    let mut data = Vec::with_capacity(images.len() * 3 * h * w);
    for img in images {
        let small;
        let src = if img.width() as usize == w && img.height() as usize == h {
            *img
        } else {
            small = image::imageops::resize(
                *img,
                w as u32,
                h as u32,
                image::imageops::FilterType::Triangle,
            );
            &small
        };
        let raw = src.as_raw();
        for ch in 0..3 {
            for p in 0..h * w {
                data.push(f32::from(raw[3 * p + ch]) / 255.0);
            }
        }
    }
    Tensor::from_vec(data, (images.len(), 3, h, w), device)?.to_dtype(DType::F32)
}
