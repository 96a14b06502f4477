//! Pipeline composition with scripted stage backends: chaining, keyframes, loop edges, ordering.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use flowloop::geometry::{Mat6, PinholeIntrinsics, Se3, Vec3, Vec6};
use flowloop::input::{Frame, FrameImage, FrameIndex};
use flowloop::odometry::{Odometry, OdometryError, OdometryEstimate, ScaleSource};
use flowloop::pipeline::{
    KeyframeId, KeyframePolicy, LoopClosingThread, LoopClosureKind, PipelineError, Slam,
    SlamBuilder, SlamConfig,
};

fn assert_send<T: Send>() {}

#[test]
fn slam_is_send() {
    assert_send::<Slam>();
}

/// Replays ground-truth motion from the previous frame, with a fixed parallax per frame.
struct ScriptedOdometry {
    last: Option<(FrameIndex, Se3)>,
}

impl Odometry for ScriptedOdometry {
    fn name(&self) -> &'static str {
        "scripted"
    }
    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        let gt = frame.world_from_cam.unwrap();
        let out = self.last.map(|(i, prev)| OdometryEstimate {
            reference: i,
            ref_from_cur: prev.inverse() * gt,
            information: Mat6::identity(),
            scale: ScaleSource::GroundTruth,
            parallax_px: 4.0,
            inliers: 100,
            new_reference: true,
            correspondences: Vec::new(),
            flow: None,
        });
        self.last = Some((frame.index, gt));
        Ok(out)
    }
}

fn frame(i: usize, pose: Se3) -> Frame {
    Frame {
        index: FrameIndex(i),
        timestamp: i as f64 * 0.1,
        image: FrameImage::Gray(image::GrayImage::new(8, 8)),
        intrinsics: PinholeIntrinsics::new(10.0, 10.0, 4.0, 4.0, 8, 8).unwrap(),
        world_from_cam: Some(pose),
    }
}

fn circle_pose(i: usize) -> Se3 {
    let a = i as f64 * 0.05;
    Se3::exp(&Vec6::new(0.0, 0.0, 0.0, 0.0, a, 0.0))
        .retract(&Vec6::new(0.0, 0.0, 0.5, 0.0, 0.0, 0.0))
        * Se3::from_translation(Vec3::new(1.0, 0.0, 0.0))
}

#[test]
fn chains_odometry_and_places_keyframes_by_parallax() {
    let config = SlamConfig {
        keyframes: KeyframePolicy {
            min_parallax_px: 10.0,
            max_rotation_deg: 90.0,
            max_interval_s: 100.0,
        },
        ..SlamConfig::default()
    };
    let mut slam = SlamBuilder::new(config)
        .odometry(Box::new(ScriptedOdometry { last: None }))
        .build()
        .unwrap();
    for i in 0..30 {
        let out = slam.process(&frame(i, circle_pose(i))).unwrap();
        // 4 px per frame: keyframes at 0, then every third frame (12 px >= 10 px).
        assert_eq!(out.is_keyframe, i % 3 == 0, "frame {i}");
        let err = (out.world_from_cam.inverse() * circle_pose(i)).log().norm();
        assert!(err < 1e-9, "frame {i}: pose error {err}");
    }
    let r = slam.finish();
    assert_eq!(
        r.keyframes,
        (0..30).step_by(3).map(FrameIndex).collect::<Vec<_>>()
    );
    assert_eq!(r.edges.len(), r.keyframes.len() - 1);
    assert!(
        r.edges
            .iter()
            .all(|e| !e.is_loop() && e.to == e.from.next())
    );
    let gt = r.ground_truth.unwrap();
    for (a, b) in r.trajectory.poses().iter().zip(gt.poses()) {
        assert!((a.inverse() * *b).log().norm() < 1e-9);
    }
}

