//! The iterator that the file-based sources (KITTI, TartanAir, image folders) share: a list of
//! image files with a time stamp and optional ground truth per frame, one decoded image per
//! `next()`.

use super::{Frame, FrameIndex, Result, load_image};
use flowloop_geometry::{PinholeIntrinsics, Se3};
use std::path::PathBuf;

/// Ground truth by frame index: one pose per frame, or a pose for some frames (an image folder
/// whose poses are associated by time stamp).
pub(crate) trait GroundTruth {
    /// `world_from_cam` of frame `i`, if known.
    fn at(&self, i: usize) -> Option<Se3>;
}

impl GroundTruth for Option<Vec<Se3>> {
    fn at(&self, i: usize) -> Option<Se3> {
        self.as_ref().and_then(|p| p.get(i).copied())
    }
}

impl GroundTruth for Option<Vec<Option<Se3>>> {
    fn at(&self, i: usize) -> Option<Se3> {
        self.as_ref().and_then(|p| p.get(i).copied().flatten())
    }
}

/// The frames of `images` (all of `intrinsics`' size), stamped `stamps[i]`.
#[derive(Clone, Debug)]
pub(crate) struct ImageFiles<G> {
    pub(crate) images: Vec<PathBuf>,
    /// At least one per image.
    pub(crate) stamps: Vec<f64>,
    pub(crate) truth: G,
    pub(crate) intrinsics: PinholeIntrinsics,
    next: usize,
}

impl<G> ImageFiles<G> {
    /// The frames of `images`; `stamps` has at least one entry per image.
    pub(crate) fn new(
        images: Vec<PathBuf>,
        stamps: Vec<f64>,
        truth: G,
        intrinsics: PinholeIntrinsics,
    ) -> Self {
        debug_assert!(stamps.len() >= images.len());
        Self {
            images,
            stamps,
            truth,
            intrinsics,
            next: 0,
        }
    }

    /// Number of frames.
    pub(crate) fn len(&self) -> usize {
        self.images.len()
    }
}

impl<G: GroundTruth> Iterator for ImageFiles<G> {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        let i = self.next;
        let path = self.images.get(i)?;
        self.next += 1;
        let size = (self.intrinsics.width, self.intrinsics.height);
        Some(load_image(path, size).map(|image| Frame {
            index: FrameIndex(i),
            timestamp: self.stamps[i],
            image,
            intrinsics: self.intrinsics,
            world_from_cam: self.truth.at(i),
        }))
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.images.len() - self.next;
        (n, Some(n))
    }
}
