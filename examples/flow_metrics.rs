//! Accuracy of a trained dual-task network (default: the shipped `tiny` weights).
//!
//! ```text
//! cargo run --release --example flow_metrics -- [--weights W.safetensors] [--synth-pairs N]
//!     [--kitti-frames N] [--kitti-size WxH] [--threads T]
//! ```
//!
//! Prints, each next to its trivial baseline:
//! - flow EPE on held-out synthetic pairs (worlds never used in training; zero-flow EPE), on
//!   FlyingChairs-style layered pairs textured by those worlds, and on
//!   the two FlyingChairs pairs of `../shared/data/flow/flyingchairs` (zero-flow 6.05 / 4.51 px);
//! - relative-pose rotation error and translation-direction error (degrees) on the held-out
//!   synthetic pairs and on consecutive frames of `../shared/data/kitti/00-first100`, for the
//!   head's regressed motion and for 5-point RANSAC on the predicted flow, with the identity /
//!   straight-ahead motion as the baseline.

use anyhow::{Context, Result, bail};
use candle_core::Device;
use flowloop::formats::{FlowField, read_flo};
use flowloop::geometry::{PinholeIntrinsics, Se3, Vec3};
use flowloop::heads::{DualTaskNet, Estimator, TrainingData};
use flowloop::input::KittiSequence;
use flowloop::odometry::{TINY_WEIGHTS, TwoViewParams, flow_correspondences, relative_pose_5pt};
use flowloop_train::{SynthData, SynthDataConfig};
use std::path::{Path, PathBuf};
use std::time::Instant;

struct Opts {
    weights: Option<PathBuf>,
    synth_pairs: usize,
    kitti_frames: usize,
    kitti_size: Option<(u32, u32)>,
    threads: Option<usize>,
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s.split_once('x').context("expected WxH")?;
    Ok((w.parse()?, h.parse()?))
}

fn opts() -> Result<Opts> {
    let mut o = Opts {
        weights: None,
        synth_pairs: 48,
        kitti_frames: 100,
        kitti_size: Some((640, 192)),
        threads: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut val = || it.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--weights" => o.weights = Some(PathBuf::from(val()?)),
            "--synth-pairs" => o.synth_pairs = val()?.parse()?,
            "--kitti-frames" => o.kitti_frames = val()?.parse()?,
            "--kitti-size" => {
                let v = val()?;
                o.kitti_size = if v == "full" {
                    None
                } else {
                    Some(parse_size(&v)?)
                }
            }
            "--threads" => o.threads = Some(val()?.parse()?),
            _ => bail!("unknown argument {a}"),
        }
    }
    Ok(o)
}

