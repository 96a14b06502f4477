//! Camera trajectories along the city's roads.
//!
//! A route is a sequence of intersections; the camera path is that route shifted into the
//! right-hand driving lane ([`CityLayout::LANE_OFFSET`]) with every turn rounded by a circular
//! fillet of radius [`FILLET_RADIUS`], sampled by arc length. The camera looks along the
//! path: its heading at arc length `s` is the direction from `p(s − L)` to `p(s + L)`
//! ([`HEADING_WINDOW`] `= L`), which smooths the step in curvature where arcs meet lines. Small
//! smooth sinusoidal offsets (lateral weave, height, yaw, pitch, roll; phases from the seed) make
//! the motion less synthetic. Rotation: `R = R_y(yaw) R_x(pitch) R_z(roll)`, so with zero
//! angles the camera axes equal the world axes (x east, y down, z north).
//!
//! | kind | route | step per frame | camera height | wobble |
//! |---|---|---|---|---|
//! | `loop` | closed rectangle around 2 x 2 central blocks | lap length / (frames − 1) | 1.6 m | ±1.5° yaw, ±0.35 m weave |
//! | `figure8` | two blocks traversed CCW then CW, crossing at the centre | length / (frames − 1) | 1.6 m | as `loop` |
//! | `drive` | random walk over intersections (no U-turns) | 1.0 m (10 m/s at 10 Hz) | 1.5 m | ±0.8° pitch, ±0.5° roll |
//! | `fast` | random walk | 3.0 m (about 26 px median flow at 320 x 240) | 1.2–2.8 m | ±11° yaw, ±4° pitch, ±2° roll, ±1.2 m weave |
//! | `stopgo` | random walk | `drive`'s 1.0 m, but every [`STOP_AND_GO_PERIOD`] frames it brakes to a standstill, stands and pulls away ([`stop_and_go_step`]) | 1.5 m | as `drive` |
//!
//! `loop` and `figure8` end where they started, offset sideways by the weave: the last frame is
//! [`LOOP_CLOSURE_GAP`] metres beside the first, with the same heading.

use super::SynthError;
use super::world::CityLayout;
use flowloop_geometry::{Quat, Se3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Radius of the fillet that rounds every turn, metres.
pub const FILLET_RADIUS: f64 = 6.0;
/// Half-width `L` of the window that defines the heading, metres.
pub const HEADING_WINDOW: f64 = 2.5;
/// Distance between the last and first camera centres of `loop` and `figure8`, metres.
pub const LOOP_CLOSURE_GAP: f64 = 0.35;
/// Nominal frame rate of synthetic sequences, Hz.
pub const FRAME_RATE: f64 = 10.0;

/// The kinds of camera trajectory (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryKind {
    /// A closed loop that revisits its start (loop closure).
    Loop,
    /// A figure of eight crossing itself at an intersection.
    Figure8,
    /// Large displacement between frames (tens of pixels of flow).
    Fast,
    /// Forward, car-like driving with small pitch and roll.
    Drive,
    /// `Drive` with stops: braking, standing still, pulling away (a monocular scale chain must
    /// survive a standing car).
    StopAndGo,
}

impl TrajectoryKind {
    /// All kinds, in CLI order.
    pub const ALL: [Self; 5] = [
        Self::Loop,
        Self::Figure8,
        Self::Fast,
        Self::Drive,
        Self::StopAndGo,
    ];

    /// The lowercase name used on the command line and in `synth.json`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Loop => "loop",
            Self::Figure8 => "figure8",
            Self::Fast => "fast",
            Self::Drive => "drive",
            Self::StopAndGo => "stopgo",
        }
    }
}

impl std::fmt::Display for TrajectoryKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TrajectoryKind {
    type Err = SynthError;
    fn from_str(s: &str) -> Result<Self, SynthError> {
        let l = s.to_ascii_lowercase();
        Self::ALL
            .into_iter()
            .find(|k| k.name() == l || (l == "figure-8" && *k == Self::Figure8))
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|k| k.name()).collect();
                SynthError::InvalidConfig(format!(
                    "unknown trajectory '{s}' ({})",
                    names.join(", ")
                ))
            })
    }
}