#[test]
fn rejects_frames_out_of_order() {
    let mut slam = SlamBuilder::new(SlamConfig::default())
        .odometry(Box::new(ScriptedOdometry { last: None }))
        .build()
        .unwrap();
    slam.process(&frame(5, circle_pose(5))).unwrap();
    let e = slam.process(&frame(5, circle_pose(6))).unwrap_err();
    assert!(matches!(
        e,
        PipelineError::OutOfOrder {
            last: FrameIndex(5),
            got: FrameIndex(5)
        }
    ));
}

#[test]
fn config_reads_from_toml() {
    let b = SlamBuilder::from_toml(
        "odometry = \"geometric\"\nground_truth_scale = true\n[keyframes]\nmin_parallax_px = 7.5\n",
    )
    .unwrap();
    let slam = b.build().unwrap();
    assert_eq!(slam.config().keyframes.min_parallax_px, 7.5);
    assert!(slam.config().ground_truth_scale);
    assert!(SlamBuilder::from_toml("odometry = \"magic\"").is_err());
    // The road scale's camera height: metres >= 0; a bad one names the key and its line.
    let road = SlamBuilder::from_toml("[geometric]\ncamera_height = 1.65\n").unwrap();
    assert_eq!(
        road.build().unwrap().config().geometric.camera_height,
        Some(1.65)
    );
    for bad in ["-1.0", "nan", "inf"] {
        let Err(e) = SlamBuilder::from_toml(&format!("[geometric]\ncamera_height = {bad}\n"))
        else {
            panic!("camera_height = {bad} was accepted");
        };
        let msg = e.to_string();
        assert!(
            msg.contains("camera_height") && msg.contains("line 2"),
            "{msg}"
        );
    }
    for (name, kind) in [
        ("none", LoopClosureKind::None),
        ("raw", LoopClosureKind::Raw),
        ("student", LoopClosureKind::Student),
        ("student+raw", LoopClosureKind::StudentRaw),
        ("triple", LoopClosureKind::Triple),
    ] {
        assert_eq!(name.parse::<LoopClosureKind>().unwrap(), kind);
        let b = SlamBuilder::from_toml(&format!("loop_closure = \"{name}\"")).unwrap();
        let learned = matches!(
            kind,
            LoopClosureKind::Student | LoopClosureKind::StudentRaw | LoopClosureKind::Triple
        );
        if cfg!(feature = "learned") || !learned {
            assert_eq!(
                b.build().unwrap().has_loop_closer(),
                kind != LoopClosureKind::None
            );
        } else {
            assert!(b.build().is_err(), "{name} without the learned feature");
        }
    }
    assert!("thumbnails".parse::<LoopClosureKind>().is_err());
    // The distilled student is the default where it is compiled in.
    let default = SlamConfig::default().loop_closure;
    if cfg!(feature = "learned") {
        assert_eq!(default, LoopClosureKind::Student);
    } else {
        assert_eq!(default, LoopClosureKind::Raw);
    }
}

/// Odometry with a yaw bias per step, so the chained trajectory drifts.
struct DriftingOdometry {
    inner: ScriptedOdometry,
}

impl Odometry for DriftingOdometry {
    fn name(&self) -> &'static str {
        "drifting"
    }
    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        Ok(self.inner.track(frame)?.map(|mut e| {
            e.ref_from_cur = e.ref_from_cur * Se3::exp(&Vec6::new(0.0, 0.0, 0.0, 0.0, 0.004, 0.0));
            e
        }))
    }
}

/// Closes a loop with the exact ground-truth relative pose whenever a keyframe comes back within
/// 0.3 m of a keyframe at least 40 frames older.
struct OracleLoopCloser {
    keyframes: Vec<(FrameIndex, Se3)>,
}

