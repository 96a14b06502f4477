//! Rerun recordings read back with the Python SDK of the same version (0.36.3).
//!
//! The pipeline runs on the first frames of KITTI 00 (`../shared/data/kitti/00-first100`) with
//! the geometric odometry and writes an `.rrd`; `viz/rrd_summary.py` reads it with
//! `rerun.experimental.RrdReader` and the test checks that every entity path listed in
//! `viz/README.md` is there and that the logged values are the pipeline's.
//!
//! Needs `python3` (or `$FLOWLOOP_PYTHON`) with `pip install "rerun-sdk[datafusion]==0.36.3"`.
//!
//! So that every entity of the README is logged, the run uses three test doubles (no loop
//! closer, pose-graph backend or dense-flow odometry exists in this crate yet):
//! - `OracleLoopCloser`: thumbnail descriptors (real cosine similarities) and loops between
//!   keyframes close in *ground truth*, measured from ground truth;
//! - `SpreadBackend`: moves the keyframes from the newest loop's query on so that the loop edge
//!   holds exactly (a rigid correction, enough to make the graph update visible);
//! - `SplatFlow`: the geometric odometry plus a coarse dense flow field averaged from its inlier
//!   tracks.

#![cfg(feature = "rerun")]
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{shared_data, tempdir};
use flowloop::eval::{LoopCriteria, evaluate_loops};
use flowloop::formats::FlowField;
use flowloop::geometry::{Mat3, Mat7, Se3, Sim3, Vec3};
use flowloop::input::{Frame, FrameIndex, KittiSequence};
use flowloop::odometry::{
    GeometricConfig, GeometricOdometry, Odometry, OdometryError, OdometryEstimate,
};
use flowloop::pipeline::{
    FrameOutput, GraphBackend, GraphEdge, GraphReport, KeyframeId, Observer, Slam, SlamBuilder,
    SlamConfig,
};
use flowloop::place_recognition::{KeyframeInfo, LoopCloser, LoopClosure, PlaceError};
use flowloop::viz::{RerunObserver, RerunOptions, RerunSink, RunContents, paths, review_layout};
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};

const FRAMES: usize = 20;

