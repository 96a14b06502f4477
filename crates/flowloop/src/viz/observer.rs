//! [`RerunObserver`]: the pipeline [`Observer`] that writes a Rerun recording.

use super::blueprint::{RunContents, SceneBounds, review_layout, send_blueprint};
use super::color::FlowColorWheel;
use super::convert::{pinhole, transform_se3, vec3};
use super::{RerunOptions, RerunSink, RunningSim3Ate, VizError, paths};
use crate::eval::RunningLoopEvaluation;
use crate::geometry::{PinholeIntrinsics, Se3, Sim3, Trajectory, Vec3};
use crate::input::{Frame, FrameImage, FrameIndex};
use crate::odometry::OdometryEstimate;
use crate::pipeline::{FrameOutput, GraphEdge, KeyframeId, Observer, Slam, SlamResult};
use crate::place_recognition::{LoopClosure, RejectedCandidate};
use image::imageops::FilterType;
use rerun::external::glam;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The first logging error, shared between the observer and its handle.
type ErrorSlot = Arc<Mutex<Option<VizError>>>;

/// Estimated (loop-corrected) trajectory: blue.
const ESTIMATED_COLOR: [u8; 3] = [50, 130, 255];
/// Ground truth: mid gray (visible on light and dark themes).
const GROUND_TRUTH_COLOR: [u8; 3] = [140, 140, 140];
/// Odometry only: magenta.
const ODOMETRY_COLOR: [u8; 3] = [235, 70, 200];
/// Keyframes: pale blue, tiny (samples of the estimated trajectory).
const KEYFRAME_COLOR: [u8; 3] = [150, 195, 255];
/// Current camera on the map: orange (visible on light and dark themes).
const CAMERA_COLOR: [u8; 3] = [255, 140, 0];
/// Accepted loop edge: green.
const LOOP_COLOR: [u8; 3] = [0, 220, 90];
/// Loop edge rejected by the robust solver: red.
const REJECTED_COLOR: [u8; 3] = [240, 40, 40];
const OUTLIER_COLOR: [u8; 3] = [128, 128, 128];
/// Draw order of the ground truth on the map; odometry, estimated and loop markers above it.
const MAP_TRACK_ORDER: f32 = 30.0;
/// Series of the `ms per stage` plot: names and colours.
const TIMING_SERIES: [(&str, &str, [u8; 3]); 4] = [
    (paths::ODOMETRY_MS, "odometry", [80, 160, 255]),
    (paths::PLACE_MS, "place recognition", [255, 170, 40]),
    (paths::GRAPH_MS, "pose graph", [0, 210, 120]),
    (paths::TOTAL_MS, "total", [230, 230, 230]),
];

/// The series of the loop evaluation plot: entity, name, colour.
const LOOP_SERIES: [(&str, &str, [u8; 3]); 2] = [
    (paths::LOOP_PRECISION, "precision", [0, 210, 120]),
    (paths::LOOP_RECALL, "recall", [255, 170, 40]),
];

/// The ground-truth positions `gt` in the run's frame: mapped by the similarity (Umeyama) that
/// best takes the ground truth `x` onto the estimate `y` of the same frames, the alignment of
/// the Sim(3) ATE, so that the map shows the estimate against the ground truth at its scale.
/// `gt` unchanged when the fit is degenerate (fewer than 3 frames, or collinear ones).
fn in_run_frame(gt: &[Vec3], x: &[Vec3], y: &[Vec3]) -> Vec<Vec3> {
    match crate::geometry::umeyama(x, y, true) {
        Ok(u) if x.len() >= 3 && u.scale.is_finite() && u.scale > 0.0 => {
            gt.iter().map(|g| u.transform_point(g)).collect()
        }
        _ => gt.to_vec(),
    }
}

/// The top-down map: the ground plane of the first camera.
#[derive(Clone, Copy, Debug)]
struct MapBasis {
    right: Vec3,
    forward: Vec3,
    up: Vec3,
}

impl MapBasis {
    /// From the first camera's pose: up is its `-y` axis, forward its `z` axis made horizontal.
    fn from_pose(p: &Se3) -> Self {
        let up = -(p.rotation * Vec3::y());
        let z = p.rotation * Vec3::z();
        let horizontal = z - up * z.dot(&up);
        let forward = if horizontal.norm() > 1e-9 {
            horizontal.normalize()
        } else {
            p.rotation * Vec3::x()
        };
        Self {
            right: forward.cross(&up),
            forward,
            up,
        }
    }

    /// Map coordinates of a world point: right, and backward (so forward is up on screen).
    fn project(&self, p: &Vec3) -> [f32; 2] {
        [p.dot(&self.right) as f32, -p.dot(&self.forward) as f32]
    }
}

/// Scalars of one entity waiting to be sent as columns.
#[derive(Default)]
struct Series {
    frames: Vec<i64>,
    times: Vec<f64>,
    values: Vec<f64>,
}

fn color(c: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(c[0], c[1], c[2])
}

/// Flushes and closes a recording; obtained with a [`RerunObserver`].
#[derive(Clone)]
pub struct RerunHandle {
    rec: rerun::RecordingStream,
    target: String,
    streaming: bool,
    flush_timeout: Duration,
    error: ErrorSlot,
}

