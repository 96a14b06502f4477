//! A frame's grey images and LK pyramid, built on the caller's thread or ahead of time on a
//! thread of its own ([`Preparer`], fed by [`super::Odometry::prefetch`]).

use super::OdometryError;
use super::lk::LkPyramid;
use crate::input::{Frame, FrameIndex};
use kornia_image::{Image, ImageSize};
use std::collections::VecDeque;
use std::sync::mpsc::{Receiver, Sender, channel};

/// What the geometric backend needs of a frame before it tracks it.
pub(crate) struct Prepared {
    /// Grey image, for corner detection.
    pub gray: Image<u8, 1>,
    /// Its pyramid in `[0, 1]` with the gradients.
    pub pyramid: LkPyramid,
}

/// Builds the grey images of `frame` and a pyramid of `levels` levels above them.
///
/// # Errors
/// [`OdometryError::Image`] for an image that kornia refuses (an empty one).
pub(crate) fn prepare(frame: &Frame, levels: usize) -> Result<Prepared, OdometryError> {
    let err = |message: String| OdometryError::Image {
        index: frame.index,
        message,
    };
    let gray = frame.image.to_gray();
    let size = ImageSize {
        width: gray.width() as usize,
        height: gray.height() as usize,
    };
    let f: Vec<f32> = gray
        .as_raw()
        .iter()
        .map(|&v| f32::from(v) / 255.0)
        .collect();
    let gray = Image::new(size, gray.into_raw()).map_err(|e| err(e.to_string()))?;
    let f32img = Image::new(size, f).map_err(|e| err(e.to_string()))?;
    let pyramid = LkPyramid::new(f32img, levels).map_err(|e| err(e.to_string()))?;
    Ok(Prepared { gray, pyramid })
}

/// A thread that prepares announced frames in announcement order, one frame ahead of the
/// tracking: the conversion and the pyramid of the next frame overlap the tracking of the
/// current one.
pub(crate) struct Preparer {
    /// Frames to prepare; dropping it ends the thread.
    frames: Sender<Frame>,
    done: Receiver<(FrameIndex, Result<Prepared, OdometryError>)>,
    /// Announced frames whose result has not been taken, oldest first.
    pending: VecDeque<FrameIndex>,
}

impl Preparer {
    /// Starts the thread, for pyramids of `levels` levels; `None` if the operating system
    /// refuses a thread (the frames are then prepared by the caller).
    pub(crate) fn start(levels: usize) -> Option<Self> {
        let (frames, todo) = channel::<Frame>();
        let (finished, done) = channel();
        std::thread::Builder::new()
            .name("flowloop-pyramids".into())
            .spawn(move || {
                for frame in todo {
                    let result = prepare(&frame, levels);
                    if finished.send((frame.index, result)).is_err() {
                        break;
                    }
                }
            })
            .ok()?;
        Some(Self {
            frames,
            done,
            pending: VecDeque::new(),
        })
    }

    /// Announces `frame`. Returns false if the thread has ended.
    pub(crate) fn announce(&mut self, frame: &Frame) -> bool {
        let sent = self.frames.send(frame.clone()).is_ok();
        if sent {
            self.pending.push_back(frame.index);
        }
        sent
    }

    /// The prepared `index`, waiting for it if needed; `None` if it was not announced (or not
    /// as the next frame still pending). Results of earlier announced frames that were never
    /// tracked are dropped.
    pub(crate) fn take(&mut self, index: FrameIndex) -> Option<Result<Prepared, OdometryError>> {
        if !self.pending.contains(&index) {
            return None;
        }
        while let Some(front) = self.pending.pop_front() {
            let (done_index, result) = self.done.recv().ok()?;
            debug_assert_eq!(done_index, front);
            if front == index {
                return Some(result);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::PinholeIntrinsics;
    use crate::input::FrameImage;

    fn frame(i: usize) -> Frame {
        let k = PinholeIntrinsics::new(50.0, 50.0, 20.0, 15.0, 40, 30).unwrap();
        let img = image::GrayImage::from_fn(40, 30, |x, y| {
            image::Luma([((x * 7 + y * 3 + i as u32 * 11) % 251) as u8])
        });
        Frame::new(i, i as f64, FrameImage::Gray(img), k).unwrap()
    }

    /// Announced frames come back as the caller would have built them, skipped ones are
    /// dropped, and a frame that was not announced is the caller's to prepare.
    #[test]
    fn prepares_announced_frames_in_order() {
        let mut p = Preparer::start(2).unwrap();
        for i in 0..4 {
            assert!(p.announce(&frame(i)));
        }
        let same = |got: Prepared, i: usize| {
            let want = prepare(&frame(i), 2).unwrap();
            assert_eq!(got.gray.as_slice(), want.gray.as_slice(), "frame {i}");
            assert_eq!(got.pyramid.image_size(), want.pyramid.image_size());
        };
        same(p.take(FrameIndex(0)).unwrap().unwrap(), 0);
        // Frame 1 is never tracked: taking 2 drops it.
        same(p.take(FrameIndex(2)).unwrap().unwrap(), 2);
        assert!(p.take(FrameIndex(1)).is_none(), "dropped");
        assert!(p.take(FrameIndex(7)).is_none(), "never announced");
        same(p.take(FrameIndex(3)).unwrap().unwrap(), 3);
        assert!(p.pending.is_empty());
    }
}
