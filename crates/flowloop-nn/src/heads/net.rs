//! The dual-task network: the flow network plus the triple head, and its weight files.

use super::ModelConfig;
use super::mixer::Mixer;
use super::pose::VoResNet;
use crate::flow::nn::Linear;
use crate::flow::{
    EncodedImage, FlowError, FlowNet, FlowOutput, ParamStore, first_unused, strict_var_builder,
};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use flowloop_geometry::PinholeIntrinsics;
use std::collections::HashMap;
use std::path::Path;

/// The metadata key under which a weight file stores its [`ModelConfig`] as JSON.
pub const CONFIG_METADATA_KEY: &str = "flowloop.model_config";

/// The translation and rotation MLPs of the triple head.
#[derive(Clone, Debug)]
struct Fc {
    layers: Vec<Linear>,
}

impl Fc {
    fn new(vb: VarBuilder, d_in: usize, hidden: &[usize], d_out: usize) -> Result<Self> {
        let mut layers = Vec::new();
        let mut c = d_in;
        for (i, &h) in hidden.iter().chain(std::iter::once(&d_out)).enumerate() {
            layers.push(Linear::with_init(
                vb.pp(format!("{i}")),
                c,
                h,
                true,
                candle_nn::init::DEFAULT_KAIMING_NORMAL,
            )?);
            c = h;
        }
        Ok(Self { layers })
    }
}

impl Module for Fc {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i + 1 < n {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// Everything one pair gives.
#[derive(Clone, Debug)]
pub struct PairOutput {
    /// The flow network's output.
    pub flow: FlowOutput,
    /// Motion `cam0_from_cam1` as `[t; r]` in `pose_std` units, `[B, 6]` (multiply by
    /// `pose_std` for metres up to scale and a rotation vector in radians).
    pub pose: Tensor,
    /// L2-normalised place descriptor of frame 0 `[B, D]`.
    pub descriptor0: Tensor,
    /// Encoding of frame 0.
    pub encoded0: EncodedImage,
    /// Encoding of frame 1.
    pub encoded1: EncodedImage,
}

/// Flow network + triple head (paper A's `VPRPosenet` on FlowFormer).
#[derive(Clone, Debug)]
pub struct DualTaskNet {
    cfg: ModelConfig,
    flow: FlowNet,
    local: VoResNet,
    mixer: Mixer,
    fc_t: Fc,
    fc_r: Fc,
}

impl DualTaskNet {
    /// Builds the network from `vb` (weights under `flow.*` and `head.*`).
    ///
    /// # Errors
    /// [`FlowError::Config`] for an inconsistent configuration; [`FlowError::Candle`] naming a
    /// missing or mis-shaped weight.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> std::result::Result<Self, FlowError> {
        cfg.validate()?;
        let h = &cfg.heads;
        let d = h.descriptor_dim();
        let hv = vb.pp("head");
        Ok(Self {
            cfg: cfg.clone(),
            flow: FlowNet::new(vb.pp("flow"), &cfg.flow)?,
            local: VoResNet::new(hv.pp("local"), &h.pose)?,
            mixer: Mixer::new(hv.pp("mixer"), cfg.flow.encoder.feature_dim, &h.mixer)?,
            fc_t: Fc::new(hv.pp("fc_trans"), d, &h.pose.fc, 3)?,
            fc_r: Fc::new(hv.pp("fc_rot"), d, &h.pose.fc, 3)?,
        })
    }

    /// A freshly initialised network for training, with its parameters (seeded).
    ///
    /// # Errors
    /// As [`DualTaskNet::new`].
    pub fn init(
        cfg: &ModelConfig,
        seed: u64,
        device: &Device,
    ) -> std::result::Result<(Self, ParamStore), FlowError> {
        let store = ParamStore::new(seed, device);
        let net = Self::new(store.var_builder(), cfg)?;
        Ok((net, store))
    }

    /// Loads constant weights from a safetensors buffer (`name` is used in error messages).
    /// The configuration stored in the file is used unless `cfg` is given; if both exist they
    /// must agree.
    ///
    /// # Errors
    /// [`FlowError::Weights`] naming a missing, mis-shaped or unexpected tensor, or a
    /// configuration mismatch.
    pub fn from_safetensors_bytes(
        bytes: &[u8],
        name: &Path,
        cfg: Option<&ModelConfig>,
        device: &Device,
    ) -> std::result::Result<Self, FlowError> {
        let werr = |m: String| FlowError::Weights {
            path: name.to_path_buf(),
            message: m,
        };
        let stored = stored_config(bytes).map_err(werr)?;
        let cfg = match (cfg, stored) {
            (Some(c), Some(s)) => {
                if *c != s {
                    return Err(werr(
                        "the configuration stored in the file differs from the requested one \
                         (different preset?)"
                            .into(),
                    ));
                }
                s
            }
            (Some(c), None) => c.clone(),
            (None, Some(s)) => s,
            (None, None) => {
                return Err(werr(format!(
                    "no `{CONFIG_METADATA_KEY}` metadata in the file: give the preset"
                )));
            }
        };
        let tensors = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| werr(format!("cannot read safetensors: {e}")))?;
        let names: Vec<String> = {
            let mut v: Vec<String> = tensors.keys().cloned().collect();
            v.sort();
            v
        };
        let (vb, used) = strict_var_builder(tensors, device);
        let net = Self::new(vb, &cfg).map_err(|e| match e {
            FlowError::Candle(c) => werr(c.to_string()),
            other => other,
        })?;
        if let Some(extra) = first_unused(&names, &used) {
            return Err(werr(format!(
                "unexpected tensor `{extra}` (not a parameter of this configuration)"
            )));
        }
        Ok(net)
    }