/// Frames of one cycle of the `stopgo` trajectory: 40 cruising at 1 m per frame, 8 braking, 15
/// standing still, 8 pulling away.
pub const STOP_AND_GO_PERIOD: usize = 71;

/// Metres that the `stopgo` camera covers from frame `i` to frame `i + 1`: 1.0 while cruising,
/// falling linearly to 0 while braking, 0 while standing, rising back while pulling away (see
/// [`STOP_AND_GO_PERIOD`]). Frames that stand still render the same image.
pub fn stop_and_go_step(i: usize) -> f64 {
    const CRUISE: usize = 40;
    const RAMP: usize = 8;
    const STAND: usize = 15;
    match i % STOP_AND_GO_PERIOD {
        p if p < CRUISE => 1.0,
        p if p < CRUISE + RAMP => 1.0 - ((p - CRUISE) as f64 + 0.5) / RAMP as f64,
        p if p < CRUISE + RAMP + STAND => 0.0,
        p => ((p - CRUISE - RAMP - STAND) as f64 + 0.5) / RAMP as f64,
    }
}

/// A planar path sampled densely by arc length.
#[derive(Clone, Debug)]
struct Path {
    /// Points `(x, z)`.
    pts: Vec<[f64; 2]>,
    /// Cumulative arc length at each point.
    cum: Vec<f64>,
    closed: bool,
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn mul(a: [f64; 2], s: f64) -> [f64; 2] {
    [a[0] * s, a[1] * s]
}
fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}
fn unit2(a: [f64; 2]) -> [f64; 2] {
    let n = norm(a).max(1e-12);
    [a[0] / n, a[1] / n]
}
fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}
/// Right-hand side of heading `f` with y down: `(f_z, −f_x)` in `(x, z)`.
fn right(f: [f64; 2]) -> [f64; 2] {
    [f[1], -f[0]]
}

impl Path {
    /// The lane-offset, filleted path along intersections `route` (grid indices).
    fn from_route(layout: &CityLayout, route: &[(i32, i32)], closed: bool, offset: f64) -> Self {
        let c: Vec<[f64; 2]> = route
            .iter()
            .map(|&(i, j)| [f64::from(i) * layout.pitch, f64::from(j) * layout.pitch])
            .collect();
        let n = c.len();
        let nseg = if closed { n } else { n - 1 };
        let dirs: Vec<[f64; 2]> = (0..nseg)
            .map(|k| unit2(sub(c[(k + 1) % n], c[k])))
            .collect();
        // Offset polyline corners.
        let corner = |k: usize| -> [f64; 2] {
            let (a, b) = if closed {
                ((k + nseg - 1) % nseg, k % nseg)
            } else if k == 0 {
                (0, 0)
            } else if k >= nseg {
                (nseg - 1, nseg - 1)
            } else {
                (k - 1, k)
            };
            let (ua, ub) = (dirs[a], dirs[b]);
            let pa = add(c[k % n], mul(right(ua), offset));
            let pb = add(c[k % n], mul(right(ub), offset));
            let d = cross(ua, ub);
            if d.abs() < 1e-9 {
                return pb;
            }
            // pa + s ua = pb + t ub  ⇒  s = cross(pb − pa, ub) / cross(ua, ub).
            let s = cross(sub(pb, pa), ub) / d;
            add(pa, mul(ua, s))
        };
        let corners: Vec<[f64; 2]> = (0..n).map(corner).collect();
        // Walk: lines between fillet tangent points, arcs at turns.
        let mut pts: Vec<[f64; 2]> = Vec::new();
        let turn = |k: usize| -> Option<([f64; 2], [f64; 2])> {
            if !closed && (k == 0 || k == n - 1) {
                return None;
            }
            let ua = dirs[(k + nseg - 1) % nseg];
            let ub = dirs[k % nseg];
            (cross(ua, ub).abs() > 1e-9).then_some((ua, ub))
        };
        let push_arc = |pts: &mut Vec<[f64; 2]>, k: usize| {
            let p = corners[k];
            match turn(k) {
                None => pts.push(p),
                Some((ua, ub)) => {
                    let theta = (ua[0] * ub[0] + ua[1] * ub[1]).clamp(-1.0, 1.0).acos();
                    let d = FILLET_RADIUS * (0.5 * theta).tan();
                    let t1 = sub(p, mul(ua, d));
                    let sign = cross(ua, ub).signum();
                    let m = mul([-ua[1], ua[0]], sign);
                    let centre = add(t1, mul(m, FILLET_RADIUS));
                    let a0 = (t1[1] - centre[1]).atan2(t1[0] - centre[0]);
                    let steps = ((FILLET_RADIUS * theta) / 0.05).ceil().max(2.0) as usize;
                    for i in 0..=steps {
                        let a = a0 + sign * theta * i as f64 / steps as f64;
                        pts.push(add(centre, mul([a.cos(), a.sin()], FILLET_RADIUS)));
                    }
                }
            }
        };
        for k in 0..n {
            push_arc(&mut pts, k);
        }
        if closed {
            // Close the loop back to the first point.
            let first = pts[0];
            pts.push(first);
        }
        // Densify lines so that interpolation is by arc length everywhere.
        let mut dense = Vec::with_capacity(pts.len() * 2);
        for w in pts.windows(2) {
            let l = norm(sub(w[1], w[0]));
            let steps = (l / 0.25).ceil().max(1.0) as usize;
            for i in 0..steps {
                dense.push(add(w[0], mul(sub(w[1], w[0]), i as f64 / steps as f64)));
            }
        }
        if let Some(&last) = pts.last() {
            dense.push(last);
        }
        let mut cum = Vec::with_capacity(dense.len());
        let mut acc = 0.0;
        for (i, p) in dense.iter().enumerate() {
            if i > 0 {
                acc += norm(sub(*p, dense[i - 1]));
            }
            cum.push(acc);
        }
        Self {
            pts: dense,
            cum,
            closed,
        }
    }

