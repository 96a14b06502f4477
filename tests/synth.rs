//! The synthetic world: disk round trip through the TartanAir reader, ground-truth flow against an
//! independent reprojection, occlusion masks, determinism, trajectory properties, and corner
//! tracking with kornia's FAST + pyramidal LK.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use approx::assert_relative_eq;
use flowloop::formats::{read_flo, read_npy_f32};
use flowloop::geometry::{PinholeIntrinsics, Se3, Vec3};
use flowloop::input::{FrameImage, FrameSource, TartanAirSequence};
use flowloop_synth::{
    CityLayout, Condition, LOOP_CLOSURE_GAP, MASK_OCCLUDED, MASK_OUT_OF_VIEW, MASK_VALID, Material,
    Object, Shape, SynthConfig, SynthSequence, TrajectoryKind, World, flow_between, render,
    render_depth, trajectory_poses, write_tartanair,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn small(trajectory: TrajectoryKind, frames: usize, w: u32, h: u32) -> SynthConfig {
    SynthConfig {
        trajectory,
        frames,
        width: w,
        height: h,
        seed: 5,
        ..SynthConfig::default()
    }
}

/// Projects camera-frame `p` with `k`, `None` behind the camera.
fn project(k: &PinholeIntrinsics, p: &Vec3) -> Option<(f64, f64)> {
    (p.z > 0.0).then(|| (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy))
}

#[test]
fn round_trip_through_tartanair_reader() {
    let dir = common::tempdir();
    let cfg = small(TrajectoryKind::Drive, 4, 160, 120);
    let summary = write_tartanair(&cfg, dir.path(), |_, _| {}).unwrap();
    assert_eq!(summary.frames, 4);

    let seq = SynthSequence::new(&cfg).unwrap();
    let mut reader = TartanAirSequence::open(dir.path()).unwrap();
    assert_eq!(reader.len(), 4);
    // Intrinsics: fx = W/2, cx = W/2, cy = H/2, read from calib.txt.
    let k = reader.intrinsics();
    assert_eq!(k, cfg.intrinsics());
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (80.0, 80.0, 80.0, 60.0));
    let gt = reader.ground_truth().unwrap().to_vec();
    for (a, b) in gt.iter().zip(seq.poses()) {
        let (ma, mb) = (a.to_homogeneous(), b.to_homogeneous());
        assert!((ma - mb).abs().max() < 1e-9, "{ma} vs {mb}");
    }
    for i in 0..4 {
        let frame = reader.next().unwrap().unwrap();
        let FrameImage::Rgb(img) = &frame.image else {
            panic!("expected an RGB image")
        };
        let mem = seq.frame(i).unwrap();
        assert_eq!(img.as_raw(), mem.image.as_raw(), "image {i} differs");
        assert!(frame.world_from_cam.is_some());
    }
    assert!(reader.next().is_none());
    // The rest of the layout.
    let p = dir.path();
    assert!(p.join("depth_left/000003_left_depth.npy").is_file());
    assert!(p.join("flow/000002_000003_flow.flo").is_file());
    assert!(p.join("flow/000002_000003_mask.png").is_file());
    assert!(!p.join("flow/000003_000004_flow.flo").exists());
    let json: SynthConfig =
        serde_json::from_str(&std::fs::read_to_string(p.join("synth.json")).unwrap()).unwrap();
    assert_eq!(json, cfg);
}

