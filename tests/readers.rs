//! Dataset readers against the real fixtures in `../shared/data`, and every bad-input case.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{shared_data, tempdir};
use flowloop::formats::{read_kitti_poses, read_tartanair_poses};
use flowloop::geometry::{Se3, Vec3};
use flowloop::input::{FrameSource, ImageFolder, InputError, KittiSequence, TartanAirSequence};
use std::fs;
use std::path::Path;

fn parse_row(line: &str) -> Vec<f64> {
    line.split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect()
}

#[test]
fn kitti_00_first100_intrinsics_counts_and_poses() {
    let dir = shared_data("kitti/00-first100");
    let seq = KittiSequence::open(&dir, 0).unwrap();
    let k = seq.intrinsics();
    assert_eq!(k.fx, 718.856);
    assert_eq!(k.fy, 718.856);
    assert_eq!(k.cx, 607.1928);
    assert_eq!(k.cy, 185.2157);
    assert_eq!((k.width, k.height), (1241, 376));
    assert_eq!(seq.len(), 100);
    let text = fs::read_to_string(dir.join("poses.txt")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let gt = seq.ground_truth().unwrap();
    for (i, line) in [(0usize, lines[0]), (99, lines[99])] {
        let v = parse_row(line);
        let m = gt[i].to_matrix3x4();
        for j in 0..12 {
            assert!(
                (m[j] - v[j]).abs() < 1e-6,
                "pose {i} entry {j}: {} vs {}",
                m[j],
                v[j]
            );
        }
    }
    // Last pose position as stated in the fixture's SOURCE.txt: (-5.03, -2.91, 83.89) m.
    let last = gt[99].translation;
    assert!((last - Vec3::new(-5.03, -2.91, 83.89)).norm() < 0.01);
    let times = seq.timestamps();
    assert_eq!(times[0], 0.0);
    assert!((times[1] - 0.1037359).abs() < 1e-9);
    let frames: Vec<_> = seq.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 100);
    assert_eq!(frames[99].index.get(), 99);
    assert!(!frames[0].image.is_rgb());
}

#[test]
fn kitti_right_camera_pose_is_offset_by_the_baseline() {
    let dir = shared_data("kitti/00-first100");
    let left = KittiSequence::open(&dir, 0).unwrap();
    let right = KittiSequence::open(&dir, 1).unwrap();
    let (l, r) = (
        left.ground_truth().unwrap()[0],
        right.ground_truth().unwrap()[0],
    );
    // P1[0,3] = -386.1448 = -fx * b, so the right camera sits b = 0.5372 m along cam0's +x.
    let d = l.inverse() * r;
    assert!((d.translation - Vec3::new(386.1448 / 718.856, 0.0, 0.0)).norm() < 1e-9);
    assert!(
        KittiSequence::open(&dir, 2).is_err(),
        "the fixture has no P2 line"
    );
}

#[test]
fn kitti_official_layout_finds_global_poses() {
    let src = shared_data("kitti/00-first100");
    let tmp = tempdir();
    let seq = tmp.path().join("sequences/00");
    fs::create_dir_all(seq.join("image_0")).unwrap();
    fs::create_dir_all(tmp.path().join("poses")).unwrap();
    fs::copy(src.join("calib.txt"), seq.join("calib.txt")).unwrap();
    let all_times = fs::read_to_string(src.join("times.txt")).unwrap();
    let times: Vec<&str> = all_times.lines().take(3).collect();
    fs::write(seq.join("times.txt"), times.join("\n")).unwrap();
    for i in 0..3 {
        let name = format!("{i:06}.png");
        fs::copy(
            src.join("image_0").join(&name),
            seq.join("image_0").join(&name),
        )
        .unwrap();
    }
    fs::copy(src.join("poses.txt"), tmp.path().join("poses/00.txt")).unwrap();
    let s = KittiSequence::open_in_root(tmp.path(), "00", 0).unwrap();
    assert_eq!(s.len(), 3);
    assert!(s.ground_truth().is_some());
}

