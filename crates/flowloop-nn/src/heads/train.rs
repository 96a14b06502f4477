//! Dual-task training: data interface, AdamW with a warm-up + cosine schedule, gradient
//! clipping, checkpoints that resume exactly, and evaluation.
//!
//! A step draws the VO batch and the place batch of its index from a [`TrainingData`] source
//! (which must make them a function of the step index and its own seed, so that a resumed run
//! sees the same data), computes `L = w_f L_flow + w_p L_pose + w_v L_vpr` (paper A: `1/20, 1, 1`),
//! clips the global gradient norm and applies AdamW
//! (`m = b1 m + (1-b1) g`, `v = b2 v + (1-b2) g^2`,
//! `theta = theta (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps)`).
//! A checkpoint holds the parameters, both moment tensors per parameter and the step counter,
//! so `k` steps, save, load, `k'` more steps equals `k + k'` steps bit for bit.

use super::loss::{MultiSimilarity, multi_similarity_loss, pose_loss};
use super::net::{
    CONFIG_METADATA_KEY, DualTaskNet, intrinsics_tensor, safetensors_bytes, write_atomic,
};
use super::{FlowSample, ModelConfig, frame_to_tensor};
use crate::flow::{
    FlowError, ParamStore, SEQUENCE_GAMMA, end_point_error, normalised_sequence_loss, sequence_loss,
};
use candle_core::{DType, Device, Tensor, Var};
use flowloop_geometry::{PinholeIntrinsics, Se3, Vec3, so3_log};
use flowloop_io::formats::FlowField;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One training or evaluation pair.
#[derive(Clone, Debug)]
pub struct PairSample {
    /// Frame 0.
    pub img0: image::RgbImage,
    /// Frame 1 (same size).
    pub img1: image::RgbImage,
    /// Ground-truth flow from frame 0 to frame 1 (non-finite or > 1e9: unknown).
    pub flow: FlowField,
    /// Camera of both frames at the image size.
    pub intrinsics: PinholeIntrinsics,
    /// Ground-truth motion `cam0_from_cam1`.
    pub cam0_from_cam1: Se3,
}

/// A batch of places: `labels[i]` is the place of `images[i]` (all images the same size).
#[derive(Clone, Debug, Default)]
pub struct PlaceBatch {
    /// The images.
    pub images: Vec<image::RgbImage>,
    /// Place label per image.
    pub labels: Vec<usize>,
}

/// Everything one step trains on.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// VO pairs (all the same size).
    pub pairs: Vec<PairSample>,
    /// Flow-only pairs (the size of the VO pairs): they add to the flow loss, not to the pose
    /// loss.
    pub flow_pairs: Vec<FlowSample>,
    /// Place batch (may be empty: no place loss).
    pub places: PlaceBatch,
}

/// A source of training data.
pub trait TrainingData {
    /// The batch of step `step`; must depend only on `step` (and the source's seed).
    ///
    /// # Errors
    /// A data-generation failure.
    fn batch(&mut self, step: u64) -> Result<Batch, FlowError>;
    /// Held-out pairs for periodic evaluation (fixed).
    ///
    /// # Errors
    /// A data-generation failure.
    fn eval_pairs(&mut self) -> Result<Vec<PairSample>, FlowError>;
    /// Held-out flow-only pairs for periodic evaluation (fixed; none by default).
    ///
    /// # Errors
    /// A data-generation failure.
    fn eval_flow_pairs(&mut self) -> Result<Vec<FlowSample>, FlowError> {
        Ok(Vec::new())
    }
}

