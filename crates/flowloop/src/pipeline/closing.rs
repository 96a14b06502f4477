//! Loop closing of one keyframe (place recognition, verification and, after accepted loops, the
//! pose-graph optimisation), on the caller's thread or on a thread of its own.
//!
//! # Why the background mode gives the same result
//!
//! The job of keyframe `k` is started when `k` is added and its result is applied when the next
//! keyframe arrives (before that keyframe is added to the graph), or in [`super::Slam::flush`] /
//! [`super::Slam::finish`]. Between the two, only frames that are not keyframes are processed,
//! and they change nothing the job reads or writes: the job works on a snapshot of the keyframe
//! poses and edges taken when it started, and no keyframe or edge is added before its result is
//! applied. The graph therefore goes through the same states as with the inline mode, and the
//! run's keyframe poses, loops and trajectory are identical (`tests/pipeline.rs` checks it).
//! What differs is when a frame's output sees a correction: the frames between two keyframes
//! carry the odometry's pose until the job is applied, and [`super::FrameOutput::loop_closures`]
//! arrive with the next keyframe's output ([`super::FrameOutput::closed_keyframe`] names the
//! keyframe they belong to).

use super::{GraphBackend, GraphEdge, PipelineError, Result, ms_since};
use crate::geometry::Sim3;
use crate::input::{Frame, FrameIndex};
use crate::place_recognition::{
    KeyframeId, KeyframeInfo, LoopCloser, LoopClosure, RejectedCandidate,
};
use crate::pose_graph::EdgeKind;
use std::time::Instant;

/// Where a keyframe's loop closing runs (`loop_closing_thread` in the configuration).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoopClosingThread {
    /// On a thread of its own while the odometry goes on; the result is applied when the next
    /// keyframe arrives (see [the pipeline docs](crate::pipeline#threads): the run is the same
    /// as inline).
    #[default]
    Background,
    /// Inside [`super::Slam::process`] of the keyframe, which returns after it.
    Caller,
}

/// The loop closer and the pose-graph optimiser, which a job borrows and gives back.
pub(super) struct Closer {
    pub(super) closer: Box<dyn LoopCloser>,
    pub(super) graph: Box<dyn GraphBackend>,
}

/// What the job of one keyframe reads: the keyframe and a snapshot of the graph.
pub(super) struct Job {
    pub(super) info: KeyframeInfo,
    pub(super) frame: Frame,
    /// Frame index of every keyframe so far (increasing), the new one last.
    pub(super) keyframe_frames: Vec<FrameIndex>,
    /// `world_from_kf` of every keyframe so far.
    pub(super) poses: Vec<Sim3>,
    /// The graph's edges so far.
    pub(super) edges: Vec<GraphEdge>,
}

/// What the job of one keyframe produced, applied by the pipeline in keyframe order.
pub(super) struct Closed {
    /// Frame index of the keyframe.
    pub(super) keyframe: FrameIndex,
    /// The loops accepted for it whose both ends are keyframes of the graph.
    pub(super) loops: Vec<LoopClosure>,
    /// Their edges, in the same order.
    pub(super) loop_edges: Vec<GraphEdge>,
    /// The candidates verification rejected (to keyframes of the graph).
    pub(super) rejected: Vec<RejectedCandidate>,
    /// Wall time of the loop closer, milliseconds.
    pub(super) place_ms: f64,
    /// After accepted loops with a graph: the optimised `world_from_kf` of the keyframes of the
    /// snapshot, the edges the optimiser rejected and its wall time in milliseconds.
    pub(super) optimized: Option<(Vec<Sim3>, Vec<usize>, f64)>,
}

impl Closer {
    /// Closes the loops of `job`'s keyframe: describe, retrieve and verify, then (after accepted
    /// loops) optimise the snapshot's graph with the loop edges added.
    pub(super) fn run(&mut self, job: Job) -> Result<Closed> {
        let Job {
            info,
            frame,
            keyframe_frames,
            mut poses,
            mut edges,
        } = job;
        let t1 = Instant::now();
        let mut loops = self.closer.process_keyframe(&info, &frame)?;
        let mut rejected = self.closer.take_rejected();
        let place_ms = ms_since(t1);
        let id_of = |frame_index: FrameIndex| {
            keyframe_frames
                .binary_search(&frame_index)
                .ok()
                .map(KeyframeId)
        };
        // A loop to a frame that is not a keyframe of the graph (one a failed frame left in the
        // closer's database) cannot become an edge, and is dropped.
        loops.retain(|l| id_of(l.matched).is_some() && id_of(l.query).is_some());
        rejected.retain(|c| id_of(c.matched).is_some());
        let loop_edges: Vec<GraphEdge> = loops
            .iter()
            .filter_map(|l| {
                Some(GraphEdge {
                    from: id_of(l.matched)?,
                    to: id_of(l.query)?,
                    measurement: l.matched_from_query,
                    information: l.information,
                    kind: EdgeKind::Loop,
                })
            })
            .collect();
        let optimized = if loop_edges.is_empty() {
            None
        } else {
            edges.extend(loop_edges.iter().cloned());
            let t2 = Instant::now();
            let report = self
                .graph
                .try_optimize(&mut poses, &edges)
                .map_err(PipelineError::Graph)?;
            Some((poses, report.rejected_edges, ms_since(t2)))
        };
        Ok(Closed {
            keyframe: info.frame_index,
            loops,
            loop_edges,
            rejected,
            place_ms,
            optimized,
        })
    }
}

