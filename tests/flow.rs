//! Learned front end: model shapes, gradients, overfitting, weight files, exact resumption.
//!
//! Everything runs on the `tiny` preset at 96x64 (a 12x8 feature grid, so each cost map has two
//! patches) to keep the file fast in the debug profile.

#![cfg(feature = "learned")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use candle_core::{Device, Tensor};
use flowloop::flow::{FlowConfig, FlowNet, ParamStore};
use flowloop::formats::FlowField;
use flowloop::geometry::{PinholeIntrinsics, Se3, Vec3, so3_exp};
use flowloop::heads::{
    Batch, DualTaskNet, ModelConfig, PairSample, PlaceBatch, TrainConfig, Trainer,
};
use flowloop::input::KittiSequence;
use flowloop::odometry::{LearnedConfig, LearnedOdometry, Odometry, PoseSource};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: u32 = 96;
const H: u32 = 64;

/// A smooth random texture (sum of random sinusoids per channel), `w x h`.
fn texture(seed: u64, w: u32, h: u32) -> image::RgbImage {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let waves: Vec<[f32; 4]> = (0..24)
        .map(|_| {
            [
                rng.random_range(-0.6..0.6),
                rng.random_range(-0.6..0.6),
                rng.random_range(0.0..6.3),
                rng.random_range(0..3) as f32,
            ]
        })
        .collect();
    image::RgbImage::from_fn(w, h, |x, y| {
        let mut c = [0.5f32; 3];
        for wv in &waves {
            let v = (wv[0] * x as f32 + wv[1] * y as f32 + wv[2]).sin() * 0.12;
            c[wv[3] as usize] += v;
        }
        image::Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8))
    })
}

/// Frame 1 is frame 0 (a larger texture) shifted by `(dx, dy)` pixels: flow `(dx, dy)` everywhere.
fn shifted_pair(
    seed: u64,
    dx: i32,
    dy: i32,
    (w, h): (u32, u32),
) -> (image::RgbImage, image::RgbImage, FlowField) {
    let big = texture(seed, w + 32, h + 32);
    let crop = |ox: i32, oy: i32| {
        image::RgbImage::from_fn(w, h, |x, y| {
            *big.get_pixel((x as i32 + ox) as u32, (y as i32 + oy) as u32)
        })
    };
    // Content at (x, y) in frame 0 appears at (x + dx, y + dy) in frame 1.
    let a = crop(16, 16);
    let b = crop(16 - dx, 16 - dy);
    let mut f = FlowField::zeros(w as usize, h as usize);
    for y in 0..h as usize {
        for x in 0..w as usize {
            f.set(x, y, (dx as f32, dy as f32));
        }
    }
    (a, b, f)
}

fn camera() -> PinholeIntrinsics {
    camera_of(W, H)
}

fn camera_of(w: u32, h: u32) -> PinholeIntrinsics {
    let (fw, fh) = (f64::from(w), f64::from(h));
    PinholeIntrinsics::new(fw / 2.0, fw / 2.0, fw / 2.0, fh / 2.0, w, h).unwrap()
}

fn batch() -> Batch {
    batch_of(W, H)
}

/// Two shifted-texture pairs and three places seen twice (shifted crops), `w x h`.
fn batch_of(w: u32, h: u32) -> Batch {
    let mut pairs = Vec::new();
    for (i, &(dx, dy)) in [(6, -4), (-5, 3)].iter().enumerate() {
        let (img0, img1, flow) = shifted_pair(10 + i as u64, dx, dy, (w, h));
        pairs.push(PairSample {
            img0,
            img1,
            flow,
            intrinsics: camera_of(w, h),
            cam0_from_cam1: Se3::new(
                so3_exp(&Vec3::new(0.01 * i as f64, -0.02, 0.005)),
                Vec3::new(0.1 - 0.2 * i as f64, 0.02, 0.3),
            ),
        });
    }
    let mut places = PlaceBatch::default();
    for p in 0..3u64 {
        for v in 0..2u64 {
            let img = texture(100 + p, w + 8, h);
            let img = image::imageops::crop_imm(&img, (4 * v) as u32, 0, w, h).to_image();
            places.images.push(img);
            places.labels.push(p as usize);
        }
    }
    Batch {
        pairs,
        flow_pairs: Vec::new(),
        places,
    }
}

fn small_model() -> ModelConfig {
    let mut m = ModelConfig::tiny();
    m.flow.decoder.iters = 2;
    m
}

fn train_config() -> TrainConfig {
    TrainConfig {
        // Equal loss weights so that the shared layers fit the flow term within 50 steps (the
        // default 1/20 flow weight makes the flow gradient tiny next to the pose one).
        weights: [1.0, 1.0, 1.0],
        steps: 50,
        lr: 2e-3,
        warmup: 1,
        final_lr_fraction: 0.05,
        iters: 2,
        seed: 5,
        ..TrainConfig::default()
    }
}