/// Checks the written flow against reprojection of the written depth through the poses read back,
/// for random pixels, and the mask against projection bounds. Returns the largest error (px).
fn check_flow_files(dir: &std::path::Path, pairs: usize, samples: usize) -> (f64, usize) {
    let reader = TartanAirSequence::open(dir).unwrap();
    let k = reader.intrinsics();
    let poses = reader.ground_truth().unwrap().to_vec();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut max_err = 0.0f64;
    let mut checked = 0usize;
    for i in 0..pairs {
        let (shape, depth) =
            read_npy_f32(&dir.join(format!("depth_left/{i:06}_left_depth.npy"))).unwrap();
        assert_eq!(shape, vec![h, w]);
        let flow = read_flo(&dir.join(format!("flow/{i:06}_{:06}_flow.flo", i + 1))).unwrap();
        let mask = image::open(dir.join(format!("flow/{i:06}_{:06}_mask.png", i + 1)))
            .unwrap()
            .to_luma8();
        let b_from_a = poses[i + 1].inverse() * poses[i];
        for _ in 0..samples {
            let (u, v) = (rng.random_range(0..w), rng.random_range(0..h));
            let z = f64::from(depth[v * w + u]);
            let ray = Vec3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
            let p_b = if z.is_finite() {
                b_from_a.transform_point(&(ray * z))
            } else {
                b_from_a.rotation * ray
            };
            let m = mask.get_pixel(u as u32, v as u32)[0];
            let (fu, fv) = flow.get(u, v);
            match project(&k, &p_b).filter(|_| p_b.z > 1e-9) {
                Some((u2, v2)) => {
                    let err =
                        (f64::from(fu) - (u2 - u as f64)).hypot(f64::from(fv) - (v2 - v as f64));
                    max_err = max_err.max(err);
                    checked += 1;
                    let inside = (-0.5..w as f64 - 0.5).contains(&u2)
                        && (-0.5..h as f64 - 0.5).contains(&v2);
                    if !inside {
                        assert_eq!(m, MASK_OUT_OF_VIEW, "pixel ({u},{v}) leaves the image");
                    } else {
                        assert!(
                            m == MASK_VALID || m == MASK_OCCLUDED,
                            "mask {m} at ({u},{v})"
                        );
                    }
                }
                None => {
                    assert_eq!(m, MASK_OUT_OF_VIEW);
                    assert!(fu > 1e9 && fv > 1e9, "behind-camera flow must be unknown");
                }
            }
        }
    }
    (max_err, checked)
}

#[test]
fn flow_matches_independent_reprojection() {
    for kind in [TrajectoryKind::Drive, TrajectoryKind::Fast] {
        let dir = common::tempdir();
        let cfg = small(kind, 3, 160, 120);
        write_tartanair(&cfg, dir.path(), |_, _| {}).unwrap();
        let (max_err, checked) = check_flow_files(dir.path(), 2, 1500);
        println!("{kind}: max |flow - reprojection| = {max_err:.2e} px over {checked} pixels");
        assert!(checked > 2000);
        assert!(max_err < 0.01, "{kind}: max error {max_err} px");
    }
}