impl flowloop::place_recognition::LoopCloser for OracleLoopCloser {
    fn name(&self) -> &'static str {
        "oracle"
    }
    fn process_keyframe(
        &mut self,
        kf: &flowloop::place_recognition::KeyframeInfo,
        frame: &Frame,
    ) -> Result<
        Vec<flowloop::place_recognition::LoopClosure>,
        flowloop::place_recognition::PlaceError,
    > {
        let gt = frame.world_from_cam.unwrap();
        let mut out = Vec::new();
        if let Some(&(i, old)) = self.keyframes.iter().find(|(i, p)| {
            kf.frame_index >= *i + 40 && (p.translation - gt.translation).norm() < 0.3
        }) {
            out.push(flowloop::place_recognition::LoopClosure {
                query: kf.frame_index,
                matched: i,
                matched_from_query: flowloop::geometry::Sim3::from(old.inverse() * gt),
                information: flowloop::geometry::Mat7::identity() * 1e4,
                score: 1.0,
                inliers: 100,
            });
        }
        self.keyframes.push((kf.frame_index, gt));
        Ok(out)
    }
}

fn ate(traj: &flowloop::geometry::Trajectory, gt: &flowloop::geometry::Trajectory) -> f64 {
    let cfg = flowloop::eval::EvalConfig {
        alignment: flowloop::eval::Alignment::Se3,
        ..Default::default()
    };
    match flowloop::eval::evaluate_trajectories(gt, traj, &cfg)
        .unwrap()
        .result
    {
        flowloop::eval::MetricResult::Errors(e) => e.stats.rmse,
        _ => unreachable!(),
    }
}

/// The drifting odometry on the circle with `closer` and the Sim(3) graph backend; keyframes by
/// parallax only.
fn drifting_circle(closer: Box<dyn flowloop::place_recognition::LoopCloser>) -> Slam {
    let config = SlamConfig {
        keyframes: KeyframePolicy {
            min_parallax_px: 8.0,
            max_rotation_deg: 90.0,
            max_interval_s: 100.0,
        },
        ..SlamConfig::default()
    };
    SlamBuilder::new(config)
        .odometry(Box::new(DriftingOdometry {
            inner: ScriptedOdometry { last: None },
        }))
        .loop_closer(closer)
        .graph_backend(Box::new(flowloop::pipeline::Sim3GraphBackend::default()))
        .build()
        .unwrap()
}

#[test]
fn loop_closure_corrects_drift_through_the_pose_graph() {
    // One full circle (126 frames of 0.05 rad) and a bit more.
    let mut slam = drifting_circle(Box::new(OracleLoopCloser {
        keyframes: Vec::new(),
    }));
    let mut updated = 0;
    for i in 0..140 {
        let out = slam.process(&frame(i, circle_pose(i))).unwrap();
        updated += usize::from(out.graph_updated);
    }
    let r = slam.finish();
    assert!(!r.loop_closures.is_empty() && updated > 0, "no loop closed");
    // One loop-closer time per keyframe, one graph time per optimisation tried, one pipeline
    // time per frame.
    assert_eq!(r.place_ms.len(), r.keyframes.len());
    assert_eq!(r.frame_ms.len(), r.trajectory.len());
    assert!(
        r.graph_ms.len() >= updated,
        "{} < {updated}",
        r.graph_ms.len()
    );
    assert!(
        r.place_ms
            .iter()
            .chain(&r.graph_ms)
            .all(|t| t.is_finite() && *t >= 0.0),
        "{:?} {:?}",
        r.place_ms,
        r.graph_ms
    );
    assert!(
        r.rejected_edges.is_empty(),
        "a correct loop was rejected: {:?}",
        r.rejected_edges
    );
    let gt = r.ground_truth.clone().unwrap();
    let before = ate(&r.odometry_trajectory, &gt);
    let after = ate(&r.trajectory, &gt);
    eprintln!("ATE odometry {before:.4} m, after loop closure {after:.4} m");
    assert!(
        after < 0.3 * before,
        "loop closure did not reduce the error: {before} -> {after}"
    );
    // The oracle's loops are right, and they close revisits (frames 126 apart on the circle).
    let ev = flowloop::pipeline::evaluate_run(&r).unwrap().unwrap();
    let l = &ev.loops;
    eprintln!("{l:?}");
    assert_eq!(l.accepted, r.loop_closures.len());
    assert_eq!(l.precision, Some(1.0), "{:?}", l.wrong);
    assert!(l.revisits > 0 && l.revisits_closed > 0, "{l:?}");
    assert!(l.revisits_closed <= l.revisits);
}

