//! The procedural city: layout, objects, and ray casting through parry3d's BVH.
//!
//! # Axes and units
//!
//! The world frame uses the camera convention of [`flowloop_geometry`]: **x east, y down, z north**,
//! metres. The ground is the plane `y = 0`; a point at height `h` above it has `y = −h`. With
//! these axes an unrotated camera looks north along +z with its x axis pointing east, and the
//! TartanAir writer's NED conversion maps world y (down) to NED z (down).
//!
//! # Layout
//!
//! A square grid of `blocks x blocks` city blocks of side [`CityLayout::pitch`]. Road centre lines
//! run along `x = i · pitch` and `z = j · pitch` for every integer `i`, `j` (the ground pattern is
//! periodic, so roads continue to the horizon); the city occupies `[0, blocks · pitch]²` plus one
//! ring of blocks outside it that closes the skyline. Each road is `2 · road_half_width` wide
//! with a right-hand driving lane centred [`CityLayout::LANE_OFFSET`] metres right of the centre
//! line and a parking lane near the kerb, and is flanked by sidewalks of `sidewalk_width`.
//! Street furniture (lamps, signs, trees, parked cars, bins) stands on sidewalks and parking
//! lanes and keeps [`CityLayout::INTERSECTION_CLEARANCE`] metres away from intersection centres,
//! so that every camera path built by [`crate::TrajectoryKind`] stays in free space.
//!
//! # Ray casting
//!
//! Every object is one parry3d primitive (cuboid, cylinder or ball) with a pose that is a
//! translation plus a rotation about the vertical axis. The primitives' AABBs are organised in a
//! parry3d [`Bvh`] (binned SAH build), queried best-first with parry's SIMD ray-AABB test; each
//! leaf is tested with the primitive's exact local ray cast. The ground plane is intersected
//! analytically and its distance bounds the BVH query. parry3d runs in `f32` on glam types, so
//! geometry is converted at this boundary (`to_g` / `from_g`); the public API is nalgebra `f64`.

use super::SynthError;
use flowloop_geometry::{Quat, Se3, Vec3};
use parry3d::bounding_volume::Aabb;
use parry3d::math::{Pose as GPose, Rot3 as GQuat, Vector as GVec};
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{Ball, Cuboid, Cylinder, Shape as _};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// nalgebra `f64` vector to glam `f32` vector (parry's math type).
#[inline]
pub(crate) fn to_g(v: &Vec3) -> GVec {
    GVec::new(v.x as f32, v.y as f32, v.z as f32)
}

/// glam `f32` vector to nalgebra `f64` vector.
#[inline]
pub(crate) fn from_g(v: GVec) -> Vec3 {
    Vec3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z))
}

/// Linear-RGB albedo in `[0, 1]`.
pub type Rgb = [f32; 3];

/// The geometric primitive of an [`Object`] (dimensions in metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// An axis-aligned box (before the object's yaw) with the given half extents.
    Box {
        /// Half extents along the object's local x, y (vertical) and z axes.
        half_extents: Vec3,
    },
    /// A vertical cylinder.
    Cylinder {
        /// Radius.
        radius: f64,
        /// Half of the height.
        half_height: f64,
    },
    /// A ball.
    Sphere {
        /// Radius.
        radius: f64,
    },
}

/// Facade patterns of buildings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FacadeStyle {
    /// Stone or brick courses with mortar lines and per-brick colour variation.
    Brick,
    /// Concrete panels with seams and rain streaks.
    Panels,
    /// A glass curtain wall with mullions.
    Glass,
    /// Smooth plaster with stains.
    Plaster,
}

/// Appearance of a building.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Facade {
    /// Wall albedo in the `day`, `dusk` and `night` conditions.
    pub color: Rgb,
    /// Wall albedo in the `winter` condition (the facades are repainted).
    pub winter_color: Rgb,
    /// Wall pattern.
    pub style: FacadeStyle,
    /// Storey height, metres.
    pub floor_height: f32,
    /// Nominal horizontal window spacing, metres (adjusted so each face holds whole bays).
    pub window_pitch: f32,
    /// Window width as a fraction of the bay.
    pub window_fraction: f32,
    /// Per-building random salt for window tints, lit windows and stains.
    pub salt: u32,
}

/// Surface appearance of an [`Object`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    /// A building: facade pattern on the sides, gravel (or snow) on the roof.
    Building(Facade),
    /// Painted metal (lamp posts, sign posts), with faint vertical brushing.
    Metal(Rgb),
    /// A street-lamp head: emissive at dusk and night.
    Lamp,
    /// A traffic sign plate: a coloured disc or diamond with a border.
    Sign {
        /// Main colour.
        color: Rgb,
        /// Pattern selector.
        pattern: u8,
    },
    /// A car body or cabin: paint with a dark window band on the cabin.
    Car {
        /// Paint colour.
        color: Rgb,
        /// True for the cabin (windows all around).
        cabin: bool,
    },
    /// Wooden or painted street furniture (benches, bins, kiosks) with planks.
    Painted(Rgb),
    /// Tree bark.
    Bark,
    /// Tree foliage (bare branches in winter).
    Foliage(Rgb),
    /// Stone (monuments, fountain rims).
    Stone(Rgb),
}

/// One object of the world: a primitive at a pose with a material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    /// The primitive.
    pub shape: Shape,
    /// World position of the primitive's centre.
    pub center: Vec3,
    /// Rotation about the vertical (world y) axis, radians.
    pub yaw: f64,
    /// Appearance.
    pub material: Material,
}

/// What occupies a city block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// One to four buildings.
    Buildings,
    /// Grass with trees and benches.
    Park,
    /// A paved square with kiosks and a monument.
    Plaza,
    /// Outside the generated city: open ground.
    Field,
}