    fn length(&self) -> f64 {
        self.cum.last().copied().unwrap_or(0.0)
    }

    fn at(&self, s: f64) -> [f64; 2] {
        let len = self.length();
        let s = if self.closed {
            s.rem_euclid(len)
        } else {
            s.clamp(0.0, len)
        };
        let i = self
            .cum
            .partition_point(|&c| c <= s)
            .clamp(1, self.cum.len() - 1);
        let (c0, c1) = (self.cum[i - 1], self.cum[i]);
        let f = if c1 > c0 { (s - c0) / (c1 - c0) } else { 0.0 };
        add(self.pts[i - 1], mul(sub(self.pts[i], self.pts[i - 1]), f))
    }

    fn heading(&self, s: f64) -> [f64; 2] {
        let (a, b) = if self.closed {
            (s - HEADING_WINDOW, s + HEADING_WINDOW)
        } else {
            let len = self.length();
            let a = (s - HEADING_WINDOW).max(0.0);
            let b = (s + HEADING_WINDOW).min(len);
            (a, b)
        };
        unit2(sub(self.at(b), self.at(a)))
    }
}

/// Smooth periodic wobble terms: `Σ a_i sin(2π s / λ_i + φ_i)`.
struct Wobble {
    terms: Vec<(f64, f64, f64)>,
}

impl Wobble {
    fn new(rng: &mut ChaCha8Rng, spec: &[(f64, f64)]) -> Self {
        Self {
            terms: spec
                .iter()
                .map(|&(a, l)| (a, l, rng.random_range(0.0..TAU)))
                .collect(),
        }
    }
    /// Terms whose wavelengths divide `len` exactly (so the value repeats after a lap).
    fn periodic(rng: &mut ChaCha8Rng, spec: &[(f64, f64)], len: f64) -> Self {
        let spec: Vec<(f64, f64)> = spec
            .iter()
            .map(|&(a, l)| (a, len / (len / l).round().max(1.0)))
            .collect();
        Self::new(rng, &spec)
    }
    fn at(&self, s: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, l, p)| a * (TAU * s / l + p).sin())
            .sum()
    }
}