fn images(b: &Batch, which: usize) -> Tensor {
    let dev = Device::Cpu;
    let ts: Vec<Tensor> = b
        .pairs
        .iter()
        .map(|p| {
            flowloop::heads::frame_to_tensor(if which == 0 { &p.img0 } else { &p.img1 }, &dev)
                .unwrap()
        })
        .collect();
    Tensor::stack(&ts, 0).unwrap()
}

#[test]
fn model_output_shapes() {
    let dev = Device::Cpu;
    for (name, cfg) in [
        ("tiny", ModelConfig::tiny()),
        ("paper", ModelConfig::paper()),
    ] {
        let (net, store) = DualTaskNet::init(&cfg, 0, &dev).unwrap();
        let b = batch();
        let (t0, t1) = (images(&b, 0), images(&b, 1));
        let intr = net
            .intrinsics_input(&[camera(), camera()], H as usize, W as usize, &dev)
            .unwrap();
        let s = cfg.heads.pose.input_stride;
        assert_eq!(
            intr.dims(),
            &[2, 2, H as usize / s, W as usize / s],
            "{name}"
        );
        let out = net.forward(&t0, &t1, &intr, 3, true).unwrap();
        assert_eq!(out.flow.predictions.len(), 3, "{name}");
        for p in &out.flow.predictions {
            assert_eq!(p.dims(), &[2, 2, H as usize, W as usize], "{name}");
        }
        assert_eq!(out.flow.flow_low.dims(), &[2, 2, 8, 12], "{name}");
        assert_eq!(out.pose.dims(), &[2, 6], "{name}");
        let d = cfg.heads.descriptor_dim();
        assert_eq!(out.descriptor0.dims(), &[2, d], "{name}");
        assert_eq!(
            out.encoded0.features.dims(),
            &[2, cfg.flow.encoder.feature_dim, 8, 12],
            "{name}"
        );
        // Descriptors are unit vectors.
        let n = out
            .descriptor0
            .sqr()
            .unwrap()
            .sum(1)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for v in n {
            assert!((v - 1.0).abs() < 1e-4, "{name}: |d|^2 = {v}");
        }
        assert!(store.num_parameters() > 0);
        eprintln!("{name}: {} parameters", store.num_parameters());
    }
}

#[test]
fn flow_net_alone_builds_from_its_config() {
    let dev = Device::Cpu;
    let store = ParamStore::new(1, &dev);
    let cfg = FlowConfig::tiny();
    let net = FlowNet::new(store.var_builder(), &cfg).unwrap();
    let b = batch();
    let (out, e0, _) = net
        .forward(&images(&b, 0), &images(&b, 1), 2, false)
        .unwrap();
    assert_eq!(out.predictions.len(), 1);
    // Context = decoder hidden state + decoder input, at 1/8 resolution.
    let ctx = cfg.decoder.hidden_dim + cfg.decoder.input_dim;
    assert_eq!(e0.context.unwrap().dims(), &[2, ctx, 8, 12]);
    assert!(
        net.encode(&Tensor::zeros((1, 3, 20, 16), candle_core::DType::F32, &dev).unwrap())
            .is_err()
    );
}

#[test]
fn every_parameter_receives_a_gradient() {
    let dev = Device::Cpu;
    let tr = Trainer::new(&small_model(), &train_config(), &dev).unwrap();
    let grads = tr.gradients(&batch()).unwrap();
    let names: Vec<String> = tr.params().vars().into_iter().map(|(n, _)| n).collect();
    let mut missing = Vec::new();
    let mut zero = Vec::new();
    for n in &names {
        match grads.get(n) {
            None => missing.push(n.clone()),
            Some(g) => {
                let s = g
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                if !(s > 0.0 && s.is_finite()) {
                    zero.push(format!("{n} ({s})"));
                }
            }
        }
    }
    assert!(
        missing.is_empty(),
        "no gradient for {} of {}: {missing:?}",
        missing.len(),
        names.len()
    );
    assert!(zero.is_empty(), "zero or non-finite gradient: {zero:?}");
}

#[test]
fn overfitting_one_batch_lowers_each_loss_by_85_percent() {
    let dev = Device::Cpu;
    let mut tr = Trainer::new(&small_model(), &train_config(), &dev).unwrap();
    // 64x48 (one cost patch per pixel) keeps this test fast.
    let b = batch_of(64, 48);
    let first = tr.train_on(&b).unwrap();
    let mut last = first;
    for _ in 1..50 {
        last = tr.train_on(&b).unwrap();
    }
    eprintln!("first {first:?}\nlast {last:?}");
    // Measured with the separate context encoder of `tiny`: flow -88.6 %, pose -99.4 %.
    assert!(
        last.flow <= 0.15 * first.flow,
        "flow {} -> {}",
        first.flow,
        last.flow
    );
    assert!(
        last.pose <= 0.1 * first.pose,
        "pose {} -> {}",
        first.pose,
        last.pose
    );
    assert!(
        last.vpr <= 0.1 * first.vpr,
        "vpr {} -> {}",
        first.vpr,
        last.vpr
    );
}