/// Training hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Total steps of the schedule.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup: u64,
    /// Final learning rate as a fraction of `lr` (cosine decay).
    pub final_lr_fraction: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// AdamW betas.
    pub betas: [f64; 2],
    /// AdamW epsilon.
    pub eps: f64,
    /// Global gradient-norm clip (0: none).
    pub clip: f64,
    /// Decoder iterations during training.
    pub iters: usize,
    /// Loss weights `[flow, pose, vpr]`.
    pub weights: [f64; 3],
    /// Parameter initialisation seed.
    pub seed: u64,
    /// Keep the pose and place losses out of the shared backbone: the pose head reads a
    /// detached flow and detached frame-0 features, and the place descriptor detached features,
    /// so only the flow loss trains the encoder, correlation features, cost encoder and decoder.
    #[serde(default)]
    pub isolate_heads: bool,
    /// Flow loss per pair: the mean L1 error over the pair's valid pixels divided by the mean
    /// ground-truth displacement there (at least 1 px), averaged over pairs, so pairs with tens
    /// of pixels of motion do not drown the small ones. `false`: the mean L1 error over all
    /// pixels of the batch (invalid ones count as 0), paper A's loss.
    #[serde(default)]
    pub normalised_flow_loss: bool,
}

impl Default for TrainConfig {
    /// FlowFormer's AdamW (wd 1e-4, eps 1e-8, clip 1.0), peak lr 3e-4, paper A's loss weights.
    fn default() -> Self {
        Self {
            steps: 100_000,
            lr: 3e-4,
            warmup: 500,
            final_lr_fraction: 0.05,
            weight_decay: 1e-4,
            betas: [0.9, 0.999],
            eps: 1e-8,
            clip: 1.0,
            iters: 4,
            weights: [1.0 / 20.0, 1.0, 1.0],
            seed: 0,
            isolate_heads: false,
            normalised_flow_loss: false,
        }
    }
}

impl TrainConfig {
    /// The learning rate at `step` (0-based): linear warm-up, then cosine decay to
    /// `final_lr_fraction * lr` at `steps`.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.steps.saturating_sub(self.warmup).max(1) as f64;
        let p = ((step - self.warmup) as f64 / span).min(1.0);
        let lo = self.lr * self.final_lr_fraction;
        lo + 0.5 * (self.lr - lo) * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// Losses of one step (the weighted terms' raw values).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepLosses {
    /// Step index (0-based) that produced these losses.
    pub step: u64,
    /// Flow sequence loss (before the 1/20 weight).
    pub flow: f64,
    /// Pose loss.
    pub pose: f64,
    /// Multi-similarity loss (0 without a place batch).
    pub vpr: f64,
    /// Weighted total.
    pub total: f64,
    /// End-point error of the final prediction (pixels).
    pub epe: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Fraction of place anchors with a mined pair.
    pub mined: f64,
}

/// Metrics on evaluation pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Number of pairs.
    pub pairs: usize,
    /// Mean end-point error (pixels) over pixels with known flow.
    pub epe: f64,
    /// Mean end-point error of predicting zero flow (pixels), for comparison.
    pub zero_epe: f64,
    /// Mean rotation error (degrees): angle of `R_est^T R_gt`.
    pub rot_deg: f64,
    /// Mean translation direction error (degrees), over pairs with a non-zero GT translation.
    pub trans_dir_deg: f64,
}

/// Flow metrics on flow-only pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FlowEvalReport {
    /// Number of pairs.
    pub pairs: usize,
    /// Mean end-point error (pixels) over pixels with known flow.
    pub epe: f64,
    /// Mean end-point error of predicting zero flow (pixels).
    pub zero_epe: f64,
}

/// The motion `[t; r]` (metres, radians) of `cam0_from_cam1`, as TartanVO's `SE2se`.
pub fn motion_from_poses(cam0_from_cam1: &Se3) -> [f64; 6] {
    let t = cam0_from_cam1.translation;
    let r = so3_log(&cam0_from_cam1.rotation);
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

struct AdamState {
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: u64,
}

/// A saved training state.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Steps done.
    pub step: u64,
    /// Wall time spent training so far (seconds).
    pub elapsed_s: f64,
    /// Training configuration.
    pub train: TrainConfig,
    /// Model configuration.
    pub model: ModelConfig,
}

const CKPT_META_KEY: &str = "flowloop.checkpoint";