/// A wall 12 m ahead and a pole 5 m ahead; the camera moves 1.5 m to the right, so wall points
/// just left of the pole become hidden behind it.
#[test]
fn pole_occludes_wall_and_mask_says_so() {
    let stone = Material::Stone([0.5, 0.5, 0.5]);
    let objects = vec![
        Object {
            shape: Shape::Box {
                half_extents: Vec3::new(20.0, 6.0, 0.5),
            },
            center: Vec3::new(0.0, -6.0, 12.5),
            yaw: 0.0,
            material: stone,
        },
        Object {
            shape: Shape::Cylinder {
                radius: 0.3,
                half_height: 3.0,
            },
            center: Vec3::new(0.4, -3.0, 5.0),
            yaw: 0.0,
            material: Material::Metal([0.3, 0.3, 0.3]),
        },
    ];
    let world = World::from_objects(1, CityLayout::default(), objects).unwrap();
    let k = SynthConfig {
        width: 160,
        height: 120,
        ..SynthConfig::default()
    }
    .intrinsics();
    let a = Se3::from_translation(Vec3::new(0.0, -1.5, 0.0));
    let b = Se3::from_translation(Vec3::new(1.5, -1.5, 0.0));
    let view = render(&world, &a, &k, Condition::Day);
    let gt = flow_between(&world, &k, &a, &view.depth, &b);
    let depth_b = render_depth(&world, &b, &k);
    // Independent occlusion test: does the segment from B to the wall point pass through the
    // pole (a vertical cylinder: circle in x-z, heights 0..6 m)?
    let (pc, r) = (Vec3::new(0.4, 0.0, 5.0), 0.3);
    let mut agree = 0usize;
    let mut total = 0usize;
    let mut hidden = 0usize;
    for v in 0..120usize {
        for u in 0..160usize {
            let z = f64::from(view.depth.get(u, v));
            if !(11.5..=12.5).contains(&z) {
                continue; // only wall pixels
            }
            let p = a.transform_point(&k.unproject(u as f64, v as f64, z));
            let o = b.translation;
            let d = p - o;
            // Closest approach of the x-z segment to the pole axis.
            let (dx, dz) = (d.x, d.z);
            let t = (((pc.x - o.x) * dx + (pc.z - o.z) * dz) / (dx * dx + dz * dz)).clamp(0.0, 1.0);
            let (cx, cz) = (o.x + t * dx - pc.x, o.z + t * dz - pc.z);
            let dist = cx.hypot(cz);
            let height = -(o.y + t * d.y);
            let blocked = dist < r && (0.0..6.0).contains(&height);
            let margin = (dist - r).abs() > 0.01;
            let m = gt.mask.get_pixel(u as u32, v as u32)[0];
            if m == MASK_OUT_OF_VIEW || !margin {
                continue;
            }
            total += 1;
            if blocked {
                hidden += 1;
            }
            if (m == MASK_OCCLUDED) == blocked {
                agree += 1;
            }
            // Where the mask says occluded, B's depth at the target pixel is nearer (the pole).
            if m == MASK_OCCLUDED {
                let (fu, fv) = gt.flow.get(u, v);
                let (u2, v2) = (
                    (u as f64 + f64::from(fu)).round() as usize,
                    (v as f64 + f64::from(fv)).round() as usize,
                );
                let zb = b.inverse().transform_point(&p).z;
                assert!(f64::from(depth_b.get(u2.min(159), v2.min(119))) < zb - 1.0);
            }
        }
    }
    println!("occlusion: {hidden} hidden wall pixels, mask agrees on {agree}/{total}");
    assert!(hidden > 100, "the pole should hide wall pixels ({hidden})");
    assert_eq!(
        agree, total,
        "mask disagrees with the analytic occlusion test"
    );
    // The pole itself stays visible.
    let pole_px = (0..120 * 160)
        .filter(|&i| view.depth.data[i] < 6.0)
        .filter(|&i| gt.mask.as_raw()[i] == MASK_VALID)
        .count();
    assert!(pole_px > 100, "{pole_px}");
}

#[test]
fn deterministic_and_conditions_share_geometry() {
    let k = SynthConfig {
        width: 128,
        height: 96,
        ..SynthConfig::default()
    }
    .intrinsics();
    let w1 = World::new(7);
    let w2 = World::new(7);
    let pose = trajectory_poses(TrajectoryKind::Drive, w1.layout(), 10, 7).unwrap()[5];
    let a = render(&w1, &pose, &k, Condition::Night);
    let b = render(&w2, &pose, &k, Condition::Night);
    assert_eq!(a.image.as_raw(), b.image.as_raw());
    assert_eq!(a.depth, b.depth);
    let mut means = Vec::new();
    for c in Condition::ALL {
        let v = render(&w1, &pose, &k, c);
        assert_eq!(
            v.depth, a.depth,
            "{c}: geometry must not depend on the condition"
        );
        let mean: f64 = v.image.as_raw().iter().map(|&x| f64::from(x)).sum::<f64>()
            / v.image.as_raw().len() as f64;
        means.push((c, mean, v.image));
    }
    for i in 0..4 {
        for j in i + 1..4 {
            let d: f64 = means[i]
                .2
                .as_raw()
                .iter()
                .zip(means[j].2.as_raw())
                .map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs())
                .sum::<f64>()
                / means[i].2.as_raw().len() as f64;
            assert!(
                d > 10.0,
                "{} vs {}: mean abs difference {d}",
                means[i].0,
                means[j].0
            );
        }
    }
    let night = means[2].1;
    let day = means[0].1;
    println!(
        "mean intensity: {:?}",
        means.iter().map(|m| (m.0, m.1)).collect::<Vec<_>>()
    );
    assert!(
        night < 0.5 * day,
        "night {night} should be much darker than day {day}"
    );
    // Another seed is another city.
    let other = render(&World::new(8), &pose, &k, Condition::Night);
    assert_ne!(other.depth, a.depth);
}