#[test]
fn weights_round_trip_gives_identical_outputs_and_named_errors() {
    let dev = Device::Cpu;
    let cfg = small_model();
    let mut tr = Trainer::new(&cfg, &train_config(), &dev).unwrap();
    let b = batch();
    tr.train_on(&b).unwrap();
    let dir = common::tempdir();
    let path = dir.path().join("w.safetensors");
    tr.save_weights(&path, &[("note".into(), "test".into())])
        .unwrap();
    let loaded = DualTaskNet::load(&path, None, &dev).unwrap();
    assert_eq!(loaded.config(), &cfg);
    let (t0, t1) = (images(&b, 0), images(&b, 1));
    let intr = loaded
        .intrinsics_input(&[camera(), camera()], H as usize, W as usize, &dev)
        .unwrap();
    let diff = |x: &Tensor, y: &Tensor| {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    // The file holds exactly the trained values ...
    let saved = candle_core::safetensors::load(&path, &dev).unwrap();
    let trained = tr.params().tensors();
    assert_eq!(saved.len(), trained.len());
    for (n, t) in &trained {
        assert_eq!(diff(t, &saved[n]), 0.0, "{n}");
    }
    // ... so a network built from the trained values as constants (the same kernels as the
    // loaded one) gives bit-identical outputs.
    let consts: std::collections::HashMap<String, Tensor> = trained
        .iter()
        .map(|(k, v)| (k.clone(), v.detach()))
        .collect();
    let vb = candle_nn::VarBuilder::from_tensors(consts, candle_core::DType::F32, &dev);
    let direct = DualTaskNet::new(vb, &cfg).unwrap();
    let a = direct.forward(&t0, &t1, &intr, 2, false).unwrap();
    let c = loaded.forward(&t0, &t1, &intr, 2, false).unwrap();
    assert_eq!(
        diff(a.flow.final_flow().unwrap(), c.flow.final_flow().unwrap()),
        0.0
    );
    assert_eq!(diff(&a.pose, &c.pose), 0.0);
    assert_eq!(diff(&a.descriptor0, &c.descriptor0), 0.0);
    // The training-mode network (autograd kernels) agrees to rounding.
    let g = tr.net().forward(&t0, &t1, &intr, 2, false).unwrap();
    assert!(diff(g.flow.final_flow().unwrap(), c.flow.final_flow().unwrap()) < 1e-4);
    assert!(diff(&g.pose, &c.pose) < 1e-4);

    // A different preset is refused, a missing and a mis-shaped tensor are named.
    let e = DualTaskNet::load(&path, Some(&ModelConfig::paper()), &dev).unwrap_err();
    assert!(e.to_string().contains("differs"), "{e}");
    let mut tensors = candle_core::safetensors::load(&path, &dev).unwrap();
    let victim = "head.mixer.row_proj.weight".to_string();
    let t = tensors.remove(&victim).unwrap();
    let meta = std::collections::HashMap::from([(
        flowloop::heads::CONFIG_METADATA_KEY.to_string(),
        serde_json::to_string(&cfg).unwrap(),
    )]);
    let write = |m: &std::collections::HashMap<String, Tensor>, p: &std::path::Path| {
        let sorted: std::collections::BTreeMap<String, Tensor> =
            m.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let bytes = flowloop::heads::safetensors_bytes(&sorted, meta.clone(), p).unwrap();
        std::fs::write(p, bytes).unwrap();
    };
    let p2 = dir.path().join("missing.safetensors");
    write(&tensors, &p2);
    let e = DualTaskNet::load(&p2, None, &dev).unwrap_err().to_string();
    assert!(e.contains(&victim) && e.contains("missing"), "{e}");
    tensors.insert(victim.clone(), t.narrow(0, 0, 2).unwrap());
    write(&tensors, &p2);
    let e = DualTaskNet::load(&p2, None, &dev).unwrap_err().to_string();
    assert!(e.contains(&victim) && e.contains("shape"), "{e}");
}

#[test]
fn resuming_from_a_checkpoint_is_exact() {
    let dev = Device::Cpu;
    let cfg = small_model();
    let b = batch();
    let mut straight = Trainer::new(&cfg, &train_config(), &dev).unwrap();
    for _ in 0..3 {
        straight.train_on(&b).unwrap();
    }
    let mut first = Trainer::new(&cfg, &train_config(), &dev).unwrap();
    first.train_on(&b).unwrap();
    let dir = common::tempdir();
    let ck = dir.path().join("ck.safetensors");
    first.save_checkpoint(&ck).unwrap();
    let mut resumed = Trainer::resume(&ck, None, &dev).unwrap();
    assert_eq!(resumed.step(), 1);
    for _ in 0..2 {
        resumed.train_on(&b).unwrap();
    }
    let a = straight.params().tensors();
    let r = resumed.params().tensors();
    assert_eq!(a.len(), r.len());
    for (n, t) in &a {
        let d = (t - &r[n])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0, "{n} differs by {d}");
    }
}