/// The training loop state.
pub struct Trainer {
    net: DualTaskNet,
    store: ParamStore,
    adam: AdamState,
    cfg: TrainConfig,
    model_cfg: ModelConfig,
    step: u64,
    elapsed_s: f64,
    device: Device,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .field("parameters", &self.store.num_parameters())
            .finish()
    }
}

/// Stacks images `[B, 3, H, W]`.
fn images_tensor(imgs: &[&image::RgbImage], dev: &Device) -> candle_core::Result<Tensor> {
    let ts = imgs
        .iter()
        .map(|i| frame_to_tensor(i, dev))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::stack(&ts, 0)
}

/// Ground truth flow `[B, 2, H, W]` (unknown set to 0) and validity `[B, 1, H, W]` of flow
/// fields of one size.
fn flow_tensors(flows: &[&FlowField], dev: &Device) -> candle_core::Result<(Tensor, Tensor)> {
    let (w, h) = (flows[0].width, flows[0].height);
    let mut f = Vec::with_capacity(flows.len() * 2 * w * h);
    let mut valid = Vec::with_capacity(flows.len() * w * h);
    for p in flows {
        let d = &p.data;
        let ok = |i: usize| {
            let (u, v) = (d[2 * i], d[2 * i + 1]);
            u.is_finite() && v.is_finite() && u.abs() < 400.0 && v.abs() < 400.0
        };
        for c in 0..2 {
            for i in 0..w * h {
                f.push(if ok(i) { d[2 * i + c] } else { 0.0 });
            }
        }
        for i in 0..w * h {
            valid.push(if ok(i) { 1.0f32 } else { 0.0 });
        }
    }
    Ok((
        Tensor::from_vec(f, (flows.len(), 2, h, w), dev)?,
        Tensor::from_vec(valid, (flows.len(), 1, h, w), dev)?,
    ))
}

/// The images and flow of a pair, whatever its kind.
type PairParts<'a> = (&'a image::RgbImage, &'a image::RgbImage, &'a FlowField);

fn parts_of(batch: &Batch) -> Vec<PairParts<'_>> {
    let vo = batch.pairs.iter().map(|p| (&p.img0, &p.img1, &p.flow));
    let fl = batch.flow_pairs.iter().map(|p| (&p.img0, &p.img1, &p.flow));
    vo.chain(fl).collect()
}