/// The street grid.
#[derive(Clone, Debug, PartialEq)]
pub struct CityLayout {
    /// Blocks per side of the city proper (roads `0..=blocks` are inside it).
    pub blocks: i32,
    /// Distance between neighbouring road centre lines, metres.
    pub pitch: f64,
    /// Half of the road width (kerb to kerb), metres.
    pub road_half_width: f64,
    /// Sidewalk width, metres.
    pub sidewalk_width: f64,
    /// Block kinds for blocks `-1..=blocks` in each axis, row-major in z.
    kinds: Vec<BlockKind>,
}

impl Default for CityLayout {
    fn default() -> Self {
        Self::new(6)
    }
}

impl CityLayout {
    /// Offset of the driving lane's centre right of the road centre line, metres.
    pub const LANE_OFFSET: f64 = 2.0;
    /// Offset of the parking lane's centre from the road centre line, metres.
    pub const PARKING_OFFSET: f64 = 6.0;
    /// No furniture or parked car within this distance of an intersection centre, metres.
    pub const INTERSECTION_CLEARANCE: f64 = 12.0;

    /// A grid of `blocks x blocks` building blocks with the default street dimensions
    /// (pitch 48 m, roads 15 m, sidewalks 3 m).
    pub fn new(blocks: i32) -> Self {
        let blocks = blocks.max(1);
        let n = (blocks + 2) as usize;
        Self {
            blocks,
            pitch: 48.0,
            road_half_width: 7.5,
            sidewalk_width: 3.0,
            kinds: vec![BlockKind::Buildings; n * n],
        }
    }

    /// Offset from a road centre line to the building line (kerb plus sidewalk), metres.
    pub fn building_line(&self) -> f64 {
        self.road_half_width + self.sidewalk_width
    }

    /// The kind of block `(bx, bz)`; [`BlockKind::Field`] outside the generated range.
    pub fn block_kind(&self, bx: i32, bz: i32) -> BlockKind {
        let n = self.blocks + 2;
        let (i, j) = (bx + 1, bz + 1);
        if i < 0 || j < 0 || i >= n || j >= n {
            return BlockKind::Field;
        }
        self.kinds[(j * n + i) as usize]
    }

    fn set_block_kind(&mut self, bx: i32, bz: i32, kind: BlockKind) {
        let n = self.blocks + 2;
        let (i, j) = (bx + 1, bz + 1);
        if i >= 0 && j >= 0 && i < n && j < n {
            self.kinds[(j * n + i) as usize] = kind;
        }
    }

    /// World position (on the ground) of intersection `(i, j)`.
    pub fn intersection(&self, i: i32, j: i32) -> Vec3 {
        Vec3::new(f64::from(i) * self.pitch, 0.0, f64::from(j) * self.pitch)
    }
}

/// An object hit by a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// Ray parameter of the hit (`point = origin + t · dir`).
    pub t: f64,
    /// World point of the hit.
    pub point: Vec3,
    /// Outward unit surface normal at the hit.
    pub normal: Vec3,
    /// Index into [`World::objects`], or `None` for the ground plane.
    pub object: Option<usize>,
}

/// Internal ray hit in `f32` (the render path).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Hit {
    pub t: f32,
    pub point: GVec,
    pub normal: GVec,
    /// `u32::MAX` for the ground.
    pub object: u32,
    /// For boxes: the local axis of the face (0, 1, 2) times the sign; for cylinders 1 is the
    /// side and ±2 the caps; for balls 0.
    pub face: i8,
    /// Point in the object's local frame (unrotated, relative to the centre).
    pub local: GVec,
}

pub(crate) const GROUND: u32 = u32::MAX;
/// No traversal hint.
pub(crate) const NO_HINT: u32 = u32::MAX;

#[derive(Clone, Debug)]
enum PrimShape {
    Cuboid(Cuboid),
    Cylinder(Cylinder),
    Ball(Ball),
}

#[derive(Clone, Debug)]
struct Prim {
    center: GVec,
    /// Rotation about y; identity for unrotated objects.
    rot: GQuat,
    inv_rot: GQuat,
    rotated: bool,
    shape: PrimShape,
}

impl Prim {
    fn new(o: &Object) -> Self {
        let rot = GQuat::from_rotation_y(o.yaw as f32);
        let shape = match o.shape {
            Shape::Box { half_extents } => PrimShape::Cuboid(Cuboid::new(to_g(&half_extents))),
            Shape::Cylinder {
                radius,
                half_height,
            } => PrimShape::Cylinder(Cylinder::new(half_height as f32, radius as f32)),
            Shape::Sphere { radius } => PrimShape::Ball(Ball::new(radius as f32)),
        };
        Self {
            center: to_g(&o.center),
            rot,
            inv_rot: rot.inverse(),
            rotated: o.yaw != 0.0,
            shape,
        }
    }

    fn pose(&self) -> GPose {
        GPose::from_parts(self.center, self.rot)
    }

    fn aabb(&self) -> Aabb {
        let pose = self.pose();
        match &self.shape {
            PrimShape::Cuboid(s) => s.compute_aabb(&pose),
            PrimShape::Cylinder(s) => s.compute_aabb(&pose),
            PrimShape::Ball(s) => s.compute_aabb(&pose),
        }
    }

    #[inline]
    fn to_local(&self, p: GVec) -> GVec {
        let d = p - self.center;
        if self.rotated { self.inv_rot * d } else { d }
    }

    #[inline]
    fn local_ray(&self, ray: &Ray) -> Ray {
        if self.rotated {
            Ray::new(
                self.inv_rot * (ray.origin - self.center),
                self.inv_rot * ray.dir,
            )
        } else {
            Ray::new(ray.origin - self.center, ray.dir)
        }
    }

    #[inline]
    fn cast(&self, ray: &Ray, max_t: f32) -> Option<f32> {
        let local = self.local_ray(ray);
        match &self.shape {
            PrimShape::Cuboid(s) => s.cast_local_ray(&local, max_t, true),
            PrimShape::Cylinder(s) => cast_cylinder(s, &local, max_t),
            PrimShape::Ball(s) => s.cast_local_ray(&local, max_t, true),
        }
    }

