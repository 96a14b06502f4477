//! Configuration of the flow network, with the `paper` and `tiny` presets.

use super::FlowError;
use serde::{Deserialize, Serialize};

/// One Twins-SVT stage: patch embedding, then `depth` blocks alternating locally-grouped
/// self-attention (LSA, even blocks) and global sub-sampled attention (GSA, odd blocks), with a
/// depth-wise positional convolution (PEG) after the first block.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Patch size (kernel and stride of the patch-embedding convolution).
    pub patch: usize,
    /// Token dimension.
    pub dim: usize,
    /// Attention heads (`dim` must be a multiple).
    pub heads: usize,
    /// Number of blocks.
    pub depth: usize,
    /// LSA window size (tokens per side).
    pub window: usize,
    /// GSA sub-sampling ratio (kernel and stride of the key/value reduction convolution).
    pub sr: usize,
    /// MLP hidden size as a multiple of `dim`.
    pub mlp_ratio: usize,
}

/// The feature (and context) encoder: Twins-SVT stages down to 1/8 resolution.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// The stages; the product of their patch sizes must be 8.
    pub stages: Vec<StageConfig>,
    /// Output dimension of the 1x1 channel convertor (the features used for correlation and
    /// place recognition).
    pub feature_dim: usize,
    /// FlowFormer runs a second Twins encoder on the first image for the context; `false` shares
    /// the feature encoder and derives the context with a 1x1 convolution.
    pub separate_context: bool,
}

/// Latent cost encoding (FlowFormer's cost memory with paper A's LSA + cross-GSA).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostConfig {
    /// Patch size on each source pixel's cost map (a power of two).
    pub patch: usize,
    /// Channels of the stride-2, kernel-6 patch convolutions (FlowFormer: `[16, 32, 64]`, their
    /// count is `log2(patch)`). Empty: one convolution with kernel = stride = `patch` to
    /// `pe_dim` channels.
    pub patch_convs: Vec<usize>,
    /// Dimension of the sine position encoding of the patch centres (and of the patch features
    /// when `patch_convs` is empty).
    pub pe_dim: usize,
    /// Dimension of the cost tokens (after the FFN over `[patch features, position]`).
    pub token_dim: usize,
    /// Number of learned latent tokens ("codewords") per source pixel.
    pub latent_tokens: usize,
    /// Attention heads in every cost block.
    pub heads: usize,
    /// LSA window over the patch grid (paper A: 4).
    pub lsa_window: usize,
    /// Sub-sampling ratio of the cross-GSA keys over the patch grid (paper A: 3).
    pub gsa_sr: usize,
    /// Encoder layers over the latent tokens (FlowFormer: 3).
    pub encoder_depth: usize,
    /// LSA window of the vertical (across source pixels) attention.
    pub vert_window: usize,
    /// GSA sub-sampling ratio of the vertical attention.
    pub vert_sr: usize,
    /// MLP hidden size as a multiple of the token dimension.
    pub mlp_ratio: usize,
    /// MLP ratio of the LSA block over the patch grid (0: attention only; this block runs on
    /// every patch of every cost map, the most tokens in the network).
    pub patch_mlp_ratio: usize,
}

/// Non-linearity of the transformer MLPs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// GELU (tanh approximation), as Twins and FlowFormer.
    #[default]
    Gelu,
    /// ReLU (several times cheaper on a CPU).
    Relu,
}

/// The recurrent unit of the decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GruKind {
    /// RAFT's separable ConvGRU: a 1x5 then a 5x1 ConvGRU.
    SepConv,
    /// One ConvGRU with 3x3 convolutions for all gates.
    Conv3,
    /// Update and reset gates by 1x1 convolutions, candidate by a 3x3 convolution.
    Light,
}

/// The iterative decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// Default number of refinement iterations.
    pub iters: usize,
    /// Correlation pyramid levels for the local lookup (FlowFormer: 1).
    pub corr_levels: usize,
    /// Lookup radius (a `(2r+1)^2` window per level).
    pub radius: usize,
    /// Dimension of the flow query token.
    pub query_dim: usize,
    /// Arrangement of the latent tokens as a grid `[rows, cols]` (product = latent tokens).
    pub memory_grid: [usize; 2],
    /// LSA window over the memory grid.
    pub memory_window: [usize; 2],
    /// Cross-GSA sub-sampling ratio over the memory grid.
    pub memory_sr: usize,
    /// Attention heads of the memory attention.
    pub heads: usize,
    /// GRU hidden state dimension.
    pub hidden_dim: usize,
    /// Context input dimension.
    pub input_dim: usize,
    /// Motion encoder: channels of the cost branch (first 1x1, then 3x3).
    pub motion_corr: Vec<usize>,
    /// Motion encoder: channels of the flow branch (first 7x7, then 3x3).
    pub motion_flow: Vec<usize>,
    /// Motion feature dimension (including the 2 raw flow channels).
    pub motion_dim: usize,
    /// Kernel of the motion encoder's output convolution.
    pub motion_kernel: usize,
    /// Recurrent unit.
    pub gru: GruKind,
    /// Global motion aggregation (GMA) over the context.
    pub gma: bool,
    /// Hidden channels of the flow head (3x3 convolutions).
    pub flow_head_dim: usize,
    /// Hidden channels of the upsampling-mask head.
    pub mask_dim: usize,
}