fn check_batch(pairs: &[PairParts<'_>]) -> Result<(u32, u32), FlowError> {
    let first = pairs
        .first()
        .ok_or_else(|| FlowError::Input("empty VO batch".into()))?;
    let (w, h) = first.0.dimensions();
    for (i, (img0, img1, flow)) in pairs.iter().enumerate() {
        if img0.dimensions() != (w, h)
            || img1.dimensions() != (w, h)
            || (flow.width, flow.height) != (w as usize, h as usize)
        {
            return Err(FlowError::Input(format!(
                "pair {i}: images and flow must all be {w}x{h}"
            )));
        }
    }
    if w % 8 != 0 || h % 8 != 0 {
        return Err(FlowError::Input(format!(
            "training images must have sides that are multiples of 8, got {w}x{h}"
        )));
    }
    Ok((w, h))
}

/// Rotation and translation-direction errors (degrees) of estimated vs true `cam0_from_cam1`.
pub(crate) fn pose_errors(est: &Se3, gt: &Se3) -> (f64, Option<f64>) {
    let dr = est.rotation.inverse() * gt.rotation;
    let rot = dr.angle().to_degrees();
    let (a, b) = (est.translation, gt.translation);
    let tdir = if a.norm() > 1e-12 && b.norm() > 1e-12 {
        Some(
            (a.dot(&b) / (a.norm() * b.norm()))
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees(),
        )
    } else {
        None
    };
    (rot, tdir)
}

/// `cam0_from_cam1` (unit translation) from a predicted motion in pose_std units.
pub(crate) fn se3_from_prediction(pred: &[f32], pose_std: &[f64; 6]) -> Se3 {
    let v: Vec<f64> = (0..6).map(|i| f64::from(pred[i]) * pose_std[i]).collect();
    let t = Vec3::new(v[0], v[1], v[2]);
    let t = if t.norm() > 0.0 { t / t.norm() } else { t };
    Se3::new(flowloop_geometry::so3_exp(&Vec3::new(v[3], v[4], v[5])), t)
}

impl Trainer {
    /// A fresh trainer (parameters initialised from `train.seed`).
    ///
    /// # Errors
    /// [`FlowError::Config`] for an inconsistent configuration.
    pub fn new(
        model: &ModelConfig,
        train: &TrainConfig,
        device: &Device,
    ) -> Result<Self, FlowError> {
        let (net, store) = DualTaskNet::init(model, train.seed, device)?;
        let vars = store.vars();
        let mut names = Vec::with_capacity(vars.len());
        let mut vs = Vec::with_capacity(vars.len());
        let mut m = Vec::with_capacity(vars.len());
        let mut v = Vec::with_capacity(vars.len());
        for (n, var) in vars {
            m.push(Tensor::zeros(var.shape(), DType::F32, device)?);
            v.push(Tensor::zeros(var.shape(), DType::F32, device)?);
            names.push(n);
            vs.push(var);
        }
        Ok(Self {
            net,
            store,
            adam: AdamState {
                names,
                vars: vs,
                m,
                v,
                t: 0,
            },
            cfg: train.clone(),
            model_cfg: model.clone(),
            step: 0,
            elapsed_s: 0.0,
            device: device.clone(),
        })
    }

    /// A fresh trainer (new optimiser state, step 0) whose parameters are those of the weight
    /// file `path` (fine-tuning); the file's configuration must equal `model`.
    ///
    /// # Errors
    /// [`FlowError::Weights`] naming a missing, mis-shaped or unexpected tensor, [`FlowError::Io`].
    pub fn init_from(
        path: &Path,
        model: &ModelConfig,
        train: &TrainConfig,
        device: &Device,
    ) -> Result<Self, FlowError> {
        let werr = |m: String| FlowError::Weights {
            path: path.to_path_buf(),
            message: m,
        };
        let bytes = read_file(path)?;
        // Validates the stored configuration against `model`.
        DualTaskNet::from_safetensors_bytes(&bytes, path, Some(model), device)?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device)
            .map_err(|e| werr(format!("cannot read tensors: {e}")))?;
        let tr = Self::new(model, train, device)?;
        tr.store
            .assign(&tensors.into_iter().collect())
            .map_err(werr)?;
        Ok(tr)
    }

    /// Resumes from a checkpoint written by [`Trainer::save_checkpoint`]; `steps` (if given)
    /// replaces the schedule length.
    ///
    /// # Errors
    /// [`FlowError::Weights`] naming a missing or mis-shaped tensor, [`FlowError::Io`].
    pub fn resume(path: &Path, steps: Option<u64>, device: &Device) -> Result<Self, FlowError> {
        let werr = |m: String| FlowError::Weights {
            path: path.to_path_buf(),
            message: m,
        };
        let bytes = read_file(path)?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| werr(format!("cannot read safetensors header: {e}")))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(CKPT_META_KEY))
            .ok_or_else(|| werr(format!("no `{CKPT_META_KEY}` metadata: not a checkpoint")))?;
        let ck: Checkpoint = serde_json::from_str(json)
            .map_err(|e| werr(format!("malformed checkpoint metadata: {e}")))?;
        let mut train = ck.train.clone();
        if let Some(s) = steps {
            train.steps = s;
        }
        let mut tr = Self::new(&ck.model, &train, device)?;
        let mut all = candle_core::safetensors::load_buffer(&bytes, device)
            .map_err(|e| werr(format!("cannot read tensors: {e}")))?;
        let mut params = HashMap::new();
        for n in &tr.adam.names {
            if let Some(t) = all.remove(n) {
                params.insert(n.clone(), t);
            }
        }
        tr.store.assign(&params).map_err(werr)?;
        for (i, n) in tr.adam.names.iter().enumerate() {
            for (key, slot) in [
                (format!("adam.m.{n}"), &mut tr.adam.m[i]),
                (format!("adam.v.{n}"), &mut tr.adam.v[i]),
            ] {
                let t = all
                    .remove(&key)
                    .ok_or_else(|| werr(format!("missing tensor `{key}`")))?;
                if t.shape() != tr.adam.vars[i].shape() {
                    return Err(werr(format!(
                        "tensor `{key}` has shape {:?}, expected {:?}",
                        t.shape(),
                        tr.adam.vars[i].shape()
                    )));
                }
                *slot = t;
            }
        }
        if let Some(extra) = all.keys().next() {
            return Err(werr(format!("unexpected tensor `{extra}`")));
        }
        tr.adam.t = ck.step;
        tr.step = ck.step;
        tr.elapsed_s = ck.elapsed_s;
        Ok(tr)
    }

    /// Writes parameters, optimiser moments and the step counter.
    ///
    /// # Errors
    /// [`FlowError::Io`] or [`FlowError::Weights`].
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), FlowError> {
        let mut tensors: BTreeMap<String, Tensor> = self.store.tensors();
        for (i, n) in self.adam.names.iter().enumerate() {
            tensors.insert(format!("adam.m.{n}"), self.adam.m[i].clone());
            tensors.insert(format!("adam.v.{n}"), self.adam.v[i].clone());
        }
        let ck = Checkpoint {
            step: self.step,
            elapsed_s: self.elapsed_s,
            train: self.cfg.clone(),
            model: self.model_cfg.clone(),
        };
        let mut meta = HashMap::new();
        meta.insert(CKPT_META_KEY.to_string(), to_json(&ck, path)?);
        meta.insert(
            CONFIG_METADATA_KEY.to_string(),
            to_json(&self.model_cfg, path)?,
        );
        let bytes = safetensors_bytes(&tensors, meta, path)?;
        write_atomic(path, &bytes)
    }

    /// Writes the inference weights (parameters and model configuration, plus `extra` metadata).
    ///
    /// # Errors
    /// [`FlowError::Io`] or [`FlowError::Weights`].
    pub fn save_weights(&self, path: &Path, extra: &[(String, String)]) -> Result<(), FlowError> {
        super::net::save_weights(&self.store, &self.model_cfg, extra, path)
    }

    /// Steps done so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Training wall time so far (seconds), including resumed runs.
    pub fn elapsed_s(&self) -> f64 {
        self.elapsed_s
    }

    /// The training configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The network being trained.
    pub fn net(&self) -> &DualTaskNet {
        &self.net
    }

    /// The parameters.
    pub fn params(&self) -> &ParamStore {
        &self.store
    }

    /// Draws the batch of the current step from `data` and trains on it.
    ///
    /// # Errors
    /// Data or tensor errors.
    pub fn train_step(&mut self, data: &mut dyn TrainingData) -> Result<StepLosses, FlowError> {
        let batch = data.batch(self.step)?;
        self.train_on(&batch)
    }

    /// Losses of `batch` with the current parameters and the autograd graph (no update).
    fn losses(&self, batch: &Batch) -> Result<(Tensor, StepLosses), FlowError> {
        let parts = parts_of(batch);
        let (w, h) = check_batch(&parts)?;
        let dev = &self.device;
        let img0: Vec<&image::RgbImage> = parts.iter().map(|p| p.0).collect();
        let img1: Vec<&image::RgbImage> = parts.iter().map(|p| p.1).collect();
        let t0 = images_tensor(&img0, dev)?;
        let t1 = images_tensor(&img1, dev)?;
        let flows: Vec<&FlowField> = parts.iter().map(|p| p.2).collect();
        let (gt, valid) = flow_tensors(&flows, dev)?;
        // The flow-only pairs have no camera; their pose outputs are not used, so any camera
        // of the right size does for the intrinsics layer.
        let any_cam = batch.pairs.first().map_or_else(
            || PinholeIntrinsics::from_hfov(w, h, 90.0),
            |p| p.intrinsics,
        );
        let cams: Vec<PinholeIntrinsics> = batch
            .pairs
            .iter()
            .map(|p| p.intrinsics)
            .chain(batch.flow_pairs.iter().map(|_| any_cam))
            .collect();
        let stride = self.model_cfg.heads.pose.input_stride;
        let intr = intrinsics_tensor(&cams, h as usize, w as usize, stride, dev)?;
        let std = self.model_cfg.heads.pose_std;
        let mut motion = Vec::with_capacity(batch.pairs.len() * 6);
        for p in &batch.pairs {
            let m = motion_from_poses(&p.cam0_from_cam1);
            for i in 0..6 {
                motion.push((m[i] / std[i]) as f32);
            }
        }
        let gt_motion = Tensor::from_vec(motion, (batch.pairs.len(), 6), dev)?;
        let isolate = self.cfg.isolate_heads;
        let out = self
            .net
            .forward_train(&t0, &t1, &intr, self.cfg.iters, isolate)?;
        let l_flow = if self.cfg.normalised_flow_loss {
            normalised_sequence_loss(&out.flow.predictions, &gt, &valid, SEQUENCE_GAMMA)?
        } else {
            sequence_loss(&out.flow.predictions, &gt, Some(&valid), SEQUENCE_GAMMA)?
        };
        let [wf, wp, wv] = self.cfg.weights;
        // Only terms with a positive weight enter the graph, so a zero weight leaves the
        // parameters that only that term reaches without a gradient (and without an update).
        let mut terms: Vec<Tensor> = Vec::with_capacity(3);
        if wf > 0.0 {
            terms.push((&l_flow * wf)?);
        }
        let mut pose = 0.0;
        if !batch.pairs.is_empty() {
            let l_pose = pose_loss(&out.pose.narrow(0, 0, batch.pairs.len())?, &gt_motion)?;
            pose = f64::from(l_pose.to_scalar::<f32>()?);
            if wp > 0.0 {
                terms.push((&l_pose * wp)?);
            }
        }
        let mut vpr = 0.0;
        let mut mined = 0.0;
        if !batch.places.images.is_empty() {
            let refs: Vec<&image::RgbImage> = batch.places.images.iter().collect();
            let (pw, ph) = refs[0].dimensions();
            if refs.iter().any(|i| i.dimensions() != (pw, ph)) || pw % 8 != 0 || ph % 8 != 0 {
                return Err(FlowError::Input(
                    "place images must share one size with sides multiple of 8".into(),
                ));
            }
            let imgs = images_tensor(&refs, dev)?;
            let features = self.net.flow_net().features(&imgs)?;
            let features = if isolate { features.detach() } else { features };
            let desc = self.net.descriptor_from_features(&features)?;
            let ms =
                multi_similarity_loss(&desc, &batch.places.labels, MultiSimilarity::default())?;
            vpr = f64::from(ms.loss.to_scalar::<f32>()?);
            mined = ms.mined_fraction;
            if wv > 0.0 {
                terms.push((ms.loss * wv)?);
            }
        }
        let mut terms = terms.into_iter();
        let Some(first) = terms.next() else {
            return Err(FlowError::Input(
                "no loss term with a positive weight for this batch".into(),
            ));
        };
        let total = terms.try_fold(first, |a, t| a + t)?;
        let epe = match out.flow.predictions.last() {
            Some(p) => end_point_error(p, &gt, Some(&valid))?,
            None => 0.0,
        };
        let losses = StepLosses {
            step: self.step,
            flow: f64::from(l_flow.to_scalar::<f32>()?),
            pose,
            vpr,
            total: f64::from(total.to_scalar::<f32>()?),
            epe,
            grad_norm: 0.0,
            lr: self.cfg.lr_at(self.step),
            mined,
        };
        Ok((total, losses))
    }

    /// Gradients of the total loss of `batch` for every parameter, by name (for tests and
    /// diagnostics; parameters without a gradient are absent).
    ///
    /// # Errors
    /// Data or tensor errors.
    pub fn gradients(&self, batch: &Batch) -> Result<BTreeMap<String, Tensor>, FlowError> {
        let (total, _) = self.losses(batch)?;
        let grads = total.backward()?;
        let mut out = BTreeMap::new();
        for (n, v) in self.adam.names.iter().zip(&self.adam.vars) {
            if let Some(g) = grads.get(v.as_tensor()) {
                out.insert(n.clone(), g.clone());
            }
        }
        Ok(out)
    }

    /// One optimisation step on `batch`.
    ///
    /// # Errors
    /// Data or tensor errors.
    pub fn train_on(&mut self, batch: &Batch) -> Result<StepLosses, FlowError> {
        let t_start = std::time::Instant::now();
        let (total, mut losses) = self.losses(batch)?;
        if !losses.total.is_finite() {
            return Err(FlowError::Input(format!(
                "non-finite loss at step {}: {losses:?}",
                self.step
            )));
        }
        let grads = total.backward()?;
        let mut sq = 0.0f64;
        let mut gs: Vec<Option<Tensor>> = Vec::with_capacity(self.adam.vars.len());
        for v in &self.adam.vars {
            let g = grads.get(v.as_tensor()).cloned();
            if let Some(g) = &g {
                sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
            gs.push(g);
        }
        let norm = sq.sqrt();
        losses.grad_norm = norm;
        let scale = if self.cfg.clip > 0.0 && norm > self.cfg.clip {
            self.cfg.clip / norm
        } else {
            1.0
        };
        let lr = self.cfg.lr_at(self.step);
        self.adam.t += 1;
        let [b1, b2] = self.cfg.betas;
        let bc1 = 1.0 - b1.powi(self.adam.t as i32);
        let bc2 = 1.0 - b2.powi(self.adam.t as i32);
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            let g = (g * scale)?;
            let m = ((&self.adam.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.adam.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let var = &self.adam.vars[i];
            let upd = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.cfg.eps)?)?;
            let theta = ((var.as_tensor() * (1.0 - lr * self.cfg.weight_decay))? - (upd * lr)?)?;
            var.set(&theta)?;
            self.adam.m[i] = m;
            self.adam.v[i] = v;
        }
        self.step += 1;
        self.elapsed_s += t_start.elapsed().as_secs_f64();
        Ok(losses)
    }

    /// Mean flow EPE and zero-flow EPE on flow-only `pairs` (`iters` decoder iterations).
    ///
    /// # Errors
    /// Data or tensor errors.
    pub fn evaluate_flow(
        &self,
        pairs: &[FlowSample],
        iters: usize,
    ) -> Result<FlowEvalReport, FlowError> {
        evaluate_flow_net(&self.net, pairs, iters, &self.device)
    }

    /// Evaluates flow EPE and relative-pose errors on `pairs` (`iters` decoder iterations).
    ///
    /// # Errors
    /// Data or tensor errors.
    pub fn evaluate(&self, pairs: &[PairSample], iters: usize) -> Result<EvalReport, FlowError> {
        evaluate_net(&self.net, pairs, iters, &self.device)
    }
}