    /// Local point, face code and world normal of a hit at world point `p`.
    fn surface(&self, p: GVec) -> (GVec, i8, GVec) {
        let l = self.to_local(p);
        let (face, n_local) = match &self.shape {
            PrimShape::Cuboid(s) => {
                let h = s.half_extents;
                let r = GVec::new(l.x.abs() / h.x, l.y.abs() / h.y, l.z.abs() / h.z);
                let axis = if r.x >= r.y && r.x >= r.z {
                    0
                } else if r.y >= r.z {
                    1
                } else {
                    2
                };
                let sign = if l[axis] >= 0.0 { 1.0 } else { -1.0 };
                let mut n = GVec::ZERO;
                n[axis] = sign;
                ((axis as i8 + 1) * sign as i8, n)
            }
            PrimShape::Cylinder(s) => {
                let radial = (l.x * l.x + l.z * l.z).sqrt();
                let cap_dist = s.half_height - l.y.abs();
                let side_dist = s.radius - radial;
                if cap_dist < side_dist {
                    let sign = l.y.signum();
                    (2 * sign as i8, GVec::new(0.0, sign, 0.0))
                } else {
                    (1, GVec::new(l.x, 0.0, l.z) / radial.max(1e-12))
                }
            }
            PrimShape::Ball(_) => (0, l.normalize_or_zero()),
        };
        let n = if self.rotated {
            self.rot * n_local
        } else {
            n_local
        };
        (l, face, n)
    }

    fn distance(&self, p: GVec) -> f32 {
        let pose = self.pose();
        match &self.shape {
            PrimShape::Cuboid(s) => s.distance_to_point(&pose, p, true),
            PrimShape::Cylinder(s) => s.distance_to_point(&pose, p, true),
            PrimShape::Ball(s) => s.distance_to_point(&pose, p, true),
        }
    }
}

/// Exact ray cast against a vertical cylinder in its local frame.
///
/// parry3d casts rays on cylinders through its generic support-map (GJK) routine, which is slow
/// and converges only to a tolerance; the analytic quadratic is both exact and several times
/// cheaper, and gives the same surface. Solid semantics as parry's: an origin inside gives 0.
#[inline]
fn cast_cylinder(c: &Cylinder, ray: &Ray, max_t: f32) -> Option<f32> {
    let (o, d) = (ray.origin, ray.dir);
    let (r, hh) = (c.radius, c.half_height);
    // Slab in y.
    let (mut t0, mut t1) = if d.y.abs() < 1e-12 {
        if o.y.abs() > hh {
            return None;
        }
        (f32::NEG_INFINITY, f32::INFINITY)
    } else {
        let a = (-hh - o.y) / d.y;
        let b = (hh - o.y) / d.y;
        (a.min(b), a.max(b))
    };
    // Infinite cylinder x² + z² = r².
    let a = d.x * d.x + d.z * d.z;
    let b = o.x * d.x + o.z * d.z;
    let c0 = o.x * o.x + o.z * o.z - r * r;
    if a < 1e-20 {
        if c0 > 0.0 {
            return None;
        }
    } else {
        let disc = b * b - a * c0;
        if disc < 0.0 {
            return None;
        }
        let s = disc.sqrt();
        t0 = t0.max((-b - s) / a);
        t1 = t1.min((-b + s) / a);
    }
    if t0 > t1 || t1 < 0.0 {
        return None;
    }
    let t = t0.max(0.0);
    (t <= max_t).then_some(t)
}

/// A street lamp used as a light source at dusk and night.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LampLight {
    pub position: GVec,
}

/// The procedural world: layout, objects and the acceleration structure.
#[derive(Clone, Debug)]
pub struct World {
    seed: u64,
    layout: CityLayout,
    objects: Vec<Object>,
    prims: Vec<Prim>,
    bvh: Bvh,
    lamps: Vec<LampLight>,
    /// Lamp indices bucketed on a square grid of `LAMP_CELL` metres covering every lamp.
    lamp_grid: LampGrid,
    /// World y of the top of the tallest object (y points down, so the minimum).
    top_y: f32,
}

/// Side of the lamp lookup grid, metres; lamps further than this do not light a point.
pub(crate) const LAMP_CELL: f32 = 13.0;

#[inline]
fn cell_of(x: f32) -> i32 {
    super::noise::ffloor(x / LAMP_CELL) as i32
}

/// A dense grid of lamp buckets over the lamps' bounding box.
#[derive(Clone, Debug, Default)]
struct LampGrid {
    i0: i32,
    j0: i32,
    ni: i32,
    nj: i32,
    cells: Vec<Vec<u32>>,
}

impl LampGrid {
    fn new(lamps: &[LampLight]) -> Self {
        if lamps.is_empty() {
            return Self::default();
        }
        let cells_of: Vec<(i32, i32)> = lamps
            .iter()
            .map(|l| (cell_of(l.position.x), cell_of(l.position.z)))
            .collect();
        let i0 = cells_of.iter().map(|c| c.0).min().unwrap_or(0);
        let j0 = cells_of.iter().map(|c| c.1).min().unwrap_or(0);
        let ni = cells_of.iter().map(|c| c.0).max().unwrap_or(0) - i0 + 1;
        let nj = cells_of.iter().map(|c| c.1).max().unwrap_or(0) - j0 + 1;
        let mut cells = vec![Vec::new(); (ni * nj) as usize];
        for (k, (i, j)) in cells_of.into_iter().enumerate() {
            cells[((j - j0) * ni + (i - i0)) as usize].push(k as u32);
        }
        Self {
            i0,
            j0,
            ni,
            nj,
            cells,
        }
    }

    #[inline]
    fn cell(&self, i: i32, j: i32) -> Option<&Vec<u32>> {
        let (a, b) = (i - self.i0, j - self.j0);
        if a < 0 || b < 0 || a >= self.ni || b >= self.nj {
            return None;
        }
        self.cells.get((b * self.ni + a) as usize)
    }
}