    /// Loads constant weights from a safetensors file.
    ///
    /// # Errors
    /// As [`DualTaskNet::from_safetensors_bytes`], plus [`FlowError::Io`].
    pub fn load(
        path: &Path,
        cfg: Option<&ModelConfig>,
        device: &Device,
    ) -> std::result::Result<Self, FlowError> {
        let bytes = std::fs::read(path).map_err(|e| FlowError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::from_safetensors_bytes(&bytes, path, cfg, device)
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The flow network.
    pub fn flow_net(&self) -> &FlowNet {
        &self.flow
    }

    /// L2-normalised place descriptors of backbone features `[B, C, h, w]`.
    ///
    /// # Errors
    /// Candle errors.
    pub fn descriptor_from_features(&self, features: &Tensor) -> Result<Tensor> {
        self.mixer.forward(features)
    }

    /// L2-normalised place descriptors of images `[B, 3, H, W]` (values in `[-1, 1]`, sides
    /// multiples of 8): backbone, then the feature mixer.
    ///
    /// # Errors
    /// Candle errors.
    pub fn descriptors(&self, images: &Tensor) -> Result<Tensor> {
        self.mixer.forward(&self.flow.features(images)?)
    }

    /// Motion `[B, 6]` (pose_std units) from the flow output, the intrinsics layer of the pose
    /// input (see [`DualTaskNet::intrinsics_input`]) and the descriptor of frame 0.
    ///
    /// # Errors
    /// Candle errors.
    pub fn pose_from_flow(
        &self,
        flow: &FlowOutput,
        intrinsics: &Tensor,
        descriptor0: &Tensor,
    ) -> Result<Tensor> {
        let f = if self.cfg.heads.pose.input_stride == 1 {
            flow.final_flow()?.clone()
        } else {
            (&flow.flow_low * 8.0)?
        };
        let x = Tensor::cat(&[&(f / 20.0)?, intrinsics], 1)?;
        let local = self.local.forward(&x)?;
        let fused = ((local + descriptor0)? * 0.5)?;
        Tensor::cat(&[self.fc_t.forward(&fused)?, self.fc_r.forward(&fused)?], 1)
    }

    /// The intrinsics layer at the pose head's input resolution for a batch of cameras, for
    /// network input of `h x w` pixels (`[B, 2, h/s, w/s]`, `s` = `pose.input_stride`): the
    /// TartanVO layer `((u - cx + 0.5)/fx, (v - cy + 0.5)/fy)` averaged over each `s x s` cell.
    ///
    /// # Errors
    /// Candle errors.
    pub fn intrinsics_input(
        &self,
        cams: &[PinholeIntrinsics],
        h: usize,
        w: usize,
        device: &Device,
    ) -> Result<Tensor> {
        intrinsics_tensor(cams, h, w, self.cfg.heads.pose.input_stride, device)
    }

    /// Full forward pass on a batch of pairs: flow (all iterations when `all_predictions`),
    /// motion and the descriptor of frame 0.
    ///
    /// # Errors
    /// Candle errors (shapes; sides must be multiples of 8).
    pub fn forward(
        &self,
        img0: &Tensor,
        img1: &Tensor,
        intrinsics: &Tensor,
        iters: usize,
        all_predictions: bool,
    ) -> Result<PairOutput> {
        let (flow, e0, e1) = self.flow.forward(img0, img1, iters, all_predictions)?;
        self.finish(flow, e0, e1, intrinsics)
    }

    /// [`DualTaskNet::forward`] with every prediction, for training. With `isolate_heads` the
    /// pose head and the descriptor read detached inputs (flow and frame-0 features), so their
    /// losses train the heads only and the flow loss alone trains the backbone.
    ///
    /// # Errors
    /// Candle errors (shapes; sides must be multiples of 8).
    pub fn forward_train(
        &self,
        img0: &Tensor,
        img1: &Tensor,
        intrinsics: &Tensor,
        iters: usize,
        isolate_heads: bool,
    ) -> Result<PairOutput> {
        let (flow, e0, e1) = self.flow.forward(img0, img1, iters, true)?;
        self.finish_with(flow, e0, e1, intrinsics, isolate_heads)
    }

    /// As [`DualTaskNet::forward`] from cached encodings.
    ///
    /// # Errors
    /// Candle errors.
    pub fn forward_encoded(
        &self,
        e0: &EncodedImage,
        e1: &EncodedImage,
        intrinsics: &Tensor,
        iters: usize,
        all_predictions: bool,
    ) -> Result<PairOutput> {
        let flow = self
            .flow
            .flow_from_encoded(e0, e1, iters, all_predictions)?;
        self.finish(flow, e0.clone(), e1.clone(), intrinsics)
    }

    fn finish(
        &self,
        flow: FlowOutput,
        e0: EncodedImage,
        e1: EncodedImage,
        intrinsics: &Tensor,
    ) -> Result<PairOutput> {
        self.finish_with(flow, e0, e1, intrinsics, false)
    }

    /// The heads on a flow output; with `detach` they read detached flow and features.
    fn finish_with(
        &self,
        flow: FlowOutput,
        e0: EncodedImage,
        e1: EncodedImage,
        intrinsics: &Tensor,
        detach: bool,
    ) -> Result<PairOutput> {
        let (descriptor0, pose) = if detach {
            let detached = FlowOutput {
                predictions: flow.predictions.iter().map(Tensor::detach).collect(),
                flow_low: flow.flow_low.detach(),
            };
            let d = self.mixer.forward(&e0.features.detach())?;
            let p = self.pose_from_flow(&detached, intrinsics, &d)?;
            (d, p)
        } else {
            let d = self.mixer.forward(&e0.features)?;
            let p = self.pose_from_flow(&flow, intrinsics, &d)?;
            (d, p)
        };
        Ok(PairOutput {
            flow,
            pose,
            descriptor0,
            encoded0: e0,
            encoded1: e1,
        })
    }
}

/// The intrinsics layer of each camera, averaged over `stride x stride` cells, for a network
/// input of `h x w` pixels: `[B, 2, h/stride, w/stride]`.
///
/// # Errors
/// Candle errors.
pub fn intrinsics_tensor(
    cams: &[PinholeIntrinsics],
    h: usize,
    w: usize,
    stride: usize,
    device: &Device,
) -> Result<Tensor> {
    let s = stride.max(1);
    let (hs, ws) = (h / s, w / s);
    let mut v = Vec::with_capacity(cams.len() * 2 * hs * ws);
    // Mean of (u - cx + 0.5) over u = s j .. s j + s - 1 is s j + (s - 1)/2 - cx + 0.5.
    let off = (s as f64 - 1.0) / 2.0 + 0.5;
    for k in cams {
        for _y in 0..hs {
            for x in 0..ws {
                v.push(((s as f64 * x as f64 + off - k.cx) / k.fx) as f32);
            }
        }
        for y in 0..hs {
            for _x in 0..ws {
                v.push(((s as f64 * y as f64 + off - k.cy) / k.fy) as f32);
            }
        }
    }
    Tensor::from_vec(v, (cams.len(), 2, hs, ws), device)
}

/// The configuration stored in a safetensors buffer, if any.
fn stored_config(bytes: &[u8]) -> std::result::Result<Option<ModelConfig>, String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| format!("cannot read safetensors header: {e}"))?;
    match meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CONFIG_METADATA_KEY))
    {
        Some(json) => serde_json::from_str(json)
            .map(Some)
            .map_err(|e| format!("malformed `{CONFIG_METADATA_KEY}` metadata: {e}")),
        None => Ok(None),
    }
}

