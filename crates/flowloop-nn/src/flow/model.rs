//! The flow network: encoder, correlation, latent cost encoding, iterative decoder.

use super::corr::{CorrPyramid, all_pairs_correlation};
use super::cost::LatentCostEncoder;
use super::decoder::Decoder;
use super::encoder::TwinsEncoder;
use super::nn::Conv;
use super::{FlowConfig, FlowError};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// An image encoded once, reusable as the first or the second frame of a pair.
#[derive(Clone, Debug)]
pub struct EncodedImage {
    /// Features `[B, feature_dim, H/8, W/8]` (correlation and place recognition).
    pub features: Tensor,
    /// Context `[B, hidden_dim + input_dim, H/8, W/8]`, needed when the image is the first frame
    /// of a pair (`None` when it was encoded only as a second frame).
    pub context: Option<Tensor>,
}

/// The output of [`FlowNet::forward`].
#[derive(Clone, Debug)]
pub struct FlowOutput {
    /// Full-resolution flow `[B, 2, H, W]` (pixels, `(u, v)`), one per iteration when all were
    /// asked for, else only the final one.
    pub predictions: Vec<Tensor>,
    /// The final flow at 1/8 resolution `[B, 2, H/8, W/8]`, in 1/8-grid pixels.
    pub flow_low: Tensor,
}

impl FlowOutput {
    /// The final full-resolution flow.
    ///
    /// # Errors
    /// If there is no prediction (zero iterations).
    pub fn final_flow(&self) -> Result<&Tensor> {
        self.predictions
            .last()
            .ok_or_else(|| candle_core::Error::Msg("the decoder ran zero iterations".into()))
    }
}

/// The flow network of paper A (FlowFormer-style, with Twins LSA/GSA in the cost encoder and
/// decoder). Images are `[B, 3, H, W]` with values in `[-1, 1]` and `H`, `W` multiples of 8.
#[derive(Clone, Debug)]
pub struct FlowNet {
    cfg: FlowConfig,
    encoder: TwinsEncoder,
    convertor: Conv,
    context_encoder: Option<TwinsEncoder>,
    context_proj: Option<Conv>,
    cost: LatentCostEncoder,
    decoder: Decoder,
}

