//! Training of the teachers and the student (paper B, section III), on a [`PlaceSource`].
//!
//! **Teachers** (`n` APFormers, trained together on the same batches): the matching loss
//! ([`info_nce`], eq. 14) plus the hardest-positive global and local losses (eq. 12-13) on the
//! well-lit / hard view pairs of each place, plus teacher mutual learning (eq. 2): per frame the
//! teacher with the most peaked final attention map ([`best_teacher`]) is the target of the
//! others ([`teacher_mutual_loss`]).
//!
//! **Student** (one DSFormer applied to both views, the Siamese pair of shared weights; the
//! teachers are frozen): the matching losses between its two views, the symmetric KL mutual
//! learning of the two branches (`ℓ_ml`, eq. 11) and, depending on [`KdMode`], the soft KD term
//! on the well-lit branch and the hard KD term on the low-light branch against the teachers'
//! shared knowledge `S_j` of the *well-lit* view (eq. 1, 6, 7) with learnable importance factors
//! `φ_j` and HWGQ-quantised teacher activations. The student's maps are brought to the teachers'
//! channel counts by per-layer linear adapters (training only).

use super::distill::{
    attention_map, best_teacher, hardest_positive, hwgq, hwgq_step, info_nce, kd_loss,
    normalize_positions, shared_knowledge, symmetric_kl, teacher_mutual_loss,
};
use super::{NetOutput, VprNet, VprNetConfig};
use crate::flow::seeded_var_builder;
use crate::input::FrameImage;
use crate::place_recognition::PlaceError;
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

fn net_err(e: candle_core::Error) -> PlaceError {
    PlaceError::Network(e.to_string())
}

/// A batch of places: view `easy[i]` (well lit) and `hard[i]` (night, dusk or winter) show the
/// same place from the same pose; different `i` are different places.
#[derive(Clone, Debug)]
pub struct PlaceBatch {
    /// `[B, 3, H, W]` in `[0, 1]`.
    pub easy: Tensor,
    /// `[B, 3, H, W]` in `[0, 1]`.
    pub hard: Tensor,
}

/// Where training batches come from.
pub trait PlaceSource {
    /// `places` distinct places.
    ///
    /// # Errors
    /// [`PlaceError`] if the batch cannot be made.
    fn batch(&mut self, places: usize, rng: &mut ChaCha8Rng) -> Result<PlaceBatch, PlaceError>;
}

impl<T: PlaceSource + ?Sized> PlaceSource for &mut T {
    fn batch(&mut self, places: usize, rng: &mut ChaCha8Rng) -> Result<PlaceBatch, PlaceError> {
        (**self).batch(places, rng)
    }
}

/// An in-memory bank of places, each seen under several conditions from one pose.
#[derive(Clone, Debug)]
pub struct PlaceBank {
    height: usize,
    width: usize,
    /// Random photometric changes of the hard view (gamma, channel gains, noise).
    pub augment: bool,
    /// Random translation of the hard view by up to this many pixels in x and in y (edge
    /// pixels repeated): real traversals are never pixel-aligned.
    pub max_shift: usize,
    /// Random zoom of each view, independently: a crop of `1 / z` of the image, `z` uniform in
    /// `[1, 1 + max_zoom]`, at a random position, resized back (bilinear). The train is never at
    /// the same spot of the track, nor the car in the same lane (0: none).
    pub max_zoom: f32,
    /// Mirror both views of a place left-right with probability 1/2: a mirrored place is
    /// another plausible place, which doubles a small real bank.
    pub flip: bool,
    /// Places whose indices differ by at most this are never drawn into one batch (0: any).
    /// For real traversals, where neighbouring frames show nearly the same view and would be
    /// false negatives of each other.
    pub exclusion: usize,
    /// `images[p][c]`: place `p`, condition `c` (0 = the well-lit one), CHW `f32` in `[0, 1]`.
    images: Vec<Vec<Vec<f32>>>,
}