/// Mean flow EPE and zero-flow EPE of `net` on flow-only `pairs` (`iters` decoder iterations),
/// over the pixels whose ground truth is known; the trainer's held-out layered evaluation.
///
/// # Errors
/// Data or tensor errors.
pub fn evaluate_flow_net(
    net: &DualTaskNet,
    pairs: &[FlowSample],
    iters: usize,
    dev: &Device,
) -> Result<FlowEvalReport, FlowError> {
    let mut r = FlowEvalReport::default();
    for p in pairs {
        let (w, h) = check_batch(&[(&p.img0, &p.img1, &p.flow)])?;
        let t0 = images_tensor(&[&p.img0], dev)?;
        let t1 = images_tensor(&[&p.img1], dev)?;
        let (out, _, _) = net.flow_net().forward(&t0, &t1, iters, false)?;
        let (gt, valid) = flow_tensors(&[&p.flow], dev)?;
        let pred = out.final_flow()?.detach();
        debug_assert_eq!(pred.dims4()?, (1, 2, h as usize, w as usize));
        r.epe += end_point_error(&pred, &gt, Some(&valid))?;
        r.zero_epe += end_point_error(&pred.zeros_like()?, &gt, Some(&valid))?;
        r.pairs += 1;
    }
    if r.pairs > 0 {
        r.epe /= r.pairs as f64;
        r.zero_epe /= r.pairs as f64;
    }
    Ok(r)
}