impl FlowNet {
    /// Builds the network; weights come from `vb` (paths `encoder.*`, `context_encoder.*` or
    /// `context_proj.*`, `convertor.*`, `cost.*`, `decoder.*`).
    ///
    /// # Errors
    /// [`FlowError::Config`] for an inconsistent configuration, [`FlowError::Candle`] if a weight
    /// is missing or mis-shaped (the message names it).
    pub fn new(vb: VarBuilder, cfg: &FlowConfig) -> std::result::Result<Self, FlowError> {
        cfg.validate()?;
        let e = &cfg.encoder;
        let last = e.stages[e.stages.len() - 1].dim;
        let ctx_dim = cfg.decoder.hidden_dim + cfg.decoder.input_dim;
        let (context_encoder, context_proj) = if e.separate_context {
            (
                Some(TwinsEncoder::new(
                    vb.pp("context_encoder"),
                    &e.stages,
                    cfg.activation,
                )?),
                None,
            )
        } else {
            (
                None,
                Some(Conv::new(vb.pp("context_proj"), last, ctx_dim, 1, 1)?),
            )
        };
        Ok(Self {
            cfg: cfg.clone(),
            encoder: TwinsEncoder::new(vb.pp("encoder"), &e.stages, cfg.activation)?,
            convertor: Conv::full(
                vb.pp("convertor"),
                last,
                e.feature_dim,
                (1, 1),
                1,
                (0, 0),
                false,
            )?,
            context_encoder,
            context_proj,
            cost: LatentCostEncoder::new(vb.pp("cost"), &cfg.cost, cfg.activation)?,
            decoder: Decoder::new(vb.pp("decoder"), cfg)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// Encodes images `[B, 3, H, W]` (H, W multiples of 8).
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn encode(&self, images: &Tensor) -> Result<EncodedImage> {
        let (_, _, h, w) = images.dims4()?;
        if h % 8 != 0 || w % 8 != 0 || h == 0 || w == 0 {
            candle_core::bail!("image size {w}x{h} is not a positive multiple of 8");
        }
        let trunk = self.encoder.forward(images)?;
        let features = self.convertor.forward(&trunk)?;
        let context = self.context(images, &trunk)?;
        Ok(EncodedImage {
            features,
            context: Some(context),
        })
    }

    fn context(&self, images: &Tensor, trunk: &Tensor) -> Result<Tensor> {
        match (&self.context_encoder, &self.context_proj) {
            (Some(enc), _) => enc.forward(images),
            (None, Some(p)) => p.forward(trunk),
            (None, None) => candle_core::bail!("no context encoder"),
        }
    }

    /// Place-recognition features only (`[B, feature_dim, H/8, W/8]`).
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        let trunk = self.encoder.forward(images)?;
        self.convertor.forward(&trunk)
    }

    /// Flow from frame 0 to frame 1 given their encodings.
    ///
    /// # Errors
    /// Candle errors (mismatched shapes).
    pub fn flow_from_encoded(
        &self,
        e0: &EncodedImage,
        e1: &EncodedImage,
        iters: usize,
        all_predictions: bool,
    ) -> Result<FlowOutput> {
        let (b, _, h, w) = e0.features.dims4()?;
        let corr = all_pairs_correlation(&e0.features, &e1.features)?;
        let memory = self.cost.forward(&corr, b, h, w)?;
        let hd = self.cfg.decoder.hidden_dim;
        let ctx = e0.context.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("the first frame was encoded without its context".into())
        })?;
        let net = ctx.narrow(1, 0, hd)?.tanh()?;
        let inp = ctx.narrow(1, hd, self.cfg.decoder.input_dim)?.relu()?;
        let pyramid = CorrPyramid::from_features(
            &e0.features,
            &e1.features,
            &corr,
            self.cfg.decoder.corr_levels,
        )?;
        let out = self.decoder.forward(
            &pyramid,
            &memory,
            &net,
            &inp,
            b,
            h,
            w,
            iters.max(1),
            all_predictions,
        )?;
        Ok(FlowOutput {
            predictions: out.predictions,
            flow_low: out.flow_low,
        })
    }

    /// Flow from `img0` to `img1` (both `[B, 3, H, W]`, values in `[-1, 1]`, H and W multiples
    /// of 8), running both images through the feature encoder as one batch (a separate context
    /// encoder runs on `img0` only, so `img1`'s encoding then has no context).
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn forward(
        &self,
        img0: &Tensor,
        img1: &Tensor,
        iters: usize,
        all_predictions: bool,
    ) -> Result<(FlowOutput, EncodedImage, EncodedImage)> {
        let b = img0.dim(0)?;
        let (_, _, h, w) = img0.dims4()?;
        if h % 8 != 0 || w % 8 != 0 || h == 0 || w == 0 {
            candle_core::bail!("image size {w}x{h} is not a positive multiple of 8");
        }
        let trunk = self.encoder.forward(&Tensor::cat(&[img0, img1], 0)?)?;
        let features = self.convertor.forward(&trunk)?;
        let (c0, c1) = if self.context_encoder.is_some() {
            (self.context(img0, &trunk)?, None)
        } else {
            let c = self.context(img0, &trunk)?;
            (c.narrow(0, 0, b)?, Some(c.narrow(0, b, b)?))
        };
        let e0 = EncodedImage {
            features: features.narrow(0, 0, b)?,
            context: Some(c0),
        };
        let e1 = EncodedImage {
            features: features.narrow(0, b, b)?,
            context: c1,
        };
        let out = self.flow_from_encoded(&e0, &e1, iters, all_predictions)?;
        Ok((out, e0, e1))
    }
}
