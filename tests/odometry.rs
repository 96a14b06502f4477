//! Geometric odometry against KITTI ground truth (../shared/data), and with a flow prior on
//! the synthetic `fast` route.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::shared_data;
use flowloop::geometry::Se3;
use flowloop::input::KittiSequence;
use flowloop::odometry::{GeometricConfig, GeometricOdometry, Odometry, ScaleSource};

/// What [`run_counted`] counted: measured steps, new references, road measurements.
struct Counts {
    measured: usize,
    references: usize,
    road: usize,
}

/// Chains the estimates into `world_from_cam` per frame, starting at the first ground-truth
/// pose; also returns the number of measured steps.
fn run(frames: usize, cfg: GeometricConfig) -> (Vec<Se3>, Vec<Se3>, usize) {
    let (est, gt, counts) = run_counted(frames, cfg);
    (est, gt, counts.measured)
}

/// [`run`] with all its counts.
fn run_counted(frames: usize, cfg: GeometricConfig) -> (Vec<Se3>, Vec<Se3>, Counts) {
    let seq = KittiSequence::open(&shared_data("kitti/00-first100"), 0).unwrap();
    let mut odo = GeometricOdometry::new(cfg);
    let mut est: Vec<Se3> = Vec::new();
    let mut gt = Vec::new();
    let (mut measured, mut references) = (0, 0);
    for frame in seq.take(frames) {
        let frame = frame.unwrap();
        gt.push(frame.world_from_cam.unwrap());
        match odo.track(&frame).unwrap() {
            None => est.push(gt[0]),
            Some(e) => {
                if e.scale != ScaleSource::None {
                    measured += 1;
                }
                references += usize::from(e.new_reference);
                let w = est[e.reference.get()] * e.ref_from_cur;
                est.push(w);
            }
        }
    }
    let road = odo.road_measurements();
    (
        est,
        gt,
        Counts {
            measured,
            references,
            road,
        },
    )
}

fn rot_err_deg(a: &Se3, b: &Se3) -> f64 {
    (a.inverse() * *b).angle().to_degrees()
}

#[test]
fn kitti_relative_rotations_and_directions_match_ground_truth() {
    let cfg = GeometricConfig {
        ground_truth_scale: true,
        ..GeometricConfig::default()
    };
    let (est, gt, measured) = run(40, cfg);
    assert!(measured >= 35, "only {measured} of 39 steps measured");
    let mut rot = Vec::new();
    let mut dir = Vec::new();
    for i in 1..est.len() {
        let e = est[i - 1].inverse() * est[i];
        let g = gt[i - 1].inverse() * gt[i];
        rot.push(rot_err_deg(&e, &g));
        if e.translation.norm() > 0.0 {
            let c = e
                .translation
                .normalize()
                .dot(&g.translation.normalize())
                .clamp(-1.0, 1.0);
            dir.push(c.acos().to_degrees());
        }
    }
    rot.sort_by(f64::total_cmp);
    dir.sort_by(f64::total_cmp);
    let (rot_med, dir_med) = (rot[rot.len() / 2], dir[dir.len() / 2]);
    eprintln!("median rotation error {rot_med:.4} deg, median direction error {dir_med:.3} deg");
    assert!(
        rot_med < 0.07,
        "median relative rotation error {rot_med} deg"
    );
    assert!(
        dir_med < 1.5,
        "median translation direction error {dir_med} deg"
    );
    // With ground-truth step lengths, the end point after 40 frames (~30 m) is within 1.2 m.
    let end = (est[39].translation - gt[39].translation).norm();
    eprintln!("end-point error {end:.3} m");
    assert!(end < 1.2, "end-point error {end} m");
}

