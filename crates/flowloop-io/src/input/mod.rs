//! Frames and streaming frame sources: KITTI odometry, TartanAir, image folders (and MCAP bags
//! behind the `mcap` feature), plus frames pushed one by one through the library API.
//!
//! Every source is an `Iterator<Item = Result<Frame, InputError>>` that reads one image per
//! `next()`: a sequence is never loaded whole. Text files (calibration, timestamps, poses) are
//! parsed up front, so a malformed line is reported before the first frame.

mod files;
mod frame;
mod image_dir;
mod kitti;
#[cfg(feature = "mcap")]
pub mod mcap;
mod tartanair;

#[cfg(feature = "mcap")]
pub use self::mcap::{
    GroundTruthTopic, McapInfo, McapOptions, McapSource, PoseTopicReader, TopicInfo,
    read_pose_topic,
};
pub use crate::ids::FrameIndex;
pub use frame::{Frame, FrameImage};
pub use image_dir::{ImageFolder, read_calibration_file};
pub use kitti::{KITTI_CAMERA_HEIGHT, KittiCalibration, KittiSequence};
pub use tartanair::TartanAirSequence;

use crate::formats::FormatError;
use flowloop_geometry::PinholeIntrinsics;
use std::path::{Path, PathBuf};

/// Errors of the frame sources.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A text file (calibration, times, poses) is malformed, or a file cannot be read.
    #[error(transparent)]
    Format(#[from] FormatError),
    /// An image file is missing, corrupt or truncated.
    #[error("{path}: cannot read image: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// An image does not have the size of the sequence's first image.
    #[error(
        "{path}: image is {width}x{height}, but the sequence is {expected_width}x{expected_height}"
    )]
    ImageSize {
        /// The image file.
        path: PathBuf,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The sequence's width.
        expected_width: u32,
        /// The sequence's height.
        expected_height: u32,
    },
    /// The directory layout is not what the reader expects.
    #[error("{path}: {message}")]
    Layout {
        /// The file or directory.
        path: PathBuf,
        /// What is missing or inconsistent.
        message: String,
    },
    /// A frame built in memory ([`Frame::new`]) is inconsistent: an empty image, an image whose
    /// size is not its intrinsics', or a non-finite time stamp.
    #[error("frame {index}: {message}")]
    Frame {
        /// The frame's index.
        index: FrameIndex,
        /// What is wrong.
        message: String,
    },
    /// A source-specific decoding error (for example a bag message) at a byte offset.
    #[error("{path}: at byte {offset}: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// Byte offset of the problem.
        offset: u64,
        /// What is wrong.
        message: String,
    },
}

impl InputError {
    pub(crate) fn layout(path: &Path, message: impl Into<String>) -> Self {
        Self::Layout {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// Result alias of this module.
pub type Result<T, E = InputError> = std::result::Result<T, E>;

/// A stream of frames from one camera.
pub trait FrameSource: Iterator<Item = Result<Frame>> + Send {
    /// The camera intrinsics at the resolution of the delivered images.
    fn intrinsics(&self) -> PinholeIntrinsics;
    /// The number of frames, when known in advance.
    fn len_hint(&self) -> Option<usize> {
        None
    }
}

/// Lists the image files (png, jpg, jpeg, ppm, pgm, bmp) in `dir`, sorted by name.
///
/// # Errors
/// [`InputError`] naming `dir` if it cannot be listed.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| InputError::layout(dir, format!("cannot list image directory: {e}")))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                matches!(
                    e.to_ascii_lowercase().as_str(),
                    "png" | "jpg" | "jpeg" | "ppm" | "pgm" | "bmp"
                )
            })
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(InputError::layout(dir, "no images found"));
    }
    Ok(files)
}

/// Reads the size of an image without decoding its pixels.
pub(crate) fn image_size(path: &Path) -> Result<(u32, u32)> {
    let (w, h) = image::image_dimensions(path).map_err(|e| InputError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if w == 0 || h == 0 {
        // The decoders accept an empty image (a PBM/PGM header with a zero size); no frame can
        // use it, and the error must name the image rather than the calibration it clashes with.
        return Err(InputError::Image {
            path: path.to_path_buf(),
            message: format!("image is empty ({w}x{h} pixels)"),
        });
    }
    Ok((w, h))
}

/// Decodes an image and checks it against the sequence size.
pub(crate) fn load_image(path: &Path, expected: (u32, u32)) -> Result<FrameImage> {
    let img = FrameImage::open(path)?;
    let (w, h) = (img.width(), img.height());
    if (w, h) != expected {
        return Err(InputError::ImageSize {
            path: path.to_path_buf(),
            width: w,
            height: h,
            expected_width: expected.0,
            expected_height: expected.1,
        });
    }
    Ok(img)
}
