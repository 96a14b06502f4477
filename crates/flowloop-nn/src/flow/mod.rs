//! The learned optical-flow front end of paper A, on candle.
//!
//! # Architecture
//!
//! A FlowFormer-style network (Huang et al., ECCV 2022) with paper A's changes:
//!
//! 1. **Encoder** ([`EncoderConfig`]): Twins-SVT stages (patch embedding, LSA in windows,
//!    GSA with sub-sampled keys) give 1/8-resolution features `f0, f1` (shared with place
//!    recognition) and the context of the first image.
//! 2. **All-pairs correlation** at 1/8: `C(i, j) = <f0(i), f1(j)> / sqrt(d)`, one `h x w` cost
//!    map per source pixel.
//! 3. **Latent cost encoding** ([`CostConfig`]): each cost map is patch-embedded; paper A's LSA
//!    over the patch grid and a cross-GSA with learned latent tokens summarise it into `K`
//!    tokens; encoder layers mix the tokens of a pixel and, per token, across pixels.
//! 4. **Iterative decoder** ([`DecoderConfig`]): radius-`r` local cost lookup, a flow query that
//!    attends to the pixel's cost memory, a motion encoder, a recurrent (GRU) update, convex x8
//!    upsampling; the number of iterations is chosen per call.
//!
//! # Conventions
//!
//! - Images are `[B, 3, H, W]` `f32` with values `2 * (v / 255) - 1`; `H` and `W` must be
//!   multiples of 8 (pad first). Gray images are replicated into three channels.
//! - Flow is `[B, 2, H, W]`: channel 0 is `u` (along x, right), channel 1 is `v` (along y,
//!   down), in pixels, from frame 0 to frame 1: pixel `p` of frame 0 moves to `p + flow(p)`.
//! - Weight names are module paths (`vb.pp`), for example
//!   `flow.encoder.stages.1.blocks.0.attn.qkv.weight`; see [`ParamStore`].
//!
//! Training-safe kernels: candle's fused softmax and layer norm have no backward pass; the
//! blocks here switch to the composite versions whenever a gradient is tracked.

mod config;
mod corr;
mod cost;
mod decoder;
mod encoder;
#[cfg(test)]
mod grad_check;
mod kernels;
mod loss;
mod model;
pub mod nn;
mod params;

pub use config::{
    Activation, CostConfig, DecoderConfig, EncoderConfig, FlowConfig, GruKind, StageConfig,
};
pub use loss::{SEQUENCE_GAMMA, end_point_error, normalised_sequence_loss, sequence_loss};
pub use model::{EncodedImage, FlowNet, FlowOutput};
pub use params::{ParamStore, seeded_var_builder};
pub(crate) use params::{first_unused, strict_var_builder};

use std::path::PathBuf;

/// Errors of the learned networks.
#[derive(Debug, thiserror::Error)]
pub enum FlowError {
    /// An inconsistent configuration (the message names the field).
    #[error("invalid network configuration: {0}")]
    Config(String),
    /// A tensor operation failed (for example a shape mismatch).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A weight file is unreadable, or lacks / mis-shapes / has an extra tensor.
    #[error("{path}: {message}")]
    Weights {
        /// The weight file.
        path: PathBuf,
        /// What is wrong (names the tensor).
        message: String,
    },
    /// An input (image, frame pair) cannot be used.
    #[error("{0}")]
    Input(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A JSON configuration or metadata file is malformed.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message (with line and column).
        message: String,
    },
}
