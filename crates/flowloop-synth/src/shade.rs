//! Materials, sky and lighting for the four appearance conditions.
//!
//! Shading is Lambertian (no view-dependent terms), so a surface point keeps its colour as the
//! camera moves: brightness constancy holds up to distance fog, which is what optical flow and
//! KLT tracking assume. Every texture is a function of the hit point in world or object
//! coordinates (never of the pixel), filtered by the pixel footprint (see [`super::noise`]).
//!
//! Radiance model, linear RGB:
//! `L = albedo · (E_sun max(0, n·s) + E_sky (1 − n_y)/2 + E_bounce (1 + n_y)/2 + E_lamps) + emission`,
//! with `n_y = n · (0, 1, 0)` (y points down), then fog `L ← L (1 − f) + fog · f`,
//! `f = 1 − exp(−distance / fog_distance)`.

use super::Condition;
use super::noise::{
    add3, band, band_weight, fbm, ffloor, fround, hash2, mix3, mul3, pulse, scale3, unit,
    value_noise,
};
use super::world::{BlockKind, FacadeStyle, GROUND, Hit, LAMP_CELL, Material, Rgb, Shape, World};

/// Squared reach of a street lamp, m².
const LAMP_RANGE2: f32 = LAMP_CELL * LAMP_CELL;
use parry3d::math::Vector as GVec;

/// Lighting and camera-response parameters of a condition.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Lighting {
    pub condition: Condition,
    /// Unit vector towards the sun (or moon).
    pub sun_dir: GVec,
    pub sun: Rgb,
    pub sky: Rgb,
    pub bounce: Rgb,
    /// Street-lamp intensity (0 = off).
    pub lamps: f32,
    /// Probability that a window is lit.
    pub lit_windows: f32,
    pub window_glow: Rgb,
    pub fog: Rgb,
    pub fog_distance: f32,
    /// Linear exposure multiplier before tone mapping.
    pub exposure: f32,
    /// Read-noise standard deviation, in 8-bit digital numbers.
    pub read_noise: f32,
    /// Shot-noise gain: variance (DN²) per DN of signal.
    pub shot_gain: f32,
    pub winter: bool,
}

fn dir_from(elevation_deg: f32, azimuth_deg: f32) -> GVec {
    let (e, a) = (elevation_deg.to_radians(), azimuth_deg.to_radians());
    // Azimuth from north (+z) towards east (+x); y is down.
    GVec::new(e.cos() * a.sin(), -e.sin(), e.cos() * a.cos())
}

impl Lighting {
    pub fn new(condition: Condition) -> Self {
        match condition {
            Condition::Day => Self {
                condition,
                sun_dir: dir_from(52.0, 35.0),
                sun: [2.6, 2.45, 2.2],
                sky: [0.55, 0.66, 0.85],
                bounce: [0.22, 0.2, 0.18],
                lamps: 0.0,
                lit_windows: 0.0,
                window_glow: [0.0; 3],
                fog: [0.62, 0.7, 0.82],
                fog_distance: 900.0,
                exposure: 1.0,
                read_noise: 0.6,
                shot_gain: 0.01,
                winter: false,
            },
            Condition::Dusk => Self {
                condition,
                sun_dir: dir_from(5.0, 250.0),
                sun: [1.5, 0.7, 0.32],
                sky: [0.28, 0.24, 0.34],
                bounce: [0.12, 0.08, 0.06],
                lamps: 3.0,
                lit_windows: 0.25,
                window_glow: [1.0, 0.7, 0.35],
                fog: [0.75, 0.45, 0.35],
                fog_distance: 600.0,
                exposure: 1.5,
                read_noise: 1.5,
                shot_gain: 0.05,
                winter: false,
            },
            Condition::Night => Self {
                condition,
                sun_dir: dir_from(40.0, 140.0),
                sun: [0.025, 0.03, 0.05],
                sky: [0.012, 0.015, 0.03],
                bounce: [0.004, 0.004, 0.006],
                lamps: 10.0,
                lit_windows: 0.4,
                window_glow: [1.6, 1.1, 0.55],
                fog: [0.02, 0.025, 0.04],
                fog_distance: 350.0,
                exposure: 2.2,
                read_noise: 4.5,
                shot_gain: 0.5,
                winter: false,
            },
            Condition::Winter => Self {
                condition,
                sun_dir: dir_from(22.0, 160.0),
                sun: [0.45, 0.46, 0.5],
                sky: [0.78, 0.8, 0.86],
                bounce: [0.35, 0.36, 0.38],
                lamps: 0.0,
                lit_windows: 0.05,
                window_glow: [0.6, 0.45, 0.25],
                fog: [0.74, 0.76, 0.8],
                fog_distance: 260.0,
                exposure: 0.85,
                read_noise: 0.8,
                shot_gain: 0.02,
                winter: true,
            },
        }
    }
}