#[test]
fn tartanair_sample_intrinsics_counts_and_ned_conversion() {
    let dir = shared_data("tartanair/sample-first60");
    let seq = TartanAirSequence::open(&dir).unwrap();
    let k = seq.intrinsics();
    assert_eq!(
        (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
        (320.0, 320.0, 320.0, 240.0, 640, 480)
    );
    assert_eq!(seq.len(), 60);
    let text = fs::read_to_string(dir.join("pose_left.txt")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let gt = seq.ground_truth().unwrap();
    for (i, line) in [(0usize, lines[0]), (59, lines[59])] {
        let v = parse_row(line);
        // Camera axes: x_cam = y_ned, y_cam = z_ned, z_cam = x_ned.
        let t = gt[i].translation;
        assert!((t - Vec3::new(v[1], v[2], v[0])).norm() < 1e-9, "frame {i}");
        // The camera's optical axis (cam z) is the body's forward axis (NED x) in the world.
        let q = flowloop::geometry::na::UnitQuaternion::from_quaternion(
            flowloop::geometry::na::Quaternion::new(v[6], v[3], v[4], v[5]),
        );
        let fwd_ned = q * Vec3::x();
        let fwd_cam = gt[i].transform_vector(&Vec3::z());
        assert!((fwd_cam - Vec3::new(fwd_ned.y, fwd_ned.z, fwd_ned.x)).norm() < 1e-9);
    }
    let frames: Vec<_> = seq.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 60);
    assert!(frames[0].image.is_rgb());
    assert_eq!(frames[1].timestamp, 0.1);
}

#[test]
fn tartanair_mono_test_layout() {
    let src = shared_data("tartanair/sample-first60");
    let tmp = tempdir();
    let mono = tmp.path().join("mono/MH000");
    fs::create_dir_all(&mono).unwrap();
    fs::create_dir_all(tmp.path().join("mono_gt")).unwrap();
    for i in 0..4 {
        fs::copy(
            src.join(format!("image_left/{i:06}_left.png")),
            mono.join(format!("{i:06}.png")),
        )
        .unwrap();
    }
    let text = fs::read_to_string(src.join("pose_left.txt")).unwrap();
    let four: Vec<&str> = text.lines().take(4).collect();
    fs::write(tmp.path().join("mono_gt/MH000.txt"), four.join("\n")).unwrap();
    let seq = TartanAirSequence::open_mono(tmp.path(), "MH000").unwrap();
    assert_eq!(seq.len(), 4);
    let expect = read_tartanair_poses(&src.join("pose_left.txt")).unwrap();
    assert_eq!(seq.ground_truth().unwrap()[3], expect[3]);
}

#[test]
fn image_folder_with_calibration_and_tum_ground_truth() {
    let src = shared_data("kitti/00-first100");
    let tmp = tempdir();
    let dir = tmp.path().join("images");
    fs::create_dir_all(&dir).unwrap();
    for i in 0..3 {
        fs::copy(
            src.join(format!("image_0/{i:06}.png")),
            dir.join(format!("{i:06}.png")),
        )
        .unwrap();
    }
    let calib = tmp.path().join("calib.txt");
    fs::write(&calib, "718.856 718.856 607.1928 185.2157 -0.1 0.01 0 0\n").unwrap();
    let gt = tmp.path().join("gt.txt");
    fs::write(
        &gt,
        "0 0 0 0 0 0 0 1\n0.1 0 0 1 0 0 0 1\n0.2 0 0 2 0 0 0 1\n",
    )
    .unwrap();
    let folder = ImageFolder::open(&dir, &calib, Some(&gt)).unwrap();
    assert_eq!(folder.intrinsics().distortion.k1, -0.1);
    let frames: Vec<_> = folder.collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 3);
    assert_eq!(
        frames[2].world_from_cam.unwrap().translation,
        Vec3::new(0.0, 0.0, 2.0)
    );
}

#[test]
fn image_folder_matches_ground_truth_by_timestamp_names() {
    let src = shared_data("kitti/00-first100");
    let tmp = tempdir();
    let dir = tmp.path().join("rgb");
    fs::create_dir_all(&dir).unwrap();
    for (i, name) in [
        "1305031102.175304",
        "1305031102.211214",
        "1305031102.243211",
    ]
    .iter()
    .enumerate()
    {
        fs::copy(
            src.join(format!("image_0/{i:06}.png")),
            dir.join(format!("{name}.png")),
        )
        .unwrap();
    }
    let calib = tmp.path().join("calib.txt");
    fs::write(&calib, "500 500 320 240\n").unwrap();
    let gt = tmp.path().join("gt.txt");
    // The third image has no ground truth within 10 ms.
    fs::write(&gt, "1305031102.1753 1 0 0 0 0 0 1\n1305031102.2113 2 0 0 0 0 0 1\n1305031102.2700 3 0 0 0 0 0 1\n").unwrap();
    let frames: Vec<_> = ImageFolder::open(&dir, &calib, Some(&gt))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(frames[0].world_from_cam.unwrap().translation.x, 1.0);
    assert_eq!(frames[1].world_from_cam.unwrap().translation.x, 2.0);
    assert!(frames[2].world_from_cam.is_none());
    assert!((frames[0].timestamp - 1305031102.175304).abs() < 1e-6);
}

