//! A pipeline [`Observer`] that writes the trajectory file (`flowloop run --out`) as the run
//! goes, so that nothing processed is lost when the process dies.
//!
//! # Durability
//!
//! - Each frame appends one complete line (its current best `world_from_cam`) with a single
//!   `write` to the file, unbuffered: a process killed at any moment (`kill -9`) leaves every
//!   frame processed up to then, and never a partial line (short of a full disk).
//! - At the end of the run ([`Observer::on_finish`]) the file is replaced by the final,
//!   loop-corrected trajectory through [`write_poses_atomic`] (a temporary file renamed over
//!   it), so it is at every moment either the streamed poses or the complete final trajectory.
//!
//! Poses streamed before a loop closure are the estimates at that time; only the final rewrite
//! has every pose corrected.

use crate::formats::{FormatError, PoseFormat, create_file, format_pose_line, write_poses_atomic};
use crate::input::Frame;
use crate::pipeline::{FrameOutput, Observer, Slam, SlamResult};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

#[derive(Debug)]
struct State {
    path: PathBuf,
    format: PoseFormat,
    file: Option<File>,
    error: Option<FormatError>,
    lines: usize,
}

impl State {
    fn record(&mut self, r: Result<(), FormatError>) {
        if let Err(e) = r {
            // After a failed write the file is not extended any more (no line after a gap).
            self.file = None;
            if self.error.is_none() {
                self.error = Some(e);
            }
        }
    }
}

/// Streams the trajectory to a pose file (see the [module docs](self)).
#[derive(Debug)]
pub struct TrajectoryObserver {
    state: Arc<Mutex<State>>,
}

/// Reports how the file written by a [`TrajectoryObserver`] fared.
#[derive(Debug)]
pub struct TrajectoryObserverHandle {
    state: Arc<Mutex<State>>,
}

impl TrajectoryObserver {
    /// Creates (truncates) `path`, and its missing parent folders.
    ///
    /// # Errors
    /// [`FormatError::Io`] if the file cannot be created; [`FormatError::File`] for
    /// [`PoseFormat::Euroc`], which flowloop reads but does not write.
    pub fn create(
        path: &Path,
        format: PoseFormat,
    ) -> Result<(Self, TrajectoryObserverHandle), FormatError> {
        if format_pose_line(format, 0.0, &crate::geometry::Se3::identity()).is_none() {
            return Err(FormatError::file(
                path,
                "EuRoC is an input-only format here: write kitti, tum or tartanair",
            ));
        }
        let file = create_file(path)?;
        let state = Arc::new(Mutex::new(State {
            path: path.to_path_buf(),
            format,
            file: Some(file),
            error: None,
            lines: 0,
        }));
        Ok((
            Self {
                state: state.clone(),
            },
            TrajectoryObserverHandle { state },
        ))
    }
}

impl Observer for TrajectoryObserver {
    fn on_frame(&mut self, _frame: &Frame, out: &FrameOutput, _slam: &Slam) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let line = format_pose_line(s.format, out.timestamp, &out.world_from_cam);
        let path = s.path.clone();
        let Some(f) = s.file.as_mut() else { return };
        let r = match line {
            Some(line) => f
                .write_all(line.as_bytes())
                .map_err(|e| FormatError::io(&path, e)),
            None => Ok(()),
        };
        if r.is_ok() {
            s.lines += 1;
        }
        s.record(r);
    }

    fn on_finish(&mut self, result: &SlamResult) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        s.file = None;
        let r = write_poses_atomic(&s.path, s.format, &result.trajectory);
        if r.is_ok() {
            s.lines = result.trajectory.len();
        }
        s.record(r);
    }
}

impl TrajectoryObserverHandle {
    /// Lines in the file now.
    pub fn lines(&self) -> usize {
        self.state
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .lines
    }

    /// The first write error of the run, if any.
    ///
    /// # Errors
    /// That [`FormatError`], naming the file.
    pub fn finish(self) -> Result<(), FormatError> {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        s.file = None;
        s.error.take().map_or(Ok(()), Err)
    }
}