#[inline]
fn smoothstep(a: f32, b: f32, x: f32) -> f32 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Surface albedo and emission.
struct Surface {
    albedo: Rgb,
    emission: Rgb,
}

impl Surface {
    fn diffuse(albedo: Rgb) -> Self {
        Self {
            albedo,
            emission: [0.0; 3],
        }
    }
}

/// Radiance (linear RGB, before exposure) of a surface hit seen along `dir` from distance
/// `dist`, with pixel footprint `fp` metres.
#[inline]
pub(crate) fn shade(world: &World, hit: &Hit, fp: f32, dist: f32, light: &Lighting) -> Rgb {
    let s = if hit.object == GROUND {
        ground(world, hit.point.x, hit.point.z, fp, light)
    } else {
        object_surface(world, hit, fp, light)
    };
    let n = hit.normal;
    let sun_k = n.dot(light.sun_dir).max(0.0);
    let up = 0.5 * (1.0 - n.y);
    let mut e = add3(
        add3(scale3(light.sun, sun_k), scale3(light.sky, up)),
        scale3(light.bounce, 1.0 - up),
    );
    if light.lamps > 0.0 {
        let mut acc = 0.0f32;
        for lamp in world.lamps_near(hit.point.x, hit.point.z) {
            let v = lamp.position - hit.point;
            let d2 = v.length_squared();
            if !(1e-6..=LAMP_RANGE2).contains(&d2) {
                continue;
            }
            let inv = d2.sqrt().recip();
            let lambert = (n.dot(v) * inv).max(0.0);
            // Lamps shine downwards: cosine lobe about -y (v.y < 0 when the lamp is above).
            let lobe = (-v.y * inv).max(0.0);
            // Smooth cut-off at LAMP_CELL metres keeps the 3x3-cell lookup exact.
            let fade = 1.0 - smoothstep(0.5 * LAMP_RANGE2, LAMP_RANGE2, d2);
            acc += lambert * lobe * fade / (d2 + 2.0);
        }
        e = add3(e, scale3([1.0, 0.78, 0.5], light.lamps * acc));
    }
    let lit = add3(mul3(s.albedo, e), s.emission);
    let f = 1.0 - (-dist / light.fog_distance).exp();
    mix3(lit, light.fog, f)
}

// ---------------------------------------------------------------------------------------------
// Ground
// ---------------------------------------------------------------------------------------------

fn asphalt(x: f32, z: f32, fp: f32, winter: bool) -> Rgb {
    let n = fbm(x, z, 101, 0.35, 4, fp);
    // Aggregate at two fine scales, faded out with distance.
    let speck = 0.5 + band_weight(9.0, fp) * (value_noise(x * 9.0, z * 9.0, 7) - 0.5);
    let grit = 0.5 + band_weight(27.0, fp) * (value_noise(x * 27.0, z * 27.0, 8) - 0.5);
    let patch = smoothstep(0.62, 0.68, value_noise(x * 0.06 + 3.1, z * 0.06, 55));
    // Tar-sealed cracks along an iso-line of low-frequency noise (about 5 cm wide).
    let cn = value_noise(x * 0.2, z * 0.2 + 11.0, 57);
    let crack = (0.05 / fp.max(1e-4)).min(1.0)
        * (1.0 - smoothstep(0.0, 0.2 * fp.max(0.05), (cn - 0.5).abs()));
    let mut v = 0.05
        * (0.55 + 0.9 * n)
        * (0.75 + 0.5 * speck)
        * (0.85 + 0.3 * grit)
        * (1.0 - 0.35 * patch)
        * (1.0 - 0.6 * crack);
    if winter {
        v *= 1.3;
    }
    [v, v, v * 1.05]
}