/// The whole flow network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowConfig {
    /// Feature and context encoder.
    pub encoder: EncoderConfig,
    /// Latent cost encoding.
    pub cost: CostConfig,
    /// Iterative decoder.
    pub decoder: DecoderConfig,
    /// Non-linearity of every transformer MLP.
    pub activation: Activation,
}

impl FlowConfig {
    /// The sizes of paper A's code (FlowFormer defaults with Twins-L stages 1-2, 8 latent tokens
    /// of 128, 3 encoder layers, 12 iterations, GMA, SepConvGRU 128).
    pub fn paper() -> Self {
        Self {
            encoder: EncoderConfig {
                stages: vec![
                    StageConfig {
                        patch: 4,
                        dim: 128,
                        heads: 4,
                        depth: 2,
                        window: 7,
                        sr: 8,
                        mlp_ratio: 4,
                    },
                    StageConfig {
                        patch: 2,
                        dim: 256,
                        heads: 8,
                        depth: 2,
                        window: 7,
                        sr: 4,
                        mlp_ratio: 4,
                    },
                ],
                feature_dim: 256,
                separate_context: true,
            },
            cost: CostConfig {
                patch: 8,
                patch_convs: vec![16, 32, 64],
                pe_dim: 64,
                token_dim: 128,
                latent_tokens: 8,
                heads: 4,
                lsa_window: 4,
                gsa_sr: 3,
                encoder_depth: 3,
                vert_window: 7,
                vert_sr: 4,
                mlp_ratio: 4,
                patch_mlp_ratio: 4,
            },
            decoder: DecoderConfig {
                iters: 12,
                corr_levels: 1,
                radius: 4,
                query_dim: 64,
                memory_grid: [4, 2],
                memory_window: [4, 2],
                memory_sr: 2,
                heads: 1,
                hidden_dim: 128,
                input_dim: 128,
                motion_corr: vec![256, 192],
                motion_flow: vec![128, 64],
                motion_dim: 128,
                motion_kernel: 3,
                gru: GruKind::SepConv,
                gma: true,
                flow_head_dim: 256,
                mask_dim: 256,
            },
            activation: Activation::Gelu,
        }
    }

    /// Small enough for real time on 2 CPU cores at about 320x320.
    pub fn tiny() -> Self {
        Self {
            encoder: EncoderConfig {
                stages: vec![
                    StageConfig {
                        patch: 4,
                        dim: 16,
                        heads: 1,
                        depth: 1,
                        window: 8,
                        sr: 8,
                        mlp_ratio: 2,
                    },
                    StageConfig {
                        patch: 2,
                        dim: 48,
                        heads: 2,
                        depth: 2,
                        window: 8,
                        sr: 4,
                        mlp_ratio: 2,
                    },
                ],
                feature_dim: 32,
                separate_context: true,
            },
            cost: CostConfig {
                patch: 8,
                patch_convs: vec![],
                pe_dim: 8,
                token_dim: 8,
                latent_tokens: 4,
                heads: 1,
                lsa_window: 5,
                gsa_sr: 1,
                encoder_depth: 1,
                vert_window: 8,
                vert_sr: 4,
                mlp_ratio: 2,
                patch_mlp_ratio: 0,
            },
            decoder: DecoderConfig {
                iters: 4,
                corr_levels: 2,
                radius: 3,
                query_dim: 24,
                memory_grid: [2, 2],
                memory_window: [2, 2],
                memory_sr: 1,
                heads: 1,
                hidden_dim: 24,
                input_dim: 24,
                motion_corr: vec![32],
                motion_flow: vec![16],
                motion_dim: 24,
                motion_kernel: 1,
                gru: GruKind::Light,
                gma: false,
                flow_head_dim: 16,
                mask_dim: 16,
            },
            activation: Activation::Relu,
        }
    }