#[test]
fn loop_returns_to_its_start_and_paths_stay_in_free_space() {
    let world = World::new(3);
    for kind in TrajectoryKind::ALL {
        let poses = trajectory_poses(kind, world.layout(), 300, 3).unwrap();
        let mut min_clear = f64::INFINITY;
        let mut max_angle = 0.0f64;
        let mut max_from_start = 0.0f64;
        for (i, p) in poses.iter().enumerate() {
            min_clear = min_clear.min(world.clearance(&p.translation, 5.0));
            max_from_start = max_from_start.max((p.translation - poses[0].translation).norm());
            if let Some(next) = poses.get(i + 1) {
                // The camera looks roughly along the motion.
                let motion = next.translation - p.translation;
                let axis = p.transform_vector(&Vec3::z());
                max_angle = max_angle.max(axis.angle(&motion).to_degrees());
            }
        }
        let gap = (poses[299].translation - poses[0].translation).norm();
        println!(
            "{kind}: clearance >= {min_clear:.2} m, view-vs-motion <= {max_angle:.1} deg, \
             start-end {gap:.3} m, farthest {max_from_start:.0} m"
        );
        assert!(
            min_clear > 1.0,
            "{kind}: camera within {min_clear} m of an object"
        );
        let limit = if kind == TrajectoryKind::Fast {
            35.0
        } else {
            15.0
        };
        assert!(
            max_angle < limit,
            "{kind}: camera looks {max_angle} deg off the motion"
        );
        assert!(max_from_start > 60.0);
        if matches!(kind, TrajectoryKind::Loop | TrajectoryKind::Figure8) {
            assert_relative_eq!(gap, LOOP_CLOSURE_GAP, epsilon = 1e-6);
            let dq = poses[0]
                .rotation
                .angle_to(&poses[299].rotation)
                .to_degrees();
            assert!(
                dq < 1e-6,
                "{kind}: heading differs by {dq} deg at the loop closure"
            );
        }
    }
}

#[test]
fn random_street_poses_are_in_free_space() {
    let world = World::new(4);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..200 {
        let p = world.sample_street_pose(&mut rng);
        assert!(world.clearance(&p.translation, 2.0) >= 1.0, "{p:?}");
        let h = -p.translation.y;
        assert!((1.2..3.0).contains(&h));
        // Looking roughly horizontally.
        let axis = p.transform_vector(&Vec3::z());
        assert!(axis.y.abs() < 0.11, "{axis}");
    }
    // Deterministic given the generator state.
    let mut r1 = ChaCha8Rng::seed_from_u64(9);
    let mut r2 = ChaCha8Rng::seed_from_u64(9);
    assert_eq!(
        world.sample_street_pose(&mut r1),
        world.sample_street_pose(&mut r2)
    );
}