/// Ground albedo at `(x, z)`.
fn ground(world: &World, x: f32, z: f32, fp: f32, light: &Lighting) -> Surface {
    let layout = world.layout();
    let p = layout.pitch as f32;
    let rh = layout.road_half_width as f32;
    let sw = layout.sidewalk_width as f32;
    let (ix, iz) = (fround(x / p), fround(z / p));
    let (dx, dz) = (x - ix * p, z - iz * p);
    let (adx, adz) = (dx.abs(), dz.abs());
    let winter = light.winter;
    let white = if winter {
        [0.3, 0.3, 0.3]
    } else {
        [0.7, 0.7, 0.68]
    };
    if adx < rh || adz < rh {
        let mut c = asphalt(x, z, fp, winter);
        if adx < rh && adz < rh {
            // Intersection: plain asphalt with a faint centre box.
            let m = band(adx.max(adz), rh - 1.2, rh - 1.05, fp);
            c = mix3(c, [0.5, 0.45, 0.1], 0.6 * m);
        } else {
            // Along-road and across-road coordinates.
            let (across, along, dist) = if adx < rh { (dx, z, adz) } else { (dz, x, adx) };
            let a = across.abs();
            // Dashed centre line.
            let centre = band(across, -0.08, 0.08, fp) * pulse(along, 6.0, 0.5, 0.0, fp);
            // Solid lines between driving and parking lanes.
            // (interrupted at the crossing, where the stop line takes over).
            let lane = band(a, 4.45, 4.6, fp) * (1.0 - band(dist, 0.0, rh + 4.6, fp));
            // Crosswalk stripes and stop lines near intersections.
            let cross = band(dist, rh + 0.6, rh + 3.6, fp)
                * pulse(across, 1.0, 0.5, 0.25, fp)
                * band(a, 0.0, rh - 0.3, fp);
            let stop = band(dist, rh + 4.2, rh + 4.6, fp) * band(a, 0.3, 4.4, fp);
            // Manhole covers in the driving lanes every 24 m.
            let (mu, mv) = (
                a - 2.0,
                (along + 5.0) - 24.0 * ffloor((along + 5.0) / 24.0) - 12.0,
            );
            let r = (mu * mu + mv * mv).sqrt();
            let manhole = band(r, 0.0, 0.36, fp);
            let rim = band(r, 0.3, 0.36, fp);
            // Worn paint.
            let wear = 0.7 + 0.3 * fbm(x, z, 71, 1.7, 2, fp);
            let marks = (centre + cross + stop + lane * (1.0 - cross)).min(1.0) * wear;
            c = mix3(c, [0.035, 0.035, 0.035], manhole);
            c = mix3(c, [0.14, 0.13, 0.12], rim);
            if winter {
                // Slush with dark tyre tracks; snow towards the kerb.
                let track = band((a - 2.0).abs(), 0.55, 0.95, fp);
                let drift =
                    smoothstep(rh - 2.8, rh - 0.3, a) * (0.6 + 0.4 * fbm(x, z, 77, 0.4, 3, fp));
                let slush = 0.45 + 0.55 * fbm(x, z, 79, 0.65, 4, fp);
                c = mix3(
                    c,
                    scale3([0.3, 0.3, 0.32], 0.7 + 0.6 * slush),
                    0.6 * slush * (1.0 - track),
                );
                c = mix3(c, [0.75, 0.76, 0.8], drift);
                c = mix3(c, white, 0.4 * marks * (1.0 - drift));
            } else {
                let paint = if centre > 0.0 { [0.6, 0.5, 0.1] } else { white };
                c = mix3(c, paint, marks);
            }
        }
        return Surface::diffuse(c);
    }
    let m = adx.min(adz);
    if m < rh + sw {
        // Kerb, then sidewalk tiles (1.2 m) with per-tile tone.
        let kerb = band(m, rh, rh + 0.3, fp);
        let tile = 1.2;
        let grout = pulse(x, tile, 0.03, 0.0, fp).max(pulse(z, tile, 0.03, 0.0, fp));
        let tv = unit(hash2(ffloor(x / tile) as i32, ffloor(z / tile) as i32, 13));
        let tw = band_weight(1.0 / tile, fp);
        let n = fbm(x, z, 31, 0.8, 3, fp);
        let base = 0.28 * (1.0 + 0.22 * tw * (tv - 0.5)) * (0.85 + 0.3 * n);
        let mut c = [base, base * 0.98, base * 0.94];
        c = mix3(c, scale3(c, 0.55), grout);
        c = mix3(c, [0.4, 0.4, 0.38], kerb);
        if winter {
            let snow = 0.75 + 0.15 * fbm(x, z, 91, 1.5, 3, fp);
            let trodden = smoothstep(0.45, 0.6, value_noise(x * 0.7, z * 0.7, 19));
            c = mix3([snow, snow, snow * 1.04], c, 0.5 * trodden);
        }
        return Surface::diffuse(c);
    }
    let kind = layout.block_kind(ffloor(x / p) as i32, ffloor(z / p) as i32);
    let c = if winter {
        let v = 0.78 + 0.12 * fbm(x, z, 92, 0.6, 4, fp);
        [v, v, v * 1.05]
    } else {
        match kind {
            BlockKind::Park | BlockKind::Field => {
                let n = fbm(x, z, 41, 0.3, 5, fp);
                let blade =
                    0.5 + band_weight(12.0, fp) * (value_noise(x * 12.0, z * 12.0, 3) - 0.5);
                let dirt = smoothstep(0.6, 0.7, value_noise(x * 0.08, z * 0.08, 8));
                let g = mix3([0.05, 0.11, 0.03], [0.11, 0.16, 0.05], n);
                mix3(scale3(g, 0.8 + 0.4 * blade), [0.16, 0.12, 0.08], 0.7 * dirt)
            }
            BlockKind::Plaza => {
                // Large stone slabs in a stretcher bond.
                let row = ffloor(z / 2.0);
                let off = if (row as i32) & 1 == 0 { 0.0 } else { 1.5 };
                let joint = pulse(z, 2.0, 0.025, 0.0, fp).max(pulse(x + off, 3.0, 0.02, 0.0, fp));
                let tv = unit(hash2(ffloor((x + off) / 3.0) as i32, row as i32, 23));
                let tw = band_weight(1.0 / 3.0, fp);
                let n = fbm(x, z, 47, 0.5, 3, fp);
                let v = 0.3 * (1.0 + 0.25 * tw * (tv - 0.5)) * (0.85 + 0.3 * n);
                mix3([v * 1.05, v, v * 0.9], [0.1, 0.1, 0.1], joint)
            }
            BlockKind::Buildings => {
                let n = fbm(x, z, 53, 0.5, 4, fp);
                let v = 0.18 * (0.75 + 0.5 * n);
                [v, v * 0.97, v * 0.92]
            }
        }
    };
    Surface::diffuse(c)
}