/// Runs [`LearnedOdometry`] (shipped weights) on frames 0..3 of KITTI 00 and returns the
/// estimates with the ground-truth relative motions.
fn learned_on_kitti(pose_source: PoseSource) -> Vec<(flowloop::odometry::OdometryEstimate, Se3)> {
    let seq = KittiSequence::open(&common::shared_data("kitti/00-first100"), 0).unwrap();
    let gt = seq.ground_truth().unwrap().to_vec();
    let mut odo = LearnedOdometry::new(LearnedConfig {
        input_size: Some([320, 96]),
        pose_source,
        ..LearnedConfig::default()
    })
    .unwrap();
    assert_eq!(odo.name(), "learned");
    let mut out = Vec::new();
    for f in seq.take(3) {
        let f = f.unwrap();
        let i = f.index.get();
        match odo.track(&f).unwrap() {
            None => assert_eq!(i, 0, "only the first frame has no estimate"),
            Some(e) => {
                let g = gt[e.reference.get()].inverse() * gt[i];
                out.push((e, g));
            }
        }
    }
    out
}

#[test]
fn learned_odometry_on_three_kitti_frames_is_finite_and_within_measured_bounds() {
    for source in [PoseSource::FlowEssential, PoseSource::Head] {
        let est = learned_on_kitti(source);
        assert_eq!(est.len(), 2, "{source:?}");
        for (e, g) in &est {
            let flow = e.flow.as_ref().expect("dense flow");
            assert_eq!((flow.width, flow.height), (1241, 376));
            assert!(flow.data.iter().all(|v| v.is_finite()));
            assert!(e.parallax_px.is_finite() && e.parallax_px > 0.0);
            let t = e.ref_from_cur.translation;
            let r = flowloop::geometry::so3_log(&e.ref_from_cur.rotation);
            assert!(t.iter().chain(r.iter()).all(|v| v.is_finite()));
            assert!(e.information.iter().all(|v| v.is_finite() && *v >= 0.0));
            if e.new_reference {
                // No ground-truth scale requested: unit steps.
                assert!((t.norm() - 1.0).abs() < 1e-9, "{}", t.norm());
            }
            let rot_err = (e.ref_from_cur.rotation.inverse() * g.rotation)
                .angle()
                .to_degrees();
            let dir_err = t
                .normalize()
                .dot(&g.translation.normalize())
                .acos()
                .to_degrees();
            eprintln!(
                "{source:?}: frame {} parallax {:.2} px, inliers {}, rotation error {rot_err:.3} deg, \
                 direction error {dir_err:.2} deg",
                e.reference.next(),
                e.parallax_px,
                e.inliers
            );
            // Bounds: the errors measured with the shipped weights (phases A-C of
            // scripts/train-tiny.sh) at this 320x96 input, about doubled: flow + 5-point 0.31 /
            // 0.26 deg and 4.2 / 5.5 deg, head 0.24 / 0.39 deg and 11.8 / 11.7 deg (the head,
            // trained on synthetic pairs only, is worse than "straight ahead" on KITTI; the
            // weights shipped before gave a 5-point direction about perpendicular to the true
            // one, 82 deg).
            let (max_rot, max_dir) = match source {
                PoseSource::Head => (0.8, 24.0),
                PoseSource::FlowEssential | PoseSource::GuidedTracks => (0.6, 11.0),
            };
            assert!(
                rot_err < max_rot,
                "{source:?}: rotation error {rot_err} deg"
            );
            assert!(
                dir_err < max_dir,
                "{source:?}: direction error {dir_err} deg"
            );
        }
    }
}