fn python() -> String {
    std::env::var("FLOWLOOP_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn crate_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `rerun rrd verify FILE` through the Python package's CLI.
fn rrd_verify(rrd: &Path) {
    let out = Command::new(python())
        .args(["-m", "rerun", "rrd", "verify"])
        .arg(rrd)
        .output()
        .expect("run python (set FLOWLOOP_PYTHON)");
    assert!(
        out.status.success(),
        "rerun rrd verify failed (needs pip install \"rerun-sdk[datafusion]==0.36.3\"): {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The JSON summary of `viz/rrd_summary.py` with the rows of `entities`.
fn summary(rrd: &Path, entities: &[&str]) -> Value {
    let out = Command::new(python())
        .arg(crate_root().join("viz/rrd_summary.py"))
        .arg(rrd)
        .args(entities)
        .output()
        .expect("run python (set FLOWLOOP_PYTHON)");
    assert!(
        out.status.success(),
        "viz/rrd_summary.py failed (needs pip install \"rerun-sdk[datafusion]==0.36.3\"): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("summary JSON")
}

/// Entity paths in the table of `viz/README.md` (first column, in backticks).
fn readme_paths() -> Vec<String> {
    let text = std::fs::read_to_string(crate_root().join("viz/README.md")).unwrap();
    let paths: Vec<String> = text
        .lines()
        .filter_map(|l| {
            let cell = l.strip_prefix('|')?.split('|').next()?.trim();
            Some(cell.strip_prefix('`')?.strip_suffix('`')?.to_string())
        })
        .collect();
    assert!(paths.len() >= 20, "README table has {} paths", paths.len());
    paths
}

/// Checks that every view of the recording's blueprint selects entities, and that every entity
/// path its contents name is in the recording (the blueprint has panels only for data the run
/// has). Returns the view names in blueprint order.
fn assert_views_have_data(s: &Value) -> Vec<String> {
    let entities = s["entities"].as_object().unwrap();
    let views = s["views"].as_array().unwrap();
    assert!(!views.is_empty(), "no views in the blueprint");
    let mut names = Vec::new();
    for v in views {
        let name = v["name"].as_str().unwrap().to_string();
        let selected = v["entities"].as_array().unwrap();
        assert!(!selected.is_empty(), "view {name:?} shows no data: {v}");
        for q in v["queries"].as_array().unwrap() {
            let q = q.as_str().unwrap();
            let path = q
                .strip_prefix("+ /")
                .unwrap_or_else(|| panic!("query {q:?}"));
            assert!(
                entities.contains_key(path),
                "view {name:?} names {path}, which the recording lacks"
            );
        }
        names.push(name);
    }
    names
}

/// `flowloop run synth` (30 frames, 160 x 120, images every frame) with `backend`: its
/// recording's summary.
fn synth_recording(backend: &str, entities: &[&str]) -> Value {
    let dir = tempdir();
    let rrd = dir.path().join(format!("{backend}.rrd"));
    let out = Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args([
            "run", "synth", "--frames", "30", "--width", "160", "--height", "120",
        ])
        .args(["--odometry", backend, "--rrd-images-every", "1", "--rrd"])
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "flowloop run --odometry {backend} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    summary(&rrd, entities)
}

/// The view names `review_layout` gives a short synthetic run with ground truth, the raw
/// closer's descriptors, no loop and images (and the event log when the odometry lost the
/// tracking).
fn expected_views(dense_flow: bool, odometry_lost: bool) -> Vec<String> {
    let contents = RunContents {
        ground_truth: true,
        dense_flow,
        descriptors: true,
        loop_closer: true,
        loops: false,
        rejections: false,
        images: true,
        odometry_lost,
    };
    review_layout(&contents, None)
        .views()
        .iter()
        .map(|v| v.name.to_string())
        .collect()
}

fn rows<'a>(s: &'a Value, entity: &str) -> &'a [Value] {
    s["rows"][entity].as_array().unwrap()
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The single strip of a `LineStrips3D` row as points.
fn strip(row: &Value) -> Vec<Vec3> {
    let strips = row["LineStrips3D:strips"].as_array().unwrap();
    assert_eq!(strips.len(), 1);
    strips[0]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let p = f64s(p);
            Vec3::new(p[0], p[1], p[2])
        })
        .collect()
}

fn assert_points_eq(a: &[Vec3], b: &[Vec3], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (p, q)) in a.iter().zip(b).enumerate() {
        assert!((p - q).norm() < tol, "{what}[{i}]: {p:?} vs {q:?}");
    }
}

/// Umeyama alignment the explicit way: RMS of `y - (s R x + t)` for the best similarity.
fn aligned_rmse(xs: &[Vec3], ys: &[Vec3]) -> f64 {
    let n = xs.len() as f64;
    let mx = xs.iter().sum::<Vec3>() / n;
    let my = ys.iter().sum::<Vec3>() / n;
    let var_x = xs.iter().map(|x| (x - mx).norm_squared()).sum::<f64>() / n;
    let cov = xs
        .iter()
        .zip(ys)
        .map(|(x, y)| (y - my) * (x - mx).transpose())
        .sum::<Mat3>()
        / n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut s = Mat3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let c = (Mat3::from_diagonal(&svd.singular_values) * s).trace() / var_x;
    let t = my - c * r * mx;
    (xs.iter()
        .zip(ys)
        .map(|(x, y)| (y - (c * r * x + t)).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
}

// ---------------------------------------------------------------- test doubles

/// Zero-mean 16x8 thumbnail of the gray image.
fn thumbnail(frame: &Frame) -> Vec<f32> {
    let g = frame.image.to_gray();
    let small = image::imageops::resize(&g, 16, 8, image::imageops::FilterType::Triangle);
    let v: Vec<f32> = small.as_raw().iter().map(|&p| f32::from(p)).collect();
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    v.iter().map(|p| p - mean).collect()
}

#[derive(Clone, Default)]
struct Descriptors(Arc<Mutex<Vec<Vec<f32>>>>);

/// Loops between keyframes at least `min_gap` frames apart whose ground-truth positions are
/// within `radius` metres; the best thumbnail match among them wins, measured from ground truth.
struct OracleLoopCloser {
    keyframes: Vec<(FrameIndex, Se3)>,
    descriptors: Vec<Vec<f32>>,
    shared: Descriptors,
    min_gap: usize,
    radius: f64,
}

impl LoopCloser for OracleLoopCloser {
    fn name(&self) -> &'static str {
        "oracle"
    }

    fn process_keyframe(
        &mut self,
        kf: &KeyframeInfo,
        frame: &Frame,
    ) -> Result<Vec<LoopClosure>, PlaceError> {
        let gt = frame.world_from_cam.ok_or(PlaceError::BadFrame {
            index: frame.index,
            message: "the oracle needs ground truth".into(),
        })?;
        let d = thumbnail(frame);
        let cos = |a: &[f32], b: &[f32]| {
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
            let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
            dot / (na * nb)
        };
        let best = self
            .keyframes
            .iter()
            .zip(&self.descriptors)
            .filter(|((fi, g), _)| {
                kf.frame_index - *fi >= self.min_gap
                    && (g.translation - gt.translation).norm() < self.radius
            })
            .map(|((fi, g), dd)| (*fi, *g, cos(&d, dd)))
            .max_by(|a, b| a.2.total_cmp(&b.2));
        let loops = best
            .map(|(fi, g, score)| LoopClosure {
                query: kf.frame_index,
                matched: fi,
                matched_from_query: Sim3::from(g.inverse() * gt),
                information: Mat7::identity() * 1e3,
                score,
                inliers: 0,
            })
            .into_iter()
            .collect();
        self.keyframes.push((kf.frame_index, gt));
        self.descriptors.push(d.clone());
        self.shared.0.lock().unwrap().push(d);
        Ok(loops)
    }

    fn descriptor(&self, id: KeyframeId) -> Option<&[f32]> {
        self.descriptors.get(id.get()).map(Vec::as_slice)
    }
}

/// Spreads the correction that makes the newest loop edge exact over the keyframes between its
/// two ends (geodesic blend from none at the matched keyframe to all of it at the query) and
/// applies all of it to later keyframes: the classic loop-error distribution, enough to move
/// earlier frames.
struct SpreadBackend;

impl GraphBackend for SpreadBackend {
    fn optimize(&mut self, poses: &mut [Sim3], edges: &[GraphEdge]) -> Result<GraphReport, String> {
        let e = edges
            .iter()
            .rev()
            .find(|e| e.is_loop())
            .ok_or("no loop edge")?;
        let (from, to) = (e.from.get(), e.to.get());
        let target = poses[from] * e.measurement;
        let correction = target * poses[to].inverse();
        let span = (to - from) as f64;
        for (k, p) in poses.iter_mut().enumerate().skip(from + 1) {
            let alpha = ((k - from) as f64 / span).min(1.0);
            *p = Sim3::identity().interpolate(&correction, alpha) * *p;
        }
        Ok(GraphReport {
            iterations: 1,
            ..GraphReport::default()
        })
    }
}

/// The geometric odometry with a dense flow field: the mean inlier displacement per 16-pixel
/// cell (zero where a cell has no inlier).
struct SplatFlow(GeometricOdometry);

impl Odometry for SplatFlow {
    fn name(&self) -> &'static str {
        "geometric+splat"
    }

    fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
        const CELL: usize = 16;
        let mut est = self.0.track(frame)?;
        if let Some(e) = est.as_mut() {
            let (w, h) = (
                (frame.intrinsics.width as usize).div_ceil(CELL),
                (frame.intrinsics.height as usize).div_ceil(CELL),
            );
            let mut sum = vec![(0.0f32, 0.0f32, 0u32); w * h];
            for c in e.correspondences.iter().filter(|c| c.inlier) {
                let (x, y) = (
                    c.reference[0] as usize / CELL,
                    c.reference[1] as usize / CELL,
                );
                if x < w && y < h {
                    let s = &mut sum[y * w + x];
                    s.0 += (c.current[0] - c.reference[0]) / CELL as f32;
                    s.1 += (c.current[1] - c.reference[1]) / CELL as f32;
                    s.2 += 1;
                }
            }
            let mut flow = FlowField::zeros(w, h);
            for (i, s) in sum.iter().enumerate() {
                if s.2 > 0 {
                    flow.set(i % w, i / w, (s.0 / s.2 as f32, s.1 / s.2 as f32));
                }
            }
            e.flow = Some(flow);
        }
        Ok(est)
    }
}