// ---- bad input: each gives an error naming the file (and line) ----

fn kitti_copy(n: usize) -> tempfile::TempDir {
    let src = shared_data("kitti/00-first100");
    let tmp = tempdir();
    fs::create_dir_all(tmp.path().join("image_0")).unwrap();
    for i in 0..n {
        let name = format!("{i:06}.png");
        fs::copy(
            src.join("image_0").join(&name),
            tmp.path().join("image_0").join(&name),
        )
        .unwrap();
    }
    for f in ["calib.txt", "times.txt", "poses.txt"] {
        fs::copy(src.join(f), tmp.path().join(f)).unwrap();
    }
    tmp
}

fn message(e: InputError) -> String {
    e.to_string()
}

fn assert_names(msg: &str, file: &Path, line: Option<usize>) {
    let f = file.display().to_string();
    assert!(msg.contains(&f), "'{msg}' does not name {f}");
    if let Some(l) = line {
        assert!(
            msg.contains(&format!("{f}:{l}:")),
            "'{msg}' does not name line {l}"
        );
    }
}

#[test]
fn bad_missing_image_directory() {
    let tmp = kitti_copy(2);
    fs::remove_dir_all(tmp.path().join("image_0")).unwrap();
    let e = message(KittiSequence::open(tmp.path(), 0).unwrap_err());
    assert_names(&e, &tmp.path().join("image_0"), None);
}

#[test]
fn bad_corrupt_and_truncated_images() {
    let tmp = kitti_copy(3);
    let bad = tmp.path().join("image_0/000001.png");
    let bytes = fs::read(&bad).unwrap();
    fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    let garbage = tmp.path().join("image_0/000002.png");
    fs::write(&garbage, b"this is not a png").unwrap();
    let mut seq = KittiSequence::open(tmp.path(), 0).unwrap();
    assert!(seq.next().unwrap().is_ok(), "frame 0 is fine");
    let e = message(seq.next().unwrap().unwrap_err());
    assert_names(&e, &bad, None);
    let e = message(seq.next().unwrap().unwrap_err());
    assert_names(&e, &garbage, None);
}

#[test]
fn bad_image_size_changes_within_sequence() {
    let tmp = kitti_copy(2);
    let p = tmp.path().join("image_0/000001.png");
    image::GrayImage::new(100, 50).save(&p).unwrap();
    let mut seq = KittiSequence::open(tmp.path(), 0).unwrap();
    seq.next().unwrap().unwrap();
    let e = seq.next().unwrap().unwrap_err();
    assert!(matches!(
        e,
        InputError::ImageSize {
            width: 100,
            height: 50,
            ..
        }
    ));
    assert_names(&message(e), &p, None);
}

#[test]
fn bad_calibration_lines() {
    for (content, line) in [
        ("P0: 1 2 3\n", 1),
        ("P0: 718 0 607 0 0 718 185 0 0 0 1 0\nP1 718 0 607\n", 2),
        ("P0: 718 0 607 0 0 718 185 0 0 0 1 nan\n", 1),
        ("P0: 718 0 607 0 0 718 185 0 0 0 1 x\n", 1),
        ("P0: -718 0 607 0 0 718 185 0 0 0 1 0\n", 1),
    ] {
        let tmp = kitti_copy(1);
        let p = tmp.path().join("calib.txt");
        fs::write(&p, content).unwrap();
        let e = message(KittiSequence::open(tmp.path(), 0).unwrap_err());
        assert_names(&e, &p, Some(line));
    }
}

