//! `flowloop run`: the streaming pipeline on a dataset.

use anyhow::{Context, Result};
use flowloop::eval;
use flowloop::formats::PoseFormat;
use flowloop::input::{
    FrameSource, ImageFolder, KITTI_CAMERA_HEIGHT, KittiSequence, TartanAirSequence,
};
use flowloop::output::{TrajectoryObserver, TrajectoryObserverHandle};
use flowloop::pipeline::{
    LoopClosureKind, OdometryKind, ReadAhead, SlamBuilder, SlamConfig, evaluate_run,
};
use flowloop_synth::{Condition, SynthConfig, SynthSequence, TrajectoryKind};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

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
    /// `tiny` network's flow guiding the geometric backend's tracks; `[learned]` in --config
    /// sets its input size, weights and pose source: `guided_tracks`, `flow_essential` or `head`).
    #[arg(long)]
    odometry: Option<OdometryKind>,
    /// Loop closure: the retrieval descriptor, `student` (the distilled recognizer of
    /// weights/vpr/student.safetensors, compiled in; the default), `raw` (thumbnails),
    /// `student+raw` (the two fused, equal weights) or `triple` (the tiny network's MixVPR head),
    /// each verified by ORB + 5-point + Sim(3); or `none`.
    #[arg(long)]
    loop_closure: Option<LoopClosureKind>,
    /// KITTI camera (0-3).
    #[arg(long, default_value_t = 0)]
    camera: usize,
    /// Height of the camera above a flat road, metres: the geometric backend measures every
    /// keyframe step's length from the road's image motion, so the trajectory is metric and
    /// its scale does not drift (`[geometric] camera_height`; 0 turns it off). Default for
    /// `kitti`: 1.65 m (KITTI's car), unless --config sets a height; for the other sources:
    /// none.
    #[arg(long, allow_negative_numbers = true)]
    camera_height: Option<f64>,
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
    /// Camera trajectory: loop, figure8, fast, drive or stopgo (drive with stops).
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
                (Some(path), _) => {
                    flowloop::formats::create_parent_dirs(path)?;
                    RerunSink::File(path.clone())
                }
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
        SourceKind::Mcap => {
            anyhow::bail!("reading MCAP bags needs flowloop built with the `mcap` feature")
        }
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

/// SIGINT / SIGTERM: the first one asks the run to stop after the current frame (the outputs
/// are then finished as on a normal end); a second one ends the process at once.
fn stop_on_signals() -> Result<Arc<AtomicUsize>> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let stop = Arc::new(AtomicUsize::new(0));
    for sig in [SIGINT, SIGTERM] {
        let armed = Arc::new(std::sync::atomic::AtomicBool::new(false));
        signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, armed.clone())
            .context("installing the signal handler")?;
        signal_hook::flag::register(sig, armed).context("installing the signal handler")?;
        signal_hook::flag::register_usize(sig, stop.clone(), sig as usize)
            .context("installing the signal handler")?;
    }
    Ok(stop)
}

fn rmse(e: &eval::Evaluation) -> f64 {
    match &e.result {
        eval::MetricResult::Errors(s) => s.stats.rmse,
        _ => f64::NAN,
    }
}