/// Scale drift over 40 frames (~30 m): the ratio of estimated to true step lengths, last 5
/// steps against the first 5. One RANSAC seed is one draw of a chaotic chain: over seeds 0-5
/// the drift was 14-29 % (measured on the commit that added this median), so the test takes
/// the median of seeds 0-4 (measured 0.18) and bounds it at 25 %.
#[test]
fn kitti_triangulated_scale_is_consistent() {
    let mut drifts: Vec<f64> = (0..5)
        .map(|seed| {
            let (est, gt, _) = run(
                40,
                GeometricConfig {
                    seed,
                    ..GeometricConfig::default()
                },
            );
            let mut ratios = Vec::new();
            for i in 1..est.len() {
                let e = (est[i - 1].inverse() * est[i]).translation.norm();
                let g = (gt[i - 1].inverse() * gt[i]).translation.norm();
                if e > 0.0 {
                    ratios.push(e / g);
                }
            }
            let first = ratios[..5].iter().sum::<f64>() / 5.0;
            let last = ratios[ratios.len() - 5..].iter().sum::<f64>() / 5.0;
            (last / first - 1.0).abs()
        })
        .collect();
    drifts.sort_by(f64::total_cmp);
    eprintln!("scale drift over 40 frames, seeds 0-4: {drifts:.3?}");
    let median = drifts[2];
    assert!(
        median < 0.25,
        "median scale drift {median} (seeds 0-4: {drifts:?})"
    );
}

#[test]
fn kitti_correspondences_match_inliers_and_parallax() {
    let seq = KittiSequence::open(&shared_data("kitti/00-first100"), 0).unwrap();
    let mut odo = GeometricOdometry::new(GeometricConfig::default());
    let mut checked = 0;
    for frame in seq.take(8) {
        let frame = frame.unwrap();
        let Some(e) = odo.track(&frame).unwrap() else {
            continue;
        };
        assert!(e.flow.is_none(), "the geometric backend has no dense flow");
        assert!(!e.correspondences.is_empty(), "frame {}", frame.index);
        let inliers = e.correspondences.iter().filter(|c| c.inlier).count();
        assert_eq!(inliers, e.inliers, "frame {}", frame.index);
        // parallax_px is the median displacement of the followed tracks.
        let mut d: Vec<f64> = e
            .correspondences
            .iter()
            .map(|c| {
                f64::from((c.current[0] - c.reference[0]).hypot(c.current[1] - c.reference[1]))
            })
            .collect();
        let mid = d.len() / 2;
        d.select_nth_unstable_by(mid, f64::total_cmp);
        assert!(
            (d[mid] - e.parallax_px).abs() < 1e-9,
            "frame {}: median {} vs parallax {}",
            frame.index,
            d[mid],
            e.parallax_px
        );
        let (w, h) = (
            frame.intrinsics.width as f32,
            frame.intrinsics.height as f32,
        );
        assert!(e.correspondences.iter().all(|c| c.current[0] >= 0.0
            && c.current[1] >= 0.0
            && c.current[0] < w
            && c.current[1] < h));
        checked += 1;
    }
    assert_eq!(checked, 7);
    // Every stage was timed, in pipeline order.
    let stages = odo.stage_ms();
    let names: Vec<&str> = stages.iter().map(|s| s.0).collect();
    assert_eq!(
        names,
        [
            "pyramid",
            "lk_forward",
            "lk_backward",
            "five_point",
            "scale",
            "detect"
        ]
    );
    for (name, ms) in &stages {
        assert!(ms.is_finite() && *ms >= 0.0, "{name}: {ms}");
    }
    for name in [
        "pyramid",
        "lk_forward",
        "lk_backward",
        "five_point",
        "detect",
    ] {
        let ms = stages.iter().find(|s| s.0 == name).map_or(0.0, |s| s.1);
        assert!(ms > 0.0, "{name} not timed");
    }
}

/// The ground-truth and the estimated `world_from_cam` of every frame of `frames`, the
/// estimates chained from the first ground-truth pose.
fn chain<E: std::fmt::Debug>(
    odo: &mut GeometricOdometry,
    frames: impl IntoIterator<Item = Result<flowloop::input::Frame, E>>,
) -> (Vec<Se3>, Vec<Se3>) {
    let (mut gt, mut est): (Vec<Se3>, Vec<Se3>) = (Vec::new(), Vec::new());
    for frame in frames {
        let frame = frame.unwrap();
        gt.push(frame.world_from_cam.unwrap());
        let w = match odo.track(&frame).unwrap() {
            None => gt[0],
            Some(e) => est[e.reference.get()] * e.ref_from_cur,
        };
        est.push(w);
    }
    (gt, est)
}