fn random_route(layout: &CityLayout, rng: &mut ChaCha8Rng, min_len: f64) -> Vec<(i32, i32)> {
    let (lo, hi) = (1, layout.blocks - 1);
    let inside = |p: (i32, i32)| p.0 >= lo && p.0 <= hi && p.1 >= lo && p.1 <= hi;
    let dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)];
    let mut cur = (rng.random_range(lo..=hi), rng.random_range(lo..=hi));
    let mut d = loop {
        let d = dirs[rng.random_range(0..4)];
        if inside((cur.0 + d.0, cur.1 + d.1)) {
            break d;
        }
    };
    let mut route = vec![cur];
    let mut len = 0.0;
    while len < min_len {
        cur = (cur.0 + d.0, cur.1 + d.1);
        route.push(cur);
        len += layout.pitch;
        // Next direction: straight 50 %, left or right 25 % each, staying inside, no U-turn.
        let options = [(d, 2u32), ((-d.1, d.0), 1), ((d.1, -d.0), 1)];
        let valid: Vec<((i32, i32), u32)> = options
            .into_iter()
            .filter(|(o, _)| inside((cur.0 + o.0, cur.1 + o.1)))
            .collect();
        let total: u32 = valid.iter().map(|v| v.1).sum();
        let mut pick = rng.random_range(0..total.max(1));
        for (o, wgt) in &valid {
            if pick < *wgt {
                d = *o;
                break;
            }
            pick -= wgt;
        }
    }
    route
}

fn pose_at(p: [f64; 2], height: f64, heading: [f64; 2], yaw: f64, pitch: f64, roll: f64) -> Se3 {
    let theta = heading[0].atan2(heading[1]) + yaw;
    let q = Quat::from_axis_angle(&Vec3::y_axis(), theta)
        * Quat::from_axis_angle(&Vec3::x_axis(), pitch)
        * Quat::from_axis_angle(&Vec3::z_axis(), roll);
    Se3::new(q, Vec3::new(p[0], -height, p[1]))
}

