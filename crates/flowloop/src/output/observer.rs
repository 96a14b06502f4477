//! A pipeline [`Observer`] that writes the run into an MCAP bag as it goes: one `PoseStamped` per
//! frame, a loop-closure event and a corrected `Path` after every accepted loop, and the final
//! corrected path at the end.
//!
//! The observer is owned by the pipeline, so the writer lives behind a shared handle:
//! [`McapObserverHandle::finish`] closes the bag and reports the first write error, if any. Poses
//! written before an error are kept (chunks are complete on disk).

use super::mcap::{LoopClosureEvent, McapResultWriter, McapWriterOptions, OutputError};
use crate::input::{Frame, FrameIndex};
use crate::pipeline::{FrameOutput, Observer, Slam, SlamResult};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, PoisonError};

#[derive(Debug)]
struct State {
    writer: Option<McapResultWriter>,
    error: Option<OutputError>,
    stamps: HashMap<FrameIndex, f64>,
}

impl State {
    fn record(&mut self, r: Result<(), OutputError>) {
        if let Err(e) = r
            && self.error.is_none()
        {
            self.error = Some(e);
        }
    }
}

/// Writes the pipeline's output to an MCAP bag (see the [module docs](self)).
#[derive(Debug)]
pub struct McapObserver {
    state: Arc<Mutex<State>>,
}

/// Closes the bag written by a [`McapObserver`].
#[derive(Debug)]
pub struct McapObserverHandle {
    state: Arc<Mutex<State>>,
}

impl McapObserver {
    /// Creates the bag at `path`.
    ///
    /// # Errors
    /// [`OutputError`] if the file cannot be created.
    pub fn create(
        path: &Path,
        options: McapWriterOptions,
    ) -> Result<(Self, McapObserverHandle), OutputError> {
        let writer = McapResultWriter::create(path, options)?;
        let state = Arc::new(Mutex::new(State {
            writer: Some(writer),
            error: None,
            stamps: HashMap::new(),
        }));
        Ok((
            Self {
                state: state.clone(),
            },
            McapObserverHandle { state },
        ))
    }

    fn with<F: FnOnce(&mut State)>(&self, f: F) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        f(&mut s);
    }
}

impl Observer for McapObserver {
    fn on_frame(&mut self, _frame: &Frame, out: &FrameOutput, slam: &Slam) {
        self.with(|s| {
            s.stamps.insert(out.index, out.timestamp);
            let Some(w) = s.writer.as_mut() else { return };
            let mut result = w.write_pose(out.timestamp, &out.world_from_cam);
            if result.is_ok() && !out.loop_closures.is_empty() {
                let keyframes = slam.keyframe_poses();
                let position = |idx: FrameIndex| {
                    keyframes
                        .iter()
                        .find(|(i, _)| *i == idx)
                        .map_or(out.world_from_cam.translation, |(_, p)| p.translation)
                };
                for l in &out.loop_closures {
                    let event = LoopClosureEvent {
                        stamp: out.timestamp,
                        query_index: l.query,
                        match_index: l.matched,
                        match_stamp: s.stamps.get(&l.matched).copied().unwrap_or(out.timestamp),
                        match_from_query: l.matched_from_query,
                        score: f64::from(l.score),
                        inliers: l.inliers,
                        query_position: out.world_from_cam.translation,
                        match_position: position(l.matched),
                    };
                    result = result.and_then(|()| w.write_loop_closure(&event));
                }
                result = result.and_then(|()| w.write_path(out.timestamp, &slam.trajectory()));
            }
            // Close the chunk at every keyframe (after its loop events): a process killed later
            // keeps everything up to here in complete chunks.
            if result.is_ok() && out.is_keyframe {
                result = w.flush();
            }
            s.record(result);
        });
    }

    fn on_finish(&mut self, result: &SlamResult) {
        self.with(|s| {
            let Some(w) = s.writer.as_mut() else { return };
            let stamp = result.trajectory.stamps().last().copied().unwrap_or(0.0);
            let r = w.write_path(stamp, &result.trajectory);
            s.record(r);
        });
    }
}

impl McapObserverHandle {
    /// Finishes the bag (summary and index) and returns the first error met while writing.
    ///
    /// # Errors
    /// The first [`OutputError`] of the run, or of closing the file.
    pub fn finish(self) -> Result<(), OutputError> {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let closed = s.writer.take().map(|w| w.finish().map(|_| ()));
        if let Some(e) = s.error.take() {
            return Err(e);
        }
        closed.unwrap_or(Ok(()))
    }
}
