//! KITTI odometry sequences.
//!
//! Official layout: `ROOT/sequences/XX/{image_0,image_1,image_2,image_3}/NNNNNN.png`,
//! `ROOT/sequences/XX/calib.txt`, `ROOT/sequences/XX/times.txt`, and ground truth (sequences 00–10)
//! in `ROOT/poses/XX.txt`. A single sequence folder that holds `poses.txt` itself is accepted too.
//!
//! Ground-truth poses are `world_from_cam0` (the left gray camera). For camera `i` the pose is
//! `world_from_cam_i = world_from_cam0 · cam0_from_cam_i`, where `cam_i_from_cam0` is the pure
//! translation `K_i⁻¹ P_i[:, 3]` of the rectified projection `P_i = K_i [I | t_i]`.

use super::files::ImageFiles;
use super::{Frame, FrameSource, InputError, Result, image_size, list_images};
use crate::formats::{FormatError, data_lines, parse_floats, read_kitti_poses};
use flowloop_geometry::{Mat3, PinholeIntrinsics, Se3, Vec3};
use std::path::{Path, PathBuf};

/// The projection matrices `P0..P3` (row-major 3x4) and `Tr` (velodyne to cam0) of `calib.txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct KittiCalibration {
    /// `P0..P3`, `None` where the file lacks the line.
    pub projections: [Option<[f64; 12]>; 4],
    /// `Tr`, `cam0_from_velodyne`, when present.
    pub cam0_from_velo: Option<Se3>,
}

impl KittiCalibration {
    /// Parses a KITTI `calib.txt` (`P0: 12 floats`, …, `Tr: 12 floats`).
    ///
    /// # Errors
    /// The file and line of a malformed line or a duplicated key.
    pub fn read(path: &Path) -> Result<Self> {
        let mut cal = Self {
            projections: [None; 4],
            cam0_from_velo: None,
        };
        for (n, line) in data_lines(path)? {
            let Some((key, rest)) = line.split_once(':') else {
                return Err(FormatError::line(path, n, "expected 'KEY: values'").into());
            };
            let key = key.trim();
            let slot = match key {
                "P0" | "P1" | "P2" | "P3" => {
                    let i = usize::from(key.as_bytes()[1] - b'0');
                    &mut cal.projections[i]
                }
                "Tr" => {
                    let v = parse_floats(path, n, rest, Some(12))?;
                    let mut m = [0.0; 12];
                    m.copy_from_slice(&v);
                    let tr = Se3::try_from_matrix3x4(&m, 1e-3)
                        .map_err(|e| FormatError::line(path, n, format!("Tr: {e}")))?;
                    cal.cam0_from_velo = Some(tr);
                    continue;
                }
                // Other keys (R0_rect, Tr_imu_velo in raw data) are not needed here.
                _ => continue,
            };
            if slot.is_some() {
                return Err(FormatError::line(path, n, format!("duplicate key {key}")).into());
            }
            let v = parse_floats(path, n, rest, Some(12))?;
            if v[0] <= 0.0 || v[5] <= 0.0 {
                return Err(FormatError::line(path, n, "focal lengths must be positive").into());
            }
            let mut m = [0.0; 12];
            m.copy_from_slice(&v);
            *slot = Some(m);
        }
        Ok(cal)
    }

    fn projection(&self, camera: usize, path: &Path) -> Result<[f64; 12]> {
        self.projections
            .get(camera)
            .copied()
            .flatten()
            .ok_or_else(|| InputError::layout(path, format!("calib has no P{camera} line")))
    }

    /// `cam_i_from_cam0` for camera `i` (a pure translation in rectified KITTI).
    pub fn cam_from_cam0(&self, camera: usize) -> Option<Se3> {
        let p = self.projections.get(camera).copied().flatten()?;
        let k = Mat3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
        let t = k.try_inverse()? * Vec3::new(p[3], p[7], p[11]);
        Some(Se3::from_translation(t))
    }
}

/// Height of the KITTI recording car's cameras above the road, metres (the sensor setup of
/// Geiger et al., "Vision meets robotics: the KITTI dataset", IJRR 2013, Fig. 3).
pub const KITTI_CAMERA_HEIGHT: f64 = 1.65;

/// A KITTI odometry sequence read frame by frame from one camera.
#[derive(Debug)]
pub struct KittiSequence {
    files: ImageFiles<Option<Vec<Se3>>>,
    calibration: KittiCalibration,
}