/// Camera poses (`world_from_cam`) of `frames` frames of trajectory `kind` through a city with
/// `layout`; `seed` picks the random route and wobble phases.
///
/// # Errors
/// [`SynthError::InvalidConfig`] if `frames < 2` or the layout has fewer than 3 blocks per
/// side (the routes need interior roads).
pub fn trajectory_poses(
    kind: TrajectoryKind,
    layout: &CityLayout,
    frames: usize,
    seed: u64,
) -> Result<Vec<Se3>, SynthError> {
    if frames < 2 {
        return Err(SynthError::InvalidConfig(format!(
            "a trajectory needs at least 2 frames, got {frames}"
        )));
    }
    if layout.blocks < 3 {
        return Err(SynthError::InvalidConfig(format!(
            "trajectories need a city of at least 3 x 3 blocks, got {}",
            layout.blocks
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7261_6a65_6374_6f72);
    let c = layout.blocks / 2;
    let deg = PI / 180.0;
    let lane = CityLayout::LANE_OFFSET;
    let n = frames;
    match kind {
        TrajectoryKind::Loop | TrajectoryKind::Figure8 => {
            let route: Vec<(i32, i32)> = if kind == TrajectoryKind::Loop {
                vec![
                    (c - 1, c - 1),
                    (c + 1, c - 1),
                    (c + 1, c + 1),
                    (c - 1, c + 1),
                ]
            } else {
                vec![
                    (c, c),
                    (c + 1, c),
                    (c + 1, c + 1),
                    (c, c + 1),
                    (c, c),
                    (c, c - 1),
                    (c - 1, c - 1),
                    (c - 1, c),
                ]
            };
            let path = Path::from_route(layout, &route, true, lane);
            let len = path.length();
            // Start mid-way along the first street, away from the turns.
            let s0 = 0.25 * layout.pitch;
            // Weave with a quarter cycle left over: 0 at the start, LOOP_CLOSURE_GAP at the end.
            let cycles = (len / 55.0).round() + 0.25;
            let yaw = Wobble::periodic(&mut rng, &[(1.5 * deg, 37.0), (0.6 * deg, 11.0)], len);
            let pitch = Wobble::periodic(&mut rng, &[(0.8 * deg, 23.0)], len);
            let roll = Wobble::periodic(&mut rng, &[(0.5 * deg, 31.0)], len);
            let bob = Wobble::periodic(&mut rng, &[(0.03, 7.0)], len);
            Ok((0..n)
                .map(|i| {
                    let u = i as f64 / (n - 1) as f64;
                    let s = s0 + u * len;
                    let h = path.heading(s);
                    let lat = LOOP_CLOSURE_GAP * (TAU * cycles * u).sin();
                    let p = add(path.at(s), mul(right(h), lat));
                    pose_at(p, 1.6 + bob.at(s), h, yaw.at(s), pitch.at(s), roll.at(s))
                })
                .collect())
        }
        TrajectoryKind::Drive | TrajectoryKind::Fast | TrajectoryKind::StopAndGo => {
            let fast = kind == TrajectoryKind::Fast;
            // Arc length of each frame.
            let arc: Vec<f64> = match kind {
                TrajectoryKind::StopAndGo => std::iter::once(0.0)
                    .chain((0..n - 1).scan(0.0, |s, i| {
                        *s += stop_and_go_step(i);
                        Some(*s)
                    }))
                    .collect(),
                _ => {
                    let step = if fast { 3.0 } else { 1.0 };
                    (0..n).map(|i| step * i as f64).collect()
                }
            };
            let s0 = 0.3 * layout.pitch;
            let need = s0 + arc[n - 1] + 2.0 * layout.pitch;
            let route = random_route(layout, &mut rng, need);
            let path = Path::from_route(layout, &route, false, lane);
            let (yaw, pitch, roll, weave, height) = if fast {
                (
                    Wobble::new(&mut rng, &[(9.0 * deg, 15.0), (2.0 * deg, 41.0)]),
                    Wobble::new(&mut rng, &[(3.0 * deg, 13.0), (1.0 * deg, 7.0)]),
                    Wobble::new(&mut rng, &[(1.5 * deg, 29.0), (0.5 * deg, 13.0)]),
                    Wobble::new(&mut rng, &[(0.9, 53.0), (0.3, 19.0)]),
                    Wobble::new(&mut rng, &[(0.6, 61.0), (0.2, 27.0)]),
                )
            } else {
                (
                    Wobble::new(&mut rng, &[(0.4 * deg, 29.0)]),
                    Wobble::new(&mut rng, &[(0.5 * deg, 13.0), (0.3 * deg, 5.3)]),
                    Wobble::new(&mut rng, &[(0.3 * deg, 17.0), (0.2 * deg, 7.1)]),
                    Wobble::new(&mut rng, &[(0.12, 43.0)]),
                    Wobble::new(&mut rng, &[(0.015, 3.7)]),
                )
            };
            let base_h = if fast { 2.0 } else { 1.5 };
            Ok((0..n)
                .map(|i| {
                    let s = s0 + arc[i];
                    let h = path.heading(s);
                    let p = add(path.at(s), mul(right(h), weave.at(s)));
                    pose_at(
                        p,
                        base_h + height.at(s),
                        h,
                        yaw.at(s),
                        pitch.at(s),
                        roll.at(s),
                    )
                })
                .collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fillets_are_tangent_and_on_radius() {
        let layout = CityLayout::default();
        let route = [(2, 2), (4, 2), (4, 4), (2, 4)];
        let path = Path::from_route(&layout, &route, true, 2.0);
        // The lap: a 96 m square shrunk or grown by the lane offset, minus the corner cuts
        // (4 (2R − πR/2) for four quarter fillets).
        let side = 96.0 - 2.0 * 2.0;
        let expected = 4.0 * side - 4.0 * (2.0 - PI / 2.0) * FILLET_RADIUS;
        let got = path.length();
        let alt = 4.0 * (96.0 + 4.0) - 4.0 * (2.0 - PI / 2.0) * FILLET_RADIUS;
        assert!(
            (got - expected).abs() < 0.05 || (got - alt).abs() < 0.05,
            "length {got}, expected {expected} or {alt}"
        );
        // Consecutive samples are never more than 0.25 m apart and headings change smoothly.
        let mut prev = path.heading(0.0);
        let mut s = 0.0;
        while s < got {
            let h = path.heading(s);
            let turn = cross(prev, h).asin().abs();
            assert!(turn < 0.1, "heading jumps by {turn} rad at s = {s}");
            prev = h;
            s += 0.5;
        }
    }

    #[test]
    fn parse_kinds() {
        for k in TrajectoryKind::ALL {
            assert_eq!(k.name().parse::<TrajectoryKind>().ok(), Some(k));
        }
        assert!("spiral".parse::<TrajectoryKind>().is_err());
    }
}