// ---------------------------------------------------------------------------------------------
// Objects
// ---------------------------------------------------------------------------------------------

fn object_surface(world: &World, hit: &Hit, fp: f32, light: &Lighting) -> Surface {
    let obj = &world.objects()[hit.object as usize];
    let l = hit.local;
    let h = -hit.point.y;
    let half = match obj.shape {
        Shape::Box { half_extents } => GVec::new(
            half_extents.x as f32,
            half_extents.y as f32,
            half_extents.z as f32,
        ),
        Shape::Cylinder {
            radius,
            half_height,
        } => GVec::new(radius as f32, half_height as f32, radius as f32),
        Shape::Sphere { radius } => GVec::splat(radius as f32),
    };
    let winter = light.winter;
    let top = hit.face == -2 || (hit.face == 0 && hit.normal.y < -0.6);
    // Coordinate along a box side face, from its left edge, and the face length.
    let (s, len) = match hit.face.abs() {
        1 => (l.z + half.z, 2.0 * half.z),
        3 => (l.x + half.x, 2.0 * half.x),
        _ => (0.7 * l.x + 0.7 * l.z, 1.0),
    };
    let salt = hit.object.wrapping_mul(0x9e37_79b9);
    match obj.material {
        Material::Building(f) => {
            if top {
                if winter {
                    let v = 0.8 + 0.1 * fbm(l.x, l.z, salt, 0.7, 3, fp);
                    return Surface::diffuse([v, v, v * 1.04]);
                }
                let n = fbm(hit.point.x, hit.point.z, 61, 0.6, 4, fp);
                let v = 0.16 * (0.75 + 0.5 * n);
                return Surface::diffuse([v, v, v * 0.95]);
            }
            facade(&f, s, len, h, obj_top(obj), fp, light)
        }
        Material::Metal(c) => {
            let n = fbm(
                7.0 * (l.x * 0.8 + l.z * 0.6),
                0.4 * h,
                salt,
                1.0,
                2,
                7.0 * fp,
            );
            let sleeve = band(h, 0.0, 0.9, fp);
            let ring = pulse(h, 1.7, 0.05, 0.3, fp);
            let mut c = scale3(c, 0.8 + 0.4 * n);
            c = mix3(c, scale3(c, 0.45), sleeve);
            c = mix3(c, [0.5, 0.45, 0.1], ring * (1.0 - sleeve));
            if winter && top {
                c = [0.8, 0.8, 0.82];
            }
            Surface::diffuse(c)
        }
        Material::Lamp => {
            let bottom = hit.face == 2;
            let mut s = Surface::diffuse([0.05, 0.05, 0.055]);
            if bottom && light.lamps > 0.0 {
                s.emission = scale3([1.0, 0.85, 0.6], 0.8 + 0.1 * light.lamps);
            } else if bottom {
                s.albedo = [0.5, 0.5, 0.45];
            }
            s
        }
        Material::Sign { color, pattern } => {
            if hit.face.abs() != 3 {
                return Surface::diffuse([0.2, 0.2, 0.21]);
            }
            if hit.face < 0 {
                // Back of the plate: bare metal with a bracket stripe.
                let st = band(l.y, -0.05, 0.05, fp);
                return Surface::diffuse(mix3([0.3, 0.3, 0.31], [0.1, 0.1, 0.1], st));
            }
            Surface::diffuse(sign(color, pattern, l.x, l.y, fp))
        }
        Material::Car { color, cabin } => car(color, cabin, hit.face, l, half, fp, winter),
        Material::Painted(c) => {
            let planks = pulse(h, 0.16, 0.12, 0.0, fp);
            let n = fbm(s * 2.0 + l.y, h * 4.0, salt, 1.0, 3, 4.0 * fp);
            let edge = 1.0 - band(s, 0.08, len - 0.08, fp);
            let mut c = scale3(c, 0.75 + 0.5 * n);
            c = mix3(c, scale3(c, 0.5), planks.max(edge * 0.8));
            if winter && top {
                c = [0.82, 0.82, 0.85];
            }
            Surface::diffuse(c)
        }
        Material::Bark => {
            let n = fbm(
                9.0 * (l.x * 0.8 + l.z * 0.6),
                1.2 * h,
                salt,
                1.0,
                3,
                9.0 * fp,
            );
            let v = 0.06 + 0.07 * n;
            Surface::diffuse([v * 1.2, v, v * 0.75])
        }
        Material::Foliage(g) => {
            let (a, b) = (l.x + 0.45 * l.y, l.z - 0.35 * l.y);
            let n = fbm(a, b, salt, 1.2, 4, fp);
            let clumps = smoothstep(0.35, 0.65, fbm(b + 7.0, a - 3.0, salt ^ 5, 2.2, 2, fp));
            if winter {
                // Bare crown: a tangle of dark twigs with snow lodged on top.
                let twig = fbm(a, b, salt ^ 11, 3.9, 4, fp);
                let v = 0.03 + 0.12 * twig * twig;
                let snow = smoothstep(0.3, 0.9, -hit.normal.y) * smoothstep(0.45, 0.6, clumps);
                let bare = [v * 1.1, v, v * 0.9];
                return Surface::diffuse(mix3(bare, [0.78, 0.78, 0.82], snow));
            }
            Surface::diffuse(scale3(g, 0.45 + 0.9 * n * (0.6 + 0.4 * clumps)))
        }
        Material::Stone(c) => {
            let course = pulse(h, 0.6, 0.04, 0.0, fp);
            let n = fbm(s + 0.3 * l.y, h, salt, 0.8, 4, fp);
            let mut c = scale3(c, 0.7 + 0.5 * n);
            c = mix3(c, scale3(c, 0.6), course);
            if winter && top {
                c = [0.85, 0.85, 0.88];
            }
            Surface::diffuse(c)
        }
    }
}

