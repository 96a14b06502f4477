//! A training monitor that runs the whole pipeline: paper A's large-displacement case (the
//! synthetic `fast` route) with a weight file as the flow prior of the learned odometry.
//!
//! Held-out flow EPE and the FlyingChairs pairs can improve while the route gets worse: a phase
//! that lowered the held-out VO EPE from 0.33x to 0.21x of zero flow took the route from 1.70 m
//! to 18.15 m (`weights/train/README.md`). And one route is one sample: the shipped weights give
//! 5.59 m on world seed 1, and 1.70 or 13.62 m on seed 0 depending on the CPU's matrix kernels
//! (AVX2 or AVX-512), a chaotic chain. So the monitor runs several seeds.

use flowloop::eval::MetricResult;
use flowloop::input::InputError;
use flowloop::odometry::{LearnedConfig, PoseSource};
use flowloop::pipeline::{
    LoopClosureKind, OdometryKind, PipelineError, ReadAhead, SlamBuilder, SlamConfig, evaluate_run,
};
use flowloop_synth::{SynthConfig, SynthError, SynthSequence, TrajectoryKind};
use std::path::Path;

/// Why a route could not be run or scored.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    /// The route could not be rendered.
    #[error("route: {0}")]
    Synth(#[from] SynthError),
    /// A frame of the route could not be read.
    #[error("route frame: {0}")]
    Input(#[from] InputError),
    /// The pipeline (or the weights it loads) failed.
    #[error("pipeline: {0}")]
    Pipeline(#[from] PipelineError),
    /// The run could not be scored against its ground truth.
    #[error("evaluation: {0}")]
    Eval(String),
}

/// Synthetic routes run with the learned odometry ([`PoseSource::GuidedTracks`]) and true step
/// lengths, without loop closure, scored by the Sim(3) ATE of the odometry.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteMonitor {
    /// The route (its `seed` is replaced by each of [`Self::seeds`]).
    pub route: SynthConfig,
    /// World and route seeds, one run each.
    pub seeds: Vec<u64>,
    /// Network input size `[w, h]`.
    pub input_size: [u32; 2],
}

impl RouteMonitor {
    /// README's large-displacement case: the `fast` route, 150 frames at 320x240, the network
    /// at 160x120, on world seeds `seeds`.
    pub fn fast(seeds: Vec<u64>) -> Self {
        Self {
            route: SynthConfig {
                trajectory: TrajectoryKind::Fast,
                frames: 150,
                width: 320,
                height: 240,
                ..SynthConfig::default()
            },
            seeds,
            input_size: [160, 120],
        }
    }

    /// The pipeline configuration for the weight file `weights`.
    pub fn slam_config(&self, weights: &Path) -> SlamConfig {
        SlamConfig {
            odometry: OdometryKind::Learned,
            loop_closure: LoopClosureKind::None,
            ground_truth_scale: true,
            learned: LearnedConfig {
                weights: Some(weights.to_path_buf()),
                input_size: Some(self.input_size),
                pose_source: PoseSource::GuidedTracks,
                ..LearnedConfig::default()
            },
            ..SlamConfig::default()
        }
    }

    /// Runs every seed with `weights` as the flow prior.
    ///
    /// # Errors
    /// [`MonitorError`] if a route cannot be rendered, the weights do not load, or a run has no
    /// Sim(3) ATE.
    pub fn evaluate(&self, weights: &Path) -> Result<Vec<RouteReport>, MonitorError> {
        self.seeds
            .iter()
            .map(|&seed| {
                let route = SynthConfig {
                    seed,
                    ..self.route.clone()
                };
                let mut slam = SlamBuilder::new(self.slam_config(weights)).build()?;
                let mut frames = ReadAhead::new(SynthSequence::new(&route)?);
                while let Some(frame) = frames.next_frame(&mut slam) {
                    slam.process(&frame?)?;
                }
                let result = slam.finish();
                let path_m = result
                    .ground_truth
                    .as_ref()
                    .map_or(f64::NAN, |gt| gt.path_length());
                let eval = evaluate_run(&result)
                    .map_err(|e| MonitorError::Eval(e.to_string()))?
                    .ok_or_else(|| MonitorError::Eval("the route has no ground truth".into()))?;
                if let Some(why) = eval.sim3_failure {
                    return Err(MonitorError::Eval(format!("no Sim(3) alignment: {why}")));
                }
                let MetricResult::Errors(errors) = &eval.odometry.result else {
                    return Err(MonitorError::Eval("no position errors".into()));
                };
                Ok(RouteReport {
                    seed,
                    ate_m: errors.stats.rmse,
                    path_m,
                    frames: result.trajectory.len(),
                    odometry_lost: result.odometry_lost,
                })
            })
            .collect()
    }
}

/// One route of a [`RouteMonitor`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RouteReport {
    /// World and route seed.
    pub seed: u64,
    /// Sim(3) ATE (RMSE) of the odometry, metres.
    pub ate_m: f64,
    /// Length of the true path, metres.
    pub path_m: f64,
    /// Frames run.
    pub frames: usize,
    /// Frames on which the odometry lost the tracking and predicted the motion.
    pub odometry_lost: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_weights_fly_the_fast_route_well_below_the_geometric_drift() {
        // README: route seed 3 gives 2.09 m with the shipped `tiny` weights on the 450 m route
        // (0.5 %), the geometric backend 28.68 m. The bound is 2 % of the path: well above the
        // learned run's spread across machines and float paths, well below the geometric
        // backend's 6.4 %. (Seed 0 is not used: its chain is chaotic, 1.70 m with candle's AVX2
        // kernels and 13.62 m with its AVX-512 ones, the same weights and code.)
        let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/tiny.safetensors");
        let r = RouteMonitor::fast(vec![3]).evaluate(&weights).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!((r[0].seed, r[0].frames), (3, 150));
        assert!(r[0].path_m > 400.0 && r[0].path_m < 500.0, "{r:?}");
        assert!(r[0].ate_m < 0.02 * r[0].path_m, "{r:?}");
    }

    #[test]
    fn weights_that_do_not_load_are_an_error_naming_the_file() {
        let e = RouteMonitor::fast(vec![0])
            .evaluate(Path::new("/nonexistent/route-weights.safetensors"))
            .unwrap_err();
        assert!(e.to_string().contains("route-weights.safetensors"), "{e}");
    }
}