impl PlaceBank {
    /// An empty bank of `height x width` images.
    pub fn new(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            augment: true,
            max_shift: 0,
            max_zoom: 0.0,
            flip: false,
            exclusion: 0,
            images: Vec::new(),
        }
    }

    /// Adds a place: its well-lit view first, then the hard views (RGB, resized here).
    ///
    /// # Errors
    /// [`PlaceError::Params`] with fewer than two views.
    pub fn push(&mut self, views: &[image::RgbImage]) -> Result<(), PlaceError> {
        if views.len() < 2 {
            return Err(PlaceError::Params(
                "a place needs at least two views".into(),
            ));
        }
        let (h, w) = (self.height, self.width);
        let place = views
            .iter()
            .map(|img| {
                let small = image::imageops::resize(
                    img,
                    w as u32,
                    h as u32,
                    image::imageops::FilterType::Triangle,
                );
                let raw = small.as_raw();
                let mut chw = Vec::with_capacity(3 * h * w);
                for ch in 0..3 {
                    for p in 0..h * w {
                        chw.push(f32::from(raw[3 * p + ch]) / 255.0);
                    }
                }
                chw
            })
            .collect();
        self.images.push(place);
        Ok(())
    }

    /// A bank of the aligned pairs `(database[i], queries[i])` (two traversals of one route,
    /// same index = same place, as `flowloop vpr-eval` reads them): the database image is the
    /// well-lit view, the query the hard one.
    ///
    /// # Errors
    /// [`PlaceError::Params`] if the two lists differ in length or are empty.
    pub fn from_aligned(
        database: &[FrameImage],
        queries: &[FrameImage],
        height: usize,
        width: usize,
    ) -> Result<Self, PlaceError> {
        if database.len() != queries.len() || database.is_empty() {
            return Err(PlaceError::Params(format!(
                "aligned pairs need as many database as query images ({} vs {}), at least one",
                database.len(),
                queries.len()
            )));
        }
        let mut bank = Self::new(height, width);
        for (d, q) in database.iter().zip(queries) {
            bank.push(&[d.to_rgb(), q.to_rgb()])?;
        }
        Ok(bank)
    }

    /// Number of places.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// True if empty.
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }
}

impl PlaceSource for PlaceBank {
    fn batch(&mut self, places: usize, rng: &mut ChaCha8Rng) -> Result<PlaceBatch, PlaceError> {
        use rand::Rng;
        let n = self.images.len();
        if n < places || places == 0 {
            return Err(PlaceError::Params(format!(
                "batch of {places} places from a bank of {n}"
            )));
        }
        let idx = if self.exclusion == 0 {
            rand::seq::index::sample(rng, n, places).into_vec()
        } else {
            sample_apart(n, places, self.exclusion, rng)?
        };
        let (h, w) = (self.height, self.width);
        let mut easy = Vec::with_capacity(places * 3 * h * w);
        let mut hard = Vec::with_capacity(places * 3 * h * w);
        for &p in &idx {
            let views = &self.images[p];
            let mirror = self.flip && rng.random_bool(0.5);
            let start = easy.len();
            easy.extend_from_slice(&views[0]);
            self.geometric(&mut easy[start..], mirror, rng);
            let c = rng.random_range(1..views.len());
            let start = hard.len();
            if self.augment {
                augment(&views[c], h * w, rng, &mut hard);
            } else {
                hard.extend_from_slice(&views[c]);
            }
            if self.max_shift > 0 {
                let s = self.max_shift as i64;
                let (dx, dy) = (rng.random_range(-s..=s), rng.random_range(-s..=s));
                shift(&mut hard[start..], h, w, dx, dy);
            }
            self.geometric(&mut hard[start..], mirror, rng);
        }
        let dev = Device::Cpu;
        Ok(PlaceBatch {
            easy: Tensor::from_vec(easy, (places, 3, h, w), &dev).map_err(net_err)?,
            hard: Tensor::from_vec(hard, (places, 3, h, w), &dev).map_err(net_err)?,
        })
    }
}