#[test]
fn background_loop_closing_gives_the_inline_result_and_reports_each_keyframe_once() {
    let run = |thread: LoopClosingThread| {
        let config = SlamConfig {
            loop_closing_thread: thread,
            ..loop_config()
        };
        let mut slam = SlamBuilder::new(config)
            .odometry(drifting())
            .loop_closer(Box::new(oracle()))
            .build()
            .unwrap();
        let (mut keyframes, mut closed, mut loops) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..140 {
            let out = slam.process(&frame(i, circle_pose(i))).unwrap();
            if out.is_keyframe {
                keyframes.push(FrameIndex(i));
            }
            closed.extend(out.closed_keyframe);
            // A frame carries the loops of the keyframe it closed, never a later one's.
            assert!(
                out.loop_closures
                    .iter()
                    .all(|l| Some(l.query) == out.closed_keyframe && l.query <= FrameIndex(i))
            );
            loops.extend(out.loop_closures);
        }
        slam.flush().unwrap();
        let r = slam.finish();
        (r, keyframes, closed, loops)
    };
    let (inline, kf_inline, closed_inline, loops_inline) = run(LoopClosingThread::Caller);
    let (background, kf_background, closed_background, loops_background) =
        run(LoopClosingThread::Background);
    // Inline, every keyframe is closed at its own frame.
    assert_eq!(closed_inline, kf_inline);
    assert_eq!(loops_inline.len(), inline.loop_closures.len());
    // In the background, at the next keyframe: all but the last, which `flush` closed.
    assert_eq!(kf_background, kf_inline);
    assert_eq!(closed_background, kf_inline[..kf_inline.len() - 1]);
    assert!(loops_background.len() <= background.loop_closures.len());
    // The same run: loops, edges, keyframe poses and trajectory, exactly.
    assert!(!inline.loop_closures.is_empty());
    let pairs = |r: &flowloop::pipeline::SlamResult| -> Vec<(FrameIndex, FrameIndex)> {
        r.loop_closures
            .iter()
            .map(|l| (l.query, l.matched))
            .collect()
    };
    assert_eq!(pairs(&inline), pairs(&background));
    assert_eq!(inline.edges.len(), background.edges.len());
    assert_eq!(inline.keyframe_poses, background.keyframe_poses);
    assert_eq!(inline.trajectory.poses(), background.trajectory.poses());
    assert_eq!(inline.place_ms.len(), background.place_ms.len());
    assert_eq!(inline.graph_ms.len(), background.graph_ms.len());
}

/// The oracle closer, reporting the first loop it finds as a candidate that verification
/// rejected (as a verifier that failed on it would) and accepting the others.
struct RejectingCloser {
    inner: OracleLoopCloser,
    found: usize,
    rejected: Vec<flowloop::place_recognition::RejectedCandidate>,
}

impl flowloop::place_recognition::LoopCloser for RejectingCloser {
    fn name(&self) -> &'static str {
        "rejecting"
    }
    fn process_keyframe(
        &mut self,
        kf: &flowloop::place_recognition::KeyframeInfo,
        frame: &Frame,
    ) -> Result<
        Vec<flowloop::place_recognition::LoopClosure>,
        flowloop::place_recognition::PlaceError,
    > {
        let found =
            flowloop::place_recognition::LoopCloser::process_keyframe(&mut self.inner, kf, frame)?;
        let mut accepted = Vec::new();
        for l in found {
            self.found += 1;
            if self.found == 1 {
                self.rejected
                    .push(flowloop::place_recognition::RejectedCandidate {
                        query: l.query,
                        matched: l.matched,
                        score: l.score,
                        reason: flowloop::place_recognition::Rejection::FewMatches(3),
                    });
            } else {
                accepted.push(l);
            }
        }
        Ok(accepted)
    }
    fn take_rejected(&mut self) -> Vec<flowloop::place_recognition::RejectedCandidate> {
        std::mem::take(&mut self.rejected)
    }
}

