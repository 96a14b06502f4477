//! A folder of images with a calibration file and optional TUM ground truth.
//!
//! - Images: every png/jpg/jpeg/ppm/pgm/bmp in the folder, sorted by file name.
//! - Calibration: one line `fx fy cx cy [k1 k2 p1 p2 [k3]]` (the DPVO / DROID-SLAM format).
//! - Timestamps: the file stem when it is a number (TUM's `1305031102.175304.png`), otherwise the
//!   frame index divided by the frame rate.
//! - Ground truth (TUM `t tx ty tz qx qy qz qw`): matched by nearest timestamp within
//!   [`ImageFolder::DEFAULT_MAX_DT`] seconds when the images carry timestamps, otherwise by order
//!   (the counts must then be equal).

use super::files::ImageFiles;
use super::{Frame, FrameSource, InputError, Result, image_size, list_images};
use crate::formats::{FormatError, data_lines, parse_floats, read_tum};
use flowloop_geometry::{Distortion, PinholeIntrinsics, Se3};
use std::path::Path;

/// Reads a calibration file `fx fy cx cy [k1 k2 p1 p2 [k3]]` for images of `width x height`.
///
/// # Errors
/// The file and line if the line has a count other than 4, 8 or 9, a non-number, a non-finite
/// value, or a non-positive focal length.
pub fn read_calibration_file(path: &Path, width: u32, height: u32) -> Result<PinholeIntrinsics> {
    let lines = data_lines(path)?;
    let Some((n, line)) = lines.first() else {
        return Err(FormatError::file(path, "empty calibration file").into());
    };
    let v = parse_floats(path, *n, line, None)?;
    if !matches!(v.len(), 4 | 8 | 9) {
        return Err(FormatError::line(
            path,
            *n,
            format!(
                "expected 'fx fy cx cy [k1 k2 p1 p2 [k3]]' (4, 8 or 9 numbers), found {}",
                v.len()
            ),
        )
        .into());
    }
    let mut k = PinholeIntrinsics::new(v[0], v[1], v[2], v[3], width, height)
        .map_err(|e| FormatError::line(path, *n, e.to_string()))?;
    if v.len() >= 8 {
        k.distortion = Distortion {
            k1: v[4],
            k2: v[5],
            p1: v[6],
            p2: v[7],
            k3: v.get(8).copied().unwrap_or(0.0),
        };
    }
    Ok(k)
}

/// A folder of images read frame by frame.
#[derive(Debug)]
pub struct ImageFolder {
    files: ImageFiles<Option<Vec<Option<Se3>>>>,
}

impl ImageFolder {
    /// Largest timestamp difference (s) for matching ground truth to images (evo's default).
    pub const DEFAULT_MAX_DT: f64 = 0.01;
    /// Frame rate assumed when file names are not timestamps, Hz.
    pub const DEFAULT_FRAME_RATE: f64 = 10.0;

    /// Opens `dir` with calibration `calib` and optional TUM ground truth `gt`.
    ///
    /// ```
    /// use flowloop_io::input::{FrameSource, ImageFolder};
    /// # let data = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
    /// #     || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    /// #     std::path::PathBuf::from,
    /// # );
    ///
    /// // KITTI 00's left camera as a plain folder of PNGs, with a one-line calibration.
    /// let calib = std::env::temp_dir().join("flowloop-doc-image-folder-calib.txt");
    /// std::fs::write(&calib, "718.856 718.856 607.1928 185.2157\n")?;
    /// let mut folder = ImageFolder::open(&data.join("kitti/00-first100/image_0"), &calib, None)?;
    /// assert_eq!(folder.len(), 100);
    /// let k = folder.intrinsics();
    /// assert_eq!((k.width, k.height, k.fx), (1241, 376, 718.856));
    /// let frame = folder.next().expect("a first frame")?;
    /// assert!(frame.world_from_cam.is_none());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// # Errors
    /// No images, a malformed calibration or ground-truth line (file and line), or, when matching
    /// by order, a ground-truth count different from the image count.
    pub fn open(dir: &Path, calib: &Path, gt: Option<&Path>) -> Result<Self> {
        let images = list_images(dir)?;
        let (width, height) = image_size(&images[0])?;
        let intrinsics = read_calibration_file(calib, width, height)?;
        let named: Option<Vec<f64>> = images
            .iter()
            .map(|p| {
                p.file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.parse::<f64>().ok())
            })
            .collect();
        let named =
            named.filter(|s| s.windows(2).all(|w| w[0] < w[1]) && s.iter().any(|t| *t > 1.0e3));
        let stamps = named.clone().unwrap_or_else(|| {
            (0..images.len())
                .map(|i| i as f64 / Self::DEFAULT_FRAME_RATE)
                .collect()
        });
        let poses = match gt {
            None => None,
            Some(gt_path) => {
                let traj = read_tum(gt_path)?;
                if named.is_some() {
                    Some(associate(
                        &stamps,
                        traj.stamps(),
                        traj.poses(),
                        Self::DEFAULT_MAX_DT,
                    ))
                } else if traj.len() == images.len() {
                    Some(traj.poses().iter().copied().map(Some).collect())
                } else {
                    return Err(InputError::layout(
                        gt_path,
                        format!(
                            "{} ground-truth poses for {} images, and the image names are not \
                             timestamps to match them by",
                            traj.len(),
                            images.len()
                        ),
                    ));
                }
            }
        };
        Ok(Self {
            files: ImageFiles::new(images, stamps, poses, intrinsics),
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// True if the folder has no frames (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.files.images.is_empty()
    }
}

/// For each query stamp, the pose whose stamp is nearest within `max_dt`.
fn associate(queries: &[f64], stamps: &[f64], poses: &[Se3], max_dt: f64) -> Vec<Option<Se3>> {
    queries
        .iter()
        .map(|&t| {
            let i = stamps.partition_point(|&s| s < t);
            [i.checked_sub(1), Some(i)]
                .into_iter()
                .flatten()
                .filter(|&j| j < stamps.len())
                .min_by(|&a, &b| (stamps[a] - t).abs().total_cmp(&(stamps[b] - t).abs()))
                .filter(|&j| (stamps[j] - t).abs() <= max_dt)
                .map(|j| poses[j])
        })
        .collect()
}

impl Iterator for ImageFolder {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        self.files.next()
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.files.size_hint()
    }
}

impl FrameSource for ImageFolder {
    fn intrinsics(&self) -> PinholeIntrinsics {
        self.files.intrinsics
    }
    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }
}