impl World {
    /// The procedural city generated from `seed` (default layout, 6 x 6 blocks plus a ring).
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut layout = CityLayout::default();
        let objects = generate(&mut layout, &mut rng);
        Self::assemble(seed, layout, objects)
    }

    /// A world made of the given objects over the ground of `layout` (custom scenes and tests).
    ///
    /// # Errors
    /// [`SynthError::InvalidConfig`] if an object has a non-finite or non-positive dimension.
    pub fn from_objects(
        seed: u64,
        layout: CityLayout,
        objects: Vec<Object>,
    ) -> Result<Self, SynthError> {
        for (i, o) in objects.iter().enumerate() {
            let dims: Vec<f64> = match o.shape {
                Shape::Box { half_extents } => half_extents.iter().copied().collect(),
                Shape::Cylinder {
                    radius,
                    half_height,
                } => vec![radius, half_height],
                Shape::Sphere { radius } => vec![radius],
            };
            if dims.iter().any(|d| !d.is_finite() || *d <= 0.0)
                || !o.center.iter().all(|c| c.is_finite())
                || !o.yaw.is_finite()
            {
                return Err(SynthError::InvalidConfig(format!(
                    "object {i} has a non-finite or non-positive dimension: {o:?}"
                )));
            }
        }
        Ok(Self::assemble(seed, layout, objects))
    }

    fn assemble(seed: u64, layout: CityLayout, objects: Vec<Object>) -> Self {
        let prims: Vec<Prim> = objects.iter().map(Prim::new).collect();
        let aabbs: Vec<Aabb> = prims.iter().map(Prim::aabb).collect();
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs);
        let top_y = aabbs.iter().map(|a| a.mins.y).fold(0.0f32, f32::min);
        let mut lamps = Vec::new();
        for o in &objects {
            if matches!(o.material, Material::Lamp) {
                // Light emitted from just below the lamp head.
                let mut p = to_g(&o.center);
                p.y += 0.2;
                lamps.push(LampLight { position: p });
            }
        }
        let lamp_grid = LampGrid::new(&lamps);
        Self {
            seed,
            layout,
            objects,
            prims,
            bvh,
            lamps,
            lamp_grid,
            top_y,
        }
    }

    /// The seed the world was generated from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The street grid.
    pub fn layout(&self) -> &CityLayout {
        &self.layout
    }

    /// All objects; [`RayHit::object`] indexes this slice.
    pub fn objects(&self) -> &[Object] {
        &self.objects
    }

    pub(crate) fn lamps_near(&self, x: f32, z: f32) -> impl Iterator<Item = &LampLight> {
        let g = &self.lamp_grid;
        let (cx, cz) = (cell_of(x), cell_of(z));
        (-1..=1)
            .flat_map(move |dz| (-1..=1).map(move |dx| (cx + dx, cz + dz)))
            .filter_map(move |(i, j)| g.cell(i, j))
            .flatten()
            .map(|&i| &self.lamps[i as usize])
    }

    /// Nearest object hit along the ray with parameter in `[0, max_t)`, objects only.
    ///
    /// `hint` is an object to test first (the hit of the neighbouring pixel, [`NO_HINT`] for
    /// none); its distance tightens the bound of the BVH query, which then only visits nodes the
    /// ray enters before that hit. The result does not depend on the hint (up to exact ties); on
    /// return `hint` holds the object hit. The bound is also clipped where the ray rises above
    /// the tallest object.
    #[inline]
    pub(crate) fn nearest_object(
        &self,
        origin: GVec,
        dir: GVec,
        max_t: f32,
        hint: &mut u32,
    ) -> Option<(u32, f32)> {
        let mut bound = max_t;
        if dir.y < 0.0 {
            bound = bound.min((self.top_y - origin.y) / dir.y);
        }
        if bound <= 0.0 {
            *hint = NO_HINT;
            return None;
        }
        let ray = Ray::new(origin, dir);
        let mut best = None;
        if let Some(p) = self.prims.get(*hint as usize)
            && let Some(t) = p.cast(&ray, bound)
            && t < bound
        {
            bound = t;
            best = Some((*hint, t));
        }
        if let Some(found) = self
            .bvh
            .cast_ray(&ray, bound, |i, b| self.prims[i as usize].cast(&ray, b))
        {
            best = Some(found);
        }
        *hint = best.map_or(NO_HINT, |b| b.0);
        best
    }

    /// Nearest surface (ground plane or object) along the ray; `None` for the sky. `hint` as in
    /// [`World::nearest_object`].
    #[inline]
    pub(crate) fn trace(&self, origin: GVec, dir: GVec, hint: &mut u32) -> Option<Hit> {
        // The ground y = 0 (y points down): hit when the ray descends from above it.
        let t_ground = if dir.y > 0.0 && origin.y < 0.0 {
            -origin.y / dir.y
        } else {
            f32::MAX
        };
        match self.nearest_object(origin, dir, t_ground, hint) {
            Some((i, t)) => {
                let point = origin + dir * t;
                let (local, face, normal) = self.prims[i as usize].surface(point);
                Some(Hit {
                    t,
                    point,
                    normal,
                    object: i,
                    face,
                    local,
                })
            }
            None if t_ground < f32::MAX => {
                let mut point = origin + dir * t_ground;
                point.y = 0.0;
                Some(Hit {
                    t: t_ground,
                    point,
                    normal: GVec::new(0.0, -1.0, 0.0),
                    object: GROUND,
                    face: 0,
                    local: point,
                })
            }
            None => None,
        }
    }

    /// Casts a ray (`point = origin + t · dir`, `dir` need not be unit) against the ground and
    /// every object and returns the nearest hit, or `None` if the ray escapes to the sky.
    ///
    /// Computed in `f32` (parry3d's precision): `t` is accurate to about `1e-6` relative.
    pub fn cast_ray(&self, origin: &Vec3, dir: &Vec3) -> Option<RayHit> {
        let mut hint = NO_HINT;
        let h = self.trace(to_g(origin), to_g(dir), &mut hint)?;
        Some(RayHit {
            t: f64::from(h.t),
            point: from_g(h.point),
            normal: from_g(h.normal),
            object: (h.object != GROUND).then_some(h.object as usize),
        })
    }

    /// A random camera pose on a street of the city proper, for training on arbitrary
    /// viewpoints: a point on an interior road (up to 4 m either side of the centre line, away
    /// from intersections), 1.2–3 m above the ground, looking along the road in either direction
    /// within ±30° of yaw, ±6° of pitch and ±3° of roll, at least 1 m from every object.
    /// Deterministic given the state of `rng`.
    pub fn sample_street_pose<R: Rng + ?Sized>(&self, rng: &mut R) -> Se3 {
        let l = &self.layout;
        let hi = l.blocks.max(2) - 1;
        let deg = std::f64::consts::PI / 180.0;
        for _ in 0..64 {
            let line = f64::from(rng.random_range(1..=hi)) * l.pitch;
            let along = rng.random_range(0.0..f64::from(l.blocks) * l.pitch);
            let across = rng.random_range(-4.0..4.0);
            let on_x_road = rng.random_bool(0.5);
            // Distance to the nearest intersection along the road.
            let to_cross = (along / l.pitch - (along / l.pitch).round()).abs() * l.pitch;
            if to_cross < 2.0 {
                continue;
            }
            let (x, z, base_yaw) = if on_x_road {
                (line + across, along, 0.0)
            } else {
                (along, line + across, 0.5 * std::f64::consts::PI)
            };
            let flip = if rng.random_bool(0.5) {
                std::f64::consts::PI
            } else {
                0.0
            };
            let yaw = base_yaw + flip + rng.random_range(-30.0..30.0) * deg;
            let pitch = rng.random_range(-6.0..6.0) * deg;
            let roll = rng.random_range(-3.0..3.0) * deg;
            let q = Quat::from_axis_angle(&Vec3::y_axis(), yaw)
                * Quat::from_axis_angle(&Vec3::x_axis(), pitch)
                * Quat::from_axis_angle(&Vec3::z_axis(), roll);
            let p = Vec3::new(x, -rng.random_range(1.2..3.0), z);
            let pose = Se3::new(q, p);
            if self.clearance(&p, 1.0) >= 1.0 {
                return pose;
            }
        }
        // Practically unreachable in generated cities: a road centre, 2 m up, looking north.
        Se3::from_translation(Vec3::new(l.pitch, -2.0, 0.5 * l.pitch))
    }

    /// Distance from `p` to the nearest object (0 inside one) or to the ground, whichever is
    /// smaller; `max` if nothing is within `max` metres.
    pub fn clearance(&self, p: &Vec3, max: f64) -> f64 {
        let g = to_g(p);
        let ground = (-p.y).max(0.0);
        let r = max.min(ground) as f32;
        let query = Aabb::new(g - GVec::splat(r), g + GVec::splat(r));
        let mut best = r;
        for i in self.bvh.intersect_aabb(&query) {
            best = best.min(self.prims[i as usize].distance(g));
        }
        f64::from(best)
    }
}