/// Height of the top of an object above the ground, metres.
fn obj_top(obj: &super::world::Object) -> f32 {
    let hy = match obj.shape {
        Shape::Box { half_extents } => half_extents.y,
        Shape::Cylinder { half_height, .. } => half_height,
        Shape::Sphere { radius } => radius,
    };
    (-(obj.center.y) + hy) as f32
}

fn facade(
    f: &super::world::Facade,
    s: f32,
    len: f32,
    h: f32,
    top: f32,
    fp: f32,
    light: &Lighting,
) -> Surface {
    let base = if light.winter {
        f.winter_color
    } else {
        f.color
    };
    let salt = f.salt;
    // Large-scale weathering keeps distant facades textured.
    let grime = 0.8 + 0.4 * fbm(s * 0.7, h * 0.25, salt, 0.15, 3, 0.7 * fp);
    let mut wall = scale3(base, grime);
    match f.style {
        FacadeStyle::Brick => {
            let course = 0.3;
            let row = ffloor(h / course);
            let off = if (row as i32) & 1 == 0 { 0.0 } else { 0.3 };
            let mortar = pulse(h, course, 0.12, 0.0, fp).max(pulse(s + off, 0.6, 0.07, 0.0, fp));
            let bv = unit(hash2(ffloor((s + off) / 0.6) as i32, row as i32, salt));
            let bw = band_weight(1.0 / 0.6, fp);
            wall = scale3(wall, 1.0 + 0.3 * bw * (bv - 0.5));
            wall = mix3(wall, [0.32, 0.3, 0.27], 0.85 * mortar);
        }
        FacadeStyle::Panels => {
            let seam = pulse(s, 1.5, 0.025, 0.0, fp).max(pulse(h, f.floor_height, 0.02, 0.0, fp));
            let streak = fbm(s * 4.0, h * 0.12, salt ^ 9, 1.0, 3, 4.0 * fp);
            wall = scale3(wall, 0.85 + 0.3 * streak);
            wall = mix3(wall, scale3(wall, 0.4), seam);
        }
        FacadeStyle::Plaster => {
            let stain = smoothstep(0.55, 0.75, fbm(s, h, salt ^ 3, 0.25, 3, fp));
            let fine = fbm(s, h, salt ^ 4, 6.0, 2, fp);
            wall = scale3(wall, (0.9 + 0.2 * fine) * (1.0 - 0.3 * stain));
        }
        FacadeStyle::Glass => {
            wall = mix3(wall, [0.06, 0.08, 0.1], 0.5);
        }
    }
    // Contact darkening near the ground.
    wall = scale3(wall, 0.55 + 0.45 * smoothstep(0.0, 1.2, h));

    let ground_floor = 4.0;
    let fh = f.floor_height;
    let bays = fround(len / f.window_pitch).max(1.0);
    let bay = len / bays;
    let (wfrac, vfrac) = match f.style {
        FacadeStyle::Glass => (0.9, 0.78),
        _ => (f.window_fraction, 0.5),
    };
    let bay_i = ffloor(s / bay) as i32;
    let resolve = band_weight(1.0 / bay, fp);
    let mut emission = [0.0; 3];
    let mut c = wall;
    if h > ground_floor {
        let hf = h - ground_floor;
        let floor_i = ffloor(hf / fh) as i32;
        let below_top = band(h, ground_floor, top - 1.0, fp);
        let wx = pulse(s, bay, wfrac, 0.5 * bay * (1.0 - wfrac), fp);
        let wy = pulse(hf, fh, vfrac, 0.3 * fh, fp);
        let win = wx * wy * below_top;
        let fx = pulse(s, bay, wfrac + 0.08, 0.5 * bay * (1.0 - wfrac - 0.08), fp);
        let fy = pulse(hf, fh, vfrac + 0.1, 0.3 * fh - 0.05 * fh, fp);
        let frame = (fx * fy * below_top - win).max(0.0);
        let hv = hash2(bay_i, floor_i, salt);
        // Glass: dark, sky-tinted, with blinds drawn to a per-window height.
        let tint = 0.6 + 0.8 * unit(hv);
        let mut glass = scale3(add3([0.03, 0.035, 0.045], scale3(light.sky, 0.06)), tint);
        let blind = unit(hv.rotate_left(5));
        let wy_local = (hf / fh - ffloor(hf / fh) - 0.3) / vfrac; // 0 at sill .. 1 at lintel
        let blind_k = band(1.0 - wy_local, 0.0, blind * 0.8, fp / (fh * vfrac)) * resolve;
        glass = mix3(glass, [0.25, 0.22, 0.18], 0.7 * blind_k);
        if light.lit_windows > 0.0 && unit(hv.rotate_left(11)) < light.lit_windows {
            emission = scale3(
                light.window_glow,
                win * (0.6 + 0.8 * unit(hv.rotate_left(3))),
            );
        }
        let frame_col = match f.style {
            FacadeStyle::Glass => [0.15, 0.16, 0.17],
            _ => [0.55, 0.54, 0.5],
        };
        c = mix3(c, frame_col, frame);
        c = mix3(c, glass, win);
        // Storey band.
        let sill = pulse(hf, fh, 0.05, 0.22 * fh, fp) * (1.0 - win);
        c = mix3(c, scale3(c, 0.7), sill);
    } else {
        // Ground floor: shop windows and doors, under a fascia band.
        let shop = pulse(s, bay, 0.8, 0.1 * bay, fp) * band(h, 0.5, 3.0, fp);
        let door_bay = unit(hash2(bay_i, -7, salt)) < 0.25;
        let door = if door_bay {
            pulse(s, bay, 0.35, 0.325 * bay, fp) * band(h, 0.0, 2.3, fp)
        } else {
            0.0
        };
        let fascia = band(h, 3.2, 3.8, fp);
        let hv = hash2(bay_i, -1, salt);
        let glass = scale3([0.05, 0.06, 0.07], 0.7 + 0.7 * unit(hv));
        c = mix3(c, glass, shop.max(door));
        let sign_col = [
            0.1 + 0.6 * unit(hv.rotate_left(3)),
            0.1 + 0.5 * unit(hv.rotate_left(7)),
            0.1 + 0.5 * unit(hv.rotate_left(13)),
        ];
        c = mix3(c, sign_col, fascia);
        if light.lamps > 0.0 && unit(hv.rotate_left(17)) < 0.5 {
            emission = scale3(light.window_glow, 0.6 * shop);
        }
    }
    Surface {
        albedo: c,
        emission,
    }
}