/// Rejected candidates travel from the closer to the frame output, the run's result, its summary
/// and the loop evaluation (a rejected true revisit is the verifier's miss).
#[test]
fn rejected_candidates_are_reported_and_split_the_missed_revisits() {
    let mut slam = drifting_circle(Box::new(RejectingCloser {
        inner: OracleLoopCloser {
            keyframes: Vec::new(),
        },
        found: 0,
        rejected: Vec::new(),
    }));
    let mut per_frame = Vec::new();
    for i in 0..140 {
        let out = slam.process(&frame(i, circle_pose(i))).unwrap();
        assert!(out.is_keyframe || out.rejected_candidates.is_empty());
        per_frame.extend(out.rejected_candidates);
    }
    let r = slam.finish();
    assert_eq!(
        r.rejected_candidates.len(),
        1,
        "{:?}",
        r.rejected_candidates
    );
    assert_eq!(per_frame, r.rejected_candidates);
    let c = &r.rejected_candidates[0];
    assert!(r.keyframes.contains(&c.query) && r.keyframes.contains(&c.matched));
    assert!(
        c.to_string().starts_with(&format!(
            "frame {} -> {} (score 1.00): 3 ORB matches",
            c.query, c.matched
        )),
        "{c}"
    );
    assert_eq!(
        r.rejection_summary().as_deref(),
        Some("verification rejected 1 candidate: matches 1")
    );
    let l = flowloop::pipeline::evaluate_run(&r).unwrap().unwrap().loops;
    assert_eq!(l.revisits_rejected, 1, "{l:?}");
    assert!(
        l.revisits_closed + l.revisits_rejected <= l.revisits,
        "{l:?}"
    );
    assert!(
        !r.loop_closures.iter().any(|a| a.query == c.query),
        "the rejected revisit was not closed otherwise"
    );
}

/// The oracle closer, failing on its `fail_at`-th keyframe (1-based) after recording it, as a
/// closer whose database insert succeeded but whose verification then failed would.
struct FailingCloser {
    inner: OracleLoopCloser,
    calls: usize,
    fail_at: usize,
}

impl flowloop::place_recognition::LoopCloser for FailingCloser {
    fn name(&self) -> &'static str {
        "failing"
    }
    fn process_keyframe(
        &mut self,
        kf: &flowloop::place_recognition::KeyframeInfo,
        frame: &Frame,
    ) -> Result<
        Vec<flowloop::place_recognition::LoopClosure>,
        flowloop::place_recognition::PlaceError,
    > {
        self.calls += 1;
        let out =
            flowloop::place_recognition::LoopCloser::process_keyframe(&mut self.inner, kf, frame)?;
        if self.calls == self.fail_at {
            return Err(flowloop::place_recognition::PlaceError::Network(
                "injected failure".into(),
            ));
        }
        Ok(out)
    }
}

/// The Sim(3) backend, failing (with a typed source) on its `fail_at`-th optimisation.
struct FailingBackend {
    inner: flowloop::pipeline::Sim3GraphBackend,
    calls: usize,
    fail_at: usize,
}