impl PlaceBank {
    /// The mirror (when `mirror`) and the random zoom of one CHW view, in place.
    fn geometric(&self, chw: &mut [f32], mirror: bool, rng: &mut ChaCha8Rng) {
        use rand::Rng;
        let (h, w) = (self.height, self.width);
        if mirror {
            for row in chw.chunks_mut(w.max(1)) {
                row.reverse();
            }
        }
        if self.max_zoom > 0.0 {
            let z = 1.0 + rng.random_range(0.0..self.max_zoom);
            let (ch, cw) = (h as f32 / z, w as f32 / z);
            let (y0, x0) = (
                rng.random_range(0.0..=h as f32 - ch),
                rng.random_range(0.0..=w as f32 - cw),
            );
            zoom(chw, h, w, x0, y0, cw / w as f32);
        }
    }
}

/// Replaces each plane of a CHW image by the crop at `(x0, y0)` of `scale` times its size,
/// resampled bilinearly to the full size (pixel centres at `+0.5`).
fn zoom(chw: &mut [f32], h: usize, w: usize, x0: f32, y0: f32, scale: f32) {
    let src = chw.to_vec();
    let sample = |plane: &[f32], x: f32, y: f32| -> f32 {
        let (x, y) = (x.clamp(0.0, w as f32 - 1.0), y.clamp(0.0, h as f32 - 1.0));
        let (xi, yi) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((xi + 1).min(w - 1), (yi + 1).min(h - 1));
        let (fx, fy) = (x - xi as f32, y - yi as f32);
        let top = plane[yi * w + xi] * (1.0 - fx) + plane[yi * w + x1] * fx;
        let bottom = plane[y1 * w + xi] * (1.0 - fx) + plane[y1 * w + x1] * fx;
        top * (1.0 - fy) + bottom * fy
    };
    for (out, plane) in chw.chunks_mut(h * w).zip(src.chunks(h * w)) {
        for y in 0..h {
            let sy = y0 + (y as f32 + 0.5) * scale - 0.5;
            for x in 0..w {
                out[y * w + x] = sample(plane, x0 + (x as f32 + 0.5) * scale - 0.5, sy);
            }
        }
    }
}

/// Batches drawn from two sources: a share of each batch from `secondary` (e.g. real image
/// pairs, see [`PlaceBank::from_aligned`]), the rest from `primary` (e.g. synthetic renders).
/// Places of the two sources are disjoint, so every place of a batch is still distinct.
pub struct MixedSource<'a> {
    /// The source of the larger part of each batch.
    pub primary: &'a mut dyn PlaceSource,
    /// The other source.
    pub secondary: &'a mut dyn PlaceSource,
    /// Fraction of each batch from `secondary`, in `[0, 1]`.
    pub share: f64,
}

impl PlaceSource for MixedSource<'_> {
    fn batch(&mut self, places: usize, rng: &mut ChaCha8Rng) -> Result<PlaceBatch, PlaceError> {
        if !(0.0..=1.0).contains(&self.share) {
            return Err(PlaceError::Params(format!(
                "share of the second source {} is not in [0, 1]",
                self.share
            )));
        }
        let k = ((places as f64) * self.share).round() as usize;
        if k == 0 {
            return self.primary.batch(places, rng);
        }
        if k == places {
            return self.secondary.batch(places, rng);
        }
        let a = self.primary.batch(places - k, rng)?;
        let b = self.secondary.batch(k, rng)?;
        Ok(PlaceBatch {
            easy: Tensor::cat(&[&a.easy, &b.easy], 0).map_err(net_err)?,
            hard: Tensor::cat(&[&a.hard, &b.hard], 0).map_err(net_err)?,
        })
    }
}