fn sign(color: Rgb, pattern: u8, x: f32, y: f32, fp: f32) -> Rgb {
    let white = [0.75, 0.75, 0.75];
    let r = (x * x + y * y).sqrt();
    match pattern {
        0 => {
            // Red disc with a white bar.
            let disc = band(r, 0.0, 0.33, fp);
            let bar = band(y, -0.06, 0.06, fp) * band(x.abs(), 0.0, 0.22, fp);
            mix3(mix3(white, color, disc), white, bar * disc)
        }
        1 => {
            // Disc with a white border and a white arrow shaft.
            let border = band(r, 0.27, 0.33, fp);
            let disc = band(r, 0.0, 0.33, fp);
            let shaft = band(x, -0.05, 0.05, fp) * band(y, -0.2, 0.2, fp);
            let mut c = mix3([0.3, 0.3, 0.3], color, disc);
            c = mix3(c, white, border.max(shaft * disc));
            c
        }
        2 => {
            // Diamond with a black border.
            let d = x.abs() + y.abs();
            let inner = band(d, 0.0, 0.28, fp);
            let edge = band(d, 0.28, 0.34, fp);
            mix3(
                mix3([0.3, 0.3, 0.3], color, inner),
                [0.02, 0.02, 0.02],
                edge,
            )
        }
        _ => {
            // Rectangular panel with text-like white stripes.
            let stripes = pulse(y, 0.12, 0.4, 0.0, fp)
                * band(x.abs(), 0.0, 0.25, fp)
                * pulse(x, 0.09, 0.7, 0.0, fp)
                * band(y.abs(), 0.0, 0.25, fp);
            mix3(color, white, stripes)
        }
    }
}

