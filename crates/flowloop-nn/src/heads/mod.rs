//! The triple head of paper A, the dual-task network, its losses, training and inference.
//!
//! # Triple head
//!
//! - **Local branch**: TartanVO's residual network on `[flow / 20, intrinsics layer]`
//!   ([`PoseNetConfig`]), pooled to a fixed grid and flattened to `D` values.
//! - **Global branch**: MixVPR's feature mixer on the backbone features of frame 0
//!   ([`MixerConfig`]): an L2-normalised `D`-vector, which is also the **place descriptor**.
//!   (Paper A's code feeds the VO global branch from a separate convolution stem on the flow
//!   input; here it reuses the backbone features, so a pair also yields frame 0's descriptor.)
//! - **Fusion**: `x = 0.5 local + 0.5 global`; translation and rotation MLPs give `[t; r]` in units
//!   of `pose_std = [0.13; 0.13; 0.13; 0.013; 0.013; 0.013]`.
//!
//! The motion is `cam0_from_cam1 = world_from_cam0^-1 * world_from_cam1`: `t` is the position of
//! camera 1 in camera 0's frame (up to scale) and `r` the rotation vector (radians) of its
//! rotation, camera axes x right, y down, z forward.
//!
//! # Losses
//!
//! Total loss (paper A): `L = L_flow / 20 + L_pose + L_vpr`, see [`sequence_loss`](crate::flow::sequence_loss),
//! [`pose_loss`] and [`multi_similarity_loss`].

mod flops;
mod infer;
mod loss;
pub(crate) mod mixer;
mod net;
mod pose;
mod sample;
mod train;

pub use flops::{encoder_forward_flops, flow_forward_flops, head_forward_flops};
pub use infer::{EncodedFrame, Estimator, PairEstimate, frame_to_tensor};
pub use loss::{MsLossOutput, MultiSimilarity, mine_pairs, multi_similarity_loss, pose_loss};
pub use net::{
    CONFIG_METADATA_KEY, DualTaskNet, PairOutput, intrinsics_tensor, safetensors_bytes,
    save_weights,
};
pub use sample::{FlowSample, read_flow_pairs};
pub use train::{
    Batch, Checkpoint, EvalReport, FlowEvalReport, PairSample, PlaceBatch, StepLosses, TrainConfig,
    Trainer, TrainingData, evaluate_flow_net, evaluate_net, motion_from_poses,
};

use crate::flow::{FlowConfig, FlowError};
use serde::{Deserialize, Serialize};

/// TartanVO-style pose network (local branch).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseNetConfig {
    /// 1: the full-resolution (upsampled) flow is the input and the first stem convolution has
    /// stride 2; 8: the 1/8-resolution flow (scaled to full-resolution pixels) is the input.
    pub input_stride: usize,
    /// Channels of the 3x3 stem convolutions.
    pub stem: Vec<usize>,
    /// Residual stages `[blocks, channels]`, each halving the resolution.
    pub stages: Vec<[usize; 2]>,
    /// Fixed grid the last map is pooled to before flattening.
    pub pool: [usize; 2],
    /// Hidden sizes of the translation and rotation MLPs.
    pub fc: Vec<usize>,
}

/// MixVPR feature mixer (global branch and place descriptor).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixerConfig {
    /// Grid `[h, w]` the backbone features are resampled to.
    pub grid: [usize; 2],
    /// Number of mixer layers.
    pub depth: usize,
    /// Hidden size of a mixer layer as a multiple of `h * w`.
    pub mlp_ratio: usize,
    /// Output channels of `channel_proj`.
    pub out_channels: usize,
    /// Output rows of `row_proj`.
    pub out_rows: usize,
}

/// The triple head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadConfig {
    /// Local branch.
    pub pose: PoseNetConfig,
    /// Global branch / place descriptor.
    pub mixer: MixerConfig,
    /// Motion normalisation `[t; r]`.
    pub pose_std: [f64; 6],
}

impl HeadConfig {
    /// Length of the descriptor (and of the local feature).
    pub fn descriptor_dim(&self) -> usize {
        self.mixer.out_channels * self.mixer.out_rows
    }
}

/// TartanVO's motion normalisation.
pub const POSE_STD: [f64; 6] = [0.13, 0.13, 0.13, 0.013, 0.013, 0.013];

/// The whole dual-task network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The flow network.
    pub flow: FlowConfig,
    /// The triple head.
    pub heads: HeadConfig,
}