/// `k` distinct indices below `n`, no two within `gap` of each other (random order): greedy
/// random draws among the still-allowed indices, restarted when a draw runs out of them.
fn sample_apart(
    n: usize,
    k: usize,
    gap: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<usize>, PlaceError> {
    use rand::Rng;
    for _ in 0..200 {
        let mut free: Vec<usize> = (0..n).collect();
        let mut out = Vec::with_capacity(k);
        while out.len() < k && !free.is_empty() {
            let i = free[rng.random_range(0..free.len())];
            out.push(i);
            free.retain(|&j| j.abs_diff(i) > gap);
        }
        if out.len() == k {
            return Ok(out);
        }
    }
    Err(PlaceError::Params(format!(
        "cannot draw {k} places at least {} apart from a bank of {n}",
        gap + 1
    )))
}

/// Translates a CHW image in place by `(dx, dy)` pixels, repeating the edge pixels.
fn shift(chw: &mut [f32], h: usize, w: usize, dx: i64, dy: i64) {
    if dx == 0 && dy == 0 {
        return;
    }
    let src = chw.to_vec();
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    for (plane_out, plane_in) in chw.chunks_mut(h * w).zip(src.chunks(h * w)) {
        for y in 0..h {
            let sy = clamp(y as i64 - dy, h);
            for x in 0..w {
                plane_out[y * w + x] = plane_in[sy * w + clamp(x as i64 - dx, w)];
            }
        }
    }
}

/// Appends a photometrically changed copy of a CHW image: `clamp(x^γ g_c + n)` with
/// `γ = e^U(-0.7, 0.7)`, per-channel gains `g_c ~ U(0.75, 1.25)` and Gaussian noise of standard
/// deviation `U(0, 0.04)`.
fn augment(chw: &[f32], plane: usize, rng: &mut ChaCha8Rng, out: &mut Vec<f32>) {
    use rand::Rng;
    use rand_distr::{Distribution, Normal};
    let gamma = rng.random_range(-0.7f32..0.7).exp();
    let sigma = rng.random_range(0.0f32..0.04);
    let normal = Normal::new(0.0f32, sigma.max(1e-6)).ok();
    for ch in chw.chunks(plane.max(1)) {
        let gain = rng.random_range(0.75f32..1.25);
        for &x in ch {
            let n = normal.as_ref().map_or(0.0, |d| d.sample(rng));
            out.push((x.max(0.0).powf(gamma) * gain + n).clamp(0.0, 1.0));
        }
    }
}

/// Which KD terms the student gets (paper B Table II).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KdMode {
    /// Soft and hard label teaching (ASHT-KD).
    Full,
    /// Soft label teaching only.
    Soft,
    /// Hard label teaching only.
    Hard,
    /// No distillation (single student).
    None,
}

impl std::str::FromStr for KdMode {
    type Err = PlaceError;
    fn from_str(s: &str) -> Result<Self, PlaceError> {
        match s {
            "full" => Ok(Self::Full),
            "soft" => Ok(Self::Soft),
            "hard" => Ok(Self::Hard),
            "none" => Ok(Self::None),
            _ => Err(PlaceError::Params(format!(
                "unknown KD mode '{s}' (full, soft, hard, none)"
            ))),
        }
    }
}

/// Hyper-parameters (defaults from paper B section IV.A where it gives them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainParams {
    /// Places per batch.
    pub batch: usize,
    /// Learning rate (AdamW).
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Temperature of the matching loss.
    pub tau: f64,
    /// Temperature of the students' mutual-learning softmax.
    pub tau_ml: f64,
    /// Soft-label KD coefficient `ℓ_s`.
    pub l_s: f64,
    /// Hard-label KD coefficient `ℓ_h`.
    pub l_h: f64,
    /// Environment complexity factor `η`.
    pub eta: f64,
    /// Students' mutual-learning coefficient `ℓ_ml`.
    pub l_ml: f64,
    /// Matching (cross-entropy) coefficient `ℓ_ce`.
    pub l_ce: f64,
    /// Global match loss coefficient.
    pub l_global: f64,
    /// Local match loss coefficient.
    pub l_local: f64,
    /// Teachers' mutual-learning coefficient.
    pub l_teacher_ml: f64,
    /// HWGQ bits of the teacher activations.
    pub hwgq_bits: u32,
    /// Seed of initialisation and sampling.
    pub seed: u64,
}

impl Default for TrainParams {
    fn default() -> Self {
        Self {
            batch: 32,
            lr: 1e-3,
            weight_decay: 0.01,
            tau: 0.07,
            tau_ml: 0.05,
            l_s: 550.0,
            l_h: 650.0,
            eta: 0.6,
            l_ml: 0.5,
            l_ce: 1.0,
            l_global: 1.0,
            l_local: 1.0,
            l_teacher_ml: 1.0,
            hwgq_bits: 2,
            seed: 0,
        }
    }
}