/// Camera positions of every frame so far, recorded at frame `index`.
type Snapshot = (FrameIndex, Vec<Vec3>);

/// Records `slam.trajectory()` whenever the graph was optimised.
#[derive(Clone, Default)]
struct Capture(Arc<Mutex<Vec<Snapshot>>>);

impl Observer for Capture {
    fn on_frame(&mut self, _frame: &Frame, out: &FrameOutput, slam: &Slam) {
        if out.graph_updated {
            let t = slam.trajectory();
            self.0
                .lock()
                .unwrap()
                .push((out.index, t.poses().iter().map(|p| p.translation).collect()));
        }
    }
}

// ---------------------------------------------------------------- tests

#[test]
fn kitti_recording_holds_every_readme_entity_with_the_pipelines_values() {
    let dir = tempdir();
    let rrd = dir.path().join("kitti.rrd");
    // Images (and so tracks) every frame, so that each estimate's tracks can be checked; the
    // trajectories at every keyframe, so that each graph optimisation is shown at its frame.
    // Loops are judged by a stricter rule than the oracle's (9 m), so that some of its loops
    // count as wrong.
    let loop_criteria = LoopCriteria {
        max_distance_m: 7.5,
        max_angle_deg: 30.0,
        min_frame_gap: 8,
    };
    let opts = RerunOptions {
        images_every: 1,
        trajectory_every: 1,
        loop_criteria,
        ..RerunOptions::default()
    };
    let (observer, handle) = RerunObserver::new(RerunSink::File(rrd.clone()), opts).unwrap();
    let descriptors = Descriptors::default();
    let capture = Capture::default();
    let config = SlamConfig {
        ground_truth_scale: true,
        ..SlamConfig::default()
    };
    let mut slam = SlamBuilder::new(config)
        .odometry(Box::new(SplatFlow(GeometricOdometry::new(
            GeometricConfig {
                ground_truth_scale: true,
                ..GeometricConfig::default()
            },
        ))))
        .loop_closer(Box::new(OracleLoopCloser {
            keyframes: Vec::new(),
            descriptors: Vec::new(),
            shared: descriptors.clone(),
            min_gap: 8,
            radius: 9.0,
        }))
        .graph_backend(Box::new(SpreadBackend))
        .observer(Box::new(observer))
        .observer(Box::new(capture.clone()))
        .build()
        .unwrap();
    let seq = KittiSequence::open(&shared_data("kitti/00-first100"), 0).unwrap();
    let mut outputs = Vec::new();
    for frame in seq.take(FRAMES) {
        outputs.push(slam.process(&frame.unwrap()).unwrap());
    }
    let result = slam.finish();
    handle.finish().unwrap();

    rrd_verify(&rrd);
    let s = summary(
        &rrd,
        &[
            paths::CAMERA,
            paths::TRACKS,
            paths::ESTIMATED,
            paths::GROUND_TRUTH,
            paths::LOOPS,
            paths::LOOP_EDGES,
            paths::SIMILARITY,
            paths::ATE,
            paths::LOOP_COUNT,
            paths::KEYFRAME_COUNT,
            paths::LOOP_PRECISION,
            paths::LOOP_RECALL,
        ],
    );
    assert_eq!(s["sdk_version"], "0.36.3");
    assert_eq!(s["recordings"], serde_json::json!(["flowloop"]));
    assert_eq!(
        s["blueprints"], 1,
        "the blueprint travels with the recording"
    );
    assert!(
        s["static"]
            .as_array()
            .unwrap()
            .contains(&Value::from(paths::WORLD))
    );

    // Every view of the blueprint shows data of this run, and the run has every view.
    let views = assert_views_have_data(&s);
    assert_eq!(views.len(), 14, "{views:?}");

    // Every entity path of the README is in the recording.
    let entities = s["entities"].as_object().unwrap();
    let missing: Vec<String> = readme_paths()
        .into_iter()
        .filter(|p| !entities.contains_key(p))
        .collect();
    assert!(
        missing.is_empty(),
        "missing {missing:?}; recorded {:?}",
        entities.keys()
    );

    // The run exercised what it was meant to.
    let loops = result.loop_closures.len();
    assert!(loops >= 1, "no loop closure in {FRAMES} frames");
    assert!(outputs.iter().any(|o| o.graph_updated));
    let keyframes = result.keyframes.len();

    // Camera pose of every frame, as returned by process() (f32 storage).
    let cam = rows(&s, paths::CAMERA);
    assert_eq!(cam.len(), FRAMES);
    for (row, out) in cam.iter().zip(&outputs) {
        assert_eq!(row["frame"], out.index.get());
        let t = f64s(&row["Transform3D:translation"][0]);
        let q = f64s(&row["Transform3D:quaternion"][0]);
        let p = out.world_from_cam;
        assert!(
            (Vec3::new(t[0], t[1], t[2]) - p.translation).norm() < 1e-4,
            "frame {}",
            out.index
        );
        let c = p.rotation.quaternion().coords;
        let dot = (q[0] * c.x + q[1] * c.y + q[2] * c.z + q[3] * c.w).abs();
        assert!(
            dot > 1.0 - 1e-6,
            "frame {}: quaternion {q:?} vs {c:?}",
            out.index
        );
    }

    // One track segment per correspondence of each estimate.
    let tracks = rows(&s, paths::TRACKS);
    let with_estimate: Vec<&FrameOutput> =
        outputs.iter().filter(|o| o.odometry.is_some()).collect();
    assert_eq!(tracks.len(), with_estimate.len());
    for (row, out) in tracks.iter().zip(&with_estimate) {
        let n = out.odometry.as_ref().unwrap().correspondences.len();
        assert_eq!(row["frame"], out.index.get());
        assert_eq!(row["LineStrips2D:strips"].as_array().unwrap().len(), n);
    }

    // The estimated trajectory is re-logged after each graph optimisation, at the corrected
    // poses, and at the end as the final result.
    let est = rows(&s, paths::ESTIMATED);
    let captured = capture.0.lock().unwrap().clone();
    assert!(!captured.is_empty());
    for (frame, positions) in &captured {
        let row = est
            .iter()
            .rfind(|r| r["frame"] == frame.get())
            .unwrap_or_else(|| panic!("no estimated trajectory at frame {frame}"));
        assert_points_eq(&strip(row), positions, 1e-4, "re-logged trajectory");
    }
    let last = est.last().unwrap();
    assert_eq!(last["frame"], FRAMES - 1);
    let final_positions: Vec<Vec3> = result
        .trajectory
        .poses()
        .iter()
        .map(|p| p.translation)
        .collect();
    assert_points_eq(&strip(last), &final_positions, 1e-4, "final trajectory");

    // ATE so far at the last frame = explicit Umeyama alignment of the final trajectory.
    let gt: Vec<Vec3> = result
        .ground_truth
        .as_ref()
        .unwrap()
        .poses()
        .iter()
        .map(|p| p.translation)
        .collect();
    let ate_rows = rows(&s, paths::ATE);
    let logged = f64s(&ate_rows.last().unwrap()["Scalars:scalars"])[0];
    let expected = aligned_rmse(&final_positions, &gt);
    eprintln!("ATE (Sim3) after {FRAMES} frames: logged {logged:.6} m, explicit {expected:.6} m");
    assert!(
        (logged - expected).abs() < 1e-6 * (1.0 + expected),
        "logged {logged} vs {expected}"
    );

    // The final ground truth is drawn in the run's frame: the ground truth mapped by the
    // similarity that best takes it onto the final estimate (the ATE's alignment, inverted).
    let u = flowloop::eval::umeyama(&gt, &final_positions, true).unwrap();
    let gt_in_run: Vec<Vec3> = gt
        .iter()
        .map(|g| u.rotation * (g * u.scale) + u.translation)
        .collect();
    let gt_rows = rows(&s, paths::GROUND_TRUTH);
    assert_points_eq(
        &strip(gt_rows.last().unwrap()),
        &gt_in_run,
        1e-4,
        "ground truth in the run's frame",
    );

    // Loops: one marker and one segment per loop edge at the end, counts as in the result.
    let loop_edges = result.edges.iter().filter(|e| e.is_loop()).count();
    let markers = rows(&s, paths::LOOPS).last().unwrap()["Points3D:positions"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(markers, loop_edges);
    let segments = rows(&s, paths::LOOP_EDGES).last().unwrap()["LineStrips3D:strips"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(segments, loop_edges);
    let count = f64s(&rows(&s, paths::LOOP_COUNT).last().unwrap()["Scalars:scalars"])[0];
    assert_eq!(count, loops as f64);
    let kf_count = f64s(&rows(&s, paths::KEYFRAME_COUNT).last().unwrap()["Scalars:scalars"])[0];
    assert_eq!(kf_count, keyframes as f64);

    // Precision and recall at the last keyframe = the evaluation of the whole run.
    let gt_poses = result.ground_truth.as_ref().unwrap().poses().to_vec();
    // The run starts at frame 0, so a frame index is the position in the trajectory.
    let loops_qm: Vec<(usize, usize)> = result
        .loop_closures
        .iter()
        .map(|l| (l.query.get(), l.matched.get()))
        .collect();
    let rejected_qm: Vec<(usize, usize)> = result
        .rejected_candidates
        .iter()
        .map(|c| (c.query.get(), c.matched.get()))
        .collect();
    let keyframe_positions: Vec<usize> = result.keyframes.iter().map(|k| k.get()).collect();
    let eval = evaluate_loops(
        &gt_poses,
        &keyframe_positions,
        &loops_qm,
        &rejected_qm,
        &loop_criteria,
    )
    .unwrap();
    eprintln!("{eval}");
    let last_scalar = |p: &str| f64s(&rows(&s, p).last().unwrap()["Scalars:scalars"])[0];
    let (precision, recall) = (eval.precision.unwrap(), eval.recall.unwrap());
    assert!(eval.correct >= 1 && eval.revisits >= 1, "{eval}");
    assert!((last_scalar(paths::LOOP_PRECISION) - precision).abs() < 1e-12);
    assert!((last_scalar(paths::LOOP_RECALL) - recall).abs() < 1e-12);

    // Similarity matrix: keyframes x keyframes cosine similarities of the loop closer's
    // descriptors.
    let sim = rows(&s, paths::SIMILARITY).last().unwrap()["Tensor:data"][0].clone();
    let shape: Vec<u64> = sim["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(shape, vec![keyframes as u64, keyframes as u64]);
    let buffer = sim["buffer"].as_array().map_or_else(
        || sim["buffer"].as_object().unwrap().values().next().unwrap(),
        |_| &sim["buffer"],
    );
    let values = f64s(buffer);
    let d = descriptors.0.lock().unwrap().clone();
    assert_eq!(d.len(), keyframes);
    for i in 0..keyframes {
        for j in 0..keyframes {
            let dot: f32 = d[i].iter().zip(&d[j]).map(|(a, b)| a * b).sum();
            let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let cos = f64::from(dot / (n(&d[i]) * n(&d[j])));
            let got = values[i * keyframes + j];
            assert!(
                (got - cos).abs() < 1e-5,
                "similarity[{i}][{j}] {got} vs {cos}"
            );
        }
    }
}

#[test]
fn flowloop_run_writes_a_verified_recording() {
    let dir = tempdir();
    let rrd = dir.path().join("cli.rrd");
    let out = Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["run", "kitti"])
        .arg(shared_data("kitti/00-first100"))
        .args(["--max-frames", "6", "--rrd"])
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "flowloop run failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    rrd_verify(&rrd);
    let s = summary(&rrd, &[paths::CAMERA]);
    assert_eq!(s["blueprints"], 1);
    assert_eq!(rows(&s, paths::CAMERA).len(), 6);
    // Without a loop in 6 frames or dense flow, everything else of the README is there
    // (the raw closer's thumbnails give the similarity matrix).
    let entities = s["entities"].as_object().unwrap();
    let conditional = [
        paths::FLOW,
        paths::LOOPS,
        paths::LOOP_EDGES,
        paths::MAP_LOOPS,
        paths::MAP_LOOP_EDGES,
        paths::EVENTS,
        paths::LOOP_SCORE,
    ];
    for p in readme_paths() {
        assert_eq!(
            entities.contains_key(&p),
            !conditional.contains(&p.as_str()),
            "{p}"
        );
    }
}

/// Processes whose command line contains `needle` (from `/proc`).
fn processes_with(needle: &str) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(needle) {
            found.push((pid, cmd));
        }
    }
    found
}

