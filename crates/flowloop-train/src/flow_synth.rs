//! Training data generated on line by the synthetic world ([`flowloop_synth`]).
//!
//! - **VO pairs**: a route of a random kind (`drive`, `fast`, `loop`, `figure8`) through one of
//!   the training worlds, frames `i` and `i + gap` (gap 1, sometimes 2-3 on the slow routes),
//!   each pose perturbed by a small random rigid motion (so pure rotations and sideways motion
//!   occur), one random appearance condition for both frames. Ground truth: the synthetic flow
//!   (from depth and poses) and `cam0_from_cam1 = world_from_cam0^-1 world_from_cam1`. `fast`
//!   routes give the large displacements (tens of pixels) paper A targets.
//! - **Place batches**: `P` places (random route poses) seen `M` times each under different
//!   conditions and from perturbed viewpoints (yaw, lateral and forward offsets); the label is
//!   the place index.
//! - **Layered pairs** (optional, `layered_pairs` per step): FlyingChairs-style flow-only pairs
//!   ([`layered_pair`](crate::layered_pair)) textured with views of the training worlds.
//! - **Grey pairs** (optional, probability `grayscale` per pair): both frames converted to luma.
//! - **Held-out pairs**: the same generator on worlds never used for training.
//!
//! Everything is a function of `(seed, step)`: the batch of step `k` is the same in a resumed run.

use crate::layered::{Textures, layered_pair_from, layered_pair_scaled, photo_bank, texture_bank};
use flowloop::flow::FlowError;
use flowloop::geometry::{PinholeIntrinsics, Se3, Vec3, so3_exp};
use flowloop::heads::{Batch, FlowSample, PairSample, PlaceBatch, TrainingData};
use flowloop_synth::{Condition, TrajectoryKind, World, flow_between, render, trajectory_poses};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Configuration of the synthetic training data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthDataConfig {
    /// Seed of the sampling (routes, indices, perturbations, conditions).
    pub seed: u64,
    /// World seeds used for training.
    pub train_worlds: Vec<u64>,
    /// World seeds used for the held-out evaluation pairs.
    pub eval_worlds: Vec<u64>,
    /// VO image sizes `[w, h]` (multiples of 8); step `k` uses `sizes[k % len]`.
    pub sizes: Vec<[u32; 2]>,
    /// VO pairs per step.
    pub pairs: usize,
    /// Layered flow-only pairs per step ([`layered_pair`](crate::layered_pair)), at the VO size, textured with views
    /// of the training worlds.
    #[serde(default)]
    pub layered_pairs: usize,
    /// Multiplier of the layered pairs' displacement ranges ([`layered_pair_scaled`]).
    #[serde(default = "one")]
    pub layered_scale: f64,
    /// Pre-rendered views that texture the layered training pairs (random crops and mirror
    /// images, rendered once at 1.5x the largest training size), instead of two ray-cast
    /// views per pair; 0: render per pair. Held-out pairs are always rendered.
    #[serde(default)]
    pub layered_bank: usize,
    /// Folders of photographs that also texture the layered training pairs (see
    /// [`photo_bank`]): they join the bank of rendered views, and each pair picks its textures
    /// uniformly from the whole bank. Held-out pairs stay rendered.
    #[serde(default)]
    pub layered_photos: Vec<std::path::PathBuf>,
    /// VO ground truth longer than this many pixels is marked unknown (not trained on): the
    /// lookup radius and pyramid of a small network cannot reach it. `None`: no limit.
    /// Occluded and out-of-view pixels are always unknown.
    #[serde(default)]
    pub max_flow: Option<f32>,
    /// Probability that a pair (VO or layered) is converted to grey (luma in all three
    /// channels), as KITTI odometry's `image_0`/`image_1` cameras are.
    #[serde(default)]
    pub grayscale: f64,
    /// Places per place batch (0: no place loss).
    pub places: usize,
    /// Views per place.
    pub views: usize,
    /// Place image size `[w, h]` (multiples of 8).
    pub place_size: [u32; 2],
    /// Frames of each precomputed route.
    pub route_frames: usize,
    /// Number of held-out evaluation pairs.
    pub eval_pairs: usize,
    /// Size of the held-out pairs `[w, h]`.
    pub eval_size: [u32; 2],
    /// Standard deviation of the per-frame pose perturbation: rotation (degrees), translation
    /// (metres).
    pub jitter: [f64; 2],
}

fn one() -> f64 {
    1.0
}