/// Loss values of one step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepLosses {
    /// Total.
    pub total: f64,
    /// Matching (InfoNCE).
    pub matching: f64,
    /// Global + local hardest-positive.
    pub positive: f64,
    /// Mutual learning (teachers: eq. 2; student: eq. 11).
    pub mutual: f64,
    /// Soft KD.
    pub soft: f64,
    /// Hard KD.
    pub hard: f64,
}

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f32>().map_or(f64::NAN, f64::from)
}

/// Matching + hardest-positive losses of a pair of outputs.
fn pair_losses(
    a: &NetOutput,
    b: &NetOutput,
    p: &TrainParams,
) -> candle_core::Result<(Tensor, Tensor)> {
    let m = (info_nce(&a.descriptor, &b.descriptor, p.tau)? * p.l_ce)?;
    let g = (hardest_positive(&a.descriptor, &b.descriptor)? * p.l_global)?;
    let (Some(fa), Some(fb)) = (a.final_map(), b.final_map()) else {
        candle_core::bail!("network output without a final map");
    };
    let l = (hardest_positive(&normalize_positions(fa)?, &normalize_positions(fb)?)?
        * (p.l_local / (fa.dim(2)? * fa.dim(3)?) as f64))?;
    Ok((m, (g + l)?))
}

/// Splits an output of a `[2B]` batch into its two halves.
fn split(o: &NetOutput, b: usize) -> candle_core::Result<(NetOutput, NetOutput)> {
    let half = |start: usize| -> candle_core::Result<NetOutput> {
        Ok(NetOutput {
            descriptor: o.descriptor.narrow(0, start, b)?,
            features: o
                .features
                .iter()
                .map(|f| f.narrow(0, start, b))
                .collect::<candle_core::Result<_>>()?,
        })
    };
    Ok((half(0)?, half(b)?))
}

/// `n` teachers in one [`VarMap`] (`teacher0.`, `teacher1.`, ...).
pub struct TeacherSet {
    /// The parameters.
    pub varmap: VarMap,
    /// The networks.
    pub nets: Vec<VprNet>,
}

impl TeacherSet {
    /// Fresh teachers with random weights (each initialised from its own seed).
    ///
    /// # Errors
    /// [`PlaceError::Network`] if the configuration is invalid.
    pub fn new(cfg: &VprNetConfig, n: usize, seed: u64) -> Result<Self, PlaceError> {
        let varmap = VarMap::new();
        let mut nets = Vec::with_capacity(n);
        for i in 0..n {
            let vb = seeded_var_builder(&varmap, seed.wrapping_add(i as u64 * 7919));
            nets.push(VprNet::new(vb.pp(format!("teacher{i}")), cfg).map_err(net_err)?);
        }
        Ok(Self { varmap, nets })
    }

    /// Starts from the teachers of `path` (a `teachers.safetensors` written by
    /// [`train_teachers`](super::session::train_teachers), prefixes `teacher0`, ...) instead of
    /// the random initialisation: fine-tuning, e.g. on real pairs. The file must hold every
    /// teacher of this set.
    ///
    /// # Errors
    /// [`PlaceError::Network`] naming the file and tensor if a teacher parameter is missing or
    /// mis-shaped.
    pub fn init_from(&self, path: &std::path::Path) -> Result<(), PlaceError> {
        load_prefixed(&self.varmap, path, "teacher", "the teachers")
    }
}

/// Sets every variable of `varmap` whose name starts with `prefix` from the tensor of the same
/// name in the safetensors file `path`; `what` names the network in errors.
fn load_prefixed(
    varmap: &VarMap,
    path: &std::path::Path,
    prefix: &str,
    what: &str,
) -> Result<(), PlaceError> {
    let file = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| PlaceError::Network(format!("{}: {e}", path.display())))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| PlaceError::Network("variable map poisoned".into()))?;
    for (name, var) in data.iter().filter(|(n, _)| n.starts_with(prefix)) {
        let t = file.get(name).ok_or_else(|| {
            PlaceError::Network(format!("{}: no tensor '{name}'", path.display()))
        })?;
        if t.dims() != var.dims() {
            return Err(PlaceError::Network(format!(
                "{}: tensor '{name}' has shape {:?}, {what} needs {:?}",
                path.display(),
                t.dims(),
                var.dims()
            )));
        }
        var.set(t).map_err(net_err)?;
    }
    Ok(())
}