fn data_root() -> PathBuf {
    std::env::var_os("FLOWLOOP_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
}

/// Rotation error and translation-direction error (degrees) of `est` vs `gt` (`cam0_from_cam1`).
fn pose_errors(est: &Se3, gt: &Se3) -> (f64, Option<f64>) {
    let rot = (est.rotation.inverse() * gt.rotation).angle().to_degrees();
    let (a, b) = (est.translation, gt.translation);
    let dir = (a.norm() > 1e-12 && b.norm() > 1e-12).then(|| {
        (a.dot(&b) / (a.norm() * b.norm()))
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    });
    (rot, dir)
}

/// `cam0_from_cam1` from 5-point RANSAC on the flow, if it succeeds.
fn flow_pose(flow: &FlowField, k: &PinholeIntrinsics, seed: u64) -> Option<Se3> {
    let (a, b) = flow_correspondences(flow, 8);
    let p = TwoViewParams {
        threshold_px: 1.0,
        max_iterations: 500,
        min_inliers: 30,
        seed,
        triangulate: false,
    };
    relative_pose_5pt(&a, &b, k, k, &p)
        .ok()
        .map(|tv| tv.cam2_from_cam1.inverse())
}

#[derive(Default)]
struct PoseStats {
    rot: Vec<f64>,
    dir: Vec<f64>,
    failed: usize,
}

impl PoseStats {
    fn add(&mut self, est: Option<&Se3>, gt: &Se3) {
        match est {
            Some(e) => {
                let (r, d) = pose_errors(e, gt);
                self.rot.push(r);
                self.dir.extend(d);
            }
            None => self.failed += 1,
        }
    }
    fn line(&self, name: &str) -> String {
        let stat = |v: &[f64]| {
            if v.is_empty() {
                return "n/a".to_string();
            }
            let mut s = v.to_vec();
            s.sort_by(f64::total_cmp);
            format!(
                "mean {:.3} median {:.3}",
                s.iter().sum::<f64>() / s.len() as f64,
                s[s.len() / 2]
            )
        };
        format!(
            "  {name:28} rotation [{}] deg, translation direction [{}] deg ({} failed)",
            stat(&self.rot),
            stat(&self.dir),
            self.failed
        )
    }
}

fn chairs(est: &Estimator) -> Result<()> {
    let dir = data_root().join("flow/flyingchairs");
    for id in ["0000000", "0000001"] {
        let read = |s: &str| -> Result<image::RgbImage> {
            let p = dir.join(format!("{id}-{s}.ppm"));
            Ok(image::open(&p)
                .with_context(|| format!("{}", p.display()))?
                .to_rgb8())
        };
        let (i0, i1) = (read("img0")?, read("img1")?);
        let gt = read_flo(&dir.join(format!("{id}-gt.flo")))?;
        let (w, h) = i0.dimensions();
        let k = PinholeIntrinsics::from_hfov(w, h, 90.0);
        let t = Instant::now();
        let out = est.estimate_images(&i0, &i1, &k)?;
        let zero = FlowField::zeros(gt.width, gt.height);
        println!(
            "  FlyingChairs {id}: EPE {:.3} px (zero flow {:.3} px), {w}x{h}, {:.2} s",
            out.flow.epe(&gt, None).unwrap_or(f64::NAN),
            zero.epe(&gt, None).unwrap_or(f64::NAN),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn synth(est: &Estimator, n: usize) -> Result<()> {
    let cfg = SynthDataConfig {
        eval_pairs: n,
        ..SynthDataConfig::default()
    };
    println!(
        "held-out synthetic pairs: {n} pairs {}x{} from worlds {:?} (training used {:?})",
        cfg.eval_size[0], cfg.eval_size[1], cfg.eval_worlds, cfg.train_worlds
    );
    let mut data = SynthData::new(cfg)?;
    let pairs = data.eval_pairs()?;
    let (mut epe, mut zepe) = (0.0, 0.0);
    let (mut head, mut flow, mut ident) = Default::default();
    let (head, flow, ident): (&mut PoseStats, &mut PoseStats, &mut PoseStats) =
        (&mut head, &mut flow, &mut ident);
    let t = Instant::now();
    for (i, p) in pairs.iter().enumerate() {
        let out = est.estimate_images(&p.img0, &p.img1, &p.intrinsics)?;
        let valid: Vec<bool> = p
            .flow
            .data
            .chunks_exact(2)
            .map(|uv| uv[0].is_finite() && uv[1].is_finite() && uv[0].abs() < 400.0)
            .collect();
        epe += out.flow.epe(&p.flow, Some(&valid)).unwrap_or(f64::NAN);
        let zero = FlowField::zeros(p.flow.width, p.flow.height);
        zepe += zero.epe(&p.flow, Some(&valid)).unwrap_or(f64::NAN);
        head.add(Some(&out.cam0_from_cam1), &p.cam0_from_cam1);
        flow.add(
            flow_pose(&out.flow, &p.intrinsics, i as u64).as_ref(),
            &p.cam0_from_cam1,
        );
        ident.add(
            Some(&Se3::new(
                flowloop::geometry::so3_exp(&Vec3::zeros()),
                Vec3::new(0.0, 0.0, 1.0),
            )),
            &p.cam0_from_cam1,
        );
    }
    let n = pairs.len().max(1) as f64;
    println!(
        "  flow EPE {:.3} px (zero flow {:.3} px), {:.2} s/pair",
        epe / n,
        zepe / n,
        t.elapsed().as_secs_f64() / n
    );
    println!("{}", head.line("head motion"));
    println!("{}", flow.line("5-point on predicted flow"));
    println!("{}", ident.line("identity, straight ahead"));
    Ok(())
}

/// EPE on FlyingChairs-style layered pairs textured with the held-out worlds.
fn layered(est: &Estimator, n: usize) -> Result<()> {
    use rand::SeedableRng;
    let cfg = SynthDataConfig::default();
    let worlds: Vec<_> = cfg
        .eval_worlds
        .iter()
        .map(|&s| std::sync::Arc::new(flowloop_synth::World::new(s)))
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x1a7e);
    let [w, h] = cfg.eval_size;
    let k = PinholeIntrinsics::from_hfov(w, h, 90.0);
    let (mut epe, mut zepe) = (0.0, 0.0);
    for _ in 0..n {
        let p = flowloop_train::layered_pair(&worlds, &mut rng, w, h).context("layered pair")?;
        let out = est.estimate_images(&p.img0, &p.img1, &k)?;
        epe += out.flow.epe(&p.flow, None).unwrap_or(f64::NAN);
        zepe += FlowField::zeros(p.flow.width, p.flow.height)
            .epe(&p.flow, None)
            .unwrap_or(f64::NAN);
    }
    let nf = n.max(1) as f64;
    println!(
        "held-out layered (FlyingChairs-style) pairs: {n} pairs {w}x{h} textured by worlds {:?}",
        cfg.eval_worlds
    );
    println!(
        "  flow EPE {:.3} px (zero flow {:.3} px)",
        epe / nf,
        zepe / nf
    );
    Ok(())
}

fn kitti(est: &Estimator, frames: usize) -> Result<()> {
    let dir = data_root().join("kitti/00-first100");
    let seq = KittiSequence::open(&dir, 0)?;
    let gt = seq.ground_truth().context("KITTI ground truth")?.to_vec();
    let frames_v: Vec<_> = seq.take(frames).collect::<Result<_, _>>()?;
    let (mut head, mut flow, mut ident) = Default::default();
    let (head, flow, ident): (&mut PoseStats, &mut PoseStats, &mut PoseStats) =
        (&mut head, &mut flow, &mut ident);
    let mut mean_mag = 0.0;
    let t = Instant::now();
    for i in 1..frames_v.len() {
        let (f0, f1) = (&frames_v[i - 1], &frames_v[i]);
        let g = gt[i - 1].inverse() * gt[i];
        let out = est.estimate(f0, f1)?;
        let d = &out.flow.data;
        mean_mag += d
            .chunks_exact(2)
            .map(|uv| f64::from(uv[0].hypot(uv[1])))
            .sum::<f64>()
            / (d.len() / 2).max(1) as f64;
        head.add(Some(&out.cam0_from_cam1), &g);
        flow.add(flow_pose(&out.flow, &f0.intrinsics, i as u64).as_ref(), &g);
        ident.add(
            Some(&Se3::new(
                flowloop::geometry::so3_exp(&Vec3::zeros()),
                Vec3::new(0.0, 0.0, 1.0),
            )),
            &g,
        );
    }
    let n = frames_v.len().saturating_sub(1).max(1) as f64;
    println!(
        "KITTI 00 frames 0..{} ({} consecutive pairs), {:.2} s/pair, mean predicted |flow| {:.2} px",
        frames_v.len(),
        n,
        t.elapsed().as_secs_f64() / n,
        mean_mag / n
    );
    println!("{}", head.line("head motion"));
    println!("{}", flow.line("5-point on predicted flow"));
    println!("{}", ident.line("identity, straight ahead"));
    Ok(())
}

fn main() -> Result<()> {
    let o = opts()?;
    let dev = Device::Cpu;
    let net = match &o.weights {
        Some(p) => DualTaskNet::load(p, None, &dev)?,
        None => DualTaskNet::from_safetensors_bytes(
            TINY_WEIGHTS,
            Path::new("<embedded tiny>"),
            None,
            &dev,
        )?,
    };
    println!(
        "weights: {}",
        o.weights
            .as_deref()
            .map_or("embedded weights/tiny.safetensors".into(), |p| p
                .display()
                .to_string())
    );
    let mut est = Estimator::new(net.clone(), &dev);
    if let Some(t) = o.threads {
        est = est.with_threads(t)?;
    }
    synth(&est, o.synth_pairs)?;
    layered(&est, o.synth_pairs)?;
    println!("FlyingChairs (full resolution 512x384, padded):");
    chairs(&est)?;
    let mut kest = Estimator::new(net, &dev);
    if let Some((w, h)) = o.kitti_size {
        println!("KITTI input resized to {w}x{h}");
        kest = kest.with_input_size(w, h)?;
    }
    if let Some(t) = o.threads {
        kest = kest.with_threads(t)?;
    }
    kitti(&kest, o.kitti_frames)
}
