//! The in-memory synthetic sequence.

use super::render::{DepthMap, FlowGroundTruth, flow_between, render};
use super::trajectory::{FRAME_RATE, trajectory_poses};
use super::world::World;
use super::{SynthConfig, SynthError};
use flowloop_geometry::{PinholeIntrinsics, Se3};
use flowloop_io::input::{Frame, FrameImage, FrameIndex, FrameSource, InputError};
use std::sync::Arc;

/// One synthetic frame with all its ground truth.
#[derive(Clone, Debug)]
pub struct SynthFrame {
    /// 0-based frame index.
    pub index: usize,
    /// Time stamp, seconds (`index / FRAME_RATE`).
    pub timestamp: f64,
    /// Ground-truth camera pose.
    pub world_from_cam: Se3,
    /// The rendered image.
    pub image: image::RgbImage,
    /// Depth along the optical axis ([`super::SKY_DEPTH`] for sky).
    pub depth: DepthMap,
    /// Forward flow to the next frame and its mask; `None` for the last frame.
    pub flow: Option<FlowGroundTruth>,
}

impl SynthFrame {
    /// The frame as delivered by a [`FrameSource`].
    pub fn to_frame(&self, intrinsics: PinholeIntrinsics) -> Frame {
        Frame {
            index: FrameIndex(self.index),
            timestamp: self.timestamp,
            image: FrameImage::Rgb(self.image.clone()),
            intrinsics,
            world_from_cam: Some(self.world_from_cam),
        }
    }
}

/// A synthetic sequence generated on the fly: the world and the poses are built up front (cheap);
/// each frame is rendered when asked for.
///
/// As an iterator it is a [`FrameSource`] that yields images and ground-truth poses only; use
/// [`SynthSequence::frame`] (random access) or [`SynthSequence::frames`] for depth, flow and
/// masks.
#[derive(Clone, Debug)]
pub struct SynthSequence {
    config: SynthConfig,
    world: Arc<World>,
    intrinsics: PinholeIntrinsics,
    poses: Vec<Se3>,
    next: usize,
}

impl SynthSequence {
    /// Builds the world and trajectory of `config`.
    ///
    /// # Errors
    /// [`SynthError::InvalidConfig`] if a field is out of range.
    pub fn new(config: &SynthConfig) -> Result<Self, SynthError> {
        config.validate()?;
        let world = Arc::new(World::new(config.seed));
        Self::with_world(config, world)
    }

    /// Like [`SynthSequence::new`] but in an existing world (for example one shared by several
    /// conditions or trajectories).
    ///
    /// # Errors
    /// As [`SynthSequence::new`].
    pub fn with_world(config: &SynthConfig, world: Arc<World>) -> Result<Self, SynthError> {
        config.validate()?;
        let poses = trajectory_poses(
            config.trajectory,
            world.layout(),
            config.frames,
            config.seed,
        )?;
        Ok(Self {
            config: config.clone(),
            world,
            intrinsics: config.intrinsics(),
            poses,
            next: 0,
        })
    }

    /// `laps` laps of `config.trajectory` through one world, `config.frames` frames each: lap `k`
    /// follows the route drawn with seed `config.seed + k` (the same streets with another weave
    /// and wobble), so later laps revisit the places of earlier ones from slightly different
    /// viewpoints, as a robot driving its route again does. One lap is [`SynthSequence::new`].
    ///
    /// # Errors
    /// [`SynthError::InvalidConfig`] if `laps` is 0 or a field of `config` is out of range.
    pub fn laps(config: &SynthConfig, laps: usize) -> Result<Self, SynthError> {
        if laps == 0 {
            return Err(SynthError::InvalidConfig(
                "at least one lap is needed".into(),
            ));
        }
        let mut sequence = Self::new(config)?;
        for k in 1..laps as u64 {
            let lap = trajectory_poses(
                config.trajectory,
                sequence.world.layout(),
                config.frames,
                config.seed.wrapping_add(k),
            )?;
            sequence.poses.extend(lap);
        }
        Ok(sequence)
    }

    /// The camera intrinsics.
    pub fn intrinsics_ref(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    /// The configuration.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The world.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// Ground-truth `world_from_cam` of every frame.
    pub fn poses(&self) -> &[Se3] {
        &self.poses
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True if the sequence has no frames (never: at least 2).
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Renders frame `index` with depth, and flow and mask to frame `index + 1`.
    ///
    /// # Errors
    /// [`SynthError::InvalidConfig`] if `index` is out of range.
    pub fn frame(&self, index: usize) -> Result<SynthFrame, SynthError> {
        let pose = *self.poses.get(index).ok_or_else(|| {
            SynthError::InvalidConfig(format!(
                "frame {index} out of range (sequence has {})",
                self.poses.len()
            ))
        })?;
        let view = render(&self.world, &pose, &self.intrinsics, self.config.condition);
        let flow = self
            .poses
            .get(index + 1)
            .map(|next| flow_between(&self.world, &self.intrinsics, &pose, &view.depth, next));
        Ok(SynthFrame {
            index,
            timestamp: index as f64 / FRAME_RATE,
            world_from_cam: pose,
            image: view.image,
            depth: view.depth,
            flow,
        })
    }

    /// All frames with ground truth, rendered one at a time.
    pub fn frames(&self) -> impl Iterator<Item = Result<SynthFrame, SynthError>> + '_ {
        (0..self.len()).map(|i| self.frame(i))
    }
}

impl Iterator for SynthSequence {
    type Item = Result<Frame, InputError>;

    fn next(&mut self) -> Option<Self::Item> {
        let i = self.next;
        let pose = *self.poses.get(i)?;
        self.next += 1;
        let view = render(&self.world, &pose, &self.intrinsics, self.config.condition);
        Some(Ok(Frame {
            index: FrameIndex(i),
            timestamp: i as f64 / FRAME_RATE,
            image: FrameImage::Rgb(view.image),
            intrinsics: self.intrinsics,
            world_from_cam: Some(pose),
        }))
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.poses.len() - self.next;
        (n, Some(n))
    }
}

impl FrameSource for SynthSequence {
    fn intrinsics(&self) -> PinholeIntrinsics {
        self.intrinsics
    }
    fn len_hint(&self) -> Option<usize> {
        Some(self.poses.len())
    }
}
