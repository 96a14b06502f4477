//! `flowloop run`: the streaming pipeline on a dataset.

use anyhow::{Context, Result, bail};
use flowloop::eval;
use flowloop::formats::{PoseFormat, write_kitti_poses, write_tum};
use flowloop::input::{FrameSource, ImageFolder, KittiSequence, TartanAirSequence};
use flowloop::pipeline::{LoopClosureKind, OdometryKind, SlamBuilder, SlamConfig, SlamResult};
use flowloop::synth::{Condition, SynthConfig, SynthSequence, TrajectoryKind};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

/// Kinds of input.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum SourceKind {
    /// KITTI odometry sequence folder (calib.txt, times.txt, image_N/).
    Kitti,
    /// TartanAir folder (image_left/, pose_left.txt).
    Tartanair,
    /// Folder of images with --calib and optional --gt (TUM).
    Folder,
    /// A synthetic sequence rendered on the fly (no disk round trip); PATH is not needed.
    Synth,
    /// A ROS 2 / Foxglove MCAP bag (choose the image topic with --topic).
    Mcap,
}

/// Arguments of `flowloop run`.
#[derive(clap::Args)]
pub struct Args {
    /// Input kind.
    #[arg(value_enum)]
    source: SourceKind,
    /// Input path (not used by `synth`).
    path: Option<PathBuf>,
    /// Pipeline configuration (TOML).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Odometry backend: `geometric` (FAST + LK + 5-point, the default) or `learned` (the shipped
    /// `tiny` network; `[learned]` in --config sets its input size, weights and pose source).
    #[arg(long)]
    odometry: Option<OdometryKind>,
    /// Loop closure: `raw` (thumbnail retrieval + ORB/5-point/Sim(3) verification) or `none`.
    #[arg(long)]
    loop_closure: Option<LoopClosureKind>,
    /// KITTI camera (0-3).
    #[arg(long, default_value_t = 0)]
    camera: usize,
    /// Calibration file for `folder` (fx fy cx cy [k1 k2 p1 p2 [k3]]).
    #[arg(long)]
    calib: Option<PathBuf>,
    /// TUM ground truth for `folder`.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// Process at most this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Scale odometry steps by ground truth (evaluation of rotation/direction only).
    #[arg(long)]
    gt_scale: bool,
    /// Output trajectory file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Output trajectory format.
    #[arg(long, default_value = "kitti")]
    format: PoseFormat,
    /// Write the final keyframe graph as g2o (SE(3) projection of the Sim(3) graph).
    #[arg(long, value_name = "FILE")]
    g2o: Option<PathBuf>,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
    /// Image topic of an MCAP bag (default: the first image topic).
    #[arg(long)]
    topic: Option<String>,
    /// Also write the estimated poses and loop closures as an MCAP bag (ROS 2 PoseStamped).
    #[arg(long, value_name = "FILE")]
    mcap_out: Option<PathBuf>,
    /// Evaluate against the ground truth the frames carry: Sim(3)-aligned APE of the odometry-only
    /// and the loop-corrected trajectories.
    #[arg(long)]
    eval: bool,
    /// The synthetic sequence for `synth`.
    #[command(flatten)]
    synth: SynthArgs,
    /// Save a Rerun recording of the run to this `.rrd` file (open it with `rerun FILE`).
    #[arg(long, value_name = "FILE", conflicts_with = "connect")]
    rrd: Option<PathBuf>,
    /// Stream the run to a Rerun viewer at URL (default rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1)]
    connect: Option<Option<String>>,
    /// Rerun recording: log the camera image (with its tracks and flow) every N frames; 0 logs
    /// no images.
    #[arg(long, value_name = "N", default_value_t = flowloop_rerun_defaults::IMAGES_EVERY)]
    rrd_images_every: usize,
    /// Rerun recording: longest side of the logged images, pixels (0: full size).
    #[arg(long, value_name = "PX", default_value_t = flowloop_rerun_defaults::IMAGE_SIDE)]
    rrd_image_side: u32,
    /// Rerun recording: JPEG quality of the logged images (1-100).
    #[arg(long, value_name = "Q", default_value_t = flowloop_rerun_defaults::JPEG_QUALITY,
          value_parser = clap::value_parser!(u8).range(1..=100))]
    rrd_jpeg_quality: u8,
}

/// Defaults of the recording flags (those of `flowloop::viz::RerunOptions`).
mod flowloop_rerun_defaults {
    /// Images every 2 frames.
    pub const IMAGES_EVERY: usize = 2;
    /// 320 pixels on the longer side.
    pub const IMAGE_SIDE: u32 = 320;
    /// JPEG quality 75.
    pub const JPEG_QUALITY: u8 = 75;
}