impl KittiSequence {
    /// Opens `ROOT/sequences/SEQ` for `camera` (0–3), with ground truth from `ROOT/poses/SEQ.txt`
    /// when it exists.
    ///
    /// # Errors
    /// As [`KittiSequence::open`].
    pub fn open_in_root(root: &Path, sequence: &str, camera: usize) -> Result<Self> {
        Self::open(&root.join("sequences").join(sequence), camera)
    }

    /// Opens a sequence folder (`calib.txt`, `times.txt`, `image_<camera>/`). Ground truth is read
    /// from `poses.txt` in the folder or from `../../poses/<folder name>.txt`, when either exists.
    ///
    /// ```
    /// use flowloop_io::input::{FrameSource, KittiSequence};
    /// # let data = std::env::var_os("FLOWLOOP_SHARED_DATA").map_or_else(
    /// #     || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"),
    /// #     std::path::PathBuf::from,
    /// # );
    ///
    /// let mut seq = KittiSequence::open(&data.join("kitti/00-first100"), 0)?;
    /// assert_eq!(seq.len(), 100);
    /// let k = seq.intrinsics();
    /// assert_eq!((k.width, k.height), (1241, 376));
    /// // One image is decoded per `next()`; the ground truth comes with it.
    /// let first = seq.next().expect("a first frame")?;
    /// assert_eq!(first.index, flowloop_io::input::FrameIndex(0));
    /// assert!(first.world_from_cam.is_some());
    /// # Ok::<(), flowloop_io::input::InputError>(())
    /// ```
    ///
    /// # Errors
    /// Missing folders or files, malformed calibration, time or pose lines (with file and line),
    /// and timestamp or pose files with fewer lines than there are images.
    pub fn open(dir: &Path, camera: usize) -> Result<Self> {
        if camera > 3 {
            return Err(InputError::layout(
                dir,
                format!("KITTI cameras are 0..3, got {camera}"),
            ));
        }
        let calib_path = dir.join("calib.txt");
        let calibration = KittiCalibration::read(&calib_path)?;
        let p = calibration.projection(camera, &calib_path)?;
        let images = list_images(&dir.join(format!("image_{camera}")))?;
        let (width, height) = image_size(&images[0])?;
        let intrinsics = PinholeIntrinsics::new(p[0], p[5], p[2], p[6], width, height)
            .map_err(|e| InputError::layout(&calib_path, e.to_string()))?;

        let times_path = dir.join("times.txt");
        let times = data_lines(&times_path)?
            .iter()
            .map(|(n, l)| parse_floats(&times_path, *n, l, Some(1)).map(|v| v[0]))
            .collect::<Result<Vec<f64>, FormatError>>()?;
        if times.len() < images.len() {
            return Err(InputError::layout(
                &times_path,
                format!("{} timestamps for {} images", times.len(), images.len()),
            ));
        }

        let pose_path = Self::find_poses(dir);
        let poses = match pose_path {
            Some(pp) => {
                let cam0 = read_kitti_poses(&pp)?;
                if cam0.len() < images.len() {
                    return Err(InputError::layout(
                        &pp,
                        format!("{} poses for {} images", cam0.len(), images.len()),
                    ));
                }
                let cam0_from_cam = calibration
                    .cam_from_cam0(camera)
                    .map(|c| c.inverse())
                    .unwrap_or_else(Se3::identity);
                Some(cam0.into_iter().map(|w| w * cam0_from_cam).collect())
            }
            None => None,
        };
        Ok(Self {
            files: ImageFiles::new(images, times, poses, intrinsics),
            calibration,
        })
    }

    fn find_poses(dir: &Path) -> Option<PathBuf> {
        let local = dir.join("poses.txt");
        if local.is_file() {
            return Some(local);
        }
        let name = dir.file_name()?;
        let global = dir
            .parent()?
            .parent()?
            .join("poses")
            .join(name)
            .with_extension("txt");
        global.is_file().then_some(global)
    }

    /// The parsed `calib.txt`.
    pub fn calibration(&self) -> &KittiCalibration {
        &self.calibration
    }

    /// Ground-truth `world_from_cam` of every frame, when available.
    pub fn ground_truth(&self) -> Option<&[Se3]> {
        self.files.truth.as_deref().map(|p| &p[..self.files.len()])
    }

    /// Timestamps of every frame.
    pub fn timestamps(&self) -> &[f64] {
        &self.files.stamps[..self.files.len()]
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

impl Iterator for KittiSequence {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Self::Item> {
        self.files.next()
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        self.files.size_hint()
    }
}

impl FrameSource for KittiSequence {
    fn intrinsics(&self) -> PinholeIntrinsics {
        self.files.intrinsics
    }
    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }
}