// ---------------------------------------------------------------------------------------------
// Generation
// ---------------------------------------------------------------------------------------------

fn srgb_to_linear(c: [u8; 3]) -> Rgb {
    let f = |v: u8| {
        let x = f32::from(v) / 255.0;
        x * x
    };
    [f(c[0]), f(c[1]), f(c[2])]
}

const FACADE_COLORS: [[u8; 3]; 14] = [
    [176, 96, 72],   // red brick
    [150, 78, 60],   // dark brick
    [196, 170, 132], // sandstone
    [210, 200, 180], // cream
    [140, 140, 138], // concrete
    [170, 168, 160], // light concrete
    [110, 120, 130], // slate
    [190, 130, 90],  // terracotta
    [120, 140, 110], // sage
    [220, 215, 205], // white plaster
    [160, 110, 120], // mauve
    [100, 110, 140], // blue-grey
    [200, 170, 90],  // ochre
    [90, 80, 75],    // dark stone
];

const WINTER_COLORS: [[u8; 3]; 10] = [
    [80, 90, 110],
    [150, 60, 50],
    [230, 225, 210],
    [60, 100, 90],
    [180, 180, 185],
    [200, 140, 60],
    [120, 70, 90],
    [70, 70, 70],
    [170, 120, 80],
    [110, 150, 170],
];

const CAR_COLORS: [[u8; 3]; 9] = [
    [200, 20, 20],
    [20, 40, 160],
    [230, 230, 230],
    [30, 30, 30],
    [150, 150, 155],
    [20, 110, 50],
    [230, 180, 20],
    [90, 50, 30],
    [60, 120, 170],
];

fn pick<R: Rng>(rng: &mut R, palette: &[[u8; 3]]) -> Rgb {
    let c = palette[rng.random_range(0..palette.len())];
    let j = rng.random_range(0.9f32..1.1);
    let lin = srgb_to_linear(c);
    [
        (lin[0] * j).min(1.0),
        (lin[1] * j).min(1.0),
        (lin[2] * j).min(1.0),
    ]
}

fn push_box(out: &mut Vec<Object>, center: Vec3, half_extents: Vec3, yaw: f64, material: Material) {
    out.push(Object {
        shape: Shape::Box { half_extents },
        center,
        yaw,
        material,
    });
}

fn push_cylinder(out: &mut Vec<Object>, base: Vec3, radius: f64, height: f64, material: Material) {
    out.push(Object {
        shape: Shape::Cylinder {
            radius,
            half_height: 0.5 * height,
        },
        center: Vec3::new(base.x, -0.5 * height, base.z),
        yaw: 0.0,
        material,
    });
}

/// An axis-aligned rectangle `[x0, x1] x [z0, z1]` on the ground.
#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: f64,
    x1: f64,
    z0: f64,
    z1: f64,
}