fn car(color: Rgb, cabin: bool, face: i8, l: GVec, half: GVec, fp: f32, winter: bool) -> Surface {
    let glass = [0.02, 0.025, 0.03];
    if face == -2 {
        // Roof / bonnet.
        if winter {
            return Surface::diffuse([0.82, 0.82, 0.85]);
        }
        let n = value_noise(l.x * 2.0, l.z * 2.0, 5);
        return Surface::diffuse(scale3(color, 0.9 + 0.2 * n));
    }
    let rel_y = (l.y + half.y) / (2.0 * half.y); // 0 at the top, 1 at the bottom
    if cabin {
        // Windows all round, with pillars.
        let win = band(rel_y, 0.12, 0.95, fp / (2.0 * half.y));
        let (u, ul) = if face.abs() == 1 {
            (l.z + half.z, 2.0 * half.z)
        } else {
            (l.x + half.x, 2.0 * half.x)
        };
        let pillar = 1.0 - band(u, 0.12, ul - 0.12, fp);
        let mid_pillar = if face.abs() == 1 {
            band(u, 0.5 * ul - 0.06, 0.5 * ul + 0.06, fp)
        } else {
            0.0
        };
        let w = win * (1.0 - pillar.max(mid_pillar));
        return Surface::diffuse(mix3(color, glass, w));
    }
    let mut c = color;
    // Dark bumper / sill band at the bottom.
    c = mix3(
        c,
        [0.03, 0.03, 0.03],
        band(rel_y, 0.72, 1.0, fp / (2.0 * half.y)),
    );
    if face.abs() == 1 {
        // Side: two wheels and a door seam.
        let (u, ul) = (l.z, half.z);
        let wy = l.y - half.y + 0.02; // wheel centre near the bottom edge
        let mut wheel = 0.0f32;
        for cz in [-0.68 * ul, 0.68 * ul] {
            let d = ((u - cz).powi(2) + wy.powi(2)).sqrt();
            wheel = wheel.max(band(d, 0.0, 0.34, fp));
        }
        let seam = band(u, -0.02, 0.02, fp) * (1.0 - band(rel_y, 0.72, 1.0, fp));
        c = mix3(c, [0.015, 0.015, 0.015], wheel.max(seam * 0.8));
        let hub = {
            let mut k = 0.0f32;
            for cz in [-0.68 * ul, 0.68 * ul] {
                let d = ((u - cz).powi(2) + wy.powi(2)).sqrt();
                k = k.max(band(d, 0.0, 0.15, fp));
            }
            k
        };
        c = mix3(c, [0.4, 0.4, 0.42], hub);
    } else if face.abs() == 3 {
        // Front / back: lamps and a plate.
        let ax = l.x.abs();
        let lamp = band(ax, half.x - 0.35, half.x - 0.08, fp) * band(rel_y, 0.2, 0.45, fp);
        let lamp_col = if face > 0 {
            [0.8, 0.8, 0.75]
        } else {
            [0.5, 0.02, 0.02]
        };
        let plate = band(ax, 0.0, 0.26, fp) * band(rel_y, 0.5, 0.7, fp);
        c = mix3(c, lamp_col, lamp);
        c = mix3(c, [0.7, 0.7, 0.65], plate);
    }
    Surface::diffuse(c)
}