#[test]
fn fast_has_tens_of_pixels_of_flow_at_320x240() {
    // Median over frame pairs of the median valid flow magnitude.
    let mut stats = Vec::new();
    for kind in [TrajectoryKind::Fast, TrajectoryKind::Drive] {
        let seq = SynthSequence::new(&small(kind, 17, 320, 240)).unwrap();
        let mut m = Vec::new();
        let mut valid = 0.0;
        for i in (0..16).step_by(2) {
            let gt = seq.frame(i).unwrap().flow.unwrap();
            m.push(gt.median_magnitude().unwrap());
            valid += gt.valid_fraction() / 8.0;
        }
        m.sort_by(f64::total_cmp);
        let median = 0.5 * (m[3] + m[4]);
        println!(
            "{kind}: median flow at 320x240 {median:.1} px (pairs {:.1}..{:.1}), {:.0} % valid",
            m[0],
            m[7],
            100.0 * valid
        );
        stats.push((median, valid));
    }
    let (fast, fast_valid) = stats[0];
    let (drive, drive_valid) = stats[1];
    assert!((15.0..60.0).contains(&fast), "fast: median flow {fast} px");
    assert!(
        fast > 3.0 * drive,
        "fast ({fast}) should move much more than drive ({drive})"
    );
    assert!(
        fast_valid > 0.35 && drive_valid > 0.7,
        "{fast_valid} {drive_valid}"
    );
}

#[test]
fn fast_corners_track_with_lk_to_ground_truth() {
    use kornia_image::{Image, ImageSize};
    use kornia_imgproc::features::fast_detect_rows_u8_serial;
    use kornia_imgproc::optical_flow_pyr_lk::{PyrLKParams, calc_optical_flow_pyr_lk};

    let seq = SynthSequence::new(&small(TrajectoryKind::Drive, 12, 320, 240)).unwrap();
    let a = seq.frame(6).unwrap();
    let b = seq.frame(7).unwrap();
    let gt = a.flow.as_ref().unwrap();
    let gray = |img: &image::RgbImage| FrameImage::Rgb(img.clone()).to_gray();
    let (ga, gb) = (gray(&a.image), gray(&b.image));
    let size = ImageSize {
        width: 320,
        height: 240,
    };
    let ka = Image::<u8, 1>::new(size, ga.as_raw().clone()).unwrap();
    let corners = fast_detect_rows_u8_serial(&ka, 20.0 / 255.0, 9, 12, 12..228);
    // One strongest corner per 10x10 cell.
    let mut best = std::collections::HashMap::new();
    for ([y, x], r) in corners {
        let e = best.entry((x / 10, y / 10)).or_insert(([x, y], r));
        if r > e.1 {
            *e = ([x, y], r);
        }
    }
    let pts: Vec<[f32; 2]> = best
        .values()
        .filter(|(p, _)| gt.mask.get_pixel(p[0] as u32, p[1] as u32)[0] == MASK_VALID)
        .map(|(p, _)| [p[0] as f32, p[1] as f32])
        .collect();
    let to_f = |g: &image::GrayImage| {
        Image::<f32, 1>::new(
            size,
            g.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
        )
        .unwrap()
    };
    let res = calc_optical_flow_pyr_lk(&to_f(&ga), &to_f(&gb), &pts, None, &PyrLKParams::default())
        .unwrap();
    let mut errs: Vec<f64> = pts
        .iter()
        .zip(&res.next_pts)
        .zip(&res.status)
        .filter(|(_, s)| **s == 1)
        .map(|((p, q), _)| {
            let (fu, fv) = gt.flow.get(p[0] as usize, p[1] as usize);
            f64::from(q[0] - p[0] - fu).hypot(f64::from(q[1] - p[1] - fv))
        })
        .collect();
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    let within_1px = errs.iter().filter(|&&e| e < 1.0).count() as f64 / errs.len() as f64;
    println!(
        "FAST: {} corners, LK tracked {}, median error {median:.3} px, {:.0} % within 1 px",
        pts.len(),
        errs.len(),
        100.0 * within_1px
    );
    assert!(pts.len() > 150, "too few corners: {}", pts.len());
    assert!(median < 0.5, "median LK error {median} px");
    assert!(within_1px > 0.7, "{within_1px}");
}