/// The background thread: it receives a job with the closer and sends the closer back with the
/// result. It ends when the pipeline drops its sender.
struct Worker {
    jobs: std::sync::mpsc::Sender<(Box<Closer>, Job)>,
    results: std::sync::mpsc::Receiver<(Box<Closer>, Result<Closed>)>,
}

impl Worker {
    fn spawn() -> std::io::Result<Self> {
        let (jobs, job_rx) = std::sync::mpsc::channel::<(Box<Closer>, Job)>();
        let (result_tx, results) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("flowloop-loop-closing".into())
            .spawn(move || {
                for (mut closer, job) in job_rx {
                    let result = closer.run(job);
                    if result_tx.send((closer, result)).is_err() {
                        break;
                    }
                }
            })?;
        Ok(Self { jobs, results })
    }
}

/// The closing stage of a pipeline: off, idle with its closer, or a job in the background.
pub(super) struct Stage {
    state: State,
    /// Started with the first background job.
    worker: Option<Worker>,
}

enum State {
    /// No loop closer (or it was lost with a panicked thread).
    Off,
    /// Idle; the closer is here.
    Idle(Box<Closer>),
    /// The background thread holds the closer and gives it back with its result.
    Running,
}

impl Stage {
    /// A stage with `closer`, or off.
    pub(super) fn new(closer: Option<Closer>) -> Self {
        Self {
            state: closer.map_or(State::Off, |c| State::Idle(Box::new(c))),
            worker: None,
        }
    }

    /// True unless the pipeline has no loop closer.
    pub(super) fn is_on(&self) -> bool {
        !matches!(self.state, State::Off)
    }

    /// The closer, when it is idle (not lent to a background job).
    pub(super) fn idle(&self) -> Option<&Closer> {
        match &self.state {
            State::Idle(c) => Some(c),
            _ => None,
        }
    }

    /// Waits for the background job, if any, and returns its result; the closer is idle again.
    ///
    /// # Errors
    /// The job's error; [`PipelineError::Closing`] if the thread panicked (the loop closer is
    /// then gone, and the pipeline goes on without loop closing).
    pub(super) fn join(&mut self) -> Result<Option<Closed>> {
        if !matches!(self.state, State::Running) {
            return Ok(None);
        }
        let received = self.worker.as_ref().map(|w| w.results.recv());
        match received {
            Some(Ok((closer, result))) => {
                self.state = State::Idle(closer);
                result.map(Some)
            }
            _ => {
                self.state = State::Off;
                self.worker = None;
                Err(PipelineError::Closing(
                    "the loop-closing thread stopped (it panicked); loop closing is off".into(),
                ))
            }
        }
    }

    /// Starts `job` on the idle closer (call [`Self::join`] first): in the background, or on
    /// this thread, whose result is then returned at once. When the thread cannot be started
    /// the job runs here.
    pub(super) fn start(&mut self, job: Job, thread: LoopClosingThread) -> Result<Option<Closed>> {
        let State::Idle(closer) = std::mem::replace(&mut self.state, State::Off) else {
            return Ok(None);
        };
        if thread == LoopClosingThread::Background && self.worker.is_none() {
            self.worker = Worker::spawn().ok();
        }
        // The job comes back when it must run here: inline, or without a thread to take it.
        let back = match (&self.worker, thread) {
            (Some(w), LoopClosingThread::Background) => match w.jobs.send((closer, job)) {
                Ok(()) => None,
                Err(std::sync::mpsc::SendError(back)) => Some(back),
            },
            _ => Some((closer, job)),
        };
        let Some((mut closer, job)) = back else {
            self.state = State::Running;
            return Ok(None);
        };
        if thread == LoopClosingThread::Background {
            // The thread is gone (or never started).
            self.worker = None;
        }
        let result = closer.run(job);
        self.state = State::Idle(closer);
        result.map(Some)
    }
}