/// A Rerun server saving what it receives (`python -m rerun --port P --save FILE`), in a
/// process group of its own: the Python wrapper starts the viewer binary, which survives a
/// TERM to the wrapper alone. Stopping (or dropping) it sends TERM to the whole group, so that
/// the binary finishes the file, and KILL to what is left after 20 s.
struct SavingServer {
    child: std::process::Child,
    stopped: bool,
}

impl SavingServer {
    fn start(port: u16, rrd: &Path, log: &Path) -> Self {
        use std::os::unix::process::CommandExt;
        let child = Command::new(python())
            .args(["-m", "rerun", "--port", &port.to_string(), "--save"])
            .arg(rrd)
            .process_group(0)
            .stdout(std::fs::File::create(log).unwrap())
            .stderr(std::fs::File::create(log.with_extension("err")).unwrap())
            .spawn()
            .expect("start `python3 -m rerun` (pip install \"rerun-sdk[datafusion]==0.36.3\")");
        let mut server = Self {
            child,
            stopped: false,
        };
        // Wait until it listens.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            if std::time::Instant::now() > deadline {
                server.stop_group();
                panic!(
                    "rerun server did not listen on {port}: {}",
                    std::fs::read_to_string(log.with_extension("err")).unwrap_or_default()
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        server
    }

    /// Processes of the server's group still running (`/proc/PID/stat` field 5).
    fn group_members(&self) -> Vec<u32> {
        let pgid = self.child.id().to_string();
        let mut members = Vec::new();
        for entry in std::fs::read_dir("/proc").unwrap().flatten() {
            let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
                continue;
            };
            // After the command in parentheses: state, ppid, pgrp.
            let Some(rest) = stat.rsplit_once(") ").map(|(_, r)| r) else {
                continue;
            };
            let fields: Vec<&str> = rest.split_whitespace().collect();
            if fields.first() != Some(&"Z") && fields.get(2) == Some(&pgid.as_str()) {
                members.push(pid);
            }
        }
        members
    }