/// One teacher training step on `batch`; returns the losses.
///
/// # Errors
/// [`PlaceError::Network`] on a tensor failure.
pub fn teacher_step(
    teachers: &TeacherSet,
    opt: &mut AdamW,
    batch: &PlaceBatch,
    p: &TrainParams,
) -> Result<StepLosses, PlaceError> {
    let mut inner = || -> candle_core::Result<StepLosses> {
        let b = batch.easy.dim(0)?;
        let both = Tensor::cat(&[&batch.easy, &batch.hard], 0)?;
        let mut total: Option<Tensor> = None;
        let mut out = StepLosses::default();
        let mut maps = Vec::new();
        for t in &teachers.nets {
            let o = t.forward(&both)?;
            let (e, h) = split(&o, b)?;
            let (m, pos) = pair_losses(&e, &h, p)?;
            out.matching += scalar(&m);
            out.positive += scalar(&pos);
            let l = (m + pos)?;
            total = Some(match total {
                None => l,
                Some(a) => (a + l)?,
            });
            if let Some(f) = o.final_map() {
                maps.push(attention_map(f, 2)?);
            }
        }
        let Some(mut total) = total else {
            candle_core::bail!("no teachers");
        };
        if maps.len() > 1 {
            let best = best_teacher(&maps)?;
            let ml = (teacher_mutual_loss(&maps, &best)? * p.l_teacher_ml)?;
            out.mutual = scalar(&ml);
            total = (total + ml)?;
        }
        opt.backward_step(&total)?;
        out.total = scalar(&total);
        Ok(out)
    };
    inner().map_err(net_err)
}

/// The student with its training-only parts: importance factors `φ_j` and channel adapters.
pub struct StudentTrainer {
    /// All trainable parameters (`student.`, `kd.`).
    pub varmap: VarMap,
    /// The student network.
    pub net: VprNet,
    /// `φ_j` per distilled layer, `[n_teachers]` each.
    pub phi: Vec<Var>,
    /// Per distilled layer: linear map from the student's channels to the teachers'.
    adapters: Vec<candle_nn::Linear>,
    mode: KdMode,
    step: f64,
}