/// Flow EPE (vs. zero-flow EPE, over the pixels whose ground truth is known: in view and not
/// occluded for the synthetic VO pairs) and relative-pose errors of `net` on `pairs`, one pair
/// at a time; the trainer's held-out evaluation.
///
/// # Errors
/// Data or tensor errors.
pub fn evaluate_net(
    net: &DualTaskNet,
    pairs: &[PairSample],
    iters: usize,
    dev: &Device,
) -> Result<EvalReport, FlowError> {
    let mut r = EvalReport::default();
    let mut n_t = 0usize;
    let std = net.config().heads.pose_std;
    for p in pairs {
        let (w, h) = check_batch(&[(&p.img0, &p.img1, &p.flow)])?;
        let t0 = images_tensor(&[&p.img0], dev)?;
        let t1 = images_tensor(&[&p.img1], dev)?;
        let intr = net.intrinsics_input(&[p.intrinsics], h as usize, w as usize, dev)?;
        let out = net.forward(&t0, &t1, &intr, iters, false)?;
        let (gt, valid) = flow_tensors(&[&p.flow], dev)?;
        let pred = out.flow.final_flow()?.detach();
        r.epe += end_point_error(&pred, &gt, Some(&valid))?;
        r.zero_epe += end_point_error(&pred.zeros_like()?, &gt, Some(&valid))?;
        let pv = out.pose.detach().flatten_all()?.to_vec1::<f32>()?;
        let est = se3_from_prediction(&pv, &std);
        let (rot, tdir) = pose_errors(&est, &p.cam0_from_cam1);
        r.rot_deg += rot;
        if let Some(t) = tdir {
            r.trans_dir_deg += t;
            n_t += 1;
        }
        r.pairs += 1;
    }
    if r.pairs > 0 {
        let n = r.pairs as f64;
        r.epe /= n;
        r.zero_epe /= n;
        r.rot_deg /= n;
    }
    if n_t > 0 {
        r.trans_dir_deg /= n_t as f64;
    }
    Ok(r)
}