/// Runs `flowloop run`.
pub fn run(a: Args) -> Result<()> {
    // Every output file's folder is created, so `--out out/run.txt` works in a fresh clone.
    for path in [&a.out, &a.rrd, &a.g2o, &a.mcap_out].into_iter().flatten() {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the folder of {}", path.display()))?;
        }
    }
    let mut config: SlamConfig = match &a.config {
        Some(p) => SlamConfig::from_toml_file(p)?,
        None => SlamConfig::default(),
    };
    if let Some(o) = a.odometry {
        config.odometry = o;
    }
    if let Some(l) = a.loop_closure {
        config.loop_closure = l;
    }
    config.ground_truth_scale |= a.gt_scale;
    if let Some(h) = a.camera_height {
        if !flowloop::odometry::GeometricConfig::is_camera_height(h) {
            anyhow::bail!("--camera-height {h}: a height in metres >= 0 is needed");
        }
        config.geometric.camera_height = Some(h);
    } else if matches!(a.source, SourceKind::Kitti) && config.geometric.camera_height.is_none() {
        config.geometric.camera_height = Some(KITTI_CAMERA_HEIGHT);
    }
    let source = open_source(&a)?;
    let total = source
        .len_hint()
        .map(|n| a.max_frames.map_or(n, |m| m.min(n)));
    let mut builder = SlamBuilder::new(config);
    // The trajectory is written as the run goes (a line per frame) and rewritten with the
    // corrected poses at the end, so that an interrupted run keeps what it processed.
    let trajectory_out = match &a.out {
        Some(path) => {
            let (observer, handle) = TrajectoryObserver::create(path, a.format)?;
            builder = builder.observer(Box::new(observer));
            Some(handle)
        }
        None => None,
    };
    let mcap_out = match &a.mcap_out {
        #[cfg(feature = "mcap")]
        Some(path) => {
            let (observer, handle) =
                flowloop::output::McapObserver::create(path, Default::default())?;
            builder = builder.observer(Box::new(observer));
            Some(handle)
        }
        #[cfg(not(feature = "mcap"))]
        Some(_) => anyhow::bail!("--mcap-out needs flowloop built with the `mcap` feature"),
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
    let loop_closing_thread = slam.config().loop_closing_thread;
    let stop = stop_on_signals()?;
    let bar = ProgressBar::new(total.unwrap_or(0) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = std::time::Instant::now();
    let mut failure = None;
    let mut signal = 0;
    // The source is read (decoded) on a thread of its own, and announced up to `lookahead`
    // frames ahead, which the odometry starts on while it tracks the current frame (the same
    // results, sooner). A read error is handed out after the frames read before it, which are
    // processed first.
    let mut frames = ReadAhead::in_background(source.take(a.max_frames.unwrap_or(usize::MAX)))
        .context("cannot start the reader thread")?;
    while let Some(frame) = frames.next_frame(&mut slam) {
        signal = stop.load(Ordering::Relaxed);
        if signal != 0 {
            break;
        }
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
    // The last keyframe's loop closing, which runs in the background.
    if let Err(e) = slam.flush()
        && failure.is_none()
    {
        failure = Some(e.into());
    }
    if signal == 0 {
        signal = stop.load(Ordering::Relaxed);
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    // What was processed is written even if a frame failed or the run was interrupted.
    let result = slam.finish();
    let recorded = recording.map(recording::Recording::finish).transpose();
    let written = trajectory_out
        .map(TrajectoryObserverHandle::finish)
        .transpose();
    if let Some(path) = &a.g2o {
        flowloop::pipeline::write_graph_g2o(path, &result)?;
    }
    #[cfg(feature = "mcap")]
    let mcap_finished = mcap_out
        .map(flowloop::output::McapObserverHandle::finish)
        .transpose();
    #[cfg(not(feature = "mcap"))]
    let mcap_finished: Result<Option<()>> = Ok(mcap_out);
    let n = result.trajectory.len();
    let odometry_warning = result.odometry_warning();
    if let Some(w) = &odometry_warning {
        eprintln!("warning: {w}");
    }
    // An evaluation that cannot be computed is reported, and the outputs are kept.
    let evals = if a.eval {
        evaluate_run(&result).unwrap_or_else(|e| {
            eprintln!("warning: --eval: {e}");
            None
        })
    } else {
        None
    };
    if a.json {
        let mut j = serde_json::json!({
            "frames": n,
            "keyframes": result.keyframes.len(),
            "loop_closures": result.loop_closures.len(),
            "rejected_edges": result.rejected_edges,
            "loops": result
                .loop_closures
                .iter()
                .map(|l| serde_json::json!({
                    "query": l.query,
                    "matched": l.matched,
                    "score": l.score,
                    "inliers": l.inliers,
                    "scale": l.matched_from_query.scale,
                }))
                .collect::<Vec<_>>(),
            "rejected_candidates": result
                .rejected_candidates
                .iter()
                .map(|c| serde_json::json!({
                    "query": c.query,
                    "matched": c.matched,
                    "score": c.score,
                    "stage": c.reason.stage(),
                    "reason": c.reason.to_string(),
                }))
                .collect::<Vec<_>>(),
            "odometry_held_frames": result.odometry_held,
            "odometry_lost_frames": result.odometry_lost,
            "seconds": seconds,
            "frames_per_second": n as f64 / seconds.max(1e-9),
        });
        if !result.odometry_stage_ms.is_empty() {
            j["odometry_ms_per_frame"] = result
                .odometry_stage_ms
                .iter()
                .map(|(k, v)| (k.to_string(), (v / n.max(1) as f64).into()))
                .collect::<serde_json::Map<_, _>>()
                .into();
        }
        for (key, v) in [
            ("place_ms_per_keyframe", &result.place_ms),
            ("graph_ms_per_optimization", &result.graph_ms),
            ("pipeline_ms_per_frame", &result.frame_ms),
        ] {
            if let Some((median, max)) = median_max(v) {
                j[key] = serde_json::json!({"count": v.len(), "median": median, "max": max});
            }
        }
        if let Some(w) = &odometry_warning {
            j["warning"] = w.clone().into();
        }
        if signal != 0 {
            j["interrupted_by_signal"] = signal.into();
        }
        if let Some(ev) = &evals {
            match &ev.sim3_failure {
                None => {
                    j["ape_sim3_odometry"] = eval::report::json(&ev.odometry);
                    j["ape_sim3"] = eval::report::json(&ev.corrected);
                }
                Some(why) => {
                    j["sim3_alignment_failed"] = why.clone().into();
                    j["ape_unaligned_odometry"] = eval::report::json(&ev.odometry);
                    j["ape_unaligned"] = eval::report::json(&ev.corrected);
                }
            }
            j["loop_evaluation"] = serde_json::to_value(&ev.loops)?;
        }
        if let Some(gt) = &result.ground_truth {
            j["ground_truth_length_m"] = gt.path_length().into();
        }
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "{n} frames in {seconds:.2} s ({:.1} frames/s), {} keyframes, {} loop closures",
            n as f64 / seconds.max(1e-9),
            result.keyframes.len(),
            result.loop_closures.len()
        );
        if !result.odometry_stage_ms.is_empty() {
            let stages: Vec<String> = result
                .odometry_stage_ms
                .iter()
                .map(|(k, v)| format!("{k} {:.1}", v / n.max(1) as f64))
                .collect();
            println!("odometry, ms per frame: {}", stages.join(", "));
        }
        if let Some((median, max)) = median_max(&result.place_ms) {
            println!(
                "loop closer, ms per keyframe (descriptor, ORB, retrieval, verification): median \
                 {median:.1}, max {max:.1}"
            );
        }
        if let Some((median, max)) = median_max(&result.graph_ms) {
            println!(
                "pose graph, ms per optimisation ({}): median {median:.1}, max {max:.1}",
                result.graph_ms.len()
            );
        }
        if let Some((median, max)) = median_max(&result.frame_ms) {
            println!(
                "pipeline latency, ms per frame (Slam::process, loop closing {}): median \
                 {median:.1}, max {max:.1}",
                match loop_closing_thread {
                    flowloop::pipeline::LoopClosingThread::Background => "in the background",
                    flowloop::pipeline::LoopClosingThread::Caller => "inline",
                }
            );
        }
        if result.odometry_lost + result.odometry_held > 0 {
            println!(
                "odometry: tracking lost on {} frames (motion predicted, restarted there), pose \
                 held on {} (no motion measured)",
                result.odometry_lost, result.odometry_held
            );
        }
        match &evals {
            Some(ev) if ev.sim3_failure.is_none() => println!(
                "Sim(3) ATE: odometry only {:.4} m, after loop closure {:.4} m ({} poses)",
                rmse(&ev.odometry),
                rmse(&ev.corrected),
                n
            ),
            Some(ev) => println!(
                "Sim(3) alignment not possible ({}); unaligned ATE: odometry only {:.4} m, after \
                 loop closure {:.4} m ({} poses)",
                ev.sim3_failure.as_deref().unwrap_or_default(),
                rmse(&ev.odometry),
                rmse(&ev.corrected),
                n
            ),
            None if a.eval => println!("no ground truth to evaluate against"),
            None => {}
        }
        if let Some(summary) = result.rejection_summary() {
            println!("{summary}");
        }
        if let Some(ev) = &evals {
            println!("{}", ev.loops);
        }
        if let (Some(out), Ok(_)) = (&a.out, &written) {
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
    if let Some(e) = failure {
        return Err(e.context(format!("stopped after {n} frames")));
    }
    written?;
    mcap_finished?;
    recorded?;
    if signal != 0 {
        eprintln!("interrupted by signal {signal} after {n} frames; the outputs are complete");
        std::process::exit(128 + signal as i32);
    }
    Ok(())
}

/// Median and maximum of `v` (`None` when empty).
fn median_max(v: &[f64]) -> Option<(f64, f64)> {
    use flowloop::place_recognition::LoopReport;
    (!v.is_empty()).then(|| (LoopReport::median(v), LoopReport::max(v)))
}