/// The flow-guided geometric backend ([`PoseSource::GuidedTracks`]) through the factory the
/// pipeline uses: the network's flow seeds the LK tracks, and on KITTI the LK tracks carry
/// every step (the flow tracks are the second tier), so its rotations and step lengths are
/// the classical backend's quality: within 0.3 deg of the ground truth on frames 0-9, or 0.25
/// deg per frame since the reference where that is more (a reference is kept for a few
/// frames; measured: 0.13-0.18 deg per frame, e.g. 0.508 deg for frame 5 against frame 1), as
/// in `tests/odometry.rs`, with triangulated scale after the first step except on at most one
/// step (measured: frame 5, when the reference's points seen in it ran short).
#[test]
fn flow_guided_odometry_tracks_kitti_with_the_classical_accuracy() {
    use flowloop::odometry::{GeometricConfig, ScaleSource, learned_odometry};
    let seq = KittiSequence::open(&common::shared_data("kitti/00-first100"), 0).unwrap();
    let gt = seq.ground_truth().unwrap().to_vec();
    let mut odo = learned_odometry(
        LearnedConfig {
            input_size: Some([320, 96]),
            pose_source: PoseSource::GuidedTracks,
            ..LearnedConfig::default()
        },
        GeometricConfig::default(),
    )
    .unwrap();
    assert_eq!(odo.name(), "flow-guided geometric");
    let (mut measured, mut constant_speed) = (0, 0);
    for f in seq.take(10) {
        let f = f.unwrap();
        let i = f.index.get();
        let Some(e) = odo.track(&f).unwrap() else {
            assert_eq!(i, 0, "only the first frame has no estimate");
            continue;
        };
        if e.scale == ScaleSource::None {
            continue;
        }
        measured += 1;
        let g = gt[e.reference.get()].inverse() * gt[i];
        let rot_err = (e.ref_from_cur.rotation.inverse() * g.rotation)
            .angle()
            .to_degrees();
        // A reference is kept for a few frames (GeometricConfig::reference_parallax): the bound
        // grows with the frames since it.
        let bound = 0.3f64.max(0.25 * (i - e.reference.get()) as f64);
        eprintln!(
            "frame {i} (reference {}): rotation error {rot_err:.3} deg, {:?}, {} inliers",
            e.reference, e.scale, e.inliers
        );
        assert!(rot_err < bound, "frame {i}: rotation error {rot_err} deg");
        assert!(e.inliers >= 100, "frame {i}: {} inliers", e.inliers);
        if measured > 1 {
            match e.scale {
                ScaleSource::Triangulation => {}
                ScaleSource::ConstantSpeed => constant_speed += 1,
                other => panic!("frame {i}: scale {other:?}"),
            }
        }
    }
    assert!(measured >= 4, "{measured} measured steps");
    assert!(
        constant_speed <= 1,
        "{constant_speed} steps at constant speed"
    );
    let stages = odo.stage_ms();
    let prior_ms = stages.iter().find(|s| s.0 == "flow_prior").map(|s| s.1);
    assert!(prior_ms.is_some_and(|ms| ms > 0.0), "{stages:?}");
}

/// The flow prior's announced frames (`prefetch`, as `flowloop run` reads its source ahead)
/// get the flow that unannounced frames get, bit for bit, with two frames in flight; so do
/// announcements out of order, ahead of the queue's bound, or of a frame that is never
/// tracked (the prior then matches the frame against the last frame it returned). The flow
/// comes at the network's input size.
#[test]
fn announced_flow_prior_frames_get_the_unannounced_flow() {
    use flowloop::odometry::{FlowPrior, NetworkFlowPrior};
    let frames: Vec<_> = KittiSequence::open(&common::shared_data("kitti/00-first100"), 0)
        .unwrap()
        .take(6)
        .map(Result::unwrap)
        .collect();
    let cfg = LearnedConfig {
        input_size: Some([320, 96]),
        workers: Some(2),
        ..LearnedConfig::default()
    };
    let flows = |order: &[usize]| -> Vec<Option<FlowField>> {
        let mut prior = NetworkFlowPrior::new(&cfg).unwrap();
        order
            .iter()
            .map(|&i| prior.flow_from_previous(&frames[i]).unwrap())
            .collect()
    };
    let plain = flows(&[0, 1, 2, 3, 4, 5]);
    assert!(plain[0].is_none());
    for f in &plain[1..] {
        let f = f.as_ref().unwrap();
        assert_eq!((f.width, f.height), (320, 96));
        assert!(f.data.iter().all(|v| v.is_finite()));
    }
    // Every frame announced first (beyond the four the queue takes), then tracked.
    let mut prior = NetworkFlowPrior::new(&cfg).unwrap();
    assert_eq!(prior.lookahead(), 2);
    for f in &frames {
        prior.prefetch(f);
    }
    for (f, want) in frames.iter().zip(&plain) {
        assert_eq!(
            &prior.flow_from_previous(f).unwrap(),
            want,
            "frame {}",
            f.index
        );
    }
    // Frame 2 is announced but never tracked, frame 1 is announced out of order (after 2),
    // frame 4 is announced twice.
    let skipping = flows(&[0, 1, 3, 4, 5]);
    let mut prior = NetworkFlowPrior::new(&cfg).unwrap();
    let mut got = vec![prior.flow_from_previous(&frames[0]).unwrap()];
    for i in [2, 1] {
        prior.prefetch(&frames[i]);
    }
    got.push(prior.flow_from_previous(&frames[1]).unwrap());
    for i in [3, 4, 4, 5] {
        prior.prefetch(&frames[i]);
    }
    for i in [3, 4, 5] {
        got.push(prior.flow_from_previous(&frames[i]).unwrap());
    }
    assert_eq!(got, skipping);
    assert_eq!(skipping[1], plain[1]);
    assert_ne!(
        skipping[2], plain[3],
        "frame 3 is matched against frame 1, not 2"
    );
}