impl flowloop::pipeline::GraphBackend for FailingBackend {
    fn optimize(
        &mut self,
        poses: &mut [flowloop::geometry::Sim3],
        edges: &[flowloop::pipeline::GraphEdge],
    ) -> Result<flowloop::pipeline::GraphReport, String> {
        flowloop::pipeline::GraphBackend::try_optimize(self, poses, edges)
            .map_err(|e| e.to_string())
    }
    fn try_optimize(
        &mut self,
        poses: &mut [flowloop::geometry::Sim3],
        edges: &[flowloop::pipeline::GraphEdge],
    ) -> Result<flowloop::pipeline::GraphReport, flowloop::pipeline::GraphError> {
        self.calls += 1;
        if self.calls == self.fail_at {
            return Err(flowloop::pipeline::GraphError::Backend(Box::new(
                std::io::Error::other("injected solver failure"),
            )));
        }
        flowloop::pipeline::GraphBackend::try_optimize(&mut self.inner, poses, edges)
    }
}

fn loop_config() -> SlamConfig {
    SlamConfig {
        keyframes: KeyframePolicy {
            min_parallax_px: 8.0,
            max_rotation_deg: 90.0,
            max_interval_s: 100.0,
        },
        ..SlamConfig::default()
    }
}

fn drifting() -> Box<DriftingOdometry> {
    Box::new(DriftingOdometry {
        inner: ScriptedOdometry { last: None },
    })
}

fn oracle() -> OracleLoopCloser {
    OracleLoopCloser {
        keyframes: Vec::new(),
    }
}

/// What a caller can see of the state: trajectory, keyframe count, edge count, loop count and
/// keyframe poses; must not change when `process` fails.
type VisibleState = (
    Vec<Se3>,
    usize,
    usize,
    usize,
    Vec<(FrameIndex, flowloop::geometry::Sim3)>,
);

fn visible_state(slam: &Slam) -> VisibleState {
    (
        slam.trajectory().poses().to_vec(),
        slam.keyframe_count(),
        slam.edges().len(),
        slam.loop_closures().len(),
        slam.keyframe_poses(),
    )
}

/// The structure every run must have: keyframes of recorded frames, a chain of odometry edges
/// between consecutive keyframes, loops between keyframes.
fn assert_consistent(r: &flowloop::pipeline::SlamResult, frames: &[FrameIndex]) {
    assert_eq!(r.trajectory.len(), frames.len());
    assert_eq!(r.keyframes.len(), r.keyframe_poses.len());
    assert!(r.keyframes.windows(2).all(|w| w[0] < w[1]));
    assert!(
        r.keyframes.iter().all(|k| frames.contains(k)),
        "{:?}",
        r.keyframes
    );
    let odometry: Vec<_> = r.edges.iter().filter(|e| !e.is_loop()).collect();
    assert_eq!(odometry.len(), r.keyframes.len() - 1);
    assert!(
        odometry
            .iter()
            .enumerate()
            .all(|(i, e)| e.from == KeyframeId(i) && e.to == KeyframeId(i + 1))
    );
    for l in &r.loop_closures {
        assert!(r.keyframes.contains(&l.query) && r.keyframes.contains(&l.matched));
    }
    assert_eq!(
        r.edges.iter().filter(|e| e.is_loop()).count(),
        r.loop_closures.len()
    );
}

#[test]
fn a_failing_loop_closer_leaves_the_state_unchanged_and_the_run_goes_on() {
    // On the caller's thread the keyframe's own frame fails; in the background its error comes
    // with the next keyframe (frame 10), and that frame fails instead.
    for (thread, fails) in [
        (LoopClosingThread::Caller, 8),
        (LoopClosingThread::Background, 10),
    ] {
        a_failing_loop_closer_in(thread, fails);
    }
}