/// Serialises named tensors (sorted by name) with `metadata` to safetensors bytes.
///
/// # Errors
/// [`FlowError::Weights`] if serialisation fails.
pub fn safetensors_bytes(
    tensors: &std::collections::BTreeMap<String, Tensor>,
    metadata: HashMap<String, String>,
    name: &Path,
) -> std::result::Result<Vec<u8>, FlowError> {
    let contiguous: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?.contiguous()?)))
        .collect::<Result<_>>()?;
    safetensors::serialize(
        contiguous.iter().map(|(k, t)| (k.as_str(), t)),
        Some(metadata),
    )
    .map_err(|e| FlowError::Weights {
        path: name.to_path_buf(),
        message: format!("cannot serialise: {e}"),
    })
}

/// Writes the parameters of `store` with the model configuration (and `extra` metadata) to a
/// safetensors file, atomically (temporary file + rename).
///
/// # Errors
/// [`FlowError::Io`] or [`FlowError::Weights`].
pub fn save_weights(
    store: &ParamStore,
    cfg: &ModelConfig,
    extra: &[(String, String)],
    path: &Path,
) -> std::result::Result<(), FlowError> {
    let mut meta = HashMap::new();
    meta.insert(
        CONFIG_METADATA_KEY.to_string(),
        serde_json::to_string(cfg).map_err(|e| FlowError::Weights {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?,
    );
    for (k, v) in extra {
        meta.insert(k.clone(), v.clone());
    }
    let bytes = safetensors_bytes(&store.tensors(), meta, path)?;
    write_atomic(path, &bytes)
}

/// Writes `bytes` to `path` through a temporary sibling file and a rename.
///
/// # Errors
/// [`FlowError::Io`].
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::result::Result<(), FlowError> {
    let io = |e| FlowError::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