    /// Checks the internal consistency of the sizes.
    ///
    /// # Errors
    /// [`FlowError::Config`] naming the first inconsistent field.
    pub fn validate(&self) -> Result<(), FlowError> {
        let bad = |m: String| Err(FlowError::Config(m));
        let e = &self.encoder;
        if e.stages.is_empty() {
            return bad("encoder.stages is empty".into());
        }
        let stride: usize = e.stages.iter().map(|s| s.patch).product();
        if stride != 8 {
            return bad(format!(
                "encoder.stages: product of patch sizes is {stride}, must be 8"
            ));
        }
        for (i, s) in e.stages.iter().enumerate() {
            if s.patch == 0 || s.dim == 0 || s.heads == 0 || s.depth == 0 {
                return bad(format!("encoder.stages[{i}]: sizes must be positive"));
            }
            if s.dim % s.heads != 0 {
                return bad(format!(
                    "encoder.stages[{i}]: dim {} is not a multiple of heads {}",
                    s.dim, s.heads
                ));
            }
            if s.window == 0 || s.sr == 0 || s.mlp_ratio == 0 {
                return bad(format!(
                    "encoder.stages[{i}]: window, sr and mlp_ratio must be positive"
                ));
            }
        }
        let d = &self.decoder;
        if e.separate_context {
            let last = e.stages[e.stages.len() - 1].dim;
            if last != d.hidden_dim + d.input_dim {
                return bad(format!(
                    "a separate context encoder gives {last} channels, but decoder.hidden_dim + \
                     decoder.input_dim = {}",
                    d.hidden_dim + d.input_dim
                ));
            }
        }
        let c = &self.cost;
        if !c.patch.is_power_of_two() || c.patch < 2 {
            return bad(format!(
                "cost.patch {} must be a power of two >= 2",
                c.patch
            ));
        }
        if !c.patch_convs.is_empty() && 1usize << c.patch_convs.len() != c.patch {
            return bad(format!(
                "cost.patch_convs has {} stride-2 convolutions, which give patch {}, not {}",
                c.patch_convs.len(),
                1usize << c.patch_convs.len(),
                c.patch
            ));
        }
        if !c.pe_dim.is_multiple_of(4) || c.pe_dim == 0 {
            return bad(format!(
                "cost.pe_dim {} must be a positive multiple of 4",
                c.pe_dim
            ));
        }
        if !c.token_dim.is_multiple_of(c.heads) || c.heads == 0 {
            return bad(format!(
                "cost.token_dim {} is not a multiple of cost.heads {}",
                c.token_dim, c.heads
            ));
        }
        if c.latent_tokens == 0 || c.lsa_window == 0 || c.gsa_sr == 0 {
            return bad("cost: latent_tokens, lsa_window and gsa_sr must be positive".into());
        }
        if c.vert_window == 0 || c.vert_sr == 0 || c.mlp_ratio == 0 {
            return bad("cost: vert_window, vert_sr and mlp_ratio must be positive".into());
        }
        if d.memory_grid[0] * d.memory_grid[1] != c.latent_tokens {
            return bad(format!(
                "decoder.memory_grid {:?} does not hold cost.latent_tokens = {}",
                d.memory_grid, c.latent_tokens
            ));
        }
        if d.memory_window.contains(&0) || d.memory_sr == 0 {
            return bad("decoder.memory_window and memory_sr must be positive".into());
        }
        if !d.query_dim.is_multiple_of(d.heads) || d.heads == 0 || !d.query_dim.is_multiple_of(4) {
            return bad(format!(
                "decoder.query_dim {} must be a multiple of 4 and of decoder.heads {}",
                d.query_dim, d.heads
            ));
        }
        if d.iters == 0 || d.corr_levels == 0 || d.radius == 0 {
            return bad("decoder: iters, corr_levels and radius must be positive".into());
        }
        if d.motion_corr.is_empty() || d.motion_flow.is_empty() || d.motion_dim < 3 {
            return bad(
                "decoder: motion_corr and motion_flow need a layer, motion_dim >= 3".into(),
            );
        }
        if d.motion_kernel.is_multiple_of(2) {
            return bad(format!(
                "decoder.motion_kernel {} must be odd",
                d.motion_kernel
            ));
        }
        if d.hidden_dim == 0 || d.input_dim == 0 || d.flow_head_dim == 0 || d.mask_dim == 0 {
            return bad("decoder: hidden, input, flow-head and mask sizes must be positive".into());
        }
        Ok(())
    }

    /// Number of cost channels per pixel of the local lookup: `levels * (2r+1)^2`.
    pub fn lookup_channels(&self) -> usize {
        let w = 2 * self.decoder.radius + 1;
        self.decoder.corr_levels * w * w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_round_trip_through_json() {
        for cfg in [FlowConfig::paper(), FlowConfig::tiny()] {
            cfg.validate().unwrap();
            let s = serde_json::to_string(&cfg).unwrap();
            let back: FlowConfig = serde_json::from_str(&s).unwrap();
            assert_eq!(back, cfg);
        }
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut c = FlowConfig::tiny();
        c.decoder.memory_grid = [3, 2];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("memory_grid"), "{e}");
        let mut c = FlowConfig::tiny();
        c.encoder.stages[0].patch = 2;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("product of patch sizes"), "{e}");
    }
}