fn building<R: Rng>(rng: &mut R, out: &mut Vec<Object>, lot: Rect, height: f64) {
    let style = match rng.random_range(0..10) {
        0..=3 => FacadeStyle::Brick,
        4..=5 => FacadeStyle::Panels,
        6..=7 => FacadeStyle::Plaster,
        _ => FacadeStyle::Glass,
    };
    let facade = Facade {
        color: pick(rng, &FACADE_COLORS),
        winter_color: pick(rng, &WINTER_COLORS),
        style,
        floor_height: rng.random_range(3.0f32..3.8),
        window_pitch: rng.random_range(2.2f32..3.6),
        window_fraction: rng.random_range(0.4f32..0.7),
        salt: rng.random(),
    };
    let (cx, cz) = (0.5 * (lot.x0 + lot.x1), 0.5 * (lot.z0 + lot.z1));
    let (hx, hz) = (0.5 * (lot.x1 - lot.x0), 0.5 * (lot.z1 - lot.z0));
    push_box(
        out,
        Vec3::new(cx, -0.5 * height, cz),
        Vec3::new(hx, 0.5 * height, hz),
        0.0,
        Material::Building(facade),
    );
    // A set-back upper tower on some buildings.
    if hx > 6.0 && hz > 6.0 && rng.random_bool(0.3) {
        let (tx, tz) = (
            hx * rng.random_range(0.5..0.8),
            hz * rng.random_range(0.5..0.8),
        );
        let extra = rng.random_range(6.0..20.0);
        let mut f2 = facade;
        f2.salt = rng.random();
        push_box(
            out,
            Vec3::new(cx, -(height + 0.5 * extra), cz),
            Vec3::new(tx, 0.5 * extra, tz),
            0.0,
            Material::Building(f2),
        );
    } else if rng.random_bool(0.6) {
        // Rooftop plant room / HVAC boxes.
        for _ in 0..rng.random_range(1..3) {
            let (bx, bz) = (rng.random_range(0.8..2.5), rng.random_range(0.8..2.5));
            let bh = rng.random_range(0.6..2.5);
            let px = cx + rng.random_range(-(hx - bx).max(0.1)..(hx - bx).max(0.2));
            let pz = cz + rng.random_range(-(hz - bz).max(0.1)..(hz - bz).max(0.2));
            push_box(
                out,
                Vec3::new(px, -(height + 0.5 * bh), pz),
                Vec3::new(bx, 0.5 * bh, bz),
                0.0,
                Material::Painted(pick(
                    rng,
                    &[[150, 150, 150], [120, 125, 130], [180, 175, 170]],
                )),
            );
        }
    }
}

fn buildings_block<R: Rng>(
    rng: &mut R,
    out: &mut Vec<Object>,
    area: Rect,
    ring: bool,
    center_dist: f64,
) {
    // Lots: 1, 2 (split in x or z) or 4.
    let gap = rng.random_range(2.0..4.0);
    let mut lots = Vec::new();
    let split = rng.random_range(0..20);
    let fx = rng.random_range(0.35..0.65);
    let fz = rng.random_range(0.35..0.65);
    let mx = area.x0 + fx * (area.x1 - area.x0);
    let mz = area.z0 + fz * (area.z1 - area.z0);
    match split {
        0..=3 => lots.push(area),
        4..=7 => {
            lots.push(Rect {
                x1: mx - 0.5 * gap,
                ..area
            });
            lots.push(Rect {
                x0: mx + 0.5 * gap,
                ..area
            });
        }
        8..=11 => {
            lots.push(Rect {
                z1: mz - 0.5 * gap,
                ..area
            });
            lots.push(Rect {
                z0: mz + 0.5 * gap,
                ..area
            });
        }
        _ => {
            let (a, b) = (mx - 0.5 * gap, mx + 0.5 * gap);
            let (c, d) = (mz - 0.5 * gap, mz + 0.5 * gap);
            lots.push(Rect {
                x1: a,
                z1: c,
                ..area
            });
            lots.push(Rect {
                x0: b,
                z1: c,
                ..area
            });
            lots.push(Rect {
                x1: a,
                z0: d,
                ..area
            });
            lots.push(Rect {
                x0: b,
                z0: d,
                ..area
            });
        }
    }
    for lot in lots {
        // Set back from the building line by up to 1.5 m on every side.
        let lot = Rect {
            x0: lot.x0 + rng.random_range(0.0..1.5),
            x1: lot.x1 - rng.random_range(0.0..1.5),
            z0: lot.z0 + rng.random_range(0.0..1.5),
            z1: lot.z1 - rng.random_range(0.0..1.5),
        };
        if lot.x1 - lot.x0 < 4.0 || lot.z1 - lot.z0 < 4.0 {
            continue;
        }
        let height = if ring {
            rng.random_range(18.0..48.0)
        } else {
            // Taller towards the city centre.
            let base = 30.0 - 14.0 * center_dist;
            rng.random_range(0.35 * base..1.4 * base).max(7.0)
        };
        building(rng, out, lot, height);
    }
}

fn tree<R: Rng>(rng: &mut R, out: &mut Vec<Object>, x: f64, z: f64) {
    let trunk_h = rng.random_range(2.6..3.6);
    push_cylinder(
        out,
        Vec3::new(x, 0.0, z),
        rng.random_range(0.14..0.22),
        trunk_h,
        Material::Bark,
    );
    let r = rng.random_range(1.4..2.0);
    let green = pick(
        rng,
        &[[70, 110, 40], [50, 90, 40], [90, 120, 50], [60, 100, 60]],
    );
    out.push(Object {
        shape: Shape::Sphere { radius: r },
        center: Vec3::new(x, -(trunk_h + 0.7 * r), z),
        yaw: 0.0,
        material: Material::Foliage(green),
    });
}