    fn stop_group(&mut self) {
        if self.stopped {
            return;
        }
        self.stopped = true;
        let group = format!("-{}", self.child.id());
        let _ = Command::new("kill").args(["-TERM", "--", &group]).status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        loop {
            let _ = self.child.try_wait();
            if self.group_members().is_empty() {
                break;
            }
            if std::time::Instant::now() > deadline {
                let _ = Command::new("kill").args(["-KILL", "--", &group]).status();
                let _ = self.child.wait();
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let _ = self.child.try_wait();
    }

    fn stop(mut self) {
        self.stop_group();
    }
}

impl Drop for SavingServer {
    fn drop(&mut self) {
        self.stop_group();
    }
}

#[test]
fn flowloop_run_streams_to_a_viewer_with_connect() {
    let dir = tempdir();
    let rrd = dir.path().join("received.rrd");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let server = SavingServer::start(port, &rrd, &dir.path().join("server.log"));
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let out = Command::new(env!("CARGO_BIN_EXE_flowloop"))
        .args(["run", "kitti"])
        .arg(shared_data("kitti/00-first100"))
        .args(["--max-frames", "3", "--connect", &url])
        .output()
        .unwrap();
    // flowloop returns once the server has the data; give it a moment to write it.
    std::thread::sleep(std::time::Duration::from_secs(1));
    server.stop();
    // Neither the wrapper nor the viewer binary it started outlives the test.
    let left = processes_with(&rrd.display().to_string());
    assert!(left.is_empty(), "rerun server processes left: {left:?}");
    assert!(
        out.status.success(),
        "flowloop run --connect failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&rrd, &[paths::CAMERA]);
    assert_eq!(s["recordings"], serde_json::json!(["flowloop"]));
    assert_eq!(s["blueprints"], 1);
    assert_eq!(rows(&s, paths::CAMERA).len(), 3);
}

#[test]
fn blueprint_views_have_data_with_the_geometric_backend() {
    let s = synth_recording("geometric", &[paths::CAMERA]);
    assert_eq!(s["blueprints"], 1);
    let views = assert_views_have_data(&s);
    // A whole lap in 30 frames at 160x120 moves 13 m per frame: the geometric odometry loses
    // the tracking on every frame, and the event log says so.
    assert_eq!(views, expected_views(false, true));
    assert!(!views.iter().any(|v| v == "dense flow"), "{views:?}");
    assert!(!s["entities"].as_object().unwrap().contains_key(paths::FLOW));
    assert_eq!(rows(&s, paths::CAMERA).len(), 30);
}

#[test]
fn blueprint_views_have_data_with_the_learned_backend() {
    let s = synth_recording("learned", &[paths::CAMERA, paths::FLOW]);
    assert_eq!(s["blueprints"], 1);
    let views = assert_views_have_data(&s);
    // The learned backend's default is the flow-guided geometric one: the network's flow
    // carries most of these 13 m steps, but the tracking is still lost on some of them, so
    // the event log is there too.
    assert_eq!(views, expected_views(true, true));
    // Dense flow on every frame with an estimate (all but the first), images every frame.
    assert_eq!(rows(&s, paths::FLOW).len(), 29);
}

#[test]
fn bad_sinks_give_errors_naming_them() {
    let dir = tempdir();
    let missing = dir.path().join("no/such/dir/run.rrd");
    let err = RerunObserver::new(RerunSink::File(missing.clone()), RerunOptions::default())
        .err()
        .expect("a file in a missing directory cannot be created");
    assert!(
        matches!(err, flowloop::viz::VizError::Open { .. }),
        "{err:?}"
    );
    assert!(
        err.to_string().contains(&missing.display().to_string()),
        "{err}"
    );

    let err = RerunObserver::new(
        RerunSink::Connect("localhost:9876".into()),
        RerunOptions::default(),
    )
    .err()
    .expect("not a rerun+http URL");
    assert!(err.to_string().contains("localhost:9876"), "{err}");

    let opts = RerunOptions {
        application_id: String::new(),
        ..RerunOptions::default()
    };
    let err = RerunObserver::new(RerunSink::File(dir.path().join("ok.rrd")), opts)
        .err()
        .expect("empty application id");
    assert!(
        matches!(err, flowloop::viz::VizError::ApplicationId { .. }),
        "{err:?}"
    );
}