#[test]
fn synth_sequence_streams_frames() {
    let cfg = small(TrajectoryKind::Figure8, 3, 64, 48);
    let seq = SynthSequence::new(&cfg).unwrap();
    assert_eq!(seq.len_hint(), Some(3));
    assert_eq!(seq.intrinsics(), cfg.intrinsics());
    let poses = seq.poses().to_vec();
    let frames: Vec<_> = seq.map(|f| f.unwrap()).collect();
    assert_eq!(frames.len(), 3);
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.index.get(), i);
        assert_relative_eq!(f.timestamp, i as f64 / 10.0);
        assert_eq!(f.world_from_cam, Some(poses[i]));
        assert!(f.image.is_rgb());
        assert_eq!((f.image.width(), f.image.height()), (64, 48));
    }
}

#[test]
fn bad_configuration_is_rejected() {
    let bad = [
        SynthConfig {
            frames: 1,
            ..SynthConfig::default()
        },
        SynthConfig {
            width: 0,
            ..SynthConfig::default()
        },
        SynthConfig {
            hfov_deg: 180.0,
            ..SynthConfig::default()
        },
    ];
    for c in bad {
        let e = SynthSequence::new(&c).unwrap_err();
        assert!(e.to_string().contains("invalid synth configuration"), "{e}");
    }
    assert!("sunset".parse::<Condition>().is_err());
    assert!("spiral".parse::<TrajectoryKind>().is_err());
    let nan = Object {
        shape: Shape::Sphere { radius: f64::NAN },
        center: Vec3::zeros(),
        yaw: 0.0,
        material: Material::Bark,
    };
    assert!(World::from_objects(0, CityLayout::default(), vec![nan]).is_err());
    // A directory that cannot be created.
    let file = common::tempdir();
    let blocker = file.path().join("f");
    std::fs::write(&blocker, b"x").unwrap();
    let e = write_tartanair(
        &small(TrajectoryKind::Drive, 2, 16, 16),
        &blocker,
        |_, _| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("image_left"), "{e}");
}

#[test]
fn cli_writes_a_sequence() {
    let dir = common::tempdir();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["synth", "--out"])
        .arg(dir.path())
        .args([
            "--frames",
            "2",
            "--width",
            "48",
            "--height",
            "32",
            "--trajectory",
            "drive",
        ])
        .args(["--condition", "winter", "--seed", "4"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("wrote 2 frames"), "{stdout}");
    let reader = TartanAirSequence::open(dir.path()).unwrap();
    assert_eq!(reader.len(), 2);
    assert_eq!(reader.intrinsics().fx, 24.0);
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["synth", "--out"])
        .arg(dir.path())
        .args(["--condition", "sunset"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
}

#[test]
fn laps_revisit_the_first_lap_on_another_weave() {
    let config = SynthConfig {
        trajectory: TrajectoryKind::Loop,
        frames: 100,
        width: 64,
        height: 48,
        ..SynthConfig::default()
    };
    assert!(SynthSequence::laps(&config, 0).is_err());
    let one = SynthSequence::new(&config).unwrap();
    let two = SynthSequence::laps(&config, 2).unwrap();
    assert_eq!(two.len(), 200);
    assert_eq!(two.len_hint(), Some(200));
    // The first lap is the one-lap sequence exactly.
    assert_eq!(&two.poses()[..100], one.poses());
    // The second lap starts where the first did (lane and weave within a metre) but is not a
    // copy of it: another seed draws another weave.
    let (a, b) = (two.poses()[0], two.poses()[100]);
    assert!((a.translation - b.translation).norm() < 1.0);
    let differs = (0..100)
        .map(|i| (two.poses()[i].translation - two.poses()[100 + i].translation).norm())
        .fold(0.0f64, f64::max);
    assert!(
        differs > 0.01 && differs < 2.0,
        "largest lap-to-lap offset {differs} m"
    );
}