/// The shipped `tiny` flow, pinned: held-out synthetic pairs (the trainer's evaluation: 24 VO
/// pairs on their valid pixels, 24 layered pairs at displacements x0.6, worlds never trained
/// on) and the two real FlyingChairs pairs, each against zero flow.
///
/// Measured (`weights/tiny.provenance.md`): VO 4.636 / zero 14.246 px (0.325x), layered
/// 1.964 / 5.639 px (0.348x), FlyingChairs 6.58 / 2.40 px (zero flow 6.05 / 4.51, OpenCV's DIS
/// 8.22 / 1.59). Bounds: the measured ratios plus 0.03, and the FlyingChairs EPEs plus 5 %.
/// The weights shipped before (2,400 steps) fail every bound: VO 14.72 px, layered 17.22 px.
#[test]
fn shipped_flow_beats_zero_flow_on_held_out_pairs_and_flyingchairs() {
    const MAX_VO: f64 = 0.355;
    const MAX_LAYERED: f64 = 0.378;
    const MAX_FC0: f64 = 6.91;
    const MAX_FC1: f64 = 2.52;
    use flowloop::heads::{TrainingData, evaluate_flow_net, evaluate_net, read_flow_pairs};
    use flowloop_train::{SynthData, SynthDataConfig};
    let net = shipped_net();
    let dev = Device::Cpu;
    let iters = net.config().flow.decoder.iters;
    let mut data = SynthData::new(SynthDataConfig {
        layered_scale: 0.6,
        ..SynthDataConfig::default()
    })
    .unwrap();
    let vo = evaluate_net(&net, &data.eval_pairs().unwrap(), iters, &dev).unwrap();
    let layered = evaluate_flow_net(&net, &data.eval_flow_pairs().unwrap(), iters, &dev).unwrap();
    eprintln!(
        "held-out VO {:.3} / zero {:.3} px, layered {:.3} / zero {:.3} px",
        vo.epe, vo.zero_epe, layered.epe, layered.zero_epe
    );
    assert_eq!((vo.pairs, layered.pairs), (24, 24));
    assert!(vo.epe < MAX_VO * vo.zero_epe, "{vo:?}");
    assert!(layered.epe < MAX_LAYERED * layered.zero_epe, "{layered:?}");
    let chairs = read_flow_pairs(&common::shared_data("flow/flyingchairs")).unwrap();
    let est = flowloop::heads::Estimator::new(shipped_net(), &dev);
    let mut epe = Vec::new();
    for (name, p) in &chairs {
        let k = PinholeIntrinsics::from_hfov(p.img0.width(), p.img0.height(), 90.0);
        let out = est.estimate_images(&p.img0, &p.img1, &k).unwrap();
        let e = out.flow.epe(&p.flow, None).unwrap();
        eprintln!("FlyingChairs {name}: EPE {e:.3} px");
        epe.push(e);
    }
    assert_eq!(epe.len(), 2);
    assert!(epe[0] < MAX_FC0, "pair 0: {} px", epe[0]);
    assert!(epe[1] < MAX_FC1, "pair 1: {} px", epe[1]);
}