impl ModelConfig {
    /// Paper A's sizes: FlowFormer/Twins-L flow network, 7-stage VOFlowRes pooled to 3x3x256,
    /// MixVPR 40x40 -> 256 x 9 = 2304, FC 2304-512-128-32-3.
    pub fn paper() -> Self {
        Self {
            flow: FlowConfig::paper(),
            heads: HeadConfig {
                pose: PoseNetConfig {
                    input_stride: 1,
                    stem: vec![32, 32, 32],
                    stages: vec![
                        [3, 64],
                        [4, 128],
                        [6, 128],
                        [7, 256],
                        [3, 256],
                        [2, 256],
                        [2, 256],
                    ],
                    pool: [3, 3],
                    fc: vec![512, 128, 32],
                },
                mixer: MixerConfig {
                    grid: [40, 40],
                    depth: 4,
                    mlp_ratio: 1,
                    out_channels: 256,
                    out_rows: 9,
                },
                pose_std: POSE_STD,
            },
        }
    }

    /// Real-time sizes for 2 CPU cores: the tiny flow network, a 3-stage pose network on the
    /// 1/8 flow pooled to 2x2x64, a 2-layer mixer on a 10x10 grid -> 64 x 4 = 256.
    pub fn tiny() -> Self {
        Self {
            flow: FlowConfig::tiny(),
            heads: HeadConfig {
                pose: PoseNetConfig {
                    input_stride: 8,
                    stem: vec![32],
                    stages: vec![[1, 32], [1, 48], [1, 64]],
                    pool: [2, 2],
                    fc: vec![128, 32],
                },
                mixer: MixerConfig {
                    grid: [10, 10],
                    depth: 2,
                    mlp_ratio: 1,
                    out_channels: 64,
                    out_rows: 4,
                },
                pose_std: POSE_STD,
            },
        }
    }

    /// A preset by name: `paper` or `tiny`.
    ///
    /// # Errors
    /// [`FlowError::Config`] for another name.
    pub fn preset(name: &str) -> Result<Self, FlowError> {
        match name {
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => Err(FlowError::Config(format!(
                "unknown preset `{other}` (expected `paper` or `tiny`)"
            ))),
        }
    }

    /// Checks the sizes.
    ///
    /// # Errors
    /// [`FlowError::Config`] naming the inconsistent field.
    pub fn validate(&self) -> Result<(), FlowError> {
        self.flow.validate()?;
        let h = &self.heads;
        let bad = |m: String| Err(FlowError::Config(m));
        if h.pose.input_stride != 1 && h.pose.input_stride != 8 {
            return bad(format!(
                "heads.pose.input_stride is {}, must be 1 or 8",
                h.pose.input_stride
            ));
        }
        if h.pose.stages.is_empty() || h.pose.stages.iter().any(|s| s[0] == 0 || s[1] == 0) {
            return bad("heads.pose.stages must be non-empty with positive sizes".into());
        }
        if h.pose.pool.contains(&0) || h.mixer.grid.contains(&0) {
            return bad("heads.pose.pool and heads.mixer.grid must be positive".into());
        }
        let local = h.pose.stages[h.pose.stages.len() - 1][1] * h.pose.pool[0] * h.pose.pool[1];
        if local != h.descriptor_dim() {
            return bad(format!(
                "the local branch gives {local} values (channels x pool) but the mixer gives \
                 {} (out_channels x out_rows); they are summed, so they must agree",
                h.descriptor_dim()
            ));
        }
        if h.mixer.mlp_ratio == 0 || h.mixer.out_rows == 0 || h.mixer.out_channels == 0 {
            return bad("heads.mixer sizes must be positive".into());
        }
        if h.pose_std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return bad("heads.pose_std must be positive".into());
        }
        Ok(())
    }
}

impl std::str::FromStr for ModelConfig {
    type Err = FlowError;
    fn from_str(s: &str) -> Result<Self, FlowError> {
        Self::preset(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_paper_dimensions() {
        let p = ModelConfig::paper();
        p.validate().unwrap();
        assert_eq!(p.heads.descriptor_dim(), 2304);
        let t = ModelConfig::tiny();
        t.validate().unwrap();
        assert_eq!(t.heads.descriptor_dim(), 256);
        let mut bad = ModelConfig::tiny();
        bad.heads.mixer.out_rows = 3;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("must agree"), "{e}");
        assert!("nope".parse::<ModelConfig>().is_err());
    }
}