// ---------------------------------------------------------------------------------------------
// Sky
// ---------------------------------------------------------------------------------------------

/// Sky radiance in the unit direction `d` (a function of direction only, so sky pixels move
/// exactly with the camera rotation). `pixel_angle` is the angular size of a pixel, radians.
pub(crate) fn sky(d: GVec, pixel_angle: f32, light: &Lighting) -> Rgb {
    let e = (-d.y).max(0.0); // sine of the elevation
    let (horizon, zenith, cloud_col, cover): (Rgb, Rgb, Rgb, f32) = match light.condition {
        Condition::Day => (
            [0.62, 0.72, 0.86],
            [0.12, 0.27, 0.62],
            [0.95, 0.95, 0.97],
            0.5,
        ),
        Condition::Dusk => ([1.0, 0.48, 0.22], [0.1, 0.1, 0.28], [0.6, 0.32, 0.3], 0.45),
        Condition::Night => (
            [0.02, 0.025, 0.045],
            [0.003, 0.004, 0.012],
            [0.03, 0.03, 0.04],
            0.3,
        ),
        Condition::Winter => ([0.8, 0.82, 0.85], [0.55, 0.58, 0.64], [0.9, 0.9, 0.92], 0.8),
    };
    let mut c = mix3(horizon, zenith, e.sqrt());
    // Clouds on a plane 1 km up.
    if e > 0.015 {
        let k = 1000.0 / e;
        let (u, v) = (d.x * k, d.z * k);
        let fp = pixel_angle * k / e;
        let n = fbm(u, v, 321, 1.0 / 900.0, 5, fp);
        let density = smoothstep(1.0 - cover, 1.05 - 0.5 * cover, n) * smoothstep(0.015, 0.12, e);
        let shade = 0.75 + 0.25 * fbm(u + 500.0, v, 322, 1.0 / 300.0, 2, fp);
        c = mix3(c, scale3(cloud_col, shade), density);
    }
    match light.condition {
        Condition::Day | Condition::Dusk => {
            let sd = d.dot(light.sun_dir).max(0.0);
            let glow = sd.powi(64) * 0.6 + sd.powi(1024) * 4.0;
            let sc = if light.condition == Condition::Day {
                [1.0, 0.95, 0.85]
            } else {
                [1.0, 0.6, 0.3]
            };
            c = add3(c, scale3(sc, glow));
        }
        Condition::Night if e > 0.05 => {
            // Stars: one candidate per cell of about 0.8 degrees.
            let az = d.x.atan2(d.z);
            let el = e.asin();
            let cell = 0.014f32;
            let (ca, ce) = (ffloor(az / cell), ffloor(el / cell));
            let hv = hash2(ca as i32, ce as i32, 777);
            if unit(hv) < 0.05 {
                let sa = (ca + 0.2 + 0.6 * unit(hv.rotate_left(4))) * cell;
                let se = (ce + 0.2 + 0.6 * unit(hv.rotate_left(12))) * cell;
                let da = (az - sa) * el.cos();
                let r2 = (da * da + (el - se).powi(2)) / (pixel_angle * pixel_angle).max(1e-12);
                let b = 0.08 + 0.5 * unit(hv.rotate_left(20));
                c = add3(c, scale3([0.9, 0.9, 1.0], b * (-r2 / 0.8).exp()));
            }
        }
        _ => {}
    }
    c
}

/// Deterministic per-pixel sensor noise in DN: zero-mean, approximately Gaussian (sum of four
/// uniforms), standard deviation `sqrt(read² + gain · signal)`.
#[inline]
pub(crate) fn sensor_noise(signal_dn: f32, light: &Lighting, x: i32, y: i32, salt: u32) -> f32 {
    let sigma = (light.read_noise * light.read_noise + light.shot_gain * signal_dn.max(0.0)).sqrt();
    let h = hash2(x, y, salt);
    let h2 = hash2(y, x, salt ^ 0x68e3_1da4);
    let u = unit(h) + unit(h.rotate_left(4) ^ h2) + unit(h2) + unit(h2.rotate_left(6) ^ h);
    // Sum of 4 U(0,1): mean 2, variance 1/3.
    sigma * (u - 2.0) * 3.0f32.sqrt()
}
