//! Multi-session data from the synthetic city ([`flowloop_synth`]): the project's stand-in for the
//! 27 NCLT sessions of paper C section 5.1.
//!
//! One world (one seed) is traversed by `sessions + 2` routes: an *embedding* route, a *test*
//! session (day), and `sessions` training sessions. The embedding route is rendered once per
//! condition (day, dusk, night, winter) and the four passes form the embedding model's reference
//! set: paper C's embedding is a pre-trained, largely appearance-invariant network (semantic
//! segmentation into a scene graph), and a gradient-histogram descriptor matched against
//! day-only references is not (measured: the embedding's top-1 falls from 0.32 on day sessions to
//! 0.02 on night sessions with day-only references), so the generic model sees every condition
//! once, on a route that no robot and no test frame uses. Every route is the synth module's
//! random walk over the street grid (`fast` kind: 3 m per frame, ±7° yaw, ±3° pitch, 1.2-2.8 m
//! camera height, so one place is seen from varied viewpoints), each with its own route seed.
//! Training sessions are ordered "chronologically" through the conditions in blocks, like NCLT's
//! dates through the seasons: the first quarter day, then dusk, night and winter. Each frame is
//! rendered at `width x height`, described by an [`ImageDescriptor`], and its bird's-eye
//! position `(x, z)` is the camera centre.

use super::embedding::ImageDescriptor;
use super::sessions::{Session, SessionSet};
use super::{Batch, ContinualError};
use flowloop::geometry::PinholeIntrinsics;
use flowloop_synth::{Condition, TrajectoryKind, World, render, trajectory_poses};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// What to render.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthSessionsConfig {
    /// Seed of the world (shared by all sessions).
    pub world_seed: u64,
    /// Training sessions (paper: 25).
    pub sessions: usize,
    /// Frames per training session.
    pub frames: usize,
    /// Frames of the test session.
    pub test_frames: usize,
    /// Frames of each pass of the embedding route.
    pub embedding_frames: usize,
    /// Render width, pixels.
    pub width: u32,
    /// Render height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Route kind.
    pub trajectory: TrajectoryKind,
}

impl Default for SynthSessionsConfig {
    fn default() -> Self {
        Self {
            world_seed: 0,
            sessions: 25,
            frames: 600,
            test_frames: 900,
            embedding_frames: 2000,
            width: 128,
            height: 96,
            hfov_deg: 90.0,
            trajectory: TrajectoryKind::Fast,
        }
    }
}

/// What a planned session is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// One pass of the embedding route.
    Embedding,
    /// The test session.
    Test,
    /// A robot's training session.
    Train,
}

/// One planned session.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionPlan {
    /// What it is for.
    pub role: Role,
    /// Name.
    pub name: String,
    /// Appearance.
    pub condition: Condition,
    /// Route seed.
    pub route_seed: u64,
    /// Frames.
    pub frames: usize,
}

impl SynthSessionsConfig {
    /// The sessions: the embedding passes, the test session, training sessions `0..sessions`.
    pub fn plan(&self) -> Vec<SessionPlan> {
        let base = self.world_seed.wrapping_mul(1_000_003);
        let mut v: Vec<SessionPlan> = Condition::ALL
            .iter()
            .map(|&condition| SessionPlan {
                role: Role::Embedding,
                name: format!("embedding-{}", condition.name()),
                condition,
                route_seed: base.wrapping_add(90_001),
                frames: self.embedding_frames,
            })
            .collect();
        v.push(SessionPlan {
            role: Role::Test,
            name: "test".into(),
            condition: Condition::Day,
            route_seed: base.wrapping_add(90_002),
            frames: self.test_frames,
        });
        for i in 0..self.sessions {
            let block = (i * Condition::ALL.len()) / self.sessions.max(1);
            let condition = Condition::ALL[block.min(Condition::ALL.len() - 1)];
            v.push(SessionPlan {
                role: Role::Train,
                name: format!("s{i:02}-{}", condition.name()),
                condition,
                route_seed: base.wrapping_add(i as u64 + 1),
                frames: self.frames,
            });
        }
        v
    }

    /// The cache key of these sessions described by `descriptor`, for a renderer whose output
    /// has the fingerprint `render_fingerprint` ([`render_fingerprint`]).
    pub fn cache_key(&self, descriptor: &dyn ImageDescriptor, render_fingerprint: u64) -> String {
        format!(
            "continual-v3 world={} sessions={} frames={} test={} embedding={} {}x{} hfov={} traj={} desc={} render={render_fingerprint:016x}",
            self.world_seed,
            self.sessions,
            self.frames,
            self.test_frames,
            self.embedding_frames,
            self.width,
            self.height,
            self.hfov_deg,
            self.trajectory.name(),
            descriptor.name()
        )
    }
}