#[test]
fn bad_pose_and_time_lines() {
    let tmp = kitti_copy(2);
    let p = tmp.path().join("poses.txt");
    fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
    assert_names(
        &message(KittiSequence::open(tmp.path(), 0).unwrap_err()),
        &p,
        Some(2),
    );
    fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 inf\n").unwrap();
    assert_names(
        &message(KittiSequence::open(tmp.path(), 0).unwrap_err()),
        &p,
        Some(2),
    );
    // Not a rotation.
    fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    assert_names(
        &message(KittiSequence::open(tmp.path(), 0).unwrap_err()),
        &p,
        Some(2),
    );
    // Too few poses for the images.
    fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    assert_names(
        &message(KittiSequence::open(tmp.path(), 0).unwrap_err()),
        &p,
        None,
    );
    let tmp = kitti_copy(2);
    let t = tmp.path().join("times.txt");
    fs::write(&t, "0.0\n0.1 0.2\n").unwrap();
    assert_names(
        &message(KittiSequence::open(tmp.path(), 0).unwrap_err()),
        &t,
        Some(2),
    );
}

#[test]
fn bad_tartanair_pose_lines_and_counts() {
    let src = shared_data("tartanair/sample-first60");
    let tmp = tempdir();
    fs::create_dir_all(tmp.path().join("image_left")).unwrap();
    for i in 0..2 {
        let n = format!("{i:06}_left.png");
        fs::copy(
            src.join("image_left").join(&n),
            tmp.path().join("image_left").join(&n),
        )
        .unwrap();
    }
    let p = tmp.path().join("pose_left.txt");
    fs::write(&p, "0 0 0 0 0 0 1\n0 0 0 0 0 0 2\n").unwrap(); // |q| = 2
    assert_names(
        &message(TartanAirSequence::open(tmp.path()).unwrap_err()),
        &p,
        Some(2),
    );
    fs::write(&p, "0 0 0 0 0 0 1\nNaN 0 0 0 0 0 1\n").unwrap();
    assert_names(
        &message(TartanAirSequence::open(tmp.path()).unwrap_err()),
        &p,
        Some(2),
    );
    fs::write(&p, "0 0 0 0 0 0 1\n").unwrap();
    assert_names(
        &message(TartanAirSequence::open(tmp.path()).unwrap_err()),
        &p,
        None,
    );
    // Wrong size without a calib.txt.
    fs::remove_file(&p).unwrap();
    image::RgbImage::new(64, 48)
        .save(tmp.path().join("image_left/000000_left.png"))
        .unwrap();
    image::RgbImage::new(64, 48)
        .save(tmp.path().join("image_left/000001_left.png"))
        .unwrap();
    let e = message(TartanAirSequence::open(tmp.path()).unwrap_err());
    assert!(e.contains("calib.txt"), "{e}");
}

#[test]
fn bad_image_folder_calibration_and_ground_truth() {
    let src = shared_data("kitti/00-first100");
    let tmp = tempdir();
    let dir = tmp.path().join("images");
    fs::create_dir_all(&dir).unwrap();
    fs::copy(src.join("image_0/000000.png"), dir.join("a.png")).unwrap();
    let calib = tmp.path().join("calib.txt");
    for bad in [
        "500 500 320\n",
        "500 500 320 240 0.1\n",
        "# comment\n500 0 320 240\n",
    ] {
        fs::write(&calib, bad).unwrap();
        let line = if bad.starts_with('#') { 2 } else { 1 };
        assert_names(
            &message(ImageFolder::open(&dir, &calib, None).unwrap_err()),
            &calib,
            Some(line),
        );
    }
    fs::write(&calib, "500 500 320 240\n").unwrap();
    let gt = tmp.path().join("gt.txt");
    fs::write(&gt, "0 0 0 0 0 0 0 1 9\n").unwrap();
    assert_names(
        &message(ImageFolder::open(&dir, &calib, Some(&gt)).unwrap_err()),
        &gt,
        Some(1),
    );
    fs::write(&gt, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n").unwrap();
    assert_names(
        &message(ImageFolder::open(&dir, &calib, Some(&gt)).unwrap_err()),
        &gt,
        None,
    );
}

#[test]
fn kitti_pose_writer_round_trip() {
    let tmp = tempdir();
    let p = tmp.path().join("poses.txt");
    let poses: Vec<Se3> = (0..5)
        .map(|i| {
            Se3::exp(&flowloop::geometry::Vec6::new(
                i as f64,
                0.2,
                -0.1,
                0.1 * i as f64,
                0.3,
                -0.2,
            ))
        })
        .collect();
    flowloop::formats::write_kitti_poses(&p, &poses).unwrap();
    let back = read_kitti_poses(&p).unwrap();
    for (a, b) in poses.iter().zip(&back) {
        assert!((a.to_homogeneous() - b.to_homogeneous()).norm() < 1e-11);
    }
}