fn a_failing_loop_closer_in(thread: LoopClosingThread, fails: usize) {
    let loop_config = || SlamConfig {
        loop_closing_thread: thread,
        ..loop_config()
    };
    // The clean run, for the odometry poses.
    let mut clean = SlamBuilder::new(loop_config())
        .odometry(drifting())
        .build()
        .unwrap();
    for i in 0..140 {
        clean.process(&frame(i, circle_pose(i))).unwrap();
    }
    let clean = clean.finish();

    let mut slam = SlamBuilder::new(loop_config())
        .odometry(drifting())
        .loop_closer(Box::new(FailingCloser {
            inner: oracle(),
            calls: 0,
            fail_at: 5,
        }))
        .build()
        .unwrap();
    let mut failed = Vec::new();
    let mut processed = Vec::new();
    for i in 0..140 {
        let before = visible_state(&slam);
        match slam.process(&frame(i, circle_pose(i))) {
            Ok(_) => processed.push(FrameIndex(i)),
            Err(e) => {
                assert!(matches!(e, PipelineError::Place(_)), "{e}");
                assert_eq!(visible_state(&slam), before, "frame {i} changed the state");
                failed.push(FrameIndex(i));
            }
        }
    }
    // Keyframes every 2 frames (4 px each, 8 px threshold): the fifth is frame 8.
    assert_eq!(failed, vec![FrameIndex(fails)], "{thread:?}");
    let r = slam.finish();
    assert_consistent(&r, &processed);
    // The odometry chain goes on through the failed frame: every other frame has the pose of
    // the clean run.
    for (k, &i) in processed.iter().enumerate() {
        let d = (r.odometry_trajectory.poses()[k].inverse()
            * clean.odometry_trajectory.poses()[i.get()])
        .log()
        .norm();
        assert!(d < 1e-12, "frame {i}: odometry differs by {d}");
    }
    assert!(
        !r.loop_closures.is_empty(),
        "no loop closed after the failure"
    );
    let gt = r.ground_truth.clone().unwrap();
    let (before, after) = (ate(&r.odometry_trajectory, &gt), ate(&r.trajectory, &gt));
    assert!(after < 0.3 * before, "{before} -> {after}");
}

#[test]
fn a_failing_graph_backend_leaves_the_state_unchanged_and_the_run_goes_on() {
    for thread in [LoopClosingThread::Caller, LoopClosingThread::Background] {
        a_failing_graph_backend_in(thread);
    }
}

fn a_failing_graph_backend_in(thread: LoopClosingThread) {
    let loop_config = || SlamConfig {
        loop_closing_thread: thread,
        ..loop_config()
    };
    let mut slam = SlamBuilder::new(loop_config())
        .odometry(drifting())
        .loop_closer(Box::new(oracle()))
        .graph_backend(Box::new(FailingBackend {
            inner: flowloop::pipeline::Sim3GraphBackend::default(),
            calls: 0,
            fail_at: 1,
        }))
        .build()
        .unwrap();
    let mut failed = Vec::new();
    let mut processed = Vec::new();
    for i in 0..140 {
        let before = visible_state(&slam);
        match slam.process(&frame(i, circle_pose(i))) {
            Ok(_) => processed.push(FrameIndex(i)),
            Err(e) => {
                // The typed error keeps its cause.
                assert!(matches!(e, PipelineError::Graph(_)), "{e}");
                let source = std::error::Error::source(&e).map(ToString::to_string);
                assert_eq!(source.as_deref(), Some("injected solver failure"));
                assert_eq!(visible_state(&slam), before, "frame {i} changed the state");
                failed.push(FrameIndex(i));
            }
        }
    }
    assert_eq!(failed.len(), 1, "{failed:?}");
    let r = slam.finish();
    assert_consistent(&r, &processed);
    assert!(
        !r.loop_closures.is_empty(),
        "no loop closed after the failure"
    );
    assert!(r.loop_closures.iter().all(|l| l.query != failed[0]));
    let gt = r.ground_truth.clone().unwrap();
    let (before, after) = (ate(&r.odometry_trajectory, &gt), ate(&r.trajectory, &gt));
    assert!(after < 0.3 * before, "{before} -> {after}");
}

/// Straight-line odometry, 1 m per frame along `z`, each frame a new reference with the
/// information `diag(1e4 (translation), 1e6 (rotation))`, except frame `weak` (`1e-2`).
struct StraightOdometry {
    last: Option<FrameIndex>,
    weak: FrameIndex,
}