impl Default for SynthDataConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            train_worlds: (0..6).collect(),
            eval_worlds: vec![1_000_001, 1_000_002],
            sizes: vec![[160, 120]],
            pairs: 4,
            layered_pairs: 0,
            layered_scale: 1.0,
            layered_bank: 0,
            layered_photos: Vec::new(),
            max_flow: None,
            grayscale: 0.0,
            places: 4,
            views: 3,
            place_size: [128, 96],
            route_frames: 400,
            eval_pairs: 24,
            eval_size: [160, 120],
            jitter: [1.0, 0.05],
        }
    }
}

struct Route {
    world: usize,
    kind: TrajectoryKind,
    poses: Vec<Se3>,
}

/// The synthetic data source.
pub struct SynthData {
    cfg: SynthDataConfig,
    worlds: Vec<Arc<World>>,
    routes: Vec<Route>,
    eval_worlds: Vec<Arc<World>>,
    eval_routes: Vec<Route>,
    eval_cache: Option<Vec<PairSample>>,
    eval_layered_cache: Option<Vec<FlowSample>>,
    /// Texture bank of the layered training pairs (empty: render per pair).
    bank: Vec<image::RgbImage>,
}

impl std::fmt::Debug for SynthData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SynthData")
            .field("worlds", &self.worlds.len())
            .field("routes", &self.routes.len())
            .finish()
    }
}

fn data_err(e: impl std::fmt::Display) -> FlowError {
    FlowError::Input(format!("synthetic data: {e}"))
}

fn build_routes(worlds: &[Arc<World>], frames: usize, seed: u64) -> Result<Vec<Route>, FlowError> {
    let mut routes = Vec::new();
    for (wi, w) in worlds.iter().enumerate() {
        // The training mix's four kinds (`stopgo` is `drive` with stops).
        let kinds = [
            TrajectoryKind::Loop,
            TrajectoryKind::Figure8,
            TrajectoryKind::Fast,
            TrajectoryKind::Drive,
        ];
        for (ki, kind) in kinds.into_iter().enumerate() {
            let poses = trajectory_poses(kind, w.layout(), frames, seed ^ (wi * 16 + ki) as u64)
                .map_err(data_err)?;
            routes.push(Route {
                world: wi,
                kind,
                poses,
            });
        }
    }
    Ok(routes)
}

/// A small random rigid perturbation `exp([rho; omega])` with the configured deviations.
fn jitter(rng: &mut ChaCha8Rng, rot_deg: f64, trans_m: f64) -> Se3 {
    let nr = Normal::new(0.0, rot_deg.to_radians().max(1e-12)).ok();
    let nt = Normal::new(0.0, trans_m.max(1e-12)).ok();
    let mut s = |n: &Option<Normal<f64>>| n.map_or(0.0, |d| d.sample(rng));
    let w = Vec3::new(s(&nr), s(&nr), s(&nr));
    let t = Vec3::new(s(&nt), s(&nt) * 0.3, s(&nt));
    Se3::new(so3_exp(&w), t)
}

/// Replaces every pixel by its luma (Rec. 601) in all three channels.
fn to_grey(img: &mut image::RgbImage) {
    for p in img.pixels_mut() {
        let y = 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]);
        let y = y.round().clamp(0.0, 255.0) as u8;
        *p = image::Rgb([y, y, y]);
    }
}

fn camera(w: u32, h: u32) -> PinholeIntrinsics {
    PinholeIntrinsics::from_hfov(w, h, 90.0)
}

