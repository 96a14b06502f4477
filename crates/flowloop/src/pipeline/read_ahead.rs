//! Reading a frame source ahead of the pipeline: frames read early are announced to the
//! odometry ([`Slam::prefetch`]), which starts on them while it tracks the current frame, and
//! a source can be read (its images decoded) on a thread of its own.

use super::Slam;
use crate::input::Frame;
use std::collections::VecDeque;
use std::sync::mpsc::{Receiver, sync_channel};

/// The frames of a source, read up to [`Slam::lookahead`] frames ahead of the one handed out and
/// announced to the pipeline as they are read (so every frame is announced before it is handed
/// out). The frames come out in source order, and a run through a `ReadAhead` gives the results
/// of a run without one.
///
/// A read error ends the reading: it is queued behind the frames read before it and handed out
/// in its turn, so those frames are still processed.
///
/// ```
/// use flowloop::input::{Frame, FrameIndex};
/// use flowloop::pipeline::{ReadAhead, SlamBuilder, SlamConfig};
/// # use flowloop::geometry::PinholeIntrinsics;
/// # let k = PinholeIntrinsics::new(120.0, 120.0, 80.0, 60.0, 160, 120)?;
/// # let image = |i: u32| flowloop::image::GrayImage::from_fn(160, 120, |x, y| {
/// #     flowloop::image::Luma([((x * x + 3 * y * y + 7 * i * x) % 251) as u8])
/// # });
///
/// let frames = (0..4u32).map(|i| Frame::new(i as usize, f64::from(i) * 0.1, image(i), k));
/// let mut slam = SlamBuilder::new(SlamConfig::default()).build()?;
/// let mut reader = ReadAhead::new(frames);
/// while let Some(frame) = reader.next_frame(&mut slam) {
///     slam.process(&frame?)?;
/// }
/// assert_eq!(slam.finish().frame_indices.last(), Some(&FrameIndex(3)));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct ReadAhead<I: Iterator> {
    frames: Feed<I>,
    ahead: VecDeque<I::Item>,
    ended: bool,
}

/// Where a [`ReadAhead`] takes its frames from.
enum Feed<I: Iterator> {
    /// The source itself, read on the caller's thread when a frame is needed.
    Inline(I),
    /// The frames that a reader thread has read ([`ReadAhead::in_background`]).
    Thread(Receiver<I::Item>),
}

/// Frames that the reader thread of [`ReadAhead::in_background`] reads ahead of the ones
/// taken from it.
const BACKGROUND_DEPTH: usize = 2;