fn read_file(path: &Path) -> Result<Vec<u8>, FlowError> {
    std::fs::read(path).map_err(|e| FlowError::Io {
        path: path.to_path_buf(),
        source: e,
    })
}

fn to_json<T: Serialize>(v: &T, path: &Path) -> Result<String, FlowError> {
    serde_json::to_string(v).map_err(|e| FlowError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        let c = TrainConfig {
            steps: 1000,
            warmup: 100,
            lr: 1e-3,
            final_lr_fraction: 0.1,
            ..TrainConfig::default()
        };
        assert!((c.lr_at(0) - 1e-5).abs() < 1e-12);
        assert!((c.lr_at(99) - 1e-3).abs() < 1e-12);
        assert!((c.lr_at(100) - 1e-3).abs() < 1e-12);
        assert!((c.lr_at(1000) - 1e-4).abs() < 1e-12);
        assert!(c.lr_at(550) < 1e-3 && c.lr_at(550) > 1e-4);
    }

    #[test]
    fn pose_errors_of_known_rotation_and_direction() {
        let gt = Se3::new(
            flowloop_geometry::so3_exp(&Vec3::new(0.0, 0.1, 0.0)),
            Vec3::new(0.0, 0.0, 1.0),
        );
        let est = Se3::new(
            flowloop_geometry::so3_exp(&Vec3::new(0.0, 0.1 + 2f64.to_radians(), 0.0)),
            Vec3::new(1.0, 0.0, 1.0),
        );
        let (r, t) = pose_errors(&est, &gt);
        assert!((r - 2.0).abs() < 1e-9);
        assert!((t.unwrap() - 45.0).abs() < 1e-9);
    }
}