impl RerunHandle {
    /// The recording stream (to log more entities next to the pipeline's).
    pub fn recording(&self) -> &rerun::RecordingStream {
        &self.rec
    }

    /// Flushes everything logged so far to the sink and closes file sinks (an `.rrd` is complete
    /// when this returns). Call it after [`Slam::finish`]; whatever is logged afterwards is
    /// dropped.
    ///
    /// # Errors
    /// [`VizError::Flush`] if the sink could not take the data (a streaming sink after
    /// [`RerunOptions::flush_timeout_s`]), or the first [`VizError::Log`] met while logging.
    pub fn finish(self) -> Result<(), VizError> {
        let flushed = if self.streaming {
            self.rec.flush_with_timeout(self.flush_timeout)
        } else {
            self.rec.flush_blocking()
        };
        flushed.map_err(|e| VizError::Flush {
            target: self.target.clone(),
            message: e.to_string(),
        })?;
        self.rec.finalize_deferred_sinks();
        let first = self.error.lock().ok().and_then(|mut g| g.take());
        match first {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

/// Logs every frame, keyframe, loop closure and graph optimisation of a [`Slam`] to Rerun (the
/// layout is in the [module docs](super)).
pub struct RerunObserver {
    rec: rerun::RecordingStream,
    opts: RerunOptions,
    error: ErrorSlot,
    streaming: bool,
    wheel: FlowColorWheel,
    logged_pinhole: Option<PinholeIntrinsics>,
    /// Frame index of every frame so far (increasing).
    frame_indices: Vec<FrameIndex>,
    /// Ground-truth position of every frame so far (`None` where the frame had none).
    ground_truth: Vec<Option<Vec3>>,
    /// Odometry-only position of every frame so far.
    odometry: Vec<Vec3>,
    map: Option<MapBasis>,
    /// The map's legend is logged (the end of a saved run): tracks are then unlabelled.
    legend: bool,
    ate: RunningSim3Ate,
    /// Loops against the ground truth so far (with ground truth and a loop closer).
    loop_eval: Option<RunningLoopEvaluation>,
    /// Unit descriptors of the keyframes that have one, in keyframe order.
    descriptors: Vec<Vec<f32>>,
    /// Lower triangle of the cosine similarity matrix of `descriptors` (row `i` has `i + 1`
    /// entries).
    similarity: Vec<Vec<f32>>,
    descriptors_since_log: usize,
    /// Keyframe number of the next descriptor to ask the pipeline for.
    next_descriptor: KeyframeId,
    /// Ground truth of the keyframes whose loop closing has not been logged yet (frame index,
    /// `world_from_cam`).
    keyframes_open: std::collections::VecDeque<(FrameIndex, Option<Se3>)>,
    /// Loop-closing results received and not logged yet: they are logged at the next frame's
    /// time, or at the end.
    closed: Vec<(FrameIndex, Vec<LoopClosure>, Vec<RejectedCandidate>)>,
    keyframes_since_trajectory: usize,
    graph_changed: bool,
    /// The graph moved the estimate since the trajectories were last logged.
    estimate_moved: bool,
    last_time: Option<(FrameIndex, f64)>,
    /// Scalars not sent yet, per entity.
    scalars: Vec<(&'static str, Series)>,
    frames_since_scalars: usize,
    contents: RunContents,
    blueprint_sent: bool,
}

impl RerunObserver {
    /// Opens a recording at `sink` and logs the static world frame; the blueprint follows once
    /// the run's contents are known (see the [module docs](super)).
    ///
    /// # Errors
    /// [`VizError::Open`] if the file cannot be created or the URL is not a Rerun proxy URL;
    /// [`VizError::ApplicationId`] for an empty application id.
    pub fn new(sink: RerunSink, opts: RerunOptions) -> Result<(Self, RerunHandle), VizError> {
        let app_id = rerun::ApplicationId::try_new(opts.application_id.clone()).map_err(|e| {
            VizError::ApplicationId {
                id: opts.application_id.clone(),
                message: e.to_string(),
            }
        })?;
        let mut builder = rerun::RecordingStreamBuilder::new(app_id);
        if let Some(name) = &opts.recording_name {
            builder = builder.recording_name(name.clone());
        }
        let opened = match &sink {
            RerunSink::File(path) => builder.save(path),
            RerunSink::Connect(url) => builder.connect_grpc_opts(url.clone()),
        };
        let rec = opened.map_err(|source| VizError::Open {
            target: sink.target(),
            source,
        })?;
        let streaming = matches!(sink, RerunSink::Connect(_));
        Ok(Self::with_stream(rec, sink.target(), streaming, opts))
    }

    /// An observer logging to an existing stream (a memory sink, a stream shared with other
    /// logging). `target` names the sink in errors; `streaming` selects the timed flush and
    /// sending the blueprint at the first odometry estimate instead of at the end.
    pub fn with_stream(
        rec: rerun::RecordingStream,
        target: String,
        streaming: bool,
        opts: RerunOptions,
    ) -> (Self, RerunHandle) {
        let error: ErrorSlot = Arc::new(Mutex::new(None));
        let handle = RerunHandle {
            rec: rec.clone(),
            target,
            streaming,
            flush_timeout: Duration::from_secs_f64(opts.flush_timeout_s.max(0.0)),
            error: error.clone(),
        };
        let this = Self {
            rec,
            opts,
            error,
            streaming,
            wheel: FlowColorWheel::new(),
            logged_pinhole: None,
            frame_indices: Vec::new(),
            ground_truth: Vec::new(),
            odometry: Vec::new(),
            map: None,
            legend: false,
            ate: RunningSim3Ate::new(),
            loop_eval: None,
            descriptors: Vec::new(),
            similarity: Vec::new(),
            descriptors_since_log: 0,
            next_descriptor: KeyframeId(0),
            keyframes_open: std::collections::VecDeque::new(),
            closed: Vec::new(),
            keyframes_since_trajectory: usize::MAX,
            graph_changed: false,
            estimate_moved: false,
            last_time: None,
            scalars: Vec::new(),
            frames_since_scalars: 0,
            contents: RunContents::default(),
            blueprint_sent: false,
        };
        if let Err(e) = this.rec.log_static(
            paths::WORLD,
            &rerun::ViewCoordinates::new(rerun::components::ViewCoordinates::RDF),
        ) {
            this.fail(paths::WORLD, e.to_string());
        }
        this.name_series(&TIMING_SERIES);
        (this, handle)
    }

    /// Names and colours the scalar series `series` (entity, name, colour) for plot legends.
    fn name_series(&self, series: &[(&str, &str, [u8; 3])]) {
        for &(entity, name, c) in series {
            if let Err(e) = self.rec.log_static(
                entity,
                &rerun::SeriesLines::new()
                    .with_names([name])
                    .with_colors([color(c)]),
            ) {
                self.fail(entity, e.to_string());
            }
        }
    }

    /// Keeps the first error for [`RerunHandle::finish`].
    fn fail(&self, entity: &str, message: String) {
        if let Ok(mut slot) = self.error.lock()
            && slot.is_none()
        {
            *slot = Some(VizError::Log {
                entity: entity.to_string(),
                message,
            });
        }
    }

    fn log<A: ?Sized + rerun::AsComponents>(&self, entity: &str, archetype: &A) {
        if let Err(e) = self.rec.log(entity, archetype) {
            self.fail(entity, e.to_string());
        }
    }

    /// Buffers a scalar at the current frame (sent by [`Self::flush_scalars`]).
    fn scalar(&mut self, entity: &'static str, value: f64) {
        let Some((index, time)) = self.last_time else {
            return;
        };
        let at = match self.scalars.iter().position(|(e, _)| *e == entity) {
            Some(i) => i,
            None => {
                self.scalars.push((entity, Series::default()));
                self.scalars.len() - 1
            }
        };
        let s = &mut self.scalars[at].1;
        s.frames.push(index.get() as i64);
        s.times.push(time);
        s.values.push(value);
    }

    /// Sends the buffered scalars, one chunk of columns per entity.
    fn flush_scalars(&mut self) {
        let pending = std::mem::take(&mut self.scalars);
        for (entity, s) in pending {
            if s.values.is_empty() {
                continue;
            }
            let columns = match rerun::Scalars::new(s.values).columns_of_unit_batches() {
                Ok(c) => c,
                Err(e) => {
                    self.fail(entity, e.to_string());
                    continue;
                }
            };
            let sent = self.rec.send_columns(
                entity,
                [
                    rerun::TimeColumn::new_sequence("frame", s.frames),
                    rerun::TimeColumn::new_duration_secs("time", s.times),
                ],
                columns,
            );
            if let Err(e) = sent {
                self.fail(entity, e.to_string());
            }
        }
        self.frames_since_scalars = 0;
    }

    fn set_time(&self, index: FrameIndex, timestamp: f64) {
        self.rec.set_time_sequence("frame", index.get() as i64);
        self.rec.set_duration_secs("time", timestamp);
    }

    /// Logged size for an image of `w x h`: the longer side at most `max_image_side`.
    fn logged_size(&self, w: u32, h: u32) -> (u32, u32) {
        let max = self.opts.max_image_side;
        let side = w.max(h);
        if max == 0 || side <= max {
            return (w, h);
        }
        let s = f64::from(max) / f64::from(side);
        let fit = |v: u32| ((f64::from(v) * s).round() as u32).max(1);
        (fit(w), fit(h))
    }

    fn log_gray(&self, entity: &str, img: &image::GrayImage) {
        self.log_pixels(
            entity,
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::L8,
        );
    }

    fn log_rgb(&self, entity: &str, img: &image::RgbImage) {
        self.log_pixels(
            entity,
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        );
    }

    fn log_pixels(
        &self,
        entity: &str,
        raw: &[u8],
        w: u32,
        h: u32,
        layout: image::ExtendedColorType,
    ) {
        let rgb = matches!(layout, image::ExtendedColorType::Rgb8);
        if let Some(q) = self.opts.jpeg_quality {
            let mut bytes = Vec::new();
            let encoded =
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, q.clamp(1, 100))
                    .encode(raw, w, h, layout);
            match encoded {
                Ok(()) => {
                    self.log(
                        entity,
                        &rerun::EncodedImage::new(bytes).with_media_type(rerun::MediaType::JPEG),
                    );
                    return;
                }
                // Fall through to raw pixels.
                Err(e) => self.fail(entity, format!("JPEG encoding: {e}")),
            }
        }
        let image = if rgb {
            rerun::Image::from_rgb24(raw.to_vec(), [w, h])
        } else {
            rerun::Image::from_l8(raw.to_vec(), [w, h])
        };
        self.log(entity, &image);
    }

    /// Logs the pinhole (when it changed) and the image; returns the scale from frame pixels to
    /// logged pixels.
    fn log_camera_image(&mut self, frame: &Frame) -> (f32, f32) {
        let (w, h) = (frame.image.width(), frame.image.height());
        let (lw, lh) = self.logged_size(w, h);
        let scaled = (lw, lh) != (w, h);
        let k = if scaled {
            frame.intrinsics.resized(lw, lh)
        } else {
            frame.intrinsics
        };
        if self.logged_pinhole != Some(k) {
            self.log(paths::IMAGE, &pinhole(&k));
            self.logged_pinhole = Some(k);
        }
        match &frame.image {
            FrameImage::Gray(g) if scaled => {
                self.log_gray(
                    paths::IMAGE,
                    &image::imageops::resize(g, lw, lh, FilterType::Triangle),
                );
            }
            FrameImage::Gray(g) => self.log_gray(paths::IMAGE, g),
            FrameImage::Rgb(c) if scaled => {
                self.log_rgb(
                    paths::IMAGE,
                    &image::imageops::resize(c, lw, lh, FilterType::Triangle),
                );
            }
            FrameImage::Rgb(c) => self.log_rgb(paths::IMAGE, c),
        }
        (lw as f32 / w.max(1) as f32, lh as f32 / h.max(1) as f32)
    }

    /// Sparse tracks as line segments reference -> current, inliers coloured by the flow wheel
    /// (normalised by the longest inlier), outliers gray; dense flow colour-coded.
    fn log_flow(&self, est: &OdometryEstimate, scale: (f32, f32)) {
        // Frame pixel (centre at integers) -> logged image space (corner at 0): (u + 0.5) * s.
        let to = |p: [f32; 2]| [(p[0] + 0.5) * scale.0, (p[1] + 0.5) * scale.1];
        let disp = |c: &crate::odometry::Correspondence| {
            (c.current[0] - c.reference[0], c.current[1] - c.reference[1])
        };
        let max_r = est
            .correspondences
            .iter()
            .filter(|c| c.inlier)
            .map(|c| {
                let (du, dv) = disp(c);
                du.hypot(dv)
            })
            .fold(0.0f32, f32::max)
            .max(1.0);
        let strips: Vec<[[f32; 2]; 2]> = est
            .correspondences
            .iter()
            .map(|c| [to(c.reference), to(c.current)])
            .collect();
        let colors: Vec<rerun::Color> = est
            .correspondences
            .iter()
            .map(|c| {
                let (du, dv) = disp(c);
                if c.inlier {
                    color(self.wheel.color(du, dv, max_r))
                } else {
                    color(OUTLIER_COLOR)
                }
            })
            .collect();
        self.log(
            paths::TRACKS,
            &rerun::LineStrips2D::new(strips)
                .with_colors(colors)
                .with_radii([rerun::Radius::new_ui_points(1.0)]),
        );
        if let Some(flow) = &est.flow {
            let img = self.wheel.render(flow);
            let (lw, lh) = match self.logged_pinhole {
                Some(k) => (k.width, k.height),
                None => (img.width(), img.height()),
            };
            if (lw, lh) == (img.width(), img.height()) {
                self.log_rgb(paths::FLOW, &img);
            } else {
                self.log_rgb(
                    paths::FLOW,
                    &image::imageops::resize(&img, lw, lh, FilterType::Triangle),
                );
            }
        }
    }

    fn project(&self, pts: &[Vec3]) -> Vec<[f32; 2]> {
        match &self.map {
            Some(m) => pts.iter().map(|p| m.project(p)).collect(),
            None => Vec::new(),
        }
    }

    /// A trajectory in 3-D and on the map, labelled; on the map, tracks with a higher
    /// `draw_order` are drawn over the others (the loop markers over all of them).
    fn log_track(
        &self,
        world: &str,
        map: &str,
        pts: &[Vec3],
        c: [u8; 3],
        label: &str,
        draw_order: f32,
    ) {
        if pts.len() < 2 {
            return;
        }
        let line: Vec<glam::Vec3> = pts.iter().map(vec3).collect();
        self.log(
            world,
            &rerun::LineStrips3D::new([line])
                .with_colors([color(c)])
                .with_radii([rerun::Radius::new_ui_points(1.5)]),
        );
        self.log(
            map,
            &rerun::LineStrips2D::new([self.project(pts)])
                .with_colors([color(c)])
                .with_radii([rerun::Radius::new_ui_points(1.5)])
                .with_labels([label])
                .with_show_labels(!self.legend)
                .with_draw_order(draw_order),
        );
    }

    fn log_estimated(&self, t: &Trajectory) {
        let pts: Vec<Vec3> = t.poses().iter().map(|p| p.translation).collect();
        self.log_track(
            paths::ESTIMATED,
            paths::MAP_ESTIMATED,
            &pts,
            ESTIMATED_COLOR,
            "estimated",
            MAP_TRACK_ORDER + 2.0,
        );
    }

    fn log_odometry(&self, pts: &[Vec3]) {
        self.log_track(
            paths::ODOMETRY,
            paths::MAP_ODOMETRY,
            pts,
            ODOMETRY_COLOR,
            "odometry only",
            MAP_TRACK_ORDER + 1.0,
        );
    }

    fn log_ground_truth(&self, pts: &[Vec3]) {
        self.log_track(
            paths::GROUND_TRUTH,
            paths::MAP_GROUND_TRUTH,
            pts,
            GROUND_TRUTH_COLOR,
            "ground truth",
            MAP_TRACK_ORDER,
        );
    }

    fn log_keyframes(&self, poses: impl Iterator<Item = Sim3>) {
        let pts: Vec<glam::Vec3> = poses.map(|p| vec3(&p.translation)).collect();
        self.log(
            paths::KEYFRAMES,
            &rerun::Points3D::new(pts)
                .with_colors([color(KEYFRAME_COLOR)])
                .with_radii([rerun::Radius::new_ui_points(1.5)]),
        );
    }

    /// Odometry-only position of frame `index`.
    fn odometry_at(&self, index: FrameIndex) -> Option<Vec3> {
        let i = self.frame_indices.binary_search(&index).ok()?;
        self.odometry.get(i).copied()
    }

    /// Loop closures of the keyframe graph, in 3-D and on the map: a marker at each loop
    /// edge's query keyframe (its current position) and, on demand, the edge from the query
    /// keyframe's odometry-only position (where odometry alone put it) to the matched
    /// keyframe's current position; green accepted, red rejected by the robust solver.
    fn log_loops(
        &self,
        keyframe_frames: &[FrameIndex],
        keyframe_poses: &[Sim3],
        edges: &[GraphEdge],
        rejected: &[usize],
    ) {
        let mut markers = Vec::new();
        let mut strips = Vec::new();
        let mut colors = Vec::new();
        for (i, e) in edges.iter().enumerate().filter(|(_, e)| e.is_loop()) {
            let (Some(m), Some(now), Some(q)) = (
                keyframe_poses.get(e.from.get()),
                keyframe_poses.get(e.to.get()),
                keyframe_frames
                    .get(e.to.get())
                    .and_then(|&f| self.odometry_at(f)),
            ) else {
                continue;
            };
            markers.push(now.translation);
            strips.push([q, m.translation]);
            colors.push(color(if rejected.contains(&i) {
                REJECTED_COLOR
            } else {
                LOOP_COLOR
            }));
        }
        if strips.is_empty() {
            return;
        }
        let marker_radius = rerun::Radius::new_ui_points(2.0);
        let edge_radius = rerun::Radius::new_ui_points(1.5);
        self.log(
            paths::LOOPS,
            &rerun::Points3D::new(markers.iter().map(vec3))
                .with_colors(colors.clone())
                .with_radii([marker_radius]),
        );
        let world: Vec<[glam::Vec3; 2]> = strips.iter().map(|[a, b]| [vec3(a), vec3(b)]).collect();
        self.log(
            paths::LOOP_EDGES,
            &rerun::LineStrips3D::new(world)
                .with_colors(colors.clone())
                .with_radii([edge_radius]),
        );
        if let Some(m) = &self.map {
            self.log(
                paths::MAP_LOOPS,
                &rerun::Points2D::new(markers.iter().map(|p| m.project(p)))
                    .with_colors(colors.clone())
                    .with_radii([marker_radius])
                    .with_draw_order(MAP_TRACK_ORDER + 10.0),
            );
            let map: Vec<[[f32; 2]; 2]> = strips
                .iter()
                .map(|[a, b]| [m.project(a), m.project(b)])
                .collect();
            self.log(
                paths::MAP_LOOP_EDGES,
                &rerun::LineStrips2D::new(map)
                    .with_colors(colors)
                    .with_radii([edge_radius]),
            );
        }
    }

    /// Appends a keyframe descriptor (unit-normalised) and its row of cosine similarities.
    fn add_descriptor(&mut self, d: &[f32]) {
        let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
        if !(norm.is_finite() && norm > 0.0) {
            return;
        }
        let unit: Vec<f32> = d.iter().map(|x| x / norm).collect();
        let mut row: Vec<f32> = self
            .descriptors
            .iter()
            .map(|p| {
                if p.len() == unit.len() {
                    p.iter().zip(&unit).map(|(a, b)| a * b).sum()
                } else {
                    f32::NAN
                }
            })
            .collect();
        row.push(1.0);
        self.descriptors.push(unit);
        self.similarity.push(row);
        self.descriptors_since_log += 1;
    }

    /// The similarity matrix (subsampled to at most `max_similarity_side`) as a tensor.
    fn log_similarity(&mut self) {
        let k = self.similarity.len();
        if k == 0 {
            return;
        }
        let stride = k.div_ceil(self.opts.max_similarity_side.max(1));
        let idx: Vec<usize> = (0..k).step_by(stride).collect();
        let m = idx.len();
        let mut data = Vec::with_capacity(m * m);
        for &a in &idx {
            for &b in &idx {
                let (hi, lo) = if a >= b { (a, b) } else { (b, a) };
                data.push(self.similarity[hi][lo]);
            }
        }
        let tensor = rerun::TensorData::new(
            vec![m as u64, m as u64],
            rerun::TensorBuffer::F32(data.into()),
        );
        self.log(
            paths::SIMILARITY,
            &rerun::Tensor::new(tensor)
                .with_dim_names(["keyframe", "keyframe"])
                .with_value_range([-1.0, 1.0]),
        );
        self.descriptors_since_log = 0;
    }

    fn event(&self, text: String) {
        self.log(
            paths::EVENTS,
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::INFO),
        );
    }

    /// Bounds of the finished run's trajectories, in the world and on the map.
    fn bounds(&self, tracks: &[&[Vec3]]) -> Option<SceneBounds> {
        let m = self.map?;
        let mut world = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
        let mut map = [[f64::INFINITY, f64::NEG_INFINITY]; 2];
        for p in tracks.iter().flat_map(|t| t.iter()) {
            for k in 0..3 {
                world[0][k] = world[0][k].min(p[k]);
                world[1][k] = world[1][k].max(p[k]);
            }
            let q = m.project(p);
            for k in 0..2 {
                map[k][0] = map[k][0].min(f64::from(q[k]));
                map[k][1] = map[k][1].max(f64::from(q[k]));
            }
        }
        if !world[0][0].is_finite() {
            return None;
        }
        // A margin of 8 % of the larger side (at least 1 m) around the map.
        let side = (map[0][1] - map[0][0]).max(map[1][1] - map[1][0]);
        let pad = (0.08 * side).max(1.0);
        for r in &mut map {
            r[0] -= pad;
            r[1] += pad;
        }
        Some(SceneBounds {
            map,
            world,
            up: [m.up.x, m.up.y, m.up.z],
        })
    }

    /// The map's legend, in its top-left corner: one labelled marker per colour that the map
    /// shows. From then on the map's tracks carry no labels of their own (they overlap where
    /// the estimate meets the ground truth).
    fn log_legend(&mut self, b: &SceneBounds, ground_truth: bool, result: &SlamResult) {
        let mut items = vec![("estimated", ESTIMATED_COLOR)];
        if ground_truth {
            items.push(("ground truth (aligned)", GROUND_TRUTH_COLOR));
        }
        items.push(("odometry only", ODOMETRY_COLOR));
        if result.edges.iter().any(|e| e.is_loop()) {
            items.push(("loop closure", LOOP_COLOR));
        }
        if !result.rejected_edges.is_empty() {
            items.push(("loop rejected", REJECTED_COLOR));
        }
        items.push(("camera", CAMERA_COLOR));
        let [x, y] = b.map;
        let step = 0.045 * (y[1] - y[0]);
        // Labels are centred on their markers: 12 % of the width in from the left edge keeps
        // the longest one inside the view.
        let positions = (0..items.len()).map(|i| {
            [
                (x[0] + 0.12 * (x[1] - x[0])) as f32,
                (y[0] + step * (i as f64 + 1.0)) as f32,
            ]
        });
        self.log(
            paths::MAP_LEGEND,
            &rerun::Points2D::new(positions)
                .with_colors(items.iter().map(|(_, c)| color(*c)))
                .with_labels(items.iter().map(|(l, _)| *l))
                .with_show_labels(true)
                .with_radii([rerun::Radius::new_ui_points(5.0)])
                .with_draw_order(MAP_TRACK_ORDER + 30.0),
        );
        self.legend = true;
    }

    fn send_blueprint(&mut self, bounds: Option<&SceneBounds>) {
        if self.blueprint_sent {
            return;
        }
        self.blueprint_sent = true;
        if let Err(e) = send_blueprint(&self.rec, &review_layout(&self.contents, bounds)) {
            self.fail("blueprint", e.to_string());
        }
    }

    /// Logs the loop-closing results received so far (see [`Observer::on_loop_closing`]): the
    /// loops and rejected candidates in the event log, and the loop precision and recall of the
    /// keyframes they close.
    fn log_closed(&mut self) {
        for (keyframe, loops, rejected) in std::mem::take(&mut self.closed) {
            for l in &loops {
                self.contents.loops = true;
                self.scalar(paths::LOOP_SCORE, f64::from(l.score));
                self.event(format!(
                    "loop: frame {} matched {} (score {:.3}, {} inliers, scale {:.3})",
                    l.query, l.matched, l.score, l.inliers, l.matched_from_query.scale
                ));
            }
            if !rejected.is_empty() {
                self.contents.rejections = true;
                let why: Vec<String> = rejected.iter().map(ToString::to_string).collect();
                self.log(
                    paths::EVENTS,
                    &rerun::TextLog::new(format!("candidates rejected: {}", why.join("; ")))
                        .with_level(rerun::TextLogLevel::DEBUG),
                );
            }
            // Keyframes before this one that got no result (a failed place recognition) are
            // evaluated without loops.
            while let Some(&(frame, gt)) = self.keyframes_open.front() {
                if frame > keyframe {
                    break;
                }
                self.keyframes_open.pop_front();
                let (l, r) = if frame == keyframe {
                    (loops.as_slice(), rejected.as_slice())
                } else {
                    (&[][..], &[][..])
                };
                self.evaluate_loops(frame, gt, l, r);
            }
        }
    }

    /// Adds keyframe `frame` (true pose `gt`) with its loops and rejected candidates to the loop
    /// evaluation and logs the precision and recall so far (once they are defined). A keyframe
    /// without ground truth is left out.
    fn evaluate_loops(
        &mut self,
        frame: FrameIndex,
        gt: Option<Se3>,
        loops: &[LoopClosure],
        rejected: &[RejectedCandidate],
    ) {
        let (Some(eval), Some(gt)) = (self.loop_eval.as_mut(), gt) else {
            return;
        };
        let loops: Vec<usize> = loops.iter().map(|l| l.matched.get()).collect();
        let rejected: Vec<usize> = rejected.iter().map(|c| c.matched.get()).collect();
        if let Err(e) = eval.push_keyframe(frame.get(), gt, &loops, &rejected) {
            // A match to a keyframe that had no ground truth: the evaluation stops.
            self.event(format!("loop evaluation stopped: {e}"));
            self.loop_eval = None;
            return;
        }
        let e = eval.evaluation();
        if let Some(p) = e.precision {
            self.scalar(paths::LOOP_PRECISION, p);
        }
        if let Some(r) = e.recall {
            self.scalar(paths::LOOP_RECALL, r);
        }
    }
}

impl Observer for RerunObserver {
    fn on_frame(&mut self, frame: &Frame, out: &FrameOutput, slam: &Slam) {
        let first = self.frame_indices.is_empty();
        self.set_time(out.index, out.timestamp);
        self.last_time = Some((out.index, out.timestamp));
        if first {
            self.map = Some(MapBasis::from_pose(&out.world_from_cam));
            self.contents.ground_truth = out.ground_truth.is_some();
            self.contents.loop_closer = slam.has_loop_closer();
            self.contents.images = self.opts.images_every > 0;
            if self.contents.ground_truth && self.contents.loop_closer {
                self.loop_eval = Some(RunningLoopEvaluation::new(self.opts.loop_criteria));
                self.name_series(&LOOP_SERIES);
            }
            if self.streaming {
                // Loops and rejections cannot be known in advance.
                self.contents.loops = self.contents.loop_closer;
                self.contents.rejections = self.contents.loop_closer;
            }
        }
        self.frame_indices.push(out.index);
        self.odometry.push(out.odometry_world_from_cam.translation);
        self.log(paths::CAMERA, &transform_se3(&out.world_from_cam));
        if let Some(m) = &self.map {
            self.log(
                paths::MAP_CAMERA,
                &rerun::Points2D::new([m.project(&out.world_from_cam.translation)])
                    .with_colors([color(CAMERA_COLOR)])
                    .with_radii([rerun::Radius::new_ui_points(4.0)])
                    .with_draw_order(MAP_TRACK_ORDER + 20.0),
            );
        }
        let every = self.opts.images_every;
        let with_image = every > 0 && (self.frame_indices.len() - 1).is_multiple_of(every);
        let scale = if with_image {
            Some(self.log_camera_image(frame))
        } else {
            None
        };
        if let Some(est) = &out.odometry {
            self.contents.dense_flow |= est.flow.is_some();
            if let Some(scale) = scale {
                self.log_flow(est, scale);
            }
            self.scalar(paths::INLIERS, est.inliers as f64);
            self.scalar(paths::PARALLAX, est.parallax_px);
            if est.scale == crate::odometry::ScaleSource::Predicted {
                self.contents.odometry_lost = true;
                self.event(format!(
                    "odometry lost at frame {}: {} tracks left, motion predicted from the last \
                     step, restarted from this frame",
                    out.index,
                    est.correspondences.len()
                ));
            }
            if self.streaming {
                self.send_blueprint(None);
            }
        }

        // Error so far: the estimate changed everywhere after a graph optimisation.
        self.ground_truth
            .push(out.ground_truth.map(|g| g.translation));
        // A graph optimisation moves the whole estimate; it is shown (and the ATE recomputed) at
        // the next re-log, at most `trajectory_every` keyframes later, so that a run with a
        // loop at every keyframe does not re-log every trajectory at every keyframe.
        let graph_changed = out.graph_updated || self.graph_changed;
        self.graph_changed = false;
        self.estimate_moved |= graph_changed;
        if out.is_keyframe {
            self.keyframes_since_trajectory = self.keyframes_since_trajectory.saturating_add(1);
        }
        let relog = (out.is_keyframe || graph_changed)
            && self.keyframes_since_trajectory >= self.opts.trajectory_every.max(1);
        let trajectory = relog.then(|| slam.trajectory());
        match &trajectory {
            Some(t) if std::mem::take(&mut self.estimate_moved) => {
                self.ate = RunningSim3Ate::from_pairs(
                    t.poses()
                        .iter()
                        .zip(&self.ground_truth)
                        .filter_map(|(p, g)| Some((&p.translation, g.as_ref()?))),
                );
            }
            _ => {
                if let Some(g) = &out.ground_truth {
                    self.ate
                        .push(&out.world_from_cam.translation, &g.translation);
                }
            }
        }
        if let Some(e) = self.ate.rmse() {
            self.scalar(paths::ATE, e);
        }

        let t = out.timings;
        self.scalar(paths::ODOMETRY_MS, t.odometry_ms);
        self.scalar(paths::PLACE_MS, t.place_ms);
        self.scalar(paths::GRAPH_MS, t.graph_ms);
        self.scalar(paths::TOTAL_MS, t.total_ms);
        self.scalar(paths::KEYFRAME_COUNT, slam.keyframe_count() as f64);
        self.scalar(paths::LOOP_COUNT, slam.loop_closures().len() as f64);

        if let Some(t) = &trajectory {
            self.keyframes_since_trajectory = 0;
            self.log_estimated(t);
            let gt: Vec<Vec3> = self.ground_truth.iter().flatten().copied().collect();
            let (x, y): (Vec<Vec3>, Vec<Vec3>) = t
                .poses()
                .iter()
                .zip(&self.ground_truth)
                .filter_map(|(p, g)| Some(((*g)?, p.translation)))
                .unzip();
            self.log_ground_truth(&in_run_frame(&gt, &x, &y));
            self.log_odometry(&self.odometry);
            self.log_keyframes(slam.keyframe_poses().into_iter().map(|(_, p)| p));
        }
        if out.is_keyframe {
            self.keyframes_open.push_back((out.index, out.ground_truth));
        }
        self.log_closed();
        if !out.loop_closures.is_empty() || graph_changed {
            let (frames, poses): (Vec<FrameIndex>, Vec<Sim3>) =
                slam.keyframe_poses().into_iter().unzip();
            self.log_loops(&frames, &poses, slam.edges(), slam.rejected_edges());
        }
        if graph_changed {
            self.event(format!(
                "graph optimised: {} keyframes, {} edges, {} loop edges rejected",
                slam.keyframe_count(),
                slam.edges().len(),
                slam.rejected_edges().len()
            ));
        }
        if self.descriptors_since_log >= self.opts.similarity_every.max(1) {
            self.log_similarity();
        }
        self.frames_since_scalars += 1;
        if self.frames_since_scalars >= self.opts.scalar_batch.max(1) {
            self.flush_scalars();
        }
    }

    fn on_graph_optimized(&mut self, _slam: &Slam) {
        self.graph_changed = true;
    }

    fn on_loop_closing(
        &mut self,
        keyframe: FrameIndex,
        loops: &[LoopClosure],
        rejected: &[RejectedCandidate],
        slam: &Slam,
    ) {
        // The loop closer is idle now: the descriptors of the keyframes it has described.
        while let Some(d) = slam.keyframe_descriptor(self.next_descriptor) {
            self.contents.descriptors = true;
            self.add_descriptor(d);
            self.next_descriptor = self.next_descriptor.next();
        }
        self.closed
            .push((keyframe, loops.to_vec(), rejected.to_vec()));
    }

    fn on_finish(&mut self, result: &SlamResult) {
        if let Some((index, timestamp)) = self.last_time {
            self.set_time(index, timestamp);
        }
        // The last keyframe's loop closing, applied by `Slam::finish`.
        self.log_closed();
        self.flush_scalars();
        let odometry: Vec<Vec3> = result
            .odometry_trajectory
            .poses()
            .iter()
            .map(|p| p.translation)
            .collect();
        let estimated: Vec<Vec3> = result
            .trajectory
            .poses()
            .iter()
            .map(|p| p.translation)
            .collect();
        let ground_truth: Vec<Vec3> = match &result.ground_truth {
            Some(gt) => gt.poses().iter().map(|p| p.translation).collect(),
            None => self.ground_truth.iter().flatten().copied().collect(),
        };
        let ground_truth = if ground_truth.len() == estimated.len() {
            in_run_frame(&ground_truth, &ground_truth, &estimated)
        } else {
            ground_truth
        };
        let bounds = self.bounds(&[
            estimated.as_slice(),
            odometry.as_slice(),
            ground_truth.as_slice(),
        ]);
        if let Some(b) = &bounds {
            self.log_legend(b, !ground_truth.is_empty(), result);
        }
        self.log_estimated(&result.trajectory);
        self.log_odometry(&odometry);
        self.log_ground_truth(&ground_truth);
        self.log_keyframes(result.keyframe_poses.iter().copied());
        self.log_loops(
            &result.keyframes,
            &result.keyframe_poses,
            &result.edges,
            &result.rejected_edges,
        );
        if self.descriptors_since_log > 0 {
            self.log_similarity();
        }
        self.contents.loops |= !result.loop_closures.is_empty();
        // With the event log (accepted loops or rejected candidates): were the loops right, and
        // which revisits were missed?
        if (self.contents.loops || self.contents.rejections)
            && let Ok(Some(ev)) = crate::pipeline::evaluate_run(result)
        {
            self.event(ev.loops.to_string());
        }
        self.send_blueprint(bounds.as_ref());
    }
}