/// The configuration of `flowloop run kitti`: the defaults with KITTI's camera height (the
/// road scale), RANSAC seed `seed`.
fn kitti_config(seed: u64) -> GeometricConfig {
    GeometricConfig {
        seed,
        camera_height: Some(flowloop::input::KITTI_CAMERA_HEIGHT),
        ..GeometricConfig::default()
    }
}

/// Sim(3)-aligned KITTI drift and ATE of the geometric backend `cfg` on a whole fixture.
fn drift_and_ate(fixture: &str, frames: usize, cfg: GeometricConfig) -> (f64, f64, f64) {
    use flowloop::eval::{Alignment, EvalConfig, Metric, MetricResult, evaluate_trajectories};
    use flowloop::geometry::Trajectory;
    let seq = KittiSequence::open(&shared_data(fixture), 0).unwrap();
    let mut odo = GeometricOdometry::new(cfg);
    let (gt, est) = chain(&mut odo, seq.take(frames));
    let (r, e) = (Trajectory::from_poses(gt), Trajectory::from_poses(est));
    let run = |metric| {
        let cfg = EvalConfig {
            metric,
            alignment: Alignment::Sim3,
            ..EvalConfig::default()
        };
        evaluate_trajectories(&r, &e, &cfg).unwrap().result
    };
    let MetricResult::Drift(d) = run(Metric::Kitti) else {
        panic!("not a drift result")
    };
    let MetricResult::Errors(a) = run(Metric::Ape) else {
        panic!("not an error series")
    };
    (d.t_rel_percent, d.r_rel_deg_per_100m, a.stats.rmse)
}

/// The Sim(3)-aligned ATE (RMSE, metres) of `est` against `gt`, and the alignment's scale.
fn sim3_ate(gt: &[Se3], est: &[Se3]) -> (f64, f64) {
    use flowloop::eval::{Alignment, EvalConfig, MetricResult, evaluate_trajectories};
    use flowloop::geometry::Trajectory;
    let cfg = EvalConfig {
        alignment: Alignment::Sim3,
        ..EvalConfig::default()
    };
    let e = evaluate_trajectories(
        &Trajectory::from_poses(gt.to_vec()),
        &Trajectory::from_poses(est.to_vec()),
        &cfg,
    )
    .unwrap();
    let MetricResult::Errors(a) = e.result else {
        panic!("not an error series")
    };
    (a.stats.rmse, e.alignment.scale)
}

/// KITTI 07 with the road scale, medians over RANSAC seeds 0-19 (measured: t_rel 2.11 %,
/// r_rel 1.28 deg/100 m, Sim(3) ATE 1.57 m) plus about 15 %.
const T_REL_07_ROAD: f64 = 2.45;
const R_REL_07_ROAD: f64 = 1.5;
const ATE_07_ROAD: f64 = 1.8;
/// KITTI 00 frames 0-99 with the road scale, median Sim(3) ATE over RANSAC seeds 0-2
/// (measured: 0.183 / 0.226 / 0.180 m, alignment scales 1.006-1.014) plus about 15 %.
const ATE_00_ROAD: f64 = 0.21;
/// The same runs over frames 14-99 alone, where the ground truth agrees with the stereo
/// pair's step lengths (measured: 0.083 / 0.149 / 0.092 m) plus about 15 %.
const ATE_00_ROAD_FROM_14: f64 = 0.105;
/// KITTI 00's path length over frames 0-10 as its stereo pair measures it, over the ground
/// truth's (`python benches/kitti_stereo_steps.py ../shared/data/kitti/00-first100`: 0.867;
/// the ground truth's first 14 frames move at a constant 0.86 m per frame while the car
/// accelerates). The road scale must find the same (measured: 0.881 / 0.871 / 0.884).
const STEREO_PATH_00_FIRST_10: f64 = 0.867;

