//! TartanAir sequences.
//!
//! Layouts:
//! - training: `DIR/image_left/NNNNNN_left.png` and `DIR/pose_left.txt`;
//! - mono test: `ROOT/mono/MH00x/NNNNNN.png` with ground truth `ROOT/mono_gt/MH00x.txt`.
//!
//! Poses are NED in the files and converted to camera axes on reading (see
//! [`crate::formats`]). Intrinsics are TartanAir's (fx = fy = 320, cx = 320, cy = 240, 640x480)
//! unless the folder has a `calib.txt` (`fx fy cx cy`), which flowloop's synthetic sequences
//! write. TartanAir publishes no timestamps: frames are stamped at a nominal rate
//! ([`TartanAirSequence::DEFAULT_FRAME_RATE`], changeable with
//! [`TartanAirSequence::with_frame_rate`]).

use super::files::ImageFiles;
use super::{
    Frame, FrameSource, InputError, Result, image_size, list_images, read_calibration_file,
};
use crate::formats::read_tartanair_poses;
use flowloop_geometry::{PinholeIntrinsics, Se3};
use std::path::Path;

/// Stamps `i / hz` of `n` frames.
fn nominal_stamps(n: usize, hz: f64) -> Vec<f64> {
    (0..n).map(|i| i as f64 / hz).collect()
}

/// A TartanAir (or TartanAir-layout) sequence read frame by frame.
#[derive(Debug)]
pub struct TartanAirSequence {
    files: ImageFiles<Option<Vec<Se3>>>,
}

impl TartanAirSequence {
    /// Nominal frame rate used for timestamps, Hz.
    pub const DEFAULT_FRAME_RATE: f64 = 10.0;

    /// Opens a training-layout folder (`image_left/`, optional `pose_left.txt`, optional
    /// `calib.txt`).
    ///
    /// ```
    /// use flowloop_io::input::{FrameSource, TartanAirSequence};
    /// # let data = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
    /// #     || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    /// #     std::path::PathBuf::from,
    /// # );
    ///
    /// let mut seq = TartanAirSequence::open(&data.join("tartanair/sample-first60"))?;
    /// assert_eq!(seq.len(), 60);
    /// // TartanAir's own camera (no `calib.txt`): 640x480, f = 320 px.
    /// let k = seq.intrinsics();
    /// assert_eq!((k.width, k.height, k.fx), (640, 480, 320.0));
    /// // Poses come from NED `pose_left.txt`, in the camera convention of the pipeline.
    /// let first = seq.next().expect("a first frame")?;
    /// assert!(first.image.is_rgb() && first.world_from_cam.is_some());
    /// # Ok::<(), flowloop_io::input::InputError>(())
    /// ```
    ///
    /// # Errors
    /// Missing image folder, malformed pose or calibration lines, a pose count that differs from
    /// the image count, or an image size that does not match the intrinsics.
    pub fn open(dir: &Path) -> Result<Self> {
        let pose_path = dir.join("pose_left.txt");
        Self::from_parts(
            &dir.join("image_left"),
            pose_path.is_file().then_some(pose_path.as_path()),
            &dir.join("calib.txt"),
        )
    }

    /// Opens the mono test layout: `ROOT/mono/NAME/*.png` with `ROOT/mono_gt/NAME.txt`.
    ///
    /// # Errors
    /// As [`TartanAirSequence::open`].
    pub fn open_mono(root: &Path, name: &str) -> Result<Self> {
        let images = root.join("mono").join(name);
        let gt = root.join("mono_gt").join(format!("{name}.txt"));
        Self::from_parts(
            &images,
            gt.is_file().then_some(gt.as_path()),
            &images.join("calib.txt"),
        )
    }

    fn from_parts(image_dir: &Path, pose_path: Option<&Path>, calib: &Path) -> Result<Self> {
        let images = list_images(image_dir)?;
        let (width, height) = image_size(&images[0])?;
        let intrinsics = if calib.is_file() {
            read_calibration_file(calib, width, height)?
        } else {
            let k = PinholeIntrinsics::tartanair();
            if (width, height) != (k.width, k.height) {
                return Err(InputError::layout(
                    image_dir,
                    format!(
                        "images are {width}x{height}, not TartanAir's 640x480; add a calib.txt \
                         ('fx fy cx cy') next to them"
                    ),
                ));
            }
            k
        };
        let poses = match pose_path {
            Some(p) => {
                let poses = read_tartanair_poses(p)?;
                if poses.len() != images.len() {
                    return Err(InputError::layout(
                        p,
                        format!("{} poses for {} images", poses.len(), images.len()),
                    ));
                }
                Some(poses)
            }
            None => None,
        };
        let stamps = nominal_stamps(images.len(), Self::DEFAULT_FRAME_RATE);
        Ok(Self {
            files: ImageFiles::new(images, stamps, poses, intrinsics),
        })
    }

    /// Sets the nominal frame rate used for timestamps.
    pub fn with_frame_rate(mut self, hz: f64) -> Self {
        self.files.stamps = nominal_stamps(self.files.len(), hz);
        self
    }

    /// Ground-truth `world_from_cam` (camera axes) of every frame, when available.
    pub fn ground_truth(&self) -> Option<&[Se3]> {
        self.files.truth.as_deref()
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// True if the sequence has no frames (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.files.images.is_empty()
    }
}

impl Iterator for TartanAirSequence {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        self.files.next()
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.files.size_hint()
    }
}

impl FrameSource for TartanAirSequence {
    fn intrinsics(&self) -> PinholeIntrinsics {
        self.files.intrinsics
    }
    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }
}