fn park_block<R: Rng>(rng: &mut R, out: &mut Vec<Object>, area: Rect) {
    let mut placed: Vec<(f64, f64)> = Vec::new();
    for _ in 0..40 {
        if placed.len() >= 14 {
            break;
        }
        let x = rng.random_range(area.x0 + 2.5..area.x1 - 2.5);
        let z = rng.random_range(area.z0 + 2.5..area.z1 - 2.5);
        if placed.iter().all(|&(a, b)| (a - x).hypot(b - z) > 5.0) {
            placed.push((x, z));
            tree(rng, out, x, z);
        }
    }
    for _ in 0..rng.random_range(2..5) {
        let x = rng.random_range(area.x0 + 2.0..area.x1 - 2.0);
        let z = rng.random_range(area.z0 + 2.0..area.z1 - 2.0);
        if placed.iter().all(|&(a, b)| (a - x).hypot(b - z) > 2.8) {
            push_box(
                out,
                Vec3::new(x, -0.25, z),
                Vec3::new(0.9, 0.25, 0.3),
                rng.random_range(0.0..std::f64::consts::PI),
                Material::Painted(pick(rng, &[[120, 80, 40], [60, 90, 50], [90, 60, 40]])),
            );
        }
    }
}

fn plaza_block<R: Rng>(rng: &mut R, out: &mut Vec<Object>, area: Rect) {
    let (cx, cz) = (0.5 * (area.x0 + area.x1), 0.5 * (area.z0 + area.z1));
    let stone = pick(rng, &[[180, 170, 150], [140, 140, 140], [200, 190, 170]]);
    // Monument: plinth plus column or obelisk.
    push_box(
        out,
        Vec3::new(cx, -0.6, cz),
        Vec3::new(2.0, 0.6, 2.0),
        0.0,
        Material::Stone(stone),
    );
    if rng.random_bool(0.5) {
        // A column standing on the 1.2 m plinth.
        out.push(Object {
            shape: Shape::Cylinder {
                radius: 0.6,
                half_height: 3.5,
            },
            center: Vec3::new(cx, -(1.2 + 3.5), cz),
            yaw: 0.0,
            material: Material::Stone(stone),
        });
    } else {
        push_box(
            out,
            Vec3::new(cx, -5.2, cz),
            Vec3::new(0.7, 4.0, 0.7),
            rng.random_range(0.0..1.5),
            Material::Stone(stone),
        );
    }
    // Kiosks near the corners.
    for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        if rng.random_bool(0.6) {
            let x = cx + sx * rng.random_range(6.0..9.0);
            let z = cz + sz * rng.random_range(6.0..9.0);
            let h = rng.random_range(2.4..3.2);
            push_box(
                out,
                Vec3::new(x, -0.5 * h, z),
                Vec3::new(
                    rng.random_range(1.2..2.0),
                    0.5 * h,
                    rng.random_range(1.2..2.0),
                ),
                rng.random_range(-0.4..0.4),
                Material::Painted(pick(
                    rng,
                    &[[40, 90, 60], [150, 40, 40], [200, 180, 120], [50, 60, 120]],
                )),
            );
        } else {
            tree(rng, out, cx + sx * 8.0, cz + sz * 8.0);
        }
    }
}

/// Street furniture along one road segment between two intersections.
///
/// `origin` is the first intersection, `along` the unit road direction (x or z axis) and
/// `across` the unit normal pointing to side +1.
fn street_segment<R: Rng>(
    rng: &mut R,
    out: &mut Vec<Object>,
    layout: &CityLayout,
    origin: Vec3,
    along: Vec3,
    across: Vec3,
) {
    let p = layout.pitch;
    let lamp_offset = layout.road_half_width + 0.8;
    let tree_offset = layout.road_half_width + 1.9;
    let at = |t: f64, off: f64| origin + along * t + across * off;
    let yaw_along = along.x.atan2(along.z);
    let steel = srgb_to_linear([110, 115, 120]);
    for side in [-1.0, 1.0] {
        // Lamps, staggered between the sides.
        let lamp_ts: &[f64] = if side > 0.0 { &[0.33, 0.67] } else { &[0.5] };
        for &f in lamp_ts {
            let base = at(f * p, side * lamp_offset);
            push_cylinder(out, base, 0.1, 6.0, Material::Metal(steel));
            // Head overhanging the road by 0.9 m.
            let head = base - across * side * 0.45 + Vec3::new(0.0, -6.0, 0.0);
            out.push(Object {
                shape: Shape::Box {
                    half_extents: Vec3::new(0.6, 0.09, 0.16),
                },
                center: head,
                // Local z along the road, local x across it.
                yaw: yaw_along,
                material: Material::Lamp,
            });
        }
        // Trees between lamps.
        for f in [0.42, 0.58] {
            if rng.random_bool(0.45) {
                let t = f * p + rng.random_range(-1.0..1.0);
                let b = at(t, side * tree_offset);
                tree(rng, out, b.x, b.z);
            }
        }
        // A sign near one end of the segment on each side, facing along the road.
        for (t, dir) in [(13.0, 1.0), (p - 13.0, -1.0)] {
            if side != dir || !rng.random_bool(0.7) {
                continue;
            }
            let base = at(t, side * (layout.road_half_width + 0.5));
            push_cylinder(out, base, 0.04, 2.3, Material::Metal(steel));
            let color = pick(
                rng,
                &[[200, 20, 20], [20, 60, 170], [230, 190, 20], [20, 120, 60]],
            );
            out.push(Object {
                shape: Shape::Box {
                    half_extents: Vec3::new(0.35, 0.35, 0.015),
                },
                center: base + Vec3::new(0.0, -2.55, 0.0) - along * dir * 0.06,
                yaw: yaw_along,
                material: Material::Sign {
                    color,
                    pattern: rng.random_range(0..4),
                },
            });
        }
        // Parked cars in the parking lane.
        let mut t = layout_clear_start() + rng.random_range(0.0..3.0);
        while t < p - layout_clear_start() - 4.6 {
            if rng.random_bool(0.45) {
                let color = pick(rng, &CAR_COLORS);
                let len = rng.random_range(3.8..4.8);
                let c = at(t + 0.5 * len, side * CityLayout::PARKING_OFFSET);
                out.push(Object {
                    shape: Shape::Box {
                        half_extents: Vec3::new(0.88, 0.36, 0.5 * len),
                    },
                    center: c + Vec3::new(0.0, -0.62, 0.0),
                    yaw: yaw_along,
                    material: Material::Car {
                        color,
                        cabin: false,
                    },
                });
                out.push(Object {
                    shape: Shape::Box {
                        half_extents: Vec3::new(0.8, 0.3, 0.26 * len),
                    },
                    center: c + Vec3::new(0.0, -1.28, 0.0) - along * (0.05 * len),
                    yaw: yaw_along,
                    material: Material::Car { color, cabin: true },
                });
                t += len + rng.random_range(0.8..2.5);
            } else {
                t += rng.random_range(3.0..6.0);
            }
        }
        // A bin or bench against the building line.
        if rng.random_bool(0.5) {
            // Clear of the trees (0.42 p, 0.58 p) and lamps.
            let t = if rng.random_bool(0.5) { 15.0 } else { p - 15.0 };
            let c = at(t, side * (layout.building_line() - 0.9));
            let big = rng.random_bool(0.5);
            let half = if big {
                Vec3::new(0.6, 0.6, 1.0)
            } else {
                Vec3::new(0.3, 0.25, 0.9)
            };
            out.push(Object {
                shape: Shape::Box { half_extents: half },
                center: c + Vec3::new(0.0, -half.y, 0.0),
                yaw: yaw_along,
                material: Material::Painted(pick(
                    rng,
                    &[[40, 90, 50], [30, 60, 120], [120, 80, 40], [90, 90, 90]],
                )),
            });
        }
    }
}

