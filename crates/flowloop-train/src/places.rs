//! Training and evaluation data from the synthetic city ([`flowloop_synth`]).
//!
//! - **Training places**: camera poses every [`SynthPlaces::spacing`] frames of a `drive` route
//!   (a random walk over the city's roads), each rendered under `day` (the well-lit view) and
//!   `dusk`, `night`, `winter` (the hard views) from the *same* pose, so the teachers' and the
//!   student's feature maps are spatially aligned for distillation.
//! - **Day / night traversals** of one route for evaluation: the database is the route under
//!   `day`, the queries the same route under `night` with every pose moved half a frame step
//!   along the path (geodesic interpolation), so no query is an exact copy of a database pose.
//!   Query `i` and database image `j` are the same place when `|i - j| <= tolerance`.

use flowloop::geometry::PinholeIntrinsics;
use flowloop::geometry::Se3;
use flowloop::input::FrameImage;
use flowloop::place_recognition::PlaceError;
use flowloop::place_recognition::learned::PlaceBank;
use flowloop_synth::{Condition, TrajectoryKind, World, render, trajectory_poses};
use rayon::prelude::*;

/// Where and how training places are rendered.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SynthPlaces {
    /// Seed of the first city.
    pub world_seed: u64,
    /// Number of cities (seeds `world_seed ..`); the places are split evenly among them.
    pub worlds: usize,
    /// Seed of the route and wobble.
    pub route_seed: u64,
    /// Number of places.
    pub places: usize,
    /// Frames of the route between two places (1 m per frame on `drive`).
    pub spacing: usize,
    /// Render width (images are resized to the network input afterwards).
    pub width: u32,
    /// Render height.
    pub height: u32,
}

impl Default for SynthPlaces {
    fn default() -> Self {
        Self {
            world_seed: 0,
            worlds: 3,
            route_seed: 1,
            places: 1500,
            spacing: 3,
            width: 128,
            height: 64,
        }
    }
}

fn synth_err(e: flowloop_synth::SynthError) -> PlaceError {
    PlaceError::Params(e.to_string())
}

/// Renders the training places into a [`PlaceBank`] of `h x w` images.
///
/// # Errors
/// [`PlaceError::Params`] if the route cannot be built.
pub fn synth_place_bank(p: &SynthPlaces, h: usize, w: usize) -> Result<PlaceBank, PlaceError> {
    let k = PinholeIntrinsics::from_hfov(p.width, p.height, 90.0);
    let spacing = p.spacing.max(1);
    let worlds = p.worlds.max(1);
    let mut bank = PlaceBank::new(h, w);
    for wi in 0..worlds {
        let n = p.places / worlds + usize::from(wi < p.places % worlds);
        if n == 0 {
            continue;
        }
        let world = World::new(p.world_seed + wi as u64);
        let poses = trajectory_poses(
            TrajectoryKind::Drive,
            world.layout(),
            n * spacing + 1,
            p.route_seed + wi as u64,
        )
        .map_err(synth_err)?;
        let views: Vec<Vec<image::RgbImage>> = (0..n)
            .into_par_iter()
            .map(|i| {
                let pose = poses[i * spacing];
                Condition::ALL
                    .iter()
                    .map(|&c| render(&world, &pose, &k, c).image)
                    .collect()
            })
            .collect();
        for v in &views {
            bank.push(v)?;
        }
    }
    Ok(bank)
}

/// Day database and night queries of one route (see the [module docs](self)).
#[derive(Clone, Debug)]
pub struct Traversals {
    /// Database images (day), in route order.
    pub database: Vec<FrameImage>,
    /// Query images (the other condition), in route order.
    pub queries: Vec<FrameImage>,
    /// Database poses.
    pub database_poses: Vec<Se3>,
    /// Query poses.
    pub query_poses: Vec<Se3>,
}

/// Renders `frames` places of a `kind` route through the city of `world_seed`: the database
/// under `db_condition`, the queries under `query_condition`, half a step further along.
///
/// # Errors
/// [`PlaceError::Params`] if the route cannot be built.
#[allow(clippy::too_many_arguments)]
pub fn synth_traversals(
    world_seed: u64,
    route_seed: u64,
    kind: TrajectoryKind,
    frames: usize,
    width: u32,
    height: u32,
    db_condition: Condition,
    query_condition: Condition,
) -> Result<Traversals, PlaceError> {
    let world = World::new(world_seed);
    let poses =
        trajectory_poses(kind, world.layout(), frames + 1, route_seed).map_err(synth_err)?;
    let k = PinholeIntrinsics::from_hfov(width, height, 90.0);
    let database_poses: Vec<Se3> = poses[..frames].to_vec();
    let query_poses: Vec<Se3> = (0..frames)
        .map(|i| poses[i].interpolate(&poses[i + 1], 0.5))
        .collect();
    let render_all = |ps: &[Se3], c: Condition| -> Vec<FrameImage> {
        ps.par_iter()
            .map(|pose| FrameImage::Rgb(render(&world, pose, &k, c).image))
            .collect()
    };
    Ok(Traversals {
        database: render_all(&database_poses, db_condition),
        queries: render_all(&query_poses, query_condition),
        database_poses,
        query_poses,
    })
}