/// FNV-1a hash of a small probe image (40 x 30 pixels, first pose of the test route, every
/// condition) rendered in `world`: part of the cache key, so a change of the synth renderer
/// (geometry, textures, lighting) invalidates cached descriptors.
///
/// # Errors
/// Synth configuration errors (as [`ContinualError::InvalidConfig`]).
pub fn render_fingerprint(world: &World, cfg: &SynthSessionsConfig) -> Result<u64, ContinualError> {
    let plan = cfg.plan();
    let seed = plan
        .iter()
        .find(|p| p.role == Role::Test)
        .map_or(0, |p| p.route_seed);
    let poses = trajectory_poses(cfg.trajectory, world.layout(), 2, seed)
        .map_err(|e| ContinualError::InvalidConfig(format!("fingerprint route: {e}")))?;
    let k = PinholeIntrinsics::from_hfov(40, 30, cfg.hfov_deg);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for pose in poses.iter().take(1) {
        for &c in &Condition::ALL {
            for &b in render(world, pose, &k, c).image.as_raw() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    Ok(h)
}

/// Renders and describes one session.
///
/// # Errors
/// Synth configuration errors (as [`ContinualError::InvalidConfig`]); descriptor errors.
pub fn render_session(
    world: &World,
    cfg: &SynthSessionsConfig,
    plan: &SessionPlan,
    descriptor: &dyn ImageDescriptor,
) -> Result<Session, ContinualError> {
    let poses = trajectory_poses(cfg.trajectory, world.layout(), plan.frames, plan.route_seed)
        .map_err(|e| ContinualError::InvalidConfig(format!("session {}: {e}", plan.name)))?;
    let k = PinholeIntrinsics::from_hfov(cfg.width, cfg.height, cfg.hfov_deg);
    let rows: Vec<Vec<f32>> = poses
        .par_iter()
        .map(|pose| {
            let view = render(world, pose, &k, plan.condition);
            descriptor.describe(&flowloop::input::FrameImage::Rgb(view.image))
        })
        .collect::<Result<_, _>>()?;
    let mut descriptors = Batch::empty(descriptor.dim());
    for r in &rows {
        descriptors.push(r)?;
    }
    Ok(Session {
        name: plan.name.clone(),
        condition: plan.condition.name().to_string(),
        descriptors,
        positions: poses
            .iter()
            .map(|p| [p.translation.x, p.translation.z])
            .collect(),
    })
}

/// Reads the sessions from `cache` if it holds these exact sessions, otherwise renders them (and
/// writes the cache). Returns the set and whether it came from the cache.
///
/// # Errors
/// Rendering, descriptor and cache errors.
pub fn load_or_render(
    cfg: &SynthSessionsConfig,
    descriptor: &dyn ImageDescriptor,
    cache: Option<&Path>,
    progress: &mut dyn FnMut(&str),
) -> Result<(SessionSet, bool), ContinualError> {
    if cfg.sessions == 0 {
        return Err(ContinualError::InvalidConfig(
            "at least one training session is needed".into(),
        ));
    }
    let world = World::new(cfg.world_seed);
    let key = cfg.cache_key(descriptor, render_fingerprint(&world, cfg)?);
    if let Some(dir) = cache
        && let Some(set) = SessionSet::load(dir, &key)?
    {
        progress(&format!("sessions read from {}", dir.display()));
        return Ok((set, true));
    }
    let mut embedding: Option<Session> = None;
    let mut test: Option<Session> = None;
    let mut train = Vec::new();
    for plan in cfg.plan() {
        let t0 = std::time::Instant::now();
        let s = render_session(&world, cfg, &plan, descriptor)?;
        progress(&format!(
            "rendered session {} ({}, {} frames) in {:.1} s",
            plan.name,
            plan.condition.name(),
            plan.frames,
            t0.elapsed().as_secs_f64()
        ));
        match plan.role {
            Role::Embedding => match embedding.as_mut() {
                None => {
                    embedding = Some(Session {
                        name: "embedding".into(),
                        ..s
                    });
                }
                Some(e) => {
                    e.condition = format!("{}+{}", e.condition, s.condition);
                    e.descriptors.extend(&s.descriptors)?;
                    e.positions.extend(s.positions);
                }
            },
            Role::Test => test = Some(s),
            Role::Train => train.push(s),
        }
    }
    let (Some(embedding), Some(test)) = (embedding, test) else {
        return Err(ContinualError::Data("session plan is empty".into()));
    };
    let set = SessionSet {
        embedding,
        test,
        train,
    };
    if let Some(dir) = cache {
        set.save(dir, &key)?;
        progress(&format!("sessions cached in {}", dir.display()));
    }
    Ok((set, false))
}
