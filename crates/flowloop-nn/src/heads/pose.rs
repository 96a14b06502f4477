//! TartanVO's `VOFlowRes` residual network (the local branch of the triple head).
//!
//! Input `[B, 4, H, W]` = `[flow / 20, intrinsics layer]`. A stem of 3x3 convolutions with ReLU
//! (the first with stride 2 when the input is at full resolution), then stages of `BasicBlock`s
//! (`relu(conv3x3(stride)) -> conv3x3`, plus a 1x1 strided projection of the input when the shape
//! changes, then ReLU), each stage halving the resolution. The map is finally resampled (adaptive
//! average pooling) to a fixed `pool` grid and flattened, so any input size gives the same
//! feature length `channels * pool_h * pool_w` (TartanVO flattens a fixed-size map instead).

use super::PoseNetConfig;
use crate::flow::nn::{Conv, resample2d};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Clone, Debug)]
struct BasicBlock {
    conv1: Conv,
    conv2: Conv,
    down: Option<Conv>,
}

impl BasicBlock {
    fn new(vb: VarBuilder, c_in: usize, c_out: usize, stride: usize) -> Result<Self> {
        Ok(Self {
            conv1: Conv::kaiming(vb.pp("conv1"), c_in, c_out, 3, stride)?,
            conv2: Conv::kaiming(vb.pp("conv2"), c_out, c_out, 3, 1)?,
            down: if stride != 1 || c_in != c_out {
                Some(Conv::kaiming(vb.pp("downsample"), c_in, c_out, 1, stride)?)
            } else {
                None
            },
        })
    }
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x)?.relu()?)?;
        let sc = match &self.down {
            Some(d) => d.forward(x)?,
            None => x.clone(),
        };
        (y + sc)?.relu()
    }
}

/// The residual network, from `[B, 4, H, W]` to `[B, channels * pool_h * pool_w]`.
#[derive(Clone, Debug)]
pub(crate) struct VoResNet {
    stem: Vec<Conv>,
    blocks: Vec<BasicBlock>,
    pool: [usize; 2],
}

impl VoResNet {
    pub(crate) fn new(vb: VarBuilder, cfg: &PoseNetConfig) -> Result<Self> {
        let mut stem = Vec::new();
        let mut c = 4;
        for (i, &ch) in cfg.stem.iter().enumerate() {
            let stride = if i == 0 && cfg.input_stride == 1 {
                2
            } else {
                1
            };
            stem.push(Conv::kaiming(vb.pp(format!("stem.{i}")), c, ch, 3, stride)?);
            c = ch;
        }
        let mut blocks = Vec::new();
        for (s, &[n, ch]) in cfg.stages.iter().enumerate() {
            for i in 0..n {
                let stride = if i == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(
                    vb.pp(format!("layer{}.{i}", s + 1)),
                    c,
                    ch,
                    stride,
                )?);
                c = ch;
            }
        }
        Ok(Self {
            stem,
            blocks,
            pool: cfg.pool,
        })
    }
}

impl Module for VoResNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for c in &self.stem {
            x = c.forward(&x)?.relu()?;
        }
        for b in &self.blocks {
            x = b.forward(&x)?;
        }
        resample2d(&x, self.pool[0], self.pool[1])?.flatten_from(1)
    }
}