/// Options of the `synth` source.
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Camera trajectory: loop, figure8, fast or drive.
    #[arg(long, default_value = "loop")]
    trajectory: TrajectoryKind,
    /// Number of frames.
    #[arg(long, default_value_t = 300)]
    frames: usize,
    /// Appearance: day, dusk, night or winter.
    #[arg(long, default_value = "day")]
    condition: Condition,
    /// Image width.
    #[arg(long, default_value_t = 640)]
    width: u32,
    /// Image height.
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Seed of the world and route.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Laps of the trajectory (each --frames long; later laps revisit the first one's places).
    #[arg(long, default_value_t = 1)]
    laps: usize,
}

/// The Rerun recording `--rrd` / `--connect` ask for.
#[cfg(feature = "rerun")]
mod recording {
    use super::Args;
    use anyhow::Result;
    use flowloop::pipeline::Observer;
    use flowloop::viz::{DEFAULT_CONNECT_URL, RerunHandle, RerunObserver, RerunOptions, RerunSink};

    /// An open recording.
    pub struct Recording(RerunHandle);

    impl Recording {
        /// The observer to attach and the recording, if the arguments ask for one.
        pub fn open(a: &Args) -> Result<Option<(Box<dyn Observer>, Self)>> {
            let sink = match (&a.rrd, &a.connect) {
                (Some(path), _) => RerunSink::File(path.clone()),
                (None, Some(url)) => RerunSink::Connect(
                    url.clone()
                        .unwrap_or_else(|| DEFAULT_CONNECT_URL.to_string()),
                ),
                (None, None) => return Ok(None),
            };
            let opts = RerunOptions {
                recording_name: Some(
                    a.path
                        .as_ref()
                        .map_or_else(|| "synth".to_string(), |p| p.display().to_string()),
                ),
                images_every: a.rrd_images_every,
                max_image_side: a.rrd_image_side,
                jpeg_quality: Some(a.rrd_jpeg_quality),
                ..RerunOptions::default()
            };
            let (observer, handle) = RerunObserver::new(sink, opts)?;
            Ok(Some((Box::new(observer), Self(handle))))
        }

        /// Flushes and closes it.
        pub fn finish(self) -> Result<()> {
            Ok(self.0.finish()?)
        }
    }
}

#[cfg(not(feature = "rerun"))]
mod recording {
    use super::Args;
    use anyhow::{Result, bail};
    use flowloop::pipeline::Observer;

    /// No recordings without the `rerun` feature.
    pub enum Recording {}

    impl Recording {
        /// Refuses `--rrd` / `--connect`.
        pub fn open(a: &Args) -> Result<Option<(Box<dyn Observer>, Self)>> {
            if a.rrd.is_some() || a.connect.is_some() {
                bail!("--rrd and --connect need flowloop built with the `rerun` feature");
            }
            Ok(None)
        }

        /// Nothing to finish.
        pub fn finish(self) -> Result<()> {
            match self {}
        }
    }
}

fn open_source(a: &Args) -> Result<Box<dyn FrameSource>> {
    let path = || {
        a.path
            .as_deref()
            .with_context(|| format!("{:?} needs an input PATH", a.source))
    };
    Ok(match a.source {
        SourceKind::Kitti => Box::new(KittiSequence::open(path()?, a.camera)?),
        SourceKind::Tartanair => Box::new(TartanAirSequence::open(path()?)?),
        SourceKind::Folder => {
            let calib = a.calib.as_ref().context("`folder` needs --calib FILE")?;
            Box::new(ImageFolder::open(path()?, calib, a.gt.as_deref())?)
        }
        #[cfg(feature = "mcap")]
        SourceKind::Mcap => Box::new(flowloop::input::McapSource::open(
            path()?,
            a.topic.as_deref(),
        )?),
        #[cfg(not(feature = "mcap"))]
        SourceKind::Mcap => bail!("reading MCAP bags needs flowloop built with the `mcap` feature"),
        SourceKind::Synth => {
            let s = &a.synth;
            let config = SynthConfig {
                trajectory: s.trajectory,
                frames: s.frames,
                condition: s.condition,
                width: s.width,
                height: s.height,
                seed: s.seed,
                ..SynthConfig::default()
            };
            Box::new(SynthSequence::laps(&config, s.laps)?)
        }
    })
}

fn write_trajectory(path: &std::path::Path, format: PoseFormat, r: &SlamResult) -> Result<()> {
    match format {
        PoseFormat::Kitti => write_kitti_poses(path, r.trajectory.poses())?,
        PoseFormat::Tum => write_tum(path, &r.trajectory)?,
        PoseFormat::TartanAir => {
            flowloop::formats::write_tartanair_poses(path, r.trajectory.poses())?
        }
        PoseFormat::Euroc => {
            bail!("EuRoC is an input-only format here: write kitti, tum or tartanair")
        }
    }
    Ok(())
}