impl<I, E> ReadAhead<I>
where
    I: Iterator<Item = Result<Frame, E>>,
{
    /// Reads `frames` (a [`crate::input::FrameSource`] or any iterator of frames).
    pub fn new(frames: I) -> Self {
        Self {
            frames: Feed::Inline(frames),
            ahead: VecDeque::new(),
            ended: false,
        }
    }

    /// Reads `frames` on a thread of its own, up to two frames ahead of the ones handed out
    /// (and announced) here, so that decoding the images overlaps the pipeline's work: the
    /// same frames, in the same order, with the same announcements as [`ReadAhead::new`].
    /// The reader stops after a read error, when the source ends, and when this `ReadAhead`
    /// is dropped (at its next frame; it is not waited for, so a source that blocks, such as
    /// a live camera, cannot hold up the caller).
    ///
    /// # Errors
    /// The operating system's error if the thread cannot be started.
    pub fn in_background(frames: I) -> std::io::Result<Self>
    where
        I: Send + 'static,
        E: Send + 'static,
    {
        let (tx, rx) = sync_channel(BACKGROUND_DEPTH);
        std::thread::Builder::new()
            .name("flowloop-reader".into())
            .spawn(move || {
                for item in frames {
                    let failed = item.is_err();
                    if tx.send(item).is_err() || failed {
                        break;
                    }
                }
            })?;
        Ok(Self {
            frames: Feed::Thread(rx),
            ahead: VecDeque::new(),
            ended: false,
        })
    }

    /// The source's next item.
    fn read(&mut self) -> Option<Result<Frame, E>> {
        match &mut self.frames {
            Feed::Inline(frames) => frames.next(),
            Feed::Thread(rx) => rx.recv().ok(),
        }
    }

    /// The next frame or read error, after reading (and announcing to `slam`) up to
    /// `slam.lookahead()` frames behind it; `None` when the source is exhausted.
    pub fn next_frame(&mut self, slam: &mut Slam) -> Option<Result<Frame, E>> {
        while !self.ended && self.ahead.len() <= slam.lookahead() {
            match self.read() {
                Some(Ok(frame)) => {
                    slam.prefetch(&frame);
                    self.ahead.push_back(Ok(frame));
                }
                Some(Err(e)) => {
                    self.ahead.push_back(Err(e));
                    self.ended = true;
                }
                None => self.ended = true,
            }
        }
        self.ahead.pop_front()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Mat6, PinholeIntrinsics, Se3};
    use crate::input::{FrameImage, FrameIndex};
    use crate::odometry::{Odometry, OdometryError, OdometryEstimate, ScaleSource};
    use crate::pipeline::{LoopClosureKind, SlamBuilder, SlamConfig};
    use std::sync::{Arc, Mutex};

    /// Records the announcements and the tracked frames, in order, and looks `ahead` frames
    /// ahead.
    struct Recorder {
        ahead: usize,
        log: Arc<Mutex<Vec<String>>>,
    }

    impl Odometry for Recorder {
        fn name(&self) -> &'static str {
            "recorder"
        }
        fn track(&mut self, frame: &Frame) -> Result<Option<OdometryEstimate>, OdometryError> {
            self.log
                .lock()
                .unwrap()
                .push(format!("track {}", frame.index));
            Ok((frame.index.get() > 0).then(|| OdometryEstimate {
                reference: FrameIndex(frame.index.get() - 1),
                ref_from_cur: Se3::identity(),
                information: Mat6::identity(),
                scale: ScaleSource::None,
                parallax_px: 0.0,
                inliers: 0,
                new_reference: true,
                correspondences: Vec::new(),
                flow: None,
            }))
        }
        fn prefetch(&mut self, frame: &Frame) {
            self.log
                .lock()
                .unwrap()
                .push(format!("prefetch {}", frame.index));
        }
        fn lookahead(&self) -> usize {
            self.ahead
        }
    }

    fn frame(i: usize) -> Frame {
        let k = PinholeIntrinsics::new(10.0, 10.0, 4.0, 4.0, 8, 8).unwrap();
        Frame::new(
            i,
            i as f64,
            FrameImage::Gray(image::GrayImage::new(8, 8)),
            k,
        )
        .unwrap()
    }

    /// [`run_with`] inline and in the background, which must agree.
    fn run(ahead: usize, items: Vec<Result<Frame, &'static str>>) -> (Vec<String>, Vec<String>) {
        let inline = run_with(ahead, items.clone(), false);
        let background = run_with(ahead, items, true);
        assert_eq!(inline, background, "inline and background readers differ");
        inline
    }

    fn run_with(
        ahead: usize,
        items: Vec<Result<Frame, &'static str>>,
        background: bool,
    ) -> (Vec<String>, Vec<String>) {
        let log = Arc::new(Mutex::new(Vec::new()));
        let config = SlamConfig {
            loop_closure: LoopClosureKind::None,
            ..SlamConfig::default()
        };
        let mut slam = SlamBuilder::new(config)
            .odometry(Box::new(Recorder {
                ahead,
                log: Arc::clone(&log),
            }))
            .build()
            .unwrap();
        let mut reader = if background {
            ReadAhead::in_background(items.into_iter()).unwrap()
        } else {
            ReadAhead::new(items.into_iter())
        };
        let mut out = Vec::new();
        while let Some(item) = reader.next_frame(&mut slam) {
            match item {
                Ok(f) => {
                    slam.process(&f).unwrap();
                    out.push(format!("frame {}", f.index));
                }
                Err(e) => out.push(format!("error {e}")),
            }
        }
        let log = log.lock().unwrap().clone();
        (log, out)
    }

    #[test]
    fn frames_are_announced_lookahead_ahead_and_come_out_in_order() {
        let (log, out) = run(2, (0..4).map(|i| Ok(frame(i))).collect());
        assert_eq!(out, ["frame 0", "frame 1", "frame 2", "frame 3"]);
        assert_eq!(
            log,
            [
                "prefetch 0",
                "prefetch 1",
                "prefetch 2",
                "track 0",
                "prefetch 3",
                "track 1",
                "track 2",
                "track 3"
            ]
        );
        // Without a look-ahead each frame is announced just before it is tracked.
        let (log, out) = run(0, (0..2).map(|i| Ok(frame(i))).collect());
        assert_eq!(out, ["frame 0", "frame 1"]);
        assert_eq!(log, ["prefetch 0", "track 0", "prefetch 1", "track 1"]);
    }

    #[test]
    fn a_read_error_comes_in_its_turn_and_ends_the_reading() {
        let items = vec![Ok(frame(0)), Ok(frame(1)), Err("corrupt"), Ok(frame(3))];
        let (log, out) = run(3, items);
        assert_eq!(out, ["frame 0", "frame 1", "error corrupt"]);
        assert_eq!(log, ["prefetch 0", "prefetch 1", "track 0", "track 1"]);
    }
}