/// The median of `v` (the upper one of an even count).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The median of each of the three numbers of `runs`.
fn medians(runs: &[(f64, f64, f64)]) -> (f64, f64, f64) {
    let of = |f: fn(&(f64, f64, f64)) -> f64| median(runs.iter().map(f).collect());
    (of(|r| r.0), of(|r| r.1), of(|r| r.2))
}

/// KITTI 07 frames 0-499 (329 m of real driving, lossy video), no ground-truth scale, as
/// `flowloop run kitti` runs it (the road scale with KITTI's 1.65 m camera height), the
/// median over RANSAC seeds 0-19: one seed is one draw of a chaotic scale chain, and five
/// draws were not enough. Measured (release build, `flowloop run kitti ... --loop-closure
/// none` and `flowloop eval`, which chain the same estimates), medians over seeds 0-19 (the
/// upper one): [`T_REL_07_ROAD`]'s docs. Without the road, the window's map scale gives
/// 8.01 % (the next test).
#[test]
#[ignore = "20 x 500 frames: run in release (cargo test --release --test odometry -- --ignored)"]
fn kitti_07_drift_with_the_road_scale_stays_below_the_measured_bounds() {
    let runs: Vec<(f64, f64, f64)> = (0..20)
        .map(|seed| drift_and_ate("kitti/07-video-0-499", 500, kitti_config(seed)))
        .collect();
    let (t_rel, r_rel, ate) = medians(&runs);
    eprintln!("KITTI 07 with the road scale, seeds 0-19: {runs:.2?}");
    eprintln!("medians: t_rel {t_rel:.2} %, r_rel {r_rel:.2} deg/100 m, Sim(3) ATE {ate:.2} m");
    assert!(t_rel < T_REL_07_ROAD, "median t_rel {t_rel} %");
    assert!(r_rel < R_REL_07_ROAD, "median r_rel {r_rel} deg/100 m");
    assert!(ate < ATE_07_ROAD, "median ATE {ate} m");
}

/// KITTI 07 as above without a camera height: the map's scale (the sliding window) alone.
/// Medians over seeds 0-19: t_rel 8.01 %, r_rel 1.83 deg/100 m, Sim(3) ATE 6.43 m. With
/// kornia's LK, whose tracks the own kernel (module `odometry::lk`) reproduces to 1e-3 px:
/// t_rel 7.89 %, ATE 6.31 m; the float rounding alone moves single seeds from 4.8 to 6.3 % or
/// from 28.6 to 8.0 %, and kornia's seeds 0-4 had drawn 5.81 % (seeds 0-9: 6.9 %). Before the
/// spaced references, 16-pixel cells and the window were the defaults: 12.35 % over seeds
/// 0-4 (seeds 0-9: median 14.1 %); OpenCV LK + 5-point with unit steps: 8.61 %, 6.96 m in
/// `benches/vo_vs_opencv.sh`.
#[test]
#[ignore = "20 x 500 frames: run in release (cargo test --release --test odometry -- --ignored)"]
fn kitti_07_drift_without_the_road_stays_below_the_measured_bounds() {
    let runs: Vec<(f64, f64, f64)> = (0..20)
        .map(|seed| {
            let cfg = GeometricConfig {
                seed,
                ..GeometricConfig::default()
            };
            drift_and_ate("kitti/07-video-0-499", 500, cfg)
        })
        .collect();
    let (t_rel, r_rel, ate) = medians(&runs);
    eprintln!("KITTI 07 without the road, seeds 0-19: {runs:.2?}");
    eprintln!("medians: t_rel {t_rel:.2} %, r_rel {r_rel:.2} deg/100 m, Sim(3) ATE {ate:.2} m");
    assert!(t_rel < 9.2, "median t_rel {t_rel} %");
    assert!(r_rel < 2.1, "median r_rel {r_rel} deg/100 m");
    assert!(ate < 7.4, "median ATE {ate} m");
}