/// Sim(3)-aligned APE of the odometry-only and the corrected trajectories, when ground truth
/// exists.
fn evaluate(r: &SlamResult) -> Result<Option<(eval::Evaluation, eval::Evaluation)>> {
    let Some(gt) = &r.ground_truth else {
        return Ok(None);
    };
    if gt.len() < 3 {
        return Ok(None);
    }
    let cfg = eval::EvalConfig {
        alignment: eval::Alignment::Sim3,
        ..eval::EvalConfig::default()
    };
    let odo = eval::evaluate_trajectories(gt, &r.odometry_trajectory, &cfg)?;
    let cor = eval::evaluate_trajectories(gt, &r.trajectory, &cfg)?;
    Ok(Some((odo, cor)))
}

fn rmse(e: &eval::Evaluation) -> f64 {
    match &e.result {
        eval::MetricResult::Errors(s) => s.stats.rmse,
        _ => f64::NAN,
    }
}

/// Runs `flowloop run`.
pub fn run(a: Args) -> Result<()> {
    let mut config: SlamConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
            toml::from_str(&text)
                .with_context(|| format!("{}: invalid configuration", p.display()))?
        }
        None => SlamConfig::default(),
    };
    if let Some(o) = a.odometry {
        config.odometry = o;
    }
    if let Some(l) = a.loop_closure {
        config.loop_closure = l;
    }
    config.ground_truth_scale |= a.gt_scale;
    let source = open_source(&a)?;
    let total = source
        .len_hint()
        .map(|n| a.max_frames.map_or(n, |m| m.min(n)));
    let mut builder = SlamBuilder::new(config);
    let mcap_out = match &a.mcap_out {
        #[cfg(feature = "mcap")]
        Some(path) => {
            let (observer, handle) =
                flowloop::output::McapObserver::create(path, Default::default())?;
            builder = builder.observer(Box::new(observer));
            Some(handle)
        }
        #[cfg(not(feature = "mcap"))]
        Some(_) => bail!("--mcap-out needs flowloop built with the `mcap` feature"),
        None => None,
    };
    let recording = match recording::Recording::open(&a)? {
        Some((observer, recording)) => {
            builder = builder.observer(observer);
            Some(recording)
        }
        None => None,
    };
    let mut slam = builder.build()?;
    let bar = ProgressBar::new(total.unwrap_or(0) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = std::time::Instant::now();
    let mut failure = None;
    for frame in source.take(a.max_frames.unwrap_or(usize::MAX)) {
        let step = frame
            .map_err(anyhow::Error::from)
            .and_then(|f| Ok(slam.process(&f)?));
        match step {
            Ok(_) => {
                bar.inc(1);
                bar.set_message(format!(
                    "keyframes {} loops {}",
                    slam.keyframe_count(),
                    slam.loop_closures().len()
                ));
            }
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let result = slam.finish();
    let recorded = recording.map(recording::Recording::finish).transpose();
    // What was processed is written even if a frame failed.
    if let Some(out) = &a.out {
        write_trajectory(out, a.format, &result)?;
    }
    if let Some(path) = &a.g2o {
        flowloop::pipeline::write_graph_g2o(path, &result)?;
    }
    let n = result.trajectory.len();
    let evals = if a.eval { evaluate(&result)? } else { None };
    if a.json {
        let mut j = serde_json::json!({
            "frames": n,
            "keyframes": result.keyframes.len(),
            "loop_closures": result.loop_closures.len(),
            "rejected_edges": result.rejected_edges,
            "seconds": seconds,
            "frames_per_second": n as f64 / seconds.max(1e-9),
        });
        if let Some((odo, cor)) = &evals {
            j["ape_sim3_odometry"] = eval::report::json(odo);
            j["ape_sim3"] = eval::report::json(cor);
        }
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "{n} frames in {seconds:.2} s ({:.1} frames/s), {} keyframes, {} loop closures",
            n as f64 / seconds.max(1e-9),
            result.keyframes.len(),
            result.loop_closures.len()
        );
        if let Some((odo, cor)) = &evals {
            println!(
                "Sim(3) ATE: odometry only {:.4} m, after loop closure {:.4} m ({} poses)",
                rmse(odo),
                rmse(cor),
                n
            );
        } else if a.eval {
            println!("no ground truth to evaluate against");
        }
        if let Some(out) = &a.out {
            println!("trajectory written to {}", out.display());
        }
        if let Some(path) = &a.g2o {
            println!("keyframe graph written to {}", path.display());
        }
        if let (Some(rrd), Ok(_)) = (&a.rrd, &recorded) {
            println!(
                "recording written to {} (open it with `rerun {}`)",
                rrd.display(),
                rrd.display()
            );
        }
    }
    #[cfg(feature = "mcap")]
    if let Some(handle) = mcap_out {
        handle.finish()?;
    }
    #[cfg(not(feature = "mcap"))]
    let _: Option<()> = mcap_out;
    if let Some(e) = failure {
        return Err(e.context(format!("stopped after {n} frames")));
    }
    recorded?;
    Ok(())
}