impl StudentTrainer {
    /// A fresh student for `n_teachers` teachers of configuration `teacher_cfg`.
    ///
    /// # Errors
    /// [`PlaceError::Network`] if a configuration is invalid or the two do not share the token
    /// grids.
    pub fn new(
        cfg: &VprNetConfig,
        teacher_cfg: &VprNetConfig,
        n_teachers: usize,
        mode: KdMode,
        seed: u64,
    ) -> Result<Self, PlaceError> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, seed);
        let net = VprNet::new(vb.pp("student"), cfg).map_err(net_err)?;
        if cfg.dims.len() != teacher_cfg.dims.len()
            || (cfg.input_height, cfg.input_width, cfg.patch)
                != (
                    teacher_cfg.input_height,
                    teacher_cfg.input_width,
                    teacher_cfg.patch,
                )
        {
            return Err(PlaceError::Params(
                "student and teachers must share input size, patch and stage count".into(),
            ));
        }
        let (sd, td) = (cfg.feature_dims(), teacher_cfg.feature_dims());
        let mut phi = Vec::new();
        let mut adapters = Vec::new();
        for (j, (&s, &t)) in sd.iter().zip(&td).enumerate() {
            let kd = vb.pp(format!("kd.{j}"));
            let v = Var::zeros(n_teachers.max(1), DType::F32, &dev).map_err(net_err)?;
            varmap
                .data()
                .lock()
                .map_err(|_| PlaceError::Network("variable map poisoned".into()))?
                .insert(format!("kd.{j}.phi"), v.clone());
            phi.push(v);
            adapters.push(candle_nn::linear(s, t, kd.pp("adapter")).map_err(net_err)?);
        }
        Ok(Self {
            varmap,
            net,
            phi,
            adapters,
            mode,
            step: 0.0,
        })
    }

    /// Starts from the student weights of `path` (a file written for prefix `student`, such as
    /// a shipped `student.safetensors`) instead of the random initialisation: fine-tuning. The
    /// KD adapters and importance factors keep their fresh values.
    ///
    /// # Errors
    /// [`PlaceError::Network`] naming the file and tensor if a student parameter is missing or
    /// mis-shaped, [`PlaceError::Format`] if the file cannot be read.
    pub fn init_from(&self, path: &std::path::Path) -> Result<(), PlaceError> {
        load_prefixed(&self.varmap, path, "student.", "the student")
    }

    /// The KD mode.
    pub fn mode(&self) -> KdMode {
        self.mode
    }

    /// The importance weights `softmax(φ_j)` per layer.
    ///
    /// # Errors
    /// [`PlaceError::Network`] on a tensor failure.
    pub fn importance(&self) -> Result<Vec<Vec<f32>>, PlaceError> {
        self.phi
            .iter()
            .map(|v| {
                candle_nn::ops::softmax(v.as_tensor(), 0)
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(net_err)
            })
            .collect()
    }

    fn adapt(&self, features: &[Tensor]) -> candle_core::Result<Vec<Tensor>> {
        features
            .iter()
            .zip(&self.adapters)
            .map(|(f, a)| {
                let (b, _, h, w) = f.dims4()?;
                let t = a.forward(&crate::flow::nn::to_tokens(f)?)?;
                crate::flow::nn::from_tokens(&t, h, w).map(|m| m.reshape((b, (), h, w)))?
            })
            .collect()
    }

    /// One student step against frozen `teachers` (ignored in [`KdMode::None`]).
    ///
    /// # Errors
    /// [`PlaceError::Network`] on a tensor failure.
    pub fn step(
        &mut self,
        teachers: &[VprNet],
        quant_step: f64,
        opt: &mut AdamW,
        batch: &PlaceBatch,
        p: &TrainParams,
    ) -> Result<StepLosses, PlaceError> {
        let mut inner = |this: &Self| -> candle_core::Result<StepLosses> {
            let b = batch.easy.dim(0)?;
            let both = Tensor::cat(&[&batch.easy, &batch.hard], 0)?;
            let o = this.net.forward(&both)?;
            let (e, h) = split(&o, b)?;
            let mut out = StepLosses::default();
            let (m, pos) = pair_losses(&e, &h, p)?;
            let ml = (symmetric_kl(&e.descriptor, &h.descriptor, p.tau_ml)? * p.l_ml)?;
            out.matching = scalar(&m);
            out.positive = scalar(&pos);
            out.mutual = scalar(&ml);
            let mut total = ((m + pos)? + ml)?;
            if this.mode != KdMode::None && !teachers.is_empty() {
                // Teachers see the well-lit view; their quantised maps form S_j.
                let t_out: Vec<NetOutput> = teachers
                    .iter()
                    .map(|t| t.forward(&batch.easy))
                    .collect::<candle_core::Result<_>>()?;
                let layers = this.phi.len();
                let mut shared = Vec::with_capacity(layers);
                for j in 0..layers {
                    let q: Vec<Tensor> = t_out
                        .iter()
                        .map(|o| hwgq(&o.features[j], quant_step, p.hwgq_bits))
                        .collect::<candle_core::Result<_>>()?;
                    shared.push(shared_knowledge(&q, this.phi[j].as_tensor())?);
                }
                if matches!(this.mode, KdMode::Full | KdMode::Soft) {
                    let s = kd_loss(&shared, &this.adapt(&e.features)?, p.l_s, 1.0)?;
                    out.soft = scalar(&s);
                    total = (total + s)?;
                }
                if matches!(this.mode, KdMode::Full | KdMode::Hard) {
                    let hd = kd_loss(&shared, &this.adapt(&h.features)?, p.l_h, p.eta)?;
                    out.hard = scalar(&hd);
                    total = (total + hd)?;
                }
            }
            opt.backward_step(&total)?;
            out.total = scalar(&total);
            Ok(out)
        };
        let r = inner(self).map_err(net_err);
        self.step += 1.0;
        r
    }
}