/// KITTI 00 frames 0-99 as `flowloop run kitti` runs them (the road scale): the trajectory is
/// in metres (the Sim(3) alignment's scale near 1), its first 10 frames are as long as the
/// stereo pair measures them (not as the ground truth has them), and its Sim(3) ATE over
/// frames 0-99 and 14-99 stays below the measured bounds, median over RANSAC seeds 0-2 (see
/// the constants; without the road, the window's map scale gave a median of 0.286 m over
/// frames 0-99 and seeds 0-19).
#[test]
fn kitti_00_road_scale_is_metric_and_beats_the_map_scale() {
    let path = |poses: &[Se3]| -> f64 {
        poses
            .windows(2)
            .map(|w| (w[1].translation - w[0].translation).norm())
            .sum()
    };
    let runs: Vec<(f64, f64, f64, f64)> = (0..3)
        .map(|seed| {
            let (est, gt, counts) = run_counted(100, kitti_config(seed));
            // The road measured most steps between references (the run's 30-odd).
            let Counts {
                references, road, ..
            } = counts;
            eprintln!("seed {seed}: the road measured {road} of {references} references");
            assert!(
                4 * road >= 3 * references,
                "road measured {road} of {references} references"
            );
            let (all, scale) = sim3_ate(&gt, &est);
            let (from_14, _) = sim3_ate(&gt[14..], &est[14..]);
            let first_10 = path(&est[..=10]) / path(&gt[..=10]);
            (all, from_14, scale, first_10)
        })
        .collect();
    eprintln!(
        "KITTI 00 with the road scale, seeds 0-2 (ATE m over frames 0-99 and 14-99, \
         alignment scale, path length over frames 0-10 / ground truth's): {runs:.3?}"
    );
    let all = median(runs.iter().map(|r| r.0).collect());
    let from_14 = median(runs.iter().map(|r| r.1).collect());
    assert!(all < ATE_00_ROAD, "median ATE {all} m over frames 0-99");
    assert!(
        from_14 < ATE_00_ROAD_FROM_14,
        "median ATE {from_14} m over frames 14-99"
    );
    for (_, _, scale, first_10) in &runs {
        assert!((scale - 1.0).abs() < 0.1, "alignment scale {scale}");
        assert!(
            (first_10 / STEREO_PATH_00_FIRST_10 - 1.0).abs() < 0.05,
            "path over frames 0-10 {first_10} of the ground truth's, stereo {STEREO_PATH_00_FIRST_10}"
        );
    }
}

/// The ground-truth flow from the previous frame, rendered from the synthetic world: the
/// oracle [`FlowPrior`](flowloop::odometry::FlowPrior) (the learned network's flow is one that
/// estimates it).
struct TrueFlowPrior {
    world: std::sync::Arc<flowloop_synth::World>,
    previous: Option<(Se3, flowloop_synth::DepthMap)>,
}

impl flowloop::odometry::FlowPrior for TrueFlowPrior {
    fn flow_from_previous(
        &mut self,
        frame: &flowloop::input::Frame,
    ) -> Result<Option<flowloop::formats::FlowField>, flowloop::odometry::OdometryError> {
        let pose = frame
            .world_from_cam
            .expect("synthetic frames carry their pose");
        let k = frame.intrinsics;
        let flow = self.previous.as_ref().map(|(prev, depth)| {
            flowloop_synth::flow_between(&self.world, &k, prev, depth, &pose).flow
        });
        self.previous = Some((pose, flowloop_synth::render_depth(&self.world, &pose, &k)));
        Ok(flow)
    }
}

