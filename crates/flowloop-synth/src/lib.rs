//! A procedural 3-D city rendered by ray casting, with exact ground truth: camera poses, depth,
//! forward optical flow and occlusion masks, under four appearance conditions.
//!
//! This is flowloop's training and test data and the embedded default sequence of the main
//! command. Everything is deterministic from a seed.
//!
//! - [`World`] — the city (roads, buildings, street lamps, signs, trees, parked cars, parks and
//!   plazas) as parry3d primitives in a BVH; world axes x east, **y down**, z north, metres,
//!   ground plane `y = 0` (see [`world`](self::World) docs).
//! - [`TrajectoryKind`] / [`trajectory_poses`] — `loop`, `figure8`, `fast`, `drive` camera paths
//!   that stay in the driving lanes, in free space.
//! - [`render`] — image (RGB8) and depth (z along the optical axis, [`SKY_DEPTH`] = `+inf` for
//!   sky) of any `world_from_cam` pose; [`flow_between`] — forward flow and validity mask between
//!   two poses.
//! - [`Condition`] — `day`, `dusk`, `night` (low light, lamps, lit windows, sensor noise),
//!   `winter` (snow on ground and roofs, repainted facades, overcast). Geometry is identical
//!   across conditions for a seed; only appearance changes.
//! - [`SynthSequence`] — an in-memory stream implementing [`flowloop_io::input::FrameSource`], with
//!   random access to depth, flow and mask of every frame; [`write_tartanair`] — the same on
//!   disk in the TartanAir layout that [`flowloop_io::input::TartanAirSequence`] reads back.
//!
//! Intrinsics default to a 90° horizontal field of view: `fx = fy = W / 2`, `cx = W / 2`,
//! `cy = H / 2` (TartanAir's camera at 640 x 480).

mod noise;
mod render;
mod sequence;
mod shade;
mod trajectory;
mod world;
mod writer;

pub use render::{
    DepthMap, FlowGroundTruth, MASK_OCCLUDED, MASK_OUT_OF_VIEW, MASK_VALID, RenderedView,
    SKY_DEPTH, UNKNOWN_FLOW, backproject, flow_between, render, render_depth,
};
pub use sequence::{SynthFrame, SynthSequence};
pub use trajectory::{
    FILLET_RADIUS, FRAME_RATE, HEADING_WINDOW, LOOP_CLOSURE_GAP, STOP_AND_GO_PERIOD,
    TrajectoryKind, stop_and_go_step, trajectory_poses,
};
pub use world::{
    BlockKind, CityLayout, Facade, FacadeStyle, Material, Object, RayHit, Rgb, Shape, World,
};
pub use writer::{WriteSummary, write_tartanair};

use flowloop_geometry::PinholeIntrinsics;
use flowloop_io::formats::FormatError;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Errors of the synthetic-data generator.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A configuration value is out of range.
    #[error("invalid synth configuration: {0}")]
    InvalidConfig(String),
    /// Writing a pose, depth or flow file failed.
    #[error(transparent)]
    Format(#[from] FormatError),
    /// Creating a directory or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// Encoding a PNG failed.
    #[error("{path}: cannot write image: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// Serialising `synth.json` failed.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The serde error.
        #[source]
        source: serde_json::Error,
    },
}

/// Appearance conditions. Geometry is the same in all of them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Condition {
    /// High sun, blue sky with clouds.
    #[default]
    Day,
    /// Low orange sun, some lamps and lit windows, slight noise.
    Dusk,
    /// Dark: street lamps, lit windows, stars, strong sensor noise.
    Night,
    /// Overcast, snow on the ground, roofs and trees, repainted facades, haze.
    Winter,
}

impl Condition {
    /// All conditions, in CLI order.
    pub const ALL: [Self; 4] = [Self::Day, Self::Dusk, Self::Night, Self::Winter];

    /// The lowercase name used on the command line and in `synth.json`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Day => "day",
            Self::Dusk => "dusk",
            Self::Night => "night",
            Self::Winter => "winter",
        }
    }
}

impl std::fmt::Display for Condition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Condition {
    type Err = SynthError;
    fn from_str(s: &str) -> Result<Self, SynthError> {
        let l = s.to_ascii_lowercase();
        Self::ALL
            .into_iter()
            .find(|c| c.name() == l)
            .ok_or_else(|| {
                SynthError::InvalidConfig(format!(
                    "unknown condition '{s}' (day, dusk, night, winter)"
                ))
            })
    }
}

/// Configuration of a synthetic sequence (stored as `synth.json` next to the data).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SynthConfig {
    /// Camera path.
    pub trajectory: TrajectoryKind,
    /// Number of frames.
    pub frames: usize,
    /// Appearance.
    pub condition: Condition,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Seed of the world, the route and the sensor noise.
    pub seed: u64,
    /// Horizontal field of view, degrees (90 gives TartanAir's `fx = W / 2`).
    pub hfov_deg: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            trajectory: TrajectoryKind::Loop,
            frames: 300,
            condition: Condition::Day,
            width: 640,
            height: 480,
            seed: 0,
            hfov_deg: 90.0,
        }
    }
}

impl SynthConfig {
    /// Largest accepted image side, pixels.
    pub const MAX_SIDE: u32 = 8192;

    /// Checks the ranges of every field.
    ///
    /// # Errors
    /// [`SynthError::InvalidConfig`] naming the field.
    pub fn validate(&self) -> Result<(), SynthError> {
        if self.frames < 2 {
            return Err(SynthError::InvalidConfig(format!(
                "frames must be at least 2, got {}",
                self.frames
            )));
        }
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if !(8..=Self::MAX_SIDE).contains(&v) {
                return Err(SynthError::InvalidConfig(format!(
                    "{name} must be in 8..={}, got {v}",
                    Self::MAX_SIDE
                )));
            }
        }
        if !(self.hfov_deg.is_finite() && self.hfov_deg > 1.0 && self.hfov_deg < 170.0) {
            return Err(SynthError::InvalidConfig(format!(
                "hfov_deg must be in (1, 170), got {}",
                self.hfov_deg
            )));
        }
        Ok(())
    }

    /// The pinhole intrinsics: `fx = fy = (W / 2) / tan(hfov / 2)`, `cx = W / 2`, `cy = H / 2`.
    pub fn intrinsics(&self) -> PinholeIntrinsics {
        PinholeIntrinsics::from_hfov(self.width, self.height, self.hfov_deg)
    }
}
