//! MixVPR's feature mixer (Ali-bey et al., WACV 2023), the global branch of the triple head and
//! the place descriptor.
//!
//! Backbone features `[B, C, h, w]` are resampled to a fixed `grid` (adaptive average pooling,
//! or bilinear when growing) and flattened to `[B, C, HW]`. `L` mixer layers each apply
//! `x += Linear(ReLU(Linear(LayerNorm(x))))` over the `HW` axis (the "rows"); then
//! `channel_proj` (`C -> out_channels`) and `row_proj` (`HW -> out_rows`) reduce both axes and the
//! flattened `out_channels * out_rows` vector is L2-normalised.

use super::MixerConfig;
use crate::flow::nn::{LayerNorm, Linear, resample2d};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Clone, Debug)]
struct MixerLayer {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Module for MixerLayer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self
            .fc2
            .forward(&self.fc1.forward(&self.norm.forward(x)?)?.relu()?)?;
        x + y
    }
}

/// The feature mixer: `[B, C, h, w]` to an L2-normalised `[B, out_channels * out_rows]`.
#[derive(Clone, Debug)]
pub(crate) struct Mixer {
    layers: Vec<MixerLayer>,
    channel_proj: Linear,
    row_proj: Linear,
    grid: [usize; 2],
}

impl Mixer {
    pub(crate) fn new(vb: VarBuilder, in_channels: usize, cfg: &MixerConfig) -> Result<Self> {
        let hw = cfg.grid[0] * cfg.grid[1];
        let layers = (0..cfg.depth)
            .map(|i| {
                let v = vb.pp(format!("mix.{i}"));
                Ok(MixerLayer {
                    norm: LayerNorm::new(v.pp("norm"), hw)?,
                    fc1: Linear::new(v.pp("fc1"), hw, hw * cfg.mlp_ratio, true)?,
                    fc2: Linear::new(v.pp("fc2"), hw * cfg.mlp_ratio, hw, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layers,
            channel_proj: Linear::new(vb.pp("channel_proj"), in_channels, cfg.out_channels, true)?,
            row_proj: Linear::new(vb.pp("row_proj"), hw, cfg.out_rows, true)?,
            grid: cfg.grid,
        })
    }
}

impl Module for Mixer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = resample2d(x, self.grid[0], self.grid[1])?;
        let (b, c, h, w) = x.dims4()?;
        let mut x = x.reshape((b, c, h * w))?;
        for l in &self.layers {
            x = l.forward(&x)?;
        }
        let x = self
            .channel_proj
            .forward(&x.transpose(1, 2)?.contiguous()?)?; // [B, HW, out_c]
        let x = self.row_proj.forward(&x.transpose(1, 2)?.contiguous()?)?; // [B, out_c, rows]
        l2_normalize(&x.flatten_from(1)?)
    }
}

/// Row-wise L2 normalisation of `[B, D]` (with a 1e-12 floor on the squared norm).
pub(crate) fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = (x.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    x.broadcast_div(&n)
}