/// Sim(3) ATE (m) and frames tracked by the prior alone of the geometric backend `cfg` on the
/// synthetic `fast` route (paper A's large-displacement case) at 320x240, with the
/// ground-truth step lengths, with and without the oracle flow prior.
fn fast_route_ate(cfg: &GeometricConfig, prior: bool) -> (f64, usize) {
    use flowloop_synth::{SynthConfig, SynthSequence, TrajectoryKind};
    let seq = SynthSequence::new(&SynthConfig {
        trajectory: TrajectoryKind::Fast,
        frames: 150,
        width: 320,
        height: 240,
        ..SynthConfig::default()
    })
    .unwrap();
    let mut odo = GeometricOdometry::new(GeometricConfig {
        ground_truth_scale: true,
        ..cfg.clone()
    });
    if prior {
        odo = odo.with_flow_prior(Box::new(TrueFlowPrior {
            world: seq.world().clone(),
            previous: None,
        }));
    }
    let (gt, est) = chain(&mut odo, seq);
    (sim3_ate(&gt, &est).0, odo.flow_track_frames())
}

/// With the defaults the oracle prior halves the ATE; measured (release build): 24.08 m
/// without it, 10.83 m with it. LK keeps enough tracks there (16-pixel cells), so the flow
/// tracks measure 1 frame. Bound: with the prior at most 0.6x the ATE without it.
///
/// The second tier, with the city's 30-90 corners at 320x240 (32-pixel cells) and a reference
/// at every measured frame: LK alone loses the tracks on 28 frames (28.90 m); with the prior,
/// 2.58 m, 45 frames measured with the flow tracks (with the LK seeds moved by the true flow
/// but no flow tracks, 18.7 m: too few corners for the 5-point fit on the frames where LK
/// fails). Bounds: 3x the measured error with the prior, and at least 35 of the 150 frames
/// fitted with the flow tracks (both fail when the second tier is off).
#[test]
fn a_true_flow_prior_carries_the_tracks_through_large_displacements() {
    let defaults = GeometricConfig::default();
    let (without, _) = fast_route_ate(&defaults, false);
    let (with, flow_frames) = fast_route_ate(&defaults, true);
    eprintln!(
        "fast route, 150 frames at 320x240, defaults: ATE {without:.2} m without the prior, \
         {with:.2} m with it ({flow_frames} frames measured with the flow tracks)"
    );
    assert!(
        with < 0.6 * without,
        "{with} m with the true flow, {without} m without"
    );

    let sparse = GeometricConfig {
        cell_size: 32,
        reference_parallax: 0.0,
        window_keyframes: Some(0),
        ..GeometricConfig::default()
    };
    let (without, _) = fast_route_ate(&sparse, false);
    let (with, flow_frames) = fast_route_ate(&sparse, true);
    eprintln!(
        "32-pixel cells, a reference at every frame: ATE {without:.2} m without the prior, \
         {with:.2} m with it ({flow_frames} frames measured with the flow tracks)"
    );
    assert!(
        without > 20.0,
        "the route no longer defeats LK alone: {without} m"
    );
    assert!(
        with < 8.0,
        "{with} m with the true flow (without: {without} m)"
    );
    assert!(flow_frames >= 35, "{flow_frames} frames on the flow tracks");
}

/// Across each stop of the `stopgo` route: the estimated scale (estimated over true path
/// length) of the 10 frames before the car brakes and of the 10 frames after it pulls away;
/// and how far the estimated camera moves while it stands (frames `71 k + 48 ..= 71 k +
/// 62`, the same image 15 times), as a fraction of the 10 frames before the stop.
fn stop_and_go_scales(
    width: u32,
    height: u32,
    seed: u64,
    cfg: GeometricConfig,
) -> Vec<(f64, f64, f64)> {
    use flowloop_synth::{STOP_AND_GO_PERIOD, SynthConfig, SynthSequence, TrajectoryKind};
    let stops = 2;
    let seq = SynthSequence::new(&SynthConfig {
        trajectory: TrajectoryKind::StopAndGo,
        frames: stops * STOP_AND_GO_PERIOD + 11,
        width,
        height,
        seed,
        ..SynthConfig::default()
    })
    .unwrap();
    let mut odo = GeometricOdometry::new(cfg);
    let (gt, est) = chain(&mut odo, seq);
    let length = |poses: &[Se3], a: usize| -> f64 {
        (a..a + 10)
            .map(|i| (poses[i + 1].translation - poses[i].translation).norm())
            .sum()
    };
    let scale = |a: usize| length(&est, a) / length(&gt, a);
    (0..stops)
        .map(|k| {
            let c = k * STOP_AND_GO_PERIOD;
            let (before, after) = (c + 30, c + STOP_AND_GO_PERIOD);
            let stand = (est[c + 62].translation - est[c + 48].translation).norm();
            (scale(before), scale(after), stand / length(&est, before))
        })
        .collect()
}