impl SynthData {
    /// Builds the worlds and routes (a few seconds for the default configuration).
    ///
    /// # Errors
    /// [`FlowError::Input`] for an invalid configuration.
    pub fn new(cfg: SynthDataConfig) -> Result<Self, FlowError> {
        if cfg.train_worlds.is_empty() || cfg.sizes.is_empty() {
            return Err(data_err("need training worlds and sizes"));
        }
        if cfg.pairs + cfg.layered_pairs == 0 {
            return Err(data_err("need at least one VO or layered pair per step"));
        }
        if !(cfg.layered_scale.is_finite() && cfg.layered_scale > 0.0) {
            return Err(data_err(format!(
                "layered_scale must be finite and positive, got {}",
                cfg.layered_scale
            )));
        }
        for s in cfg.sizes.iter().chain([&cfg.place_size, &cfg.eval_size]) {
            if s[0] % 8 != 0 || s[1] % 8 != 0 || s[0] == 0 || s[1] == 0 {
                return Err(data_err(format!(
                    "size {}x{} is not a multiple of 8",
                    s[0], s[1]
                )));
            }
        }
        if cfg.places > 0 && cfg.views < 2 {
            return Err(data_err("a place needs at least 2 views"));
        }
        let worlds: Vec<Arc<World>> = cfg
            .train_worlds
            .iter()
            .map(|&s| Arc::new(World::new(s)))
            .collect();
        let eval_worlds: Vec<Arc<World>> = cfg
            .eval_worlds
            .iter()
            .map(|&s| Arc::new(World::new(s)))
            .collect();
        let bank = if cfg.layered_pairs > 0 {
            let bw = cfg.sizes.iter().map(|s| s[0]).max().unwrap_or(0) * 3 / 2;
            let bh = cfg.sizes.iter().map(|s| s[1]).max().unwrap_or(0) * 3 / 2;
            let mut bank = texture_bank(&worlds, cfg.seed, cfg.layered_bank, bw, bh);
            bank.extend(photo_bank(&cfg.layered_photos, bw, bh)?);
            bank
        } else {
            Vec::new()
        };
        let routes = build_routes(&worlds, cfg.route_frames, cfg.seed)?;
        let eval_routes = build_routes(&eval_worlds, cfg.route_frames, cfg.seed ^ 0xe7a1)?;
        Ok(Self {
            cfg,
            worlds,
            routes,
            eval_worlds,
            eval_routes,
            eval_cache: None,
            eval_layered_cache: None,
            bank,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SynthDataConfig {
        &self.cfg
    }

    fn pick_route(rng: &mut ChaCha8Rng, routes: &[Route]) -> usize {
        // drive 35 %, fast 30 %, loop 20 %, figure8 15 %.
        let u: f64 = rng.random();
        let want = if u < 0.35 {
            TrajectoryKind::Drive
        } else if u < 0.65 {
            TrajectoryKind::Fast
        } else if u < 0.85 {
            TrajectoryKind::Loop
        } else {
            TrajectoryKind::Figure8
        };
        let idx: Vec<usize> = (0..routes.len())
            .filter(|&i| routes[i].kind == want)
            .collect();
        if idx.is_empty() {
            rng.random_range(0..routes.len())
        } else {
            idx[rng.random_range(0..idx.len())]
        }
    }

    fn pair(
        &self,
        rng: &mut ChaCha8Rng,
        worlds: &[Arc<World>],
        routes: &[Route],
        size: [u32; 2],
    ) -> PairSample {
        let r = &routes[Self::pick_route(rng, routes)];
        let gap = match r.kind {
            TrajectoryKind::Fast => 1,
            _ => {
                if rng.random::<f64>() < 0.3 {
                    rng.random_range(2..=3)
                } else {
                    1
                }
            }
        };
        let n = r.poses.len();
        let i = rng.random_range(0..n - gap);
        let [jr, jt] = self.cfg.jitter;
        let p0 = r.poses[i] * jitter(rng, jr, jt);
        let p1 = r.poses[i + gap] * jitter(rng, jr, jt);
        let cond = Condition::ALL[rng.random_range(0..4)];
        let k = camera(size[0], size[1]);
        let world = &worlds[r.world];
        let v0 = render(world, &p0, &k, cond);
        let v1 = render(world, &p1, &k, cond);
        let gt = flow_between(world, &k, &p0, &v0.depth, &p1);
        let mut flow = gt.flow;
        let limit = self.cfg.max_flow.unwrap_or(f32::INFINITY);
        for (i, m) in gt.mask.as_raw().iter().enumerate() {
            let (u, v) = (flow.data[2 * i], flow.data[2 * i + 1]);
            if *m != flowloop_synth::MASK_VALID || u.hypot(v) > limit {
                flow.data[2 * i] = f32::NAN;
                flow.data[2 * i + 1] = f32::NAN;
            }
        }
        PairSample {
            img0: v0.image,
            img1: v1.image,
            flow,
            intrinsics: k,
            cam0_from_cam1: p0.inverse() * p1,
        }
    }

    fn places(&self, rng: &mut ChaCha8Rng) -> PlaceBatch {
        let mut b = PlaceBatch::default();
        let [w, h] = self.cfg.place_size;
        let k = camera(w, h);
        for p in 0..self.cfg.places {
            let r = &self.routes[rng.random_range(0..self.routes.len())];
            let base = r.poses[rng.random_range(0..r.poses.len())];
            let world = &self.worlds[r.world];
            let mut conds = Condition::ALL.to_vec();
            for v in 0..self.cfg.views {
                let c = conds.remove(rng.random_range(0..conds.len()));
                if conds.is_empty() {
                    conds = Condition::ALL.to_vec();
                }
                let yaw = rng.random_range(-8.0f64..8.0).to_radians();
                let off = Vec3::new(
                    rng.random_range(-0.8..0.8),
                    0.0,
                    rng.random_range(-1.5..1.5),
                );
                let pose = base * Se3::new(so3_exp(&Vec3::new(0.0, yaw, 0.0)), off);
                let view = render(world, &pose, &k, c);
                let _ = v;
                b.images.push(view.image);
                b.labels.push(p);
            }
        }
        b
    }
}

impl TrainingData for SynthData {
    fn batch(&mut self, step: u64) -> Result<Batch, FlowError> {
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.cfg.seed ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let size = self.cfg.sizes[(step % self.cfg.sizes.len() as u64) as usize];
        let pairs = (0..self.cfg.pairs)
            .map(|_| self.pair(&mut rng, &self.worlds, &self.routes, size))
            .collect();
        let flow_pairs = (0..self.cfg.layered_pairs)
            .map(|_| {
                let textures = if self.bank.is_empty() {
                    Textures::Worlds(&self.worlds)
                } else {
                    Textures::Bank(&self.bank)
                };
                layered_pair_from(
                    textures,
                    &mut rng,
                    size[0],
                    size[1],
                    self.cfg.layered_scale as f32,
                )
            })
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| data_err("cannot build a layered pair"))?;
        let places = self.places(&mut rng);
        let mut batch = Batch {
            pairs,
            flow_pairs,
            places,
        };
        if self.cfg.grayscale > 0.0 {
            let imgs = batch
                .pairs
                .iter_mut()
                .map(|p| (&mut p.img0, &mut p.img1))
                .chain(
                    batch
                        .flow_pairs
                        .iter_mut()
                        .map(|p| (&mut p.img0, &mut p.img1)),
                );
            for (a, b) in imgs {
                if rng.random::<f64>() < self.cfg.grayscale {
                    to_grey(a);
                    to_grey(b);
                }
            }
        }
        Ok(batch)
    }

    fn eval_pairs(&mut self) -> Result<Vec<PairSample>, FlowError> {
        if let Some(c) = &self.eval_cache {
            return Ok(c.clone());
        }
        if self.eval_worlds.is_empty() {
            return Ok(Vec::new());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0x5eed_e7a1);
        let v: Vec<PairSample> = (0..self.cfg.eval_pairs)
            .map(|_| {
                self.pair(
                    &mut rng,
                    &self.eval_worlds,
                    &self.eval_routes,
                    self.cfg.eval_size,
                )
            })
            .collect();
        self.eval_cache = Some(v.clone());
        Ok(v)
    }

    fn eval_flow_pairs(&mut self) -> Result<Vec<FlowSample>, FlowError> {
        if let Some(c) = &self.eval_layered_cache {
            return Ok(c.clone());
        }
        if self.eval_worlds.is_empty() {
            return Ok(Vec::new());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0x1a7e_5eed);
        let [w, h] = self.cfg.eval_size;
        let v = (0..self.cfg.eval_pairs)
            .map(|_| {
                layered_pair_scaled(
                    &self.eval_worlds,
                    &mut rng,
                    w,
                    h,
                    self.cfg.layered_scale as f32,
                )
            })
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| data_err("cannot build a held-out layered pair"))?;
        self.eval_layered_cache = Some(v.clone());
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(grayscale: f64) -> SynthDataConfig {
        SynthDataConfig {
            train_worlds: vec![2],
            eval_worlds: vec![],
            sizes: vec![[64, 48]],
            pairs: 2,
            layered_pairs: 2,
            grayscale,
            places: 2,
            views: 2,
            place_size: [32, 24],
            route_frames: 40,
            ..SynthDataConfig::default()
        }
    }

    fn grey(img: &image::RgbImage) -> bool {
        img.pixels().all(|p| p[0] == p[1] && p[1] == p[2])
    }

    #[test]
    fn batches_hold_layered_and_grey_pairs_as_configured() {
        let mut colour = SynthData::new(small(0.0)).unwrap();
        let b = colour.batch(3).unwrap();
        assert_eq!((b.pairs.len(), b.flow_pairs.len()), (2, 2));
        assert_eq!(b.places.images.len(), 4);
        for p in &b.flow_pairs {
            assert_eq!(p.img0.dimensions(), (64, 48));
            assert_eq!((p.flow.width, p.flow.height), (64, 48));
        }
        assert!(b.pairs.iter().all(|p| !grey(&p.img0)));
        // The same step gives the same batch.
        let again = colour.batch(3).unwrap();
        assert_eq!(b.flow_pairs[1].flow.data, again.flow_pairs[1].flow.data);
        let mut all_grey = SynthData::new(small(1.0)).unwrap();
        let g = all_grey.batch(3).unwrap();
        for (a, b) in g
            .pairs
            .iter()
            .map(|p| (&p.img0, &p.img1))
            .chain(g.flow_pairs.iter().map(|p| (&p.img0, &p.img1)))
        {
            assert!(grey(a) && grey(b));
        }
        // The place images are left in colour.
        assert!(g.places.images.iter().any(|i| !grey(i)));
    }
}