impl Odometry for StraightOdometry {
    fn name(&self) -> &'static str {
        "straight"
    }
    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        let info = if frame.index == self.weak {
            Mat6::identity() * 1e-2
        } else {
            Mat6::from_diagonal(&Vec6::new(1e4, 1e4, 1e4, 1e6, 1e6, 1e6))
        };
        let out = self.last.map(|i| OdometryEstimate {
            reference: i,
            ref_from_cur: Se3::from_translation(Vec3::new(0.0, 0.0, 1.0)),
            information: info,
            scale: ScaleSource::Triangulation,
            parallax_px: 4.0,
            inliers: 100,
            new_reference: true,
            correspondences: Vec::new(),
            flow: None,
        });
        self.last = Some(frame.index);
        Ok(out)
    }
}

/// With `odometry_edges = "propagated"` an edge's information is the inverse of the unmodelled
/// floor plus its frames' covariances chained: along the line, three steps of variance 1e-4
/// add 3e-4 to the translation and (relative to 1 m steps) to the log scale, exactly; an edge
/// over the weak frame is far softer (its scale at the cap); no edge is firmer than the
/// fixed information. With `fixed`, every edge is `fixed_information()`.
#[test]
fn odometry_edges_carry_the_propagated_information_of_their_frames() {
    use flowloop::pipeline::{
        MAX_LOG_SCALE_VARIANCE, OdometryEdgeInformation, fixed_information, unmodelled_covariance,
    };
    let run = |edges: OdometryEdgeInformation| {
        let config = SlamConfig {
            keyframes: KeyframePolicy {
                min_parallax_px: 10.0,
                max_rotation_deg: 90.0,
                max_interval_s: 100.0,
            },
            odometry_edges: edges,
            loop_closure: LoopClosureKind::None,
            ..SlamConfig::default()
        };
        let mut slam = SlamBuilder::new(config)
            .odometry(Box::new(StraightOdometry {
                last: None,
                weak: FrameIndex(8),
            }))
            .build()
            .unwrap();
        for i in 0..13 {
            let pose = Se3::from_translation(Vec3::new(0.0, 0.0, i as f64));
            slam.process(&frame(i, pose)).unwrap();
        }
        slam.finish()
    };
    let fixed = run(OdometryEdgeInformation::Fixed);
    assert_eq!(fixed.edges.len(), 4);
    assert!(
        fixed
            .edges
            .iter()
            .all(|e| e.information == fixed_information())
    );

    let r = run(OdometryEdgeInformation::Propagated);
    // Keyframes 0, 3, 6, 9, 12: the edge 6 -> 9 spans the weak frame 8.
    assert_eq!(r.keyframes, [0, 3, 6, 9, 12].map(FrameIndex));
    let floor = unmodelled_covariance();
    for (k, e) in r.edges.iter().enumerate() {
        let info = &e.information;
        let firmer = fixed_information() - info;
        assert!(
            firmer.symmetric_eigen().eigenvalues.min() > -1e-6 * info.abs().max(),
            "edge {k} is firmer than the fixed information"
        );
        if k == 2 {
            for d in 0..6 {
                assert!(
                    info[(d, d)] < 0.02,
                    "weak edge, direction {d}: {}",
                    info[(d, d)]
                );
            }
            // The scale variance of an unmeasured step is capped.
            let cap = 1.0 / (MAX_LOG_SCALE_VARIANCE + floor[(6, 6)]);
            assert!((info[(6, 6)] / cap - 1.0).abs() < 1e-9, "{}", info[(6, 6)]);
        } else {
            for d in [2, 6] {
                let expected = 1.0 / (floor[(d, d)] + 3e-4);
                assert!(
                    (info[(d, d)] / expected - 1.0).abs() < 1e-9,
                    "edge {k}, direction {d}: {} vs {expected}",
                    info[(d, d)]
                );
            }
        }
    }
}