/// A car that brakes to a standstill, waits 15 frames and pulls away (the synthetic `stopgo`
/// route, two stops): while it stands the pose holds (`standstill_px`), and the scale after
/// the stop stays within a factor of 4 of the scale before it. Measured (release build):
/// 320x240, route seed 0: scale ratios 1.00 and 0.33 (the chain loses most of its scale in the
/// turn just before the second stop, frames 103-111, and holds it across the stop), standing
/// drift 0; 640x480, seed 1: 1.00 and 0.94, drift 0. Before the standstill detection and the
/// speed that predicted steps no longer update, the 640x480 run's carried-over speed
/// compounded while the car stood, to steps of 2e14 m; with the speed fixed but
/// `standstill_px = 0`, the pose creeps on at the last speed while standing (0.013 and 0.67
/// of the 10 frames before each stop; ATE of the whole run 1.57 m against 0.32 m).
#[test]
fn a_standing_car_holds_its_pose_and_the_scale_survives_the_stops() {
    for (w, h, seed) in [(320, 240, 0), (640, 480, 1)] {
        let stops = stop_and_go_scales(w, h, seed, GeometricConfig::default());
        eprintln!("stopgo {w}x{h} seed {seed}: (scale before, after, standing drift) {stops:.3?}");
        for (k, &(before, after, drift)) in stops.iter().enumerate() {
            let ratio = after / before;
            assert!(
                drift < 1e-3,
                "{w}x{h} seed {seed}, stop {k}: the pose moved {drift} while standing"
            );
            assert!(
                (0.25..4.0).contains(&ratio),
                "{w}x{h} seed {seed}, stop {k}: scale x{ratio} across the stop"
            );
        }
    }
    let creeping = stop_and_go_scales(
        640,
        480,
        1,
        GeometricConfig {
            standstill_px: 0.0,
            ..GeometricConfig::default()
        },
    );
    eprintln!("without the standstill detection: {creeping:.3?}");
    assert!(
        creeping.iter().any(|&(_, _, drift)| drift > 0.1),
        "the test no longer sees a standing car creep without the detection: {creeping:?}"
    );
}

/// The `stopgo` route with the road scale (the synthetic camera is 1.5 m above the ground,
/// `camera_height = 1.5`): while the car stands the pose holds, and around both stops the
/// scale is metric, before the car brakes and after it pulls away. Measured (release build,
/// scale before / after each stop): 640x480 seed 1: 1.029 / 0.977, 0.928 / 0.956; seed 2:
/// 1.121 / 0.982, 0.977 / 1.016; standing drift 0. (At 320x240, seed 0, the chain loses
/// its scale in the turn before the second stop with the road as without it, 0.75 / 0.37:
/// the road measures the loss, but corrects at most 10 % per reference.)
#[test]
fn a_standing_car_keeps_the_road_scale_metric() {
    for seed in [1, 2] {
        let stops = stop_and_go_scales(
            640,
            480,
            seed,
            GeometricConfig {
                camera_height: Some(1.5),
                ..GeometricConfig::default()
            },
        );
        eprintln!("stopgo with the road, 640x480 seed {seed}: {stops:.3?}");
        for (k, &(before, after, drift)) in stops.iter().enumerate() {
            assert!(
                drift < 1e-3,
                "seed {seed}, stop {k}: moved {drift} standing"
            );
            for (when, scale) in [("before", before), ("after", after)] {
                assert!(
                    (0.85..1.2).contains(&scale),
                    "seed {seed}, stop {k}: scale {scale} {when} the stop"
                );
            }
        }
    }
}