/// The shipped weights as constants (inference: the fused kernels run).
fn shipped_net() -> DualTaskNet {
    DualTaskNet::from_safetensors_bytes(
        flowloop::odometry::TINY_WEIGHTS,
        std::path::Path::new("tiny"),
        None,
        &Device::Cpu,
    )
    .unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn inference_kernels_give_the_training_path_numbers() {
    // The same weights as variables (gradients tracked: composed candle operations) and as
    // constants (the direct lookup and convex-upsampling kernels).
    let dev = Device::Cpu;
    let constant = shipped_net();
    let cfg = constant.config().clone();
    let (tracked, store) = DualTaskNet::init(&cfg, 0, &dev).unwrap();
    let tensors = candle_core::safetensors::load_buffer(flowloop::odometry::TINY_WEIGHTS, &dev)
        .unwrap()
        .into_iter()
        .collect();
    store.assign(&tensors).unwrap();
    let b = batch();
    let (i0, i1) = (images(&b, 0), images(&b, 1));
    let cams: Vec<PinholeIntrinsics> = b.pairs.iter().map(|p| p.intrinsics).collect();
    let intr = constant
        .intrinsics_input(&cams, H as usize, W as usize, &dev)
        .unwrap();
    let a = constant.forward(&i0, &i1, &intr, 4, false).unwrap();
    let t = tracked.forward(&i0, &i1, &intr, 4, false).unwrap();
    let v = |x: &Tensor| x.detach().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let fa = v(&a.flow.final_flow().unwrap().detach());
    let ft = v(&t.flow.final_flow().unwrap().detach());
    let d = max_abs_diff(&fa, &ft);
    let scale = ft.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    assert!(
        d < 1e-3 * scale.max(1.0),
        "flow differs by {d} (max |flow| {scale})"
    );
    assert!(max_abs_diff(&v(&a.pose), &v(&t.pose)) < 1e-4);
}

#[test]
fn streaming_and_sequence_estimates_equal_the_pair_call() {
    let est = flowloop::heads::Estimator::new(shipped_net(), &Device::Cpu);
    let k = camera();
    let frames: Vec<image::RgbImage> = [(0, 0), (3, -2), (7, -3)]
        .iter()
        .map(|&(dx, dy)| shifted_pair(3, dx, dy, (W, H)).1)
        .collect();
    let direct: Vec<_> = frames
        .windows(2)
        .map(|f| est.estimate_images(&f[0], &f[1], &k).unwrap())
        .collect();
    let enc: Vec<_> = frames.iter().map(|f| est.encode(f, &k).unwrap()).collect();
    let input: Vec<(&image::RgbImage, PinholeIntrinsics)> = frames.iter().map(|f| (f, k)).collect();
    for workers in [1, 2, 3] {
        let seq = est.estimate_sequence(&input, workers).unwrap();
        assert_eq!(seq.len(), 2);
        for (i, (s, d)) in seq.iter().zip(&direct).enumerate() {
            let e = est.estimate_encoded(&enc[i], &enc[i + 1]).unwrap();
            // The flow-only pass (no pose and place heads) gives the same flow.
            let flow_only = est.flow_encoded(&enc[i], &enc[i + 1]).unwrap();
            assert_eq!(flow_only.data, e.flow.data, "pair {i}");
            for got in [s, &e] {
                assert!(
                    max_abs_diff(&got.flow.data, &d.flow.data) < 1e-4,
                    "pair {i}"
                );
                assert!(max_abs_diff(&got.descriptor0, &d.descriptor0) < 1e-5);
                let dr =
                    (got.cam0_from_cam1.rotation.inverse() * d.cam0_from_cam1.rotation).angle();
                assert!(
                    dr < 1e-5
                        && (got.cam0_from_cam1.translation - d.cam0_from_cam1.translation).norm()
                            < 1e-5
                );
            }
        }
    }
    assert!(est.estimate_sequence(&input[..1], 2).unwrap().is_empty());
    let other = image::RgbImage::new(W + 8, H);
    let other = est.encode(&other, &camera_of(W + 8, H)).unwrap();
    assert!(est.estimate_encoded(&enc[0], &other).is_err());
    assert!(est.flow_encoded(&enc[0], &other).is_err());
}

#[test]
fn flow_only_pairs_add_to_the_flow_loss_and_not_to_the_pose_loss() {
    let model = small_model();
    let cfg = train_config();
    let plain = batch();
    let mut with = plain.clone();
    let (img0, img1, flow) = shifted_pair(77, 2, 1, (W, H));
    with.flow_pairs
        .push(flowloop::heads::FlowSample { img0, img1, flow });
    let a = Trainer::new(&model, &cfg, &Device::Cpu)
        .unwrap()
        .train_on(&plain)
        .unwrap();
    let b = Trainer::new(&model, &cfg, &Device::Cpu)
        .unwrap()
        .train_on(&with)
        .unwrap();
    // Same parameters before the step: the pose loss sees only the VO pairs.
    assert!((a.pose - b.pose).abs() < 1e-5, "{} vs {}", a.pose, b.pose);
    assert!((a.vpr - b.vpr).abs() < 1e-5);
    // The flow loss is a mean over all pairs' pixels: a third pair with its own flow moves it.
    assert!((a.flow - b.flow).abs() > 1e-3, "{} vs {}", a.flow, b.flow);
    // A flow pair of another size is refused, naming the pair.
    let mut bad = plain.clone();
    let (img0, img1, flow) = shifted_pair(78, 1, 1, (W + 8, H));
    bad.flow_pairs
        .push(flowloop::heads::FlowSample { img0, img1, flow });
    let err = Trainer::new(&model, &cfg, &Device::Cpu)
        .unwrap()
        .train_on(&bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("pair 2"), "{err}");
}

/// The parameters of `tr` by name, as flat vectors.
fn parameter_values(tr: &Trainer) -> Vec<(String, Vec<f32>)> {
    tr.params()
        .vars()
        .into_iter()
        .map(|(n, v)| {
            (
                n,
                v.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            )
        })
        .collect()
}

/// Names of the parameters whose values differ between `a` and `b`.
fn changed(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> Vec<String> {
    a.iter()
        .zip(b)
        .filter(|((_, x), (_, y))| x != y)
        .map(|((n, _), _)| n.clone())
        .collect()
}

#[test]
fn isolated_heads_keep_the_flow_and_the_head_losses_apart() {
    let model = small_model();
    let cfg = TrainConfig {
        isolate_heads: true,
        ..train_config()
    };
    let full = batch();
    // A flow-only step (flow pairs, no VO pair, no place) moves backbone parameters only.
    let flow_only = Batch {
        pairs: Vec::new(),
        flow_pairs: full
            .pairs
            .iter()
            .map(|p| flowloop::heads::FlowSample {
                img0: p.img0.clone(),
                img1: p.img1.clone(),
                flow: p.flow.clone(),
            })
            .collect(),
        places: PlaceBatch::default(),
    };
    let mut tr = Trainer::new(&model, &cfg, &Device::Cpu).unwrap();
    let before = parameter_values(&tr);
    let l = tr.train_on(&flow_only).unwrap();
    assert!(l.flow > 0.0 && l.pose == 0.0 && l.vpr == 0.0, "{l:?}");
    let moved = changed(&before, &parameter_values(&tr));
    let heads: Vec<&String> = moved.iter().filter(|n| n.starts_with("head.")).collect();
    assert!(heads.is_empty(), "a flow-only step changed {heads:?}");
    let n_flow = before
        .iter()
        .filter(|(n, _)| n.starts_with("flow."))
        .count();
    assert!(
        moved.len() * 10 >= n_flow * 9,
        "a flow-only step changed only {} of {n_flow} backbone parameters",
        moved.len()
    );
    // A pose + place step (flow weight 0) moves head parameters only.
    let cfg = TrainConfig {
        weights: [0.0, 1.0, 1.0],
        ..cfg
    };
    let mut tr = Trainer::new(&model, &cfg, &Device::Cpu).unwrap();
    let before = parameter_values(&tr);
    let l = tr.train_on(&full).unwrap();
    assert!(l.pose > 0.0 && l.vpr > 0.0, "{l:?}");
    let moved = changed(&before, &parameter_values(&tr));
    let backbone: Vec<&String> = moved.iter().filter(|n| n.starts_with("flow.")).collect();
    assert!(
        backbone.is_empty(),
        "a pose/place step changed {backbone:?}"
    );
    let n_head = before
        .iter()
        .filter(|(n, _)| n.starts_with("head."))
        .count();
    assert_eq!(moved.len(), n_head, "every head parameter moves: {moved:?}");
    // Without isolation the same step reaches the backbone (the test can fail).
    let cfg = TrainConfig {
        isolate_heads: false,
        ..cfg
    };
    let mut tr = Trainer::new(&model, &cfg, &Device::Cpu).unwrap();
    let before = parameter_values(&tr);
    tr.train_on(&full).unwrap();
    let moved = changed(&before, &parameter_values(&tr));
    assert!(
        moved.iter().any(|n| n.starts_with("flow.encoder")),
        "{moved:?}"
    );
}

#[test]
fn flyingchairs_pairs_are_read_with_their_ground_truth() {
    let pairs =
        flowloop::heads::read_flow_pairs(&common::shared_data("flow/flyingchairs")).unwrap();
    let names: Vec<&str> = pairs.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["0000000", "0000001"]);
    // Mean |flow| of the two pairs as their SOURCE.txt states it: 6.05 and 4.51 px.
    for ((_, p), want) in pairs.iter().zip([6.05, 4.51]) {
        assert_eq!(p.img0.dimensions(), (512, 384));
        assert_eq!(p.img1.dimensions(), (512, 384));
        assert_eq!((p.flow.width, p.flow.height), (512, 384));
        let mean = p
            .flow
            .data
            .chunks_exact(2)
            .map(|f| f64::from(f[0]).hypot(f64::from(f[1])))
            .sum::<f64>()
            / (512.0 * 384.0);
        assert!((mean - want).abs() < 0.01, "mean |flow| {mean} vs {want}");
    }
}

#[test]
fn flow_pairs_of_different_sizes_are_an_error_naming_the_file() {
    let dir = common::tempdir();
    image::RgbImage::new(16, 8)
        .save(dir.path().join("a-img0.png"))
        .unwrap();
    image::RgbImage::new(8, 8)
        .save(dir.path().join("a-img1.png"))
        .unwrap();
    flowloop::formats::write_flo(&dir.path().join("a-gt.flo"), &FlowField::zeros(16, 8)).unwrap();
    let e = flowloop::heads::read_flow_pairs(dir.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("a-img1.png is 8x8"), "{e}");
    std::fs::remove_file(dir.path().join("a-gt.flo")).unwrap();
    std::fs::copy(dir.path().join("a-img0.png"), dir.path().join("a-img1.png")).unwrap();
    let e = flowloop::heads::read_flow_pairs(dir.path())
        .unwrap_err()
        .to_string();
    assert!(e.contains("a-gt.flo"), "{e}");
}

#[test]
fn photo_bank_keeps_the_images_large_enough_at_full_and_half_size() {
    let dir = common::tempdir();
    image::GrayImage::from_pixel(400, 300, image::Luma([90]))
        .save(dir.path().join("big.png"))
        .unwrap();
    image::RgbImage::new(100, 50)
        .save(dir.path().join("small.png"))
        .unwrap();
    let bank = flowloop_train::photo_bank(&[dir.path().to_path_buf()], 150, 120).unwrap();
    let sizes: Vec<(u32, u32)> = bank.iter().map(|i| i.dimensions()).collect();
    assert_eq!(sizes, [(200, 150), (400, 300)]);
    // A grey photograph is grey in all three channels.
    assert_eq!(bank[1].get_pixel(7, 7).0, [90, 90, 90]);
    let e = flowloop_train::photo_bank(&[dir.path().to_path_buf()], 500, 100)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no image is at least 500x100"), "{e}");
    let missing = dir.path().join("missing");
    let e = flowloop_train::photo_bank(&[missing], 10, 10)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing"), "{e}");
}