fn layout_clear_start() -> f64 {
    CityLayout::INTERSECTION_CLEARANCE + 2.0
}

/// Generates the city's objects (and block kinds into `layout`).
fn generate(layout: &mut CityLayout, rng: &mut ChaCha8Rng) -> Vec<Object> {
    let g = layout.blocks;
    let p = layout.pitch;
    let bl = layout.building_line();
    let mut out = Vec::new();
    // Block kinds: parks and plazas only inside the city, never two parks side by side.
    for bz in -1..=g {
        for bx in -1..=g {
            let inside = bx >= 0 && bz >= 0 && bx < g && bz < g;
            let kind = if inside {
                match rng.random_range(0..100) {
                    0..=11 => BlockKind::Park,
                    12..=19 => BlockKind::Plaza,
                    _ => BlockKind::Buildings,
                }
            } else {
                BlockKind::Buildings
            };
            layout.set_block_kind(bx, bz, kind);
        }
    }
    let mid = 0.5 * f64::from(g);
    for bz in -1..=g {
        for bx in -1..=g {
            let area = Rect {
                x0: f64::from(bx) * p + bl,
                x1: f64::from(bx + 1) * p - bl,
                z0: f64::from(bz) * p + bl,
                z1: f64::from(bz + 1) * p - bl,
            };
            let ring = bx < 0 || bz < 0 || bx >= g || bz >= g;
            let cd = ((f64::from(bx) + 0.5 - mid).hypot(f64::from(bz) + 0.5 - mid) / mid).min(1.0);
            match layout.block_kind(bx, bz) {
                BlockKind::Buildings => buildings_block(rng, &mut out, area, ring, cd),
                BlockKind::Park => park_block(rng, &mut out, area),
                BlockKind::Plaza => plaza_block(rng, &mut out, area),
                BlockKind::Field => {}
            }
        }
    }
    // Street furniture on every road segment of the city proper.
    for i in 0..=g {
        for j in 0..g {
            // Road x = i·p running along +z from z = j·p.
            let o = layout.intersection(i, j);
            street_segment(rng, &mut out, layout, o, Vec3::z(), Vec3::x());
            // Road z = i·p running along +x from x = j·p.
            let o = layout.intersection(j, i);
            street_segment(rng, &mut out, layout, o, Vec3::x(), Vec3::z());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_cast_matches_parry() {
        let c = Cylinder::new(1.5, 0.4);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut hits = 0;
        for _ in 0..2000 {
            let o = GVec::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            );
            let target = GVec::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-1.6..1.6),
                rng.random_range(-0.5..0.5),
            );
            let ray = Ray::new(o, target - o);
            let ours = cast_cylinder(&c, &ray, 10.0);
            let theirs = c.cast_local_ray(&ray, 10.0, true);
            match (ours, theirs) {
                (Some(a), Some(b)) => {
                    hits += 1;
                    // Ours is exact: the hit lies on the surface (or the origin is inside).
                    let p = ray.point_at(a);
                    let radial = (p.x * p.x + p.z * p.z).sqrt();
                    let on_side = (radial - 0.4).abs() < 1e-5 && p.y.abs() <= 1.5 + 1e-5;
                    let on_cap = (p.y.abs() - 1.5).abs() < 1e-5 && radial <= 0.4 + 1e-5;
                    assert!(
                        on_side || on_cap || a == 0.0,
                        "hit {p:?} not on the surface"
                    );
                    // parry's GJK-based cast agrees to its convergence tolerance.
                    assert!((a - b).abs() < 1e-2, "{a} vs {b}");
                }
                (None, None) => {}
                // Grazing rays may differ within parry's GJK tolerance.
                (a, b) => {
                    let t = a.or(b).unwrap_or(0.0);
                    let p = ray.point_at(t);
                    let on_edge = ((p.x * p.x + p.z * p.z).sqrt() - 0.4).abs() < 1e-2
                        || (p.y.abs() - 1.5).abs() < 1e-2;
                    assert!(on_edge, "{a:?} vs {b:?}");
                }
            }
        }
        assert!(hits > 500);
    }

    #[test]
    fn generated_world_is_deterministic_and_rich() {
        let a = World::new(11);
        let b = World::new(11);
        let c = World::new(12);
        assert_eq!(a.objects(), b.objects());
        assert_ne!(a.objects(), c.objects());
        assert!(a.objects().len() > 500, "{} objects", a.objects().len());
        assert!(!a.lamps.is_empty());
    }
}