/// AdamW over every variable of `varmap`.
///
/// # Errors
/// [`PlaceError::Network`] if candle rejects the parameters.
pub fn optimizer(varmap: &VarMap, p: &TrainParams) -> Result<AdamW, PlaceError> {
    AdamW::new(
        varmap.all_vars(),
        ParamsAdamW {
            lr: p.lr,
            weight_decay: p.weight_decay,
            ..ParamsAdamW::default()
        },
    )
    .map_err(net_err)
}

/// A sampling RNG for `seed`.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// The HWGQ step for `bits` (cached by callers; see [`hwgq_step`]).
pub fn quantizer_step(bits: u32) -> f64 {
    hwgq_step(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-place bank of 8 x 16 ramps (value = column / 16 in every channel), no photometric
    /// change.
    fn ramp_bank() -> PlaceBank {
        let ramp = image::RgbImage::from_fn(16, 8, |x, _| image::Rgb([(x * 16) as u8; 3]));
        let mut bank = PlaceBank::new(8, 16);
        bank.augment = false;
        for _ in 0..2 {
            bank.push(&[ramp.clone(), ramp.clone()]).unwrap();
        }
        bank
    }

    fn row(t: &Tensor, view: usize) -> Vec<f32> {
        t.get(view)
            .and_then(|v| v.get(0))
            .and_then(|v| v.get(0))
            .and_then(|v| v.to_vec1())
            .unwrap()
    }

    #[test]
    fn flip_mirrors_both_views_of_a_place_together() {
        let mut bank = ramp_bank();
        bank.flip = true;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut mirrored, mut kept) = (0, 0);
        for _ in 0..20 {
            let b = bank.batch(2, &mut rng).unwrap();
            for v in 0..2 {
                let (e, h) = (row(&b.easy, v), row(&b.hard, v));
                assert_eq!(e, h, "both views mirror or neither");
                if e[0] > e[15] {
                    mirrored += 1;
                } else {
                    kept += 1;
                }
            }
        }
        assert!(
            mirrored > 10 && kept > 10,
            "{mirrored} mirrored, {kept} kept"
        );
    }

    #[test]
    fn zoom_samples_the_crop_bilinearly() {
        // A ramp x / 16 zoomed 2x from column 4: output column x samples 4 + (x + 0.5) / 2 - 0.5.
        let (h, w) = (2, 16);
        let mut img: Vec<f32> = (0..h * w).map(|i| (i % w) as f32 / 16.0).collect();
        zoom(&mut img, h, w, 4.0, 0.0, 0.5);
        for x in 0..w {
            let want = (4.0 + (x as f32 + 0.5) * 0.5 - 0.5) / 16.0;
            assert!(
                (img[x] - want).abs() < 1e-6,
                "column {x}: {} vs {want}",
                img[x]
            );
            assert!((img[w + x] - want).abs() < 1e-6);
        }
        // Scale 1 at the origin is the identity.
        let orig: Vec<f32> = (0..h * w).map(|i| (i * 7 % 11) as f32).collect();
        let mut same = orig.clone();
        zoom(&mut same, h, w, 0.0, 0.0, 1.0);
        assert_eq!(same, orig);
    }

    #[test]
    fn a_zoomed_view_stays_inside_the_value_range_and_changes() {
        let mut bank = ramp_bank();
        bank.max_zoom = 0.5;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let b = bank.batch(2, &mut rng).unwrap();
        let (e, h) = (row(&b.easy, 0), row(&b.hard, 0));
        assert_ne!(e, h, "each view zooms on its own");
        for v in e.iter().chain(&h) {
            assert!((0.0..=240.0 / 255.0 + 1e-6).contains(v), "{v}");
        }
        // Still increasing left to right (a crop of a ramp).
        assert!(e.windows(2).all(|p| p[1] >= p[0]), "{e:?}");
    }
}
